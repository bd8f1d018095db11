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
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from runtime.errors import ConfigError, LocalizationError
from runtime.localize.conf import PipelineConf, RunConf, resolve_when_busy, run_conf
from runtime.localize.fusion import Baseline
from runtime.localize.keyframes import KeyframeConf
from runtime.localize.loop import FrameLoop, MapGeometry
from runtime.localize.odometry import Odometry, RecordedOdometry, VioOdometry, make_odometry
from runtime.localize.query import (
    QueryJob,
    QueryResult,
    can_register,
    make_query,
    registration_yaw_map_odom,
    search_prior,
)
from runtime.localize.recorders import (
    TRUTH_DIR,
    OdometryLog,
    RetrievalLog,
    StripLog,
    TruthLog,
    abandon_on_error,
    finish_report,
    source_counts,
    start_report,
)
from runtime.localize.vio_ip import initial_pose_from_truth, truth_flight
from runtime.localize.worker import QueryWorker
from runtime.output import TrajectoryRow, TrajectoryWriter, read_retrievals, write_run_json
from runtime.pack.format import MAP_ACCURACY_KEY, TILE_IMAGES
from runtime.types import F64

VERSION = 1

__all__ = ["TRUTH_DIR", "VERSION", "Baseline", "KeyframeConf", "Odometry", "PipelineConf", "QueryJob", "QueryResult",
           "RecordedOdometry", "RunConf", "RunInputs", "VioOdometry", "can_register", "make_odometry", "make_query",
           "registration_yaw_map_odom", "run", "search_prior"]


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
    rc = with_map_accuracy(rc, pack)
    no_vpr = inputs.retrievals is not None or rc.pipeline.baseline is Baseline.VIO_IP
    # Pixels are needed by the VIO and the VPR; replaying recorded poses against recorded retrievals needs none.
    need_images = not no_vpr or not isinstance(odometry, RecordedOdometry)
    source = spec.open(decode_images=need_images)
    switch = sys.getswitchinterval()
    sys.setswitchinterval(rc.pipeline.gil_switch_ms / 1000.0)
    try:
        return _run(rc, inputs, spec, source, pack, say=progress or (lambda s: None), odometry=odometry,
                    sinks=sinks or (), meta=meta or {}, no_vpr=no_vpr, stop=stop)
    finally:
        sys.setswitchinterval(switch)
        source.close()


def with_map_accuracy(rc: RunConf, pack: Any) -> RunConf:
    """``rc`` with the map's accuracy resolved (``pipeline.fusion.map_accuracy_m``: the configured one, else
    the pack's declared one, else 0), so that ``run.json`` records the value the run used."""
    fc = rc.pipeline.fusion
    if fc.map_accuracy_m is not None:
        return rc
    acc = float(pack.manifest.get(MAP_ACCURACY_KEY) or 0.0)
    return replace(rc, pipeline=replace(rc.pipeline, fusion=replace(fc, map_accuracy_m=acc)))


def _run(rc: RunConf, inputs: RunInputs, spec: Any, source: Any, pack: Any, *, say: Callable[[str], None],
         odometry: Any, sinks: Sequence[Callable[[TrajectoryRow], object]], meta: dict[str, Any],
         no_vpr: bool, stop: threading.Event | None) -> dict[str, Any]:
    from runtime.sources import Stream

    conf = rc.pipeline
    flight = getattr(source, "flight", None)  # the opened flight folder (for VIO+IP's truth), if that is the source
    if conf.baseline is Baseline.VIO_IP:  # refuse a flight without the truth it needs before running it
        initial_pose_from_truth(truth_flight(source, spec), pack, 0)
    n_known = None if flight is None else len(flight.frame_t_ns)
    if n_known is not None and conf.max_frames is not None:
        n_known = min(conf.max_frames, n_known)
    if n_known is not None and n_known < 2:
        raise LocalizationError(f"{inputs.flight}: the flight has {n_known} camera frames; need at least 2")
    out = inputs.out
    out.mkdir(parents=True, exist_ok=True)
    live = bool(getattr(source, "live", False))
    # run.json's resolved config is the VIO's own (start_report), so it records the policy the run used
    vio = resolve_when_busy(rc.vio, paced=conf.realtime or live)
    odo = odometry if odometry is not None else make_odometry(source, vio)
    import scipy.stats  # noqa: F401  # the fusion's chi-square quantiles: a 1.5 s import, here, not in the first frame
    # make_query is looked up here, in this module, so a caller can wrap the keyframe query
    query_fn = None if no_vpr else make_query(pack, source, rc)
    external = _external_retrievals(inputs.retrievals, pack) if inputs.retrievals is not None else []
    notes: list[str] = list(getattr(flight, "notes", None) or [])  # truth, sensor samples left out (flight.reader)
    for note in notes:
        say(f"  note: {note}")
    notes += _check_registration(pack, conf, query_fn is not None, say)
    doc = start_report(rc, inputs, spec, source, pack, odo, n_known, notes, meta, VERSION)
    write_run_json(out, doc)
    worker: QueryWorker[QueryJob, QueryResult] | None = None
    if query_fn is not None:
        # A replay as fast as possible waits for VPR (every keyframe is queried); paced or live, the frame
        # path never waits: the stalest keyframe is dropped when VPR is busy.
        worker = QueryWorker(query_fn, conf.queue_size, blocking=not (conf.realtime or live),
                             synchronous=conf.sync_vpr, stall_s=conf.vpr_stall_s)
    odo_log = OdometryLog(out)
    truth = TruthLog(out / TRUTH_DIR, source, spec) if Stream.GNSS in source.streams else None
    ret_log = RetrievalLog(out, enabled=worker is not None)
    strip_log = StripLog(out if worker is not None else None)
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
                     say=say, n_known=n_known, strip_log=strip_log)
    try:
        with writer, abandon_on_error(odo_log, truth):
            loop.replay(source, stop)
    finally:
        if odometry is None:
            odo.close()  # the VIO's back end process
    ret_log.close()
    strip_log.close()
    wall = time.perf_counter() - loop.wall0
    odo_log.close()
    if truth is not None:
        doc["flight"]["path"] = str(truth.close())
    finish_report(doc, loop, inputs, spec, external, wall, notes)
    doc["counts"].update(source_counts(source))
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


