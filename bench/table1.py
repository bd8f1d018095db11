"""The paper's Table I on the hard simulated flights: R@1, R@5 (and R@10) and Top-3@5 of the VPR alone, per preset.

Queries are camera frames of the ``bench/table2.py --set hard`` flights, every ``--every-s`` seconds. Each
is queried as a user would with ``foundloc query``: the frame, the compass heading (``heading0``), the
rangefinder altitude (``range0``) and the camera's ``sensor.yaml``. The truth is the camera-rate GNSS
(``gnss_cam0``). The packs are the ones ``bench/table2.py`` built for that set, from maps with 15 % holes
(run it first, with ``--preset``/``--weights`` for a DINO preset). A query is right within ``--radius-m``
(30 m: a 40 m grid's farthest point is 28 m from a tile centre). Top-3@5 counts a query when 3 of its
top 5 are among the 5 tiles nearest the truth (FoundLoc, Table I). Each preset is scored with the
product's verified ranking and with VLAD alone (``runtime.vpr.verify``).

    python bench/table1.py [--work build/table2-quick] [--presets rootsift,anyloc-dinov2-vits14 --weights FILE]
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))


def write_queries(flight: Path, every_s: float, out_csv: Path) -> int:
    """A ``mapbuild eval-vpr`` queries CSV of ``flight``'s frames every ``every_s`` seconds."""
    from runtime.flight import Flight

    fl = Flight.open(flight)
    if fl.gnss_cam is None or fl.heading is None or fl.range is None:
        raise SystemExit(f"{flight}: needs gnss_cam0, heading0 and range0")

    def nearest(t: np.ndarray, t0: int) -> int:
        return int(np.clip(np.searchsorted(t, t0), 0, len(t) - 1))

    t = fl.frame_t_ns
    picks = np.unique(np.searchsorted(t, np.arange(t[0], t[-1], every_s * 1e9).astype(np.int64)))
    with out_csv.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["image", "lat", "lon", "heading", "agl"])
        for i in picks[picks < len(t)]:
            g = nearest(fl.gnss_cam.t_ns, int(t[i]))
            w.writerow([str(fl.frame_files[i]), fl.gnss_cam.latitude[g], fl.gnss_cam.longitude[g],
                        float(fl.heading.values[nearest(fl.heading.t_ns, int(t[i]))]),
                        float(fl.range.values[nearest(fl.range.t_ns, int(t[i]))])])
    return int(len(picks))


def main(argv: list[str] | None = None) -> int:
    import table2

    from mapbuild.evaluation import evaluate
    from runtime.vpr.conf import DEFAULT_PRESET
    from runtime.vpr.verify import Verification, VerifyConf

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=REPO / "build" / "table2-quick", help="bench/table2.py's --work")
    ap.add_argument("--shared", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--presets", default=DEFAULT_PRESET, help="comma-separated presets whose packs table2 built")
    ap.add_argument("--every-s", type=float, default=None, help="seconds between queries [2, --quick 4]")
    ap.add_argument("--quick", action="store_true", help="a query every 4 s")
    ap.add_argument("--radius-m", type=float, default=30.0)
    a = ap.parse_args(argv)
    a.every_s = a.every_s or (4.0 if a.quick else 2.0)
    maps = table2.ensure_hard_maps(a.work, a.shared)
    rows: list[dict[str, Any]] = []
    for column in table2.HARD_COLUMNS:
        flight = a.work / "flights" / f"hard-{column}-s0"
        if not (flight / "mav0").is_dir():
            print(f"  {column}: no flight in {a.work}/flights (run bench/table2.py --set hard first)")
            continue
        with tempfile.TemporaryDirectory() as tmp:
            queries = Path(tmp) / "queries.csv"
            n = write_queries(flight, a.every_s, queries)
            for preset in a.presets.split(","):
                tag = "" if preset == DEFAULT_PRESET else f"-{preset}"
                mapped = maps[column][1]
                pack = a.work / f"{mapped.stem}{tag}.fpack"
                if not pack.is_dir():
                    print(f"  {column}/{preset}: no pack {pack} (bench/table2.py --preset {preset})", file=sys.stderr)
                    continue
                for method in (Verification.ORIENTATION, Verification.NONE):
                    res = evaluate(pack, queries, camera=flight / "mav0" / "cam0" / "sensor.yaml",
                                   threshold_m=a.radius_m, k=10, verify=VerifyConf(method=method))
                    rows.append({"column": column, "preset": preset, "ranking": method.value, "n": n,
                                 "R@1": res["R@1"], "R@5": res["R@5"], "R@10": res["R@10"], "Top-3@5": res["Top-3@5"],
                                 "ms": 1e3 * res["latency_s"]["mean"]})
                    r = rows[-1]
                    print(f"  {column} {preset} {method.value}: R@1 {r['R@1']:.2f} R@5 {r['R@5']:.2f} "
                          f"Top-3@5 {r['Top-3@5']:.2f}", file=sys.stderr, flush=True)
    print(f"\nTable I on the hard set (frames every {a.every_s:g} s, compass heading, rangefinder altitude, "
          f"within {a.radius_m:g} m; packs from maps with 15 % holes)\n")
    print("| flight | preset | ranking | queries | R@1 | R@5 | R@10 | Top-3@5 | ms/query |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['column']} | `{r['preset']}` | {r['ranking']} | {r['n']} | {r['R@1']:.2f} | {r['R@5']:.2f} "
              f"| {r['R@10']:.2f} | {r['Top-3@5']:.2f} | {r['ms']:.0f} |")
    print("\nChosen on: nothing is tuned here; the presets and the verification were chosen on real imagery "
          "(bench/vpr_real.py). Times: one process on a shared 2-core CPU.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
