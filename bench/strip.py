"""Cross-year localization with strip matching: a map of one NAIP year, a flight over another, at 1 m/px.

Per pair (map year, flight) the kidnapped run of the product as shipped (``full``, with and without the
compass) beside the paper's baselines (VIO+IP from the true start, VPR only, no filter; those three replay the
``full`` run's VIO poses with ``--odometry``): time to first fix, error while aligned, seconds confidently
wrong. A *survey* run per pair records every strip match as a full-yaw search with the fix withheld
(``pipeline.fusion.strip.separation_m`` out of reach): the data the acceptance ratio and the confirmation
distance are chosen on, with a null (the same flight over a mirrored copy of the map: the same fields and
statistics, no true place). From the survey the confirmation rule (:class:`runtime.localize.strip.StripEvidence`)
is replayed offline for several separations: when it would have confirmed, and whether that was right.

    python bench/strip.py [--quick] [--pairs NAME,...] [--work DIR] [--shared DIR] [--rerun | --cached]
    python bench/strip.py --list

Flights: the independent ``naip2012_dusk`` (another renderer, 2012 at dusk) and flights of bench/table2.py's
hard set (consumer IMU, distorted 20 Hz camera, wind) simulated over other years. Packs, flights and runs
are cached under ``--work`` (default ``build/bench-integrity``, shared with bench/integrity.py).
Targets: first fix < 60 s on every pair, error after the fix <= 5 m, never confidently wrong;
without a compass the same within 90 s.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

import integrity as ib  # noqa: E402  (the shared maps, packs, flights and scoring)

TARGET_FIX_S, TARGET_FIX_NOCOMPASS_S, TARGET_ERR_M = 60.0, 90.0, 5.0
RIGHT_M = 15.0  # a strip match within this of the truth is right (the false-fix floor of bench/integrity.py)
SEPARATIONS_M = (80.0, 120.0, 150.0, 200.0)
RATIOS = (1.15, 1.3, 1.5, 1.6)  # 1.5: the exact search's min_ratio; 1.6: the coarse-to-fine search's
# surveys: (name, mosaic length, coarse to fine); the first is the default's. The coarse-to-fine survey searches
# these small maps as maps over pipeline.strip.max_map_mpx are searched: the same strips, the other search
SURVEYS = (("200", 200.0, False), ("150", 150.0, False), ("200-c2f", 200.0, True))


def survey_conf(window_m: float, coarse_to_fine: bool = False) -> dict[str, Any]:
    """Every match a full-yaw search, no fix taken: the fix's distance out of reach."""
    strip: dict[str, Any] = {"aligned_range_deg": 180.0, "window_m": window_m, "min_track_m": min(150.0, window_m)}
    if coarse_to_fine:
        strip["max_map_mpx"] = 1e-3
    return {"pipeline": {"strip": strip, "fusion": {"strip": {"separation_m": 1e6}}}}
BASELINES = ("vio-ip", "vpr-only", "nf")


@dataclass(frozen=True)
class Pair:
    name: str
    pack: str  # key of bench/integrity.py's PACKS
    flight: Callable[[ib.Ctx], Path]
    flight_desc: str
    kind: str  # mild | hard (the season or light differs)
    null: bool = True  # also survey over the mirrored map
    quick: bool = False


def pairs() -> list[Pair]:
    f09 = ib.generated("fields", ib.naip_year("2009"), "fields-2009")
    return [
        Pair("ind2012-map2014", "naip2014", ib.NAIP_FLIGHT, "naip2012_dusk (independent, Jul 2012, dusk)", "mild",
             quick=True),
        Pair("ind2012-map2010", "naip2010", ib.NAIP_FLIGHT, "naip2012_dusk", "mild"),
        Pair("ind2012-map2016", "naip2016", ib.NAIP_FLIGHT, "naip2012_dusk", "hard"),
        Pair("ind2012-map2020", "naip2020", ib.NAIP_FLIGHT, "naip2012_dusk", "hard"),
        Pair("gen2018-map2014", "naip2014", ib.GEN_FIELDS, "simulated over NAIP 2018 (Jul)", "mild", quick=True),
        Pair("gen2018-map2015", "naip2015", ib.GEN_FIELDS, "simulated over NAIP 2018 (Jul)", "hard"),
        Pair("gen2009-map2016", "naip2016", f09, "simulated over NAIP 2009 (Aug)", "hard"),
    ]


def mirrored_pack(ctx: ib.Ctx, key: str) -> Path:
    """A pack of ``key``'s map flipped east-west: the null hypothesis of a strip match."""
    import rasterio

    out = ctx.work / "packs" / f"{key}-mirror.fpack"
    if (out / "manifest.json").is_file():
        return out
    src = ib.PACKS[key][1](ctx)
    tif = ctx.work / "maps" / f"{src.stem}_mirror.tif"
    if not tif.exists():
        with rasterio.open(src) as s:
            data, profile = s.read(), s.profile
        with rasterio.open(tif, "w", **profile) as d:
            d.write(data[:, :, ::-1])
    ib.say(f"building pack {out.name} ...")
    with open(ctx.work / f"build-{key}-mirror.log", "w") as log:
        subprocess.run([str(REPO / ".venv" / "bin" / "mapbuild"), "build", str(tif), "--out", str(out)],
                       stdout=log, stderr=subprocess.STDOUT, check=True)
    return out


def run(ctx: ib.Ctx, name: str, flight: Path, pack: Path, extra: list[str]) -> Path:
    out = ctx.runs / "strip" / name
    if (out / "run.json").is_file() and not ctx.rerun:
        return out
    cmd = [str(REPO / ".venv" / "bin" / "foundloc"), "run", "--pack", str(pack), "--flight", str(flight),
           "--out", str(out), "--sync-vpr", "--quiet", "--overwrite", *extra]
    if ctx.quick:
        cmd += ["--max-duration-s", "60"]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({p.returncode}): {p.stderr.strip()[-2000:]}")
    ib.say(f"  {name}: {p.stdout.strip()} ({time.perf_counter() - t0:.0f} s)")
    return out


def strip_matches(out: Path, flight: Path, pack: Path, truth: bool = True) -> list[dict[str, Any]]:
    """The run's strip matches (``strips.csv``) with their error against the truth (``truth`` False: a map
    the flight is not in, every match is wrong: error infinite)."""
    from runtime.commands.eval import truth_in_pack
    from runtime.eval.metrics import interpolate_truth
    from runtime.pack import MapPack

    path = out / "strips.csv"
    if not path.is_file():
        return []
    rows = np.atleast_1d(np.genfromtxt(path, delimiter=",", names=True, dtype=None, encoding="utf-8"))
    t_truth, en_truth, _ = truth_in_pack(flight, MapPack.open(pack, verify=False))
    t = np.array([int(x) for x in rows["timestamp_ns"]], np.int64)
    en_true = interpolate_truth(t, t_truth, en_truth) if truth else np.full((len(t), 2), np.inf)
    t0 = int(t_truth[0])
    res = []
    for k, r in enumerate(rows):
        err = float(np.hypot(r["easting"] - en_true[k, 0], r["northing"] - en_true[k, 1]))
        res.append({"t_s": (t[k] - t0) / 1e9, "t_ns": int(t[k]), "en": [float(r["easting"]), float(r["northing"])],
                    "std_m": float(r["std_e"]), "yaw_deg": float(r["yaw_map_odom_deg"]),
                    "ratio": float(r["peak"] / max(r["runner_up"], 1e-9)), "accepted": bool(r["accepted"]),
                    "err_m": err, "cpu_ms": float(r["cpu_ms"]), "full_search": bool(r["full_search"]),
                    "p_odom": [float(r["odom_x"]), float(r["odom_y"])], "travel_m": float(r["travel_m"]),
                    "scale": float(r["scale"]) if "scale" in (rows.dtype.names or ()) else float("nan")})
    return res


def window_drift(out: Path, flight: Path, pack: Path, window_m: float) -> dict[str, float]:
    """The VIO's error budget over a strip window: per window of ``window_m`` of track (one every 20 m), the
    rigid 2-D fit (yaw, translation) of the odometry to the truth and the largest residual in it; returned as
    the median and maximum over the windows, in metres."""
    from runtime.commands.eval import truth_in_pack
    from runtime.eval.metrics import interpolate_truth
    from runtime.localize.alignment import procrustes_yaw
    from runtime.pack import MapPack

    d = np.load(out / "odometry.npz")
    ok = np.array([s == "tracking" for s in d["status"]])
    t, p = d["t_ns"][ok], d["T_odom_body"][ok, :2, 3]
    t_truth, en_truth, _ = truth_in_pack(flight, MapPack.open(pack, verify=False))
    q = interpolate_truth(t, t_truth, en_truth)
    good = np.isfinite(q).all(axis=1)
    t, p, q = t[good], p[good], q[good]
    if len(p) < 2:
        return {"median_m": float("nan"), "max_m": float("nan"), "windows": 0}
    track = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])
    worst = []
    for end in np.arange(window_m, track[-1], 20.0):
        sel = (track >= end - window_m) & (track <= end)
        if sel.sum() < 10:
            continue
        yaw, tr = procrustes_yaw(p[sel], q[sel])
        c, s_ = np.cos(yaw), np.sin(yaw)
        res = q[sel] - (p[sel] @ np.array([[c, -s_], [s_, c]]).T + tr)
        worst.append(float(np.linalg.norm(res, axis=1).max()))
    if not worst:
        return {"median_m": float("nan"), "max_m": float("nan"), "windows": 0}
    return {"median_m": float(np.median(worst)), "max_m": float(np.max(worst)), "windows": len(worst)}


def confirm_offline(matches: list[dict[str, Any]], separation_m: float, ratio: float) -> tuple[float, float]:
    """(time, error) of the first confirmation :class:`StripEvidence` gives on these matches with this
    separation and acceptance ratio; (NaN, NaN) when none."""
    from runtime.localize.strip import StripEvidence, StripFixConf

    ev = StripEvidence(StripFixConf(separation_m=separation_m))
    for m in matches:
        if m["ratio"] < ratio:
            continue
        s = m["std_m"] ** 2 * np.eye(2)
        al = ev.add(m["t_ns"], np.array(m["p_odom"]), np.deg2rad(m["yaw_deg"]), np.array(m["en"]), s,
                    m["travel_m"])
        if al is not None:
            return m["t_s"], m["err_m"]
    return float("nan"), float("nan")


def measure(ctx: ib.Ctx, p: Pair) -> dict[str, Any]:
    pack = ib.pack_path(ctx, p.pack)
    flight = p.flight(ctx)
    nocompass = ib.derived(p.flight, "nocompass", None)(ctx)
    res: dict[str, Any] = {"pair": p.name, "map": ib.PACKS[p.pack][0], "flight": p.flight_desc, "kind": p.kind,
                           "methods": {}}
    full = run(ctx, f"{p.name}-full", flight, pack, [])
    odo = ["--odometry", str(full / "odometry.npz")]
    outs = {"full": (full, flight), "full-nocompass": (run(ctx, f"{p.name}-nocompass", nocompass, pack, []),
                                                      nocompass)}
    for b in BASELINES:
        outs[b] = (run(ctx, f"{p.name}-{b}", flight, pack, [*odo, "--baseline", b]), flight)
    for m, (out, fl) in outs.items():
        doc = json.loads((out / "run.json").read_text())
        res["methods"][m] = {"metrics": ib.score(out, fl, pack).to_dict(), "counts": doc.get("counts", {}),
                             "strips": strip_matches(out, fl, pack), "run": str(out)}
    from runtime.localize.strip import StripConf

    res["window_drift"] = window_drift(full, flight, pack, StripConf().window_m)
    res["surveys"], res["nulls"] = {}, {}
    for key, w, c2f in SURVEYS:
        tag = "" if key == SURVEYS[0][0] else ("-c2f" if c2f else f"-w{w:.0f}")
        conf = ctx.work / f"strip-survey{tag}.json"
        conf.write_text(json.dumps(survey_conf(w, c2f)))
        sv = run(ctx, f"{p.name}-survey{tag}", nocompass, pack, [*odo, "--conf", str(conf)])
        res["surveys"][key] = strip_matches(sv, nocompass, pack)
        if p.null:
            nl = run(ctx, f"{p.name}-null{tag}", nocompass, mirrored_pack(ctx, p.pack), [*odo, "--conf", str(conf)])
            res["nulls"][key] = strip_matches(nl, nocompass, pack, truth=False)
    return res


# --- report ---------------------------------------------------------------------------------------------
def fmt(x: Any, f: str = ".1f") -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{x:{f}}"


def main_table(results: list[dict[str, Any]]) -> str:
    head = ["| pair | map | flight | kind | method | first fix s | mean / max err aligned m | aligned % (from fix) "
            "| confidently wrong s | strip matches (accepted, wrong accepted) | CPU ms per full search p50 | "
            "scale check of accepted matches |",
            "|---|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        if "error" in r:
            head.append(f"| {r['pair']} | | | | failed: {r['error'][:150]} | | | | | | | |")
            continue
        for meth, d in r["methods"].items():
            m, st = d["metrics"], d["strips"]
            acc = [s for s in st if s["accepted"]]
            wrong = [s for s in acc if s["err_m"] > RIGHT_M]
            cpu = [s["cpu_ms"] for s in st if s["full_search"]]
            head.append(
                f"| {r['pair']} | {r['map']} | {r['flight']} | {r['kind']} | {meth} | "
                f"{fmt(m['time_to_first_fix_s'])} | {fmt(m['mean_error_aligned_m'], '.2f')} / "
                f"{fmt(m['max_error_aligned_m'], '.2f')} | {ib.pct(m['fraction_aligned'])} "
                f"({ib.pct(m['fraction_aligned_after_fix'])}) | {m['confidently_wrong_s']:.1f} | "
                f"{len(st)} ({len(acc)}, {len(wrong)}) | {fmt(float(np.median(cpu)) if cpu else None, '.0f')} | "
                f"{scales(acc)} |")
    return "\n".join(head)


def scales(matches: list[dict[str, Any]]) -> str:
    sc = [m["scale"] for m in matches if np.isfinite(m.get("scale", float("nan")))]
    return "-" if not sc else f"{min(sc):.3f}" if min(sc) == max(sc) else f"{min(sc):.3f}-{max(sc):.3f}"


def survey_table(results: list[dict[str, Any]]) -> str:
    lines = ["| pair | window m | matches | right (<= 15 m) | ratio of right: min / median | ratio of wrong: max | "
             "null (mirrored map) ratio max | err of right m: median / max | VIO drift over a window m: "
             "median / max | CPU ms per match: p50 / max |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        if "error" in r:
            continue
        for w, sv in r["surveys"].items():
            lines.append(survey_row(r, w, sv))
    return "\n".join(lines)


def survey_row(r: dict[str, Any], w: str, sv: list[dict[str, Any]]) -> str:
    right = [s for s in sv if s["err_m"] <= RIGHT_M]
    wrong = [s for s in sv if not s["err_m"] <= RIGHT_M]
    null = [s["ratio"] for s in r["nulls"][w]] if w in r["nulls"] else None
    return (f"| {r['pair']} | {w} | {len(sv)} | {len(right)} | "
            f"{fmt(min((s['ratio'] for s in right), default=None), '.2f')} / "
            f"{fmt(float(np.median([s['ratio'] for s in right])) if right else None, '.2f')} | "
            f"{fmt(max((s['ratio'] for s in wrong), default=None), '.2f')} | "
            f"{fmt(max(null, default=None), '.2f') if null is not None else '-'} | "
            f"{fmt(float(np.median([s['err_m'] for s in right])) if right else None, '.1f')} / "
            f"{fmt(max((s['err_m'] for s in right), default=None), '.1f')} | "
            f"{fmt(r['window_drift']['median_m'], '.1f')} / {fmt(r['window_drift']['max_m'], '.1f')} | "
            f"{fmt(float(np.median([s['cpu_ms'] for s in sv])) if sv else None, '.0f')} / "
            f"{fmt(max((s['cpu_ms'] for s in sv), default=None), '.0f')} |")


def rule_table(results: list[dict[str, Any]]) -> str:
    """The confirmation rule replayed on every pair's survey: first confirmation time (s) and its error (m)."""
    ok = [r for r in results if "error" not in r]
    head = ("| window m | ratio | separation m | " + " | ".join(r["pair"] for r in ok)
            + " | wrong confirmations | confirmations on the mirrored maps |")
    lines = [head, "|---:|---:|---:|" + "---:|" * (len(ok) + 2)]
    for w, _, _ in SURVEYS:
        for q in RATIOS:
            for sep in SEPARATIONS_M:
                cells, wrong, null = [], 0, 0
                for r in ok:
                    t, e = confirm_offline(r["surveys"].get(w, []), sep, q)
                    wrong += int(np.isfinite(t) and not e <= RIGHT_M)
                    cells.append("never" if not np.isfinite(t) else f"{t:.1f} s ({e:.1f} m)")
                    null += int(np.isfinite(confirm_offline(r["nulls"].get(w, []), sep, q)[0]))
                nulls = sum(1 for r in ok if w in r["nulls"])
                lines.append(f"| {w} | {q:.2f} | {sep:.0f} | " + " | ".join(cells)
                             + f" | {wrong} | {null} of {nulls} |")
    return "\n".join(lines)


def title() -> str:
    return ("Cross-year localization: kidnapped `foundloc run`, default configuration (`full`; strip matching "
            "on), VPR inline (`--sync-vpr`); the paper's baselines replay the full run's VIO poses. Maps: NAIP "
            "at 1 m/px (5 m/px surveys scaled about the upper-left corner), one year; flights over another year. "
            "What the strip defaults were chosen on: the survey and rule tables below (real NAIP imagery of "
            "several year pairs, the independent naip2012_dusk flight and flights simulated over other years), "
            f"not on generated maps. Targets: first fix < {TARGET_FIX_S:g} s (< {TARGET_FIX_NOCOMPASS_S:g} s "
            f"without a compass), mean error after the fix <= {TARGET_ERR_M:g} m, 0 s confidently wrong.")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="two pairs, the first 60 s of each flight")
    ap.add_argument("--pairs", default=None, help="comma-separated pairs (see --list)")
    ap.add_argument("--list", action="store_true")
    ap.add_argument("--work", type=Path, default=REPO / "build" / "bench-integrity")
    ap.add_argument("--shared", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--rerun", action="store_true", help="redo every run (packs and flights stay cached)")
    ap.add_argument("--json", type=Path, default=None, help="default: WORK/strip[-quick].json")
    a = ap.parse_args(argv)
    every = pairs()
    if a.list:
        for p in every:
            q = "quick " if p.quick else "      "
            print(f"{p.name:20s} {p.kind:5s} {q}{ib.PACKS[p.pack][0]} <- {p.flight_desc}")
        return 0
    names = set(a.pairs.split(",")) if a.pairs else None
    if names and names - {p.name for p in every}:
        ap.error(f"--pairs: unknown pair(s) {sorted(names - {p.name for p in every})} (see --list)")
    chosen = [p for p in every if (p.name in names if names else (p.quick or not a.quick))]
    os.nice(10)
    ctx = ib.Ctx(a.work.absolute(), a.shared.absolute(), a.quick, rerun=a.rerun)
    (ctx.runs / "strip").mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    js = a.json or ctx.work / ("strip-quick.json" if a.quick else "strip.json")
    results: list[dict[str, Any]] = []
    for p in chosen:
        ib.say(f"{p.name} ...")
        try:
            results.append(measure(ctx, p))
        except Exception as exc:  # one failed pair must not lose the others' numbers
            ib.say(f"  {p.name} FAILED: {type(exc).__name__}: {exc}")
            results.append({"pair": p.name, "error": f"{type(exc).__name__}: {exc}"})
        js.write_text(json.dumps(ib.finite({"title": title(), "pairs": results}), indent=2, default=str) + "\n")
    print(title() + "\n")
    print(main_table(results) + "\n")
    print("Survey: every strip match of the flight as a full-yaw search, no fix taken (no compass). Ratio: the peak "
          "over the best distinct hypothesis; accepted at `pipeline.strip.min_ratio`. Window `200-c2f`: the same "
          "strips searched coarse to fine (as maps over `pipeline.strip.max_map_mpx` are; the ratio then among the "
          "refined hypotheses).\n")
    print(survey_table(results) + "\n")
    print("The confirmation rule (`pipeline.fusion.strip`) replayed on the surveys: first confirmation, s of flight "
          "(its error).\n")
    print(rule_table(results))
    print(f"\n({time.perf_counter() - t0:.0f} s; per pair in {js})")
    return 1 if any("error" in r for r in results) else 0


if __name__ == "__main__":
    raise SystemExit(main())
