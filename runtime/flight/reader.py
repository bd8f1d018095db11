"""Streaming reader of a flight recording (EuRoC/ASL layout plus optional sensors, see ``format``).

``Flight.open(path)`` parses and validates every CSV and YAML up front (they are small: a 10-minute flight's
IMU is 120 000 rows) and reads images only when iterated, one at a time. Every problem with what the localizer
uses (camera, IMU, range, baro, heading) is raised as a :class:`~runtime.errors.FlightFormatError` naming the
file and, for CSV content, the line. The one exception is a non-finite sample (``inf``, ``nan``) of range, baro or
heading, which real sensors write when out of range or on a dropout: it is left out and counted in
:attr:`Flight.notes` (a series with no finite sample is the sensor absent). IMU and camera values must be finite.

Ground truth (``state_groundtruth_estimate0``, ``gnss0``, ``gnss_cam0``) is never needed to localize: a real
flight may have none, or a truth another tool wrote with fewer columns. A problem there is a note in
:attr:`Flight.notes` (the same one-line message, and what the truth is still good for), never an error; the
consumers that need truth (``--baseline vio-ip``, ``foundloc eval``, benchmarks) say what they lack. The truth's
pose columns (timestamp, position, quaternion) are what makes it usable; velocity and biases are optional.
"""

from __future__ import annotations

import csv
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np
import yaml
from numpy.typing import NDArray

from runtime.camera import PinholeRadTan
from runtime.errors import FlightFormatError
from runtime.flight import format as ff
from runtime.geo import LocalENU

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


# --- CSV parsing --------------------------------------------------------------------------------------
def read_csv(
    path: Path, required: tuple[str, ...], *, text_columns: tuple[str, ...] = (), monotonic: bool = True,
    drop_nonfinite: bool = False,
) -> dict[str, Any]:
    """Columns of a sensor CSV by key (``format.column_key``): ``timestamp`` as int64 ns, text columns as
    lists of str, the other required columns as float64. Unknown columns are ignored; CRLF is accepted.

    A number that is not finite (``inf``, ``nan``) is an error unless ``drop_nonfinite``: then its row is left
    out of every column and ``_dropped`` counts the rows left out. Timestamps are checked on every row first,
    so a dropped row with a bad or repeated timestamp is still an error.
    """
    if not path.is_file():
        raise FlightFormatError(path, "required file is missing")
    header: list[str] | None = None
    rows: list[list[str]] = []
    line_nos: list[int] = []
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.reader(fh)
            for row in reader:
                if not row or all(not c.strip() for c in row):
                    continue
                if header is None:
                    header = [ff.column_key(c) for c in row]
                    continue
                rows.append(row)
                line_nos.append(reader.line_num)
    except UnicodeDecodeError as exc:
        # A damaged or binary file: name the line the bad byte is on.
        line = path.read_bytes()[: exc.start].count(b"\n") + 1
        raise FlightFormatError(path, f"not UTF-8 text (byte 0x{exc.object[exc.start]:02x})", line=line) from None
    except csv.Error as exc:
        raise FlightFormatError(path, f"not a CSV file ({exc})", line=len(line_nos) + 2) from None
    except OSError as exc:
        raise FlightFormatError(path, f"cannot read ({exc.strerror})") from None
    if header is None:
        raise FlightFormatError(path, "file is empty (no header line)", line=1)
    index = {k: i for i, k in enumerate(header)}
    missing = [k for k in required if k not in index]
    if missing:
        raise FlightFormatError(path, f"missing column(s) {missing}; header has {header}", line=1)
    out: dict[str, Any] = {}
    n = len(rows)
    width = max(index[k] for k in required) + 1
    short = [ln for row, ln in zip(rows, line_nos, strict=True) if len(row) < width]
    if short:
        raise FlightFormatError(path, f"row has fewer than the {width} columns the header needs", line=short[0])
    for key in required:
        col = index[key]
        if key not in text_columns:
            # Fast path: numpy parses the whole column; on failure the loops below find the bad line.
            try:
                arr0 = np.asarray([row[col] for row in rows], dtype=np.int64 if key == "timestamp" else np.float64)
            except (ValueError, OverflowError):
                pass
            else:
                if key == "timestamp" or drop_nonfinite or np.isfinite(arr0).all():
                    out[key] = arr0
                    continue
        if key in text_columns:
            vals: list[str] = []
            for row, ln in zip(rows, line_nos, strict=True):
                if col >= len(row) or not row[col].strip():
                    raise FlightFormatError(path, f"row has no value for column {key!r}", line=ln)
                vals.append(row[col].strip())
            out[key] = vals
        elif key == "timestamp":
            ts = np.empty(n, dtype=np.int64)
            for i, (row, ln) in enumerate(zip(rows, line_nos, strict=True)):
                try:
                    ts[i] = int(row[col].strip())
                except (IndexError, ValueError, OverflowError):
                    cell = row[col] if col < len(row) else "<missing>"
                    raise FlightFormatError(path, f"timestamp {cell!r} is not an integer (nanoseconds) in "
                                                  "the int64 range", line=ln) from None
            out[key] = ts
        else:
            arr = np.empty(n, dtype=np.float64)
            for i, (row, ln) in enumerate(zip(rows, line_nos, strict=True)):
                try:
                    arr[i] = float(row[col])
                except (IndexError, ValueError):
                    cell = row[col] if col < len(row) else "<missing>"
                    raise FlightFormatError(path, f"column {key!r}: {cell!r} is not a number", line=ln) from None
            bad = np.flatnonzero(~np.isfinite(arr))
            if bad.size and not drop_nonfinite:
                raise FlightFormatError(path, f"column {key!r} is not finite", line=line_nos[int(bad[0])])
            out[key] = arr
    if monotonic and "timestamp" in out and n > 1:
        bad = np.flatnonzero(np.diff(out["timestamp"]) <= 0)
        if bad.size:
            i = int(bad[0]) + 1
            raise FlightFormatError(path, f"timestamp {out['timestamp'][i]} does not increase "
                                          f"(previous {out['timestamp'][i - 1]})", line=line_nos[i])
    out["_lines"] = np.asarray(line_nos, dtype=np.int64)
    out["_dropped"] = 0
    if drop_nonfinite:
        numeric = [k for k in required if k != "timestamp" and k not in text_columns]
        keep = np.ones(n, dtype=bool)
        for key in numeric:
            keep &= np.isfinite(out[key])
        if not keep.all():
            for key in ("timestamp", "_lines", *numeric):
                out[key] = out[key][keep]
            for key in text_columns:
                if key in out:
                    out[key] = [v for v, k in zip(out[key], keep, strict=True) if k]
            out["_dropped"] = int(n - keep.sum())
    return out


def _read_yaml(path: Path, *, required: bool = True) -> dict[str, Any]:
    if not path.is_file():
        if required:
            raise FlightFormatError(path, "required file is missing")
        return {}
    try:
        d = yaml.safe_load(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise FlightFormatError(path, "not UTF-8 text") from None
    except RecursionError:
        raise FlightFormatError(path, "not valid YAML: nested too deeply") from None
    except yaml.YAMLError as exc:
        raise FlightFormatError(path, f"not valid YAML: {str(exc).splitlines()[0]}") from None
    if d is None:
        return {}
    if not isinstance(d, dict):
        raise FlightFormatError(path, "top level must be a mapping")
    return d


def _T_BS(d: dict[str, Any], path: Path) -> F64:
    T = d.get("T_BS")
    if T is None:
        return np.eye(4)
    if isinstance(T, dict):
        T = T.get("data")
    try:
        M = np.asarray(T, dtype=float).reshape(4, 4)
    except (TypeError, ValueError):
        raise FlightFormatError(path, "T_BS must hold 16 numbers (row-major 4x4)") from None
    R = M[:3, :3]
    if not np.isfinite(M).all() or not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
        raise FlightFormatError(path, "T_BS is not a rigid transform (finite, rotation block orthonormal, det +1)")
    return M


# --- data records --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time noise parameters as in Kalibr / EuRoC ``sensor.yaml``."""

    gyroscope_noise_density: float  # rad s^-1 Hz^-1/2
    gyroscope_random_walk: float  # rad s^-2 Hz^-1/2
    accelerometer_noise_density: float  # m s^-2 Hz^-1/2
    accelerometer_random_walk: float  # m s^-3 Hz^-1/2


@dataclass(frozen=True, eq=False)
class ImuData:
    t_ns: I64
    gyro: F64  # (N,3) rad/s in the IMU frame
    accel: F64  # (N,3) m/s^2 specific force in the IMU frame
    rate_hz: float
    noise: ImuNoise
    T_body_imu: F64

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass(frozen=True, eq=False)
class Series:
    """A scalar sensor (range, baro, heading): timestamps and values."""

    t_ns: I64
    values: F64

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass(frozen=True, eq=False)
class GnssSeries:
    t_ns: I64
    latitude: F64
    longitude: F64
    altitude: F64

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """Full state in the local ENU frame whose geodetic origin is ``origin``; body = IMU frame (FLU).

    ``origin`` is None when ``sensor.yaml`` gives none (stock EuRoC datasets): the truth is then only
    local, and consumers that need geodetic truth call :meth:`require_origin`."""

    t_ns: I64
    p_enu: F64  # (N,3) position of the body in ENU
    q_wxyz: F64  # (N,4) R_enu_body
    v_enu: F64 | None  # (N,3); None when the csv has no velocity columns
    b_gyro: F64 | None  # (N,3); None when the csv has no gyro-bias columns
    b_accel: F64 | None  # (N,3); None when the csv has no accelerometer-bias columns
    origin: LocalENU | None
    sensor_yaml: Path | None = None

    def __len__(self) -> int:
        return len(self.t_ns)

    def require(self, purpose: str, *fields: str) -> None:
        """A :class:`FlightFormatError` saying ``purpose`` needs the optional ``fields`` (``v_enu``, ``b_gyro``,
        ``b_accel``) that this truth lacks, naming their columns."""
        missing = [f for f in fields if getattr(self, f) is None]
        if missing:
            cols = [c for f in missing for c in ff.GROUNDTRUTH_OPTIONAL[f]]
            path = self.sensor_yaml.with_name(ff.DATA_CSV) if self.sensor_yaml else ff.GROUNDTRUTH
            raise FlightFormatError(path, f"{purpose} needs the ground-truth column(s) {cols}, which it lacks")

    def require_origin(self, purpose: str) -> LocalENU:
        """The geodetic origin, or a :class:`FlightFormatError` saying ``purpose`` needs one."""
        if self.origin is None:
            raise FlightFormatError(self.sensor_yaml or "state_groundtruth_estimate0/sensor.yaml",
                                    f"{purpose} needs the ground truth's geodetic origin, and there is none",
                                    hint="add origin: {latitude, longitude, altitude} to this sensor.yaml")
        return self.origin

    def R_enu_body(self) -> F64:
        """(N,3,3) rotations from the quaternions."""
        q = self.q_wxyz / np.linalg.norm(self.q_wxyz, axis=1, keepdims=True)
        w, x, y, z = q.T
        return np.stack([
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ], axis=1)


@dataclass(eq=False)
class Flight:
    """An opened flight recording. Images are read lazily by :meth:`images` / :meth:`image`."""

    path: Path
    camera: PinholeRadTan
    frame_t_ns: I64
    frame_files: list[Path]
    imu: ImuData
    range: Series | None = None
    baro: Series | None = None
    heading: Series | None = None
    gnss: GnssSeries | None = None
    gnss_cam: GnssSeries | None = None
    groundtruth: GroundTruth | None = None
    metadata: dict[str, Any] = field(default_factory=dict)
    # what was left out, one line each: a problem with the ground truth, non-finite range/baro/heading samples
    # (see the module docstring)
    notes: list[str] = field(default_factory=list)
    _frame_lines: I64 = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)

    def __len__(self) -> int:
        return len(self.frame_t_ns)

    @classmethod
    def open(cls, path: str | Path) -> Flight:
        root = Path(path)
        if not root.is_dir():
            raise FlightFormatError(root, "flight folder not found", hint="pass the folder that holds mav0/")
        mav = root / ff.MAV
        if not mav.is_dir():
            raise FlightFormatError(mav, "missing mav0/ folder (EuRoC/ASL layout expected)")
        cam_dir = mav / ff.CAM
        camera = PinholeRadTan.from_yaml(cam_dir / ff.SENSOR_YAML)
        cam = read_csv(cam_dir / ff.DATA_CSV, ff.keys(ff.CAM_COLUMNS), text_columns=("filename",))
        for f, ln in zip(cam["filename"], cam["_lines"], strict=True):
            pf = Path(f)
            if pf.is_absolute() or ".." in pf.parts or "\\" in f:
                raise FlightFormatError(cam_dir / ff.DATA_CSV, f"filename {f!r} must name a file inside data/",
                                        line=int(ln))
        files = [cam_dir / "data" / f for f in cam["filename"]]
        imu = _read_imu(mav / ff.IMU)
        metadata = _read_yaml(root / ff.FLIGHT_YAML, required=False)
        notes: list[str] = []
        return cls(
            path=root, camera=camera, frame_t_ns=cam["timestamp"], frame_files=files, imu=imu,
            range=_read_series(mav / ff.RANGE, ff.RANGE_COLUMNS, "range", notes),
            baro=_read_series(mav / ff.BARO, ff.BARO_COLUMNS, "baro", notes),
            heading=_read_series(mav / ff.HEADING, ff.HEADING_COLUMNS, "heading", notes),
            gnss=_truth(_read_gnss, mav / ff.GNSS, notes), gnss_cam=_truth(_read_gnss, mav / ff.GNSS_CAM, notes),
            groundtruth=_truth(lambda d: _read_groundtruth(d, notes), mav / ff.GROUNDTRUTH, notes),
            metadata=metadata, _frame_lines=cam["_lines"], notes=notes,
        )

    def image(self, i: int) -> NDArray[np.uint8]:
        """Frame ``i`` as an RGB uint8 array (H, W, 3)."""
        f = self.frame_files[i]
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            where = self.path / ff.MAV / ff.CAM / ff.DATA_CSV
            line = int(self._frame_lines[i]) if len(self._frame_lines) > i else None
            raise FlightFormatError(where, f"image {f.name} is missing or not readable", line=line)
        return np.ascontiguousarray(img[:, :, ::-1])

    def images(self, start: int = 0, stop: int | None = None, step: int = 1) -> Iterator[tuple[int, NDArray[np.uint8]]]:
        """Yield ``(t_ns, rgb)`` one frame at a time (nothing is cached)."""
        for i in range(start, len(self) if stop is None else min(stop, len(self)), step):
            yield int(self.frame_t_ns[i]), self.image(i)


def _read_imu(d: Path) -> ImuData:
    y = _read_yaml(d / ff.SENSOR_YAML)
    try:
        noise = ImuNoise(*(float(y[k]) for k in (
            "gyroscope_noise_density", "gyroscope_random_walk",
            "accelerometer_noise_density", "accelerometer_random_walk")))
        rate = float(y.get("rate_hz", 200.0))
    except (KeyError, TypeError, ValueError) as exc:
        raise FlightFormatError(d / ff.SENSOR_YAML, f"IMU noise field missing or malformed: {exc}") from None
    c = read_csv(d / ff.DATA_CSV, ff.keys(ff.IMU_COLUMNS))
    k = ff.keys(ff.IMU_COLUMNS)
    gyro = np.stack([c[k[1]], c[k[2]], c[k[3]]], axis=1)
    accel = np.stack([c[k[4]], c[k[5]], c[k[6]]], axis=1)
    return ImuData(c["timestamp"], gyro, accel, rate, noise, _T_BS(y, d / ff.SENSOR_YAML))


def _read_series(d: Path, columns: tuple[str, ...], sensor: str, notes: list[str]) -> Series | None:
    """A scalar sensor's samples, or None when it is absent. Real rangefinders write ``inf`` out of range and
    baros/compasses ``nan`` on a dropout: such samples are left out (and counted in ``notes``), not a reason to
    refuse the flight; a series with no finite sample at all is the sensor absent."""
    if not d.is_dir():
        return None
    path = d / ff.DATA_CSV
    c = read_csv(path, ff.keys(columns), drop_nonfinite=True)
    dropped: int = c["_dropped"]
    if dropped and len(c["timestamp"]) == 0:
        notes.append(f"{sensor} left out: all {dropped} samples of {path} are not finite (inf/nan); "
                     f"the flight runs as if it had no {sensor} sensor")
        return None
    if dropped:
        total = dropped + len(c["timestamp"])
        notes.append(f"{sensor}: {dropped} of {total} samples of {path} are not finite (inf/nan) and were "
                     "left out")
    return Series(c["timestamp"], c[ff.column_key(columns[1])])


def _read_gnss(d: Path) -> GnssSeries | None:
    if not d.is_dir():
        return None
    c = read_csv(d / ff.DATA_CSV, ff.keys(ff.GNSS_COLUMNS))
    return GnssSeries(c["timestamp"], c["latitude"], c["longitude"], c["altitude"])


_T = TypeVar("_T")


def _truth(read: Callable[[Path], _T | None], d: Path, notes: list[str]) -> _T | None:
    """``read(d)`` of a ground-truth folder, or None with the problem appended to ``notes`` (never raised)."""
    try:
        return read(d)
    except FlightFormatError as exc:
        notes.append(f"ground truth left out: {exc} (the localizer never uses it; --baseline vio-ip and foundloc "
                     "eval need it)")
        return None


def _read_groundtruth(d: Path, notes: list[str]) -> GroundTruth | None:
    """The truth of ``d``; a malformed origin or missing optional columns are noted, the rest is kept."""
    if not d.is_dir():
        return None
    # Stock EuRoC ground truth has a sensor.yaml without origin (or none at all): local truth only.
    y = _read_yaml(d / ff.SENSOR_YAML, required=False)
    o = y.get("origin")
    origin: LocalENU | None = None
    if o is not None:
        try:
            if not isinstance(o, dict):
                raise TypeError("origin is not a mapping")
            lat, lon, alt = float(o["latitude"]), float(o["longitude"]), float(o.get("altitude", 0.0))
            if not (np.isfinite([lat, lon, alt]).all() and abs(lat) <= 90 and abs(lon) <= 180):
                raise ValueError("out of range")
            origin = LocalENU(lat, lon, alt)
        except (TypeError, KeyError, ValueError):
            notes.append(f"ground truth without geodetic origin: {d / ff.SENSOR_YAML}: origin must be "
                         "{latitude, longitude, altitude} (degrees within range, metres); the truth is local only")
    k = ff.keys(ff.GROUNDTRUTH_COLUMNS)
    header = set(_header_keys(d / ff.DATA_CSV))
    present = {name: ff.keys(cols) for name, cols in ff.GROUNDTRUTH_OPTIONAL.items()
               if all(key in header for key in ff.keys(cols))}
    # the pose columns are required (read_csv names the missing ones), the others as far as the header has them
    c = read_csv(d / ff.DATA_CSV, k[:8] + tuple(key for keys in present.values() for key in keys))
    for name, names in ff.GROUNDTRUTH_OPTIONAL.items():
        if name not in present:
            notes.append(f"ground truth {d / ff.DATA_CSV} has no column(s) {list(names)}: its {name} is left out")

    def cols(*names: str) -> F64:
        return np.stack([c[n] for n in names], axis=1)

    opt = {name: cols(*keys) for name, keys in present.items()}
    return GroundTruth(c["timestamp"], cols(*k[1:4]), cols(*k[4:8]), opt.get("v_enu"), opt.get("b_gyro"),
                       opt.get("b_accel"), origin, d / ff.SENSOR_YAML)


def _header_keys(path: Path) -> list[str]:
    """Column keys of a CSV's header line ([] when it cannot be read: ``read_csv`` then names the problem)."""
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            for row in csv.reader(fh):
                if row and any(cell.strip() for cell in row):
                    return [ff.column_key(cell) for cell in row]
    except (OSError, UnicodeDecodeError, csv.Error):
        pass
    return []
