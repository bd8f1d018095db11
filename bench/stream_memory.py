"""Memory and per-frame cost of the ``foundloc run`` sample loop alone, over a long synthetic stream.

``python bench/stream_memory.py [--pack PACK] [--minutes 60] [--quick]``: a 24 Hz camera of 1x1 px frames and a 200 Hz
IMU go through :func:`runtime.localize.pipeline.run` with a constant-velocity odometry and two external
retrievals (no VIO, no VPR: what is measured is the loop's own bookkeeping: odometry.npz, histories,
timings, trajectory writing). Prints the resident memory every 5 minutes of flight and the wall time per
frame. Without ``--pack`` a small pack of a generated map is built first. The full pipeline over a long
flight is ``bench/longflight.py``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

import runtime.localize.pipeline as pl
from runtime.camera import PinholeRadTan
from runtime.sources.base import CameraFrame, ImuSample, ImuSpec, Sample, SourceBase, Stream


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


class Synthetic(SourceBase):
    live = False

    def __init__(self, minutes: float, rate_hz: float = 24.0, imu_hz: float = 200.0) -> None:
        self.camera = PinholeRadTan.from_hfov(64, 48, 80.0, rate_hz=rate_hz)
        self.imu = ImuSpec(rate_hz=imu_hz)
        self.streams = frozenset({Stream.CAMERA, Stream.IMU})
        self.n_imu = int(minutes * 60 * imu_hz)
        self.imu_dt = int(1e9 / imu_hz)
        self.cam_dt = int(1e9 / rate_hz)

    def __iter__(self) -> Iterator[Sample]:
        img = np.zeros((1, 1, 3), np.uint8)
        g, a = np.zeros(3), np.array([0.0, 0.0, 9.81])
        next_frame = 0
        for k in range(self.n_imu):
            t = k * self.imu_dt
            yield ImuSample(t, g, a)
            if t >= next_frame:
                yield CameraFrame(t, img)
                next_frame += self.cam_dt


class ConstantVelocity:
    name = "synthetic constant velocity"

    def feed(self, s: Any) -> None:
        pass

    def frame(self, i: int, t_ns: int, image: Any) -> tuple[np.ndarray, pl.VioStatus]:
        T = np.eye(4)
        T[0, 3] = t_ns * 1e-9 * 5.0
        return T, pl.VioStatus.TRACKING

    def agl(self, p: Any) -> None:
        return None


class Spec:
    live = False
    path = "synthetic"

    def __init__(self, minutes: float) -> None:
        self.minutes = minutes

    def open(self, decode_images: bool = True) -> Synthetic:
        return Synthetic(self.minutes)

    def describe(self) -> dict[str, Any]:
        return {"kind": "synthetic", "minutes": self.minutes}


def main(argv: list[str] | None = None) -> int:
    from runtime.features.tuning import tune_process

    tune_process()  # process settings of the entry points: OpenMP wait policy, allocator
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pack", type=Path, help="any map pack (its bounds and tile ids are used)")
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--quick", action="store_true", help="15 minutes of flight")
    args = ap.parse_args(argv)
    if args.quick:
        args.minutes = 15.0
    with tempfile.TemporaryDirectory() as d:
        if args.pack is None:
            from mapbuild.build import run as build
            from mapbuild.synthmap import SynthMapConf
            from mapbuild.synthmap import run as synth

            ortho = synth(SynthMapConf(size_m=400.0, seed=3), Path(d) / "map.tif")
            args.pack = Path(build([ortho], Path(d) / "map.fpack", tile_preset="quick", quiet=True))
        out = Path(d) / "run"
        ret = Path(d) / "retrievals.csv"
        ret.write_text("timestamp_ns,rank,tile_id,score\n1000000000,0,0,0.5\n2000000000,0,0,0.5\n")
        marks: list[tuple[float, float]] = []
        r0 = rss_mb()
        t0 = time.perf_counter()
        doc = pl.run(pl.PipelineConf(progress_every_s=300.0), pl.RunInputs(args.pack, None, out, ret,
                                                                           source=Spec(args.minutes)),
                     progress=lambda _line: marks.append((time.perf_counter() - t0, rss_mb())),
                     odometry=ConstantVelocity())
        wall = time.perf_counter() - t0
        n = doc["counts"]["camera_frames"]
        print(f"\n## Stream loop alone: {args.minutes:g} min at 24 Hz + 200 Hz IMU, {n} frames\n")
        print(f"wall {wall:.0f} s ({wall / n * 1e3:.2f} ms per frame incl. its IMU samples), RSS before {r0:.0f} MB, "
              f"odometry.npz {os.path.getsize(out / 'odometry.npz') / 1e6:.1f} MB\n")
        print("| flight time [min] | RSS [MB] |")
        print("|---|---|")
        for i, (_, m) in enumerate(marks):
            print(f"| {5 * (i + 1)} | {m:.1f} |")
        if len(marks) >= 3:
            x = 5.0 * np.arange(1, len(marks) + 1)
            print(f"\nRSS slope after the first 5 min: {np.polyfit(x[1:], [m for _, m in marks[1:]], 1)[0]:.3f} MB/min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
