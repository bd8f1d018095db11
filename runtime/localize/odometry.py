"""The frame-path odometry: adapters over :mod:`runtime.vio` (the VIO fed with the source's sensors) and over
the poses an earlier run recorded (``odometry.npz``, for replays of the baselines on one VIO pass)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from runtime.errors import ConfigError, LocalizationError
from runtime.types import F64, VioStatus
from runtime.vio.conf import VioConf
from runtime.vio.predict import PosePrediction

NO_IMAGE = np.zeros((1, 1, 3), np.uint8)  # what a non-keyframe carries past the VIO


class Odometry(Protocol):
    """The frame-path odometry. Optionally also ``predict(t_ns)`` -> :class:`PosePrediction` from the IMU
    alone, for rows during a camera gap, and ``last_cov`` (the 6x6 pose covariance of the last frame)."""

    def feed(self, sample: Any) -> None:
        """A non-camera sample of the source (IMU, range, baro, ...), in time order."""
        ...

    def frame(self, i: int, t_ns: int, image: NDArray[np.uint8]) -> tuple[F64, VioStatus]:
        """4x4 ``T_odom_body`` and status at frame ``i`` (the samples up to ``t_ns`` have been fed)."""
        ...

    def agl(self, p_odom: F64) -> float | None:
        """Height above the ground the odometry estimated at ``p_odom`` (None: unknown)."""
        ...

    @property
    def name(self) -> str: ...


def calibration(source: Any) -> Any:
    """What the VIO configuration reads from a flight (:func:`runtime.vio.pipeline.conf_for_flight`), for any
    source: a flight folder as it is; a bag or live sensors as their camera and IMU calibration (``--imu-yaml``;
    its accelerometer-bias calibration travels in the IMU spec, where ``flight_acc_bias`` reads it)."""
    if getattr(source, "flight", None) is not None or hasattr(source, "metadata"):
        return source  # a flight folder (its sensor.yaml holds the calibration)
    import types

    return types.SimpleNamespace(camera=source.camera, imu=source.imu, path=None, metadata={})


def vio_conf_for(source: Any, conf: VioConf) -> VioConf:
    """``conf`` with the source's IMU noise, offline bias calibration and mounting, as
    ``runtime.vio.run_on_flight`` uses them."""
    from runtime.vio.pipeline import conf_for_flight

    return conf_for_flight(conf, calibration(source))


class VioOdometry:
    """:class:`runtime.vio.pipeline.VioEstimator` fed with the source's IMU (rotated into the body frame by
    the source's ``T_body_imu``), range and baro samples as they arrive, and one pose per camera frame
    (``flight``: the sensor source, or anything with its ``camera`` and ``imu`` calibration). ``conf``: the
    VIO configuration before the flight's calibration (or a pipeline configuration: its VIO preset)."""

    def __init__(self, flight: Any, conf: Any) -> None:
        from runtime.localize.conf import run_conf
        from runtime.vio.pipeline import VioEstimator
        from runtime.vio.predict import ImuPredictor

        # a pipeline configuration: the VIO a run of it uses (its preset, the run's placement of the back end)
        vio_conf = conf if isinstance(conf, VioConf) else run_conf(conf).vio
        flight = calibration(flight)
        self.vio = VioEstimator(flight.camera, vio_conf_for(flight, vio_conf))
        # the source's IMU samples are in the IMU frame; the estimator works in the body frame
        R_body_imu = np.asarray(flight.imu.T_body_imu, float)[:3, :3]
        self._R_body_imu = None if np.allclose(R_body_imu, np.eye(3)) else R_body_imu
        self.last_cov: F64 | None = None
        self._predictor = ImuPredictor(self.vio)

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
        self._predictor.reset()
        return est.T_odom_body, est.status

    @property
    def stages(self) -> dict[str, tuple[float, float]]:
        """The last frame's ``(cpu_s, wall_s)`` per VIO stage (front end; back end on keyframes)."""
        return self.vio.clock.stages

    def predict(self, t_ns: int) -> PosePrediction | None:
        """The pose at ``t_ns`` from the IMU alone (no frame since the last one): :mod:`runtime.vio.predict`."""
        return self._predictor.predict(t_ns)

    def close(self) -> None:
        """Stop the VIO's back end process, if it has one."""
        self.vio.close()

    def agl(self, p_odom: F64) -> float | None:
        """Height above the ground plane the VIO estimated (None until it has one)."""
        zg = getattr(self.vio.backend, "z_ground", None)
        if zg is None or not getattr(self.vio.backend, "started", False):
            return None
        h = float(p_odom[2] - zg)
        return h if h > 1.0 else None


class RecordedOdometry:
    """The VIO poses an earlier run of the same flight wrote to ``OUT/odometry.npz``."""

    def __init__(self, path: Path) -> None:
        if not path.is_file():
            raise ConfigError("odometry", f"{path}: no recorded odometry", hint="run the full pipeline first")
        import zipfile

        try:  # allow_pickle stays False: an object array in the file is refused, never unpickled
            with np.load(path, allow_pickle=False) as d:
                self.t_ns = np.asarray(d["t_ns"], np.int64)
                self.T = np.asarray(d["T_odom_body"], float)
                self.status = [VioStatus(str(s)) for s in d["status"]]
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            raise ConfigError("odometry", f"{path}: not an odometry.npz of foundloc run ({type(exc).__name__}: "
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


def make_odometry(flight: Any, conf: Any) -> VioOdometry:
    """The VIO of :mod:`runtime.vio` fed from the source's IMU and altitude sensors (``flight``: the sensor
    source, with its camera and IMU calibration; ``conf``: a :class:`VioConf` or a pipeline configuration)."""
    return VioOdometry(flight, conf)
