"""The paper's Table II on simulated flights: ATE (Ave, SD) per in-the-wild axis, one row per method.

For each column a flight is simulated over the map with that condition changed (``all``: every change at
once), the full pipeline runs once (VIO + VPR + sub-tile registration: the "FoundLoc + registration" row,
beyond the paper), and the paper's rows replay its VIO poses and VPR candidates (``odometry.npz`` /
``retrievals.csv``) so every method sees the same sensor data ("FoundLoc" is then the paper's tile-level
method: filtering, alignment, EKF, no registration). Ave/SD are over the
per-frame absolute errors of the column's flights from each method's first fix on.

Two sets of flights (``--set current|hard|both``):

- ``current``: the paper's axes over one generated orthophoto with the simulator's default sensors
  (industrial IMU with an offline accelerometer calibration, 10 Hz 320x256 camera in ``--quick``).
- ``hard``: sensors as real small drones have them and ground a tracker finds hard: a consumer MEMS IMU
  with no accelerometer calibration in the flight, a 20 Hz camera with radial distortion (k1 -0.06,
  k2 0.008) on a slightly tilted mount, attitude into a 6 m/s wind, 70-95 m above ground. Columns:
  ``fields`` (a real aerial survey: NAIP 2018 of North Dakota farmland and lakes, its ground scaled x0.2 to
  1 m/px; the pack is built from the NAIP 2016 survey of the same place, so crops, water and sun really
  changed, with 15 % of it cut out as holes), ``canopy`` (a generated closed forest canopy; the pack from the
  same canopy with holes), ``dusk`` (the fields flight after sunset) and ``all`` (canopy at dusk, low sun
  gradient, 10 m/s wind). Time to first fix is printed per set; a flight without any fix counts as its
  whole duration in the "max" and is reported as "no fix".

    python bench/table2.py [--quick] [--set both] [--map GEOTIFF] [--work DIR] [--seeds N]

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
HARD_COLUMNS = ["fields", "canopy", "dusk", "all"]
NAIP_FLOWN, NAIP_MAPPED = "m_4709963_se_14_1_20180716.tif", "m_4709963_se_14_1_20160816.tif"
NAIP_SCALE = 0.2  # 5 m/px -> 1 m/px: a 934 x 724 m map
TTFF: dict[str, list[float]] = {}  # method -> time to first fix of every flight (nan: never fixed)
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


def hard_conditions(column: str, duration_s: float, seed: int, quick: bool = False) -> dict[str, Any]:
    """A flight of the hard set: consumer IMU without calibration, 20 Hz distorted camera on a tilted mount,
    wind, track heading (see the module docstring)."""
    from mapbuild.simulate import HeadingMode, Light, Pattern

    width, height = (320, 256) if quick else (640, 512)
    canopy = column in ("canopy", "all")
    conf: dict[str, Any] = {
        "trajectory": {"pattern": Pattern.EIGHT, "altitude_m": 70.0 if canopy else 95.0, "speed_mps": 10.0,
                       "duration_s": duration_s, "margin_m": 230.0 if canopy else 240.0},
        "dynamics": {"heading": HeadingMode.TRACK, "wind_mps": 10.0 if column == "all" else 6.0,
                     "gust_mps": 1.5},
        "camera": {"rate_hz": 20.0, "width": width, "height": height, "distortion": (-0.06, 0.008, 0.0, 0.0),
                   "mount_pitch_deg": 2.0, "mount_roll_deg": -1.5},
        "imu": {"grade": "consumer", "accel_calibration": False},
        "appearance": {"light": Light.DUSK} if column in ("dusk", "all") else {},
        "seed": seed, "name": f"hard-{column}-s{seed}",
    }
    return conf


def ensure_hard_maps(work: Path, shared: Path) -> dict[str, tuple[Path, Path]]:
    """(map flown, map the pack is built from) per hard column; the packs' maps have holes."""
    from mapbuild.simulate.testmaps import holed_copy, make_canopy_map, rescaled_copy

    maps = work / "maps"
    maps.mkdir(parents=True, exist_ok=True)
    naip = shared / "naip_multitemporal"
    flown, mapped = maps / "naip2018_x0.2.tif", maps / "naip2016_x0.2_holes.tif"
    if not flown.exists():
        rescaled_copy(naip / NAIP_FLOWN, flown, NAIP_SCALE)
    if not mapped.exists():
        rescaled_copy(naip / NAIP_MAPPED, maps / "naip2016_x0.2.tif", NAIP_SCALE)
        holed_copy(maps / "naip2016_x0.2.tif", mapped, fraction=0.15, blob_m=60.0, seed=1)
    canopy, canopy_holes = maps / "canopy_1000m.tif", maps / "canopy_1000m_holes.tif"
    if not canopy.exists():
        make_canopy_map(canopy, 1000.0, 0.5, seed=3)
    if not canopy_holes.exists():
        holed_copy(canopy, canopy_holes, fraction=0.15, blob_m=60.0, seed=2)
    return {"fields": (flown, mapped), "dusk": (flown, mapped), "canopy": (canopy, canopy_holes),
            "all": (canopy, canopy_holes)}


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
               quick: bool = False, hard: bool = False, tag: str = "") -> dict[str, list[np.ndarray]]:
    from mapbuild.simulate import run as simulate
    from runtime.commands.eval import evaluate_run
    from runtime.commands.run import build_conf
    from runtime.localize.fusion import Baseline
    from runtime.localize.pipeline import RecordedOdometry, RunInputs
    from runtime.localize.pipeline import run as run_pipeline

    errs: dict[str, list[np.ndarray]] = {m: [] for _, m in METHODS}
    for seed in range(seeds):
        fl = work / "flights" / (f"hard-{column}-s{seed}" if hard else f"{column}-s{seed}")
        if not (fl / "mav0").is_dir():
            conf = hard_conditions(column, duration_s, seed, quick) if hard else conditions(column, duration_s,
                                                                                           seed, quick)
            simulate(conf, ortho, fl)
        full_out = work / "runs" / (fl.name + tag) / "full+reg"
        t0 = time.perf_counter()
        doc = run_pipeline(build_conf(Baseline.FULL, sync_vpr=True), RunInputs(pack, fl, full_out))
        RTF.append(float(doc["real_time_factor"]))
        counts = doc.get("counts", {})
        print(f"  {column} seed {seed}: full run {time.perf_counter() - t0:.0f} s wall "
              f"(real-time factor {doc['real_time_factor']:.2f} with inline VPR); first fix "
              f"{doc.get('first_fix_s')} s, VIO resets {counts.get('vio_resets', 0)}, "
              f"lost {counts.get('lost_events', 0)}, notes {doc.get('notes') or 'none'}", flush=True)
        for _, m in METHODS:
            out = full_out if m == "full+reg" else full_out.parent / m
            if m != "full+reg":
                retr = None if m == "vio-ip" else full_out / "retrievals.csv"
                run_pipeline(build_conf(Baseline(m)), RunInputs(pack, fl, out, retr),
                             odometry=RecordedOdometry(full_out / "odometry.npz"))
            ev = evaluate_run(out, fl, pack, plots=False).evaluation
            errs[m].append(ev.errors[len(ev.errors) - ev.ate.n:])
            ttff = ev.time_to_first_fix_s
            TTFF.setdefault(m, []).append(float("nan") if ttff is None else float(ttff))
    return errs


def markdown(results: dict[str, dict[str, list[np.ndarray]]]) -> str:
    cols = list(results)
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


def ttff_line(duration_s: float) -> str:
    """Time to first fix per method: mean over the flights that got one, max with a flight that never did
    counted as its whole duration, and how many never did."""
    parts = []
    for label, m in METHODS:
        t = np.asarray(TTFF.get(m, []), float)
        if not len(t):
            continue
        ok = np.isfinite(t)
        mean = f"{t[ok].mean():.1f}" if ok.any() else "no fix"
        worst = np.where(ok, t, duration_s).max()
        parts.append(f"{label} {mean} ({worst:.1f}{'' if ok.all() else f', {int((~ok).sum())} without a fix'})")
    return "; ".join(parts)


def report(results: dict[str, dict[str, list[np.ndarray]]], title: str, duration_s: float) -> str:
    lines = [title, "", markdown(results), ""]
    means = []
    for label, m in METHODS:
        v = [np.concatenate(results[c][m]).mean() for c in results if results[c][m]
             and len(np.concatenate(results[c][m]))]
        means.append(f"{label} {np.mean(v):.2f} m" if v else f"{label} n/a")
    lines.append("Mean ATE over the columns: " + "; ".join(means))
    lines.append("Time to first fix [s], mean (max) over the flights: " + ttff_line(duration_s))
    lines.append(f"Real-time factor of the full runs (VPR inline, on this machine): mean {np.mean(RTF):.2f}, "
                 f"min {np.min(RTF):.2f}")
    return "\n".join(lines)


def summary(results: dict[str, dict[str, list[np.ndarray]]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for c, r in results.items():
        out[c] = {}
        for m, v in r.items():
            e = np.concatenate(v) if v else np.array([])
            out[c][m] = {"ave": float(e.mean()), "sd": float(e.std())} if len(e) else {"ave": None, "sd": None}
    return out


def describe_vpr(preset: str) -> str:
    """The VPR of the packs, for the table titles."""
    from runtime.vpr.conf import resolve_vpr

    e = resolve_vpr(preset).extractor
    if e.backend.value == "rootsift":
        return f"weights-free RootSIFT VPR (`{preset}`)"
    return f"`{preset}` VPR ({e.arch}, layer {e.layer}, {e.facet.value} facet, {e.input_hw[0]} px)"


def main(argv: list[str] | None = None) -> int:
    from runtime.features.tuning import tune_process

    tune_process()  # process settings of the entry points: OpenMP wait policy, allocator
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="short flights, one seed (a few minutes)")
    ap.add_argument("--set", choices=["current", "hard", "both"], default="current", dest="sets",
                    help="which flights: the paper's axes with default sensors, the hard set, or both")
    ap.add_argument("--map", type=Path, default=None, help="orthophoto GeoTIFF of the current set "
                                                          "(default: a generated one)")
    ap.add_argument("--shared", type=Path, default=REPO.parent / "shared" / "data",
                    help="the real data folder (the hard set's NAIP surveys)")
    ap.add_argument("--work", type=Path, default=None, help="default: build/table2[-quick]")
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--duration", type=float, default=None, help="seconds per flight (default 60, --quick 60)")
    ap.add_argument("--columns", default=None, help="comma-separated columns of the set(s) to run")
    ap.add_argument("--preset", default=None, help="VPR preset of the packs (default: the product's default)")
    ap.add_argument("--weights", type=Path, default=None, help="checkpoint for a DINO preset (a local file)")
    ap.add_argument("--camera-24hz", action="store_true", help="24 Hz 640x512 camera (slow to render); the "
                                                              "hard set then flies 640x512 at 20 Hz")
    a = ap.parse_args(argv)
    duration = a.duration or (60.0 if a.quick else 90.0)
    seeds = a.seeds or (1 if a.quick else 2)
    small_camera = not a.camera_24hz
    a.work = a.work or REPO / "build" / ("table2-quick" if a.quick else "table2")
    a.work.mkdir(parents=True, exist_ok=True)
    from mapbuild.build import run as mapbuild_run
    from runtime.vpr.conf import DEFAULT_PRESET

    preset = a.preset or DEFAULT_PRESET
    tag = "" if preset == DEFAULT_PRESET else f"-{preset}"
    vpr_overrides = {"extractor": {"weights": str(a.weights.resolve())}} if a.weights else None
    vpr_name = describe_vpr(preset)

    def build(sources: list[Path], out: Path, **kw: Any) -> Path:
        out = out.with_name(out.stem + tag + out.suffix)
        return Path(mapbuild_run(sources, out, preset=preset, vpr_overrides=vpr_overrides, **kw))

    t0 = time.perf_counter()
    texts, js = [], {}
    wanted = set(a.columns.split(",")) if a.columns else None
    if a.sets in ("current", "both"):
        ortho = ensure_map(a.work, a.map, 1000.0 if a.quick else 1500.0)
        pack = build([ortho], a.work / "map.fpack", tile_preset="quick", quiet=True)
        results = {}
        for c in [c for c in COLUMNS if wanted is None or c in wanted]:
            print(f"column {c} ...", flush=True)
            results[c] = run_column(c, ortho, pack, a.work, duration, seeds, small_camera, tag=tag)
        cam = "10 Hz 320x256" if small_camera else "24 Hz 640x512"
        texts.append(report(results, f"Table II, current set (simulated, industrial IMU with an accelerometer "
                                     f"calibration, {vpr_name}; {seeds} flight(s) x "
                                     f"{duration:.0f} s per column, {cam} camera; ATE in metres from each "
                                     f"method's first fix)", duration))
        js["current"] = summary(results)
    if a.sets in ("hard", "both"):
        TTFF.clear()
        RTF.clear()
        maps = ensure_hard_maps(a.work, a.shared)
        packs: dict[Path, Path] = {}
        results = {}
        for c in [c for c in HARD_COLUMNS if wanted is None or c in wanted]:
            flown, mapped = maps[c]
            if mapped not in packs:
                packs[mapped] = build([mapped], a.work / f"{mapped.stem}.fpack", tile_preset="quick", quiet=True)
            print(f"hard column {c} ...", flush=True)
            results[c] = run_column(c, flown, packs[mapped], a.work, duration, seeds, small_camera, hard=True,
                                    tag=tag)
        cam = "20 Hz 320x256" if small_camera else "20 Hz 640x512"
        texts.append(report(results, f"Table II, hard set (consumer IMU without calibration, {cam} camera with "
                                     f"radial distortion on a tilted mount, 6-10 m/s wind, 70-95 m; packs from "
                                     f"maps with 15 % holes; {vpr_name}; {seeds} flight(s) x "
                                     f"{duration:.0f} s per column; ATE in metres from each method's first fix)",
                            duration))
        js["hard"] = summary(results)
    print()
    print("\n\n".join(texts))
    (a.work / "table2.json").write_text(json.dumps(js, indent=2) + "\n")
    print(f"\n({time.perf_counter() - t0:.0f} s; results in {a.work / 'table2.json'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
