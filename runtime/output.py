"""Runtime outputs (``../shared/docs/flight-format.md``): ``trajectory.csv``, ``trajectory.tum``, ``run.json``,
and the reader of external retrievals (``foundloc run --retrievals FILE``).

``trajectory.csv`` ends with the optional ``hpl_m`` column (horizontal protection level, empty when not
computed); :func:`read_trajectory` reads files with and without it.

Writers are incremental: rows are flushed to the OS at least every ``flush_every_s`` of wall time, so a
killed process loses at most that much (the OS keeps what was flushed even on SIGKILL). ``run.json`` is
written at the start (configuration) and replaced atomically at the end (timings, counts), so it is
always a complete JSON document.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from runtime.errors import FlightFormatError
from runtime.types import FixStatus

TRAJECTORY_CSV = "trajectory.csv"
TRAJECTORY_TUM = "trajectory.tum"
RUN_JSON = "run.json"
# The contract's columns, then the optional ones: new columns only ever go at the end, so old files stay readable.
TRAJECTORY_REQUIRED = ("timestamp_ns", "latitude", "longitude", "easting", "northing", "std_e", "std_n", "status")
TRAJECTORY_COLUMNS = (*TRAJECTORY_REQUIRED, "hpl_m")


@dataclass(frozen=True)
class TrajectoryRow:
    t_ns: int
    lat: float
    lon: float
    easting: float
    northing: float
    std_e: float
    std_n: float
    status: FixStatus
    z: float = 0.0
    q_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)  # R_map_body
    hpl_m: float | None = None  # horizontal protection level (m); None: not computed


class TrajectoryWriter:
    """Appends one row per camera frame to ``trajectory.csv`` and ``trajectory.tum``.

    Disk full or another write error does not stop the flight: rows that cannot be written are kept in
    memory (up to ``max_pending`` rows, the oldest dropped beyond that and counted in ``rows_lost``), each
    file is cut back to its last complete row, and every later flush retries, so when space returns the
    files continue in order with no partial line. ``write_errors`` counts failed attempts; ``last_error``
    says why; ``degraded`` is True while rows wait.
    """

    _os_write = staticmethod(os.write)  # the one place bytes reach the disk (fault injection hooks here)

    def __init__(self, out_dir: Path, flush_every_s: float = 0.5, *, max_pending: int = 200_000) -> None:
        out_dir.mkdir(parents=True, exist_ok=True)
        self._fds = [os.open(out_dir / name, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
                     for name in (TRAJECTORY_CSV, TRAJECTORY_TUM)]
        self._good = [0, 0]  # bytes of complete rows in each file
        self._pending: list[list[bytes]] = [[], []]
        self._max_pending = max_pending
        self._flush_every = flush_every_s
        self._last_flush = time.monotonic()
        self.rows = 0
        self.rows_lost = 0
        self.write_errors = 0
        self.last_error: str | None = None
        self._queue(",".join(TRAJECTORY_COLUMNS) + "\n",
                    "# timestamp[s] x y z qx qy qz qw (map CRS metres; R_map_body)\n")
        self.flush()

    @property
    def degraded(self) -> bool:
        """True while a write failed and rows wait in memory (rows buffered between flushes are normal)."""
        return self.last_error is not None and bool(self._pending[0] or self._pending[1])

    def _queue(self, csv_line: str, tum_line: str) -> None:
        for k, line in enumerate((csv_line, tum_line)):
            self._pending[k].append(line.encode())
        if len(self._pending[0]) > self._max_pending:
            drop = len(self._pending[0]) - self._max_pending
            for k in range(2):
                del self._pending[k][1:1 + drop]  # keep the header line if it is still waiting
            self.rows_lost += drop

    def write(self, r: TrajectoryRow) -> None:
        qx, qy, qz, qw = r.q_xyzw
        hpl = "" if r.hpl_m is None else f"{r.hpl_m:.3f}"
        self._queue(
            f"{r.t_ns},{r.lat:.9f},{r.lon:.9f},{r.easting:.3f},{r.northing:.3f},{r.std_e:.3f},{r.std_n:.3f},"
            f"{r.status.value},{hpl}\n",
            f"{r.t_ns / 1e9:.9f} {r.easting:.4f} {r.northing:.4f} {r.z:.4f} {qx:.7f} {qy:.7f} {qz:.7f} {qw:.7f}\n",
        )
        self.rows += 1
        now = time.monotonic()
        if now - self._last_flush >= self._flush_every or self.degraded and len(self._pending[0]) > 10_000:
            self.flush()
            self._last_flush = now

    def flush(self) -> None:
        """Write what waits; on an error cut the file back to its last complete row and keep the rest."""
        for k, fd in enumerate(self._fds):
            if not self._pending[k]:
                continue
            data = b"".join(self._pending[k])
            try:
                view = memoryview(data)
                while view:
                    n = self._os_write(fd, view)
                    view = view[n:]
            except OSError as exc:
                self.write_errors += 1
                self.last_error = f"{exc.strerror or exc}"
                try:
                    os.ftruncate(fd, self._good[k])
                    os.lseek(fd, self._good[k], os.SEEK_SET)
                except OSError:
                    pass
                continue
            self._good[k] += len(data)
            self._pending[k].clear()
        if not (self._pending[0] or self._pending[1]):
            self.last_error = None  # the output recovered; write_errors keeps the count

    def close(self) -> None:
        self.flush()
        for fd in self._fds:
            with contextlib.suppress(OSError):  # a full disk must not lose the rows already written
                os.fsync(fd)
            os.close(fd)
        self._fds = []

    def __enter__(self) -> TrajectoryWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_run_json(out_dir: Path, doc: dict[str, Any]) -> Path:
    """Atomically (temp file + rename) write ``run.json``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / RUN_JSON
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(_jsonable(doc), indent=2, sort_keys=False) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


def _jsonable(o: Any) -> Any:
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.generic):
        return _jsonable(o.item())
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, Path):
        return str(o)
    return o


@dataclass(frozen=True)
class Trajectory:
    """``trajectory.csv`` read back (for ``foundloc eval`` and the GIS copies)."""

    t_ns: NDArray[np.int64]
    lat: NDArray[np.float64]
    lon: NDArray[np.float64]
    en: NDArray[np.float64]  # (N, 2) map CRS
    std: NDArray[np.float64]  # (N, 2)
    status: list[FixStatus]
    hpl_m: NDArray[np.float64]  # (N,) NaN where the row has none (always, for a file without the column)


def read_trajectory(path: Path) -> Trajectory:
    """Parse ``trajectory.csv``, with or without the optional ``hpl_m`` column (columns after the known ones are
    ignored). A last line without its newline, or malformed, is a killed run's partial row and is ignored:
    cut inside the last column it would still parse, to a wrong value."""
    if not path.is_file():
        raise FlightFormatError(path, "no trajectory.csv here", hint="pass the --out folder of `foundloc run`")
    with open(path, newline="", encoding="utf-8") as f:
        text = f.read()
    rows = list(csv.reader(io.StringIO(text)))
    header = [c.strip() for c in rows[0]] if rows else []
    if header[: len(TRAJECTORY_REQUIRED)] != list(TRAJECTORY_REQUIRED):
        raise FlightFormatError(path, f"header must start with {','.join(TRAJECTORY_REQUIRED)}", line=1)
    if len(rows) > 1 and not text.endswith("\n"):
        rows.pop()
    k_hpl = header.index("hpl_m") if "hpl_m" in header[len(TRAJECTORY_REQUIRED):] else None
    t, pos, st, hpl = [], [], [], []  # pos: lat, lon, easting, northing, std_e, std_n
    for i, row in enumerate(rows[1:], start=2):
        try:
            if len(row) != len(header):
                raise ValueError(f"expected {len(header)} fields, got {len(row)}")
            parsed = (int(row[0]), [float(c) for c in row[1:7]], FixStatus(row[7].strip()), _optional(row, k_hpl))
        except ValueError as exc:
            if i == len(rows):
                break  # a partial final line
            raise FlightFormatError(path, f"malformed row: {exc}", line=i) from None
        t.append(parsed[0])
        pos.append(parsed[1])
        st.append(parsed[2])
        hpl.append(parsed[3])
    p = np.array(pos, float).reshape(-1, 6)
    return Trajectory(np.array(t, np.int64), p[:, 0].copy(), p[:, 1].copy(), p[:, 2:4].copy(), p[:, 4:6].copy(), st,
                      np.array(hpl, float))


def _optional(row: list[str], k: int | None) -> float:
    """An optional numeric cell: NaN when empty or the file has no such column."""
    cell = row[k].strip() if k is not None else ""
    return float(cell) if cell else math.nan


# --- external retrievals --------------------------------------------------------------------------------
@dataclass(frozen=True)
class ExternalRetrieval:
    """Candidates of one keyframe, best first: tile ids (pack in use) or WGS84 positions."""

    t_ns: int
    tile_ids: NDArray[np.int64] | None
    latlon: NDArray[np.float64] | None  # (K, 2) lat, lon
    scores: NDArray[np.float64]


def read_retrievals(path: Path) -> list[ExternalRetrieval]:
    """Read ``--retrievals FILE`` in either form of the flight format (tile ids, or lat/lon positions)."""
    if not path.is_file():
        raise FlightFormatError(path, "retrievals file not found", hint="--retrievals takes a CSV file")
    with open(path, newline="", encoding="utf-8-sig") as f:
        rows = [r for r in csv.reader(f) if r and any(c.strip() for c in r)]
    if not rows:
        raise FlightFormatError(path, "empty retrievals file", line=1)
    header = [c.strip().lstrip("#").strip() for c in rows[0]]
    by_id = ["timestamp_ns", "rank", "tile_id", "score"]
    by_pos = ["timestamp_ns", "rank", "latitude", "longitude", "score"]
    if header[: len(by_pos)] == by_pos:
        positional = True
    elif header[: len(by_id)] == by_id:
        positional = False
    else:
        raise FlightFormatError(path, f"header must be {','.join(by_id)} or {','.join(by_pos)}", line=1)
    groups: dict[int, list[tuple[int, float, float, float]]] = {}
    for i, row in enumerate(rows[1:], start=2):
        try:
            t_ns, rank = int(row[0]), int(row[1])
            if positional:
                a, b, score = float(row[2]), float(row[3]), float(row[4])
            else:
                a, b, score = float(int(row[2])), math.nan, float(row[3])
        except (ValueError, IndexError):
            raise FlightFormatError(path, f"malformed row {row!r}", line=i) from None
        if not (math.isfinite(score) and math.isfinite(a) and (not positional or (abs(a) <= 90 and math.isfinite(b)
                                                                                 and abs(b) <= 180))):
            raise FlightFormatError(path, f"non-finite or out-of-range value in row {row!r}", line=i)
        groups.setdefault(t_ns, []).append((rank, a, b, score))
    out = []
    for t_ns in sorted(groups):
        g = sorted(groups[t_ns])
        scores = np.array([x[3] for x in g])
        if positional:
            out.append(ExternalRetrieval(t_ns, None, np.array([[x[1], x[2]] for x in g]), scores))
        else:
            out.append(ExternalRetrieval(t_ns, np.array([int(x[1]) for x in g], np.int64), None, scores))
    return out


def write_retrievals(path: Path, items: list[tuple[int, NDArray[np.int64], NDArray[np.float64]]]) -> None:
    """Write tile-id retrievals (``t_ns, tile_ids, scores`` per keyframe), e.g. to replay a run's VPR."""
    with open(path, "w", newline="", encoding="utf-8") as f:
        f.write("timestamp_ns,rank,tile_id,score\n")
        for t_ns, ids, scores in items:
            for r, (i, s) in enumerate(zip(ids, scores, strict=True)):
                f.write(f"{t_ns},{r},{int(i)},{float(s):.6f}\n")
