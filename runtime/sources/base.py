"""The sensor source protocol: what the pipeline reads, whatever the sensors come from.

A source yields :data:`Sample` objects in non-decreasing timestamp order (one clock, integer ns), in the
frames of ``../shared/docs/flight-format.md``: IMU as the sensor measured it (specific force, +9.81 m/s^2 up
at rest), in the IMU frame that ``ImuSpec.T_body_imu`` maps into the body frame FLU (identity unless a
calibration says otherwise; the VIO applies it), images RGB as captured (distorted), heading in degrees
clockwise from true north. A camera frame that was due but unreadable comes with ``error`` set.

Replay sources (flight folder, bag) run as fast as the consumer pulls; live sources block on the sensors
and never end on their own (``close()`` stops them).
"""

from __future__ import annotations

import enum
import heapq
import itertools
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from runtime.camera import PinholeRadTan
from runtime.flight.reader import ImuNoise

F64 = NDArray[np.float64]


class Stream(enum.Enum):
    """Kinds of sample; values are the flight-folder names they are written to."""

    CAMERA = "cam0"
    IMU = "imu0"
    RANGE = "range0"
    BARO = "baro0"
    HEADING = "heading0"
    ATTITUDE = "attitude0"  # not in the flight format: only live MAVLink sources produce it
    GNSS = "gnss0"  # ground truth only; the localizer must not read it


@dataclass(frozen=True)
class ImuSample:
    t_ns: int
    gyro: F64  # (3,) rad/s, body FLU
    accel: F64  # (3,) m/s^2 specific force, body FLU
    stream: Stream = field(default=Stream.IMU, init=False, repr=False)


@dataclass(frozen=True)
class CameraFrame:
    t_ns: int
    image: NDArray[np.uint8]  # HxWx3 RGB (or HxW grey), distorted as captured
    # Set when the frame was due but could not be read (a damaged file in a recording): ``image`` is then
    # black, so the VIO sees a dropout rather than the flight ending.
    error: str | None = None
    stream: Stream = field(default=Stream.CAMERA, init=False, repr=False)


@dataclass(frozen=True)
class RangeSample:
    t_ns: int
    range_m: float  # downward distance to the ground
    stream: Stream = field(default=Stream.RANGE, init=False, repr=False)


@dataclass(frozen=True)
class BaroSample:
    t_ns: int
    altitude_m: float  # barometric altitude, any offset
    stream: Stream = field(default=Stream.BARO, init=False, repr=False)


@dataclass(frozen=True)
class HeadingSample:
    t_ns: int
    heading_deg: float  # clockwise from true north, [0, 360)
    stream: Stream = field(default=Stream.HEADING, init=False, repr=False)


@dataclass(frozen=True)
class AttitudeSample:
    """The autopilot's attitude estimate (live MAVLink sources): ``R_enu_body`` with body FLU."""

    t_ns: int
    R_enu_body: F64  # 3x3
    stream: Stream = field(default=Stream.ATTITUDE, init=False, repr=False)


@dataclass(frozen=True)
class GnssSample:
    """Ground truth position (WGS84). Only converters and ``foundloc eval`` use it."""

    t_ns: int
    latitude: float
    longitude: float
    altitude: float
    stream: Stream = field(default=Stream.GNSS, init=False, repr=False)


# Order of samples sharing a timestamp: inertial data of an instant before what it helps to interpret,
# the image last (the VIO integrates the IMU up to the frame's time before processing the frame).
TIE_ORDER = {Stream.IMU: 0, Stream.ATTITUDE: 1, Stream.RANGE: 2, Stream.BARO: 3, Stream.HEADING: 4, Stream.GNSS: 5,
             Stream.CAMERA: 9}

Sample = ImuSample | CameraFrame | RangeSample | BaroSample | HeadingSample | AttitudeSample | GnssSample


DEFAULT_IMU_NOISE = ImuNoise(  # a consumer-grade MEMS IMU (order of an ICM-42688 / BMI088), Kalibr units
    gyroscope_noise_density=1.7e-4, gyroscope_random_walk=1.9e-5,
    accelerometer_noise_density=2.0e-3, accelerometer_random_walk=3.0e-3,
)


@dataclass(frozen=True)
class ImuSpec:
    """IMU rate, noise model (continuous-time densities as in a EuRoC/Kalibr ``sensor.yaml``) and mounting."""

    rate_hz: float = 200.0
    noise: ImuNoise = DEFAULT_IMU_NOISE
    T_body_imu: tuple[tuple[float, ...], ...] = tuple(tuple(r) for r in np.eye(4).tolist())
    # offline accelerometer-bias calibration (m/s^2, IMU frame; sensor.yaml ``accelerometer_bias``), if any
    accelerometer_bias: tuple[float, float, float] | None = None

    @property
    def T_body_imu_matrix(self) -> F64:
        return np.asarray(self.T_body_imu, dtype=float)

    @classmethod
    def from_yaml(cls, path: str | Path, rate_hz: float = 200.0) -> ImuSpec:
        """A Kalibr / EuRoC IMU ``sensor.yaml`` (``--imu-yaml``): the four noise densities, and optionally
        ``T_BS``, ``rate_hz`` and ``accelerometer_bias``. Errors name the file and the field."""
        import yaml

        from runtime.errors import FlightFormatError

        path = Path(path)
        try:
            d = yaml.safe_load(path.read_text())
        except FileNotFoundError:
            raise FlightFormatError(path, "IMU sensor.yaml not found", hint="check the --imu-yaml path") from None
        except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
            raise FlightFormatError(path, f"cannot read the IMU sensor.yaml ({type(exc).__name__})") from None
        if not isinstance(d, dict):
            raise FlightFormatError(path, "not a sensor.yaml (a mapping of fields expected)")
        try:
            noise = ImuNoise(*(float(d[k]) for k in ("gyroscope_noise_density", "gyroscope_random_walk",
                                                      "accelerometer_noise_density", "accelerometer_random_walk")))
            T = d.get("T_BS")
            if isinstance(T, dict):
                T = T.get("data")
            T_body_imu = np.eye(4) if T is None else np.asarray(T, dtype=float).reshape(4, 4)
            bias = d.get("accelerometer_bias")
            acc = None if bias is None else tuple(float(v) for v in np.asarray(bias, float).reshape(3))
            rate = float(d.get("rate_hz", rate_hz))
        except (KeyError, TypeError, ValueError) as exc:
            raise FlightFormatError(path, f"IMU field missing or malformed: {exc}") from None
        values = [noise.gyroscope_noise_density, noise.gyroscope_random_walk, noise.accelerometer_noise_density,
                  noise.accelerometer_random_walk, rate, *T_body_imu.ravel(), *(acc or ())]
        if not np.isfinite(values).all() or rate <= 0:
            raise FlightFormatError(path, "noise densities, T_BS, rate_hz and accelerometer_bias must be finite "
                                          "numbers (rate_hz positive)")
        return cls(rate_hz=rate, noise=noise, T_body_imu=tuple(tuple(r) for r in T_body_imu.tolist()),
                   accelerometer_bias=acc)  # type: ignore[arg-type]


@runtime_checkable
class SensorSource(Protocol):
    """What the pipeline reads from. Use as a context manager; iterate once."""

    camera: PinholeRadTan
    imu: ImuSpec
    streams: frozenset[Stream]  # the kinds of sample this source will yield
    live: bool  # True: samples arrive in real time (do not pace the replay; expect no end)

    def __iter__(self) -> Iterator[Sample]: ...

    def close(self) -> None: ...

    def __enter__(self) -> SensorSource: ...

    def __exit__(self, *exc: object) -> None: ...


class SourceBase:
    """Context-manager plumbing shared by the implementations."""

    camera: PinholeRadTan
    imu: ImuSpec
    streams: frozenset[Stream]
    live: bool = False

    def __iter__(self) -> Iterator[Sample]:  # pragma: no cover - implemented by subclasses
        raise NotImplementedError

    def close(self) -> None:
        """Release files, sockets and devices. Safe to call twice."""

    def __enter__(self) -> SourceBase:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def merge_streams(*streams: Iterable[Sample]) -> Iterator[Sample]:
    """Merge per-sensor streams, each time-ordered, into one time-ordered stream (lazily).

    On equal timestamps :data:`TIE_ORDER` decides (IMU first, image last), then the order of ``streams``.
    """
    return heapq.merge(*streams, key=lambda s: (s.t_ns, TIE_ORDER[s.stream]))


class ReorderBuffer:
    """Restores time order of a stream that is only nearly ordered (ROS header stamps, live links).

    Samples are held until one ``window_ns`` newer has arrived; a sample older than one already released
    is dropped and counted (``late``), since the consumer has moved past it.
    """

    def __init__(self, window_ns: int) -> None:
        self.window_ns = int(window_ns)
        self._heap: list[tuple[int, int, int, Sample]] = []
        self._seq = itertools.count()
        self._released_ns: int | None = None
        self._newest_ns: int | None = None
        self.late = 0

    def push(self, sample: Sample) -> list[Sample]:
        """Add a sample; return those now safe to release, in time order."""
        if self._released_ns is not None and sample.t_ns < self._released_ns:
            self.late += 1
            return []
        heapq.heappush(self._heap, (sample.t_ns, TIE_ORDER[sample.stream], next(self._seq), sample))
        self._newest_ns = sample.t_ns if self._newest_ns is None else max(self._newest_ns, sample.t_ns)
        out: list[Sample] = []
        while self._heap and self._heap[0][0] <= self._newest_ns - self.window_ns:
            out.append(heapq.heappop(self._heap)[3])
        if out:
            self._released_ns = out[-1].t_ns
        return out

    def flush(self) -> list[Sample]:
        """Release everything still held (end of stream)."""
        out = [heapq.heappop(self._heap)[3] for _ in range(len(self._heap))]
        if out:
            self._released_ns = out[-1].t_ns
        return out
