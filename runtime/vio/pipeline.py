"""The VIO estimator: feed IMU samples and camera frames in time order, get one estimate per frame.

State machine (reported in :class:`runtime.types.VioStatus`):

- ``INITIALISING`` until the IMU has covered the alignment window, the window holds a few keyframes and,
  with a height to measure it against (rangefinder, else barometer over ground), its scale agrees with the
  flow's metric displacement (:mod:`runtime.vio.flowcheck`): a window whose scale disagrees beyond the measured
  noise starts again from the measured velocity instead of passing; at rest the scale is not observed and the
  first start waits for motion. The output pose is the gravity-aligned attitude at the origin until the start.
- ``TRACKING`` while the frame is tracked and the last keyframe had visual factors.
- ``DEGRADED`` when vision is missing (textureless, blurred, dropped frames: the window carries on with
  IMU factors and the altitude factor only, so the covariance grows), after an IMU gap, or for a
  frame whose timestamp is a duplicate or out of order (it repeats the last estimate); and when a window failed
  on an IMU shock (samples at the chip's full-scale range: a bump, a crash stop): a new window starts at the
  last pose once the IMU is clear of it, without a reset, and reports tracking once the flow check agrees; and
  while the estimate is an IMU prediction across such samples, until a keyframe after them is smoothed.
- ``RESET`` on the frame where the estimator restarted: after an implausible state or a failed
  optimisation, a long IMU gap, or ``max_degraded_s`` of IMU-only propagation. The restart keeps
  the last good pose (the odometry frame stays continuous) with a broad velocity prior.

Where the back end runs (``BackendConf.placement``): ``INLINE``, a keyframe's frame waits for the smoother and
reports its smoothed state. ``PROCESS`` (``foundloc run``; :mod:`runtime.vio.remote`): once the window's scale has
passed the flow check, a keyframe's frame sends the keyframe to the back end's process and reports the IMU
prediction from the keyframe before; the smoothed state is taken at the next keyframe (waiting for it only when
the machine is slower than a keyframe interval, counted in ``VioStats.backend_waits``), so a replay's output does
not depend on the machine's timing. Paced or live (``WhenBusy.DEFER``), a keyframe whose previous update is not
back yet moves to the next frames instead, for at most ``defer_max_s`` (counted in ``VioStats.backend_deferred``):
a machine that falls behind postpones keyframes, never frames. Until the check passes (the start of a window) the
keyframe is waited for as inline: the check needs the smoothed states.

The output is never NaN: every estimate is checked before it is returned.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import gtsam
import numpy as np
from numpy.typing import NDArray

from runtime.camera import PinholeRadTan
from runtime.frames import make_T
from runtime.timing import StageClock
from runtime.types import Keyframe, VioEstimate, VioStatus
from runtime.vio.backend import Backend, BackendError, InconsistentStateError, KfState
from runtime.vio.conf import Placement, VioConf, WhenBusy
from runtime.vio.flowcheck import FlowMetric, GateResult, ScaleGate
from runtime.vio.frontend import FrameTracks, Frontend
from runtime.vio.imu import ImuBuffer, preintegration_params
from runtime.vio.initialise import FlowAlignment, R_from_gravity, initialise, velocity_from_flow
from runtime.vio.remote import RemoteBackend

F64 = NDArray[np.float64]


@dataclass
class VioStats:
    frames: int = 0
    keyframes: int = 0
    resets: int = 0
    degraded_frames: int = 0
    dropped_frames: int = 0
    reinits: int = 0  # windows started again before tracking because the flow check refused their scale
    shocks: int = 0  # windows that failed on IMU samples at the full-scale range and started again without a reset
    reasons: list[str] = field(default_factory=list)
    # the flow check when the estimator first reported tracking (None: it never did, or had no height)
    first_pass: GateResult | None = None
    gate_log: list[tuple[int, GateResult]] = field(default_factory=list)
    backend_waits: int = 0  # keyframes whose frame waited for the previous keyframe's update (process placement)
    backend_deferred: int = 0  # keyframes moved to a later frame while the back end was busy (WhenBusy.DEFER)


@dataclass
class _Submitted:
    """A keyframe in the back end process whose state is taken at the next keyframe (``Placement.PROCESS``)."""

    t_ns: int
    image: NDArray[np.uint8]
    index: int  # its index in the window
    frames: list[int] = field(default_factory=list)  # the frames since: the IMU is integrated from it frame by frame



class VioEstimator:
    def __init__(self, camera: PinholeRadTan, conf: VioConf | None = None) -> None:
        self.camera = camera
        self.conf = conf or VioConf()
        self.frontend = Frontend(camera, self.conf.frontend)
        self.imu = ImuBuffer()
        self.pim_params = preintegration_params(self.conf.imu)
        self.backend: Backend | RemoteBackend
        if self.conf.backend.placement is Placement.PROCESS:
            self.backend = RemoteBackend(camera, self.conf)
        else:
            self.backend = Backend(camera, self.conf, self.pim_params)
        self._submitted: _Submitted | None = None
        self._deferred_since: int | None = None  # the frame a keyframe came due while the back end was busy
        self.R_body_cam = camera.T_body_cam_matrix[:3, :3]
        self.stats = VioStats()
        # this frame's time per stage: front end (tracking), back end (smoother, keyframes only)
        self.clock = StageClock()
        self._range: tuple[int, float] | None = None
        self._baro: tuple[int, float] | None = None
        self._baro0: float | None = None
        self._last_frame_t: int | None = None
        self._last: VioEstimate | None = None
        self._last_kf: KfState | None = None
        self._pim: gtsam.PreintegratedCombinedMeasurements | None = None
        self._degraded_since: int | None = None
        self._prev_tracks: FrameTracks | None = None
        # pose, velocity (None: not to be trusted), gyro bias after a reset
        self._resume: tuple[F64, F64 | None, F64, F64 | None] | None = None  # ... and the learned accelerometer bias
        self._last_kf_image: NDArray[np.uint8] | None = None
        self._align: FlowAlignment | None = None
        self._reset_times: list[int] = []
        self._align_pim: gtsam.PreintegratedImuMeasurements | None = None
        self._align_down: F64 | None = None
        self._flow = FlowMetric(self.conf.gate, camera.K, self.R_body_cam)
        self._gate = ScaleGate(self.conf.gate)
        self._confirmed = False  # the flow check passed since the window started
        self._after_shock = False  # re-armed by a shock: agreement at rest suffices, the status is DEGRADED
        self._gate_fails = 0
        self._shock_end: int | None = None  # the last clipped IMU sample (ImuBuffer.saturated)

    def close(self) -> None:
        """Stop the back end's process, if it has one (idempotent)."""
        if isinstance(self.backend, RemoteBackend):
            self.backend.close()

    @property
    def keyframe_state(self) -> KfState | None:
        """The smoothed state of the last keyframe once the estimator has started (None before): what an
        IMU-only prediction between frames starts from (:class:`runtime.vio.predict.ImuPredictor`)."""
        return self._last_kf if self.backend.started else None

    # --- inputs --------------------------------------------------------------------------------------
    def feed_imu(self, t_ns: int, gyro: F64, acc: F64) -> None:
        self.imu.add(int(t_ns), gyro, acc)

    def feed_range(self, t_ns: int, range_m: float) -> None:
        if self.conf.use_range and math.isfinite(range_m) and range_m > 0:
            self._range = (int(t_ns), float(range_m))

    def feed_baro(self, t_ns: int, altitude_m: float) -> None:
        if self.conf.use_baro and math.isfinite(altitude_m):
            self._baro = (int(t_ns), float(altitude_m))

    def _recent(self, s: tuple[int, float] | None, t_ns: int) -> float | None:
        return s[1] if s is not None and abs(t_ns - s[0]) < 0.25e9 else None

    # --- outputs -------------------------------------------------------------------------------------
    @property
    def last_keyframe(self) -> Keyframe | None:
        """The latest keyframe with its image, for VPR (None before the first)."""
        if self._last_kf is None or self._last_kf_image is None:
            return None
        rng = self._recent(self._range, self._last_kf.t_ns)
        # the rangefinder looks along body -z: its vertical component is the height over flat ground
        agl = rng * float(self._last_kf.T_odom_body[2, 2]) if rng is not None else None
        if agl is None and self.backend.started and self.backend.z_ground is not None:
            agl = float(self._last_kf.T_odom_body[2, 3] - self.backend.z_ground)
        return Keyframe(self._last_kf.t_ns, self._last_kf_image, self._last_kf.T_odom_body, agl, None)

    def _estimate(self, t_ns: int, T: F64, v: F64, cov: F64, status: VioStatus, is_kf: bool) -> VioEstimate:
        if not (np.isfinite(T).all() and np.isfinite(v).all() and np.isfinite(cov).all()):
            raise BackendError("non-finite estimate")
        if status is VioStatus.DEGRADED:
            self.stats.degraded_frames += 1
        est = VioEstimate(int(t_ns), T, v, cov, status, is_kf)
        self._last = est
        return est

    def _hold(self, t_ns: int, why: str) -> VioEstimate:
        self.stats.dropped_frames += 1
        self.stats.reasons.append(f"{t_ns}: {why}")
        if self._last is None:
            return VioEstimate(int(t_ns), np.eye(4), np.zeros(3), np.eye(6) * 1e6, VioStatus.INITIALISING, False)
        last = self._last
        return VioEstimate(int(t_ns), last.T_odom_body, last.v_odom, last.cov_pose, VioStatus.DEGRADED, False)

    def feed(self, kind: str, t_ns: int, payload: Any) -> VioEstimate | None:
        """One event of a time-ordered stream (:func:`flight_events`): ``kind`` ``"imu"`` (payload
        ``(gyro, acc)``), ``"range"``, ``"baro"`` (a float) or ``"frame"`` (an image, the only kind that
        returns an estimate)."""
        if kind == "imu":
            self.feed_imu(t_ns, payload[0], payload[1])
        elif kind == "range":
            self.feed_range(t_ns, float(payload))
        elif kind == "baro":
            self.feed_baro(t_ns, float(payload))
        elif kind == "frame":
            return self.feed_frame(t_ns, payload)
        return None

    # --- main entry ----------------------------------------------------------------------------------
    def feed_frame(self, t_ns: int, image: NDArray[np.uint8]) -> VioEstimate:
        t_ns = int(t_ns)
        if self._last_frame_t is not None and t_ns <= self._last_frame_t:
            return self._hold(t_ns, "duplicate or out-of-order frame timestamp")
        self.stats.frames += 1
        self.clock.clear()
        try:
            return self._process(t_ns, image)
        except BackendError as exc:
            if self._shock_end is not None and t_ns - self._shock_end < self.conf.imu.shock_window_s * 1e9:
                return self._bridge_shock(t_ns, str(exc))
            return self._reset(t_ns, image, str(exc), trust_velocity=not isinstance(exc, InconsistentStateError))

    def _reset(self, t_ns: int, image: NDArray[np.uint8], why: str, trust_velocity: bool = True) -> VioEstimate:
        """Restart the window. A *soft* restart (the first within ``soft_reset_window_s``) keeps the tracks
        and starts a new window at the last estimate with broadened priors; repeated failures fall back
        to a full re-initialisation (frontend too), still continuous in the odometry frame. A window that
        contradicted its images (``trust_velocity`` False) gets the full re-initialisation at once, which
        measures the velocity again (from the flow and the range or barometer) instead of taking the wrong one."""
        self.stats.resets += 1
        self.stats.reasons.append(f"{t_ns}: reset: {why.strip().splitlines()[0]}")
        self._drop_submitted()
        self._after_shock = False
        last, kf = self._last, self._last_kf
        self._pim = None
        self._degraded_since = None
        self._last_frame_t = t_ns
        recent = [t for t in self._reset_times if t_ns - t < self.conf.soft_reset_window_s * 1e9]
        self._reset_times = recent + [t_ns]
        T = last.T_odom_body if last is not None else np.eye(4)
        v = last.v_odom if last is not None else np.zeros(3)
        if last is not None and kf is not None and self._prev_tracks is not None and len(recent) == 0 \
                and trust_velocity and np.isfinite(T).all() and np.isfinite(v).all():
            z_ground = self.backend.z_ground
            try:
                new_kf = self.backend.start(t_ns, T, v, 1.0, 0.02, kf.bias_gyro, z_ground, 1e-3, 1e-3,
                                            1.0 if self.backend.ground_chain else None,
                                            bias_acc=self._learned_acc_bias(kf))
                self.backend.add_initial_tracks(self._prev_tracks)
                self._last_kf = new_kf
                self._arm_gate(after_shock=False)
                self._pim = gtsam.PreintegratedCombinedMeasurements(
                    self.pim_params, gtsam.imuBias.ConstantBias(new_kf.bias_acc, new_kf.bias_gyro))
                return VioEstimate(t_ns, T, v, np.diag([1e-2] * 3 + [1.0] * 3), VioStatus.RESET, False)
            except BackendError:
                pass
        if last is not None and kf is not None:
            self._resume = (T, v if trust_velocity else None, kf.bias_gyro, self._learned_acc_bias(kf))
        self.backend.started = False
        self.frontend.reset()
        return VioEstimate(t_ns, T, v, np.eye(6) * 1e2, VioStatus.RESET, False)

    def _learned_acc_bias(self, kf: KfState) -> F64 | None:
        """The accelerometer bias the failed window had learned, to restart from, when it is plausible (within 3
        sigmas of the bias prior on every axis); None: restart from the calibration's (or zero).

        Why: without a calibration (the usual real flight) the prior is zero with a consumer chip's spread, and the
        window learns the bias from the data over its first turns; a restart that went back to zero would throw
        that away and let the bias absorb scale again while the new window relearns it."""
        mean, sigma = self.conf.imu.acc_bias_prior()
        b = np.asarray(kf.bias_acc, float)
        if not np.isfinite(b).all() or np.abs(b - np.asarray(mean)).max() > 3.0 * sigma:
            return None
        return b

    def _cam_rotation(self, t0: int, t1: int) -> F64:
        bg = self._last_kf.bias_gyro if self._last_kf is not None else np.zeros(3)
        R_b0_b1 = self.imu.rotation(t0, t1, bg)
        R_c0_c1 = self.R_body_cam.T @ R_b0_b1 @ self.R_body_cam
        return np.asarray(R_c0_c1.T)

    def _process(self, t_ns: int, image: NDArray[np.uint8]) -> VioEstimate:
        c = self.conf
        t_prev = self._last_frame_t
        gap = self.imu.max_gap_s(t_prev, t_ns) if t_prev is not None else 0.0
        R_cur_prev = self._cam_rotation(t_prev, t_ns) if t_prev is not None else None
        if self.backend.started and gap > c.imu.max_gap_s:
            raise BackendError(f"IMU gap of {gap:.2f} s")
        with self.clock("frontend"):
            tracks = self.frontend.process(t_ns, image, R_cur_prev)
        self._last_frame_t = t_ns
        if not self.backend.started:
            self._shock(t_prev, t_ns)
            est = self._try_start(t_ns, tracks, R_cur_prev, t_prev)
            self._prev_tracks = tracks
            if est is not None:
                self._last_kf_image = image
                return est
            if self._after_shock:
                return self._held_estimate(t_ns)
            return self._estimate(t_ns, np.eye(4), np.zeros(3), np.eye(6) * 1e6, VioStatus.INITIALISING, False)
        assert self._pim is not None and t_prev is not None and self._last_kf is not None
        self._shock(t_prev, t_ns)
        self.imu.integrate(self._pim, t_prev, t_ns)
        if self._submitted is not None:
            self._submitted.frames.append(t_ns)
        vision_ok = not tracks.textureless
        # since the last keyframe given to the back end (with a process, its state may not be back yet)
        t_kf = self._submitted.t_ns if self._submitted is not None else self._last_kf.t_ns
        dt_kf = (t_ns - t_kf) * 1e-9
        degraded = (not vision_ok) or gap > c.imu.gap_s
        if degraded:
            self._degraded_since = self._degraded_since or t_ns
            if (t_ns - self._degraded_since) * 1e-9 > c.max_degraded_s:
                raise BackendError(f"vision missing for more than {c.max_degraded_s} s")
        elif self._last_kf.n_visual > 0:
            self._degraded_since = None
        # the frontend keeps its own keyframe clock (it restarts with the tracks); the backend needs an IMU
        # interval of at least kf_min_dt_s too: a bias random walk over a few samples is a near-rigid link
        is_kf = (tracks.is_keyframe and vision_ok and dt_kf >= c.frontend.kf_min_dt_s) \
            or dt_kf >= max(c.frontend.kf_max_dt_s, 0.2) or self._deferred_since is not None
        self._prev_tracks = tracks
        if is_kf and self._submitted is not None and self._postpone(t_ns):
            is_kf = False
        elif is_kf:
            self._deferred_since = None
            if self._submitted is not None:
                self._take_submitted()
        if not is_kf:  # between keyframes: IMU prediction from the last keyframe
            T, v, cov = self._predicted()
            if vision_ok:
                self._observe(tracks, T, t_ns)
            return self._estimate(t_ns, T, v, cov, self._status(self._last_kf, degraded), False)
        rng = self._recent(self._range, t_ns)
        baro = self._recent(self._baro, t_ns)
        baro_z = baro - self._baro0 if baro is not None and self._baro0 is not None else None
        if isinstance(self.backend, RemoteBackend) and self._confirmed and not self._after_shock:
            with self.clock("backend.submit"):
                self.backend.submit_keyframe(t_ns, self._pim, tracks if vision_ok else None, rng, baro_z)
            return self._submitted_keyframe(t_ns, image, degraded)
        # inline, or a window whose scale the flow check has not passed yet: the check needs the smoothed states
        # (predictions from the keyframe before, early in a window, hid the motion that makes the scale observable
        # for two more seconds on a 10 Hz flight); that is the start of a window only
        kf = self._smooth(t_ns, tracks if vision_ok else None, rng, baro_z)
        self._keyframe_done(kf, image, [])
        self.stats.keyframes += 1
        if vision_ok:
            self._observe(tracks, kf.T_odom_body, t_ns)
        kf = self._last_kf = self._gate_step(t_ns, kf, tracks)  # a window started again is the prediction's base
        return self._estimate(t_ns, kf.T_odom_body, kf.v_odom, kf.cov_pose, self._status(kf, degraded), True)

    def _predicted(self) -> tuple[F64, F64, F64]:
        """Pose, velocity and pose covariance now: the last keyframe's state carried on by the IMU integrated since."""
        kf = self._last_kf
        assert kf is not None and self._pim is not None
        nav = self._pim.predict(gtsam.NavState(gtsam.Pose3(kf.T_odom_body), kf.v_odom),
                                gtsam.imuBias.ConstantBias(kf.bias_acc, kf.bias_gyro))
        R = kf.T_odom_body[:3, :3]
        J = np.zeros((6, 6))
        J[:3, :3] = R
        J[3:, 3:] = R
        cov = kf.cov_pose + J @ np.asarray(self._pim.preintMeasCov())[:6, :6] @ J.T
        return nav.pose().matrix(), np.asarray(nav.velocity()), cov

    def _submitted_keyframe(self, t_ns: int, image: NDArray[np.uint8], degraded: bool) -> VioEstimate:
        """A keyframe just sent to the back end process: its frame reports the IMU prediction."""
        assert self._last_kf is not None
        self._submitted = _Submitted(t_ns, image, self._last_kf.index + 1)
        self.stats.keyframes += 1
        T, v, cov = self._predicted()
        return self._estimate(t_ns, T, v, cov, self._status(self._last_kf, degraded), True)

    def _smooth(self, t_ns: int, tracks: FrameTracks | None, rng: float | None, baro_z: float | None) -> KfState:
        """The back end's update of a keyframe, waited for."""
        assert self._pim is not None
        if not isinstance(self.backend, RemoteBackend):
            with self.clock("backend"):
                return self.backend.add_keyframe(t_ns, self._pim, tracks, rng, baro_z)
        pim, backend = self._pim, self.backend
        return self._waited(lambda: backend.add_keyframe(t_ns, pim, tracks, rng, baro_z), "backend.window")

    def _waited(self, call: Callable[[], KfState], stage: str) -> KfState:
        """A keyframe's state from the back end process, waited for; its stage time is the child's own."""
        assert isinstance(self.backend, RemoteBackend)
        with self.clock(stage):
            kf = call()
        self.clock.add("backend", self.backend.last_cpu_s, self.backend.last_wall_s)
        return kf

    def _keyframe_done(self, kf: KfState, image: NDArray[np.uint8], frames: list[int]) -> None:
        """A keyframe's smoothed state from the back end: the new base of the IMU prediction, integrated from it
        through ``frames`` (those since it, the last the one being processed) in the same pieces as inline, so that
        the next keyframe's preintegration is the inline one to the bit."""
        self._last_kf = kf
        self._last_kf_image = image
        self._pim = gtsam.PreintegratedCombinedMeasurements(
            self.pim_params, gtsam.imuBias.ConstantBias(kf.bias_acc, kf.bias_gyro))
        t0 = kf.t_ns
        for t1 in frames:
            self.imu.integrate(self._pim, t0, t1)
            t0 = t1

    def _postpone(self, t_ns: int) -> bool:
        """Whether a keyframe due now moves to a later frame: the back end is still updating the one before and the
        estimator defers (``WhenBusy.DEFER``), for at most ``defer_max_s`` since it came due."""
        b = self.conf.backend
        if b.when_busy is not WhenBusy.DEFER or b.defer_max_s <= 0 or not isinstance(self.backend, RemoteBackend) \
                or self.backend.ready() or self._clipped_since(self._last_kf):
            return False  # after clipped samples the back end's answer says whether the window took them: wait
        if self._deferred_since is None:
            self._deferred_since = t_ns
            self.stats.backend_deferred += 1
        return (t_ns - self._deferred_since) * 1e-9 < b.defer_max_s

    def _drop_submitted(self) -> None:
        """The window is given up or started again: the keyframe in the back end, and one deferred, are of no use."""
        self._submitted = None
        self._deferred_since = None

    def _take_submitted(self) -> None:
        """The state of the keyframe in the back end process, before the next one is submitted (waits for it if it
        is not ready: counted). Taking it at a keyframe, not when it happens to be ready, keeps a replay's output
        independent of the machine's timing."""
        assert isinstance(self.backend, RemoteBackend) and self._submitted is not None
        sub, self._submitted = self._submitted, None
        if not self.backend.ready():
            self.stats.backend_waits += 1
        self._keyframe_done(self._waited(self.backend.collect, "backend.wait"), sub.image, sub.frames)

    def _clipped_since(self, kf: KfState | None) -> bool:
        """Whether IMU samples at the full-scale range came after keyframe ``kf``: a prediction from it integrates
        samples that are no measurement (at the independent flights' hard stop, 300 m/s^2 for a sample)."""
        return kf is not None and self._shock_end is not None and self._shock_end > kf.t_ns

    def _status(self, kf: KfState, degraded: bool) -> VioStatus:
        index = self._submitted.index if self._submitted is not None else kf.index  # the newest keyframe's
        if index < 3:
            return VioStatus.DEGRADED if self._after_shock else VioStatus.INITIALISING
        if not self._confirmed:
            return VioStatus.DEGRADED if self._after_shock else VioStatus.INITIALISING
        if degraded or kf.n_visual == 0 or self._clipped_since(kf):
            return VioStatus.DEGRADED
        return VioStatus.TRACKING

    # --- the flow check of the scale (runtime.vio.flowcheck) and IMU shocks ----------------------------------
    def _arm_gate(self, after_shock: bool) -> None:
        """A new window (or one whose velocity a shock made unknown) must pass the flow check before tracking."""
        self._flow.clear()
        self._gate.clear()
        self._gate_fails = 0
        self._confirmed = not self.conf.gate.enabled
        self._after_shock = after_shock

    def _height(self, t_ns: int, T: F64) -> tuple[float, float] | None:
        """Height over ground for the flow metric and its systematic relative sigma: the range along the vertical
        (its spread is measured over the gate's window), else the barometer over ground (``InitConf``)."""
        rng = self._recent(self._range, t_ns)
        if rng is not None:
            return rng * float(T[2, 2]), 0.0
        baro = self._recent(self._baro, t_ns)
        if baro is not None and self.conf.init.baro_agl and baro - self.conf.init.baro_ground_m > 2.0:
            return baro - self.conf.init.baro_ground_m, self.conf.init.baro_agl_rel_sigma
        return None

    def _observe(self, tracks: FrameTracks, T: F64, t_ns: int) -> None:
        if self._confirmed and not self._after_shock:
            return
        sample = self._flow.add(tracks, T, self._height(t_ns, T), self._cam_rotation)
        if sample is not None:
            self._gate.add(sample)

    def _gate_step(self, t_ns: int, kf: KfState, tracks: FrameTracks) -> KfState:
        """Pass, wait or start the window again at a keyframe that would report tracking (GateConf)."""
        if self._confirmed or kf.index < 3:
            return kf
        if not self._gate.samples and self._height(t_ns, kf.T_odom_body) is None:
            self._confirmed = True  # nothing metric to check the scale against (the IMU alone observes it)
            return kf
        r = self._gate.evaluate()
        if r is None:
            return kf
        self.stats.gate_log.append((t_ns, r))
        if r.consistent and (r.observable or self._after_shock):
            if not self._after_shock and self.stats.first_pass is None:
                self.stats.first_pass = r
            self._confirmed, self._gate_fails, self._after_shock = True, 0, False
            return kf
        if r.consistent:
            return kf  # at rest: the scale is not observed yet, wait for motion
        self._gate_fails += 1
        if self._gate_fails < self.conf.gate.reinit_keyframes:
            return kf
        return self._reinitialise(t_ns, kf, tracks, r)

    def _reinitialise(self, t_ns: int, kf: KfState, tracks: FrameTracks, r: GateResult) -> KfState:
        """A new window at the current pose with the velocity the flow measures now (its scale disagreed)."""
        c = self.conf
        v_xy, sigma = self._gate.velocity_now(t_ns)
        v0 = np.array([v_xy[0], v_xy[1], 0.0])
        T = kf.T_odom_body
        z_ground, ground_sigma = self.backend.z_ground, None
        rng = self._recent(self._range, t_ns)
        if rng is not None:
            z_ground, ground_sigma = float(T[2, 3] - rng * T[2, 2]), c.backend.range_sigma_m
        self.stats.reinits += 1
        self._drop_submitted()
        self.stats.reasons.append(f"{t_ns}: re-initialise: the window's velocity is {r.err_mps:.2f} m/s off the flow's "
                                  f"({r.z:.1f} sigma; scale {r.scale:.3f} at {r.speed_mps:.1f} m/s)")
        new_kf = self.backend.start(t_ns, T, v0, max(sigma, c.gate.min_sigma_mps), c.init.moving_tilt_sigma_rad,
                                    kf.bias_gyro, z_ground, 1e-3, 1e-3, ground_sigma)
        self.backend.add_initial_tracks(tracks)
        self._pim = gtsam.PreintegratedCombinedMeasurements(
            self.pim_params, gtsam.imuBias.ConstantBias(new_kf.bias_acc, new_kf.bias_gyro))
        self._arm_gate(after_shock=self._after_shock)
        return new_kf

    def _shock(self, t_prev: int | None, t_ns: int) -> bool:
        """Whether the frame interval holds IMU samples at the chip's full-scale range (``ImuBuffer.saturated``): a
        window that fails within ``ImuConf.shock_window_s`` of them starts again without a reset
        (:meth:`_bridge_shock`)."""
        if t_prev is None:
            return False
        c = self.conf.imu
        span = self.imu.saturated(t_prev, t_ns, c.acc_range_mps2, c.gyro_range_rads)
        if span is None:
            return False
        self._shock_end = max(span[1], self._shock_end or span[1])
        return True

    def _bridge_shock(self, t_ns: int, why: str) -> VioEstimate:
        """A new window after a window failed on an IMU shock, continuous in the odometry frame, without a reset.

        Why: the failure is the clipped samples' (their increment is no measurement), not the window's, whose pose,
        yaw and biases carry over, while the tilt (from gravity) and the velocity (from the flow and the height)
        are measured again once the alignment's IMU window is clear of the shock. Only on failure, because a window
        often digests a clip: on the independent flights a 90 deg corner taken within 0.1 s (36 g, 39 rad/s) passed
        with one degraded keyframe, while their end (10 -> 0 m/s within 0.1 s with the body flipping: 130 g and
        620 rad/s) put 20 m/s of climb into the window, which failed (indeterminate system) and reset. Bridging
        that interval inside the window instead (held samples, a broad IMU factor) left the tilt the stop removed in
        the window, unobserved at rest, and it leaked into a 1.7 m/s^2 drift. Until the new window passes the flow
        check the status is DEGRADED at the last pose."""
        kf = self._last_kf
        self.stats.shocks += 1
        self._drop_submitted()
        self.stats.reasons.append(f"{t_ns}: IMU shock (samples at the full-scale range): the window starts again "
                                  f"after {why.strip().splitlines()[0][:80]}")
        if kf is not None and self._last is not None:
            self._resume = (self._last.T_odom_body, None, kf.bias_gyro, self._learned_acc_bias(kf))
        self.backend.started = False
        self._pim = None
        self._after_shock = True
        return self._held_estimate(t_ns)

    def _held_estimate(self, t_ns: int) -> VioEstimate:
        """While the window starts again after a shock: the last pose, DEGRADED, with a broad covariance."""
        last = self._last
        T = last.T_odom_body if last is not None else np.eye(4)
        return self._estimate(t_ns, T, np.zeros(3), np.eye(6) * 1e2, VioStatus.DEGRADED, False)

    def _try_start(self, t_ns: int, tracks: FrameTracks, R_cur_prev: F64 | None, t_prev: int | None
                   ) -> VioEstimate | None:
        c = self.conf
        if self._shock_end is not None and t_ns - int(c.init.window_s * 1e9) <= self._shock_end:
            return None  # the alignment's IMU window must be clear of the clipped samples
        motion = None
        if self._prev_tracks is not None and R_cur_prev is not None:
            prev = self._prev_tracks
            _, i0, i1 = np.intersect1d(prev.ids, tracks.ids, return_indices=True)
            if len(i0) >= 8:
                K = self.camera.K
                h = np.hstack([prev.uv[i0], np.ones((len(i0), 1))]) @ (K @ R_cur_prev @ np.linalg.inv(K)).T
                motion = float(np.median(np.linalg.norm(tracks.uv[i1] - h[:, :2] / h[:, 2:3], axis=1)))
        res = initialise(self.imu, t_ns, c.init, motion)
        if res is None:
            return None
        rng = self._recent(self._range, t_ns)
        # whether the velocity must be measured afresh (a first start, or a reset that distrusts the last one)
        fresh_v = self._resume is None or self._resume[1] is None
        ba_resume: F64 | None = None
        if self._resume is not None:
            T0, v_resume, bg, ba_resume = self._resume
            v_sigma, tilt_sigma, pos_sigma, yaw_sigma = 3.0, c.init.moving_tilt_sigma_rad, 1.0, 0.02
            v0 = v_resume if v_resume is not None else res.v_odom
            if v_resume is None:
                v_sigma = res.v_sigma
            if res.static:
                v0, v_sigma = np.zeros(3), 0.05
            else:
                # trust the previous attitude only in yaw; the tilt comes from gravity again
                from runtime.frames import rot_z, rpy_from_R

                yaw = rpy_from_R(T0[:3, :3])[2]
                T0 = make_T(rot_z(yaw) @ res.R_odom_body, T0[:3, 3])
        else:
            T0 = make_T(res.R_odom_body, np.zeros(3))
            v0, v_sigma, tilt_sigma, bg = res.v_odom, res.v_sigma, res.tilt_sigma, res.gyro_bias
            pos_sigma, yaw_sigma = 1e-3, 1e-3
        z_ground: float | None = None
        ground_sigma: float | None = None  # starts the ground chain (Backend.start)
        baro = self._recent(self._baro, t_ns)
        agl_baro = baro - c.init.baro_ground_m if baro is not None and c.init.baro_agl else None
        if not res.static and rng is None and fresh_v and agl_baro is not None and agl_baro > 2.0:
            # in motion, no rangefinder, a barometer: the flow velocity scaled by the baro height
            v = self._flow_velocity(tracks, R_cur_prev, t_ns, t_prev, T0, agl_baro)
            if v is None:
                return None
            v0 = v
            v_sigma = float(np.linalg.norm(v)) * c.init.baro_agl_rel_sigma + 0.5
            z_ground = float(T0[2, 3]) - agl_baro
            ground_sigma = agl_baro * c.init.baro_agl_rel_sigma
        elif not res.static and rng is None and self._resume is None:
            # in motion with no rangefinder: visual-inertial alignment over a window of flow
            solved = self._align_step(t_ns, tracks, R_cur_prev, t_prev, res.R_odom_body)
            if solved is None:
                return None
            # no ground chain on the alignment's height: measured, it held that height's error (scale 1.95 % for
            # 0.42 % on the accelerating start of tests/test_vio_pipeline.py) where the IMU would correct it
            T0, v0, v_sigma, z_ground = solved
            ground_sigma = None
            tilt_sigma = 0.03
        elif not res.static and rng is not None:
            v = self._flow_velocity(tracks, R_cur_prev, t_ns, t_prev, T0, rng * float(T0[2, 2]))
            if v is not None:
                v0, v_sigma = v, 1.0
        if rng is not None:
            z_ground = float(T0[2, 3] - rng * T0[2, 2])
            ground_sigma = c.backend.range_sigma_m
        if baro is not None:
            self._baro0 = baro - float(T0[2, 3])
        kf = self.backend.start(t_ns, T0, v0, v_sigma, tilt_sigma, bg, z_ground, pos_sigma, yaw_sigma, ground_sigma,
                                bias_acc=ba_resume)
        self.backend.add_initial_tracks(tracks)
        self._last_kf = kf
        self._arm_gate(after_shock=self._after_shock)
        self._resume = None
        self._align = None
        self._pim = gtsam.PreintegratedCombinedMeasurements(
            self.pim_params, gtsam.imuBias.ConstantBias(kf.bias_acc, kf.bias_gyro))
        self.stats.keyframes += 1
        return self._estimate(t_ns, kf.T_odom_body, kf.v_odom, kf.cov_pose, VioStatus.INITIALISING, True)


    def _flow_velocity(self, tracks: FrameTracks, R_cur_prev: F64 | None, t_ns: int, t_prev: int | None,
                       T0: F64, agl_m: float) -> F64 | None:
        """Horizontal velocity from the de-rotated flow of the last frame pair at height ``agl_m``."""
        if self._prev_tracks is None or R_cur_prev is None or t_prev is None:
            return None
        prev = self._prev_tracks
        _, i0, i1 = np.intersect1d(prev.ids, tracks.ids, return_indices=True)
        R_odom_cam = T0[:3, :3] @ self.R_body_cam
        return velocity_from_flow(prev.uv[i0], tracks.uv[i1], self.camera.K, R_cur_prev,
                                  (t_ns - t_prev) * 1e-9, agl_m, R_odom_cam)

    def _align_step(self, t_ns: int, tracks: FrameTracks, R_cur_prev: F64 | None, t_prev: int | None,
                    R_odom_body: F64) -> tuple[F64, F64, float, float] | None:
        """Feed one frame to the flow alignment; the start state ``(T, v, v_sigma, z_ground)`` once solved."""
        if self._align is None or self._align.full() or self._align_pim is None:
            self._align = FlowAlignment(self.R_body_cam, self.conf.init.flow_window_s)
            self._align.t0_ns = t_ns
            # the offline accelerometer-bias calibration, when there is one: over the window a 0.02 m/s^2 bias
            # is a velocity error of 0.1 m/s, i.e. a few % of the height
            acc_bias = np.asarray(self.conf.imu.acc_bias_prior()[0], float)
            self._align_pim = gtsam.PreintegratedImuMeasurements(
                self.pim_params, gtsam.imuBias.ConstantBias(acc_bias, np.zeros(3)))
            self._align_down = R_odom_body.T @ np.array([0.0, 0.0, -1.0])
            return None
        if t_prev is None or R_cur_prev is None or self._prev_tracks is None:
            return None
        self.imu.integrate(self._align_pim, t_prev, t_ns)
        prev = self._prev_tracks
        _, i0, i1 = np.intersect1d(prev.ids, tracks.ids, return_indices=True)
        self._align.add(self._align_pim, t_ns, prev.uv[i0], tracks.uv[i1], self.camera.K, R_cur_prev,
                        (t_ns - t_prev) * 1e-9)
        assert self._align_down is not None
        sol = self._align.solve(self._align_down)
        if sol is None:
            return None
        v0, g, h0, sig_h = sol
        pim = self._align_pim
        t = pim.deltaTij()
        dR = np.asarray(pim.deltaRij().matrix())
        v_b0 = v0 + g * t + np.asarray(pim.deltaVij())
        p_b0 = v0 * t + 0.5 * g * t * t + np.asarray(pim.deltaPij())
        R_odom_b0 = R_from_gravity(-g)
        down = g / np.linalg.norm(g)
        h = h0 - float(down @ p_b0)
        v_odom = R_odom_b0 @ v_b0
        v_sigma = float(np.linalg.norm(v_odom)) * sig_h / h0 + 0.2
        return make_T(R_odom_b0 @ dR, np.zeros(3)), v_odom, v_sigma, -h

class FlightLike(Protocol):
    """What :func:`run_on_flight` needs from a flight reader (see :mod:`runtime.flight`)."""

    def events(self) -> Iterator[tuple[str, int, Any]]: ...


def run(camera: PinholeRadTan, conf: VioConf, events: Iterator[tuple[str, int, Any]]) -> Iterator[VioEstimate]:
    """Drive the estimator from a time-ordered stream of ``(kind, t_ns, payload)`` events
    (:meth:`VioEstimator.feed`); one estimate is yielded per frame."""
    vio = VioEstimator(camera, conf)
    try:
        for kind, t_ns, payload in events:
            e = vio.feed(kind, t_ns, payload)
            if e is not None:
                yield e
    finally:
        vio.close()


def conf_for_flight(conf: VioConf, flight: Any) -> VioConf:
    """``conf`` with the IMU noise densities of the flight's ``imu0/sensor.yaml`` (a datasheet's values),
    inflated by ``imu.noise_inflation`` and floored by ``imu.min_*``, and the flight's accelerometer-bias
    calibration (:func:`flight_acc_bias`) unless ``conf`` sets one.

    Why inflate, measured on a simulated flight whose IMU has exactly its datasheet densities (so the
    raw values are the truth there): with the raw densities, and with 1.5x densities and the walk floors,
    the window's system is still numerically indefinite at the first keyframes even with the damped batch
    smoother (``IndeterminantLinearSystem`` at X(1), 21 resets in 10 s), because the random walk of a
    tactical-grade gyro over a 0.3 s keyframe interval (5e-7 rad/s) is a constraint 1e12 times stiffer than
    the depth of a fresh ground point. The floors on the random walks are the part that matters: they
    let the bias move over a keyframe interval by at least 1e-5 rad/s/sqrt(s) (gyro) and 1e-4 m/s^2/sqrt(s)
    (accelerometer), which costs little (the IMU still dominates over a 3 s window) and keeps the
    factorisation sound.

    The x3 on the white-noise densities is a robustness factor for what a datasheet leaves out on a real
    airframe; the floors are what the VIO needs. Both by measurement: ``python bench/vio.py
    --imu-consistency FLIGHT`` preintegrates the IMU as the estimator does (``ImuBuffer.integrate``) from
    the true state and compares with the true state (error / model sigma, 1 = consistent). On simulated
    flights whose IMU has exactly its datasheet densities the model is consistent: velocity 0.9-1.1x over
    0.1-1 s; attitude 1.0x without vibration, 1.1-2.2x with the simulator's 0.05 deg vibration and 2.4-8x at
    0.2 deg (the vibration between samples). So the x3 is not needed on the simulator (its flights' densities
    sit under the floors anyway, so it changes nothing there) and is kept for airframes that vibrate more
    than their datasheet says: measure them. The accelerometer floor was set on the VIO's result: with it at
    1e-3 m/s^2/sqrt(Hz) the 20 s flight of ``tests/test_localize_integration.py`` (160x128 px) had a 20 %
    scale error, with 2e-3 (a consumer MEMS density, the default ``ImuConf``) 3.4 %. As the IMU itself is
    consistent there, what this floor covers is on the visual side (coarse images, a ground that is not a
    plane of points), which a weaker IMU weighting lets the optimiser absorb: a robustness factor, not an
    IMU property."""
    import dataclasses

    n, c = flight.imu.noise, conf.imu
    k = c.noise_inflation
    if c.acc_bias_calib is None:
        calib = flight_acc_bias(flight)
        if calib is not None:
            c = dataclasses.replace(c, acc_bias_calib=calib)
    imu = dataclasses.replace(c, gyro_noise=max(k * float(n.gyroscope_noise_density), c.min_gyro_noise),
                              gyro_walk=max(k * float(n.gyroscope_random_walk), c.min_gyro_walk),
                              acc_noise=max(k * float(n.accelerometer_noise_density), c.min_acc_noise),
                              acc_walk=max(k * float(n.accelerometer_random_walk), c.min_acc_walk))
    return dataclasses.replace(conf, imu=imu)


def flight_acc_bias(flight: Any) -> tuple[float, float, float] | None:
    """The flight's offline accelerometer-bias calibration in the body frame, or None when it has none.

    Looked up in the IMU spec of a sensor source (``--imu-yaml``), then in ``mav0/imu0/sensor.yaml`` (an
    optional ``accelerometer_bias: [x, y, z]`` in m/s^2, IMU frame: where a calibration tool puts it, and where
    ``mapbuild simulate`` writes its simulated calibration, the true bias plus a calibration error). Never the
    simulator's record of the *true* bias in ``flight.yaml``: no real flight has that, and a prior on it
    flatters the VIO."""
    import yaml

    from runtime.errors import FlightFormatError

    path = getattr(flight, "path", None)
    # a sensor source's IMU spec (runtime.sources.ImuSpec) carries the calibration of an --imu-yaml
    value: Any = getattr(flight.imu, "accelerometer_bias", None)
    where: Any = "the IMU calibration"
    if value is None and path is not None:
        f = Path(path) / "mav0" / "imu0" / "sensor.yaml"
        try:
            value = (yaml.safe_load(f.read_text()) or {}).get("accelerometer_bias")
        except (OSError, yaml.YAMLError, AttributeError):
            value = None
        where = f
    if value is None:
        return None
    try:
        b = np.asarray(value, float).reshape(3)
    except (TypeError, ValueError):
        raise FlightFormatError(where, f"accelerometer bias {value!r} is not three numbers (m/s^2)") from None
    if not np.isfinite(b).all():
        raise FlightFormatError(where, f"accelerometer bias {value!r} is not finite")
    R_bi = np.asarray(flight.imu.T_body_imu, float)[:3, :3]
    x, y, z = (float(v) for v in R_bi @ b)
    return x, y, z


def flight_events(flight: Any, *, use_range: bool = True, use_baro: bool = True,
                  stop: int | None = None) -> Iterator[tuple[str, int, Any]]:
    """Time-ordered events of a :class:`runtime.flight.Flight` (IMU rotated into the body frame)."""
    imu = flight.imu
    R_bi = np.asarray(imu.T_body_imu, float)[:3, :3]
    gyro = imu.gyro @ R_bi.T
    acc = imu.accel @ R_bi.T
    scal: list[tuple[str, Any]] = []
    if use_range and flight.range is not None:
        scal.append(("range", flight.range))
    if use_baro and flight.baro is not None:
        scal.append(("baro", flight.baro))
    i_imu = 0
    idx = {k: 0 for k, _ in scal}
    for t_f, rgb in flight.images(0, stop):
        while i_imu < len(imu.t_ns) and imu.t_ns[i_imu] <= t_f:
            yield "imu", int(imu.t_ns[i_imu]), (gyro[i_imu], acc[i_imu])
            i_imu += 1
        for kind, s in scal:
            j = idx[kind]
            while j < len(s.t_ns) and s.t_ns[j] <= t_f:
                yield kind, int(s.t_ns[j]), float(s.values[j])
                j += 1
            idx[kind] = j
        yield "frame", int(t_f), rgb


def run_on_flight(flight: Any, conf: VioConf | None = None, stop: int | None = None) -> Iterator[VioEstimate]:
    """One :class:`VioEstimate` per frame of an opened flight (the thin adapter over :func:`run`)."""
    conf = conf_for_flight(conf or VioConf(), flight)
    yield from run(flight.camera, conf, flight_events(flight, use_range=conf.use_range, use_baro=conf.use_baro,
                                                       stop=stop))
