"""Write source samples into a ROS 1 or ROS 2 bag (``rosbags``), e.g. to hand a flight to ROS tools.

The inverse of :mod:`runtime.sources.bag`: the same topics and message types, header stamps set to the
sample times and bag times to the same (a recorder would add transport latency).
"""

from __future__ import annotations

import enum
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from runtime.camera import PinholeRadTan
from runtime.errors import ConfigError
from runtime.extras import require
from runtime.sources.base import (
    BaroSample,
    CameraFrame,
    GnssSample,
    HeadingSample,
    ImuSample,
    RangeSample,
    Sample,
    Stream,
)
from runtime.sources.decode import altitude_to_pressure_pa


class BagFormat(enum.Enum):
    ROS1 = "ros1"  # a single .bag file
    ROS2_MCAP = "mcap"  # a ROS 2 bag folder with .mcap storage
    ROS2_SQLITE3 = "sqlite3"  # a ROS 2 bag folder with .db3 storage


class ImageEncoding(enum.Enum):
    RGB8 = "rgb8"
    BGR8 = "bgr8"
    MONO8 = "mono8"
    JPEG = "jpeg"  # sensor_msgs/CompressedImage
    PNG = "png"  # sensor_msgs/CompressedImage


_MSGTYPE = {
    Stream.IMU: "sensor_msgs/msg/Imu",
    Stream.RANGE: "sensor_msgs/msg/Range",
    Stream.BARO: "sensor_msgs/msg/FluidPressure",
    Stream.HEADING: "std_msgs/msg/Float64",
    Stream.GNSS: "sensor_msgs/msg/NavSatFix",
}


class _Builder:
    def __init__(self, ros1: bool) -> None:
        require("rosbags", "bags", "writing ROS bags")
        from rosbags.typesys import Stores, get_typestore

        self.ros1 = ros1
        self.ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.LATEST)
        self.T = self.ts.types
        self.seq = 0

    def header(self, t_ns: int, frame_id: str) -> Any:
        stamp = self.T["builtin_interfaces/msg/Time"](sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)
        if self.ros1:
            self.seq += 1
            return self.T["std_msgs/msg/Header"](seq=self.seq, stamp=stamp, frame_id=frame_id)
        return self.T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def fields(self, msgtype: str) -> set[str]:
        return {name for name, _ in self.ts.fielddefs[msgtype][1]}

    def serialize(self, msg: Any, msgtype: str) -> bytes:
        if self.ros1:
            return bytes(self.ts.serialize_ros1(msg, msgtype))
        return bytes(self.ts.serialize_cdr(msg, msgtype))

    def vec3(self, v: Any) -> Any:
        return self.T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def image(self, s: CameraFrame, enc: ImageEncoding) -> tuple[str, Any]:
        rgb = s.image if s.image.ndim == 3 else np.repeat(s.image[:, :, None], 3, axis=2)
        h, w = rgb.shape[:2]
        hdr = self.header(s.t_ns, "cam0")
        if enc in (ImageEncoding.JPEG, ImageEncoding.PNG):
            ok, data = cv2.imencode(".jpg" if enc is ImageEncoding.JPEG else ".png", rgb[:, :, ::-1])
            if not ok:  # pragma: no cover
                raise RuntimeError("image encoding failed")
            return "sensor_msgs/msg/CompressedImage", self.T["sensor_msgs/msg/CompressedImage"](
                header=hdr, format=enc.value, data=np.asarray(data, dtype=np.uint8).ravel())
        if enc is ImageEncoding.MONO8:
            px = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        else:
            px = rgb if enc is ImageEncoding.RGB8 else rgb[:, :, ::-1]
        px = np.ascontiguousarray(px)
        step = w * (1 if px.ndim == 2 else 3)
        return "sensor_msgs/msg/Image", self.T["sensor_msgs/msg/Image"](
            header=hdr, height=h, width=w, encoding=enc.value, is_bigendian=0, step=step, data=px.ravel())

    def camera_info(self, t_ns: int, cam: PinholeRadTan) -> Any:
        K = [cam.fu, 0.0, cam.cu, 0.0, cam.fv, cam.cv, 0.0, 0.0, 1.0]
        P = [cam.fu, 0.0, cam.cu, 0.0, 0.0, cam.fv, cam.cv, 0.0, 0.0, 0.0, 1.0, 0.0]
        R = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]
        D = np.array([cam.k1, cam.k2, cam.p1, cam.p2, 0.0])
        roi = self.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        names = ("D", "K", "R", "P") if self.ros1 else ("d", "k", "r", "p")
        arrays = dict(zip(names, (D, np.array(K), np.array(R), np.array(P)), strict=True))
        return self.T["sensor_msgs/msg/CameraInfo"](
            header=self.header(t_ns, "cam0"), height=cam.height, width=cam.width, distortion_model="plumb_bob",
            binning_x=0, binning_y=0, roi=roi, **arrays)

    def sensor(self, s: Sample) -> Any:
        T = self.T
        if isinstance(s, ImuSample):
            q = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
            cov_unknown = np.zeros(9)
            no_orientation = np.zeros(9)
            no_orientation[0] = -1.0  # REP-145: orientation not estimated
            return T[_MSGTYPE[Stream.IMU]](
                header=self.header(s.t_ns, "imu0"), orientation=q, orientation_covariance=no_orientation,
                angular_velocity=self.vec3(s.gyro), angular_velocity_covariance=cov_unknown,
                linear_acceleration=self.vec3(s.accel), linear_acceleration_covariance=cov_unknown)
        if isinstance(s, RangeSample):
            kw: dict[str, Any] = {"header": self.header(s.t_ns, "range0"), "radiation_type": 1,
                                  "field_of_view": 0.05, "min_range": 0.1, "max_range": 1000.0,
                                  "range": float(s.range_m)}
            if "variance" in self.fields(_MSGTYPE[Stream.RANGE]):  # added in ROS 2 Jazzy
                kw["variance"] = 0.0
            return T[_MSGTYPE[Stream.RANGE]](**kw)
        if isinstance(s, BaroSample):
            return T[_MSGTYPE[Stream.BARO]](
                header=self.header(s.t_ns, "baro0"),
                fluid_pressure=float(altitude_to_pressure_pa(s.altitude_m)), variance=0.0)
        if isinstance(s, HeadingSample):
            return T[_MSGTYPE[Stream.HEADING]](data=float(s.heading_deg))
        if isinstance(s, GnssSample):
            status = T["sensor_msgs/msg/NavSatStatus"](status=0, service=1)
            return T[_MSGTYPE[Stream.GNSS]](
                header=self.header(s.t_ns, "gnss0"), status=status, latitude=s.latitude, longitude=s.longitude,
                altitude=s.altitude, position_covariance=np.zeros(9), position_covariance_type=0)
        raise TypeError(f"cannot write {type(s).__name__} to a bag")


def write_bag(
    path: str | Path,
    samples: Iterable[Sample],
    topics: dict[Stream, str],
    *,
    fmt: BagFormat = BagFormat.ROS2_MCAP,
    image_encoding: ImageEncoding = ImageEncoding.RGB8,
    camera: PinholeRadTan | None = None,
    camera_info_topic: str | None = None,
    latency_ns: dict[Stream, int] | None = None,
) -> Path:
    """Write ``samples`` (any order the bag should have) to a new bag; streams without a topic are skipped.

    With ``camera`` a ``sensor_msgs/CameraInfo`` is written beside every image on ``camera_info_topic``
    (default ``<image namespace>/camera_info``), as camera drivers do. ``latency_ns`` delays the bag
    (receive) time of a stream behind its header stamp, as a real recorder does; messages are then
    written in receive-time order.
    """
    path = Path(path)
    if path.exists():
        raise ConfigError("--out", f"{path} exists already", hint="bags are never overwritten; remove it first")
    b = _Builder(fmt is BagFormat.ROS1)
    if fmt is BagFormat.ROS1:
        from rosbags.rosbag1 import Writer as Writer1

        writer: Any = Writer1(path)
    else:
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2

        plugin = StoragePlugin.MCAP if fmt is BagFormat.ROS2_MCAP else StoragePlugin.SQLITE3
        writer = Writer2(path, version=9, storage_plugin=plugin)
    compressed = image_encoding in (ImageEncoding.JPEG, ImageEncoding.PNG)
    image_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    conns: dict[str, Any] = {}
    with writer:
        def conn(topic: str, msgtype: str) -> Any:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=b.ts)
            return conns[topic]

        info_topic = None
        if camera is not None and Stream.CAMERA in topics:
            info_topic = camera_info_topic or topics[Stream.CAMERA].rsplit("/", 1)[0] + "/camera_info"
        delays = latency_ns or {}
        ordered: Iterable[Sample] = samples
        if delays:
            ordered = sorted(samples, key=lambda s: s.t_ns + delays.get(s.stream, 0))
        for s in ordered:
            topic = topics.get(s.stream)
            if topic is None:
                continue
            bag_t = s.t_ns + delays.get(s.stream, 0)
            if isinstance(s, CameraFrame):
                msgtype, msg = b.image(s, image_encoding)
                assert msgtype == image_type
                writer.write(conn(topic, msgtype), bag_t, b.serialize(msg, msgtype))
                if info_topic is not None and camera is not None:
                    mt = "sensor_msgs/msg/CameraInfo"
                    writer.write(conn(info_topic, mt), bag_t, b.serialize(b.camera_info(s.t_ns, camera), mt))
                continue
            msgtype = _MSGTYPE[s.stream]
            writer.write(conn(topic, msgtype), bag_t, b.serialize(b.sensor(s), msgtype))
    return path
