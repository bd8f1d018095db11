"""Initialisation with no known pose: gravity alignment from the IMU, static or in motion.

The odometry frame is gravity-aligned (z up) with the yaw of the body at initialisation set to zero
and the origin at the body's position then: the rest of the world is free to choose both (the
FoundLoc alignment estimates position and yaw, :mod:`runtime.localize.alignment`).

- Static start (gyro and accelerometer quiet over ``window_s``): roll and pitch from the mean specific
  force, the gyro bias from the mean rate, zero velocity.
- Start in motion: each accelerometer sample is rotated into the body frame at the initialisation time
  with the gyro, and the mean is taken as gravity. This assumes a small mean acceleration over the
  window (cruise), so the tilt gets a looser prior. The velocity comes from the de-rotated optical flow
  scaled by the altitude above ground when a rangefinder gives it (nadir camera over near-flat
  ground, :func:`velocity_from_flow`); without it the velocity prior is broad and the IMU and the
  visual factors resolve it in the window (scale from the IMU's accelerations).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from runtime.frames import GRAVITY_MPS2, rot_z, so3_exp
from runtime.vio.conf import InitConf
from runtime.vio.imu import ImuBuffer

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class InitResult:
    R_odom_body: F64
    v_odom: F64
    v_sigma: float
    tilt_sigma: float
    gyro_bias: F64
    static: bool


def R_from_gravity(f_body: F64) -> F64:
    """``R_odom_body`` with body z tilted so that the specific force ``f_body`` points up; yaw of body x = 0."""
    z = np.asarray(f_body, float) / np.linalg.norm(f_body)  # up, in body coordinates
    # rotation taking body vectors to odom: odom z axis expressed in body is z
    x_b = np.array([1.0, 0.0, 0.0]) - z[0] * z
    if np.linalg.norm(x_b) < 1e-6:
        x_b = np.array([0.0, 1.0, 0.0]) - z[1] * z
    x_b /= np.linalg.norm(x_b)
    y_b = np.cross(z, x_b)
    R_body_odom = np.column_stack([x_b, y_b, z])  # columns: odom axes in body coords
    R = R_body_odom.T
    # remove residual yaw so body x projects onto odom +x
    bx = R[:, 0]
    return np.asarray(rot_z(-np.arctan2(bx[1], bx[0])) @ R)


def initialise(buf: ImuBuffer, t_ns: int, conf: InitConf, image_motion_px: float | None = None) -> InitResult | None:
    """Gravity alignment from the IMU samples of ``[t_ns - window_s, t_ns]``; None when too few samples.

    The IMU alone cannot tell rest from a steady straight cruise (both read constant ``g`` and zero
    rate), so the static case also needs the camera's de-rotated image motion (px per frame) to be
    small when it is given; a steady turn is told apart by its mean rate.
    """
    t0 = t_ns - int(conf.window_s * 1e9)
    ts, gyro, acc = buf.window(t0, t_ns)
    if len(ts) < 10 or ts[0] > t0 + int(0.2 * conf.window_s * 1e9):
        return None
    g_std = float(np.linalg.norm(gyro.std(axis=0)))
    a_std = float(np.linalg.norm(acc.std(axis=0)))
    static = (g_std < conf.static_gyro_std and a_std < conf.static_acc_std
              and float(np.linalg.norm(gyro.mean(axis=0))) < conf.static_gyro_mean
              and abs(float(np.linalg.norm(acc.mean(axis=0))) - GRAVITY_MPS2) < 3 * conf.static_acc_std
              and (image_motion_px is None or image_motion_px < conf.static_flow_px))
    if static:
        bg = gyro.mean(axis=0)
        R = R_from_gravity(acc.mean(axis=0))
        return InitResult(R, np.zeros(3), 0.05, conf.static_tilt_sigma_rad, bg, True)
    # rotate every sample into the body frame at t_ns (backwards gyro integration)
    R_end_k = np.eye(3)
    f = np.zeros(3)
    for k in range(len(ts) - 1, -1, -1):
        f += R_end_k @ acc[k]
        if k > 0:
            R_end_k = R_end_k @ so3_exp(-gyro[k - 1] * (ts[k] - ts[k - 1]) * 1e-9)
    R = R_from_gravity(f / len(ts))
    return InitResult(R, np.zeros(3), conf.moving_speed_sigma, conf.moving_tilt_sigma_rad, np.zeros(3), False)


def velocity_from_flow(uv0: F64, uv1: F64, K: F64, R_c1_c0: F64, dt_s: float, agl_m: float,
                       R_odom_cam1: F64) -> F64 | None:
    """Ground velocity of the camera (odom frame, horizontal) from de-rotated flow over flat ground.

    A ground point at depth ``Z`` in the later camera (from ``agl`` and its ray's angle to the vertical)
    seen at ``x0r`` in the earlier frame (de-rotated into the later camera's axes) and at ``x1`` in the
    later frame gives, exactly, ``t_xy - x0r t_z = Z (x0r - x1)``, with ``t`` the camera's translation
    over the frame pair in its own axes: linear in ``t``, solved over all points by Huber-weighted least
    squares. The translation along the camera's axis, ``t_z``, is part of the solve: a drone in cruise is
    tilted (into its airspeed, 10-25 deg), so its nadir camera moves partly along its axis. Measured:
    dropping ``t_z`` (the earlier ``v = -median(flow) Z / dt``) read the speed 6-15 % short at a 16 deg
    tilt (1 km lawnmower at 80 m, true attitude and height), which the barometer-only VIO then held as
    its scale along the first straight leg (no manoeuvre to correct it); with it, 0.0 +- 0.3 %.
    """
    if len(uv0) < 8 or dt_s <= 0:
        return None
    Ki = np.linalg.inv(K)
    x0 = np.hstack([uv0, np.ones((len(uv0), 1))]) @ Ki.T
    x0r = x0 @ R_c1_c0.T
    x0r = x0r[:, :2] / x0r[:, 2:3]
    x1 = np.hstack([uv1, np.ones((len(uv1), 1))]) @ Ki.T
    # depth of each point on the flat ground: the ray's z over its downward component
    down = R_odom_cam1.T @ np.array([0.0, 0.0, -1.0])  # world down in camera coordinates
    along = x1 @ down
    ok = along > 0.2
    n = int(ok.sum())
    if n < 8:
        return None
    depth = agl_m / along[ok]
    A = np.zeros((2 * n, 3))
    A[0::2, 0] = 1.0
    A[1::2, 1] = 1.0
    A[0::2, 2] = -x0r[ok, 0]
    A[1::2, 2] = -x0r[ok, 1]
    b = (depth[:, None] * (x0r[ok] - x1[ok, :2])).reshape(-1)
    # Huber IRLS (k = 1.5 robust sigmas): KLT outliers and off-plane points (trees, roofs) must not pull
    # the mean the way the earlier median did not let them
    w = np.ones(2 * n)
    t = np.zeros(3)
    for _ in range(5):
        t, *_ = np.linalg.lstsq(A * w[:, None], b * w, rcond=None)
        r = np.abs(A @ t - b)
        s = 1.4826 * float(np.median(r)) + 1e-9
        w = np.sqrt(np.minimum(1.0, 1.5 * s / np.maximum(r, 1e-12)))
    v = R_odom_cam1 @ (t / dt_s)
    v[2] = 0.0
    return np.asarray(v) if np.isfinite(v).all() else None


@dataclass
class _FlowSample:
    t_ns: int
    x1: F64  # (N,3) normalised rays of the points in the later frame
    x0r: F64  # (N,2) earlier frame's points rotated into the later frame (normalised)
    dt_s: float
    R_b0_bj: F64  # at the later frame
    beta: F64  # velocity increment since b0, gravity excluded (b0 frame)
    alpha: F64  # position increment since b0, gravity excluded (b0 frame)


class FlowAlignment:
    """Visual-inertial initialisation in motion without a rangefinder (nadir camera, near-flat ground).

    Over a window of frames, the de-rotated flow of ground points measures the camera's horizontal
    velocity over its height, ``v_cam,xy(t_j) = h(t_j) m_j``, and the IMU gives the velocity and
    position increments ``beta_j, alpha_j`` in the first body frame b0. With the unknowns
    ``x = [v0, g, h0]`` (in b0)::

        M_j (v0 + g t_j + beta_j) = m_j (h0 - d . (v0 t_j + g t_j^2 / 2 + alpha_j)),   d . g = |g|

    (``M_j`` the rows x, y of ``R_cam_b0`` at t_j, ``d`` the down direction) is linear once ``d`` is
    fixed; three fixed-point iterations on ``d = g / |g|`` solve it (the VINS-Mono linear alignment,
    with flow over a plane in place of up-to-scale structure). It is solved for ``x / h0`` and ``1 / h0``:
    written as above, the flow's noise enters multiplied by the unknown height, so least squares shrinks
    the height and the velocity towards zero (measured: 21 m for 48 m in a 5 s steady turn, with a
    residual-based sigma of 1 m); divided by ``h0``, the measured ``m_j`` stands alone on one side.
    Gravity comes out right even in a steady turn, where the mean specific force is off by the bank
    angle. The height, hence the scale, is observable only when the velocity changes direction or
    magnitude in the window (a turn, a speed change): in a steady straight cruise it is not, the solve is
    rejected and the estimator stays initialising until the flight manoeuvres. A solution is accepted
    only when its relative sigma is under ``min_rel_sigma_h`` *and* it held within that bound for
    ``stable_s`` while the window grew (measured: a 5 s window of a steady 0.8 m/s^2 turn is not enough
    and is refused; an along-track acceleration of 1.7 m/s^2 is accepted after 4.6 s, the VIO scale then
    0.4 % off).
    """

    def __init__(self, R_body_cam: F64, window_s: float = 3.0, min_rel_sigma_h: float = 0.04,
                 stable_s: float = 1.5) -> None:
        self.R_cb = np.asarray(R_body_cam, float).T
        self.window_s = window_s
        self.min_rel_sigma_h = min_rel_sigma_h
        self.stable_s = stable_s
        self.history: list[tuple[int, float]] = []  # (time of the last sample, height solved then)
        self.samples: list[_FlowSample] = []
        self.t0_ns: int | None = None

    def add(self, pim_since_t0, t_ns: int, uv0: F64, uv1: F64, K: F64, R_c1_c0: F64, dt_s: float) -> None:  # type: ignore[no-untyped-def]
        """``pim_since_t0``: a GTSAM PreintegratedImuMeasurements integrated from ``t0_ns`` to ``t_ns``."""
        if len(uv0) < 8:
            return
        Ki = np.linalg.inv(K)
        x0 = np.hstack([uv0, np.ones((len(uv0), 1))]) @ Ki.T @ R_c1_c0.T
        x1 = np.hstack([uv1, np.ones((len(uv1), 1))]) @ Ki.T
        self.samples.append(_FlowSample(t_ns, x1, x0[:, :2] / x0[:, 2:3], dt_s,
                                        np.asarray(pim_since_t0.deltaRij().matrix()),
                                        np.asarray(pim_since_t0.deltaVij()), np.asarray(pim_since_t0.deltaPij())))

    def solve(self, down_b0: F64) -> tuple[F64, F64, float, float] | None:
        """``(v0, g, h0, sigma_h0)`` in b0 at the window start (``t0_ns``), or None when not observable yet.

        ``down_b0``: a first guess of the down direction in b0 (from :func:`initialise`)."""
        if len(self.samples) < 10 or self.t0_ns is None:
            return None
        t0 = self.t0_ns
        d = np.asarray(down_b0, float) / np.linalg.norm(down_b0)
        sol = None
        for _ in range(4):
            rows, rhs = [], []
            t_prev, a_prev = 0.0, np.zeros(3)
            for s in self.samples:
                t = (s.t_ns - t0) * 1e-9
                tp, ap = t_prev, a_prev
                t_prev, a_prev = t, s.alpha
                if t - tp > 1.5 * s.dt_s:  # a sample was skipped: no displacement over this frame pair
                    continue
                R_c_b0 = self.R_cb @ s.R_b0_bj.T
                down_c = R_c_b0 @ d
                along = s.x1 @ down_c
                ok = along > 0.2
                if ok.sum() < 8:
                    continue
                # per point: -(x1 - x0r) / (along dt) = (D_xy - D_z x0r) / h, D = displacement / dt (camera)
                mi = -(s.x1[ok, :2] - s.x0r[ok]) / (along[ok, None] * s.dt_s)
                G = np.zeros((2 * ok.sum(), 3))
                G[0::2, 0] = 1.0
                G[1::2, 1] = 1.0
                G[0::2, 2] = -s.x0r[ok, 0]
                G[1::2, 2] = -s.x0r[ok, 1]
                u, *_ = np.linalg.lstsq(G, mi.reshape(-1), rcond=None)  # camera velocity over height
                tm = 0.5 * (t + tp)
                # unknowns divided by h0 (see the class docstring): the measured u stands alone on the right
                A = np.zeros((3, 7))
                A[:, 0:3] = R_c_b0 + np.outer(u, d) * t
                A[:, 3:6] = R_c_b0 * tm + np.outer(u, d) * (0.5 * t * t)
                A[:, 6] = R_c_b0 @ (s.alpha - ap) / (t - tp) + u * (d @ s.alpha)
                rows.append(A)
                rhs.append(u)
            if len(rows) < 10:
                return None
            # d . gamma = |g| kappa, weighted like a few hundred flow rows
            A = np.vstack(rows + [np.concatenate([np.zeros(3), d * 10.0, [-9.80665 * 10.0]])[None]])
            b = np.concatenate(rhs + [np.zeros(1)])
            sol, *_ = np.linalg.lstsq(A, b, rcond=None)
            if not sol[6] > 0:
                return None
            d = sol[3:6] / np.linalg.norm(sol[3:6])
        assert sol is not None
        res = A @ sol - b
        dof = max(len(b) - 7, 1)
        s2 = float(res @ res) / dof
        try:
            cov = s2 * np.linalg.inv(A.T @ A)
        except np.linalg.LinAlgError:
            return None
        kappa, sig_k = float(sol[6]), float(np.sqrt(max(cov[6, 6], 0.0)))
        if not kappa > 0:
            return None
        h0, sig_h = 1.0 / kappa, sig_k / kappa**2
        g = sol[3:6] / kappa
        self.last = (h0, sig_h, float(np.linalg.norm(g)), sol[0:3] / kappa)  # for diagnostics
        t_last = self.samples[-1].t_ns
        self.history.append((t_last, h0))
        if not (2.0 < h0 < 2000.0) or sig_h > self.min_rel_sigma_h * h0 or abs(np.linalg.norm(g) - 9.80665) > 0.5:
            return None
        # The residual-based sigma assumes independent rows; the flow of tracked points and the IMU increments
        # are correlated from frame to frame, and it was measured 10x too small (74 +- 2 m for 49 m, 2 s into a
        # steady turn). So the height must also have held still, within the same relative bound, while the
        # window grew by stable_s: a weakly excited window's solution wanders as samples arrive.
        recent = [h for t, h in self.history if t >= t_last - self.stable_s * 1e9]
        if (t_last - self.history[0][0]) * 1e-9 < self.stable_s or \
                max(abs(h - h0) for h in recent) > self.min_rel_sigma_h * h0:
            return None
        return sol[0:3] / kappa, g, h0, sig_h

    def full(self) -> bool:
        """True once the window spans ``window_s``: the caller then starts a new window."""
        return self.t0_ns is not None and bool(self.samples) and \
            (self.samples[-1].t_ns - self.t0_ns) * 1e-9 > self.window_s
