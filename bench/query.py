"""``foundloc query`` as a user runs it: one photo per process (process start, imports and pack open included),
then many photos in one process, with where the time goes.

    python bench/query.py                 # 8 frames of the independent autzen_dusk flight on the Autzen pack
    python bench/query.py --pack P --flight F --frames 12

The photos are camera frames of a flight made by another renderer (``../shared/data/independent_flights``),
queried with the flight's own compass heading, rangefinder height and camera file, as a photo with its
autopilot log would be. The pack is built with the product's defaults on first use (``bench/integrity.py``'s
cache). "right" is the top tile within one tile stride of the frame's GNSS truth.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

FOUNDLOC = REPO / ".venv" / "bin" / "foundloc"
TARGET_S = 1.5
# the in-process breakdown, run in a fresh interpreter so that its imports are counted
_BREAKDOWN = """
import json, sys, time
t0 = time.perf_counter()
from runtime.commands.query import run_query
from runtime.vpr import query as vq
import duckdb, faiss, jsonschema, pyproj, zarr  # what opening a pack loads
t1 = time.perf_counter()
args = json.loads(sys.argv[1])
r = vq.open_retriever(args["pack"])
t2 = time.perf_counter()
laps = []
for q in args["queries"]:
    s = time.perf_counter()
    run_query(args["pack"], q["image"], heading=q["heading"], agl=q["agl"], camera=args["camera"], k=5, retriever=r)
    laps.append(time.perf_counter() - s)
print(json.dumps({"imports_s": t1 - t0, "open_s": t2 - t1, "laps_s": laps}))
"""


def frames(flight: Path, n: int) -> list[dict[str, Any]]:
    """``n`` camera frames spread over the flight (after its first 5 s), each with the heading and range at
    its time and its GNSS truth (the flight as :class:`runtime.flight.Flight` reads it)."""
    from runtime.flight import Flight

    fl = Flight.open(flight)
    if fl.heading is None or fl.range is None or fl.gnss is None:
        raise SystemExit(f"{flight}: bench/query.py needs the heading0, range0 and gnss0 folders")
    t = np.asarray(fl.frame_t_ns, np.int64)
    picks = np.linspace(np.searchsorted(t, t[0] + 5_000_000_000), len(t) - 1, n).astype(int)

    def near(series_t: np.ndarray, ts: int) -> int:
        return int(np.argmin(np.abs(np.asarray(series_t, np.int64) - ts)))

    out = []
    for i in picks:
        h, r, g = near(fl.heading.t_ns, t[i]), near(fl.range.t_ns, t[i]), near(fl.gnss.t_ns, t[i])
        out.append({"image": str(fl.frame_files[i]), "heading": float(fl.heading.values[h]),
                    "agl": float(fl.range.values[r]),
                    "latlon": [float(fl.gnss.latitude[g]), float(fl.gnss.longitude[g])]})
    return out


def timed_query(pack: Path, camera: Path, qs: list[dict[str, Any]]) -> tuple[float, Any]:
    """``foundloc query`` of the frames ``qs`` in one process, with the first frame's heading and height (several
    IMAGE arguments share the options: only a single frame's answer is scored); its wall seconds and JSON."""
    cmd = [str(FOUNDLOC), "query", "--pack", str(pack), *[q["image"] for q in qs], "--heading",
           f"{qs[0]['heading']:.2f}", "--agl", f"{qs[0]['agl']:.2f}", "--camera", str(camera), "-k", "5"]
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    return time.perf_counter() - t0, json.loads(out)


def right(pack: Any, answer: dict[str, Any], latlon: list[float]) -> bool:
    e, n = pack.from_lonlat(latlon[1], latlon[0])
    top = answer["results"][0]
    return float(np.hypot(top["easting"] - float(e), top["northing"] - float(n))) <= float(pack.grid.stride_m)


def main(argv: list[str] | None = None) -> int:
    from integrity import Ctx, pack_path

    from runtime.pack import MapPack

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    shared = REPO.parent / "shared" / "data"
    ap.add_argument("--work", type=Path, default=REPO / "build" / "bench-integrity", help="pack cache")
    ap.add_argument("--pack", type=Path, help="query this pack (default: the Autzen pack, built on first use)")
    ap.add_argument("--flight", type=Path, default=shared / "independent_flights" / "autzen_dusk")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--quick", action="store_true", help="4 frames")
    a = ap.parse_args(argv)
    n = 4 if a.quick else a.frames
    pack = a.pack or pack_path(Ctx(a.work, shared, False), "autzen")
    camera = a.flight / "mav0" / "cam0" / "sensor.yaml"
    qs = frames(a.flight, n)
    opened = MapPack.open(pack, verify=False)
    walls, hits, stages = [], 0, []
    for q in qs:
        wall, ans = timed_query(pack, camera, [q])
        walls.append(wall)
        hits += right(opened, ans, q["latlon"])
        stages.append(ans["seconds"])
    batch_wall, batch = timed_query(pack, camera, qs)
    spec = json.dumps({"pack": str(pack), "camera": str(camera), "queries": qs})
    br = json.loads(subprocess.run([sys.executable, "-c", _BREAKDOWN, spec], capture_output=True, text=True,
                                   check=True, cwd=REPO).stdout)
    p50 = statistics.median(walls)
    print(f"pack {pack.name} ({len(opened.tiles)} tiles), {n} frames of {a.flight.name} with their compass heading, "
          f"rangefinder height and {camera.name}; one process each")
    print()
    print("| Figure | Value | Target | Ratio (value/target) |")
    print("|---|---|---|---|")
    print(f"| one photo per process, wall p50 (process start, imports, pack open, query, JSON) | {p50:.2f} s | "
          f"<= {TARGET_S:.1f} s | {p50 / TARGET_S:.2f} |")
    print(f"| ... slowest of {n} | {max(walls):.2f} s | | |")
    print(f"| {len(batch)} photos in one process, per photo | {batch_wall / len(batch):.2f} s | | |")
    print(f"| top tile right (within one stride of the GNSS truth) | {hits}/{n} | | |")
    print()
    print("| Part (one fresh process, then every photo in it) | seconds |")
    print("|---|---|")
    print(f"| imports (the command, the VPR query, the pack's libraries) | {br['imports_s']:.2f} |")
    print(f"| pack open: manifest, tile table, descriptors checked, index | {br['open_s']:.2f} |")
    print(f"| first query (map screen and tile reads made) | {br['laps_s'][0]:.2f} |")
    print(f"| later queries, median | {statistics.median(br['laps_s'][1:] or br['laps_s']):.2f} |")
    for key in stages[0]:
        print(f"| ... stage `{key}`, median over the one-photo processes | "
              f"{statistics.median(s[key] for s in stages):.3f} |")
    print(f"\n(command: python bench/query.py {' '.join(argv if argv is not None else sys.argv[1:])})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
