"""The frame loop of ``foundloc run``: what happens on every sample of the source, one method per event.

The source's samples arrive in time order (:mod:`runtime.sources`: a flight folder, a bag, live sensors) and
:meth:`FrameLoop.replay` dispatches them:

- :meth:`FrameLoop.on_sample`: an IMU, range, baro, compass or GNSS sample feeds the odometry, the scalar
  sensors the keyframe query reads (:mod:`.sensors`) and the truth recorder;
- :meth:`FrameLoop.on_frame`: a camera frame goes through the odometry (VIO) and the keyframe selection,
  then waits (as a :class:`Pending` frame) until the range/compass samples nearest its time are known;
- :meth:`FrameLoop.on_pending`: a frame past the VIO is completed: late measurements, the keyframe's
  query to the VPR worker, the finished queries (:meth:`FrameLoop.on_query_results`), the fusion
  (:class:`runtime.localize.fusion.Fusion`, which owns the filter and the covariance) and the output row;
- :meth:`FrameLoop.on_camera_gap`: the IMU goes on while no frame comes: rows at camera rate from the
  odometry's IMU prediction (:meth:`Fusion.on_camera_gap` adds its uncertainty).

Everything that changes during a run is in one :class:`LoopState`.
"""

from __future__ import annotations

import math
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from runtime.frames import R_to_quat_wxyz, rot_z
from runtime.localize.conf import PipelineConf
from runtime.localize.fusion import Baseline, FusedState, Fusion, HeadingSource, camera_gap_variance
from runtime.localize.keyframes import KeyframeSelector
from runtime.localize.odometry import NO_IMAGE
from runtime.localize.query import (
    QueryJob,
    QueryResult,
    compass_yaw_map_odom,
    pack_convergence,
    registration_yaw_map_odom,
    search_prior,
)
from runtime.localize.recorders import OdometryLog, RetrievalLog, StripLog, Timer, TruthLog
from runtime.localize.sensors import Nearest, height_from_range
from runtime.localize.strip import AGREE_CHI2 as STRIP_AGREE_CHI2
from runtime.localize.strip import StripCounts
from runtime.localize.vio_ip import initial_pose_from_truth, ip_alignment
from runtime.localize.worker import Done, Durations, QueryWorker
from runtime.output import TrajectoryRow
from runtime.types import F64, FixStatus, VioStatus

# Odom history kept for late measurements (external retrievals reach back at most one frame interval).
HISTORY = 256


@dataclass
class Pending:
    """A frame past the VIO whose fusion waits, when it is a keyframe, for the range/compass sample that may
    still come closer to its time (replays only; bounded by the distance to the previous sample)."""

    index: int
    t_ns: int
    image: NDArray[np.uint8]
    T_odom_body: F64
    status: VioStatus
    p_odom: F64
    keyframe: bool
    agl_vio: float | None  # the VIO's height above its ground plane at this frame (fallback for the range)
    arrive: float  # perf_counter when the frame was taken from the source
    cov_odom: F64 | None = None  # the VIO's 6x6 pose covariance at this frame (None: recorded poses)
    replay_wait_s: float = 0.0  # the VIO waiting for its back end as fast as possible: the replay's time


@dataclass
class LoopState:
    """The run-varying state of the frame loop."""

    fusion: Fusion | None = None  # created at the first frame the fusion takes
    t0: int | None = None  # the first camera frame's time
    t_last_frame: int | None = None
    n_seen: int = 0  # camera frames taken from the source
    n_bad: int = 0
    bad_frames: list[str] = field(default_factory=list)  # the first few messages
    late_frames: int = 0  # paced replay: frames taken over 0.1 s after their due time
    n_resets: int = 0
    n_registered: int = 0
    heading_sources: dict[str, int] = field(default_factory=dict)
    vpr_errors: list[str] = field(default_factory=list)  # the first few
    intervals: deque[int] = field(default_factory=lambda: deque(maxlen=15))
    period_ns: int = 0  # median of the recent frame intervals (0: not known yet)
    pending: deque[Pending] = field(default_factory=deque)
    # odom positions of the recent rows, for late measurements (external retrievals, captured up to a frame ago)
    hist_t: deque[int] = field(default_factory=lambda: deque(maxlen=HISTORY))
    hist_p: deque[F64] = field(default_factory=lambda: deque(maxlen=HISTORY))
    external_next: int = 0  # the next external retrieval to fuse
    last_out_ns: int | None = None  # the last row written through the fusion
    last_pose: F64 = field(default_factory=lambda: np.eye(4))  # its T_odom_body
    last_var: float = 0.0  # its east variance (progress lines)
    next_progress_s: float = 0.0
    stopping: bool = False  # a limit is reached: read on only until the waiting keyframes are resolved
    vio_ip_restart: bool = False  # VIO+IP: the VIO reset; re-anchor on the truth once it tracks again
    compass_misses: int = 0  # compass-guided keyframes in a row without an accepted registration
    compass_probes: int = 0  # probe offsets tried (the next one is compass_probe_deg[compass_probes % n])
    interrupted: bool = False
    strip: StripCounts = field(default_factory=StripCounts)


@dataclass
class MapGeometry:
    """What the fusion needs of the pack."""

    stride_m: float
    centre: F64
    radius_m: float


class FrameLoop:
    """One run's frame path (module docstring). ``odometry``: :mod:`.odometry`; ``worker``: the VPR worker
    (None: no VPR, e.g. a replay of ``external`` retrievals ``(t, en, scores)``);
    ``writer``: :class:`runtime.output.TrajectoryWriter`; ``truth_flight``: where VIO+IP reads its initial
    pose (:mod:`.vio_ip`)."""

    def __init__(self, conf: PipelineConf, *, geometry: MapGeometry, odometry: Any,
                 worker: QueryWorker[QueryJob, QueryResult] | None, external: Sequence[tuple[int, F64, F64]],
                 writer: Any, sinks: Sequence[Callable[[TrajectoryRow], object]], odometry_log: OdometryLog,
                 retrieval_log: RetrievalLog, truth: TruthLog | None, truth_flight: Any, pack: Any,
                 live: bool, has_range: bool, has_heading: bool, say: Callable[[str], None],
                 n_known: int | None, strip_log: StripLog | None = None) -> None:
        self.conf = conf
        self.geometry = geometry
        self.odometry = odometry
        self.worker = worker
        self.external = list(external)
        self.writer = writer
        self.sinks = list(sinks)
        self.odometry_log = odometry_log
        self.retrieval_log = retrieval_log
        self.strip_log = strip_log if strip_log is not None else StripLog(None)
        self.truth = truth
        self._truth_flight = truth_flight
        self._pack = pack
        self.live = live
        self.say = say
        self.n_known = n_known
        self.timer = Timer()  # wall time per stage
        self.cpu = Timer()  # CPU time per stage, of the thread that ran it
        self.frame_latency = Durations()
        self.keyframes = KeyframeSelector(conf.keyframes)
        # a replay as fast as possible knows the range/compass sample just after a frame; live sensors and a
        # replay paced like them wait for none (waiting would hold the frame, and those behind it, in pending)
        lookahead = self._as_fast = not (live or conf.realtime)
        self.range = Nearest(has_range, lookahead)
        self.heading = Nearest(has_heading, lookahead)
        self.state = LoopState(next_progress_s=conf.progress_every_s)
        self.wall0 = time.perf_counter()
        self._pace = conf.realtime and not live  # a live source arrives at sensor rate by itself
        self._limit_ns = None if conf.max_duration_s is None else int(conf.max_duration_s * 1e9)
        self._convergence = pack_convergence(pack)

    # --- the driver ---------------------------------------------------------------------------------
    def replay(self, samples: Iterable[Any], stop: threading.Event | None = None) -> None:
        """Take the source's samples in time order until it ends, a limit is reached or ``stop`` is set
        (or Ctrl-C on live sensors), then complete what waits (:meth:`finish`)."""
        from runtime.sources import CameraFrame, ImuSample

        st = self.state
        try:
            for s in samples:
                if stop is not None and stop.is_set():
                    st.interrupted = True
                    break
                if isinstance(s, CameraFrame):
                    self.on_frame(s)
                else:
                    self.on_sample(s)
                self.on_pending(s.t_ns)
                if isinstance(s, ImuSample) and not st.stopping:
                    self.on_camera_gap(s.t_ns)
                if st.stopping and not st.pending:
                    break
        except KeyboardInterrupt:
            if not self.live:
                raise
            st.interrupted = True  # Ctrl-C / systemd stop ends a live run: finish the outputs
        self.finish()

    def finish(self) -> None:
        """The end of the recording: what a later sample would have resolved, with what came; then the
        queries still in the VPR worker."""
        st = self.state
        while st.pending:
            self._complete(st.pending.popleft())
        if self.worker is not None and st.fusion is not None:
            self.on_query_results(self.worker.drain())

    # --- events -------------------------------------------------------------------------------------
    def on_sample(self, s: Any) -> None:
        """A non-camera sample: to the odometry (IMU, range, baro), the scalar sensors and the truth recorder."""
        from runtime.sources import GnssSample, HeadingSample, RangeSample

        feed = getattr(self.odometry, "feed", None)
        if feed is not None and not self.state.stopping:
            feed(s)
        if isinstance(s, RangeSample):
            self.range.push(s.t_ns, s.range_m)
        elif isinstance(s, HeadingSample):
            self.heading.push(s.t_ns, s.heading_deg)
        elif isinstance(s, GnssSample) and self.truth is not None:
            self.truth.add(s)

    def on_frame(self, s: Any) -> None:
        """A camera frame: the odometry's pose, the keyframe decision; the frame then waits in ``pending``."""
        st, conf, now = self.state, self.conf, s.t_ns
        if st.stopping:
            return
        if self._limit_ns is not None and st.t0 is not None and now - st.t0 > self._limit_ns:
            st.stopping = True
            return
        i = st.n_seen
        st.n_seen += 1
        if st.t0 is None:
            st.t0 = now
        if self._pace:
            lag = self.wall0 + (now - st.t0) * 1e-9 / conf.speed - time.perf_counter()
            if lag > 0:
                time.sleep(lag)
            elif lag < -0.1:
                st.late_frames += 1
        arrive, cpu0 = time.perf_counter(), time.thread_time()
        if s.error is not None:
            st.n_bad += 1
            if len(st.bad_frames) < 5:
                st.bad_frames.append(s.error)
        if st.t_last_frame is not None:
            st.intervals.append(now - st.t_last_frame)
            if len(st.intervals) >= 2:  # the camera's frame interval, robust to the gaps themselves
                st.period_ns = int(statistics.median(st.intervals))  # (numpy: 0.4 ms a frame for 15 numbers)
        st.t_last_frame = now
        T_odom_body, vio_status = self.odometry.frame(i, now, s.image)
        self._time("vio", time.thread_time() - cpu0, time.perf_counter() - arrive)
        stages = getattr(self.odometry, "stages", {})
        for name, (cpu, wall) in stages.items():
            self._time(f"vio.{name}", cpu, wall)
        # as fast as possible the VIO waits for the back end so that the replay's output does not depend on the
        # machine (runtime.vio.conf.WhenBusy); paced or live it defers the keyframe instead, and a wait is the frame's
        replay_wait = stages.get("backend.wait", (0.0, 0.0))[1] if self._as_fast else 0.0
        self.odometry_log.add(now, T_odom_body, vio_status)
        p_odom = T_odom_body[:3, 3].copy()
        is_kf = self.worker is not None and vio_status is not VioStatus.INITIALISING and self.keyframes(now, p_odom)
        st.pending.append(Pending(i, now, s.image if is_kf else NO_IMAGE, T_odom_body, vio_status, p_odom, is_kf,
                                  self.odometry.agl(p_odom) if is_kf else None, arrive,
                                  getattr(self.odometry, "last_cov", None), replay_wait))
        if conf.max_frames is not None and st.n_seen >= conf.max_frames:
            st.stopping = True

    def on_pending(self, now_ns: int) -> None:
        """Complete the waiting frames whose range/compass samples are resolved at ``now_ns``."""
        st = self.state
        while st.pending and (not st.pending[0].keyframe or (self.range.resolved(st.pending[0].t_ns, now_ns)
                                                              and self.heading.resolved(st.pending[0].t_ns, now_ns))):
            f = st.pending.popleft()
            self._complete(f)
            self._progress(f.t_ns)

    def on_query_results(self, done: Sequence[Done[QueryJob, QueryResult]]) -> None:
        """Finished VPR queries: logged, fused by their keyframe's capture time (late measurements), and an
        accepted registration's heading handed to the fusion for the next queries."""
        st, fusion = self.state, self.state.fusion
        assert fusion is not None
        c0, w0 = time.thread_time(), time.perf_counter()
        for d in done:
            if d.result is None:
                if d.error and len(st.vpr_errors) < 5:
                    st.vpr_errors.append(d.error)
                continue
            r = d.result
            self.retrieval_log.add(d.item.t_ns, r.tile_ids, r.scores)
            src = "none" if r.heading_source is None else r.heading_source.value
            st.heading_sources[src] = st.heading_sources.get(src, 0) + 1
            reg = r.registered
            if r.heading_source in (HeadingSource.COMPASS, HeadingSource.COMPASS_PROBE):
                st.compass_misses = 0 if reg is not None else st.compass_misses + 1
            if d.item.compass_deg is not None:
                fusion.on_compass(compass_yaw_map_odom(d.item.compass_deg, d.item.R_odom_body, self._convergence))
            strip = self._strip(r)
            fusion.on_retrieval(d.item.t_ns, d.item.p_odom, r.en_map, r.scores, reg if strip is None else strip)
            if reg is not None:
                st.n_registered += 1
                y = registration_yaw_map_odom(r, d.item.R_odom_body)
                if y is not None and strip is None:
                    fusion.on_registration_heading(y)
            self.timer.add("vpr_latency", d.latency_s)
            for name, (cpu, wall) in r.stages.items():
                self._time(f"vpr.{name}", cpu, wall)
        if done:
            self._time("fusion.retrievals", time.thread_time() - c0, time.perf_counter() - w0)

    def _strip(self, r: QueryResult) -> tuple[F64, F64] | None:
        """An accepted strip match as the keyframe's fix (it replaces a registration that disagrees with it:
        the strip is the stronger evidence, the registration the finer), its yaw the next queries' heading."""
        m, st = r.strip, self.state
        if r.strip_search is not None:
            st.strip.search = r.strip_search
        if m is None:
            return None
        st.strip.add(m)
        self.strip_log.add(m)
        if not m.accepted:
            return None
        assert st.fusion is not None
        anchored = st.fusion.on_strip(m.t_ns, m.p_odom, m.en_map, m.cov, m.yaw_map_odom, m.travel_m)
        reg = r.registered
        if anchored:
            return None
        if reg is not None:
            d = np.asarray(reg[0], float)[:2] - m.en_map
            if float(d @ np.linalg.solve(m.cov + np.asarray(reg[1], float)[:2, :2], d)) <= STRIP_AGREE_CHI2:
                return None
        return m.en_map, m.cov

    def on_camera_gap(self, now_ns: int) -> None:
        """Rows at camera rate while no frame comes (the IMU still does): the odometry's IMU prediction
        through the fusion, with the prediction's uncertainty added (:meth:`Fusion.on_camera_gap`)."""
        st, conf = self.state, self.conf
        period = st.period_ns
        if st.fusion is None or st.pending or period <= 0 or st.t_last_frame is None or st.last_out_ns is None:
            return
        predict = getattr(self.odometry, "predict", None)
        while now_ns - st.last_out_ns >= conf.camera_gap_factor * period:
            t = st.last_out_ns + period
            pred = predict(t) if predict is not None else None
            if pred is None:  # no IMU prediction (recorded odometry): constant velocity from the last two rows
                T, cov_pred, sigma_a = self._extrapolate(t), np.zeros((3, 3)), conf.gap_manoeuvre_sigma_mps2
            else:
                T, cov_pred, sigma_a = pred.T_odom_body, pred.cov_p_odom, conf.gap_accel_sigma_mps2
            p = T[:3, 3].copy()
            self._remember(t, p)
            if self.worker is not None:
                self.on_query_results(self.worker.poll())
            since = t - st.t_last_frame
            var = camera_gap_variance(since * 1e-9, cov_pred, conf.gap_velocity_sigma_mps, sigma_a)
            self._emit(st.fusion.on_camera_gap(t, p, var, since), T)

    # --- a frame past the VIO -----------------------------------------------------------------------
    def _complete(self, f: Pending) -> None:
        """Everything after the VIO for one frame: late measurements, the keyframe query, fusion, the row."""
        st, conf = self.state, self.conf
        if st.fusion is None and conf.baseline is Baseline.VIO_IP and f.status is VioStatus.INITIALISING:
            # VIO+IP starts from the true pose of the first frame the VIO tracks (an initialising VIO
            # holds its position while the drone already moves).
            g = self.geometry
            self.writer.write(trajectory_row(self._pack, FusedState(f.t_ns, g.centre, g.radius_m**2 * np.eye(2),
                                                     FixStatus.DEAD_RECKONING, None), f.T_odom_body))
            return
        fusion = st.fusion if st.fusion is not None else self._start_fusion(f)
        # A VIO reset keeps the odometry frame continuous (runtime.vio.pipeline), so the alignment stays.
        st.n_resets += f.status is VioStatus.RESET
        if conf.baseline is Baseline.VIO_IP:
            self._vio_ip_after_reset(f, fusion)
        self._remember(f.t_ns, f.p_odom)
        waited = 0.0
        if self.worker is not None:
            if f.keyframe:
                job = self._job(f, fusion)
                t_submit = time.perf_counter()
                self.worker.submit(job)
                # a replay as fast as possible waits here for room in the VPR queue (so that every keyframe
                # is queried), or with --sync-vpr for the query itself; live and paced runs never wait: that
                # time is the replay's, not the frame's
                waited = time.perf_counter() - t_submit if self.worker.blocking else 0.0
                if waited > 0.0:
                    self.timer.add("replay_wait", waited)
            self.on_query_results(self.worker.poll())
        tc, cc = time.perf_counter(), time.thread_time()
        # the VIO's status and pose covariance tell the fusion when the odometry runs without vision
        self._emit(fusion.on_vio(f.t_ns, f.p_odom, f.status, f.cov_odom), f.T_odom_body)
        td = time.perf_counter()
        self._time("fusion+write", time.thread_time() - cc, td - tc)
        self.frame_latency.add(td - f.arrive - waited - f.replay_wait_s)

    def _time(self, stage: str, cpu_s: float, wall_s: float) -> None:
        self.cpu.add(stage, cpu_s)
        self.timer.add(stage, wall_s)

    def _vio_ip_after_reset(self, f: Pending, fusion: Fusion) -> None:
        """VIO+IP restarts with the VIO: re-anchored on the true pose of the first frame the restarted VIO tracks
        again, as at its start (the re-initialising VIO holds its position while the drone moves, and its new
        window's scale is not the old one's); without this the baseline never sees the truth again."""
        st = self.state
        if f.status is VioStatus.RESET:
            st.vio_ip_restart = True
        elif st.vio_ip_restart and f.status in (VioStatus.TRACKING, VioStatus.DEGRADED):
            st.vio_ip_restart = False
            anchor = ip_alignment(initial_pose_from_truth(self._truth_flight, self._pack, f.t_ns), f.T_odom_body)
            assert anchor is not None
            fusion.restart_vio_ip(anchor, f.p_odom)

    def _start_fusion(self, f: Pending) -> Fusion:
        conf, g = self.conf, self.geometry
        initial = initial_pose_from_truth(self._truth_flight, self._pack, f.t_ns) \
            if conf.baseline is Baseline.VIO_IP else None
        self.state.fusion = Fusion(conf.fusion, g.stride_m, g.centre, g.radius_m, conf.baseline,
                                   ip_alignment(initial, f.T_odom_body))
        return self.state.fusion

    def _job(self, f: Pending, fusion: Fusion) -> QueryJob:
        """The keyframe's query: its attitude, height (range finder, else the VIO's) and the fusion's heading."""
        T = f.T_odom_body
        rng = self.range.value(f.t_ns)
        agl = height_from_range(rng, T[:3, :3]) if rng is not None else f.agl_vio
        yaw_mb, source = fusion.query_heading(math.atan2(T[1, 0], T[0, 0]), registration=self.conf.registration_heading)
        return QueryJob(f.t_ns, f.index, f.image, T[:3, :3].copy(), f.p_odom, agl, yaw_mb, self.heading.value(f.t_ns),
                        source if source is not None else HeadingSource.ALIGNMENT, search_prior(fusion),
                        self._compass_offset() if yaw_mb is None else 0.0, self.state.n_resets)

    def _compass_offset(self) -> float:
        """The compass probe offset for the next compass-guided keyframe (0 while the compass registers)."""
        st, probes = self.state, self.conf.compass_probe_deg
        if not probes or st.compass_misses < self.conf.compass_probe_after:
            return 0.0
        st.compass_probes += 1
        return float(probes[(st.compass_probes - 1) % len(probes)])

    def _remember(self, t_ns: int, p_odom: F64) -> None:
        """A row's odom position (late measurements reach back to it), then the external retrievals due by then."""
        st = self.state
        st.hist_t.append(t_ns)
        st.hist_p.append(p_odom)
        fusion = st.fusion
        assert fusion is not None and st.t0 is not None
        while st.external_next < len(self.external) and self.external[st.external_next][0] <= t_ns:
            te, en_c, sc = self.external[st.external_next]
            st.external_next += 1
            if te >= st.t0:
                fusion.on_retrieval(te, self._odom_at(te), en_c, sc)

    def _odom_at(self, t_ns: int) -> F64:
        """Odom position at ``t_ns`` (linear between rows)."""
        ts = np.asarray(self.state.hist_t, np.float64)
        P = np.asarray(self.state.hist_p)
        return np.array([np.interp(float(t_ns), ts, P[:, k]) for k in range(3)])

    def _extrapolate(self, t_ns: int) -> F64:
        """Pose at ``t_ns`` at the velocity of the last two rows, attitude held (odometries without an IMU
        prediction)."""
        st = self.state
        p1 = np.asarray(st.hist_p[-1], float)
        v = np.zeros(3)
        if len(st.hist_t) >= 2 and st.hist_t[-1] > st.hist_t[-2]:
            v = (p1 - np.asarray(st.hist_p[-2], float)) / (st.hist_t[-1] - st.hist_t[-2])
        T = np.array(st.last_pose, float)
        T[:3, 3] = p1 + v * (t_ns - st.hist_t[-1])
        return T

    def _emit(self, fused: FusedState, T_odom_body: F64) -> None:
        st = self.state
        row = trajectory_row(self._pack, fused, T_odom_body)
        self.writer.write(row)
        for sink in self.sinks:
            sink(row)
        st.last_out_ns, st.last_pose, st.last_var = fused.t_ns, T_odom_body, float(fused.cov[0, 0])

    def _progress(self, t_ns: int) -> None:
        st = self.state
        assert st.t0 is not None
        if (t_ns - st.t0) * 1e-9 < st.next_progress_s or st.fusion is None:
            return
        st.next_progress_s += self.conf.progress_every_s
        wall = time.perf_counter() - self.wall0
        status = st.fusion.status.value if not st.fusion.in_camera_gap else "camera gap"
        of = f"/{self.n_known}" if self.n_known is not None else ""
        flown = (t_ns - st.t0) * 1e-9
        self.say(f"  t={flown:6.1f} s  frame {st.n_seen}{of}  status={status:15s} "
                 f"std={math.sqrt(max(st.last_var, 0.0)):7.1f} m  x{flown / max(wall, 1e-9):.2f} real time"
                 + self.health())

    def health(self) -> str:
        """Progress-line suffix naming what is degraded (empty when all is well)."""
        st, parts = self.state, []
        if self.writer.degraded:
            parts.append(f"OUTPUT BLOCKED ({self.writer.last_error}), rows held in memory")
        if self.worker is not None and self.worker.stats.restarts:
            parts.append(f"VPR restarted x{self.worker.stats.restarts}")
        if st.n_bad or st.bad_frames:
            parts.append(f"{max(st.n_bad, len(st.bad_frames))} unreadable frames")
        if st.fusion is not None and st.fusion.in_camera_gap:
            parts.append("NO CAMERA FRAMES: dead-reckoning on the IMU")
        return ("  [" + "; ".join(parts) + "]") if parts else ""


def trajectory_row(pack: Any, st: FusedState, T_odom_body: F64) -> TrajectoryRow:
    """The output row of a fused state: map position and its std, geodetic position, and the attitude in the
    map frame once the alignment's yaw is known (the odom frame's before)."""
    e, n = float(st.en_map[0]), float(st.en_map[1])
    lon, lat = pack.to_lonlat(e, n)
    R = T_odom_body[:3, :3]
    if st.yaw_map_odom is not None:
        R = rot_z(st.yaw_map_odom) @ R
    w, x, y, z = R_to_quat_wxyz(R)
    sd = np.sqrt(np.clip(np.diag(st.cov), 0.0, None))
    return TrajectoryRow(st.t_ns, float(np.asarray(lat).reshape(-1)[0]), float(np.asarray(lon).reshape(-1)[0]), e, n,
                         float(sd[0]), float(sd[1]), st.status, z=float(T_odom_body[2, 3]), q_xyzw=(x, y, z, w),
                         hpl_m=None if st.hpl_m is None else float(st.hpl_m))
