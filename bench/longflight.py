"""Long flight: memory and latency of ``foundloc run`` over a 1-hour simulated flight at 24 Hz, rendered at
low resolution (``python bench/longflight.py [--minutes 60] [--width 256 --height 205]``).

The flight (eight loops over a generated 700 m map) is simulated once and cached under ``--dir``. The
pipeline then runs in this process, replaying as fast as the machine allows; every trajectory row records
the wall clock, so the per-frame processing time (frame interval) is known for every minute of flight, and
the resident memory (``/proc/self/statm``) is sampled every 10 s of flight. Prints a table per 10-minute
segment (each row as soon as its segment is done, so a run stopped early keeps its numbers): frames,
median/p99 frame time, real-time factor, RSS at the segment's end; plus the RSS slope (``DIR/rss-*.txt``)
and how many frames the VIO tracked (a flight it cannot track measures only the bookkeeping around a
re-initialising odometry: at 128x96 it did not track, at 192x154 it lost scale; 256x205 is the lowest
tested size where it tracks).

``--vio-preset realtime`` is what a 24 Hz payload runs (docs/design/vio.md). ``--follow`` runs while a
``--render-only`` process with the same options is still rendering (rendering an hour takes about as long
as running it): each frame is read once rendered, and the frame times leave out the wait for it.

    python bench/longflight.py --render-only --minutes 60 --width 256 --height 205 &
    python bench/longflight.py --follow --minutes 60 --width 256 --height 205 --vio-preset realtime
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def make_world(d: Path, minutes: float, width: int, height: int, rate: float, workers: int) -> tuple[Path, Path]:
    from mapbuild.build import run as build
    from mapbuild.simulate import Pattern
    from mapbuild.simulate import run as simulate
    from mapbuild.synthmap import SynthMapConf
    from mapbuild.synthmap import run as synth

    d.mkdir(parents=True, exist_ok=True)
    # Cached across runs: the map and pack are written once (each is renamed into place only when complete),
    # and the simulator keeps an existing flight with the same configuration, so a rerun goes straight to
    # the pipeline and a render started earlier with --render-only is reused.
    ortho = d / "map.tif"
    if not ortho.is_file():
        ortho = synth(SynthMapConf(size_m=700.0, seed=3), ortho)
    pack, done = d / "map.fpack", d / "map.fpack.built"  # the marker: tiling, vocabulary and index all finished
    if not done.is_file():
        pack = Path(build([ortho], pack, tile_preset="quick", quiet=True, overwrite=pack.exists()))
        done.write_text("ok\n")
    duration = minutes * 60.0
    loop_s = 600.0 / 10.0
    t = time.perf_counter()

    def progress(i: int, n: int) -> None:
        if i % 5000 == 0:
            print(f"  simulate: frame {i}/{n} ({time.perf_counter() - t:.0f} s)", file=sys.stderr)

    flight = simulate({"trajectory": {"pattern": Pattern.EIGHT, "altitude_m": 70.0, "speed_mps": 10.0,
                                      "length_m": 600.0, "loops": int(duration / loop_s) + 2,
                                      "duration_s": duration},
                       "camera": {"rate_hz": rate, "width": width, "height": height}, "seed": 4,
                       "workers": workers}, ortho, d / f"flight-{minutes:g}min-{width}x{height}", progress=progress)
    return pack, Path(flight)


def frame_times(stamps: np.ndarray, ready: np.ndarray) -> np.ndarray:
    """Per row: wall-clock time from the later of (its frame decoded, the previous row written) to the row
    written, i.e. the pipeline's own time for that frame. Replaying a finished flight the frames are decoded
    ahead, so this is the interval between consecutive rows; following a flight still being rendered
    (``--follow``) it leaves out the wait for the renderer. ``ready``: decode time per row (-inf: gap row)."""
    prev = np.concatenate([[stamps[0]], stamps[:-1]])
    return stamps - np.maximum(prev, ready)


def segment_row(a_min: float, b_min: float, t: np.ndarray, stamps: np.ndarray, rss: np.ndarray,
                ready: np.ndarray | None = None) -> str | None:
    """One table row for flight minutes [a, b): frames, frame time p50/p99/max (:func:`frame_times`),
    real-time factor, RSS at the segment's end."""
    m = (t >= a_min * 60) & (t < b_min * 60)
    if m.sum() < 3:
        return None
    ft = frame_times(stamps, np.full(len(stamps), -np.inf) if ready is None else ready)
    dt = ft[m][1:] * 1e3
    span = stamps[m][-1] - stamps[m][0]
    rtf = (t[m][-1] - t[m][0]) / span if span > 0 else float("nan")
    r = rss[rss[:, 0] <= b_min * 60]
    r_end = r[-1, 1] if len(r) else float("nan")
    return (f"| {a_min:g}-{b_min:g} | {int(m.sum())} | {np.percentile(dt, 50):.1f} | {np.percentile(dt, 99):.1f} | "
            f"{dt.max():.0f} | {rtf:.2f} | {r_end:.0f} |")


HEADER = ("| segment [min] | frames | frame time p50 [ms] | p99 [ms] | max [ms] | real-time factor "
          "| RSS at end [MB] |\n|---|---|---|---|---|---|---|")


def follow_view(final: Path, partial: Path, view: Path) -> Path:
    """A flight folder for a flight the simulator is still rendering into ``partial`` (renamed ``final`` when
    done): every sensor but the camera copied (written before the first frame), and a ``cam0/data.csv``
    listing every frame of the flight, from the camera-time truth ``gnss_cam0`` the simulator also writes
    first (frame ``t`` is ``t.png``). The images are read from wherever the renderer has put them
    (:func:`wait_for_frames`)."""
    src = partial if partial.is_dir() else final
    if view.exists():
        shutil.rmtree(view)
    (view / "mav0" / "cam0").mkdir(parents=True)
    for d in (src / "mav0").iterdir():
        if d.name != "cam0":
            shutil.copytree(d, view / "mav0" / d.name)
    shutil.copy(src / "mav0" / "cam0" / "sensor.yaml", view / "mav0" / "cam0" / "sensor.yaml")
    t = np.loadtxt(src / "mav0" / "gnss_cam0" / "data.csv", delimiter=",", comments="#", usecols=0, dtype=np.int64)
    with open(view / "mav0" / "cam0" / "data.csv", "w") as f:
        f.write("#timestamp [ns],filename\n" + "".join(f"{int(x)},{int(x)}.png\n" for x in t))
    return view


def wait_for_frames(final: Path, partial: Path) -> Any:
    """``Flight.image`` for :func:`follow_view`: frame ``i`` is read once the renderer has listed it in its
    ``cam0/data.csv`` (it writes the image first, then the line), or from ``final`` once rendering is done."""
    import cv2

    state = {"off": 0, "rows": -1}  # complete lines of the partial data.csv so far (the header counts as one)

    def rendered(i: int) -> Path | None:
        fin = final / "mav0" / "cam0" / "data"
        if (final / "mav0" / "cam0" / "data.csv").is_file() and not partial.exists():
            return fin
        try:
            with open(partial / "mav0" / "cam0" / "data.csv", "rb") as f:
                f.seek(state["off"])
                chunk = f.read()
        except FileNotFoundError:
            return None
        n = chunk.rfind(b"\n") + 1
        state["off"] += n
        state["rows"] += chunk[:n].count(b"\n")
        return partial / "mav0" / "cam0" / "data" if state["rows"] > i else None

    def image(self: Any, i: int) -> np.ndarray:
        while True:
            d = rendered(i)
            if d is not None:
                img = cv2.imread(str(d / self.frame_files[i].name), cv2.IMREAD_COLOR)
                if img is not None:
                    return np.ascontiguousarray(img[:, :, ::-1])
            time.sleep(0.05)

    return image


def run_long(pack: Path, flight: Path, out: Path, seg_min: float, minutes: float,
             vio_preset: str = "default", follow: tuple[Path, Path] | None = None) -> dict[str, Any]:
    """Run the pipeline in this process; prints each segment's row as soon as it is complete (so a run
    stopped early still leaves its numbers on stdout). ``follow``: ``(final, partial)`` of a flight still
    being rendered (``flight`` is its :func:`follow_view`)."""
    from array import array

    import runtime.localize.pipeline as pl
    from runtime.flight import Flight

    # compact sample stores (8 bytes a value): the bench's own bookkeeping must not show up as a memory slope
    stamps, t_rows, ready = array("d"), array("q"), array("d")
    rss: list[tuple[float, float]] = []
    real = pl.TrajectoryWriter
    real_image = Flight.image
    read = wait_for_frames(*follow) if follow is not None else real_image
    fl = Flight.open(flight)
    frame_t = np.asarray(fl.frame_t_ns, np.int64)
    ready.extend([-np.inf] * len(frame_t))

    def image(self: Any, i: int) -> np.ndarray:
        img = read(self, i)
        ready[i] = time.perf_counter()
        return img  # type: ignore[no-any-return]

    def ready_of_rows() -> np.ndarray:
        tr = np.frombuffer(t_rows, np.int64)
        k = np.clip(np.searchsorted(frame_t, tr), 0, len(frame_t) - 1)
        return np.where(frame_t[k] == tr, np.frombuffer(ready, np.float64)[k], -np.inf)

    class Timed(real):  # type: ignore[misc, valid-type]
        def write(self, r: Any) -> None:
            super().write(r)
            stamps.append(time.perf_counter())
            t_rows.append(r.t_ns)

    pl.TrajectoryWriter = Timed  # type: ignore[misc]
    Flight.image = image  # type: ignore[method-assign]
    t0_ns = int(frame_t[0])
    del fl
    rss.append((0.0, rss_mb()))
    next_edge = [seg_min]
    print(HEADER, flush=True)

    def progress(_line: str) -> None:
        if not t_rows:
            return
        now_s = (t_rows[-1] - t0_ns) * 1e-9
        rss.append((now_s, rss_mb()))
        while now_s >= next_edge[0] * 60 and next_edge[0] <= minutes + 1e-9:
            a = next_edge[0] - seg_min
            row = segment_row(a, next_edge[0], (np.frombuffer(t_rows, np.int64) - t0_ns) * 1e-9,
                              np.frombuffer(stamps, np.float64), np.asarray(rss), ready_of_rows())
            if row:
                print(row + f"   (load {os.getloadavg()[0]:.1f})", flush=True)
            next_edge[0] += seg_min

    conf = pl.PipelineConf(progress_every_s=10.0, vio_preset=vio_preset)
    wall0 = time.perf_counter()
    doc = pl.run(conf, pl.RunInputs(pack, flight, out), progress=progress)
    wall = time.perf_counter() - wall0
    t = (np.frombuffer(t_rows, np.int64) - t0_ns) * 1e-9
    rss.append((float(t[-1]), rss_mb()))
    pl.TrajectoryWriter = real  # type: ignore[misc]
    Flight.image = real_image  # type: ignore[method-assign]
    return {"doc": doc, "wall": wall, "stamps": np.frombuffer(stamps, np.float64).copy(), "t": t,
            "rss": np.asarray(rss), "ready": ready_of_rows()}


def main(argv: list[str] | None = None) -> int:
    from runtime.features.tuning import tune_process

    tune_process()  # process settings of the entry points: OpenMP wait policy, allocator
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--width", type=int, default=256)  # the lowest tested size the VIO tracks (128x96 did not)
    ap.add_argument("--height", type=int, default=205)
    ap.add_argument("--rate", type=float, default=24.0)
    ap.add_argument("--workers", type=int, default=2, help="simulator render processes")
    ap.add_argument("--dir", type=Path, default=Path("/tmp/foundloc-longflight"))
    ap.add_argument("--segment-min", type=float, default=10.0)
    ap.add_argument("--vio-preset", default="realtime",
                    help="VIO preset, as `foundloc run --vio-preset` (`realtime` for 20+ Hz cameras)")
    ap.add_argument("--quick", action="store_true", help="a 5-minute flight")
    ap.add_argument("--render-only", action="store_true", help="simulate (and cache) the flight, run nothing")
    ap.add_argument("--follow", action="store_true",
                    help="run while another process renders the flight (`--render-only` with the same options): "
                         "each frame is read once rendered; frame times leave out the wait")
    ap.add_argument("--flight", type=Path, default=None,
                    help="run this flight folder over DIR/map.fpack instead (e.g. the first part of one)")
    args = ap.parse_args(argv)
    minutes = 5.0 if args.quick else args.minutes
    seg_min = min(args.segment_min, minutes / 3)
    if args.flight is not None:
        from runtime.flight import Flight

        pack, flight = args.dir / "map.fpack", args.flight
        ft = Flight.open(flight).frame_t_ns
        minutes = min(minutes, (int(ft[-1]) - int(ft[0])) * 1e-9 / 60)
    elif args.follow:
        final = args.dir / f"flight-{minutes:g}min-{args.width}x{args.height}"
        partial = final.with_name(final.name + ".partial")
        # the simulator writes every other sensor, then the camera's sensor.yaml, then the frames
        t_end = time.monotonic() + 600.0
        while not (partial / "mav0" / "cam0" / "sensor.yaml").is_file() and not final.is_dir():
            if time.monotonic() > t_end:
                print(f"error: {partial}: no flight being rendered (start `--render-only` with the same options)",
                      file=sys.stderr)
                return 2
            time.sleep(1.0)
        pack = args.dir / "map.fpack"
        flight = follow_view(final, partial, args.dir / f"follow-{final.name}")
    else:
        pack, flight = make_world(args.dir, minutes, args.width, args.height, args.rate, args.workers)
    if args.render_only:
        print(f"pack {pack}\nflight {flight}")
        return 0
    print(f"\n## Long flight: {minutes:g} min at {args.rate:g} Hz, {flight.name}, VIO preset {args.vio_preset} "
          "(rows as they complete)\n", flush=True)
    out = args.dir / f"run-{minutes:g}min-{flight.name}-{args.vio_preset}"
    r = run_long(pack, flight, out, seg_min, minutes, args.vio_preset,
                 (final, partial) if args.follow else None)
    t, stamps, rss = r["t"], r["stamps"], r["rss"]
    print(f"\n## Long flight: {minutes:g} min at {args.rate:g} Hz, {flight.name}, VIO preset {args.vio_preset}, "
          f"{len(t)} rows\n")
    print(f"wall {r['wall']:.0f} s, real-time factor {t[-1] / r['wall']:.2f}, "
          f"first fix {r['doc'].get('first_fix_s')}, counts {r['doc'].get('counts', {}).get('trusted_alignments')} "
          f"trusted alignments, load average {os.getloadavg()[0]:.1f}\n")
    print(HEADER)
    edges = np.arange(0.0, minutes + 1e-9, seg_min)
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        row = segment_row(float(a), float(b), t, stamps, rss, r["ready"])
        if row:
            print(row)
    late = rss[rss[:, 0] >= 0.2 * t[-1]]
    slope = np.polyfit(late[:, 0] / 60, late[:, 1], 1)[0] if len(late) > 2 else float("nan")
    print(f"\nRSS: start {rss[0, 1]:.0f} MB, after 20 % of the flight {late[0, 1]:.0f} MB, end {rss[-1, 1]:.0f} MB, "
          f"slope over the last 80 % {slope:.2f} MB/min")
    np.savetxt(args.dir / f"rss-{minutes:g}min.txt", rss, header="flight_s rss_mb", fmt="%.1f")
    # how much of the flight the VIO actually tracked: a flight it cannot track measures only the pipeline's
    # bookkeeping around a re-initialising odometry, not a tracked flight
    odo = out / "odometry.npz"
    if odo.is_file():
        st, n = np.unique(np.load(odo)["status"], return_counts=True)
        print("VIO status per camera frame: " + ", ".join(f"{a} {b}" for a, b in zip(st, n, strict=True)))
    fl = r["doc"].get("timings", {}).get("frame_latency", {})
    if fl:
        print(f"pipeline frame latency (frame read -> row written), whole flight: p50 {fl.get('p50_ms', 0):.1f} ms, "
              f"p99 {fl.get('p99_ms', 0):.1f} ms, max {fl.get('max_ms', 0):.0f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
