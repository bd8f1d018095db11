"""Tiling throughput and peak memory on generated 0.1 m GeoTIFFs of growing size (memory must stay flat).

    python bench/tiling.py            # 5,000 and 20,000 px per side (the paper's 0.1 m source resolution)
    python bench/tiling.py --quick    # 2,000 and 5,000 px

Each GeoTIFF is generated block by block and each tiling run happens in a fresh subprocess, so the peak
RSS reported is that run's alone (it includes the imported libraries; see the baseline column).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

RES_M = 0.1
BLOCK = 512


def _make_fill(seed: int = 0):
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, (3, BLOCK, BLOCK), dtype=np.uint8)
    # cheap but position-dependent texture: a rolled noise block plus slow gradients
    import cv2

    base = np.stack([cv2.GaussianBlur(b, (0, 0), 1.5) for b in base])

    def fill(r0: int, c0: int, h: int, w: int) -> np.ndarray:
        blk = np.roll(base, ((r0 * 7 + c0 * 3) % BLOCK, (r0 * 5 + c0 * 11) % BLOCK), axis=(1, 2))[:, :h, :w]
        g = ((r0 // BLOCK + c0 // BLOCK) * 13) % 64
        return (blk // 2 + g).astype(np.uint8)

    return fill


def generate(path: Path, size: int) -> float:
    from mapbuild.testdata import write_geotiff

    t0 = time.perf_counter()
    write_geotiff(
        path,
        crs="EPSG:32633",
        transform=(RES_M, 0, 500000.0, 0, -RES_M, 5000000.0),
        width=size,
        height=size,
        fill=_make_fill(),
        compress=None,
        block=BLOCK,
    )
    return time.perf_counter() - t0


def worker(src: Path, out: Path) -> None:
    """Runs in a fresh process: tile ``src`` and print JSON with time, tiles and peak RSS."""
    import mapbuild.tiling as tiling

    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    res = tiling.run(tiling.TileConf(), [src], out)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(
        json.dumps(
            {
                "tiles": res.n_tiles,
                "cells": res.n_candidates,
                "seconds": res.seconds,
                "peak_rss_mb": peak / 1024,
                "baseline_rss_mb": base_rss / 1024,
            }
        )
    )


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smaller rasters (2,000 and 5,000 px)")
    ap.add_argument("--sizes", type=int, nargs="*", help="raster sides in pixels")
    ap.add_argument("--worker", nargs=2, metavar=("SRC", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        worker(Path(args.worker[0]), Path(args.worker[1]))
        return
    sizes = args.sizes or ([2000, 5000] if args.quick else [5000, 20000])
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_tiling_") as tmp:
        for size in sizes:
            src = Path(tmp) / f"ortho_{size}.tif"
            gen_s = generate(src, size)
            r = subprocess.run(
                [sys.executable, __file__, "--worker", str(src), str(Path(tmp) / f"p{size}.fpack")],
                capture_output=True,
                text=True,
                check=True,
            )
            stats = json.loads(r.stdout.strip().splitlines()[-1])
            rows.append((size, gen_s, stats))
            src.unlink()
    print("tiling bench: stride 40 m, footprint 60 m, 500 px tiles, source 0.1 m/px, EPSG:32633, 1 process")
    cols = ["raster px", "area km2", "gen s", "tiles", "tile s", "tiles/s", "peak RSS MB", "baseline MB"]
    hdr = " ".join(f"{c:>11}" for c in cols)
    print(hdr)
    print("-" * len(hdr))
    for size, gen_s, s in rows:
        area = (size * RES_M) ** 2 / 1e6
        vals = [
            size,
            f"{area:.3f}",
            f"{gen_s:.1f}",
            s["tiles"],
            f"{s['seconds']:.1f}",
            f"{s['tiles'] / s['seconds']:.2f}",
            f"{s['peak_rss_mb']:.0f}",
            f"{s['baseline_rss_mb']:.0f}",
        ]
        print(" ".join(f"{v:>11}" for v in vals))


if __name__ == "__main__":
    main()
