"""Writer of flight recordings (used by the simulator and by ``foundloc convert``).

Frames are written as they come (``add_frame``), so a long flight never sits in memory.
"""

from __future__ import annotations

from pathlib import Path
from types import TracebackType
from typing import IO, Any

import cv2
import numpy as np
import yaml
from numpy.typing import ArrayLike, NDArray

from runtime.camera import PinholeRadTan
from runtime.errors import FlightFormatError
from runtime.flight import format as ff
from runtime.flight.reader import ImuNoise
from runtime.geo import LocalENU


def write_csv(path: Path, columns: tuple[str, ...], t_ns: ArrayLike, values: ArrayLike | None,
              fmt: str = "%.12g") -> None:
    """One sensor CSV: integer timestamps then float columns (``values`` (N,) or (N,k))."""
    path.parent.mkdir(parents=True, exist_ok=True)
    t = np.asarray(t_ns, dtype=np.int64)
    if np.any(np.diff(t) <= 0):
        raise FlightFormatError(path, "timestamps to write do not increase")
    lines = [",".join(columns)]
    if values is None:
        lines += [str(v) for v in t.tolist()]
    else:
        v = np.asarray(values, dtype=float).reshape(len(t), -1)
        row_fmt = ",".join([fmt] * v.shape[1])
        lines += [f"{ti},{row_fmt % tuple(row)}" for ti, row in zip(t.tolist(), v.tolist(), strict=True)]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def _T_dict(T: ArrayLike) -> dict[str, Any]:
    return {"cols": 4, "rows": 4, "data": [float(v) for v in np.asarray(T, float).reshape(-1)]}


class FlightWriter:
    """Writes ``root/mav0/...`` and ``root/flight.yaml``. Use as a context manager."""

    def __init__(self, root: str | Path, *, image_format: str = "png", jpeg_quality: int = 92) -> None:
        self.root = Path(root)
        self.mav = self.root / ff.MAV
        if image_format not in ("png", "jpg"):
            raise ValueError(f"image_format must be png or jpg, not {image_format!r}")
        self.image_format = image_format
        self.jpeg_quality = int(jpeg_quality)
        self._cam_csv: IO[str] | None = None
        self._last_frame_t: int | None = None
        self.n_frames = 0

    # --- camera -----------------------------------------------------------------------------------
    def write_camera(self, camera: PinholeRadTan) -> None:
        d = self.mav / ff.CAM
        (d / "data").mkdir(parents=True, exist_ok=True)
        camera.write_yaml(d / ff.SENSOR_YAML)
        self._cam_csv = open(d / ff.DATA_CSV, "w", encoding="utf-8", newline="\n")  # noqa: SIM115
        self._cam_csv.write(",".join(ff.CAM_COLUMNS) + "\n")

    def add_frame(self, t_ns: int, image_rgb: NDArray[np.uint8]) -> Path:
        if self._cam_csv is None:
            raise RuntimeError("write_camera() must come before add_frame()")
        t = int(t_ns)
        if self._last_frame_t is not None and t <= self._last_frame_t:
            raise FlightFormatError(self.mav / ff.CAM / ff.DATA_CSV, f"frame timestamp {t} does not increase")
        name = f"{t}.{self.image_format}"
        path = self.mav / ff.CAM / "data" / name
        bgr = np.ascontiguousarray(np.asarray(image_rgb, dtype=np.uint8)[:, :, ::-1])
        params = [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality] if self.image_format == "jpg" else \
            [cv2.IMWRITE_PNG_COMPRESSION, 1]
        if not cv2.imwrite(str(path), bgr, params):
            raise FlightFormatError(path, "could not write image")
        self._cam_csv.write(f"{t},{name}\n")
        self._last_frame_t = t
        self.n_frames += 1
        return path

    # --- IMU and scalar sensors -------------------------------------------------------------------------
    def write_imu(self, t_ns: ArrayLike, gyro: ArrayLike, accel: ArrayLike, *, rate_hz: float, noise: ImuNoise,
                  T_body_imu: ArrayLike | None = None, accelerometer_bias: ArrayLike | None = None) -> None:
        """``accelerometer_bias``: an offline calibration (m/s^2, IMU frame), written as the optional
        ``accelerometer_bias`` key that :func:`runtime.vio.pipeline.flight_acc_bias` reads."""
        d = self.mav / ff.IMU
        d.mkdir(parents=True, exist_ok=True)
        y = {
            "sensor_type": "imu", "comment": "FoundLoc IMU (body = IMU frame, FLU)",
            "T_BS": _T_dict(np.eye(4) if T_body_imu is None else T_body_imu), "rate_hz": float(rate_hz),
            "gyroscope_noise_density": noise.gyroscope_noise_density,
            "gyroscope_random_walk": noise.gyroscope_random_walk,
            "accelerometer_noise_density": noise.accelerometer_noise_density,
            "accelerometer_random_walk": noise.accelerometer_random_walk,
        }
        if accelerometer_bias is not None:
            y["accelerometer_bias"] = [float(v) for v in np.asarray(accelerometer_bias, float).reshape(3)]
        (d / ff.SENSOR_YAML).write_text(yaml.safe_dump(y, sort_keys=False))
        write_csv(d / ff.DATA_CSV, ff.IMU_COLUMNS, t_ns, np.hstack([np.asarray(gyro), np.asarray(accel)]))

    def _series(self, folder: str, columns: tuple[str, ...], t_ns: ArrayLike, values: ArrayLike,
                sensor: dict[str, Any]) -> None:
        d = self.mav / folder
        d.mkdir(parents=True, exist_ok=True)
        (d / ff.SENSOR_YAML).write_text(yaml.safe_dump(sensor, sort_keys=False))
        write_csv(d / ff.DATA_CSV, columns, t_ns, values)

    def write_range(self, t_ns: ArrayLike, range_m: ArrayLike, **sensor: Any) -> None:
        self._series(ff.RANGE, ff.RANGE_COLUMNS, t_ns, range_m, {"sensor_type": "rangefinder", **sensor})

    def write_baro(self, t_ns: ArrayLike, altitude_m: ArrayLike, **sensor: Any) -> None:
        self._series(ff.BARO, ff.BARO_COLUMNS, t_ns, altitude_m, {"sensor_type": "barometer", **sensor})

    def write_heading(self, t_ns: ArrayLike, heading_deg: ArrayLike, **sensor: Any) -> None:
        self._series(ff.HEADING, ff.HEADING_COLUMNS, t_ns, heading_deg, {"sensor_type": "compass", **sensor})

    def write_gnss(self, t_ns: ArrayLike, lat: ArrayLike, lon: ArrayLike, alt: ArrayLike, *,
                   folder: str = ff.GNSS, **sensor: Any) -> None:
        vals = np.stack([np.asarray(lat, float), np.asarray(lon, float), np.asarray(alt, float)], axis=1)
        d = self.mav / folder
        d.mkdir(parents=True, exist_ok=True)
        (d / ff.SENSOR_YAML).write_text(yaml.safe_dump({"sensor_type": "gnss", **sensor}, sort_keys=False))
        write_csv(d / ff.DATA_CSV, ff.GNSS_COLUMNS, t_ns, vals, fmt="%.10f")

    def write_groundtruth(self, t_ns: ArrayLike, p_enu: ArrayLike, q_wxyz: ArrayLike, v_enu: ArrayLike,
                          b_gyro: ArrayLike, b_accel: ArrayLike, origin: LocalENU, **sensor: Any) -> None:
        d = self.mav / ff.GROUNDTRUTH
        d.mkdir(parents=True, exist_ok=True)
        y = {"sensor_type": "visual-inertial", "comment": "ground truth, local ENU; body = IMU frame (FLU)",
             "origin": {"latitude": origin.lat0, "longitude": origin.lon0, "altitude": origin.alt0},
             "T_BS": _T_dict(np.eye(4)), **sensor}
        (d / ff.SENSOR_YAML).write_text(yaml.safe_dump(y, sort_keys=False))
        vals = np.hstack([np.asarray(a, float) for a in (p_enu, q_wxyz, v_enu, b_gyro, b_accel)])
        write_csv(d / ff.DATA_CSV, ff.GROUNDTRUTH_COLUMNS, t_ns, vals)

    def write_metadata(self, metadata: dict[str, Any]) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / ff.FLIGHT_YAML).write_text(yaml.safe_dump(metadata, sort_keys=False))

    # --- lifecycle ----------------------------------------------------------------------------------
    def close(self) -> None:
        if self._cam_csv is not None:
            self._cam_csv.close()
            self._cam_csv = None

    def __enter__(self) -> FlightWriter:
        return self

    def __exit__(self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None) -> None:
        self.close()
