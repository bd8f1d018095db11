"""The staged localization pipeline behind ``foundloc run`` (FoundLoc, He et al. 2023, Fig. 2).

Frame path (main thread, camera rate): read frame -> VIO (:mod:`runtime.vio`) -> keyframe selection
(:mod:`.keyframes`) -> fusion (:mod:`.fusion`: filtering, alignment, EKF) -> output row
(:mod:`runtime.output`). VPR path (:mod:`.worker`, own thread, bounded queue dropping stale keyframes):
orthorectify the keyframe to a north-up view at the pack's ground resolution and retrieve the top-K tiles
(:mod:`runtime.vpr`). Results are fused by capture timestamp as late measurements.

``--retrievals FILE`` replaces the VPR path by external candidates; ``Baseline`` selects the paper's
Table II methods. The VIO+IP baseline is the only one that reads ground truth (for its known initial pose).
"""

from __future__ import annotations

import bisect
import contextlib
import dataclasses
import math
import os
import shutil
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from runtime.config import to_dict
from runtime.errors import ConfigError, LocalizationError
from runtime.frames import R_to_quat_wxyz, quat_wxyz_to_R, rot_z
from runtime.localize.fusion import Baseline, FusedState, Fusion, FusionConf
from runtime.localize.keyframes import KeyframeConf, KeyframeSelector
from runtime.localize.worker import Durations, QueryWorker
from runtime.output import TrajectoryRow, TrajectoryWriter, read_retrievals, write_run_json
from runtime.pack.format import TILE_IMAGES
from runtime.types import F64, FixStatus, VioStatus
from runtime.vpr.large import RegionConf

VERSION = 1


@dataclass(frozen=True)
class PipelineConf:
    baseline: Baseline = Baseline.FULL
    keyframes: KeyframeConf = field(default_factory=KeyframeConf)
    fusion: FusionConf = field(default_factory=FusionConf)
    top_k: int = 10
    queue_size: int = 2
    realtime: bool = False  # pace the replay at sensor rate (drops stale keyframes when VPR is busy)
    speed: float = 1.0  # realtime pacing factor (2.0: twice sensor rate)
    sync_vpr: bool = False  # query VPR inline (deterministic; for benchmarks)
    vio_preset: str = "default"
    heading_search_deg: float = 90.0  # rotation step of the query when no heading is known
    max_frames: int | None = None
    max_duration_s: float | None = None  # stop after this much camera time (pack probes of a bag)
    # A frame this many frame intervals late starts rows at camera rate from the IMU prediction (camera gap)
    camera_gap_factor: float = 1.5
    # Camera-gap rows' added position uncertainty, on top of the preintegration noise: sigma_v t + 0.5 a t^2,
    # sigma_v the velocity error of the VIO's last state (it exports no velocity covariance; 0.3 m/s is a
    # consumer-MEMS VIO), a the acceleration left unmodelled by the IMU alone (bias after the VIO's
    # estimate, vibration)
    gap_velocity_sigma_mps: float = 0.3
    gap_accel_sigma_mps2: float = 0.05
    # the same for odometries without an IMU prediction (recorded poses: constant velocity), where what is
    # unknown is the vehicle's own acceleration
    gap_manoeuvre_sigma_mps2: float = 2.0
    flush_every_s: float = 0.5
    progress_every_s: float = 10.0  # of flight time
    registration: bool = True  # sub-tile registration of each keyframe (FULL only; beyond the paper)
    # before the track is anchored, orthorectify keyframes with the heading of the last accepted registration
    registration_heading: bool = True
    vpr_stall_s: float = 30.0  # a VPR query running longer is abandoned and the worker restarted
    # once aligned, search the tiles near the fused position first (runtime.vpr.large.RegionConf: radius, weak test)
    region: RegionConf = field(default_factory=RegionConf)
    onnx_model: str | None = None  # describe keyframes with this `mapbuild export-onnx` model (onnxruntime)

    def __post_init__(self) -> None:
        object.__setattr__(self, "baseline", Baseline(self.baseline))  # accept "nf" from config layers


@dataclass(frozen=True)
class RunInputs:
    pack: Path
    flight: Path | None  # the flight folder (None when ``source`` names another kind)
    out: Path
    retrievals: Path | None = None
    source: Any = None  # runtime.sources.SourceSpec: a bag or live sensors instead of the flight folder


@dataclass(frozen=True)
class QueryJob:
    """What the VPR worker needs from a keyframe."""

    t_ns: int
    frame_index: int
    image: NDArray[np.uint8]
    R_odom_body: F64
    p_odom: F64
    agl_m: float | None
    yaw_map_body: float | None  # from the alignment (or an accepted registration); None before either
    compass_deg: float | None
    heading_source: str = "alignment"  # where yaw_map_body came from
    prior: tuple[F64, F64] | None = None  # fused (en, cov) after a trusted alignment: region search first


@dataclass(frozen=True)
class QueryResult:
    tile_ids: NDArray[np.int64]
    scores: F64
    en_map: F64  # (K, 2)
    extra: dict[str, Any] = field(default_factory=dict)


class Odometry(Protocol):
    """The frame-path odometry (an adapter over :mod:`runtime.vio`). Optionally also ``predict(t_ns)`` ->
    ``(T_odom_body, position covariance)`` from the IMU alone, for rows during a camera gap."""

    def feed(self, sample: Any) -> None:
        """A non-camera sample of the source (IMU, range, baro, ...), in time order."""
        ...

    def frame(self, i: int, t_ns: int, image: NDArray[np.uint8]) -> tuple[F64, VioStatus]:
        """4x4 ``T_odom_body`` and status at frame ``i`` (the samples up to ``t_ns`` have been fed)."""
        ...

    @property
    def name(self) -> str: ...


@dataclass
class _Timer:
    samples: dict[str, _Stat] = field(default_factory=dict)

    def add(self, name: str, dt: float) -> None:
        self.samples.setdefault(name, _Stat()).add(dt)

    def summary(self) -> dict[str, dict[str, float]]:
        return {k: v.summary() for k, v in self.samples.items()}


def run(conf: PipelineConf, inputs: RunInputs, progress: Callable[[str], None] | None = None, *,
        odometry: Any = None, sinks: Sequence[Callable[[TrajectoryRow], object]] | None = None,
        meta: dict[str, Any] | None = None, stop: threading.Event | None = None) -> dict[str, Any]:
    """Localize the whole flight; writes ``trajectory.csv``, ``trajectory.tum``, ``run.json`` into ``out``,
    plus ``odometry.npz`` (the VIO poses) and ``retrievals.csv`` (the VPR candidates, replayable with
    ``--retrievals``). ``odometry`` replaces the VIO by a :class:`RecordedOdometry` of an earlier run of the
    same flight (benchmarks run the baselines on one VIO pass). ``sinks`` get every output row as it is
    written (e.g. the MAVLink output to the autopilot). ``meta`` is merged into ``run.json`` (e.g. how the
    pack was chosen).

    The samples come from ``inputs.source`` (:class:`runtime.sources.SourceSpec`: a flight folder, a ROS bag
    streamed as it is read, or a live camera + MAVLink), by default the flight folder ``inputs.flight``; the
    loop reads them in time order, so a replay and a flight on the drone take the same path. Memory does not
    grow with the flight's length: poses stream to disk, histories are bounded, timings are histograms.
    ``stop`` (set from a signal handler, e.g. SIGTERM on the drone) ends the run at the next sample with its
    outputs finished (``run.json`` ``interrupted``), as Ctrl-C does on live sensors."""
    from runtime.pack import MapPack
    from runtime.sources import SourceSpec

    spec = inputs.source or SourceSpec(flight=inputs.flight)
    pack = MapPack.open(inputs.pack)
    no_vpr = inputs.retrievals is not None or conf.baseline is Baseline.VIO_IP
    # Pixels are needed by the VIO and the VPR; replaying recorded poses against recorded retrievals needs none.
    need_images = not no_vpr or not isinstance(odometry, RecordedOdometry)
    source = spec.open(decode_images=need_images)
    try:
        return _run(conf, inputs, spec, source, pack, say=progress or (lambda s: None), odometry=odometry,
                    sinks=sinks or (), meta=meta or {}, no_vpr=no_vpr, stop=stop)
    finally:
        source.close()


def _run(conf: PipelineConf, inputs: RunInputs, spec: Any, source: Any, pack: Any, *, say: Callable[[str], None],
         odometry: Any, sinks: Sequence[Callable[[TrajectoryRow], object]], meta: dict[str, Any],
         no_vpr: bool, stop: threading.Event | None) -> dict[str, Any]:
    from runtime.sources import CameraFrame, GnssSample, HeadingSample, ImuSample, RangeSample, Stream

    flight = getattr(source, "flight", None)  # the opened flight folder (for VIO+IP's truth), if that is the source
    if conf.baseline is Baseline.VIO_IP:  # refuse a flight without the truth it needs before running it
        _initial_pose_from_truth(_truth_flight(source, spec), pack, 0)
    n_known = None if flight is None else len(flight.frame_t_ns)
    if n_known is not None and conf.max_frames is not None:
        n_known = min(conf.max_frames, n_known)
    if n_known is not None and n_known < 2:
        raise LocalizationError(f"{inputs.flight}: the flight has {n_known} camera frames; need at least 2")
    out = inputs.out
    out.mkdir(parents=True, exist_ok=True)
    stride = float(pack.grid.stride_m)
    e0, n0, e1, n1 = pack.bounds
    centre = np.array([(e0 + e1) / 2, (n0 + n1) / 2])
    radius = 0.5 * math.hypot(e1 - e0, n1 - n0)

    odo = odometry if odometry is not None else make_odometry(source, conf)
    query_fn = None if no_vpr else make_query(pack, source, conf)
    external = _external_retrievals(inputs.retrievals, pack) if inputs.retrievals is not None else []
    notes: list[str] = list(getattr(flight, "notes", None) or [])  # ground truth left out (runtime.flight.reader)
    for note in notes:
        say(f"  note: {note}")
    if query_fn is not None and conf.registration and conf.baseline is Baseline.FULL and not can_register(pack):
        notes.append(f"sub-tile registration skipped: the pack has no {TILE_IMAGES} (slimmed with mapbuild "
                     "export --onboard); fixes are tile-level")
        say(f"  note: {notes[-1]}")
    if query_fn is not None and conf.registration and conf.baseline is Baseline.FULL and can_register(pack):
        # Tile images are read lazily by the VPR worker, where a damaged pack would only show up as failed
        # queries: hash them once here so a tampered pack is refused before the flight starts.
        pack.verify_array(TILE_IMAGES)
    # what `foundloc eval OUT` scores against by default: the flight folder; for a bag, OUT/truth once written
    # (the recording itself until then, which eval refuses by name when it holds no truth)
    truth_path = getattr(flight, "path", None) if flight is not None else spec.path
    doc: dict[str, Any] = {
        "version": VERSION,
        "pack": {"path": str(inputs.pack), "pack_id": pack.pack_id, "crs_epsg": pack.crs.to_epsg(),
                 "stride_m": stride},
        "flight": {"path": str(truth_path) if truth_path is not None else None, "frames": n_known,
                   "metadata": getattr(source, "metadata", None) or {}},
        "source": spec.describe(),
        "retrievals": str(inputs.retrievals) if inputs.retrievals else None,
        "config": to_dict(conf),
        "odometry": odo.name,
        "odometry_replay": str(odo.path) if isinstance(odo, RecordedOdometry) else None,
        "complete": False,
        "notes": notes,
        **meta,
    }
    write_run_json(out, doc)

    fusion: Fusion | None = None
    kf_sel = KeyframeSelector(conf.keyframes)
    live = bool(getattr(source, "live", False))
    worker: QueryWorker[QueryJob, QueryResult] | None = None
    if query_fn is not None:
        # A replay as fast as possible waits for VPR (every keyframe is queried); paced or live, the frame
        # path never waits: the stalest keyframe is dropped when VPR is busy.
        worker = QueryWorker(query_fn, conf.queue_size, blocking=not (conf.realtime or live),
                             synchronous=conf.sync_vpr, stall_s=conf.vpr_stall_s)
    timer = _Timer()
    frame_latency = _Stat()
    # Odom positions of the recent rows, for late measurements (external retrievals, captured up to a frame ago).
    hist_t: deque[int] = deque(maxlen=_HISTORY)
    hist_p: deque[F64] = deque(maxlen=_HISTORY)
    ext_i = 0
    errors: list[str] = []
    wall0 = time.perf_counter()
    pace = conf.realtime and not live  # a live source arrives at sensor rate by itself
    lookahead = not live  # a replay knows the range/compass sample just after a frame; live waits for none
    rng_aux = _Nearest(Stream.RANGE in source.streams, lookahead)
    hdg_aux = _Nearest(Stream.HEADING in source.streams, lookahead)
    feed = getattr(odo, "feed", None)
    predict = getattr(odo, "predict", None)
    odo_log = _OdometryLog(out)
    truth = _TruthLog(out / TRUTH_DIR, source, spec) if Stream.GNSS in source.streams else None
    late_frames = 0
    n_seen = 0  # camera frames taken from the source
    n_bad = 0
    bad_frames: list[str] = []  # the first few messages
    t0: int | None = None
    t_last_frame: int | None = None
    intervals: deque[int] = deque(maxlen=15)
    pending: deque[_Pending] = deque()
    gap = _Gap()
    next_progress = conf.progress_every_s
    n_resets = 0
    interrupted = False

    # The VPR candidates of this run, replayable with --retrievals (not rewritten by a replay, whose input
    # may be this very file).
    ret_log = open(out / "retrievals.csv" if worker is not None else os.devnull, "w", encoding="utf-8")  # noqa: SIM115
    ret_log.write("timestamp_ns,rank,tile_id,score\n")

    n_registered = 0
    heading_sources: dict[str, int] = {}
    # Map yaw of the odom frame from the last accepted registration's heading: before the track is anchored
    # it is the best heading estimate for orthorectifying the next keyframes (issue 7).
    reg_yaw_map_odom: float | None = None
    side_write_errors = [0]

    def fuse(done_list: list[Any]) -> None:
        nonlocal n_registered, reg_yaw_map_odom
        assert fusion is not None
        for d in done_list:
            if d.result is None:
                if d.error and len(errors) < 5:
                    errors.append(d.error)
                continue
            r: QueryResult = d.result
            try:  # the replay log is a by-product: a full disk must not stop the fusion
                for rank, (tid, sc) in enumerate(zip(r.tile_ids, r.scores, strict=True)):
                    ret_log.write(f"{d.item.t_ns},{rank},{int(tid)},{float(sc):.6f}\n")
                ret_log.flush()
            except OSError:
                side_write_errors[0] += 1
            reg = r.extra.get("registered")
            src = str(r.extra.get("heading_source", "none"))
            heading_sources[src] = heading_sources.get(src, 0) + 1
            fusion.on_retrieval(d.item.t_ns, d.item.p_odom, r.en_map, r.scores, reg)  # type: ignore[arg-type]
            if reg is not None:
                n_registered += 1
                y = registration_yaw_map_odom(r.extra, d.item.R_odom_body)
                if y is not None:
                    reg_yaw_map_odom = y
            timer.add("vpr_latency", d.latency_s)

    def external_until(t_ns: int) -> None:
        nonlocal ext_i
        assert fusion is not None and t0 is not None
        while ext_i < len(external) and external[ext_i][0] <= t_ns:
            te, en_c, sc = external[ext_i]
            ext_i += 1
            if te >= t0:
                fusion.on_retrieval(te, _odom_at(te, hist_t, hist_p), en_c, sc)

    def emit(st: FusedState, T_odom_body: F64) -> None:
        row = _row(pack, gap.adjust(st, fusion), T_odom_body)
        writer.write(row)
        for sink in sinks:
            sink(row)
        gap.last_out_ns = st.t_ns
        gap.last_T = T_odom_body

    def complete(f: _Pending) -> None:
        """Everything after the VIO for one frame: late measurements, the keyframe query, fusion, the row."""
        nonlocal fusion, n_resets
        if fusion is None and conf.baseline is Baseline.VIO_IP and f.status is VioStatus.INITIALISING:
            # VIO+IP starts from the true pose of the first frame the VIO tracks (an initialising VIO
            # holds its position while the drone already moves).
            writer.write(_row(pack, FusedState(f.t_ns, centre, radius**2 * np.eye(2), FixStatus.DEAD_RECKONING,
                                               None), f.T_odom_body))
            return
        if fusion is None:
            initial = _initial_pose_from_truth(_truth_flight(source, spec), pack, f.t_ns) \
                if conf.baseline is Baseline.VIO_IP else None
            fusion = Fusion(conf.fusion, stride, centre, radius, conf.baseline, _ip_alignment(initial, f.T_odom_body))
        # A VIO reset keeps the odometry frame continuous (runtime.vio.pipeline), so the alignment stays.
        n_resets += f.status is VioStatus.RESET
        hist_t.append(f.t_ns)
        hist_p.append(f.p_odom)
        external_until(f.t_ns)
        if worker is not None:
            if f.keyframe:
                T = f.T_odom_body
                yaw_ob = math.atan2(T[1, 0], T[0, 0])
                agl = rng_aux.value(f.t_ns)
                agl = agl if agl is not None else f.agl_vio
                yaw_mb, h_src = fusion.heading_yaw_map_body(yaw_ob), "alignment"
                if yaw_mb is None and reg_yaw_map_odom is not None and conf.registration_heading:
                    yaw_mb, h_src = reg_yaw_map_odom + yaw_ob, "registration"
                worker.submit(QueryJob(f.t_ns, f.index, f.image, T[:3, :3].copy(), f.p_odom, agl,
                                       yaw_mb, hdg_aux.value(f.t_ns), h_src, search_prior(fusion)))
            fuse(worker.poll())
        tc = time.perf_counter()
        gap.frame(f.t_ns)
        # the VIO's status and pose covariance tell the fusion when the odometry runs without vision
        emit(fusion.on_vio(f.t_ns, f.p_odom, f.status, f.cov_odom), f.T_odom_body)
        td = time.perf_counter()
        timer.add("fusion+write", td - tc)
        frame_latency.add(td - f.arrive)

    def gap_rows(now_ns: int) -> None:
        """Rows at camera rate while no frame comes (the IMU still does): the odometry's IMU prediction
        through the fusion, reported as dead reckoning with the prediction's uncertainty added."""
        period = gap.period_ns
        if fusion is None or pending or period <= 0 or t_last_frame is None or gap.last_out_ns is None:
            return
        while now_ns - gap.last_out_ns >= conf.camera_gap_factor * period:
            t = gap.last_out_ns + period
            pred = predict(t) if predict is not None else None
            sigma_a = conf.gap_accel_sigma_mps2
            if pred is None:  # no IMU prediction (recorded odometry): constant velocity from the last two rows
                T, cov_inc = gap.extrapolate(t, hist_t, hist_p), np.zeros((3, 3))
                sigma_a = conf.gap_manoeuvre_sigma_mps2
            else:
                T, cov_inc = pred
            p = T[:3, 3].copy()
            hist_t.append(t)
            hist_p.append(p)
            external_until(t)
            if worker is not None:
                fuse(worker.poll())
            gap.predicted(t, t_last_frame, cov_inc, conf.gap_velocity_sigma_mps, sigma_a)
            emit(fusion.on_vio(t, p), T)

    def progress_line(t_ns: int) -> None:
        nonlocal next_progress
        assert t0 is not None
        if (t_ns - t0) * 1e-9 < next_progress or fusion is None:
            return
        next_progress += conf.progress_every_s
        wall = time.perf_counter() - wall0
        st_s = fusion.status.value if not gap.active else "camera gap"
        of = f"/{n_known}" if n_known is not None else ""
        say(f"  t={((t_ns - t0) * 1e-9):6.1f} s  frame {n_seen}{of}  status={st_s:15s} "
            f"std={math.sqrt(max(gap.last_var, 0.0)):7.1f} m  x{((t_ns - t0) * 1e-9) / max(wall, 1e-9):.2f} "
            "real time" + _health(writer, worker, bad_frames, n_bad, gap))

    limit_frames = conf.max_frames
    limit_ns = None if conf.max_duration_s is None else int(conf.max_duration_s * 1e9)
    try:
        writer = TrajectoryWriter(out, conf.flush_every_s)
    except BaseException:
        odo_log.abandon()
        raise
    with writer, _abandon_on_error(odo_log, truth):
        stopping = False  # the frame limit is reached: read on only until the waiting keyframes are resolved
        try:
            for s in source:
                if stop is not None and stop.is_set():
                    interrupted = True
                    break
                now = s.t_ns
                if isinstance(s, CameraFrame):
                    if stopping:
                        pass
                    elif limit_ns is not None and t0 is not None and now - t0 > limit_ns:
                        stopping = True
                    else:
                        i = n_seen
                        n_seen += 1
                        if t0 is None:
                            t0 = now
                        if pace:
                            due = wall0 + (now - t0) * 1e-9 / conf.speed
                            lag = due - time.perf_counter()
                            if lag > 0:
                                time.sleep(lag)
                            elif lag < -0.1:
                                late_frames += 1
                        arrive = time.perf_counter()
                        if s.error is not None:
                            n_bad += 1
                            if len(bad_frames) < 5:
                                bad_frames.append(s.error)
                        if t_last_frame is not None:
                            intervals.append(now - t_last_frame)
                            if len(intervals) >= 2:  # the camera's frame interval, robust to the gaps themselves
                                gap.period_ns = int(np.median(np.asarray(intervals)))
                        t_last_frame = now
                        T_odom_body, vio_status = odo.frame(i, now, s.image)
                        tb = time.perf_counter()
                        timer.add("vio", tb - arrive)
                        odo_log.add(now, T_odom_body, vio_status)
                        p_odom = T_odom_body[:3, 3].copy()
                        is_kf = worker is not None and vio_status is not VioStatus.INITIALISING \
                            and kf_sel(now, p_odom)
                        pending.append(_Pending(
                            i, now, s.image if is_kf else _NO_IMAGE, T_odom_body, vio_status, p_odom, is_kf,
                            odo.agl(p_odom) if is_kf else None, arrive, getattr(odo, "last_cov", None)))
                        if limit_frames is not None and n_seen >= limit_frames:
                            stopping = True
                else:
                    if feed is not None and not stopping:
                        feed(s)
                    if isinstance(s, RangeSample):
                        rng_aux.push(s.t_ns, s.range_m)
                    elif isinstance(s, HeadingSample):
                        hdg_aux.push(s.t_ns, s.heading_deg)
                    elif isinstance(s, GnssSample) and truth is not None:
                        truth.add(s)
                while pending and (not pending[0].keyframe or (rng_aux.resolved(pending[0].t_ns, now)
                                                              and hdg_aux.resolved(pending[0].t_ns, now))):
                    f = pending.popleft()
                    complete(f)
                    progress_line(f.t_ns)
                if isinstance(s, ImuSample) and not stopping:
                    gap_rows(now)
                if stopping and not pending:
                    break
        except KeyboardInterrupt:
            if not live:
                raise
            interrupted = True  # Ctrl-C / systemd stop ends a live run: finish the outputs
        while pending:  # the end of the recording: what a later sample would have resolved, with what came
            complete(pending.popleft())
        if worker is not None and fusion is not None:
            fuse(worker.drain())
    ret_log.close()
    wall = time.perf_counter() - wall0
    odo_log.close()
    if truth is not None:
        doc["flight"]["path"] = str(truth.close())
    doc["flight"]["frames"] = n_seen
    where = inputs.flight if inputs.flight is not None else spec.path
    if n_seen < 2:
        raise LocalizationError(f"{where}: the source delivered {n_seen} camera frames; need at least 2",
                                hint="check the camera (topic, device) or the recording")
    if fusion is None:  # only VIO+IP waits for the VIO: it never initialised on this (short) flight
        raise LocalizationError(f"{where}: the VIO did not initialise in {n_seen} frames, so --baseline "
                                "vio-ip has no known initial pose to start from", hint="use a longer flight")
    assert t0 is not None and t_last_frame is not None
    duration = (t_last_frame - t0) * 1e-9
    c = fusion.counts
    timings = timer.summary()
    if frame_latency.n:
        timings["frame_latency"] = frame_latency.summary()
    if worker is not None:
        timings["vpr_query"] = worker.stats.busy_s.summary()
    doc.update(
        complete=True,
        interrupted=interrupted,
        wall_s=wall,
        flight_duration_s=duration,
        real_time_factor=duration / wall if wall > 0 else None,
        first_fix_s=(fusion.first_fix_ns - t0) * 1e-9 if fusion.first_fix_ns is not None else None,
        timings=timings,
        counts={
            "frames": c.frames - gap.rows, "retrievals": c.retrievals, "filtered_out": c.filtered_out,
            "alignments": c.alignments, "trusted_alignments": c.trusted_alignments, "reanchors": c.reanchors,
            "lost_events": c.lost_events, "updates": c.updates, "rejections": c.rejections,
            "keyframes_submitted": worker.stats.submitted if worker else len(external),
            "keyframes_dropped": worker.stats.dropped if worker else 0,
            "vpr_failures": worker.stats.failed if worker else 0, "late_frames": late_frames,
            "vio_resets": n_resets, "registered": n_registered, "heading_sources": heading_sources,
            "vpr_restarts": worker.stats.restarts if worker else 0, "bad_frames": n_bad,
            "output_write_errors": writer.write_errors + side_write_errors[0] + odo_log.errors,
            "output_rows_lost": writer.rows_lost,
            "camera_frames": n_seen, "camera_gaps": gap.episodes, "gap_rows": gap.rows,
            "longest_camera_gap_s": gap.longest_ns * 1e-9,
        },
        vpr_errors=errors,
        frame_errors=bad_frames,
    )
    if odo_log.errors:
        notes.append(f"odometry.npz not written: {odo_log.last_error}")
    write_run_json(out, doc)
    return doc


# Odom history kept for late measurements (external retrievals reach back at most one frame interval).
_HISTORY = 256
TRUTH_DIR = "truth"


@dataclass
class _Pending:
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


class _Nearest:
    """The latest samples of a scalar sensor (range, compass) and the value nearest a frame's time: the
    closest sample within ``max_dt_ns`` on either side, the earlier on a tie (as the index-based replay of a
    recording chose it). Without ``lookahead`` (live) only samples already received count."""

    def __init__(self, present: bool, lookahead: bool, max_dt_ns: int = 1_000_000_000, keep: int = 64) -> None:
        self.present = present
        self.lookahead = lookahead
        self.max_dt_ns = max_dt_ns
        self._t: deque[int] = deque(maxlen=keep)
        self._v: deque[float] = deque(maxlen=keep)

    def push(self, t_ns: int, value: float) -> None:
        if self._t and t_ns <= self._t[-1]:
            return  # a repeated stamp: the index-based replay found the first of equal stamps
        self._t.append(int(t_ns))
        self._v.append(float(value))

    def resolved(self, t_ns: int, now_ns: int) -> bool:
        """True once no sample still to come (timestamp >= ``now_ns``) can be nearer ``t_ns`` than those seen."""
        if not self.present or not self.lookahead:
            return True
        if self._t and self._t[-1] >= t_ns:
            return True
        if now_ns > t_ns + self.max_dt_ns:
            return True
        return bool(self._t) and t_ns - self._t[-1] <= self.max_dt_ns and now_ns >= 2 * t_ns - self._t[-1]

    def value(self, t_ns: int) -> float | None:
        if not self._t:
            return None
        ts = list(self._t)
        j = bisect.bisect_left(ts, t_ns)
        cands = [k for k in (j - 1, j) if 0 <= k < len(ts)]
        k = min(cands, key=lambda k: abs(ts[k] - t_ns))
        if abs(ts[k] - t_ns) > self.max_dt_ns:
            return None
        return self._v[k]


class _Gap:
    """Camera-gap bookkeeping: the uncertainty the rows written without a frame add. During a gap the row's
    covariance is the fusion's plus the IMU prediction's (white-noise preintegration, plus the velocity and
    acceleration errors of :class:`PipelineConf`'s ``gap_*``, over the time since the last frame); the status
    is the fusion's (``aligned`` stays ``aligned``: the alignment is not in doubt, the std says how far the
    position may be off, and consumers such as the MAVLink output gate on it). Once frames return, the added
    uncertainty stays on the rows until the fusion accepts a correction the gap's drift does not share (an
    instant or registration fix, or a re-anchoring: the anchored corrector maps the same odometry)."""

    def __init__(self) -> None:
        self.last_out_ns: int | None = None
        self.period_ns = 0  # median of the recent frame intervals (0: not known yet)
        self.last_T: F64 = np.eye(4)  # the pose of the last row
        self.active = False
        self.rows = 0
        self.episodes = 0
        self.longest_ns = 0
        self.last_var = 0.0
        self._extra: F64 | None = None  # 2x2 added to the rows
        self._marker: tuple[int, int] | None = None  # fusion corrections when the extra was set

    @staticmethod
    def _corrections(fusion: Any) -> tuple[int, int]:
        c = fusion.counts
        return int(c.updates.get("instant", 0) + c.updates.get("registration", 0)), int(c.reanchors)

    def frame(self, t_ns: int) -> None:
        self.active = False

    def predicted(self, t_ns: int, t_last_frame: int, cov_inc: F64, velocity_sigma: float,
                  accel_sigma: float) -> None:
        dt = (t_ns - t_last_frame) * 1e-9
        if not self.active:
            self.episodes += 1
        self.active = True
        self.rows += 1
        self.longest_ns = max(self.longest_ns, t_ns - t_last_frame)
        c = np.asarray(cov_inc, float)[:2, :2]
        # the odometry's horizontal axes are not the map's before the alignment: an isotropic bound
        lam = float(np.max(np.linalg.eigvalsh(0.5 * (c + c.T)))) if np.isfinite(c).all() else 0.0
        var = max(lam, 0.0) + (velocity_sigma * dt) ** 2 + (0.5 * accel_sigma * dt * dt) ** 2
        self._extra = var * np.eye(2)
        self._marker = None

    def adjust(self, st: FusedState, fusion: Any) -> FusedState:
        if self._extra is None:
            self.last_var = float(st.cov[0, 0])
            return st
        mark = self._corrections(fusion)
        if not self.active:
            if self._marker is None:
                self._marker = mark
            elif mark != self._marker:  # corrected since the gap: the fusion's covariance holds again
                self._extra = None
                self.last_var = float(st.cov[0, 0])
                return st
        out = dataclasses.replace(st, cov=st.cov + self._extra)
        self.last_var = float(out.cov[0, 0])
        return out

    def extrapolate(self, t_ns: int, hist_t: Sequence[int], hist_p: Sequence[F64]) -> F64:
        """Pose at ``t_ns`` at the velocity of the last two rows, attitude held (odometries without an IMU
        prediction)."""
        p1 = np.asarray(hist_p[-1], float)
        v = np.zeros(3)
        if len(hist_t) >= 2 and hist_t[-1] > hist_t[-2]:
            v = (p1 - np.asarray(hist_p[-2], float)) / (hist_t[-1] - hist_t[-2])
        T = np.array(self.last_T, float)
        T[:3, 3] = p1 + v * (t_ns - hist_t[-1])
        return T


_Stat = Durations  # the streaming duration summary (bounded memory), shared with the VPR worker


class _OdometryLog:
    """``odometry.npz`` in bounded memory: the per-frame VIO poses go to raw side files in chunks as they come,
    and the archive (the same arrays ``np.load`` reads) is assembled from them at the end. A write error
    (disk full) abandons the file, counted in ``errors``; the trajectory is not affected."""

    _STATUS = [s.value for s in VioStatus]

    def __init__(self, out: Path, chunk: int = 1024) -> None:
        self.out = out
        self.chunk = chunk
        self.n = 0
        self.errors = 0
        self.last_error: str | None = None
        self._paths = {k: out / f".odometry.{k}.partial" for k in ("t", "T", "s")}
        self._t: list[int] = []
        self._T: list[F64] = []
        self._s: list[int] = []
        try:
            self._files: dict[str, Any] | None = {k: open(p, "wb") for k, p in self._paths.items()}  # noqa: SIM115
        except OSError as exc:
            self._fail(exc)

    def _fail(self, exc: OSError) -> None:
        self.errors += 1
        self.last_error = f"{exc.strerror or exc}"
        self.abandon()

    def add(self, t_ns: int, T_odom_body: F64, status: VioStatus) -> None:
        if self._files is None:
            return
        self._t.append(int(t_ns))
        self._T.append(np.asarray(T_odom_body, np.float64))
        self._s.append(self._STATUS.index(status.value))
        if len(self._t) >= self.chunk:
            self._flush()

    def _flush(self) -> None:
        if self._files is None or not self._t:
            return
        try:
            self._files["t"].write(np.asarray(self._t, np.int64).tobytes())
            self._files["T"].write(np.asarray(self._T, np.float64).reshape(-1, 16).tobytes())
            self._files["s"].write(np.asarray(self._s, np.uint8).tobytes())
            self.n += len(self._t)
        except OSError as exc:
            self._fail(exc)
        self._t, self._T, self._s = [], [], []

    def abandon(self) -> None:
        """Drop what was logged (the run failed): no ``odometry.npz``, no side files."""
        for f in (getattr(self, "_files", None) or {}).values():
            with contextlib.suppress(OSError):
                f.close()
        self._files = None
        for p in self._paths.values():
            with contextlib.suppress(OSError):
                p.unlink()

    def close(self) -> None:
        import zipfile

        self._flush()
        if self._files is None:
            return
        try:
            for f in self._files.values():
                f.close()
            self._files = None
            tmp = self.out / ".odometry.npz.partial"
            width = max(len(s) for s in self._STATUS)
            names = np.array(self._STATUS, dtype=f"<U{width}")
            members = (("t_ns", "t", np.dtype(np.int64), (self.n,), lambda b: np.frombuffer(b, np.int64), 8),
                       ("T_odom_body", "T", np.dtype(np.float64), (self.n, 4, 4),
                        lambda b: np.frombuffer(b, np.float64), 128),
                       ("status", "s", names.dtype, (self.n,), lambda b: names[np.frombuffer(b, np.uint8)], 1))
            with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED, allowZip64=True) as zf:
                for name, key, dtype, shape, decode, rec in members:
                    with zf.open(name + ".npy", "w", force_zip64=True) as dst, open(self._paths[key], "rb") as src:
                        np.lib.format.write_array_header_2_0(
                            dst, {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False,
                                  "shape": shape})
                        while block := src.read(rec * 4096):
                            dst.write(np.ascontiguousarray(decode(block), dtype=dtype).tobytes())
            os.replace(tmp, self.out / "odometry.npz")
        except OSError as exc:
            self._fail(exc)
            return
        for p in self._paths.values():
            with contextlib.suppress(OSError):
                p.unlink()


@contextlib.contextmanager
def _abandon_on_error(odo_log: _OdometryLog, truth: Any) -> Iterator[None]:
    """A run that fails leaves no side files of ``odometry.npz`` behind (the trajectory stays as written)."""
    try:
        yield
    except BaseException:
        odo_log.abandon()
        if truth is not None:
            truth.close()
        raise


class _TruthLog:
    """Ground truth a bag carries (``--gnss-topic``, NavSatFix) written as it comes into ``OUT/truth``: a
    flight folder with only ``gnss0`` (camera and IMU calibration, no samples), for ``foundloc eval``. The
    localizer never reads it."""

    def __init__(self, path: Path, source: Any, spec: Any) -> None:
        import yaml

        from runtime.flight import format as ff
        from runtime.flight.writer import FlightWriter

        self.path = path
        if path.exists():
            shutil.rmtree(path)
        w = FlightWriter(path)
        w.write_camera(source.camera)
        w.close()
        imu = source.imu
        d = path / ff.MAV / ff.IMU
        d.mkdir(parents=True, exist_ok=True)
        (d / ff.SENSOR_YAML).write_text(yaml.safe_dump({
            "sensor_type": "imu", "comment": "calibration only: this folder holds ground truth, no IMU samples",
            "T_BS": {"cols": 4, "rows": 4, "data": [float(v) for v in imu.T_body_imu_matrix.reshape(-1)]},
            "rate_hz": float(imu.rate_hz), **dataclasses.asdict(imu.noise)}, sort_keys=False))
        (d / ff.DATA_CSV).write_text(",".join(ff.IMU_COLUMNS) + "\n")
        g = path / ff.MAV / ff.GNSS
        g.mkdir(parents=True, exist_ok=True)
        (g / ff.SENSOR_YAML).write_text(yaml.safe_dump({"sensor_type": "gnss", "comment": "ground truth",
                                                        "source": str(spec.gnss_topic or "")}, sort_keys=False))
        self._csv = open(g / ff.DATA_CSV, "w", encoding="utf-8", newline="\n")  # noqa: SIM115
        self._csv.write(",".join(ff.GNSS_COLUMNS) + "\n")
        (path / ff.FLIGHT_YAML).write_text(yaml.safe_dump({
            "name": path.name, "truth_only": True, "source": spec.describe(),
            "comment": "ground truth of the run's source for foundloc eval; no sensor data"}, sort_keys=False))
        self._last: int | None = None

    def add(self, s: Any) -> None:
        if self._last is not None and s.t_ns <= self._last:
            return  # the format wants increasing stamps (recorders repeat messages on reconnects)
        self._last = s.t_ns
        self._csv.write(f"{s.t_ns},{s.latitude:.10f},{s.longitude:.10f},{s.altitude:.10f}\n")

    def close(self) -> Path:
        self._csv.close()
        return self.path


def _truth_flight(source: Any, spec: Any) -> Any:
    """The flight whose ground truth VIO+IP reads its initial pose from (only a flight folder has one)."""
    fl = getattr(source, "flight", None)
    if fl is not None:
        return fl

    class _NoTruth:
        groundtruth = None
        path = spec.path

    return _NoTruth()


def _health(writer: Any, worker: Any, bad_frames: list[str], n_bad: int = 0, gap: Any = None) -> str:
    """Progress-line suffix naming what is degraded (empty when all is well)."""
    parts = []
    if writer.degraded:
        parts.append(f"OUTPUT BLOCKED ({writer.last_error}), rows held in memory")
    if worker is not None and worker.stats.restarts:
        parts.append(f"VPR restarted x{worker.stats.restarts}")
    if n_bad or bad_frames:
        parts.append(f"{max(n_bad, len(bad_frames))} unreadable frames")
    if gap is not None and gap.active:
        parts.append("NO CAMERA FRAMES: dead-reckoning on the IMU")
    return ("  [" + "; ".join(parts) + "]") if parts else ""


def can_register(pack: Any) -> bool:
    """Sub-tile registration needs the full-resolution tile images, which ``mapbuild export --onboard`` drops."""
    return bool(pack.has_array(TILE_IMAGES))


def registration_yaw_map_odom(extra: dict[str, Any], R_odom_body: F64) -> float | None:
    """Map yaw of the odom frame implied by an accepted registration of a keyframe: the heading the query was
    orthorectified with, corrected by the registration (true heading = assumed + correction, in compass
    degrees, so the map yaw decreases by it), minus the keyframe's odom yaw."""
    reg = extra.get("registration") or {}
    corr = reg.get("heading_correction_deg")
    yaw_used = extra.get("yaw_map_body")
    if not reg.get("ok") or corr is None or yaw_used is None or not math.isfinite(float(corr)):
        return None
    yaw_map_body = float(yaw_used) - math.radians(float(corr))
    yaw_odom_body = math.atan2(R_odom_body[1, 0], R_odom_body[0, 0])
    return math.atan2(math.sin(yaw_map_body - yaw_odom_body), math.cos(yaw_map_body - yaw_odom_body))


def _row(pack: Any, st: Any, T_odom_body: F64) -> TrajectoryRow:
    e, n = float(st.en_map[0]), float(st.en_map[1])
    lon, lat = pack.to_lonlat(e, n)
    R = T_odom_body[:3, :3]
    if st.yaw_map_odom is not None:
        R = rot_z(st.yaw_map_odom) @ R
    w, x, y, z = R_to_quat_wxyz(R)
    sd = np.sqrt(np.clip(np.diag(st.cov), 0.0, None))
    return TrajectoryRow(st.t_ns, float(np.asarray(lat).reshape(-1)[0]), float(np.asarray(lon).reshape(-1)[0]), e, n,
                         float(sd[0]), float(sd[1]), st.status, z=float(T_odom_body[2, 3]), q_xyzw=(x, y, z, w))


def _scalar(x: Any) -> float:
    return float(np.asarray(x).reshape(-1)[0])


def _odom_at(t_ns: int, hist_t: Sequence[int], hist_p: Sequence[F64]) -> F64:
    """Odom position at ``t_ns`` (linear between frames)."""
    ts = np.asarray(hist_t, np.float64)
    P = np.asarray(hist_p)
    return np.array([np.interp(float(t_ns), ts, P[:, k]) for k in range(3)])


def _external_retrievals(path: Path, pack: Any) -> list[tuple[int, F64, F64]]:
    out = []
    en_tiles = pack.tiles.en
    for r in read_retrievals(path):
        if r.tile_ids is not None:
            bad = (r.tile_ids < 0) | (r.tile_ids >= len(en_tiles))
            if bad.any():
                raise ConfigError("--retrievals", f"{path}: tile id {int(r.tile_ids[bad][0])} is not in the pack "
                                  f"(0..{len(en_tiles) - 1})", hint="tile ids must come from the pack in use")
            en = en_tiles[r.tile_ids]
        else:
            assert r.latlon is not None
            e, n = pack.from_lonlat(r.latlon[:, 1], r.latlon[:, 0])
            en = np.stack([np.asarray(e), np.asarray(n)], axis=1)
        out.append((r.t_ns, en, r.scores))
    return out


def _grid_yaw_offset(pack: Any, lat: float, lon: float) -> float:
    """Map-grid yaw of true north minus pi/2 (the grid convergence, radians)."""
    e0, n0 = pack.from_lonlat(lon, lat)
    e1, n1 = pack.from_lonlat(lon, lat + 1e-3)
    return math.atan2(float(n1) - float(n0), float(e1) - float(e0)) - math.pi / 2


def _initial_pose_from_truth(flight: Any, pack: Any, t: int) -> tuple[F64, float]:
    """VIO+IP only: map position and map yaw of the body at time ``t``, from the ground truth."""
    gt = flight.groundtruth
    if gt is None:
        from runtime.flight.format import GROUNDTRUTH_COLUMNS

        why = "; ".join(getattr(flight, "notes", None) or []) or "there is none"
        raise ConfigError("--baseline vio-ip", f"{flight.path}: needs the known initial pose from "
                          f"state_groundtruth_estimate0/data.csv, columns {list(GROUNDTRUTH_COLUMNS[:8])}, and "
                          f"the geodetic origin of its sensor.yaml ({why})", hint="use another baseline")
    k = int(np.clip(np.searchsorted(gt.t_ns, t), 0, len(gt.t_ns) - 1))
    lat, lon, _ = gt.require_origin("--baseline vio-ip").to_geodetic(gt.p_enu[k][None])
    e, n = pack.from_lonlat(float(lon[0]), float(lat[0]))
    R = quat_wxyz_to_R(gt.q_wxyz[k])
    yaw_enu = math.atan2(R[1, 0], R[0, 0])
    return np.array([float(e), float(n)]), yaw_enu + _grid_yaw_offset(pack, float(lat[0]), float(lon[0]))


def _ip_alignment(initial: tuple[F64, float] | None, T_odom_body: F64) -> tuple[F64, float] | None:
    if initial is None:
        return None
    en0, yaw_map_body = initial
    yaw_odom_body = math.atan2(T_odom_body[1, 0], T_odom_body[0, 0])
    return en0, yaw_map_body - yaw_odom_body


# --- adapters to the other stages (VIO, VPR) ----------------------------------------------------------------
class VioOdometry:
    """:class:`runtime.vio.pipeline.VioEstimator` fed with the source's IMU (rotated into the body frame by
    the source's ``T_body_imu``), range and baro samples as they arrive, and one pose per camera frame
    (``flight``: the sensor source, or anything with its ``camera`` and ``imu`` calibration)."""

    def __init__(self, flight: Any, conf: PipelineConf) -> None:
        from runtime.vio.conf import make_conf
        from runtime.vio.pipeline import VioEstimator, conf_for_flight

        flight = _calibration(flight)
        # the flight's IMU noise, offline bias calibration and mounting, as runtime.vio.run_on_flight uses them
        self.vio = VioEstimator(flight.camera, conf_for_flight(make_conf(conf.vio_preset), flight))
        # the source's IMU samples are in the IMU frame; the estimator works in the body frame
        R_body_imu = np.asarray(flight.imu.T_body_imu, float)[:3, :3]
        self._R_body_imu = None if np.allclose(R_body_imu, np.eye(3)) else R_body_imu
        self.last_cov: F64 | None = None
        self._gap: tuple[int, Any, int] | None = None  # IMU prediction through a camera gap: (kf t, pim, t done)

    @property
    def name(self) -> str:
        return "runtime.vio.VioEstimator"

    def feed(self, s: Any) -> None:
        """One non-camera sample of the source, in time order (the stream puts those of a frame's instant
        before the frame)."""
        from runtime.sources import BaroSample, ImuSample, RangeSample

        if isinstance(s, ImuSample):
            g, a = s.gyro, s.accel
            if self._R_body_imu is not None:
                g, a = self._R_body_imu @ g, self._R_body_imu @ a
            self.vio.feed_imu(s.t_ns, g, a)
        elif isinstance(s, RangeSample):
            self.vio.feed_range(s.t_ns, s.range_m)
        elif isinstance(s, BaroSample):
            self.vio.feed_baro(s.t_ns, s.altitude_m)

    def frame(self, i: int, t_ns: int, image: NDArray[np.uint8]) -> tuple[F64, VioStatus]:
        est = self.vio.feed_frame(t_ns, image)
        self.last_cov = est.cov_pose
        self._gap = None
        return est.T_odom_body, est.status

    def predict(self, t_ns: int) -> tuple[F64, F64] | None:
        """``T_odom_body`` at ``t_ns`` from the IMU alone (no frame since the last one), as the estimator
        predicts between keyframes: the last keyframe's state carried by the preintegrated IMU, and the
        preintegration's position covariance (3x3, odom frame). None before the VIO has started. The
        integration is extended piece by piece, so a long camera gap costs the same per row."""
        import gtsam

        vio = self.vio
        kf = getattr(vio, "_last_kf", None)
        if kf is None or not getattr(vio.backend, "started", False) or t_ns <= kf.t_ns:
            return None
        bias = gtsam.imuBias.ConstantBias(kf.bias_acc, kf.bias_gyro)
        if self._gap is None or self._gap[0] != kf.t_ns or t_ns < self._gap[2]:
            self._gap = (kf.t_ns, gtsam.PreintegratedCombinedMeasurements(vio.pim_params, bias), kf.t_ns)
        k_t, pim, t_done = self._gap
        vio.imu.integrate(pim, t_done, t_ns)
        self._gap = (k_t, pim, t_ns)
        if pim.deltaTij() <= 0:
            return None
        nav = pim.predict(gtsam.NavState(gtsam.Pose3(kf.T_odom_body), kf.v_odom), bias)
        R = kf.T_odom_body[:3, :3]
        cov = R @ np.asarray(pim.preintMeasCov())[3:6, 3:6] @ R.T
        T = np.asarray(nav.pose().matrix(), float)
        if not (np.isfinite(T).all() and np.isfinite(cov).all()):
            return None
        return T, cov

    def agl(self, p_odom: F64) -> float | None:
        """Height above the ground plane the VIO estimated (None until it has one)."""
        zg = getattr(self.vio.backend, "z_ground", None)
        if zg is None or not getattr(self.vio.backend, "started", False):
            return None
        h = float(p_odom[2] - zg)
        return h if h > 1.0 else None


def _calibration(source: Any) -> Any:
    """What the VIO configuration reads from a flight (:func:`runtime.vio.pipeline.conf_for_flight`), for any
    source: a flight folder as it is; a bag or live sensors as their camera and IMU calibration (``--imu-yaml``;
    its accelerometer-bias calibration travels in the IMU spec, where ``flight_acc_bias`` reads it)."""
    if getattr(source, "flight", None) is not None or hasattr(source, "metadata"):
        return source  # a flight folder (its sensor.yaml holds the calibration)
    import types

    return types.SimpleNamespace(camera=source.camera, imu=source.imu, path=None, metadata={})


_NO_IMAGE = np.zeros((1, 1, 3), np.uint8)


class RecordedOdometry:
    """The VIO poses an earlier run of the same flight wrote to ``OUT/odometry.npz``."""

    def __init__(self, path: Path) -> None:
        if not path.is_file():
            raise ConfigError("--odometry", f"{path}: no recorded odometry", hint="run the full pipeline first")
        import zipfile

        try:  # allow_pickle stays False: an object array in the file is refused, never unpickled
            with np.load(path, allow_pickle=False) as d:
                self.t_ns = np.asarray(d["t_ns"], np.int64)
                self.T = np.asarray(d["T_odom_body"], float)
                self.status = [VioStatus(str(s)) for s in d["status"]]
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            raise ConfigError("--odometry", f"{path}: not an odometry.npz of foundloc run ({type(exc).__name__}: "
                              f"{exc})", hint="pass the odometry.npz an earlier run wrote") from None
        self.path = path

    @property
    def name(self) -> str:
        return f"recorded:{self.path}"

    def feed(self, s: Any) -> None:
        """The recorded poses already include the sensors."""

    def frame(self, i: int, t_ns: int, image: NDArray[np.uint8]) -> tuple[F64, VioStatus]:
        if i >= len(self.t_ns) or int(self.t_ns[i]) != t_ns:
            raise LocalizationError(f"{self.path}: recorded odometry does not match frame {i} of this flight")
        return self.T[i], self.status[i]

    def agl(self, p_odom: F64) -> float | None:
        return None


def make_odometry(flight: Any, conf: PipelineConf) -> VioOdometry:
    """The VIO of :mod:`runtime.vio` fed from the source's IMU and altitude sensors (``flight``: the sensor
    source, with its camera and IMU calibration)."""
    return VioOdometry(flight, conf)


def search_prior(fusion: Fusion | None) -> tuple[F64, F64] | None:
    """The fused position and covariance for a keyframe's region search, once a trusted alignment anchors the
    filter (status ``aligned``); ``None`` before, while lost, and for baselines without a filter."""
    if fusion is None or fusion.ekf is None or fusion.status is not FixStatus.ALIGNED:
        return None
    return fusion.ekf.x[:2].copy(), fusion.ekf.P[:2, :2].copy()


def make_query(pack: Any, flight: Any, conf: PipelineConf) -> Callable[[QueryJob], QueryResult]:
    """Keyframe -> top-K tiles with :class:`runtime.vpr.retrieval.Retriever`.

    The keyframe is orthorectified to a north-up view at the pack's ground resolution, centred on the point
    below the camera (so a matching tile's centre is the drone's position), with the VIO attitude (tilt)
    and the heading from, in order: the current alignment, the compass, or a search over
    ``n_rotations`` headings keeping the one whose best match scores highest. With a fused prior in the job
    (after a trusted alignment) the tiles near it are searched first (``conf.region``,
    :class:`runtime.vpr.large.RegionSearch`); ``extra["region"]`` says how each query was answered.
    ``conf.onnx_model`` describes with that ONNX export instead of torch (refused unless it is the pack's
    extractor).
    """
    from runtime.vpr.large import RegionSearch
    from runtime.vpr.prepare import ViewCentre
    from runtime.vpr.retrieval import Retriever

    onnx = None
    if conf.onnx_model is not None:
        from runtime.features.onnx_backend import open_for_pack

        onnx = open_for_pack(conf.onnx_model, pack)
    retriever = Retriever.from_pack(pack, extractor=onnx)
    region = RegionSearch(retriever.index, pack.grid, pack.tiles, conf.region)
    use_reg = conf.registration and conf.baseline is Baseline.FULL and can_register(pack)
    R_body_cam = flight.camera.T_body_cam_matrix[:3, :3]
    camera = flight.camera
    n_rot = max(1, int(retriever.conf.query.n_rotations))
    tiles = pack.tiles
    e0, n0, e1, n1 = pack.bounds
    lon_c, lat_c = pack.to_lonlat((e0 + e1) / 2, (n0 + n1) / 2)
    convergence = _grid_yaw_offset(pack, _scalar(lat_c), _scalar(lon_c))

    def query(job: QueryJob) -> QueryResult:
        R = job.R_odom_body
        R_level = rot_z(-math.atan2(R[1, 0], R[0, 0])) @ R  # the VIO tilt with its (arbitrary) yaw removed
        if job.yaw_map_body is not None:
            yaws, source = [job.yaw_map_body], job.heading_source
        elif job.compass_deg is not None:
            yaws, source = [math.pi / 2 - math.radians(job.compass_deg) + convergence], "compass"
        else:
            yaws, source = [2 * math.pi * i / n_rot for i in range(n_rot)], "search"
        agl = job.agl_m
        views = [retriever.prepare(job.image, camera=camera if agl else None, agl_m=agl,
                                   R_world_cam=rot_z(y) @ R_level @ R_body_cam, centre=ViewCentre.NADIR)
                 for y in yaws]
        desc = retriever.describe(list(views))
        found = region.search(desc, conf.top_k, job.prior)  # the whole map unless the prior's region answers
        best, tid = found.row, found.ids
        en = np.stack([tiles.easting[tid], tiles.northing[tid]], axis=1).astype(float)
        sc = found.scores.astype(float)
        extra: dict[str, Any] = {"heading_source": source, "yaw_map_body": yaws[best], "agl_m": agl,
                                 "region": found.record()}
        if use_reg and agl:
            extra["registered"] = _register(pack, views[best], tid, en, sc, conf, extra)
        return QueryResult(tid, sc, en, extra)

    return query


def _register(pack: Any, view: Any, tid: NDArray[np.int64], en: F64, scores: F64, conf: PipelineConf,
              extra: dict[str, Any]) -> tuple[F64, F64] | None:
    """Sub-tile registration (:mod:`runtime.localize.registration`) of the keyframe view against the kept
    cluster's best tile and its neighbours; ``(en, cov)`` of the camera's ground position, or None."""
    from runtime.localize.filtering import filter_candidates
    from runtime.localize.registration import reference_from_tiles, register

    obs = filter_candidates(en, scores, float(pack.grid.stride_m), conf.fusion.filter)
    if obs is None or len(tid) == 0:
        return None
    anchor = int(np.argmax(obs.keep))
    e, n = float(en[anchor, 0]), float(en[anchor, 1])
    near = [int(i) for i in pack.tiles_within(e, n, 1.5 * float(pack.grid.stride_m))]
    ids = [int(tid[anchor])] + [i for i in near if i != int(tid[anchor])]
    t = pack.tiles
    ref = reference_from_tiles(list(pack.tile_images(ids)), np.stack([t.easting[ids], t.northing[ids]], axis=1),
                               float(pack.grid.gsd_m))
    res = register(view.image, ref, query_valid=view.valid, query_m_per_px=view.m_per_px,
                   nadir_offset_en_m=view.centre_offset_en_m)
    extra["registration"] = {"ok": res.ok, "reason": res.reason.value if res.reason else None,
                             "inliers": res.n_inliers, "heading_correction_deg": float(res.heading_correction_deg)}
    if not res.ok:
        return None
    return np.asarray(res.en_map, float), np.asarray(res.cov_en, float)
