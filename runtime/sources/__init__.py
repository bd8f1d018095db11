"""Sensor sources: where the pipeline's samples come from (flight folder, ROS bag, live camera + MAVLink).

Every source yields time-ordered samples (:mod:`runtime.sources.base`) in the frames and units of
``../shared/docs/flight-format.md``, so the same pipeline runs on a replay and on the drone::

    from runtime.sources import open_source, CameraFrame, ImuSample
    with open_source(bag="flight.mcap", image_topic="/cam/image_raw", imu_topic="/imu") as src:
        src.camera, src.imu, src.streams        # calibration, IMU noise, which kinds will come
        for s in src:                           # ImuSample, CameraFrame, RangeSample, BaroSample, ...
            if isinstance(s, CameraFrame): ...  # s.t_ns, s.image (H,W,3 RGB)

``open_source(flight=DIR)`` replays a flight folder; ``open_source(camera_device=0, mavlink=URL,
camera=yaml)`` reads a live camera (index, device path, video file or GStreamer pipeline) and the
autopilot's IMU/attitude over MAVLink. :class:`SourceSpec` keeps those arguments so that ``foundloc run``
(:func:`runtime.localize.pipeline.run`) can open the source itself, record it in ``run.json``, and replay
the start of a recording once per candidate pack.
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from runtime.camera import PinholeRadTan
from runtime.errors import ConfigError
from runtime.sources.base import (
    AttitudeSample,
    BaroSample,
    CameraFrame,
    GnssSample,
    HeadingSample,
    ImuSample,
    ImuSpec,
    RangeSample,
    Sample,
    SensorSource,
    Stream,
    merge_streams,
)

__all__ = ["AttitudeSample", "BaroSample", "CameraFrame", "GnssSample", "HeadingSample", "ImuSample", "ImuSpec",
           "RangeSample", "Sample", "SensorSource", "SourceSpec", "Stream", "merge_streams", "open_source"]


def open_source(
    *,
    flight: str | Path | None = None,
    bag: str | Path | None = None,
    camera_device: str | int | None = None,
    image_topic: str | None = None,
    imu_topic: str | None = None,
    range_topic: str | None = None,
    baro_topic: str | None = None,
    heading_topic: str | None = None,
    gnss_topic: str | None = None,
    camera_info_topic: str | None = None,
    camera: PinholeRadTan | str | Path | None = None,
    mavlink: str | None = None,
    include_ground_truth: bool = False,
    decode_images: bool = True,
    imu_yaml: str | Path | None = None,
) -> SensorSource:
    """Open exactly one of a flight folder, a bag, or a live camera (+ ``mavlink`` for its IMU).

    ``camera`` (a ``sensor.yaml`` or :class:`PinholeRadTan`) overrides the flight's calibration, is
    optional for bags with a ``camera_info`` topic, and is required for a live camera.
    Ground truth (``gnss0`` / ``gnss_topic``) is only yielded with ``include_ground_truth``.
    ``decode_images=False`` (flight folders only) yields placeholder images, for runs that need no pixels.
    ``imu_yaml`` (bags and live sensors, which carry no IMU calibration): a Kalibr/EuRoC IMU ``sensor.yaml``.
    """
    given = [n for n, v in (("--flight", flight), ("--bag", bag), ("--camera-device", camera_device))
             if v is not None]
    if len(given) != 1:
        raise ConfigError("--flight/--bag/--camera-device",
                          "give exactly one sensor source" + (f" (got {', '.join(given)})" if given else ""))
    if flight is not None:
        from runtime.sources.flight import FlightSource

        src = FlightSource(flight, include_ground_truth=include_ground_truth, decode_images=decode_images)
        if camera is not None:
            src.camera = camera if isinstance(camera, PinholeRadTan) else PinholeRadTan.from_yaml(camera)
        return src
    if bag is not None:
        from runtime.sources.bag import BagSource, BagTopics

        if not image_topic:
            raise ConfigError("--image-topic", "required with --bag", hint="e.g. --image-topic /camera/image_raw")
        if not imu_topic:
            raise ConfigError("--imu-topic", "required with --bag", hint="e.g. --imu-topic /imu/data")
        topics = BagTopics(image_topic, imu_topic, range_topic, baro_topic, heading_topic,
                           gnss_topic if include_ground_truth else None, camera_info_topic)
        return BagSource(bag, topics, camera=camera, imu=ImuSpec.from_yaml(imu_yaml) if imu_yaml else None)
    from runtime.sources.live import LiveSource

    if camera is None:
        raise ConfigError("--camera", "a live camera needs its calibration", hint="pass --camera sensor.yaml")
    if mavlink is None:
        raise ConfigError("--mavlink", "a live camera needs the autopilot's IMU",
                          hint="e.g. --mavlink udpin:0.0.0.0:14550 or /dev/ttyAMA0:921600")
    cam = camera if isinstance(camera, PinholeRadTan) else PinholeRadTan.from_yaml(camera)
    assert camera_device is not None
    return LiveSource(camera_device, mavlink, cam, imu=ImuSpec.from_yaml(imu_yaml) if imu_yaml else None)


class SourceKind(enum.Enum):
    FLIGHT = "flight"
    BAG = "bag"
    LIVE = "live"


@dataclass(frozen=True)
class SourceSpec:
    """Where a run's samples come from: the arguments of :func:`open_source`, kept so that the source can
    be opened again (``foundloc run --packs`` replays the start of a recording once per candidate pack)
    and recorded in ``run.json``. A live source can be opened once only."""

    flight: Path | None = None
    bag: Path | None = None
    camera_device: str | None = None
    image_topic: str | None = None
    imu_topic: str | None = None
    range_topic: str | None = None
    baro_topic: str | None = None
    heading_topic: str | None = None
    gnss_topic: str | None = None
    camera_info_topic: str | None = None
    camera: Path | None = None
    mavlink: str | None = None
    imu_yaml: Path | None = None
    include_ground_truth: bool = False

    @property
    def kind(self) -> SourceKind:
        if self.camera_device is not None:
            return SourceKind.LIVE
        return SourceKind.BAG if self.bag is not None else SourceKind.FLIGHT

    @property
    def live(self) -> bool:
        return self.kind is SourceKind.LIVE

    @property
    def path(self) -> Path | str | None:
        """The recording (flight folder or bag), or the camera device of a live source."""
        return self.flight if self.flight is not None else self.bag if self.bag is not None else self.camera_device

    def open(self, *, decode_images: bool = True) -> SensorSource:
        kw = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return open_source(**kw, decode_images=decode_images)

    def describe(self) -> dict[str, Any]:
        """For ``run.json``: the kind and every option given."""
        out: dict[str, Any] = {"kind": self.kind.value}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if v is not None and v is not False:
                out[f.name] = str(v) if isinstance(v, Path) else v
        return out
