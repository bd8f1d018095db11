"""The paper's Table II on simulated flights: ATE (Ave, SD) per in-the-wild axis, one row per method.

For each column a flight is simulated over the map with that condition changed (``all``: every change at
once), the full pipeline runs once (VIO + VPR + sub-tile registration: the "FoundLoc + registration" row,
beyond the paper), and the paper's rows replay its VIO poses and VPR candidates (``odometry.npz`` /
``retrievals.csv``) so every method sees the same sensor data ("FoundLoc" is then the paper's tile-level
method: filtering, alignment, EKF, no registration). Ave/SD are over the
per-frame absolute errors of the column's flights from each method's first fix on.

    python bench/table2.py [--quick] [--map GEOTIFF] [--work DIR] [--seeds N]

Paper anchor (DINO, real flights): FoundLoc 19.38 m average ATE (SD 6.11); VPR only 80.96; VIO+IP 24.18.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

METHODS = [("VIO+IP", "vio-ip"), ("VPR only", "vpr-only"), ("NF", "nf"), ("FoundLoc", "full"),
           ("FoundLoc + registration", "full+reg")]
COLUMNS = ["season", "light", "altitude", "pattern", "weather", "all"]
TTFF: dict[str, list[float]] = {}  # method -> time to first fix of every flight
RTF: list[float] = []  # real-time factor of the full runs (inline VPR)


def conditions(column: str, duration_s: float, seed: int, quick: bool = False) -> dict[str, Any]:
    from mapbuild.simulate import Light, Pattern, Season, Weather

    # A 10 Hz 320x256 camera: rendering dominates the bench on 2 cores (a 24 Hz 640x512 frame costs ~10x);
    # `--camera-24hz` gives the paper-like camera for a long run.
    camera = {"rate_hz": 10.0, "width": 320, "height": 256} if quick else {}
    base: dict[str, Any] = {"trajectory": {"pattern": Pattern.EIGHT, "altitude_m": 60.0, "speed_mps": 10.0,
                                           "duration_s": duration_s},
                            "camera": camera, "appearance": {}, "seed": seed}
    tr, ap = base["trajectory"], base["appearance"]
    if column in ("season", "all"):
        ap["season"] = Season.AUTUMN
    if column in ("light", "all"):
        ap["light"] = Light.LOW_SUN
    if column in ("altitude", "all"):
        tr["altitude_m"], tr["climb_to_m"] = 50.0, 100.0
    if column in ("pattern", "all"):
        tr["pattern"] = Pattern.RECTANGLE
    if column in ("weather", "all"):
        ap["weather"] = Weather.HAZE
    base["name"] = f"{column}-s{seed}"
    return base


def ensure_map(work: Path, map_path: Path | None, size_m: float) -> Path:
    if map_path is not None:
        return map_path
    from mapbuild.synthmap import SynthMapConf
    from mapbuild.synthmap import run as synth

    out = work / f"synthmap_{int(size_m)}m.tif"
    if not out.exists():
        print(f"generating a {size_m:.0f} m synthetic orthophoto ...", flush=True)
        synth(SynthMapConf(size_m=size_m, seed=7), out)
    return out


def run_column(column: str, ortho: Path, pack: Path, work: Path, duration_s: float, seeds: int,
               quick: bool = False) -> dict[str, list[np.ndarray]]:
    from mapbuild.simulate import run as simulate
    from runtime.commands.eval import evaluate_run
    from runtime.commands.run import build_conf
    from runtime.localize.fusion import Baseline
    from runtime.localize.pipeline import RecordedOdometry, RunInputs
    from runtime.localize.pipeline import run as run_pipeline

    errs: dict[str, list[np.ndarray]] = {m: [] for _, m in METHODS}
    for seed in range(seeds):
        fl = work / "flights" / f"{column}-s{seed}"
        if not (fl / "mav0").is_dir():
            simulate(conditions(column, duration_s, seed, quick), ortho, fl)
        full_out = work / "runs" / f"{column}-s{seed}" / "full+reg"
        t0 = time.perf_counter()
        doc = run_pipeline(build_conf(Baseline.FULL, sync_vpr=True), RunInputs(pack, fl, full_out))
        RTF.append(float(doc["real_time_factor"]))
        print(f"  {column} seed {seed}: full run {time.perf_counter() - t0:.0f} s wall "
              f"(real-time factor {doc['real_time_factor']:.2f} with inline VPR)", flush=True)
        for _, m in METHODS:
            out = full_out if m == "full+reg" else full_out.parent / m
            if m != "full+reg":
                retr = None if m == "vio-ip" else full_out / "retrievals.csv"
                run_pipeline(build_conf(Baseline(m)), RunInputs(pack, fl, out, retr),
                             odometry=RecordedOdometry(full_out / "odometry.npz"))
            ev = evaluate_run(out, fl, pack, plots=False).evaluation
            errs[m].append(ev.errors[len(ev.errors) - ev.ate.n:])
            TTFF.setdefault(m, []).append(ev.time_to_first_fix_s)
    return errs


def markdown(results: dict[str, dict[str, list[np.ndarray]]]) -> str:
    cols = [c for c in COLUMNS if c in results]
    head = "| Method | " + " | ".join(f"{c} Ave | {c} SD" for c in cols) + " |"
    sep = "|---|" + "---|---|" * len(cols)
    lines = [head, sep]
    for label, m in METHODS:
        cells = []
        for c in cols:
            e = np.concatenate(results[c][m]) if results[c][m] else np.array([])
            cells += [f"{e.mean():.2f}" if len(e) else "n/a", f"{e.std():.2f}" if len(e) else "n/a"]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from runtime.features.tuning import tune_process

    tune_process()  # process settings of the entry points: OpenMP wait policy, allocator
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="short flights, one seed (a few minutes)")
    ap.add_argument("--map", type=Path, default=None, help="orthophoto GeoTIFF (default: a generated one)")
    ap.add_argument("--work", type=Path, default=None, help="default: build/table2[-quick]")
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--columns", default=",".join(COLUMNS))
    ap.add_argument("--camera-24hz", action="store_true", help="24 Hz 640x512 camera (slow to render)")
    a = ap.parse_args(argv)
    duration = 60.0 if a.quick else 90.0
    seeds = a.seeds or (1 if a.quick else 2)
    small_camera = not a.camera_24hz
    cols = [c for c in a.columns.split(",") if c]
    a.work = a.work or REPO / "build" / ("table2-quick" if a.quick else "table2")
    a.work.mkdir(parents=True, exist_ok=True)
    from mapbuild.build import run as build

    ortho = ensure_map(a.work, a.map, 1000.0 if a.quick else 1500.0)
    pack = build([ortho], a.work / "map.fpack", tile_preset="quick", quiet=True)
    t0 = time.perf_counter()
    results = {}
    for c in cols:
        print(f"column {c} ...", flush=True)
        results[c] = run_column(c, ortho, pack, a.work, duration, seeds, small_camera)
    table = markdown(results)
    print()
    cam = "10 Hz 320x256" if small_camera else "24 Hz 640x512"
    print(f"Table II (simulated, weights-free RootSIFT VPR; {seeds} flight(s) x {duration:.0f} s per column, "
          f"{cam} camera; ATE in metres from each method's first fix)")
    print()
    print(table)
    print()
    print("Mean ATE over the columns: " + "; ".join(
        f"{label} {np.mean([np.concatenate(results[c][m]).mean() for c in results if results[c][m]]):.2f} m"
        for label, m in METHODS))
    print("Time to first fix [s], mean (max) over the flights: " + "; ".join(
        f"{label} {np.nanmean(TTFF[m]):.1f} ({np.nanmax(TTFF[m]):.1f})" for label, m in METHODS if TTFF.get(m)))
    print(f"Real-time factor of the full runs (VPR inline, on this machine): mean {np.mean(RTF):.2f}, "
          f"min {np.min(RTF):.2f}")
    summary = {c: {m: {"ave": float(np.concatenate(v).mean()), "sd": float(np.concatenate(v).std())}
                   for m, v in r.items() if v} for c, r in results.items()}
    (a.work / "table2.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"\n({time.perf_counter() - t0:.0f} s; results in {a.work / 'table2.json'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
