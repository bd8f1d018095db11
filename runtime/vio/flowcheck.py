"""The metric check of the VIO's scale: the ground's image motion over a baseline of frames, scaled by the height.

With a rangefinder (or a barometer height over ground) the scale is observable from the first frames, without the
window's landmarks or the accelerometer: over a baseline of ``baseline_s`` the tracked ground points move by the
ground-plane homography of the camera's translation, which :func:`runtime.vio.initialise.velocity_from_flow`
solves in metres from the height (:class:`FlowMetric`). :class:`ScaleGate` compares that displacement with the
VIO's own over the same frames, in the odometry frame, and says whether they agree within what their measured
noise explains.

Why a baseline of frames, not one frame pair: the de-rotation of the flow rests on the gyro, and a camera-IMU timing
error of a few milliseconds on a vibrating airframe leaves an attitude error of a milliradian or two at every frame
whatever the baseline. Measured on the independent flights (consumer IMU, 0.45 rad/s vibration at 17 Hz): the
de-rotated flow of one 50 ms frame pair at hover is +-0.4 px, i.e. +-2 m/s at 70 m; over 0.5 s the same attitude
error is a tenth of that in velocity.

The noise is measured, not assumed: the scatter of the difference (VIO minus flow) about a straight line over the
gate's window (the flow metric's own noise and the VIO's: a noisier camera or IMU raises it at once, while a
diverging window's growing error is a trend and does not) and the spread of the height the rangefinder saw over the
window (its noise and the relief under the footprint, which the flat-ground metric does not model), with floors
(``GateConf``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from runtime.vio.conf import GateConf
from runtime.vio.frontend import FrameTracks
from runtime.vio.initialise import velocity_from_flow

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class _Frame:
    t_ns: int
    ids: NDArray[np.int64]
    uv: F64
    p_odom: F64  # the VIO's position then
    agl_m: float | None  # height over ground (range along the vertical, or the barometer's)
    agl_rel_sigma: float  # its systematic relative uncertainty (0 for a range, whose spread the window measures)


@dataclass(frozen=True)
class FlowSample:
    """One baseline: the displacement (odom frame, horizontal, m) from the flow and the height, and the VIO's."""

    t0_ns: int
    t1_ns: int
    d_flow: F64
    d_vio: F64
    agl_m: float
    agl_rel_sigma: float = 0.0

    @property
    def dt_s(self) -> float:
        return (self.t1_ns - self.t0_ns) * 1e-9


@dataclass(frozen=True)
class GateResult:
    """The check over the window: ``z`` the disagreement in its measured sigmas, ``observable`` whether the
    window's motion resolves the scale to ``GateConf.max_rel_sigma``."""

    scale: float  # the VIO's displacement over the flow's, along the flow
    rel_sigma: float  # sigma of that ratio (measured, with the height's systematic part), inf at rest
    z: float  # |VIO - flow| over its sigma
    speed_mps: float  # the flow's mean speed over the window
    sigma_m: float  # the measured sigma of the window's mean difference (m)
    observable: bool
    n: int
    err_mps: float = math.nan  # |VIO - flow|, the window's mean velocity difference
    max_z: float = 3.0

    @property
    def consistent(self) -> bool:
        return self.z <= self.max_z


class FlowMetric:
    """The recent frames of a started window; :meth:`add` returns the baseline ending at the new frame."""

    def __init__(self, conf: GateConf, K: F64, R_body_cam: F64) -> None:
        self.conf = conf
        self.K = K
        self.R_body_cam = R_body_cam
        self._frames: deque[_Frame] = deque()

    def clear(self) -> None:
        self._frames.clear()

    def add(self, tracks: FrameTracks, T_odom_body: F64, agl: tuple[float, float] | None,
            rotation: object) -> FlowSample | None:
        """``agl``: the height over ground and its systematic relative sigma (None: none now); ``rotation(t0_ns,
        t1_ns)``: the camera rotation ``R_c1_c0`` between two frames from the gyro."""
        h, rel = agl if agl is not None else (None, 0.0)
        cur = _Frame(tracks.t_ns, tracks.ids, tracks.uv, np.asarray(T_odom_body[:3, 3], float).copy(), h, rel)
        horizon = int(2 * self.conf.baseline_s * 1e9)
        while self._frames and cur.t_ns - self._frames[0].t_ns > horizon:
            self._frames.popleft()
        sample = self._sample(cur, T_odom_body, rotation)
        self._frames.append(cur)
        return sample

    def _sample(self, cur: _Frame, T_odom_body: F64, rotation: object) -> FlowSample | None:
        if cur.agl_m is None or cur.agl_m <= 1.0:
            return None
        target = cur.t_ns - int(self.conf.baseline_s * 1e9)
        # the newest frame at least a baseline back that still shares enough tracks (else the oldest that does)
        best = None
        for f in self._frames:
            _, i0, i1 = np.intersect1d(f.ids, cur.ids, return_indices=True)
            if len(i0) < 8:
                continue
            if best is None or f.t_ns <= target:
                best = (f, i0, i1)
        if best is None:
            return None
        f, i0, i1 = best
        dt = (cur.t_ns - f.t_ns) * 1e-9
        if dt < 0.5 * self.conf.baseline_s:
            return None
        R_c1_c0 = rotation(f.t_ns, cur.t_ns)  # type: ignore[operator]
        R_odom_cam = T_odom_body[:3, :3] @ self.R_body_cam
        v = velocity_from_flow(f.uv[i0], cur.uv[i1], self.K, R_c1_c0, dt, cur.agl_m, R_odom_cam)
        if v is None:
            return None
        return FlowSample(f.t_ns, cur.t_ns, np.asarray(v[:2] * dt), (cur.p_odom - f.p_odom)[:2], float(cur.agl_m),
                          cur.agl_rel_sigma)


class ScaleGate:
    """The window's flow samples and the decision of :meth:`evaluate`."""

    def __init__(self, conf: GateConf) -> None:
        self.conf = conf
        self.samples: deque[FlowSample] = deque()
        # the flow velocity's measured noise per axis and baseline (m/s), from the last evaluated window; before
        # any, a conservative 1 m/s (twice the worst measured, see the module docstring)
        self.noise_mps = 1.0

    def clear(self) -> None:
        self.samples.clear()

    def add(self, s: FlowSample) -> None:
        self.samples.append(s)
        while self.samples and (s.t1_ns - self.samples[0].t1_ns) * 1e-9 > self.conf.window_s:
            self.samples.popleft()

    def latest_velocity(self, after_ns: int = 0) -> tuple[F64, float] | None:
        """The newest flow sample starting after ``after_ns`` as a velocity (m/s) and its duration."""
        for s in reversed(self.samples):
            if s.t0_ns > after_ns:
                return s.d_flow / s.dt_s, s.dt_s
        return None

    @staticmethod
    def _scatter(ss: list[FlowSample], x: F64) -> float:
        """The scatter (both axes, m/s) of ``x`` about a straight line in time over the window."""
        tm = np.array([0.5 * (s.t0_ns + s.t1_ns) for s in ss]) * 1e-9
        A = np.column_stack([np.ones(len(ss)), tm - tm.mean()])
        coef, *_ = np.linalg.lstsq(A, x, rcond=None)
        res = x - A @ coef
        return float(np.sqrt(np.sum(res**2) / max(len(ss) - 2, 1)))

    def velocity_now(self, t_ns: int) -> tuple[F64, float]:
        """The flow velocity at ``t_ns`` from a straight-line fit over the window (an accelerating start lags the
        window's mean by half its span) and its sigma: twice the mean's at the end of the fit."""
        ss = list(self.samples)
        tm = np.array([0.5 * (s.t0_ns + s.t1_ns) - t_ns for s in ss]) * 1e-9
        vf = np.array([s.d_flow / s.dt_s for s in ss])
        A = np.column_stack([np.ones(len(ss)), tm])
        coef, *_ = np.linalg.lstsq(A, vf, rcond=None)
        n_eff = max(1.0, (ss[-1].t1_ns - ss[0].t0_ns) * 1e-9 / self.conf.baseline_s)
        res = vf - A @ coef
        sigma = 2.0 * float(np.sqrt(np.sum(res.var(axis=0)) / 2)) / math.sqrt(n_eff) if len(ss) > 2 else self.noise_mps
        return np.asarray(coef[0], float), sigma

    def evaluate(self) -> GateResult | None:
        """None until the window spans ``window_s`` with ``min_samples``."""
        c, ss = self.conf, list(self.samples)
        if len(ss) < c.min_samples or (ss[-1].t1_ns - ss[0].t1_ns) * 1e-9 < 0.75 * c.window_s:
            return None
        # as velocities (m/s) over each sample's own baseline: baselines differ a little from frame to frame
        vf = np.array([s.d_flow / s.dt_s for s in ss])
        e = np.array([(s.d_vio - s.d_flow) / s.dt_s for s in ss])
        agl = np.array([s.agl_m for s in ss])
        # overlapping baselines: about one independent sample per baseline of the window
        n_eff = max(1.0, (ss[-1].t1_ns - ss[0].t0_ns) * 1e-9 / c.baseline_s)
        e_mean, v_mean = e.mean(axis=0), vf.mean(axis=0)
        speed = float(np.linalg.norm(v_mean))
        # the noise of the difference about its trend: the flow's and the VIO's own, but not a drift of the
        # difference, which is what the gate tests (a diverging window's growing error must not widen its own gate)
        scatter = self._scatter(ss, e)
        self.noise_mps = self._scatter(ss, vf) / math.sqrt(2.0)
        rel_h = float(agl.std() / agl.mean())
        # the random part (what more motion resolves) decides observability; a barometer's height over ground has a
        # systematic part too (the terrain against the take-off point), which only widens the gate
        random = max(math.sqrt(scatter**2 / n_eff + (max(rel_h, c.min_rel_sigma) * speed) ** 2), c.min_sigma_mps)
        rel_sys = float(np.mean([s.agl_rel_sigma for s in ss]))
        sigma = math.sqrt(random**2 + (rel_sys * speed) ** 2)
        z = float(np.linalg.norm(e_mean)) / sigma
        scale = 1.0 + float(e_mean @ v_mean) / speed**2 if speed > 0 else math.nan
        rel = sigma / speed if speed > 0 else math.inf
        observable = speed > 0 and random / speed <= c.max_rel_sigma
        return GateResult(scale, rel, z, speed, sigma, observable, len(ss), float(np.linalg.norm(e_mean)), c.max_z)
