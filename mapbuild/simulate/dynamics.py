"""Multirotor attitude from the commanded motion (differential flatness).

A multirotor's thrust is along its body z axis, so the attitude follows the acceleration it must produce:
``thrust/m = a - g + c (v - w)`` (trajectory acceleration ``a``, gravity ``g``, linear drag ``c`` against
the airspeed ``v - w`` in wind ``w``). Body z is that direction, body x is the heading projected onto the
plane normal to z (so the ZYX yaw is the heading exactly); a small angular vibration is added on top.
The accelerometer then measures the specific
force ``R^T (a - g)``, which includes the drag component (the well-known multirotor drag signature).
Angular rate is the derivative of the attitude, taken by a central difference of this closed-form function
(step 20 us, truncation error below 1e-7 rad/s), so it is consistent with the attitude to integration accuracy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from mapbuild.simulate.config import DynamicsConf, HeadingMode
from mapbuild.simulate.trajectory import Trajectory
from runtime.frames import g_enu

F64 = NDArray[Any]  # numpy dtype algebra defeats mypy here; float64 by convention
_H = 2e-5


@dataclass(frozen=True)
class _Sines:
    """Sum of sinusoids per axis: a smooth, analytic random process (gusts, vibration, heading wander)."""

    amp: F64  # (K, D)
    freq: F64  # (K, D) Hz
    phase: F64  # (K, D)

    def __call__(self, t: F64) -> F64:
        t = np.asarray(t, float)[..., None, None]
        return np.sum(self.amp * np.sin(2 * math.pi * self.freq * t + self.phase), axis=-2)


class Dynamics:
    """Attitude, angular rate and specific force along a :class:`Trajectory`. Deterministic per ``rng``."""

    def __init__(self, traj: Trajectory, conf: DynamicsConf, rng: np.random.Generator) -> None:
        self.traj, self.conf = traj, conf
        wdir = rng.uniform(0, 2 * math.pi)
        self.wind_mean = conf.wind_mps * np.array([math.cos(wdir), math.sin(wdir), 0.0])
        k = 4
        # Gusts: periods of 4-60 s; amplitude so that each horizontal axis has std gust_mps.
        gust_amp = np.full((k, 3), conf.gust_mps * math.sqrt(2.0 / k))
        gust_amp[:, 2] *= 0.3
        self.gust = _Sines(gust_amp, rng.uniform(1 / 60, 1 / 4, (k, 3)), rng.uniform(0, 2 * math.pi, (k, 3)))
        nv = len(conf.vibration_hz)
        vf = np.asarray(conf.vibration_hz, float)[:, None] * rng.uniform(0.9, 1.1, (nv, 3))
        self.vib = _Sines(np.full((nv, 3), math.radians(conf.vibration_deg) / math.sqrt(max(nv, 1))), vf,
                          rng.uniform(0, 2 * math.pi, (nv, 3)))
        self.heading0 = rng.uniform(0, 2 * math.pi)
        tt = np.linspace(0.0, traj.duration, 400)
        vv = traj.derivative(tt, 1)[:, :2]
        moving = np.flatnonzero(np.linalg.norm(vv, axis=1) > 1.0)
        d0 = vv[moving[0]] if moving.size else np.array([1.0, 0.0])
        self._d0 = d0 / max(float(np.linalg.norm(d0)), 1e-9)
        # after the last motion (a stop and hover at the end) the heading the drone stopped with
        d1 = vv[moving[-1]] if moving.size else d0
        self._d1 = d1 / max(float(np.linalg.norm(d1)), 1e-9)
        self._t_last_moving = float(tt[moving[-1]]) if moving.size else math.inf
        self.wander = _Sines(np.full((3, 1), math.radians(conf.heading_wander_deg) / math.sqrt(3)),
                             rng.uniform(1 / 120, 1 / 30, (3, 1)), rng.uniform(0, 2 * math.pi, (3, 1)))

    def wind(self, t: F64) -> F64:
        return self.wind_mean + self.gust(t)

    def yaw(self, t: F64) -> F64:
        mode = self.conf.heading
        if mode is HeadingMode.NORTH:
            return np.full(np.shape(t), math.pi / 2)
        if mode is HeadingMode.TRACK:
            v = self.traj.derivative(t, 1)[..., :2]
            # Below 0.5 m/s (hover) the track is undefined: lean on the route's initial direction.
            speed = np.linalg.norm(v, axis=-1, keepdims=True)
            d = np.where(np.asarray(t)[..., None] > self._t_last_moving, self._d1, self._d0)
            v = v + d * np.clip(0.5 - speed, 0.0, None)
            return np.arctan2(v[..., 1], v[..., 0])
        return self.heading0 + self.wander(t)[..., 0]

    def R_enu_body(self, t: F64) -> F64:
        """(N,3,3) attitude at times ``t`` (s)."""
        t = np.atleast_1d(np.asarray(t, float))
        v = self.traj.derivative(t, 1)
        a = self.traj.derivative(t, 2)
        f = a - g_enu + self.conf.drag_per_s * (v - self.wind(t))
        z = f / np.linalg.norm(f, axis=1, keepdims=True)
        psi = self.yaw(t)
        # Body x orthogonal to the horizontal unit vector left of the heading: then the ZYX yaw (and the
        # compass heading) is exactly psi, whatever the tilt.
        yc = np.stack([-np.sin(psi), np.cos(psi), np.zeros_like(psi)], axis=1)
        x = np.cross(yc, z)
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        y = np.cross(z, x)
        R = np.stack([x, y, z], axis=2)
        if self.conf.vibration_deg > 0:
            R = R @ Rotation.from_rotvec(self.vib(t)).as_matrix()
        return R

    def angular_rate_body(self, t: F64) -> F64:
        """(N,3) body angular rate (rad/s): ``log(R(t-h)^T R(t+h)) / 2h``."""
        t = np.atleast_1d(np.asarray(t, float))
        Ra, Rb = self.R_enu_body(t - _H), self.R_enu_body(t + _H)
        return Rotation.from_matrix(np.einsum("nji,njk->nik", Ra, Rb)).as_rotvec() / (2 * _H)

    def specific_force_body(self, t: F64, R: F64 | None = None) -> F64:
        """(N,3) accelerometer truth ``R^T (a - g)`` (m/s^2)."""
        t = np.atleast_1d(np.asarray(t, float))
        R = self.R_enu_body(t) if R is None else R
        a = self.traj.derivative(t, 2)
        return np.einsum("nji,nj->ni", R, a - g_enu)
