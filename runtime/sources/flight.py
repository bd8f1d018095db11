"""Replay of a flight folder (``../shared/docs/flight-format.md``) through :class:`runtime.flight.Flight`."""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from runtime.errors import FlightFormatError
from runtime.flight import Flight
from runtime.sources.base import (
    BaroSample,
    CameraFrame,
    GnssSample,
    HeadingSample,
    ImuSample,
    ImuSpec,
    RangeSample,
    Sample,
    SourceBase,
    Stream,
    merge_streams,
)

_NO_IMAGE = np.zeros((1, 1, 3), np.uint8)


class FlightSource(SourceBase):
    """Time-ordered samples of a recorded flight; images are decoded ahead on a thread (at most
    ``prefetch`` frames), as a camera driver delivers decoded frames: PNG/JPEG decoding is replay overhead
    that would otherwise sit on the frame path (OpenCV releases the GIL while decoding).

    A frame whose file is missing or damaged is yielded black with :attr:`CameraFrame.error` set (a camera
    dropout, not the end of the flight). ``decode_images=False`` yields 1x1 placeholders (replays of
    recorded odometry that need no pixels). ``gnss0`` is ground truth, so it is only yielded with
    ``include_ground_truth=True`` (converters, evaluation); the localizer never asks for it.
    """

    live = False

    def __init__(self, path: str | Path | Flight, *, include_ground_truth: bool = False,
                 decode_images: bool = True, prefetch: int = 8) -> None:
        self.flight = path if isinstance(path, Flight) else Flight.open(path)
        fl = self.flight
        self.path = fl.path
        self.metadata = fl.metadata
        self.decode_images = decode_images
        self.prefetch = max(1, int(prefetch))
        self._stops: list[threading.Event] = []
        self.camera = fl.camera
        self.imu = ImuSpec(rate_hz=fl.imu.rate_hz, noise=fl.imu.noise,
                           T_body_imu=tuple(tuple(r) for r in fl.imu.T_body_imu.tolist()))
        self.include_ground_truth = include_ground_truth
        streams = {Stream.CAMERA, Stream.IMU}
        streams |= {s for s, v in ((Stream.RANGE, fl.range), (Stream.BARO, fl.baro), (Stream.HEADING, fl.heading))
                    if v is not None}
        if include_ground_truth and fl.gnss is not None:
            streams.add(Stream.GNSS)
        self.streams = frozenset(streams)

    def _imu(self) -> Iterator[Sample]:
        imu = self.flight.imu
        for i in range(len(imu)):
            yield ImuSample(int(imu.t_ns[i]), imu.gyro[i].copy(), imu.accel[i].copy())

    def _frames(self) -> Iterator[Sample]:
        fl = self.flight
        if not self.decode_images:
            for t in fl.frame_t_ns:
                yield CameraFrame(int(t), _NO_IMAGE)
            return
        q: queue.Queue[tuple[int, Any, str | None]] = queue.Queue(maxsize=self.prefetch)
        stop = threading.Event()
        self._stops.append(stop)
        black = np.zeros((fl.camera.height, fl.camera.width, 3), np.uint8)

        def work() -> None:
            for i in range(len(fl)):
                try:
                    item: tuple[int, Any, str | None] = (int(fl.frame_t_ns[i]), fl.image(i), None)
                except FlightFormatError as exc:
                    item = (int(fl.frame_t_ns[i]), black, str(exc))
                except Exception as exc:  # anything else is raised on the consumer's side, not lost here
                    item = (int(fl.frame_t_ns[i]), exc, None)
                while not stop.is_set():
                    try:
                        q.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return

        thread = threading.Thread(target=work, name="frame-prefetch", daemon=True)
        thread.start()
        try:
            for _ in range(len(fl)):
                t_ns, img, err = q.get()
                if isinstance(img, BaseException):
                    raise img
                yield CameraFrame(t_ns, img, err)
        finally:  # the consumer stopped early (max frames, an error) or the flight ended
            stop.set()
            thread.join(timeout=2.0)

    def close(self) -> None:
        for stop in self._stops:
            stop.set()

    def __iter__(self) -> Iterator[Sample]:
        fl = self.flight
        parts: list[Iterator[Sample]] = [self._imu()]
        if fl.range is not None:
            parts.append(RangeSample(int(t), float(v)) for t, v in zip(fl.range.t_ns, fl.range.values, strict=True))
        if fl.baro is not None:
            parts.append(BaroSample(int(t), float(v)) for t, v in zip(fl.baro.t_ns, fl.baro.values, strict=True))
        if fl.heading is not None:
            parts.append(HeadingSample(int(t), float(v) % 360.0)
                         for t, v in zip(fl.heading.t_ns, fl.heading.values, strict=True))
        if Stream.GNSS in self.streams and fl.gnss is not None:
            g = fl.gnss
            parts.append(GnssSample(int(g.t_ns[i]), float(g.latitude[i]), float(g.longitude[i]), float(g.altitude[i]))
                         for i in range(len(g)))
        # Images last: on equal timestamps the IMU sample of that instant comes before the frame.
        parts.append(self._frames())
        return merge_streams(*parts)
