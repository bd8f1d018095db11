"""``mapbuild build`` speed on a real-imagery map with the default preset: in one process, then on a local Dask
cluster of 1 and of 2 worker processes, with each stage's seconds and whether the packs are the same.

    python bench/build.py               # the 9.4 km^2 map of bench/scale_vpr.py (NAIP years and Autzen, 1 m/px)
    python bench/build.py --area 1      # its 1.0 km^2 map
    python bench/build.py --quick       # the same as --area 1

The map is ``bench/scale_vpr.py``'s (real NAIP tiles of ten years and the Autzen orthophoto side by side, made
and cached on first use). Cluster start-up is in the Dask walls: it is what a user waits for.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

TARGET_KM2_PER_MIN = 1.0
STAGES = ("tile", "overview", "vocab", "describe", "index")


def build(tif: Path, out: Path, workers: int) -> dict[str, Any]:
    """One fresh build of ``tif`` into ``out``: wall seconds and the manifest."""
    shutil.rmtree(out, ignore_errors=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [str(REPO / ".venv" / "bin" / "mapbuild"), "build", str(tif), "--out", str(out)]
    if workers:
        cmd += ["--workers", str(workers)]
    t0 = time.perf_counter()
    with open(out.with_suffix(".log"), "w") as log:
        subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, check=True)
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "manifest": json.loads((out / "manifest.json").read_text())}


def km2(manifest: dict[str, Any]) -> float:
    e0, n0, e1, n1 = manifest["bounds"]["pack_crs"]
    return (e1 - e0) * (n1 - n0) / 1e6


def same_as(pack: Path, ref: Path) -> str:
    """Whether ``pack`` holds ``ref``'s tiles to the bit and its descriptors to float16 rounding (the workers'
    float sums run in another order, so the pack ids differ)."""
    import numpy as np

    from runtime.pack import MapPack

    a, b = MapPack.open(ref, verify=False), MapPack.open(pack, verify=False)
    same = all(a.manifest["arrays"][k]["sha256"] == b.manifest["arrays"][k]["sha256"]
               for k in ("tiles/images", "tiles/thumbs", "vpr/vocab"))
    d = float(np.abs(a.load("vpr/descriptors").astype(np.float32) - b.load("vpr/descriptors").astype(np.float32)).max())
    return f"{'yes' if same else 'NO'} (descriptors within {d:.0e})"


def main(argv: list[str] | None = None) -> int:
    import scale_vpr

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, default=REPO / "build" / "scale-vpr", help="bench/scale_vpr.py's cache")
    ap.add_argument("--area", type=float, default=10.0, help="km^2 (the nearest map of bench/scale_vpr.py)")
    ap.add_argument("--quick", action="store_true", help="the 1 km^2 map")
    a = ap.parse_args(argv)
    area = 1.0 if a.quick else a.area
    tif = scale_vpr.make_map(a.work, area, scale_vpr.layout_slots(100.0))
    runs, paths = {}, {}
    for label, workers in (("in process", 0), ("Dask, 1 worker", 1), ("Dask, 2 workers", 2)):
        print(f"building {tif.name}: {label} ...", flush=True)
        paths[label] = a.work / "build-bench" / f"{tif.stem}-w{workers}.fpack"
        runs[label] = build(tif, paths[label], workers)
    first = next(iter(runs.values()))["manifest"]
    area_km2, n = km2(first), int(first["n_tiles"])
    one = runs["in process"]["wall_s"]
    print(f"\n{tif.name}: {area_km2:.1f} km², {n} tiles, default preset, 2 cores\n")
    print("| build | wall s | km²/min | vs in process | " + " | ".join(f"{s} s" for s in STAGES) + " | same pack |")
    print("|---|---:|---:|---:|" + "---:|" * len(STAGES) + "---|")
    for label, r in runs.items():
        st = r["manifest"]["stages"]
        secs = " | ".join(f"{float(st.get(s, {}).get('summary', {}).get('seconds', float('nan'))):.1f}"
                          for s in STAGES)
        same = "(reference)" if label == "in process" else same_as(paths[label], paths["in process"])
        print(f"| {label} | {r['wall_s']:.0f} | {area_km2 / r['wall_s'] * 60:.2f} | {one / r['wall_s']:.2f}x | "
              f"{secs} | {same} |")
    best = max(area_km2 / r["wall_s"] * 60 for r in runs.values())
    print(f"\n| Figure | Value | Target | Ratio (value/target) |\n|---|---|---|---|\n"
          f"| best build rate | {best:.2f} km²/min | >= {TARGET_KM2_PER_MIN:.1f} km²/min | {best:.2f} |\n"
          f"| 2 workers over 1 worker | {runs['Dask, 1 worker']['wall_s'] / runs['Dask, 2 workers']['wall_s']:.2f}x "
          f"| | |")
    print(f"\n(command: python bench/build.py {' '.join(argv if argv is not None else sys.argv[1:])})")
    for p in paths.values():  # every run builds afresh: the packs (gigabytes at 9.4 km^2) are not kept, the logs are
        shutil.rmtree(p, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
