"""Pinhole camera with radial-tangential distortion, as in EuRoC ``sensor.yaml`` (camera frame: OpenCV)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import ArrayLike, NDArray

from runtime.errors import FlightFormatError
from runtime.frames import R_body_cam_nadir, make_T

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class PinholeRadTan:
    """Intrinsics ``[fu, fv, cu, cv]``, distortion ``[k1, k2, p1, p2]``, image size, rate, mounting."""

    width: int
    height: int
    fu: float
    fv: float
    cu: float
    cv: float
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    rate_hz: float = 24.0
    T_body_cam: tuple[tuple[float, ...], ...] = field(
        default_factory=lambda: tuple(tuple(r) for r in make_T(R_body_cam_nadir, [0, 0, 0]).tolist())
    )

    # --- construction -------------------------------------------------------------------------------
    @classmethod
    def from_hfov(
        cls, width: int = 640, height: int = 512, hfov_deg: float = 100.0, *, rate_hz: float = 24.0,
        distortion: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0),
    ) -> PinholeRadTan:
        """Square pixels, principal point at the centre, horizontal field of view ``hfov_deg``."""
        f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        k1, k2, p1, p2 = distortion
        return cls(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0, k1, k2, p1, p2, rate_hz)

    @classmethod
    def from_yaml(cls, path: str | Path) -> PinholeRadTan:
        path = Path(path)
        try:
            d = yaml.safe_load(path.read_text())
        except FileNotFoundError:
            raise FlightFormatError(path, "camera sensor.yaml not found",
                                    hint="pass --camera PATH/sensor.yaml") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise FlightFormatError(path, f"cannot read as text ({type(exc).__name__})") from None
        except yaml.YAMLError as exc:
            raise FlightFormatError(path, f"not valid YAML: {exc}") from None
        return cls.from_dict(d, source=path)

    @classmethod
    def from_dict(cls, d: Any, *, source: object = "<camera>") -> PinholeRadTan:
        if not isinstance(d, dict):
            raise FlightFormatError(source, "camera description must be a mapping")
        try:
            w, h = (int(v) for v in d["resolution"])
            fu, fv, cu, cv_ = (float(v) for v in d["intrinsics"])
            dist = [float(v) for v in d.get("distortion_coefficients", [0, 0, 0, 0])]
            model = d.get("camera_model", "pinhole")
            dmodel = d.get("distortion_model", "radial-tangential")
        except (KeyError, TypeError, ValueError) as exc:
            raise FlightFormatError(source, f"camera field missing or malformed: {exc}",
                                    hint="needs resolution, intrinsics, distortion_coefficients") from None
        if model != "pinhole":
            raise FlightFormatError(source, f"camera_model {model!r} is not supported (only 'pinhole')")
        if dmodel not in ("radial-tangential", "radtan", "plumb_bob", "none"):
            raise FlightFormatError(source, f"distortion_model {dmodel!r} is not supported (radial-tangential)")
        if any(v != 0.0 for v in dist[4:]):
            raise FlightFormatError(source, f"distortion_coefficients {dist}: only [k1, k2, p1, p2] are supported "
                                    "(radial-tangential); a non-zero k3 or higher would be ignored",
                                    hint="recalibrate with the 4-coefficient radtan model")
        if dmodel == "none":
            dist = [0.0] * 4  # the model says the pixels are undistorted, whatever coefficients are listed
        if len(dist) < 4:
            dist = dist + [0.0] * (4 - len(dist))
        T = d.get("T_BS")
        if isinstance(T, dict):
            T = T.get("data")
        try:
            T_body_cam = (np.asarray(T, dtype=float).reshape(4, 4) if T is not None
                          else make_T(R_body_cam_nadir, [0, 0, 0]))
            rate = float(d.get("rate_hz", 24.0))
        except (TypeError, ValueError):
            raise FlightFormatError(source, "T_BS must hold 16 numbers (row-major 4x4) and rate_hz a number") from None
        if not (w > 0 and h > 0 and np.isfinite([fu, fv, cu, cv_, *dist, rate]).all() and fu > 0 and fv > 0
                and rate > 0 and np.isfinite(T_body_cam).all()):
            raise FlightFormatError(source, "camera resolution, intrinsics and rate_hz must be positive and finite, "
                                    "distortion finite")
        return cls(w, h, fu, fv, cu, cv_, dist[0], dist[1], dist[2], dist[3], rate,
                   tuple(tuple(r) for r in T_body_cam.tolist()))

    def to_dict(self) -> dict[str, Any]:
        return {
            "sensor_type": "camera",
            "comment": "FoundLoc pinhole radial-tangential camera",
            "T_BS": {"cols": 4, "rows": 4, "data": [v for row in self.T_body_cam for v in row]},
            "rate_hz": self.rate_hz,
            "resolution": [self.width, self.height],
            "camera_model": "pinhole",
            "intrinsics": [self.fu, self.fv, self.cu, self.cv],
            "distortion_model": "radial-tangential",
            "distortion_coefficients": [self.k1, self.k2, self.p1, self.p2],
        }

    def write_yaml(self, path: str | Path) -> None:
        Path(path).write_text(yaml.safe_dump(self.to_dict(), sort_keys=False))

    # --- geometry -----------------------------------------------------------------------------------
    @property
    def K(self) -> F64:
        return np.array([[self.fu, 0.0, self.cu], [0.0, self.fv, self.cv], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> F64:
        return np.array([self.k1, self.k2, self.p1, self.p2])

    @property
    def T_body_cam_matrix(self) -> F64:
        return np.asarray(self.T_body_cam, dtype=float)

    @property
    def hfov_deg(self) -> float:
        return math.degrees(2 * math.atan2(self.width / 2.0, self.fu))

    def distort_normalized(self, xy: ArrayLike) -> F64:
        """Apply radial-tangential distortion to normalised image coordinates (N,2)."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        return np.stack(self.distort_xy(xy[:, 0], xy[:, 1]), axis=1)

    def distort_xy(self, x: F64, y: F64) -> tuple[F64, F64]:
        """:meth:`distort_normalized` of coordinates held as two arrays of any one shape (an image grid)."""
        r2 = x * x + y * y
        radial = 1 + self.k1 * r2 + self.k2 * r2 * r2
        xd = x * radial + 2 * self.p1 * x * y + self.p2 * (r2 + 2 * x * x)
        yd = y * radial + self.p1 * (r2 + 2 * y * y) + 2 * self.p2 * x * y
        return xd, yd

    def project(self, p_cam: ArrayLike) -> F64:
        """Pixel coordinates (N,2) of camera-frame points (N,3) with z > 0."""
        p = np.asarray(p_cam, dtype=float).reshape(-1, 3)
        xy = p[:, :2] / p[:, 2:3]
        d = self.distort_normalized(xy)
        return np.stack([self.fu * d[:, 0] + self.cu, self.fv * d[:, 1] + self.cv], axis=1)

    def undistort_to_normalized(self, uv: ArrayLike) -> F64:
        """Normalised undistorted coordinates (N,2) of distorted pixels (N,2)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
        if not self.dist.any():
            out = (uv.reshape(-1, 2) - [self.cu, self.cv]) / [self.fu, self.fv]
            return np.asarray(out, dtype=float)
        # Fixed-point inversion of the distortion (as OpenCV's undistortPoints), iterated to convergence:
        # OpenCV's default 5 iterations leave ~0.1 px errors at the corners of a 100-degree lens.
        target = (uv.reshape(-1, 2) - [self.cu, self.cv]) / [self.fu, self.fv]
        xy = target.copy()
        for _ in range(50):
            err = self.distort_normalized(xy) - target
            xy = xy - err
            if float(np.abs(err).max(initial=0.0)) < 1e-12:
                break
        return np.asarray(xy, dtype=float)

    def bearings(self, uv: ArrayLike) -> F64:
        """Unit rays (N,3) in the camera frame through distorted pixels (N,2)."""
        xy = self.undistort_to_normalized(uv)
        r = np.hstack([xy, np.ones((len(xy), 1))])
        return np.asarray(r / np.linalg.norm(r, axis=1, keepdims=True), dtype=float)
