"""Faults in flight (simulated) against the real ``foundloc run`` pipeline: ``python bench/faults.py``.

A 60 s simulated flight over a generated map (the world of ``tests/test_localize_e2e.py``) is localized
once cleanly and once per fault; each fault run is its own subprocess with a time limit, so a hang is
reported as one. Faults:

- ``camera-black-10s``: every frame in [20 s, 30 s) is black (lens covered, exposure failure);
- ``camera-gap-10s``: no frames at all in [20 s, 30 s) (camera driver stopped; timestamps jump);
- ``imu-gap-2s``: no IMU samples in [20 s, 22 s);
- ``vpr-crash``: every VPR query in [15 s, 35 s) raises (the VPR stage failing);
- ``vpr-thread-dies``: the VPR worker thread dies at 15 s (an exception the worker does not catch);
- ``vpr-stall``: one VPR query at 15 s blocks for 20 s;
- ``disk-full``: every write of the trajectory files fails with ENOSPC (after writing half its bytes) while
  rows 300-399 are produced, then space returns.

For each: exit status, rows written / frames, rows finite, status in and after the fault window, std
(sqrt(std_e^2 + std_n^2)) growth during it and whether it only grew, the worst error / std in the window (an
honest std keeps it under ~3), how long after the window the std is back near its level before (fixes
resumed), time to the next aligned row after the window, ATE after the window (against gnss_cam0); and the
consistency over the whole flight (every aligned row): ATE, err/std p50/p90/max and the fraction over 3, NEES.
Prints a markdown table. ``--world DIR`` reuses a world built before (``DIR/{pack,flight}``).
"""

from __future__ import annotations

import argparse
import errno
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
FAULTS = ["none", "camera-black-10s", "camera-gap-10s", "imu-gap-2s", "vpr-crash", "vpr-thread-dies", "vpr-stall",
          "disk-full"]
WINDOWS = {"camera-black-10s": (20, 30), "camera-gap-10s": (20, 30), "imu-gap-2s": (20, 22),
           "vpr-crash": (15, 35), "vpr-thread-dies": (15, 60), "vpr-stall": (15, 35), "disk-full": (30, 40),
           "none": (20, 30)}


def build_world(d: Path) -> dict[str, Path]:
    sys.path.insert(0, str(REPO / "tests"))
    from test_localize_e2e import build_world as e2e_world

    if (d / "map.fpack" / "manifest.json").is_file() and (d / "flight" / "mav0").is_dir():
        return {"pack": d / "map.fpack", "flight": d / "flight"}
    d.mkdir(parents=True, exist_ok=True)
    w = e2e_world(d)
    return {"pack": w["pack"], "flight": w["flight"]}


# --- flight-level faults -------------------------------------------------------------------------------
def _rows(path: Path) -> tuple[str, list[str]]:
    lines = path.read_text().splitlines()
    return lines[0], lines[1:]


def faulty_flight(src: Path, dst: Path, fault: str) -> Path:
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst)
    cam = dst / "mav0" / "cam0" / "data.csv"
    head, rows = _rows(cam)
    t0 = int(rows[0].split(",")[0])
    a, b = WINDOWS[fault]
    inside = [r for r in rows if a <= (int(r.split(",")[0]) - t0) * 1e-9 < b]
    if fault == "camera-black-10s":
        import cv2

        for r in inside:
            f = dst / "mav0" / "cam0" / "data" / r.split(",")[1]
            img = cv2.imread(str(f))
            cv2.imwrite(str(f), np.zeros_like(img))
    elif fault == "camera-gap-10s":
        cam.write_text("\n".join([head, *[r for r in rows if r not in set(inside)]]) + "\n")
    elif fault == "imu-gap-2s":
        imu = dst / "mav0" / "imu0" / "data.csv"
        h, irows = _rows(imu)
        keep = [r for r in irows if not a <= (int(r.split(",")[0]) - t0) * 1e-9 < b]
        imu.write_text("\n".join([h, *keep]) + "\n")
    return dst


# --- stage-level faults (run inside the child process) ---------------------------------------------------------
def install_stage_fault(fault: str, t0_ns: int) -> None:
    import threading

    import runtime.localize.pipeline as pl
    import runtime.output as output

    a, b = WINDOWS[fault]
    if fault.startswith("vpr-"):
        real_make = pl.make_query
        state = {"stalled": False}

        def make(pack: Any, flight: Any, conf: Any):  # noqa: ANN202
            q = real_make(pack, flight, conf)

            def query(job: Any):  # noqa: ANN202
                t = (job.t_ns - t0_ns) * 1e-9
                if a <= t < b:
                    if fault == "vpr-crash":
                        raise RuntimeError("injected VPR failure")
                    if fault == "vpr-thread-dies" and threading.current_thread().name == "vpr-worker":
                        raise SystemExit("injected: VPR worker thread dies")
                    if fault == "vpr-stall" and not state["stalled"]:
                        state["stalled"] = True
                        time.sleep(20.0)
                return q(job)

            return query

        pl.make_query = make
    elif fault == "disk-full":
        real_write = output.TrajectoryWriter._os_write
        rows_seen: dict[str, int] = {"rows": 0}
        real_row = output.TrajectoryWriter.write

        def write(self: Any, r: Any) -> None:
            rows_seen["rows"] += 1
            real_row(self, r)

        def os_write(fd: int, data: Any) -> int:
            if 300 <= rows_seen["rows"] < 400:  # rows 300-399: the disk is full (a part is written, then ENOSPC)
                real_write(fd, bytes(data[: len(data) // 2]))
                raise OSError(errno.ENOSPC, "No space left on device (injected)")
            return int(real_write(fd, data))

        output.TrajectoryWriter.write = write  # type: ignore[method-assign]
        output.TrajectoryWriter._os_write = staticmethod(os_write)  # type: ignore[method-assign]


def child(args: argparse.Namespace) -> int:
    from runtime.flight import Flight
    from runtime.localize.pipeline import PipelineConf, RunInputs, run

    fl = Flight.open(args.world_flight)
    install_stage_fault(args.fault, int(fl.frame_t_ns[0]))
    conf = PipelineConf()
    doc = run(conf, RunInputs(Path(args.pack), Path(args.world_flight), Path(args.out)))
    print(json.dumps({"counts": doc.get("counts"), "vpr_errors": doc.get("vpr_errors")}))
    return 0


# --- analysis ----------------------------------------------------------------------------------------------------
def analyse(out: Path, truth_flight: Path, fault: str, n_frames: int, rc: int, wall: float) -> dict[str, Any]:
    from runtime.flight import Flight
    from runtime.output import read_trajectory
    from runtime.pack import MapPack

    res: dict[str, Any] = {"fault": fault, "rc": rc, "wall_s": round(wall, 1)}
    try:
        tr = read_trajectory(out / "trajectory.csv")
    except Exception as exc:  # noqa: BLE001 - reported in the table
        res["error"] = f"{type(exc).__name__}: {exc}"
        return res
    st = np.array([s.value for s in tr.status])
    fl = Flight.open(truth_flight)
    t0 = int(fl.frame_t_ns[0])
    t = (tr.t_ns - t0) * 1e-9
    a, b = WINDOWS[fault]
    res["rows"] = f"{len(tr.t_ns)}/{n_frames}"
    res["finite"] = bool(np.isfinite(tr.en).all() and np.isfinite(tr.std).all())
    sd = np.hypot(tr.std[:, 0], tr.std[:, 1])
    ins = (t >= a) & (t < b)
    before = t < a
    res["status_in_window"] = ",".join(sorted(set(st[ins]))) if ins.any() else "-"
    if ins.any() and before.any():
        res["std_growth_m"] = f"{sd[before][-1]:.1f} -> {sd[ins].max():.1f}"
        res["std_monotonic"] = bool(np.all(np.diff(sd[ins]) >= -1e-6))
        # (a drop can be honest: a late VPR result of a keyframe captured before the fault corrects the part
        # of the uncertainty from before it)
        res["std_max_drop_m"] = round(float(max(0.0, -np.diff(sd[ins]).min())) if ins.sum() > 1 else 0.0, 2)
        back = np.flatnonzero((t >= b) & (sd <= max(2.0 * sd[before][-1], sd[before][-1] + 1.0)))
        res["std_back_after_s"] = round(float(t[back[0]] - b), 1) if len(back) else None
    after = t >= b
    fix_after = np.flatnonzero(after & (st == "aligned"))
    res["next_fix_after_s"] = round(float(t[fix_after[0]] - b), 1) if len(fix_after) else None
    g = fl.gnss_cam if fl.gnss_cam is not None else fl.gnss
    if g is not None:
        pack = MapPack.open(json.loads((out / "run.json").read_text())["pack"]["path"], verify=False)
        e, n = pack.from_lonlat(g.longitude, g.latitude)
        te = np.interp(tr.t_ns.astype(float), g.t_ns.astype(float), np.asarray(e))
        tn = np.interp(tr.t_ns.astype(float), g.t_ns.astype(float), np.asarray(n))
        err = np.hypot(tr.en[:, 0] - te, tr.en[:, 1] - tn)
        m = after & (st == "aligned")
        res["ate_after_m"] = round(float(err[m].mean()), 1) if m.any() else None
        if ins.any():  # is the reported uncertainty honest while the fault lasts?
            res["max_err_over_std"] = round(float(np.max(err[ins] / np.maximum(sd[ins], 1e-3))), 2)
        # ... and over the whole flight (every aligned row): err/std (an honest std keeps it mostly under 3)
        # and the NEES from the per-axis stds (the CSV has no cross term; chi-square(2): mean 2)
        al = st == "aligned"
        if al.any():
            r = err[al] / np.maximum(sd[al], 1e-3)
            nees = ((tr.en[al, 0] - te[al]) / np.maximum(tr.std[al, 0], 1e-3)) ** 2 + \
                ((tr.en[al, 1] - tn[al]) / np.maximum(tr.std[al, 1], 1e-3)) ** 2
            res.update(ate_aligned_m=round(float(err[al].mean()), 2), err_std_p50=round(float(np.median(r)), 2),
                       err_std_p90=round(float(np.percentile(r, 90)), 2), err_std_max=round(float(r.max()), 2),
                       frac_err_std_gt3=round(float(np.mean(r > 3.0)), 3), nees_mean=round(float(nees.mean()), 1))
    try:
        doc = json.loads((out / "run.json").read_text())
        res["complete"] = bool(doc.get("complete"))
    except json.JSONDecodeError:
        res["complete"] = "run.json broken"
    return res


def main(argv: list[str] | None = None) -> int:
    from runtime.features.tuning import tune_process

    tune_process()  # process settings of the entry points: OpenMP wait policy, allocator
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", type=Path, default=Path("/tmp/foundloc-faults-world"))
    ap.add_argument("--faults", nargs="*", default=FAULTS)
    ap.add_argument("--timeout", type=float, default=400.0)
    ap.add_argument("--quick", action="store_true", help="only the flight-level faults")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--fault", default="none", help=argparse.SUPPRESS)
    ap.add_argument("--pack", help=argparse.SUPPRESS)
    ap.add_argument("--world-flight", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return child(args)
    faults = args.faults if not args.quick else ["none", "camera-black-10s", "imu-gap-2s"]
    w = build_world(args.world)
    from runtime.flight import Flight

    n_frames = len(Flight.open(w["flight"]).frame_t_ns)
    rows = []
    for fault in faults:
        fdir = args.world / f"flight-{fault}"
        flight = faulty_flight(w["flight"], fdir, fault) if fault.startswith(("camera", "imu")) else w["flight"]
        out = args.world / f"run-{fault}"
        if out.exists():
            shutil.rmtree(out)
        cmd = [sys.executable, __file__, "--child", "--fault", fault, "--pack", str(w["pack"]), "--world-flight",
               str(flight), "--out", str(out)]
        t = time.perf_counter()
        try:
            p = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout, check=False)
            rc, tail = p.returncode, (p.stderr.strip().splitlines() or [""])[-1]
        except subprocess.TimeoutExpired:
            rc, tail = -9, f"hung (killed after {args.timeout:.0f} s)"
        r = analyse(out, w["flight"], fault, n_frames, rc, time.perf_counter() - t)
        r["stderr_last"] = tail[:120] if rc != 0 else ""
        rows.append(r)
        print(json.dumps(r), file=sys.stderr)
    cols = ["fault", "rc", "complete", "rows", "finite", "status_in_window", "std_growth_m", "std_monotonic",
            "std_max_drop_m", "max_err_over_std", "std_back_after_s", "next_fix_after_s", "ate_after_m",
            "ate_aligned_m", "err_std_p50", "err_std_p90", "err_std_max", "frac_err_std_gt3", "nees_mean", "wall_s",
            "stderr_last"]
    print("\n## Faults in flight (60 s simulated flight, 10 Hz)\n")
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(str(r.get(c, "")) for c in cols) + " |")
    return 0 if all(r["rc"] == 0 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
