"""What a run records besides the trajectory (:mod:`runtime.output` writes that): the VIO poses
(``odometry.npz``), the VPR candidates (``retrievals.csv``, replayable with ``--retrievals``), the ground
truth a bag carries (``OUT/truth``), per-stage timings, and the run's report (``run.json``).

Every recorder is a by-product of the run: a write error (a full disk) is counted, never stops the fusion.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from runtime.localize.worker import Durations
from runtime.types import F64, VioStatus

TRUTH_DIR = "truth"
RETRIEVALS_CSV = "retrievals.csv"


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
