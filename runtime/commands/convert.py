"""``foundloc convert BAG --out FLIGHT``: a ROS 1 / ROS 2 bag to the flight folder format.

The flight is written into a temporary sibling folder and renamed when complete, so an interrupted
conversion never leaves a folder that looks finished; an existing flight is kept unless ``--overwrite``.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from runtime import __version__
from runtime.cli_common import OverwriteOpt, error_boundary
from runtime.errors import ConfigError, FlightFormatError
from runtime.flight import FlightWriter
from runtime.flight import format as ff
from runtime.flight.reader import ImuNoise
from runtime.sources.bag import BagSource, BagTopics, TimeSource
from runtime.sources.base import (
    BaroSample,
    CameraFrame,
    GnssSample,
    HeadingSample,
    ImuSample,
    ImuSpec,
    RangeSample,
    SensorSource,
    Stream,
)


@dataclass
class ConvertResult:
    out: Path
    counts: dict[str, int] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=dict)
    skipped: bool = False


def _imu_spec_from_yaml(path: Path, rate_hz: float) -> ImuSpec:
    import yaml

    try:
        d = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise FlightFormatError(path, "IMU sensor.yaml not found",
                                hint="pass --imu-yaml PATH or leave it out") from None
    try:
        noise = ImuNoise(*(float(d[k]) for k in ("gyroscope_noise_density", "gyroscope_random_walk",
                                                  "accelerometer_noise_density", "accelerometer_random_walk")))
    except (KeyError, TypeError, ValueError) as exc:
        raise FlightFormatError(path, f"IMU noise field missing or malformed: {exc}") from None
    T = d.get("T_BS")
    if isinstance(T, dict):
        T = T.get("data")
    T_body_imu = np.eye(4) if T is None else np.asarray(T, dtype=float).reshape(4, 4)
    bias = d.get("accelerometer_bias")  # an offline calibration the VIO's bias prior uses: carried over
    try:
        acc_bias = None if bias is None else tuple(float(v) for v in np.asarray(bias, float).reshape(3))
    except (TypeError, ValueError):
        raise FlightFormatError(path, f"accelerometer_bias {bias!r} is not three numbers (m/s^2)") from None
    return ImuSpec(rate_hz=float(d.get("rate_hz", rate_hz)), noise=noise,
                   T_body_imu=tuple(tuple(r) for r in T_body_imu.tolist()),
                   accelerometer_bias=acc_bias)  # type: ignore[arg-type]


def write_flight(
    src: SensorSource,
    out: Path,
    *,
    imu: ImuSpec | None = None,
    image_format: str = "png",
    overwrite: bool = False,
    progress: bool = False,
    metadata: dict[str, Any] | None = None,
    max_duration_s: float | None = None,
    source_name: object = "source",
) -> ConvertResult:
    """Record any sensor source into the flight folder ``out`` (atomically: ``out.partial`` then rename).

    Samples whose timestamp repeats the previous one of the same stream are dropped (the format requires
    strictly increasing timestamps; recorders duplicate messages on reconnects). Attitude samples (live
    MAVLink) have no place in the format and are skipped. ``max_duration_s`` ends a live recording; so
    does Ctrl-C, keeping what was recorded.
    """
    out = Path(out)
    if (out / ff.MAV / ff.CAM / ff.DATA_CSV).is_file() and (out / ff.FLIGHT_YAML).is_file() and not overwrite:
        return ConvertResult(out, skipped=True)
    if out.exists() and not overwrite and any(out.iterdir()):
        raise ConfigError("--out", f"{out} exists and is not a finished flight",
                          hint="pass --overwrite or another --out")
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    t0 = time.monotonic()
    imu_spec = imu or src.imu
    series: dict[Stream, list[tuple[Any, ...]]] = {s: [] for s in src.streams if s is not Stream.CAMERA}
    last: dict[Stream, int] = {}
    dropped: dict[str, int] = {}
    n_frames = 0
    first_ns: int | None = None
    with FlightWriter(tmp, image_format=image_format) as w:
        w.write_camera(src.camera)
        try:
            for s in src:
                first_ns = s.t_ns if first_ns is None else first_ns
                if max_duration_s is not None and s.t_ns - first_ns > max_duration_s * 1e9:
                    break
                if last.get(s.stream) is not None and s.t_ns <= last[s.stream]:
                    dropped[s.stream.value] = dropped.get(s.stream.value, 0) + 1
                    continue
                last[s.stream] = s.t_ns
                if isinstance(s, CameraFrame):
                    w.add_frame(s.t_ns, s.image)
                    n_frames += 1
                    if progress and n_frames % 100 == 0:
                        typer.echo(f"  {n_frames} frames ({time.monotonic() - t0:.0f} s)", err=True)
                elif isinstance(s, ImuSample):
                    series[Stream.IMU].append((s.t_ns, *s.gyro, *s.accel))
                elif isinstance(s, RangeSample):
                    series[Stream.RANGE].append((s.t_ns, s.range_m))
                elif isinstance(s, BaroSample):
                    series[Stream.BARO].append((s.t_ns, s.altitude_m))
                elif isinstance(s, HeadingSample):
                    series[Stream.HEADING].append((s.t_ns, s.heading_deg))
                elif isinstance(s, GnssSample):
                    series[Stream.GNSS].append((s.t_ns, s.latitude, s.longitude, s.altitude))
        except KeyboardInterrupt:
            if not src.live:
                raise
        for stream, n in getattr(src, "dropped", {}).items():
            dropped[stream.value] = dropped.get(stream.value, 0) + n
        if getattr(src, "late", 0):
            dropped["out_of_order"] = int(getattr(src, "late", 0))
        if n_frames == 0:
            raise FlightFormatError(source_name, "no camera images", hint="check the image topic / camera")
        if len(series.get(Stream.IMU, [])) < 2:
            raise FlightFormatError(source_name, "fewer than 2 IMU samples", hint="check the IMU topic / link")

        def cols(stream: Stream) -> tuple[np.ndarray, np.ndarray]:
            rows = series[stream]
            t = np.array([r[0] for r in rows], dtype=np.int64)
            v = np.array([r[1:] for r in rows], dtype=float).reshape(len(rows), -1)
            return t, v

        t, v = cols(Stream.IMU)
        w.write_imu(t, v[:, :3], v[:, 3:], rate_hz=imu_spec.rate_hz, noise=imu_spec.noise,
                    T_body_imu=imu_spec.T_body_imu_matrix, accelerometer_bias=imu_spec.accelerometer_bias)
        topics = (metadata or {}).get("topics", {})
        for stream, write in ((Stream.RANGE, w.write_range), (Stream.BARO, w.write_baro),
                              (Stream.HEADING, w.write_heading)):
            if series.get(stream):
                t, v = cols(stream)
                extra = {"comment": "standard-atmosphere altitude from the measured pressure"} \
                    if stream is Stream.BARO else {}
                write(t, v[:, 0], source=str(topics.get(stream.value, source_name)), **extra)
        if series.get(Stream.GNSS):
            t, v = cols(Stream.GNSS)
            w.write_gnss(t, v[:, 0], v[:, 1], v[:, 2], source=str(topics.get(Stream.GNSS.value, source_name)),
                         comment="ground truth")
        counts = {s.value: len(r) for s, r in series.items() if s is not Stream.ATTITUDE} | \
            {Stream.CAMERA.value: n_frames}
        w.write_metadata({"name": out.name, "converted_by": f"foundloc {__version__}", **(metadata or {}),
                          "counts": counts, "dropped": dropped})
    if out.exists():
        shutil.rmtree(out)
    tmp.rename(out)
    return ConvertResult(out, counts, dropped)


def convert(
    bag: Path,
    out: Path,
    topics: BagTopics,
    *,
    camera: Path | None = None,
    imu_yaml: Path | None = None,
    image_format: str = "png",
    time_source: TimeSource = TimeSource.HEADER,
    overwrite: bool = False,
    progress: bool = False,
) -> ConvertResult:
    """Convert ``bag`` into the flight folder ``out`` (skipped when ``out`` is a finished flight)."""
    out = Path(out)
    if (out / ff.MAV / ff.CAM / ff.DATA_CSV).is_file() and (out / ff.FLIGHT_YAML).is_file() and not overwrite:
        return ConvertResult(out, skipped=True)
    src = BagSource(bag, topics, camera=camera, time_source=time_source)
    with src:
        imu_spec = _imu_spec_from_yaml(imu_yaml, src.imu.rate_hz) if imu_yaml else src.imu
        meta = {"source_bag": str(Path(bag).resolve()), "time_source": time_source.value,
                "topics": {s.value: t for s, t in topics.by_stream().items()}}
        return write_flight(src, out, imu=imu_spec, image_format=image_format, overwrite=overwrite,
                            progress=progress, metadata=meta, source_name=bag)


def convert_command(
    bag: Annotated[Path, typer.Argument(help="ROS 1 .bag, ROS 2 bag folder, or a single .mcap / .db3 file.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Flight folder to write.")],
    image_topic: Annotated[str, typer.Option("--image-topic", help="sensor_msgs/Image or CompressedImage topic.")],
    imu_topic: Annotated[str, typer.Option("--imu-topic", help="sensor_msgs/Imu topic (body frame FLU).")],
    camera: Annotated[Path | None, typer.Option(
        "--camera", help="Camera sensor.yaml (EuRoC). Default: the bag's <image ns>/camera_info.")] = None,
    range_topic: Annotated[str | None, typer.Option("--range-topic", help="sensor_msgs/Range (downward).")] = None,
    baro_topic: Annotated[str | None, typer.Option("--baro-topic", help="sensor_msgs/FluidPressure.")] = None,
    heading_topic: Annotated[str | None, typer.Option(
        "--heading-topic", help="std_msgs/Float64 compass heading in degrees, or sensor_msgs/Imu orientation.")] = None,
    gnss_topic: Annotated[str | None, typer.Option(
        "--gnss-topic", help="sensor_msgs/NavSatFix, written as ground truth gnss0.")] = None,
    camera_info_topic: Annotated[str | None, typer.Option(
        "--camera-info-topic", help="sensor_msgs/CameraInfo topic when --camera is not given.")] = None,
    imu_yaml: Annotated[Path | None, typer.Option(
        "--imu-yaml", help="IMU sensor.yaml with noise densities (Kalibr). Default: a consumer MEMS IMU.")] = None,
    image_format: Annotated[str, typer.Option("--image-format", help="png (lossless) or jpg.")] = "png",
    time_source: Annotated[TimeSource, typer.Option(
        "--time-source", help="header: the messages' capture stamps; bag: the recorder's receive times.")]
    = TimeSource.HEADER,
    overwrite: OverwriteOpt = False,
) -> None:
    """Convert a ROS 1 / ROS 2 bag to a flight folder."""
    if image_format not in ("png", "jpg"):
        raise ConfigError("--image-format", f"{image_format!r} is not png or jpg")
    topics = BagTopics(image_topic, imu_topic, range_topic, baro_topic, heading_topic, gnss_topic, camera_info_topic)
    t0 = time.monotonic()
    res = convert(bag, out, topics, camera=camera, imu_yaml=imu_yaml, image_format=image_format,
                  time_source=time_source, overwrite=overwrite, progress=True)
    if res.skipped:
        typer.echo(f"{out}: already converted (pass --overwrite to redo)")
        return
    parts = ", ".join(f"{k} {v}" for k, v in sorted(res.counts.items()))
    typer.echo(f"{out}: {parts} in {time.monotonic() - t0:.1f} s")
    if res.dropped:
        typer.echo("dropped: " + ", ".join(f"{k} {v}" for k, v in sorted(res.dropped.items())), err=True)


command = error_boundary(convert_command)
