"""Real-time factor, frame latency and per-stage CPU profile of ``foundloc run`` on 2 cores, on a flight of
your own (``--pack/--flight``) or a generated 24 Hz 640x512 one.

One simulated flight (Pattern Eight at 60 m, 10 m/s, autumn appearance so the VPR works for its fixes)
over a generated orthophoto; the full pipeline runs on it as ``foundloc run`` does: the VIO front end on the
frame path (main thread), its smoother in the back end's process, VPR + sub-tile registration on the worker
thread (every keyframe queried: the replay waits for the worker instead of dropping keyframes), frames decoded
ahead by the prefetch thread. The process (and the back end's, which inherits it) is pinned to ``--cores`` CPUs
(2, the payload's budget) when the machine has more; the CPU figures include the back end's process.

Printed: the real-time factor (flight time / wall time; target >= 3), the frame path's CPU time per frame
(target <= one frame period), the frame latency p99 (target <= 50 ms; the time a replay as fast as possible
waits for room in the VPR queue, ``replay_wait``, and for the VIO back end, ``vio.backend.wait``, is not the frame's
and is reported apart: paced or live, a keyframe is deferred instead of waited for), the ATE
against the truth and the time to first fix, the per-stage profile, and the load average and the seconds of a
fixed Python loop and a fixed native workload before and after each run (a loaded machine, or a shared host on a
slow spell, understates the factor: re-run it idle, and compare runs whose probes took as long).

    python bench/realtime.py                # ~3-5 min on 2 idle cores the first time (map, pack, flight
                                            # are cached under --work), ~1 min afterwards
    python bench/realtime.py --realtime     # also paced at sensor rate: late frames, dropped keyframes
    python bench/realtime.py --profile      # cProfile of the frame path (main thread) into WORK/run.prof
    python bench/realtime.py --pack P --flight F   # a flight and pack of your own (e.g. one made elsewhere)

Every run prints a profile: per stage, the thread it runs on, its CPU time per run and per camera frame, and
its wall p50/p99 (``run.json`` ``timings`` and ``cpu_timings``).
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

# the profile's rows: (run.json stage, thread, what it is), frame path first, then the keyframe's VPR
PROFILE = [
    ("vio", "frame", "VIO, all of it"),
    ("vio.frontend", "frame", "  front end: KLT tracking, keyframe choice"),
    ("vio.backend.submit", "frame", "  back end: keyframe sent to its process"),
    ("vio.backend.window", "frame", "  back end: a window's first keyframes, waited for (the scale check needs them)"),
    ("vio.backend.wait", "frame", "  back end: waiting for the previous keyframe's update (the replay's, as fast as "
     "possible; paced: past vio.backend.defer_max_s)"),
    ("vio.backend", "back end", "  back end: smoother update (keyframes; its own process with the run's placement)"),
    ("fusion.retrievals", "frame", "fusion of finished queries: filter, alignment, integrity"),
    ("fusion+write", "frame", "EKF predict/update + output row"),
    ("frame_latency", "frame", "frame latency: arrival to row written (without the replay's waits)"),
    ("vpr.heading_search", "VPR", "heading search (no heading known)"),
    ("vpr.prepare", "VPR", "orthorectify the keyframe"),
    ("vpr.extract", "VPR", "dense features (RootSIFT or the ViT)"),
    ("vpr.vlad", "VPR", "VLAD + PCA"),
    ("vpr.search", "VPR", "index search"),
    ("vpr.screen", "VPR", "coarse correlation screen"),
    ("vpr.verify", "VPR", "spatial verification"),
    ("vpr.register", "VPR", "sub-tile registration"),
    ("vpr.strip", "VPR", "strip: mosaic upkeep every keyframe, a match every few seconds"),
    ("vpr_query", "VPR", "keyframe query, all of it"),
    ("vpr_latency", "VPR", "keyframe submitted to result ready"),
    ("replay_wait", "frame", "replay waiting for room in the VPR queue (not in live runs)"),
]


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


def host_probe_s() -> tuple[float, float]:
    """Seconds of a fixed pure-Python loop and of a fixed native workload (a 1024 px OpenCV DFT and a 32 MB sort,
    memory-bound like the tracker and the smoother): a shared host's slow spells change every figure, the
    load average does not show them, and they can slow native code while Python runs at its usual speed."""
    import cv2
    import numpy as np

    t0, acc = time.perf_counter(), 0
    for i in range(10**7):
        acc += i
    t1 = time.perf_counter()
    rng = np.random.default_rng(0)
    img, vals = rng.random((1024, 1024), dtype=np.float32), rng.random(4_000_000)
    t2 = time.perf_counter()
    for _ in range(80):
        cv2.dft(img)
    np.sort(vals)
    return t1 - t0, time.perf_counter() - t2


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
    probe0, load0 = host_probe_s(), os.getloadavg()
    import resource

    def children_cpu() -> float:  # the VIO back end's process, once it has ended (the run closes it)
        ru = resource.getrusage(resource.RUSAGE_CHILDREN)
        return ru.ru_utime + ru.ru_stime

    cpu0, main0, wall0 = time.process_time() + children_cpu(), time.thread_time(), time.perf_counter()
    if prof is not None:
        prof.enable()
    doc = run_pipeline(conf, RunInputs(pack, flight, out))
    if prof is not None:
        prof.disable()
        prof.dump_stats(str(out.parent / f"{out.name}.prof"))
    wall = time.perf_counter() - wall0
    cpu, main = time.process_time() + children_cpu() - cpu0, time.thread_time() - main0
    load1 = os.getloadavg()
    probe1 = host_probe_s()
    ev = evaluate_run(out, flight, pack, plots=False).evaluation
    n = int(doc["counts"]["frames"])
    return {"doc": doc, "wall_s": wall, "cpu_s": cpu, "main_cpu_s": main, "frames": n, "load": (load0, load1),
            "probe_s": (probe0, probe1),
            "ate_mean_m": float(ev.ate.mean), "ttff_s": float(ev.time_to_first_fix_s)}


def table(r: dict[str, Any], label: str) -> str:
    doc = r["doc"]
    period_ms = 1e3 * float(doc["flight_duration_s"]) / max(r["frames"] - 1, 1)  # the camera's frame period
    rtf = float(doc["real_time_factor"])
    fp_ms = 1e3 * r["main_cpu_s"] / max(r["frames"], 1)
    c = doc["counts"]
    lat_p99 = float(doc["timings"].get("frame_latency", {}).get("p99_ms", float("nan")))
    lines = [f"### {label}", "", "| Figure | Value | Target | Ratio (value/target) |", "|---|---|---|---|",
             f"| real-time factor (flight {doc['flight_duration_s']:.1f} s / wall {r['wall_s']:.1f} s) | "
             f"{rtf:.2f} | >= 3.00 | {rtf / 3:.2f} |",
             f"| frame path CPU per frame (main thread: VIO + fusion + output) | {fp_ms:.1f} ms | "
             f"<= {period_ms:.1f} ms | {fp_ms / period_ms:.2f} |",
             f"| frame latency p99 (arrival to row written, without the replay's waits) | {lat_p99:.1f} ms | "
             f"<= 50 ms | {lat_p99 / 50:.2f} |",
             "| CPU / wall, the back end's process included (cores busy on average) | "
             f"{r['cpu_s'] / r['wall_s']:.2f} | <= 2 | "
             f"{r['cpu_s'] / r['wall_s'] / 2:.2f} |",
             f"| time to first fix | {r['ttff_s']:.1f} s | < 60 s | {r['ttff_s'] / 60:.2f} |",
             f"| ATE mean from the first fix | {r['ate_mean_m']:.2f} m | <= 15 m | {r['ate_mean_m'] / 15:.2f} |",
             "", *profile(doc, r["frames"])]
    lines += ["", f"keyframes submitted {c['keyframes_submitted']}, dropped {c['keyframes_dropped']}, "
              f"late frames {c['late_frames']}, VIO resets {c['vio_resets']}, keyframes that waited for the VIO back "
              f"end {doc.get('vio_backend_waits')}, VIO keyframes moved to a later frame while it was busy "
              f"{doc.get('vio_backend_deferred')} (paced and live runs defer, a replay as fast as possible waits); "
              f"load average {'/'.join(f'{x:.2f}' for x in r['load'][0])} before, "
              f"{'/'.join(f'{x:.2f}' for x in r['load'][1])} after; host speed before / after: a 10⁷-step Python "
              f"loop {r['probe_s'][0][0]:.2f} / {r['probe_s'][1][0]:.2f} s, a native workload "
              f"{r['probe_s'][0][1]:.2f} / {r['probe_s'][1][1]:.2f} s"]
    st = c.get("strip") or {}
    if st.get("matches"):
        lines.append(f"strip matching (VPR thread): {st['matches']} matches ({st['full_searches']} over every yaw, "
                     f"{st['accepted']} accepted), CPU ms per match p50 {st['cpu_ms_p50']}, max {st['cpu_ms_max']}")
    return "\n".join(lines)


def profile(doc: dict[str, Any], frames: int) -> list[str]:
    """Per stage: its thread, how often it ran, its CPU time per run and per camera frame (the CPU of the thread
    that ran it: what it costs the machine), and its wall time p50/p99 (what it costs the latency)."""
    wall, cpu = doc["timings"], doc.get("cpu_timings", {})
    lines = ["| Stage | thread | n | CPU ms per run | CPU ms per frame | wall p50 ms | wall p99 ms |",
             "|---|---|---|---|---|---|---|"]
    for name, thread, what in PROFILE:
        t = wall.get(name)
        if not t or not t.get("n"):
            continue
        c = cpu.get(name, {})
        per_run = f"{c['mean_ms']:.1f}" if c.get("n") else "n/a"
        per_frame = f"{c['mean_ms'] * c['n'] / max(frames, 1):.2f}" if c.get("n") else "n/a"
        lines.append(f"| {name}: {what} | {thread} | {t['n']} | {per_run} | {per_frame} | {t['p50_ms']:.1f} | "
                     f"{t.get('p99_ms', float('nan')):.1f} |")
    return lines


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
    ap.add_argument("--pack", type=Path, help="time this pack instead of the generated one (with --flight)")
    ap.add_argument("--flight", type=Path, help="time this flight recording instead of the generated one")
    ap.add_argument("--quick", action="store_true", help="a 30 s flight (for make bench QUICK=1)")
    ap.add_argument("--vio-presets", nargs="+", default=["realtime", "default"],
                    help="VIO presets to run (runtime.vio.conf.PRESETS); realtime is the one built for 24 Hz")
    a = ap.parse_args(argv)
    if a.quick:
        a.duration = min(a.duration, 30.0)
    cores = pin(a.cores)
    t0 = time.perf_counter()
    if (a.pack is None) != (a.flight is None):
        ap.error("--pack and --flight go together (a flight of your own over a pack of your own)")
    pack, flight = (a.pack, a.flight) if a.pack is not None else prepare(a.work, a.duration, a.seed)
    print(f"data ready ({time.perf_counter() - t0:.0f} s); running the pipeline on {cores} core(s) ...", flush=True)
    runs = [("as fast as possible (replay waits for VPR: every keyframe queried)", False)]
    if a.realtime:
        runs.append(("paced at sensor rate (--realtime: stale keyframes dropped)", True))
    for preset in a.vio_presets:
        for label, rt in runs:
            out = a.work / "runs" / f"{flight.name}-{preset}-{'realtime' if rt else 'fast'}"
            r = measure(pack, flight, out, rt, a.profile, preset)
            print()
            print(table(r, f"foundloc run --vio-preset {preset}, {flight.name}, {label}"))
    print(f"\n({time.perf_counter() - t0:.0f} s in all; command: python bench/realtime.py "
          f"{' '.join(argv if argv is not None else sys.argv[1:])})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
