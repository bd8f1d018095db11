"""What a run records besides the trajectory (:mod:`runtime.output` writes that): the VIO poses
(``odometry.npz``), the VPR candidates (``retrievals.csv``, replayable with ``--retrievals``), the ground
truth a bag carries (``OUT/truth``), per-stage timings, and the run's report (``run.json``).

Every recorder is a by-product of the run: a write error (a full disk) is counted, never stops the fusion.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import shutil
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from runtime.config import to_dict
from runtime.errors import LocalizationError
from runtime.localize.conf import RunConf
from runtime.localize.odometry import RecordedOdometry, VioOdometry, vio_conf_for
from runtime.localize.worker import Durations
from runtime.types import F64, VioStatus

if TYPE_CHECKING:
    from runtime.localize.loop import FrameLoop

TRUTH_DIR = "truth"
RETRIEVALS_CSV = "retrievals.csv"
STRIPS_CSV = "strips.csv"


@dataclass
class Timer:
    """Per-stage durations (streaming histograms: bounded memory on long flights)."""

    samples: dict[str, Durations] = field(default_factory=dict)

    def add(self, name: str, dt: float) -> None:
        self.samples.setdefault(name, Durations()).add(dt)

    def summary(self) -> dict[str, dict[str, float]]:
        return {k: v.summary() for k, v in self.samples.items()}


class RetrievalLog:
    """``retrievals.csv``: the VPR candidates of this run, one row per candidate (a replay, whose input may be
    this very file, writes none: ``enabled`` False)."""

    def __init__(self, out: Path, enabled: bool) -> None:
        self.errors = 0
        self._f = open(out / RETRIEVALS_CSV if enabled else os.devnull, "w", encoding="utf-8")  # noqa: SIM115
        self._f.write("timestamp_ns,rank,tile_id,score\n")

    def add(self, t_ns: int, tile_ids: Any, scores: Any) -> None:
        try:  # the replay log is a by-product: a full disk must not stop the fusion
            for rank, (tid, sc) in enumerate(zip(tile_ids, scores, strict=True)):
                self._f.write(f"{t_ns},{rank},{int(tid)},{float(sc):.6f}\n")
            self._f.flush()
        except OSError:
            self.errors += 1

    def close(self) -> None:
        self._f.close()


class StripLog:
    """``strips.csv``: one row per strip match (:mod:`runtime.localize.strip`), accepted or not, with the map
    position it gives the newest keyframe: the diagnostics of the strongest evidence a run has (written only
    when strip matching runs; ``out`` None: nowhere)."""

    HEADER = ("timestamp_ns,easting,northing,std_e,std_n,yaw_map_odom_deg,peak,runner_up,accepted,full_search,"
              "n_yaws,track_m,cpu_ms,odom_x,odom_y,travel_m,scale,search\n")

    def __init__(self, out: Path | None) -> None:
        self.errors = 0
        self._path = None if out is None else out / STRIPS_CSV
        self._f: Any = None

    def add(self, m: Any) -> None:
        if self._path is None:
            return
        try:  # a by-product, like retrievals.csv: a full disk must not stop the fusion
            if self._f is None:
                self._f = open(self._path, "w", encoding="utf-8")  # noqa: SIM115
                self._f.write(self.HEADER)
            sd = np.sqrt(np.diag(m.cov))
            self._f.write(f"{m.t_ns},{m.en_map[0]:.3f},{m.en_map[1]:.3f},{sd[0]:.3f},{sd[1]:.3f},"
                          f"{math.degrees(m.yaw_map_odom):.3f},{m.peak:.5f},{m.runner_up:.5f},{int(m.accepted)},"
                          f"{int(m.full_search)},{m.n_yaws},{m.track_m:.1f},{1e3 * m.cpu_s:.1f},{m.p_odom[0]:.3f},"
                          f"{m.p_odom[1]:.3f},{m.travel_m:.1f},{m.scale:.3f},{m.record()['search']}\n")
            self._f.flush()
        except OSError:
            self.errors += 1

    def close(self) -> None:
        if self._f is not None:
            self._f.close()


class OdometryLog:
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
def abandon_on_error(odo_log: OdometryLog, truth: Any) -> Iterator[None]:
    """A run that fails leaves no side files of ``odometry.npz`` behind (the trajectory stays as written)."""
    try:
        yield
    except BaseException:
        odo_log.abandon()
        if truth is not None:
            truth.close()
        raise


class TruthLog:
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


# --- the run's report (run.json) ------------------------------------------------------------------------
def start_report(rc: RunConf, inputs: Any, spec: Any, source: Any, pack: Any, odo: Any, n_known: int | None,
                 notes: list[str], meta: dict[str, Any], version: int) -> dict[str, Any]:
    """``run.json`` as the run starts (``complete`` False): the whole resolved configuration, the VIO's with
    the flight's calibration (what the VIO runs with), so that ``foundloc run --conf run.json`` repeats it."""
    flight = getattr(source, "flight", None)
    # what `foundloc eval OUT` scores against by default: the flight folder; for a bag, OUT/truth once written
    # (the recording itself until then, which eval refuses by name when it holds no truth)
    truth_path = getattr(flight, "path", None) if flight is not None else spec.path
    vio = odo.vio.conf if isinstance(odo, VioOdometry) else vio_conf_for(source, rc.vio)
    return {
        "version": version,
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


def vio_counts(odometry: Any) -> dict[str, int]:
    """The VIO's own counts (a recorded odometry has none): back end processes started again (each one a reset)."""
    vio = getattr(odometry, "vio", None)
    if vio is None:
        return {}
    return {"vio_backend_restarts": int(getattr(vio.backend, "restarts", 0))}


def source_counts(source: Any) -> dict[str, int]:
    """What the source itself dropped: a live camera's frames beyond its queue (``frames_dropped``: the loop fell
    behind the camera) and samples that came too late to be used (``late_samples``); nothing for a recording."""
    stats = getattr(source, "stats", None)
    if not isinstance(stats, dict) or "frames_dropped" not in stats:
        return {}
    return {"frames_dropped": int(stats["frames_dropped"]), "late_samples": int(stats.get("late", 0))}


def vio_busy_counts(odometry: Any) -> dict[str, int | None]:
    """Keyframes whose frame waited for the back end's process, and keyframes moved to a later frame instead (paced
    and live runs), both when the machine was slower than a keyframe interval: figures of the machine, beside the
    timings, not counts of the result (None: no such VIO)."""
    stats = getattr(getattr(odometry, "vio", None), "stats", None)
    if stats is None:
        return {"vio_backend_waits": None, "vio_backend_deferred": None}
    return {"vio_backend_waits": int(stats.backend_waits), "vio_backend_deferred": int(stats.backend_deferred)}


def finish_report(doc: dict[str, Any], loop: FrameLoop, inputs: Any, spec: Any,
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
    cpu_timings = loop.cpu.summary()
    if worker is not None:
        cpu_timings["vpr_query"] = worker.stats.busy_cpu_s.summary()
    doc.update(
        complete=True,
        interrupted=st.interrupted,
        wall_s=wall,
        flight_duration_s=duration,
        real_time_factor=duration / wall if wall > 0 else None,
        first_fix_s=(st.fusion.first_fix_ns - st.t0) * 1e-9 if st.fusion.first_fix_ns is not None else None,
        timings=timings,  # wall time per stage; cpu_timings: the CPU time of the thread that ran it
        cpu_timings=cpu_timings,
        **vio_busy_counts(loop.odometry),
        counts={
            "frames": c.frames - c.gap_rows, "retrievals": c.retrievals, "filtered_out": c.filtered_out,
            "alignments": c.alignments, "trusted_alignments": c.trusted_alignments, "reanchors": c.reanchors,
            "lost_events": c.lost_events, "lost_reasons": c.lost_reasons, "odometry_jumps": c.odometry_jumps,
            "restart_keyframes": c.restart_keyframes,
            "integrity": dataclasses.asdict(st.fusion.integrity.counts), "updates": c.updates,
            "rejections": c.rejections,
            "keyframes_submitted": worker.stats.submitted if worker else len(external),
            "keyframes_dropped": worker.stats.dropped if worker else 0,
            "vpr_failures": worker.stats.failed if worker else 0, "late_frames": st.late_frames,
            "vio_resets": st.n_resets, "registered": st.n_registered, "strip": st.strip.record(),
            "heading_sources": st.heading_sources,
            "vpr_restarts": worker.stats.restarts if worker else 0, "bad_frames": st.n_bad,
            "output_write_errors": (writer.write_errors + loop.retrieval_log.errors + loop.odometry_log.errors
                                    + loop.strip_log.errors),
            "output_rows_lost": writer.rows_lost,
            "camera_frames": st.n_seen, "camera_gaps": c.camera_gaps, "gap_rows": c.gap_rows,
            "longest_camera_gap_s": c.longest_camera_gap_ns * 1e-9,
            **vio_counts(loop.odometry),
        },
        vpr_errors=st.vpr_errors,
        frame_errors=st.bad_frames,
    )
    if loop.odometry_log.errors:
        notes.append(f"odometry.npz not written: {loop.odometry_log.last_error}")
