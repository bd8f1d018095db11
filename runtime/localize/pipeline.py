"""The staged localization pipeline behind ``foundloc run`` (FoundLoc, He et al. 2023, Fig. 2).

Where things are:

- the loop, and what runs on a frame: :mod:`.loop` (:class:`~runtime.localize.loop.FrameLoop`, one method per
  event: a sensor sample, a camera frame, finished VPR queries, a camera gap; its state in one dataclass);
- the odometry: :mod:`.odometry` (the VIO of :mod:`runtime.vio`, or the poses an earlier run recorded);
- the keyframe query (VPR and sub-tile registration): :mod:`.query`, run on its own thread by :mod:`.worker`
  (bounded queue dropping stale keyframes when VPR is busy);
- the fusion (filtering, alignment, the EKF, the covariance of every row): :mod:`.fusion`, with
  :mod:`.filtering`, :mod:`.alignment` and :mod:`.ekf`;
- what a run records besides the trajectory: :mod:`.recorders`; the run configuration: :mod:`.conf`.

Frame path (main thread, camera rate): read frame -> VIO -> keyframe selection (:mod:`.keyframes`) ->
fusion -> output row (:mod:`runtime.output`). VPR path: orthorectify the keyframe to a north-up view at the
pack's ground resolution and retrieve the top-K tiles (:mod:`runtime.vpr`). Results are fused by capture
timestamp as late measurements.

``RunInputs.retrievals`` replaces the VPR path by external candidates; ``Baseline`` selects the paper's
Table II methods. The VIO+IP baseline is the only one that reads ground truth (for its known initial pose).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from runtime.config import to_dict
from runtime.errors import ConfigError, LocalizationError
from runtime.localize.conf import PipelineConf, RunConf, run_conf
from runtime.localize.fusion import Baseline
from runtime.localize.keyframes import KeyframeConf
from runtime.localize.loop import FrameLoop, MapGeometry
from runtime.localize.odometry import Odometry, RecordedOdometry, VioOdometry, make_odometry, vio_conf_for
from runtime.localize.query import (
    QueryJob,
    QueryResult,
    can_register,
    make_query,
    registration_yaw_map_odom,
    search_prior,
)
from runtime.localize.recorders import TRUTH_DIR, OdometryLog, RetrievalLog, TruthLog, abandon_on_error
from runtime.localize.sensors import Nearest
from runtime.localize.vio_ip import initial_pose_from_truth, truth_flight
from runtime.localize.worker import QueryWorker
from runtime.output import TrajectoryRow, TrajectoryWriter, read_retrievals, write_run_json
from runtime.pack.format import TILE_IMAGES
from runtime.types import F64

VERSION = 1

__all__ = ["TRUTH_DIR", "VERSION", "Baseline", "KeyframeConf", "Odometry", "PipelineConf", "QueryJob", "QueryResult",
           "RecordedOdometry", "RunConf", "RunInputs", "VioOdometry", "can_register", "make_odometry", "make_query",
           "registration_yaw_map_odom", "run", "search_prior"]

# the names the sensor-stream tests of the runtime use for these (their public homes are the modules named)
_Nearest = Nearest
_OdometryLog = OdometryLog
_initial_pose_from_truth = initial_pose_from_truth


@dataclass(frozen=True)
class RunInputs:
    pack: Path
    flight: Path | None  # the flight folder (None when ``source`` names another kind)
    out: Path
    retrievals: Path | None = None
    source: Any = None  # runtime.sources.SourceSpec: a bag or live sensors instead of the flight folder


def run(conf: PipelineConf | RunConf, inputs: RunInputs, progress: Callable[[str], None] | None = None, *,
        odometry: Any = None, sinks: Sequence[Callable[[TrajectoryRow], object]] | None = None,
        meta: dict[str, Any] | None = None, stop: threading.Event | None = None) -> dict[str, Any]:
    """Localize the whole flight; writes ``trajectory.csv``, ``trajectory.tum``, ``run.json`` into ``out``,
    plus ``odometry.npz`` (the VIO poses) and ``retrievals.csv`` (the VPR candidates, replayable with
    ``retrievals``). ``conf``: the whole run configuration (:class:`RunConf`), or only its pipeline part (the
    VIO of its preset). ``odometry`` replaces the VIO by a :class:`RecordedOdometry` of an earlier run of the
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

    rc = conf if isinstance(conf, RunConf) else run_conf(conf)
    spec = inputs.source or SourceSpec(flight=inputs.flight)
    pack = MapPack.open(inputs.pack)
    no_vpr = inputs.retrievals is not None or rc.pipeline.baseline is Baseline.VIO_IP
    # Pixels are needed by the VIO and the VPR; replaying recorded poses against recorded retrievals needs none.
    need_images = not no_vpr or not isinstance(odometry, RecordedOdometry)
    source = spec.open(decode_images=need_images)
    try:
        return _run(rc, inputs, spec, source, pack, say=progress or (lambda s: None), odometry=odometry,
                    sinks=sinks or (), meta=meta or {}, no_vpr=no_vpr, stop=stop)
    finally:
        source.close()


def _run(rc: RunConf, inputs: RunInputs, spec: Any, source: Any, pack: Any, *, say: Callable[[str], None],
         odometry: Any, sinks: Sequence[Callable[[TrajectoryRow], object]], meta: dict[str, Any],
         no_vpr: bool, stop: threading.Event | None) -> dict[str, Any]:
    from runtime.sources import Stream

    conf = rc.pipeline
    flight = getattr(source, "flight", None)  # the opened flight folder (for VIO+IP's truth), if that is the source
    n_known = None if flight is None else len(flight.frame_t_ns)
    if n_known is not None and conf.max_frames is not None:
        n_known = min(conf.max_frames, n_known)
    if n_known is not None and n_known < 2:
        raise LocalizationError(f"{inputs.flight}: the flight has {n_known} camera frames; need at least 2")
    out = inputs.out
    out.mkdir(parents=True, exist_ok=True)
    odo = odometry if odometry is not None else make_odometry(source, rc.vio)
    # make_query is looked up here, in this module, so a caller can wrap the keyframe query
    query_fn = None if no_vpr else make_query(pack, source, conf, threads=rc.vpr.threads,
                                              exact_index=rc.vpr.exact_index)
    external = _external_retrievals(inputs.retrievals, pack) if inputs.retrievals is not None else []
    notes = _check_registration(pack, conf, query_fn is not None, say)
    doc = _start_doc(rc, inputs, spec, source, pack, odo, n_known, notes, meta)
    write_run_json(out, doc)
    worker: QueryWorker[QueryJob, QueryResult] | None = None
    if query_fn is not None:
        # A replay as fast as possible waits for VPR (every keyframe is queried); paced or live, the frame
        # path never waits: the stalest keyframe is dropped when VPR is busy.
        live = bool(getattr(source, "live", False))
        worker = QueryWorker(query_fn, conf.queue_size, blocking=not (conf.realtime or live),
                             synchronous=conf.sync_vpr, stall_s=conf.vpr_stall_s)
    odo_log = OdometryLog(out)
    truth = TruthLog(out / TRUTH_DIR, source, spec) if Stream.GNSS in source.streams else None
    ret_log = RetrievalLog(out, enabled=worker is not None)
    try:
        writer = TrajectoryWriter(out, conf.flush_every_s)
    except BaseException:
        odo_log.abandon()
        ret_log.close()
        raise
    e0, n0, e1, n1 = pack.bounds
    geometry = MapGeometry(float(pack.grid.stride_m), np.array([(e0 + e1) / 2, (n0 + n1) / 2]),
                           0.5 * math.hypot(e1 - e0, n1 - n0))
    loop = FrameLoop(conf, geometry=geometry, odometry=odo, worker=worker, external=external, writer=writer,
                     sinks=sinks, odometry_log=odo_log, retrieval_log=ret_log, truth=truth,
                     truth_flight=truth_flight(source, spec), pack=pack, live=bool(getattr(source, "live", False)),
                     has_range=Stream.RANGE in source.streams, has_heading=Stream.HEADING in source.streams,
                     say=say, n_known=n_known)
    with writer, abandon_on_error(odo_log, truth):
        loop.replay(source, stop)
    ret_log.close()
    wall = time.perf_counter() - loop.wall0
    odo_log.close()
    if truth is not None:
        doc["flight"]["path"] = str(truth.close())
    _finish_doc(doc, loop, inputs, spec, external, wall, notes)
    write_run_json(out, doc)
    return doc


def _check_registration(pack: Any, conf: PipelineConf, vpr: bool, say: Callable[[str], None]) -> list[str]:
    """Notes for ``run.json``: sub-tile registration needs the pack's tile images, checked before the flight."""
    notes: list[str] = []
    if not (vpr and conf.registration and conf.baseline is Baseline.FULL):
        return notes
    if not can_register(pack):
        notes.append(f"sub-tile registration skipped: the pack has no {TILE_IMAGES} (slimmed with mapbuild "
                     "export --onboard); fixes are tile-level")
        say(f"  note: {notes[-1]}")
    else:
        # Tile images are read lazily by the VPR worker, where a damaged pack would only show up as failed
        # queries: hash them once here so a tampered pack is refused before the flight starts.
        pack.verify_array(TILE_IMAGES)
    return notes


def _start_doc(rc: RunConf, inputs: RunInputs, spec: Any, source: Any, pack: Any, odo: Any, n_known: int | None,
               notes: list[str], meta: dict[str, Any]) -> dict[str, Any]:
    """``run.json`` as the run starts (``complete`` False): the whole resolved configuration, the VIO's with
    the flight's calibration (what the VIO runs with), so that ``foundloc run --conf run.json`` repeats it."""
    flight = getattr(source, "flight", None)
    # what `foundloc eval OUT` scores against by default: the flight folder; for a bag, OUT/truth once written
    # (the recording itself until then, which eval refuses by name when it holds no truth)
    truth_path = getattr(flight, "path", None) if flight is not None else spec.path
    vio = odo.vio.conf if isinstance(odo, VioOdometry) else vio_conf_for(source, rc.vio)
    return {
        "version": VERSION,
        "pack": {"path": str(inputs.pack), "pack_id": pack.pack_id, "crs_epsg": pack.crs.to_epsg(),
                 "stride_m": float(pack.grid.stride_m)},
        "flight": {"path": str(truth_path) if truth_path is not None else None, "frames": n_known,
                   "metadata": getattr(source, "metadata", None) or {}},
        "source": spec.describe(),
        "retrievals": str(inputs.retrievals) if inputs.retrievals else None,
        "config": to_dict(replace(rc, vio=vio)),
        "config_requested": to_dict(rc),
        "odometry": odo.name,
        "odometry_replay": str(odo.path) if isinstance(odo, RecordedOdometry) else None,
        "complete": False,
        "notes": notes,
        **meta,
    }


def _finish_doc(doc: dict[str, Any], loop: FrameLoop, inputs: RunInputs, spec: Any,
                external: Sequence[Any], wall: float, notes: list[str]) -> None:
    """``run.json`` of the finished run: counts, timings, errors (refuses a run that produced no track)."""
    st, worker, writer = loop.state, loop.worker, loop.writer
    doc["flight"]["frames"] = st.n_seen
    where = inputs.flight if inputs.flight is not None else spec.path
    if st.n_seen < 2:
        raise LocalizationError(f"{where}: the source delivered {st.n_seen} camera frames; need at least 2",
                                hint="check the camera (topic, device) or the recording")
    if st.fusion is None:  # only VIO+IP waits for the VIO: it never initialised on this (short) flight
        raise LocalizationError(f"{where}: the VIO did not initialise in {st.n_seen} frames, so the vio-ip "
                                "baseline has no known initial pose to start from", hint="use a longer flight")
    assert st.t0 is not None and st.t_last_frame is not None
    duration = (st.t_last_frame - st.t0) * 1e-9
    c = st.fusion.counts
    timings = loop.timer.summary()
    if loop.frame_latency.n:
        timings["frame_latency"] = loop.frame_latency.summary()
    if worker is not None:
        timings["vpr_query"] = worker.stats.busy_s.summary()
    doc.update(
        complete=True,
        interrupted=st.interrupted,
        wall_s=wall,
        flight_duration_s=duration,
        real_time_factor=duration / wall if wall > 0 else None,
        first_fix_s=(st.fusion.first_fix_ns - st.t0) * 1e-9 if st.fusion.first_fix_ns is not None else None,
        timings=timings,
        counts={
            "frames": c.frames - c.gap_rows, "retrievals": c.retrievals, "filtered_out": c.filtered_out,
            "alignments": c.alignments, "trusted_alignments": c.trusted_alignments, "reanchors": c.reanchors,
            "lost_events": c.lost_events, "updates": c.updates, "rejections": c.rejections,
            "keyframes_submitted": worker.stats.submitted if worker else len(external),
            "keyframes_dropped": worker.stats.dropped if worker else 0,
            "vpr_failures": worker.stats.failed if worker else 0, "late_frames": st.late_frames,
            "vio_resets": st.n_resets, "registered": st.n_registered, "heading_sources": st.heading_sources,
            "vpr_restarts": worker.stats.restarts if worker else 0, "bad_frames": st.n_bad,
            "output_write_errors": writer.write_errors + loop.retrieval_log.errors + loop.odometry_log.errors,
            "output_rows_lost": writer.rows_lost,
            "camera_frames": st.n_seen, "camera_gaps": c.camera_gaps, "gap_rows": c.gap_rows,
            "longest_camera_gap_s": c.longest_camera_gap_ns * 1e-9,
        },
        vpr_errors=st.vpr_errors,
        frame_errors=st.bad_frames,
    )
    if loop.odometry_log.errors:
        notes.append(f"odometry.npz not written: {loop.odometry_log.last_error}")


def _external_retrievals(path: Path, pack: Any) -> list[tuple[int, F64, F64]]:
    out = []
    en_tiles = pack.tiles.en
    for r in read_retrievals(path):
        if r.tile_ids is not None:
            bad = (r.tile_ids < 0) | (r.tile_ids >= len(en_tiles))
            if bad.any():
                raise ConfigError("retrievals", f"{path}: tile id {int(r.tile_ids[bad][0])} is not in the pack "
                                  f"(0..{len(en_tiles) - 1})", hint="tile ids must come from the pack in use")
            en = en_tiles[r.tile_ids]
        else:
            assert r.latlon is not None
            e, n = pack.from_lonlat(r.latlon[:, 1], r.latlon[:, 0])
            en = np.stack([np.asarray(e), np.asarray(n)], axis=1)
        out.append((r.t_ns, en, r.scores))
    return out


