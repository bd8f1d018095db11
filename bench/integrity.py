"""False fixes of ``foundloc run``: is an ``aligned`` row ever far from the truth while its std is small?

Per flight (kidnapped start, the product's default ``full`` method and configuration): time to first fix,
share of time aligned (overall and from the first fix on), **seconds confidently wrong** (aligned rows whose
horizontal error exceeds max(3σ, 15 m), σ = sqrt(std_e² + std_n²), counted in flight time), max and mean
error while aligned, σ-consistency (share of aligned rows within 3σ) and, when ``trajectory.csv`` carries
``hpl_m``, the share of aligned rows inside that protection radius. Three groups of flights: independent
(rendered by a program that is not this project's, ``../shared/data/independent_flights``, each also without
its compass and with the compass 30° off), generated (``mapbuild simulate``: cross-year look-alike fields,
forest canopy, a map with holes, a town, dusk, a biased and a missing compass) and injected false-positive
retrievals (a real run's ``retrievals.csv`` with consistent wrong clusters or a displaced copy of the true
track mixed in, replayed with ``--retrievals`` on the run's own VIO poses; such a replay runs no sub-tile
registration, so these rows score the tile-level filter, alignment and EKF against the unchanged replay).

    python bench/integrity.py [--quick] [--flights NAME,...] [--work DIR] [--shared DIR] [--pack KEY=PACK]
                              [--rerun | --cached]
    python bench/integrity.py --list

Packs, flights and runs are cached under ``--work`` (default ``build/bench-integrity``) and reused; a run
is redone only when its resolved configuration changes (``--rerun``: always, after a code change; ``--cached``:
never, only scored). ``--pack autzen=PATH`` uses a pack built elsewhere.
Targets: 0 s confidently wrong on every flight, σ-consistency >= 99 %, first fix < 30 s where the map allows.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

NAIP = "naip_multitemporal/m_4709963_se_14_1_{}.tif"
NAIP_YEARS = {"2009": "20090818", "2010": "20100629", "2012": "20120731", "2014": "20140720", "2015": "20150926",
              "2016": "20160816", "2017": "20170827", "2018": "20180716", "2019": "20190904", "2020": "20200831"}
NAIP_SCALE = 0.2  # 5 m/px -> 1 m/px, as the independent NAIP flight was rendered
AUTZEN = "autzen/autzen_ortho_epsg2994.tif"
WRONG_FLOOR_M, SIGMA_K = 15.0, 3.0
TARGET_CONSISTENCY, TARGET_FIX_S = 0.99, 30.0
INJECT_BLOCK = 5  # consecutive keyframes a wrong cluster stays for (about 10-15 s of flight)
INJECT_TOP = 3  # wrong candidates put at the head of each affected keyframe's list
INJECT_RATES = (0.1, 0.3, 0.5)


@dataclass(frozen=True)
class Ctx:
    work: Path
    shared: Path
    quick: bool
    packs_given: dict[str, Path] = field(default_factory=dict)
    cached: bool = False  # score the runs already in the work dir; build, simulate and run nothing
    rerun: bool = False  # redo finished runs: their configuration can be the same while the code changed

    @property
    def runs(self) -> Path:
        return self.work / ("runs-quick" if self.quick else "runs")


@dataclass(frozen=True)
class Row:
    name: str
    group: str  # independent | generated | injected
    map_desc: str
    flight_desc: str
    pack: str  # key of PACKS
    flight: Callable[[Ctx], Path]
    base: str | None = None  # injected: the row whose run's retrievals and VIO poses are replayed
    inject: tuple[str, float] | None = None  # (cluster | shift, share of keyframes)
    quick: bool = False  # also in --quick


# --- maps and packs -------------------------------------------------------------------------------------
def naip_ul(ctx: Ctx, year: str) -> Path:
    """A NAIP survey with its pixel size scaled 5 m -> 1 m about the upper-left corner (how the independent
    NAIP flight was rendered)."""
    from mapbuild.simulate.testmaps import rescaled_copy_upper_left

    out = ctx.work / "maps" / f"naip{year}_x0.2_ul.tif"
    if not out.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        rescaled_copy_upper_left(ctx.shared / NAIP.format(NAIP_YEARS[year]), out, NAIP_SCALE)
    return out


def naip_holes(ctx: Ctx) -> Path:
    from mapbuild.simulate.testmaps import holed_copy

    out = ctx.work / "maps" / "naip2014_x0.2_ul_holes.tif"
    if not out.exists():
        holed_copy(naip_ul(ctx, "2014"), out, fraction=0.15, blob_m=60.0, seed=1)
    return out


def canopy_map(size_m: float, seed: int) -> Callable[[Ctx], Path]:
    def make(ctx: Ctx) -> Path:
        from mapbuild.simulate.testmaps import make_canopy_map

        out = ctx.work / "maps" / f"canopy_{size_m:.0f}m.tif"
        if not out.exists():
            out.parent.mkdir(parents=True, exist_ok=True)
            make_canopy_map(out, size_m, 0.5, seed=seed)
        return out

    return make


canopy = canopy_map(1000.0, 3)
# a forest of 1.44 km^2: the size at which a flight without a compass never fixed before strip matching
forest = canopy_map(1200.0, 7)


def naip_year(year: str) -> Callable[[Ctx], Path]:
    return lambda c: naip_ul(c, year)


PACKS: dict[str, tuple[str, Callable[[Ctx], Path]]] = {
    "autzen": ("Autzen ortho (0.3 m)", lambda c: c.shared / AUTZEN),
    **{f"naip{y}": (f"NAIP {y} at 1 m/px", naip_year(y)) for y in NAIP_YEARS},
    "naip2014-holes": ("NAIP 2014 at 1 m/px, 15 % holes", naip_holes),
    "canopy": ("generated canopy (0.5 m)", canopy),
    "forest": ("generated canopy, 1.44 km² (0.5 m)", forest),
}


def pack_path(ctx: Ctx, key: str) -> Path:
    """The pack (built with the product's defaults on first use)."""
    if key in ctx.packs_given:
        return ctx.packs_given[key]
    out = ctx.work / "packs" / f"{key}.fpack"
    if not (out / "manifest.json").is_file() or "index" not in json.loads((out / "manifest.json").read_text()).get(
            "stages", {}):
        src = PACKS[key][1](ctx)
        say(f"building pack {out.name} from {src.name} (minutes) ...")
        out.parent.mkdir(parents=True, exist_ok=True)
        with open(ctx.work / f"build-{key}.log", "w") as log:
            subprocess.run([str(REPO / ".venv" / "bin" / "mapbuild"), "build", str(src), "--out", str(out)],
                           stdout=log, stderr=subprocess.STDOUT, check=True)
    return out


# --- flights --------------------------------------------------------------------------------------------
def independent(name: str) -> Callable[[Ctx], Path]:
    return lambda c: c.shared / "independent_flights" / name


def derived(parent: Callable[[Ctx], Path], tag: str, compass_bias_deg: float | None) -> Callable[[Ctx], Path]:
    """A copy of a flight without its compass (``None``) or with the compass rotated by a constant bias;
    everything else is linked, not copied (the images are large)."""

    def make(c: Ctx) -> Path:
        src = parent(c)
        out = c.work / "flights" / f"{src.name}-{tag}"
        if out.is_dir():
            return out
        tmp = out.with_name(out.name + ".partial")
        shutil.rmtree(tmp, ignore_errors=True)
        (tmp / "mav0").mkdir(parents=True)
        for p in src.iterdir():
            if p.name != "mav0":
                (tmp / p.name).symlink_to(p.resolve())
        for p in (src / "mav0").iterdir():
            if p.name != "heading0":
                (tmp / "mav0" / p.name).symlink_to(p.resolve())
        if compass_bias_deg is not None:
            biased_compass(src / "mav0" / "heading0", tmp / "mav0" / "heading0", compass_bias_deg)
        tmp.rename(out)
        return out

    return make


def biased_compass(src: Path, dst: Path, bias_deg: float) -> None:
    dst.mkdir()
    for p in src.iterdir():
        if p.name != "data.csv":
            (dst / p.name).symlink_to(p.resolve())
    lines = (src / "data.csv").read_text().splitlines()
    out = [lines[0]]
    for line in lines[1:]:
        if line.strip():
            t, h = line.split(",")[:2]
            out.append(f"{t.strip()},{(float(h) + bias_deg) % 360.0:.3f}")
    (dst / "data.csv").write_text("\n".join(out) + "\n")


def generated(column: str, ortho: Callable[[Ctx], Path], tag: str) -> Callable[[Ctx], Path]:
    """A flight of the hard set of bench/table2.py (consumer IMU without calibration, 20 Hz distorted camera
    on a tilted mount, wind, track heading): ``column`` picks dusk and the canopy altitude."""

    def make(c: Ctx) -> Path:
        from table2 import hard_conditions

        from mapbuild.simulate import run as simulate

        out = c.work / "flights" / (f"gen-{tag}" + ("-quick" if c.quick else ""))
        if not (out / "mav0").is_dir():
            conf = hard_conditions(column, 45.0 if c.quick else 60.0, seed=0, quick=c.quick)
            conf["name"] = out.name
            say(f"simulating {out.name} ({conf['camera']['width']}x{conf['camera']['height']}, minutes) ...")
            simulate(conf, ortho(c), out)
        return out

    return make


GEN_FIELDS = generated("fields", lambda c: naip_ul(c, "2018"), "fields")
NAIP_FLIGHT = independent("naip2012_dusk")
AUTZEN_FLIGHT = independent("autzen_dusk")


def rows() -> list[Row]:
    au, na = "Autzen ortho", "NAIP 2012 at 1 m/px"
    out = [
        Row("ind-autzen", "independent", PACKS["autzen"][0], f"autzen_dusk ({au}, dusk)", "autzen", AUTZEN_FLIGHT,
            quick=True),
        Row("ind-autzen-nocompass", "independent", PACKS["autzen"][0], "autzen_dusk, heading0 removed", "autzen",
            derived(AUTZEN_FLIGHT, "nocompass", None), quick=True),
        Row("ind-autzen-compass+30", "independent", PACKS["autzen"][0], "autzen_dusk, compass +30°", "autzen",
            derived(AUTZEN_FLIGHT, "compass+30", 30.0)),
        Row("ind-naip", "independent", PACKS["naip2014"][0], f"naip2012_dusk ({na}, dusk)", "naip2014",
            NAIP_FLIGHT, quick=True),
        Row("ind-naip-nocompass", "independent", PACKS["naip2014"][0], "naip2012_dusk, heading0 removed",
            "naip2014", derived(NAIP_FLIGHT, "nocompass", None)),
        Row("ind-naip-compass+30", "independent", PACKS["naip2014"][0], "naip2012_dusk, compass +30°", "naip2014",
            derived(NAIP_FLIGHT, "compass+30", 30.0)),
        Row("ind-naip-2016", "independent", PACKS["naip2016"][0], f"naip2012_dusk ({na}, dusk)", "naip2016",
            NAIP_FLIGHT),
    ]
    for base, flight, pack, rates in (("ind-autzen", AUTZEN_FLIGHT, "autzen", INJECT_RATES),
                                      ("ind-naip", NAIP_FLIGHT, "naip2014", (0.3,))):
        what = f"{base}'s retrievals and VIO poses"
        out.append(Row(f"inj-{base[4:]}-replay", "injected", PACKS[pack][0], f"{what}, unchanged", pack, flight,
                       base=base, inject=("cluster", 0.0), quick=True))
        for mode, label in (("cluster", "wrong clusters"), ("shift", "displaced true track")):
            for r in rates:
                out.append(Row(f"inj-{base[4:]}-{mode}-{round(100 * r)}", "injected", PACKS[pack][0],
                               f"{what}, {label} on {100 * r:.0f} % of keyframes", pack, flight, base=base,
                               inject=(mode, r), quick=r == 0.3 and base == "ind-autzen"))
    n18 = "NAIP 2018 at 1 m/px"
    out += [
        Row("gen-fields", "generated", PACKS["naip2014"][0], f"simulated over {n18} (cross-year)", "naip2014",
            GEN_FIELDS, quick=True),
        Row("gen-holes", "generated", PACKS["naip2014-holes"][0], f"simulated over {n18}", "naip2014-holes",
            GEN_FIELDS),
        Row("gen-canopy", "generated", PACKS["canopy"][0], "simulated over the same canopy", "canopy",
            generated("canopy", canopy, "canopy")),
        Row("gen-canopy-nocompass", "generated", PACKS["canopy"][0], "gen-canopy, heading0 removed", "canopy",
            derived(generated("canopy", canopy, "canopy"), "nocompass", None)),
        Row("gen-forest-nocompass", "generated", PACKS["forest"][0], "simulated over the same canopy, heading0 "
            "removed", "forest", derived(generated("canopy", forest, "forest"), "nocompass", None)),
        Row("gen-town", "generated", PACKS["autzen"][0], "simulated over the Autzen ortho", "autzen",
            generated("fields", lambda c: c.shared / AUTZEN, "town"), quick=True),
        Row("gen-dusk", "generated", PACKS["naip2014"][0], f"simulated over {n18}, dusk", "naip2014",
            generated("dusk", lambda c: naip_ul(c, "2018"), "dusk")),
        Row("gen-fields-compass-35", "generated", PACKS["naip2014"][0], "gen-fields, compass -35°", "naip2014",
            derived(GEN_FIELDS, "compass-35", -35.0)),
        Row("gen-fields-nocompass", "generated", PACKS["naip2014"][0], "gen-fields, heading0 removed", "naip2014",
            derived(GEN_FIELDS, "nocompass", None)),
    ]
    return out


# --- injected retrievals --------------------------------------------------------------------------------
def injected_retrievals(ctx: Ctx, row: Row, base_out: Path, flight: Path, pack: Path) -> Path:
    """``base_out``'s retrievals with wrong candidates at the head of blocks of consecutive keyframes:
    ``cluster``: the tiles around one wrong place (>= 300 m from the truth) per block, the same place for the
    whole block; ``shift``: the tiles under the true position moved by one constant offset for the whole
    flight, a displaced copy of the true track (motion-consistent: the hardest case)."""
    from runtime.commands.eval import truth_in_pack
    from runtime.eval.metrics import interpolate_truth
    from runtime.output import read_retrievals, write_retrievals
    from runtime.pack import MapPack

    assert row.inject is not None
    mode, rate = row.inject
    out = ctx.work / ("retrievals-quick" if ctx.quick else "retrievals") / f"{row.name}.csv"
    out.parent.mkdir(parents=True, exist_ok=True)
    items = read_retrievals(base_out / "retrievals.csv")
    mp = MapPack.open(pack, verify=False)
    tiles = mp.tiles.en
    t_truth, en_truth, _ = truth_in_pack(flight, mp)
    truth = interpolate_truth(np.array([r.t_ns for r in items], np.int64), t_truth, en_truth)
    rng = np.random.default_rng(7)
    hit = affected_keyframes(len(items), rate, rng)
    offset = displacement(truth, tiles)
    written = []
    wrong_at: np.ndarray | None = None
    for k, r in enumerate(items):
        ids = np.asarray(r.tile_ids)
        if not hit[k] or not np.isfinite(truth[k]).all():
            wrong_at = None
            written.append((r.t_ns, ids, r.scores))
            continue
        if mode == "shift":
            centre = truth[k] + offset
        else:
            if wrong_at is None or k % INJECT_BLOCK == 0:
                far = np.flatnonzero(np.linalg.norm(tiles - truth[k], axis=1) >= 300.0)
                wrong_at = tiles[rng.choice(far)] if len(far) else tiles[0]
            centre = wrong_at
        wrong = np.argsort(np.linalg.norm(tiles - centre, axis=1))[:INJECT_TOP]
        keep = [i for i in ids if i not in set(wrong.tolist())]
        new = np.concatenate([wrong, np.asarray(keep, np.int64)])[: len(ids)]
        written.append((r.t_ns, new.astype(np.int64), r.scores))  # the wrong ones get the best ranks' scores
    write_retrievals(out, written)
    return out


def affected_keyframes(n: int, rate: float, rng: np.random.Generator) -> np.ndarray:
    """Blocks of INJECT_BLOCK consecutive keyframes, about ``rate`` of all, at random places."""
    hit = np.zeros(n, bool)
    blocks = np.arange(0, n, INJECT_BLOCK)
    want = int(round(rate * len(blocks)))
    for b in rng.choice(blocks, size=min(want, len(blocks)), replace=False):
        hit[b:b + INJECT_BLOCK] = True
    return hit


def displacement(truth: np.ndarray, tiles: np.ndarray, dist_m: float = 300.0) -> np.ndarray:
    """The offset (``dist_m`` long) that keeps most of the displaced track over the pack's tiles."""
    ok = np.isfinite(truth).all(axis=1)
    lo, hi = tiles.min(axis=0), tiles.max(axis=0)
    best, best_in = np.array([dist_m, 0.0]), -1.0
    for a in np.deg2rad(np.arange(0, 360, 30)):
        off = dist_m * np.array([np.cos(a), np.sin(a)])
        p = truth[ok] + off
        inside = float(np.mean(np.all((p >= lo) & (p <= hi), axis=1))) if ok.any() else 0.0
        if inside > best_in:
            best, best_in = off, inside
    return best


# --- runs and scores ------------------------------------------------------------------------------------
def run(ctx: Ctx, row: Row, flight: Path, pack: Path, extra: list[str]) -> Path:
    out = ctx.runs / row.name
    cmd = [str(REPO / ".venv" / "bin" / "foundloc"), "run", "--pack", str(pack), "--flight", str(flight),
           "--out", str(out), "--sync-vpr", "--quiet", *extra]
    if ctx.quick:
        cmd += ["--max-duration-s", "45"]
    if ctx.rerun:
        cmd.append("--overwrite")
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({p.returncode}): {p.stderr.strip()[-2000:]}")
    say(f"  {row.name}: {p.stdout.strip()} ({time.perf_counter() - t0:.0f} s)")
    return out


def score(out: Path, flight: Path, pack: Path) -> Any:
    from runtime.commands.eval import truth_in_pack
    from runtime.eval.integrity import IntegrityConf, integrity
    from runtime.eval.metrics import interpolate_truth
    from runtime.output import TRAJECTORY_CSV, read_trajectory
    from runtime.pack import MapPack

    traj = read_trajectory(out / TRAJECTORY_CSV)
    t_truth, en_truth, _ = truth_in_pack(flight, MapPack.open(pack, verify=False))
    truth = interpolate_truth(traj.t_ns, t_truth, en_truth)
    hpl = getattr(traj, "hpl_m", None)  # the optional protection-radius column: all NaN when the run wrote none
    if hpl is not None and not np.isfinite(hpl).any():
        hpl = None
    return integrity(traj.t_ns, traj.en, traj.std[:, 0], traj.std[:, 1], traj.status, truth, hpl,
                     IntegrityConf(sigma_k=SIGMA_K, floor_m=WRONG_FLOOR_M))


def measure(ctx: Ctx, row: Row) -> dict[str, Any]:
    if ctx.cached:
        out = ctx.runs / row.name
        if not (out / "run.json").is_file():
            raise RuntimeError(f"no run in {out} (run without --cached first)")
        doc = json.loads((out / "run.json").read_text())
        return result(row, out, doc, Path(doc["flight"]["path"]), Path(doc["pack"]["path"]))
    pack = pack_path(ctx, row.pack)
    flight = row.flight(ctx)
    extra: list[str] = []
    if row.base is not None:
        base_out = ctx.runs / row.base
        if not (base_out / "run.json").is_file():
            raise RuntimeError(f"{row.name} replays {row.base}'s run: run that row first")
        extra = ["--retrievals", str(injected_retrievals(ctx, row, base_out, flight, pack)),
                 "--odometry", str(base_out / "odometry.npz")]
    out = run(ctx, row, flight, pack, extra)
    return result(row, out, json.loads((out / "run.json").read_text()), flight, pack)


def result(row: Row, out: Path, doc: dict[str, Any], flight: Path, pack: Path) -> dict[str, Any]:
    m = score(out, flight, pack)
    return {"row": row.name, "group": row.group, "map": row.map_desc, "flight": row.flight_desc,
            "flight_path": str(flight), "pack": str(pack), "run": str(out), "metrics": m.to_dict(),
            "run_finished_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime((out / "run.json").stat().st_mtime)),
            "first_fix_s_reported": doc.get("first_fix_s"), "counts": doc.get("counts"),
            "version": doc.get("version"), "config": doc.get("config")}


# --- report ---------------------------------------------------------------------------------------------
def finite(o: Any) -> Any:
    """``o`` with NaN and infinities as None (JSON has no NaN)."""
    if isinstance(o, dict):
        return {k: finite(v) for k, v in o.items()}
    if isinstance(o, list):
        return [finite(v) for v in o]
    if isinstance(o, float) and not np.isfinite(o):
        return None
    return o


def say(s: str) -> None:
    print(s, file=sys.stderr, flush=True)


def pct(x: float | None) -> str:
    return "-" if x is None else "n/a" if not np.isfinite(x) else f"{100 * x:.1f}"


def num(x: float, fmt: str = ".1f") -> str:
    return f"{x:{fmt}}" if np.isfinite(x) else "n/a"


def missed(m: dict[str, Any]) -> str:
    """The targets this flight misses (the first-fix target only where a fix came: a map may not allow one)."""
    miss = []
    if m["confidently_wrong_s"] > 0:
        miss.append("wrong")
    if m["aligned_rows"] and m["sigma_consistency"] < TARGET_CONSISTENCY:
        miss.append("σ")
    ff = m["time_to_first_fix_s"]
    if not np.isfinite(ff) or ff >= TARGET_FIX_S:
        miss.append("fix")
    return ", ".join(miss) or "ok"


def table(results: list[dict[str, Any]], quick: bool) -> str:
    head = ("| group | row | map (pack) | flight | first fix s | aligned % (from fix) | confidently wrong s | "
            "max err aligned m | mean err aligned m | σ-consistency % | in HPL % | misses |")
    lines = [head, "|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    for r in results:
        if "error" in r:
            lines.append(f"| {r['group']} | {r['row']} | {r['map']} | {r['flight']} | failed: {r['error'][:120]} "
                         "| | | | | | | |")
            continue
        m = r["metrics"]
        lines.append(
            f"| {r['group']} | {r['row']} | {r['map']} | {r['flight']} | {num(m['time_to_first_fix_s'])} | "
            f"{pct(m['fraction_aligned'])} ({pct(m['fraction_aligned_after_fix'])}) | "
            f"{m['confidently_wrong_s']:.1f} | {num(m['max_error_aligned_m'])} | {num(m['mean_error_aligned_m'])} | "
            f"{pct(m['sigma_consistency'])} | {pct(m['hpl_consistency'])} | {missed(m)} |")
    return "\n".join(lines)


def title(quick: bool) -> str:
    length = "the first 45 s of each flight (`--max-duration-s 45`), generated flights 45 s at 320x256" if quick \
        else "whole flights, generated ones 60 s at 640x512"
    return (f"False fixes of `foundloc run` (kidnapped start, default `full` method and configuration as "
            f"shipped, VPR inline with `--sync-vpr`; {length}). What the defaults were chosen on: "
            "the integrity test's gates and monitor are chi-square quantiles of the measured covariances and its "
            "evidence counts follow the tile geometry, checked (not fitted) on ind-autzen in its three compass "
            "variants, the generated rows and the injected replays; the VIO's take-off check is derived from "
            "noise measured on each flight, checked on both independent flights; VPR on NAIP views across ten "
            "years. Independent: rendered by another program "
            "(../shared/data/independent_flights); generated: `mapbuild simulate` (bench/table2.py's hard-set "
            "sensors); injected: a real run's retrievals with wrong candidates put first on blocks of "
            f"{INJECT_BLOCK} consecutive keyframes, replayed on that run's VIO poses (a `--retrievals` replay has no "
            "sub-tile registration: it scores the tile-level filter, alignment and EKF, and its `-replay` row, "
            "the unchanged retrievals, is the control). Confidently wrong: "
            f"aligned with error > max({SIGMA_K:g}σ, {WRONG_FLOOR_M:g} m), σ = sqrt(std_e² + std_n²), in seconds of "
            f"flight. Targets: 0 s confidently wrong on every flight, σ-consistency >= {100 * TARGET_CONSISTENCY:g} "
            f"%, first fix < {TARGET_FIX_S:g} s where the map allows (misses: wrong / σ / fix).")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer rows, 45 s of each flight")
    ap.add_argument("--flights", default=None, help="comma-separated rows (see --list)")
    ap.add_argument("--list", action="store_true", help="print the rows and exit")
    ap.add_argument("--work", type=Path, default=REPO / "build" / "bench-integrity")
    ap.add_argument("--shared", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--pack", action="append", default=[], metavar="KEY=PACK",
                    help=f"use an existing pack for KEY (one of {', '.join(PACKS)})")
    ap.add_argument("--cached", action="store_true", help="score the runs already in WORK; run nothing")
    ap.add_argument("--rerun", action="store_true",
                    help="redo every run (packs and flights stay cached): one table on one state of the code")
    ap.add_argument("--json", type=Path, default=None, help="default: WORK/integrity[-quick].json")
    a = ap.parse_args(argv)
    every = rows()
    if a.list:
        for r in every:
            print(f"{r.name:28s} {r.group:12s} {'quick ' if r.quick else '      '}{r.map_desc} <- {r.flight_desc}")
        return 0
    given = dict(p.split("=", 1) for p in a.pack)
    unknown = set(given) - set(PACKS)
    if unknown:
        ap.error(f"--pack: unknown key(s) {sorted(unknown)}; one of {list(PACKS)}")
    with_names = set(a.flights.split(",")) if a.flights else None
    if with_names and with_names - {r.name for r in every}:
        ap.error(f"--flights: unknown row(s) {sorted(with_names - {r.name for r in every})} (see --list)")
    chosen = [r for r in every if (r.name in with_names if with_names else (r.quick or not a.quick))]
    os.nice(10)  # a background benchmark: the machine is shared
    ctx = Ctx(a.work.absolute(), a.shared.absolute(), a.quick, {k: Path(v).absolute() for k, v in given.items()},
              a.cached, a.rerun)
    ctx.runs.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results = []
    for r in chosen:
        say(f"{r.name} ...")
        try:
            results.append(measure(ctx, r))
        except Exception as exc:  # one failed row must not lose the others' numbers
            say(f"  {r.name} FAILED: {type(exc).__name__}: {exc}")
            results.append({"row": r.name, "group": r.group, "map": r.map_desc, "flight": r.flight_desc,
                            "error": f"{type(exc).__name__}: {exc}"})
    print(title(a.quick))
    print()
    print(table(results, a.quick))
    js = a.json or ctx.work / ("integrity-quick.json" if a.quick else "integrity.json")
    js.write_text(json.dumps(finite({"title": title(a.quick), "rows": results}), indent=2, default=str) + "\n")
    print(f"\n({time.perf_counter() - t0:.0f} s; per flight with its resolved run configuration in {js})")
    return 1 if any("error" in r for r in results) else 0


if __name__ == "__main__":
    raise SystemExit(main())
