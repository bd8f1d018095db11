"""Analytic multirotor trajectories, exact IMU samples and rendered nadir frames, for tests and benchmarks.

Pure math (no file I/O): the ground texture is passed in as an array. The VIO never imports this
module; tests and ``bench/vio.py`` use it to check the VIO against a known truth independently of the
flight simulator.

A trajectory is a smooth position function ``p_world(t)``; velocity and acceleration come from
high-order central differences of that analytic function (error ~1e-9). The attitude is that of a
multirotor: body z along the thrust ``a - g``, body x towards a heading that follows the velocity
(or a fixed heading). The IMU is then exact: ``acc = R^T (a - g)``, ``gyro = log(R(t-h)^T R(t+h)) / 2h``.
The ground is the plane z = 0, textured by the image, north up, ``gsd`` metres per texture pixel,
texture centre at the world origin; frames are rendered by the exact plane-induced homography.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from runtime.camera import PinholeRadTan
from runtime.frames import GRAVITY_MPS2, inv_T, make_T, so3_log

F64 = NDArray[np.float64]
_G = np.array([0.0, 0.0, -GRAVITY_MPS2])


class Pattern(enum.Enum):
    STRAIGHT = "straight"  # straight line with a gentle weave
    CIRCLE = "circle"
    FIGURE8 = "figure8"
    LAWNMOWER = "lawnmower"  # smooth back-and-forth legs


@dataclass(frozen=True)
class Trajectory:
    """``p(t)`` in world ENU metres; ``heading_mode`` 'velocity' or a fixed yaw in radians."""

    pos_fn: Callable[[F64], F64]  # (N,) -> (N,3)
    duration_s: float
    fixed_yaw: float | None = None
    # path as a function of arc length, and arc length of time: the heading follows the path tangent,
    # which stays defined while hovering (where the velocity direction is not)
    path_fn: Callable[[F64], F64] | None = None
    arc_fn: Callable[[F64], F64] | None = None

    def position(self, t: F64) -> F64:
        return self.pos_fn(np.atleast_1d(np.asarray(t, dtype=float)))

    def velocity(self, t: F64, h: float = 1e-3) -> F64:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        p = self.pos_fn
        return (-p(t + 2 * h) + 8 * p(t + h) - 8 * p(t - h) + p(t - 2 * h)) / (12 * h)

    def acceleration(self, t: F64, h: float = 1e-3) -> F64:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        p = self.pos_fn
        return (-p(t + 2 * h) + 16 * p(t + h) - 30 * p(t) + 16 * p(t - h) - p(t - 2 * h)) / (12 * h * h)

    def rotation(self, t: F64) -> NDArray[np.float64]:
        """``R_world_body`` (N,3,3)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        f = self.acceleration(t) - _G
        z = f / np.linalg.norm(f, axis=1, keepdims=True)
        if self.fixed_yaw is None and self.path_fn is not None and self.arc_fn is not None:
            a, h = self.arc_fn(t), 1e-3
            d = self.path_fn(a + h) - self.path_fn(a - h)
            yaw = np.arctan2(d[:, 1], d[:, 0])
        elif self.fixed_yaw is None:
            v = self.velocity(t)
            yaw = np.arctan2(v[:, 1], v[:, 0])
        else:
            yaw = np.full(len(t), self.fixed_yaw)
        xc = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=1)
        y = np.cross(z, xc)
        y /= np.linalg.norm(y, axis=1, keepdims=True)
        x = np.cross(y, z)
        return np.stack([x, y, z], axis=2)

    def pose(self, t: float) -> F64:
        """``T_world_body`` 4x4 at time ``t``."""
        return make_T(self.rotation(np.array([t]))[0], self.position(np.array([t]))[0])

    def imu(self, t: F64, h: float = 1e-4) -> tuple[F64, F64]:
        """Exact (gyro rad/s, accel m/s^2) in the body frame, each (N,3)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        R = self.rotation(t)
        acc = np.einsum("nji,nj->ni", R, self.acceleration(t) - _G)
        Rm, Rp = self.rotation(t - h), self.rotation(t + h)
        gyro = np.array([so3_log(Rm[i].T @ Rp[i]) / (2 * h) for i in range(len(t))])
        return gyro, acc


def _smoothstep(t: F64, t0: float, t1: float) -> F64:
    """C2 ramp 0 -> 1 over [t0, t1] (its integral gives a smooth take-off from hover)."""
    s = np.clip((t - t0) / (t1 - t0), 0.0, 1.0)
    return s * s * s * (10 - 15 * s + 6 * s * s)


def _ramp_integral(t: F64, t0: float, t1: float, n: int = 1) -> F64:
    """Arc length travelled at unit final speed with a smoothstep speed ramp (closed form)."""
    d = t1 - t0
    s = np.clip((t - t0) / d, 0.0, 1.0)
    ramp = d * (s**4 * 2.5 - 3 * s**5 + s**6)  # integral of smoothstep
    return np.where(t > t1, ramp + (t - t1), ramp)


def make_trajectory(
    pattern: Pattern, *, duration_s: float = 60.0, speed: float = 10.0, altitude: float = 60.0,
    ramp_s: float = 4.0, hover_s: float = 1.0, seed: int = 0, weave_m: float = 8.0,
) -> Trajectory:
    """A smooth flight of ``pattern``: hover ``hover_s`` then accelerate to ``speed`` over ``ramp_s``.

    Starting from hover makes the static gravity alignment usable; pass ``hover_s=0, ramp_s`` tiny
    for an in-motion start. ``seed`` varies the direction and the weave slightly; ``weave_m`` is the
    amplitude of the straight route's lateral weave and height wave (0: an exactly straight, level,
    constant-velocity cruise, where the IMU sees no acceleration and the scale is unobservable).
    """
    rng = np.random.default_rng(seed)
    psi0 = float(rng.uniform(-math.pi, math.pi))
    dz = float(rng.uniform(1.0, 3.0))
    if pattern is Pattern.STRAIGHT:
        dz *= weave_m / 8.0
    c, s = math.cos(psi0), math.sin(psi0)
    t0, t1 = hover_s, hover_s + max(ramp_s, 1e-3)

    def arc(t: F64) -> F64:
        return speed * _ramp_integral(t, t0, t1)

    if pattern is Pattern.STRAIGHT:
        def path(a: F64) -> F64:
            lat = weave_m * np.sin(a / 90.0)
            x, y = a * c - lat * s, a * s + lat * c
            return np.stack([x, y, altitude + dz * np.sin(a / 150.0)], axis=1)
    elif pattern is Pattern.CIRCLE:
        radius = 120.0

        def path(a: F64) -> F64:
            th = a / radius + psi0
            return np.stack([radius * (np.sin(th) - math.sin(psi0)), -radius * (np.cos(th) - math.cos(psi0)),
                             altitude + dz * np.sin(th)], axis=1)
    elif pattern is Pattern.FIGURE8:
        radius = 100.0

        def path(a: F64) -> F64:
            th = a / (1.6 * radius)
            x, y = radius * np.sin(th), radius * np.sin(th) * np.cos(th)
            return np.stack([x * c - y * s, x * s + y * c, altitude + dz * np.sin(th)], axis=1)
    elif pattern is Pattern.LAWNMOWER:
        leg, width = 200.0, 60.0

        def path(a: F64) -> F64:
            # a smooth back-and-forth: x advances along legs, y steps between them through smooth turns
            th = a / (leg + width) * math.pi
            x = 0.5 * leg * (1 - np.cos(th))
            y = width * (th / math.pi - np.sin(2 * th) / (2 * math.pi))
            return np.stack([x * c - y * s, x * s + y * c, altitude + dz * np.sin(a / 150.0)], axis=1)
    else:  # pragma: no cover
        raise ValueError(pattern)

    def pos(t: F64) -> F64:
        return path(arc(t))

    return Trajectory(pos, duration_s, None, path, arc)


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time densities (as in a Kalibr / EuRoC imu sensor.yaml) and constant biases."""

    gyro_noise: float = 1.7e-4  # rad/s/sqrt(Hz)
    acc_noise: float = 2.0e-3  # m/s^2/sqrt(Hz)
    gyro_walk: float = 2.0e-5  # rad/s^2/sqrt(Hz)
    acc_walk: float = 3.0e-3  # m/s^3/sqrt(Hz)
    gyro_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    acc_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)


def imu_samples(traj: Trajectory, rate_hz: float = 200.0, noise: ImuNoise | None = None,
                seed: int = 0) -> tuple[NDArray[np.int64], F64, F64]:
    """Timestamps (ns), gyro (N,3), accel (N,3) over the whole trajectory, with noise and bias walk."""
    n = int(traj.duration_s * rate_hz) + 1
    t = np.arange(n) / rate_hz
    gyro, acc = traj.imu(t)
    if noise is not None:
        rng = np.random.default_rng(seed + 1000)
        dt = 1.0 / rate_hz
        bg = np.asarray(noise.gyro_bias) + np.cumsum(rng.normal(0, noise.gyro_walk * math.sqrt(dt), (n, 3)), axis=0)
        ba = np.asarray(noise.acc_bias) + np.cumsum(rng.normal(0, noise.acc_walk * math.sqrt(dt), (n, 3)), axis=0)
        gyro = gyro + bg + rng.normal(0, noise.gyro_noise / math.sqrt(dt), (n, 3))
        acc = acc + ba + rng.normal(0, noise.acc_noise / math.sqrt(dt), (n, 3))
    return (t * 1e9).round().astype(np.int64), gyro, acc


class GroundRenderer:
    """Renders what a camera sees of the textured plane z = 0 (exact homography, mirrored beyond the edges)."""

    def __init__(self, texture: NDArray[np.uint8], gsd_m: float, camera: PinholeRadTan) -> None:
        self.texture = texture if texture.ndim == 2 else cv2.cvtColor(texture, cv2.COLOR_RGB2GRAY)
        self.gsd = float(gsd_m)
        self.camera = camera
        h, w = self.texture.shape[:2]
        g = self.gsd
        # world (x, y, 1) on the plane -> texture pixel: u = x/g + cx, v = -y/g + cy
        self._world_from_tex = np.array([[g, 0.0, -(w - 1) / 2 * g], [0.0, -g, (h - 1) / 2 * g], [0.0, 0.0, 1.0]])

    def homography(self, T_world_body: F64) -> F64:
        """Texture pixel -> image pixel."""
        T_world_cam = T_world_body @ self.camera.T_body_cam_matrix
        T_cam_world = inv_T(T_world_cam)
        R, t = T_cam_world[:3, :3], T_cam_world[:3, 3]
        H_img_world = self.camera.K @ np.column_stack([R[:, 0], R[:, 1], t])
        return np.asarray(H_img_world @ self._world_from_tex)

    def render(self, T_world_body: F64, *, blur_px: float = 0.0, noise_sigma: float = 0.0,
               rng: np.random.Generator | None = None) -> NDArray[np.uint8]:
        H = self.homography(T_world_body)
        img: NDArray[np.uint8] = np.asarray(cv2.warpPerspective(
            self.texture, H, (self.camera.width, self.camera.height), flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REFLECT_101), np.uint8)
        if blur_px > 0:
            k = int(2 * math.ceil(blur_px) + 1)
            kernel = np.zeros((k, k), np.float32)
            kernel[k // 2, :] = 1.0 / k  # linear motion blur along image x
            img = np.asarray(cv2.filter2D(img, -1, kernel), np.uint8)
        if noise_sigma > 0:
            rng = rng or np.random.default_rng(0)
            img = np.clip(img.astype(np.float32) + rng.normal(0, noise_sigma, img.shape), 0, 255).astype(np.uint8)
        return img

    def ground_point(self, T_world_body: F64, uv: F64) -> F64:
        """World points (N,3) on the plane seen at undistorted pixels ``uv`` (N,2)."""
        T_world_cam = T_world_body @ self.camera.T_body_cam_matrix
        K = self.camera.K
        rays = np.linalg.solve(K, np.vstack([uv.T, np.ones(len(uv))])).T @ T_world_cam[:3, :3].T
        c = T_world_cam[:3, 3]
        s = -c[2] / rays[:, 2]
        return np.asarray(c + s[:, None] * rays)
