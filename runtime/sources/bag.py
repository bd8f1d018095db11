"""ROS 1 (``.bag``) and ROS 2 (MCAP or sqlite3, folder or single file) bag replay through ``rosbags``.

No ROS installation is needed. Message types: ``sensor_msgs/Image`` or ``CompressedImage`` (camera),
``Imu`` (IMU), ``Range`` (rangefinder), ``FluidPressure`` (barometer, converted to standard-atmosphere
altitude), ``std_msgs/Float32|Float64`` in degrees or ``sensor_msgs/Imu`` orientation (heading), and
``NavSatFix`` (ground truth). Timestamps are the messages' ``header.stamp`` (the sensor's capture time)
unless ``time_source`` says otherwise: bag receive times carry the transport latency, which differs
between topics and would skew camera against IMU. Messages without a header (``std_msgs/Float64``
heading) and zero stamps fall back to the bag time.
"""

from __future__ import annotations

import enum
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from runtime.camera import PinholeRadTan
from runtime.errors import ConfigError, FlightFormatError
from runtime.sources import decode
from runtime.sources.base import (
    BaroSample,
    CameraFrame,
    GnssSample,
    HeadingSample,
    ImuSample,
    ImuSpec,
    RangeSample,
    ReorderBuffer,
    Sample,
    SourceBase,
    Stream,
)

log = logging.getLogger(__name__)

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
IMU = "sensor_msgs/msg/Imu"
RANGE = "sensor_msgs/msg/Range"
PRESSURE = "sensor_msgs/msg/FluidPressure"
NAVSAT = "sensor_msgs/msg/NavSatFix"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
FLOAT = ("std_msgs/msg/Float64", "std_msgs/msg/Float32")

# Which message types each stream accepts, and the option that names its topic (for error messages).
ACCEPTED: dict[Stream, tuple[tuple[str, ...], str]] = {
    Stream.CAMERA: ((IMAGE, COMPRESSED), "--image-topic"),
    Stream.IMU: ((IMU,), "--imu-topic"),
    Stream.RANGE: ((RANGE,), "--range-topic"),
    Stream.BARO: ((PRESSURE,), "--baro-topic"),
    Stream.HEADING: ((*FLOAT, IMU), "--heading-topic"),
    Stream.GNSS: ((NAVSAT,), "--gnss-topic"),
}


class TimeSource(enum.Enum):
    HEADER = "header"  # header.stamp, falling back to the bag time when the stamp is zero
    BAG = "bag"  # the recorder's receive time


@dataclass(frozen=True)
class BagTopics:
    image: str
    imu: str
    range: str | None = None
    baro: str | None = None
    heading: str | None = None
    gnss: str | None = None
    camera_info: str | None = None  # intrinsics when no camera yaml is given; default: <image ns>/camera_info

    def by_stream(self) -> dict[Stream, str]:
        pairs = {Stream.CAMERA: self.image, Stream.IMU: self.imu, Stream.RANGE: self.range,
                 Stream.BARO: self.baro, Stream.HEADING: self.heading, Stream.GNSS: self.gnss}
        return {s: t for s, t in pairs.items() if t}


def _bag_paths(path: Path) -> list[Path]:
    if not path.exists():
        raise FlightFormatError(path, "bag not found", hint="give a ROS 1 .bag, a ROS 2 bag folder, or a .mcap/.db3")
    return [path]


class BagSource(SourceBase):
    """Time-ordered samples of the chosen topics of one bag."""

    live = False

    def __init__(
        self,
        path: str | Path,
        topics: BagTopics,
        *,
        camera: PinholeRadTan | str | Path | None = None,
        imu: ImuSpec | None = None,
        time_source: TimeSource = TimeSource.HEADER,
        reorder_window_s: float = 0.5,
    ) -> None:
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(path)
        self.topics = topics
        self.time_source = time_source
        self.reorder_window_ns = int(reorder_window_s * 1e9)
        self.dropped: dict[Stream, int] = {}
        self.late = 0
        try:
            # Old sqlite3 bags carry no message definitions; the default store supplies the standard ones.
            self._reader = AnyReader(_bag_paths(self.path), default_typestore=get_typestore(Stores.LATEST))
            self._reader.open()
        except (AnyReaderError, FileNotFoundError) as exc:
            raise FlightFormatError(self.path, f"cannot open bag: {exc}") from None
        except Exception as exc:  # rosbags raises storage-specific errors (sqlite, mcap) for corrupt files
            raise FlightFormatError(self.path, f"cannot open bag ({type(exc).__name__}: {exc})") from None
        self._closed = False
        try:
            self._conns = self._resolve_connections()
            self.streams = frozenset(self._conns)
            self.imu = imu if imu is not None else ImuSpec(rate_hz=self._rate_hz(Stream.IMU) or 200.0)
            self.camera = self._resolve_camera(camera)
        except BaseException:
            self.close()
            raise

    # --- setup ----------------------------------------------------------------------------------------
    def _available(self) -> str:
        return ", ".join(f"{c.topic} ({c.msgtype})" for c in self._reader.connections) or "none"

    def _resolve_connections(self) -> dict[Stream, list[Any]]:
        out: dict[Stream, list[Any]] = {}
        for stream, topic in self.topics.by_stream().items():
            accepted, option = ACCEPTED[stream]
            conns = [c for c in self._reader.connections if c.topic == topic]
            if not conns:
                raise ConfigError(option, f"topic {topic!r} is not in {self.path}",
                                  hint=f"topics in the bag: {self._available()}")
            bad = [c.msgtype for c in conns if c.msgtype not in accepted]
            if bad:
                raise ConfigError(option, f"topic {topic!r} has type {bad[0]}, expected one of {', '.join(accepted)}")
            out[stream] = conns
        return out

    def _rate_hz(self, stream: Stream, probe: int = 50) -> float | None:
        """Rate from the median spacing of the first messages (the bag's duration spans all topics)."""
        conns = self._conns.get(stream, [])
        if not conns:
            return None
        times = []
        for _, t, _ in self._reader.messages(connections=conns):
            times.append(t)
            if len(times) >= probe:
                break
        dt = np.diff(np.asarray(times, dtype=np.int64))
        dt = dt[dt > 0]
        return round(1e9 / float(np.median(dt.astype(np.float64))), 3) if dt.size else None

    def _resolve_camera(self, camera: PinholeRadTan | str | Path | None) -> PinholeRadTan:
        rate = self._rate_hz(Stream.CAMERA) or 24.0
        if isinstance(camera, PinholeRadTan):
            return camera
        if camera is not None:
            cam = PinholeRadTan.from_yaml(camera)
            return cam
        info_topic = self.topics.camera_info or self.topics.image.rsplit("/", 1)[0] + "/camera_info"
        conns = [c for c in self._reader.connections if c.topic == info_topic and c.msgtype == CAMERA_INFO]
        if not conns:
            raise ConfigError("--camera", f"no camera calibration: {info_topic!r} is not in the bag",
                              hint="pass --camera sensor.yaml (EuRoC format)")
        for conn, _, raw in self._reader.messages(connections=conns):
            msg = self._reader.deserialize(raw, conn.msgtype)
            try:
                return decode.camera_from_info(msg, rate_hz=rate)
            except decode.DecodeError as exc:
                raise ConfigError("--camera", f"{info_topic}: {exc}", hint="pass --camera sensor.yaml") from None
        raise ConfigError("--camera", f"{info_topic!r} has no messages", hint="pass --camera sensor.yaml")

    # --- iteration ------------------------------------------------------------------------------------
    def _decode(self, stream: Stream, msgtype: str, msg: Any, t_ns: int) -> Sample | None:
        if stream is Stream.CAMERA:
            img = decode.compressed_to_rgb(msg) if msgtype == COMPRESSED else decode.image_to_rgb(msg)
            return CameraFrame(t_ns, img)
        if stream is Stream.IMU:
            gyro, accel = decode.imu_vectors(msg)
            if not (np.isfinite(gyro).all() and np.isfinite(accel).all()):
                return None
            return ImuSample(t_ns, gyro, accel)
        if stream is Stream.RANGE:
            r = decode.range_m(msg)
            return None if r is None else RangeSample(t_ns, r)
        if stream is Stream.BARO:
            p = float(msg.fluid_pressure)
            return BaroSample(t_ns, float(decode.pressure_to_altitude_m(p))) if p > 0 else None
        if stream is Stream.HEADING:
            h = decode.imu_heading_deg(msg) if msgtype == IMU else float(msg.data) % 360.0
            return None if h is None or not np.isfinite(h) else HeadingSample(t_ns, h)
        if stream is Stream.GNSS:
            if int(msg.status.status) < 0 or not np.isfinite([msg.latitude, msg.longitude]).all():
                return None  # STATUS_NO_FIX
            alt = float(msg.altitude) if np.isfinite(msg.altitude) else 0.0
            return GnssSample(t_ns, float(msg.latitude), float(msg.longitude), alt)
        return None  # pragma: no cover

    def __iter__(self) -> Iterator[Sample]:
        if self._closed:
            raise RuntimeError("BagSource is closed")
        stream_of = {c.id: (s, c) for s, conns in self._conns.items() for c in conns}
        conns = [c for cs in self._conns.values() for c in cs]
        buf = ReorderBuffer(self.reorder_window_ns)
        for conn, bag_t, raw in self._reader.messages(connections=conns):
            stream, _ = stream_of[conn.id]
            msg = self._reader.deserialize(raw, conn.msgtype)
            t_ns = int(bag_t)
            if self.time_source is TimeSource.HEADER:
                t_ns = decode.stamp_ns(msg) or t_ns
            try:
                sample = self._decode(stream, conn.msgtype, msg, t_ns)
            except decode.DecodeError as exc:
                raise FlightFormatError(self.path, f"{conn.topic} at {bag_t} ns: {exc}") from None
            if sample is None:
                self.dropped[stream] = self.dropped.get(stream, 0) + 1
                continue
            yield from buf.push(sample)
        yield from buf.flush()
        self.late = buf.late
        if self.late:
            log.warning("%s: %d samples arrived more than %.2f s out of order and were dropped",
                        self.path, self.late, self.reorder_window_ns / 1e9)

    def close(self) -> None:
        if not getattr(self, "_closed", True):
            self._closed = True
            self._reader.close()
