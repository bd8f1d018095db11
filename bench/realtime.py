"""Real-time factor of ``foundloc run`` at the product's camera rate: 24 Hz, 640x512, on 2 cores.

One simulated flight (Pattern Eight at 60 m, 10 m/s, autumn appearance so the VPR works for its fixes)
over a generated orthophoto; the full pipeline runs on it as ``foundloc run`` does: VIO on the frame path
(main thread), VPR + sub-tile registration on the worker thread (every keyframe queried: the replay waits
for the worker instead of dropping keyframes), frames decoded ahead by the prefetch thread. The process is
pinned to ``--cores`` CPUs (2, the payload's budget) when the machine has more.

Printed: the real-time factor (flight time / wall time; target >= 1), the frame path's CPU time per frame
(target <= one frame period), the per-stage p50 / p99 of ``run.json`` (read, VIO, fusion+write, frame
latency, VPR query, VPR latency), the ATE against the truth and the time to first fix, and the load
average before and after (a loaded machine understates the factor: re-run it idle).

    python bench/realtime.py                # ~3-5 min on 2 idle cores the first time (map, pack, flight
                                            # are cached under --work), ~1 min afterwards
    python bench/realtime.py --realtime     # also paced at sensor rate: late frames, dropped keyframes
    python bench/realtime.py --profile      # cProfile of the frame path (main thread) into WORK/run.prof
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")  # the VPR worker's numpy / torch: one core, like the payload

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

STAGES = ["read", "vio", "fusion+write", "frame_latency", "vpr_query", "vpr_latency"]


def prepare(work: Path, duration_s: float, seed: int) -> tuple[Path, Path]:
    """Map, pack and flight under ``work`` (each made once; the simulator and the pack build are cached)."""
    from mapbuild.build import run as build
    from mapbuild.simulate import Pattern, Season
    from mapbuild.simulate import run as simulate
    from mapbuild.synthmap import SynthMapConf
    from mapbuild.synthmap import run as synth

    work.mkdir(parents=True, exist_ok=True)
    ortho = work / "synthmap_1000m.tif"
    if not ortho.exists():
        print("generating a 1000 m synthetic orthophoto ...", flush=True)
        synth(SynthMapConf(size_m=1000.0, seed=7), ortho)
    pack = work / "map.fpack"
    if not pack.exists():
        print("building the map pack ...", flush=True)
    pack = build([ortho], pack, tile_preset="quick", quiet=True)
    name = f"eight-24hz-jpg-{int(duration_s)}s-s{seed}"
    flight = work / "flights" / name
    if not (flight / "mav0").is_dir():
        print(f"simulating {name} (24 Hz 640x512) ...", flush=True)
    conf: dict[str, Any] = {
        "trajectory": {"pattern": Pattern.EIGHT, "altitude_m": 60.0, "speed_mps": 10.0, "duration_s": duration_s},
        # JPEG frames: decoding is replay overhead (a camera driver hands over raw frames), and a 640x512 PNG
        # costs 17 ms of CPU to decode against ~4 ms for a JPEG, which would bill the prefetch thread more
        # than the VIO itself
        "camera": {"rate_hz": 24.0, "width": 640, "height": 512, "image_format": "jpg"},
        "appearance": {"season": Season.AUTUMN},
        "seed": seed}
    simulate(conf, ortho, flight)
    return pack, flight


def pin(cores: int) -> str:
    """Restrict this process (and the threads it starts) to ``cores`` CPUs when it may use more."""
    try:
        allowed = sorted(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return f"{os.cpu_count()} (not pinned)"
    if len(allowed) > cores:
        os.sched_setaffinity(0, allowed[:cores])
        return f"{cores} (pinned to CPUs {allowed[:cores]} of {len(allowed)})"
    return f"{len(allowed)}"


def measure(pack: Path, flight: Path, out: Path, realtime: bool, profile: bool,
            vio_preset: str = "default") -> dict[str, Any]:
    from runtime.commands.eval import evaluate_run
    from runtime.commands.run import build_conf
    from runtime.localize.fusion import Baseline
    from runtime.localize.pipeline import RunInputs
    from runtime.localize.pipeline import run as run_pipeline

    conf = build_conf(Baseline.FULL, realtime=realtime, vio_preset=vio_preset)
    prof = None
    if profile:
        import cProfile

        prof = cProfile.Profile()
    load0 = os.getloadavg()
    cpu0, main0, wall0 = time.process_time(), time.thread_time(), time.perf_counter()
    if prof is not None:
        prof.enable()
    doc = run_pipeline(conf, RunInputs(pack, flight, out))
    if prof is not None:
        prof.disable()
        prof.dump_stats(str(out.parent / f"{out.name}.prof"))
    wall = time.perf_counter() - wall0
    cpu, main = time.process_time() - cpu0, time.thread_time() - main0
    load1 = os.getloadavg()
    ev = evaluate_run(out, flight, pack, plots=False).evaluation
    n = int(doc["counts"]["frames"])
    return {"doc": doc, "wall_s": wall, "cpu_s": cpu, "main_cpu_s": main, "frames": n, "load": (load0, load1),
            "ate_mean_m": float(ev.ate.mean), "ttff_s": float(ev.time_to_first_fix_s)}


def table(r: dict[str, Any], label: str) -> str:
    doc = r["doc"]
    period_ms = 1e3 / 24.0
    rtf = float(doc["real_time_factor"])
    fp_ms = 1e3 * r["main_cpu_s"] / max(r["frames"], 1)
    c = doc["counts"]
    lines = [f"### {label}", "", "| Figure | Value | Target | Ratio (value/target) |", "|---|---|---|---|",
             f"| real-time factor (flight {doc['flight_duration_s']:.1f} s / wall {r['wall_s']:.1f} s) | "
             f"{rtf:.2f} | >= 1.00 | {rtf:.2f} |",
             f"| frame path CPU per frame (main thread: VIO + fusion + output) | {fp_ms:.1f} ms | "
             f"<= {period_ms:.1f} ms | {fp_ms / period_ms:.2f} |",
             f"| process CPU / wall (cores busy on average) | {r['cpu_s'] / r['wall_s']:.2f} | <= 2 | "
             f"{r['cpu_s'] / r['wall_s'] / 2:.2f} |",
             f"| time to first fix | {r['ttff_s']:.1f} s | < 60 s | {r['ttff_s'] / 60:.2f} |",
             f"| ATE mean from the first fix | {r['ate_mean_m']:.2f} m | <= 15 m | {r['ate_mean_m'] / 15:.2f} |",
             "", "| Stage | n | p50 ms | p99 ms | max ms |", "|---|---|---|---|---|"]
    for s in STAGES:
        t = doc["timings"].get(s)
        if t:
            p99 = f"{t['p99_ms']:.1f}" if "p99_ms" in t else "n/a"
            lines.append(f"| {s} | {t['n']} | {t['p50_ms']:.1f} | {p99} | {t['max_ms']:.1f} |")
    lines += ["", f"keyframes submitted {c['keyframes_submitted']}, dropped {c['keyframes_dropped']}, "
              f"late frames {c['late_frames']}, VIO resets {c['vio_resets']}; load average "
              f"{'/'.join(f'{x:.2f}' for x in r['load'][0])} before, "
              f"{'/'.join(f'{x:.2f}' for x in r['load'][1])} after"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from runtime.features.tuning import tune_process

    tune_process()  # process settings of the entry points: OpenMP wait policy, allocator
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, default=REPO / "build" / "realtime", help="cache of map, pack, flight")
    ap.add_argument("--duration", type=float, default=45.0, help="flight length in seconds")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cores", type=int, default=2, help="CPUs to pin the run to (the payload has 2)")
    ap.add_argument("--realtime", action="store_true", help="also run paced at sensor rate (adds the flight time)")
    ap.add_argument("--profile", action="store_true", help="cProfile the frame path into WORK/runs/*.prof")
    ap.add_argument("--quick", action="store_true", help="a 30 s flight (for make bench QUICK=1)")
    ap.add_argument("--vio-presets", nargs="+", default=["realtime", "default"],
                    help="VIO presets to run (runtime.vio.conf.PRESETS); realtime is the one built for 24 Hz")
    a = ap.parse_args(argv)
    if a.quick:
        a.duration = min(a.duration, 30.0)
    cores = pin(a.cores)
    t0 = time.perf_counter()
    pack, flight = prepare(a.work, a.duration, a.seed)
    print(f"data ready ({time.perf_counter() - t0:.0f} s); running the pipeline on {cores} core(s) ...", flush=True)
    runs = [("as fast as possible (replay waits for VPR: every keyframe queried)", False)]
    if a.realtime:
        runs.append(("paced at sensor rate (--realtime: stale keyframes dropped)", True))
    for preset in a.vio_presets:
        for label, rt in runs:
            out = a.work / "runs" / f"{preset}-{'realtime' if rt else 'fast'}"
            r = measure(pack, flight, out, rt, a.profile, preset)
            print()
            print(table(r, f"foundloc run --vio-preset {preset}, 24 Hz 640x512, {label}"))
    print(f"\n({time.perf_counter() - t0:.0f} s in all; command: python bench/realtime.py "
          f"{' '.join(argv if argv is not None else sys.argv[1:])})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
