"""End to end on a real (generated) orthophoto: map pack -> simulated 1-minute flight -> ``foundloc run`` ->
``foundloc eval``, with the weights-free VPR backend; ``--retrievals`` replay; wrong-alignment recovery;
a run killed mid-flight leaves parseable outputs.

The world is built once per module (about 2-3 min on 2 cores, the slowest part being the renderer); the
replay tests reuse the recorded VIO poses (``--odometry``) so they cost seconds.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from runtime.cli import app
from runtime.output import read_retrievals, read_trajectory, write_retrievals
from runtime.types import FixStatus

pytestmark = pytest.mark.slow
STRIDE = 40.0


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return build_world(tmp_path_factory.mktemp("e2e"))


def build_world(d: Path) -> dict[str, Path]:
    from mapbuild.build import run as build
    from mapbuild.simulate import Light, Pattern, Season
    from mapbuild.simulate import run as simulate
    from mapbuild.synthmap import SynthMapConf
    from mapbuild.synthmap import run as synth

    ortho = synth(SynthMapConf(size_m=700.0, seed=3), d / "map.tif")
    pack = build([ortho], d / "map.fpack", tile_preset="quick", quiet=True)
    flight = simulate({"trajectory": {"pattern": Pattern.EIGHT, "altitude_m": 70.0, "speed_mps": 10.0,
                                      "duration_s": 60.0, "length_m": 600.0},
                       "camera": {"rate_hz": 10.0, "width": 320, "height": 256},
                       "appearance": {"season": Season.DRY, "light": Light.LOW_SUN}, "seed": 4}, ortho, d / "flight")
    return {"dir": d, "pack": Path(pack), "flight": Path(flight)}


@pytest.fixture(scope="module")
def full_run(world: dict[str, Path]) -> Path:
    out = world["dir"] / "run"
    res = CliRunner().invoke(app, ["run", "--pack", str(world["pack"]), "--flight", str(world["flight"]),
                                   "--out", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    return out


def _n_frames(flight: Path) -> int:
    from runtime.flight import Flight

    return len(Flight.open(flight).frame_t_ns)


def _eval(out: Path, flight: Path) -> dict:
    res = CliRunner().invoke(app, ["eval", str(out), "--flight", str(flight)])
    assert res.exit_code == 0, res.output
    return json.loads((out / "eval.json").read_text())


def test_end_to_end_kidnapped_start(world: dict[str, Path], full_run: Path) -> None:
    ev = _eval(full_run, world["flight"])
    doc = json.loads((full_run / "run.json").read_text())
    tr = read_trajectory(full_run / "trajectory.csv")
    n = _n_frames(world["flight"])
    assert n >= 590  # a minute at 10 Hz
    assert doc["complete"] and doc["counts"]["frames"] == len(tr.t_ns) == n
    assert tr.status[0] is FixStatus.DEAD_RECKONING
    # Tile-level VPR alone is good to about stride/2 = 20 m: the bound needs filtering, alignment and the
    # EKF working (no fix -> NaN, a wrong alignment -> hundreds of metres, no EKF -> tile-quantised jumps).
    assert ev["time_to_first_fix_s"] is not None and ev["time_to_first_fix_s"] < 45.0
    # Sub-tile registration takes the fixes from tile level (stride/2 = 20 m; the tile-level replay
    # below gets ~7 m) to metre level (measured 0.7-1.8 m mean here), so the bound is well under tile level.
    assert ev["ate"]["mean"] < 5.0 and ev["ate"]["max"] < 15.0
    assert ev["fraction_aligned"] > 0.4
    assert (full_run / "trajectory.png").stat().st_size > 10_000 and (full_run / "error.png").is_file()
    assert {"vio", "fusion+write", "frame_latency", "vpr_query"} <= set(doc["timings"])
    # the profile: every stage of the frame path and of the keyframe query, in CPU and wall time
    cpu, wall = doc["cpu_timings"], doc["timings"]
    assert {"vio", "vio.frontend", "vio.backend", "fusion.retrievals", "fusion+write", "vpr_query", "vpr.prepare",
            "vpr.extract", "vpr.vlad", "vpr.search", "vpr.screen", "vpr.verify", "vpr.register"} <= set(cpu)
    for name, c in cpu.items():  # one thread's CPU time is at most the wall time it took
        assert c["n"] == wall[name]["n"] and c["mean_ms"] <= 1.05 * wall[name]["mean_ms"] + 1.0, name
    assert cpu["vio.frontend"]["n"] == cpu["vio"]["n"] > cpu["vio.backend"]["n"]
    # the smoother runs in its own process (its CPU is the process's): the frame thread only sends and takes
    assert doc["config"]["vio"]["backend"]["placement"] == "process" and doc["counts"]["vio_backend_restarts"] == 0
    assert cpu["vio.backend.submit"]["n"] > 0.5 * cpu["vio.backend"]["n"]
    tum = (full_run / "trajectory.tum").read_text().splitlines()[1:]
    assert len(tum) == n and all(len(line.split()) == 8 for line in tum)


def test_strip_matches_are_recorded_and_the_accepted_ones_are_right(world: dict[str, Path], full_run: Path) -> None:
    """A 600 m flight has strips to match: every match is in strips.csv and counted in run.json; an accepted
    match places its keyframe within 3 sigma of the truth (the strip is the evidence a fix may rest on)."""
    from runtime.commands.eval import truth_in_pack
    from runtime.eval.metrics import interpolate_truth
    from runtime.localize.recorders import STRIPS_CSV
    from runtime.pack import MapPack

    doc = json.loads((full_run / "run.json").read_text())
    counts = doc["counts"]["strip"]
    assert counts["matches"] >= 3  # one every 40 m of track from 150 m on
    assert counts["search"] == "exact"  # a small map: every placement and yaw at the strip's resolution
    rows = np.atleast_1d(np.genfromtxt(full_run / STRIPS_CSV, delimiter=",", names=True))
    assert len(rows) == counts["matches"] and int(rows["accepted"].sum()) == counts["accepted"]
    assert np.all(np.diff(rows["travel_m"]) > 0) and np.all(rows["track_m"] >= 150.0)
    acc = rows[rows["accepted"] == 1]
    assert len(acc) >= 1
    t_truth, en_truth, _ = truth_in_pack(world["flight"], MapPack.open(world["pack"], verify=False))
    truth = interpolate_truth(acc["timestamp_ns"].astype(np.int64), t_truth, en_truth)
    err = np.hypot(acc["easting"] - truth[:, 0], acc["northing"] - truth[:, 1])
    sigma = np.hypot(acc["std_e"], acc["std_n"])
    assert np.all(err <= 3.0 * sigma), (err, sigma)


def test_retrievals_replay_by_id_and_by_position(world: dict[str, Path], full_run: Path) -> None:
    from runtime.pack import MapPack

    pack = MapPack.open(world["pack"], verify=False)
    by_id = full_run / "retrievals.csv"
    items = read_retrievals(by_id)
    assert len(items) >= 15
    by_pos = world["dir"] / "retrievals_latlon.csv"
    with open(by_pos, "w") as f:
        f.write("timestamp_ns,rank,latitude,longitude,score\n")
        for r in items:
            for k, (i, s) in enumerate(zip(r.tile_ids, r.scores, strict=True)):
                lon, lat = pack.to_lonlat(pack.tiles.easting[i], pack.tiles.northing[i])
                f.write(f"{r.t_ns},{k},{float(lat):.10f},{float(lon):.10f},{s}\n")
    outs = []
    for name, rfile in (("replay_id", by_id), ("replay_pos", by_pos)):
        out = world["dir"] / name
        res = CliRunner().invoke(app, ["run", "--pack", str(world["pack"]), "--flight", str(world["flight"]),
                                       "--out", str(out), "--retrievals", str(rfile), "--odometry",
                                       str(full_run / "odometry.npz"), "--quiet"])
        assert res.exit_code == 0, res.output
        outs.append(read_trajectory(out / "trajectory.csv"))
    a, b = outs
    assert a.status == b.status and np.allclose(a.en, b.en, atol=0.01)
    ev = _eval(world["dir"] / "replay_id", world["flight"])
    assert ev["ate"]["mean"] < 20.0  # tile-level (no registration in a replay)
    box = world["dir"] / "box.png"
    res = CliRunner().invoke(app, ["eval", "--many", str(full_run), str(world["dir"] / "replay_id"),
                                   str(world["dir"] / "replay_pos"), "--box", str(box), "--no-plots"])
    assert res.exit_code == 0, res.output
    assert res.output.count("| replay_") == 2 and box.stat().st_size > 5000
    res = CliRunner().invoke(app, ["run", "--pack", str(world["pack"]), "--flight", str(world["flight"]),
                                   "--out", str(world["dir"] / "bad"), "--retrievals", str(world["dir"] / "nope.csv")])
    assert res.exit_code == 2 and "nope.csv" in res.output


def test_a_run_holds_its_switch_interval_and_gives_it_back(world: dict[str, Path], full_run: Path) -> None:
    """The frame thread's latency setting (pipeline.gil_switch_ms) is in force while rows are written, and the
    process's own is back afterwards; a value no interpreter takes is refused by name."""
    from dataclasses import replace

    from runtime.errors import ConfigError
    from runtime.localize.conf import resolve_run_conf
    from runtime.localize.odometry import RecordedOdometry
    from runtime.localize.pipeline import RunInputs, run

    rc = resolve_run_conf({})
    rc = replace(rc, pipeline=replace(rc.pipeline, gil_switch_ms=2.5))
    before = sys.getswitchinterval()
    seen: list[float] = []
    out = world["dir"] / "switch"
    run(rc, RunInputs(world["pack"], world["flight"], out, retrievals=full_run / "retrievals.csv"),
        odometry=RecordedOdometry(full_run / "odometry.npz"), sinks=[lambda row: seen.append(sys.getswitchinterval())])
    assert seen and set(seen) == {0.0025}
    assert sys.getswitchinterval() == before
    assert json.loads((out / "run.json").read_text())["config"]["pipeline"]["gil_switch_ms"] == 2.5
    with pytest.raises(ConfigError, match="pipeline.gil_switch_ms"):
        resolve_run_conf({"pipeline": {"gil_switch_ms": 0.0}})


def test_wrong_alignment_is_detected_and_recovered(world: dict[str, Path], full_run: Path) -> None:
    from runtime.pack import MapPack

    pack = MapPack.open(world["pack"], verify=False)
    items = read_retrievals(full_run / "retrievals.csv")
    shift = np.array([5 * STRIDE, 3 * STRIDE])  # the first keyframes all look like a place 233 m away
    # seven: enough to earn a fix; a stream that comes after must outnumber them by min_support before it
    # may (runtime.localize.integrity: a look-alike stream can come first or last), so more would leave the
    # true stream too little of this 60 s flight
    planted = []
    for i, r in enumerate(items):
        ids = r.tile_ids
        if i < 7:
            en = np.stack([pack.tiles.easting[ids], pack.tiles.northing[ids]], 1) + shift
            ids = np.array([pack.nearest_tile(e, n) for e, n in en])
        planted.append((r.t_ns, ids, r.scores))
    rfile = world["dir"] / "planted.csv"
    write_retrievals(rfile, planted)
    out = world["dir"] / "planted_run"
    res = CliRunner().invoke(app, ["run", "--pack", str(world["pack"]), "--flight", str(world["flight"]), "--out",
                                   str(out), "--retrievals", str(rfile), "--odometry", str(full_run / "odometry.npz"),
                                   "--quiet"])
    assert res.exit_code == 0, res.output
    ev = _eval(out, world["flight"])
    tr = read_trajectory(out / "trajectory.csv")
    doc = json.loads((out / "run.json").read_text())
    first = tr.status.index(FixStatus.ALIGNED)
    from runtime.commands.eval import evaluate_run

    assert ev["ate"]["n"] > 0

    err = evaluate_run(out, world["flight"], world["pack"], plots=False).evaluation.errors
    assert err[first] > 150.0  # it anchored on the wrong place first ...
    assert doc["counts"]["lost_events"] >= 1 and doc["counts"]["reanchors"] >= 1  # ... noticed ...
    # ... and recovered: a fix again, right wherever it is held. When it comes, and whether a later look-alike
    # puts it in doubt once more (a `lost` that is safe), depends on which tiles the replayed retrievals
    # happen to rank best, so the test holds the fix to being right, not to a time or to lasting
    lost = tr.status.index(FixStatus.LOST, first)
    again = [i for i in range(lost, len(tr.status)) if tr.status[i] is FixStatus.ALIGNED]
    assert len(again) >= 20  # two seconds of rows at least
    assert float(np.max(err[again])) < 25.0


def test_output_survives_kill_mid_run(world: dict[str, Path], full_run: Path) -> None:
    out = world["dir"] / "killed"
    cmd = [sys.executable, "-m", "runtime.cli", "run", "--pack", str(world["pack"]), "--flight",
           str(world["flight"]), "--out", str(out), "--retrievals", str(full_run / "retrievals.csv"),
           "--odometry", str(full_run / "odometry.npz"), "--realtime", "--quiet"]
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    csv = out / "trajectory.csv"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if csv.is_file() and csv.read_text().count("\n") > 40:
            break
        time.sleep(0.2)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    tr = read_trajectory(csv)
    assert 40 <= len(tr.t_ns) < _n_frames(world["flight"])  # killed mid-flight
    doc = json.loads((out / "run.json").read_text())
    assert doc["complete"] is False and "config" in doc
    lines = (out / "trajectory.tum").read_text().splitlines()[1:]
    assert all(len(line.split()) == 8 for line in lines[:-1])
    assert len(lines) >= len(tr.t_ns) - 1


def test_run_sends_positions_over_mavlink(world: dict[str, Path], full_run: Path) -> None:
    from runtime.sources import mavlink_link

    conn = mavlink_link.mavutil().mavlink_connection("udpin:127.0.0.1:0")
    msgs: list = []
    last = [time.monotonic()]
    stop = threading.Event()

    def receive() -> None:
        # Read while the run sends, as an autopilot does: read only afterwards, the messages would have to
        # wait in the socket's receive buffer, whose size is the machine's setting (and drops the rest).
        while not stop.is_set():
            m = conn.recv_match(blocking=True, timeout=0.2)
            if m is not None:
                msgs.append(m)
                last[0] = time.monotonic()

    reader = threading.Thread(target=receive, daemon=True)
    reader.start()
    try:
        url = f"udpout:127.0.0.1:{conn.port.getsockname()[1]}"
        out = world["dir"] / "mav"
        res = CliRunner().invoke(app, ["run", "--pack", str(world["pack"]), "--flight", str(world["flight"]),
                                       "--out", str(out), "--retrievals", str(full_run / "retrievals.csv"),
                                       "--odometry", str(full_run / "odometry.npz"), "--mavlink", url, "--quiet"])
        assert res.exit_code == 0, res.output
        deadline = time.monotonic() + 10.0
        while time.monotonic() - last[0] < 1.0 and time.monotonic() < deadline:  # until the link is quiet
            time.sleep(0.05)
        stop.set()
        reader.join(timeout=5.0)
        gps = [m for m in msgs if m.get_type() == "GPS_INPUT"]
        # 5 Hz over a 60 s flight (plus immediate fix changes): the fixes carry the trajectory's positions
        assert 250 <= len(gps) <= 400
        fixed = [m for m in gps if m.fix_type == 3]
        tr = read_trajectory(out / "trajectory.csv")
        assert len(fixed) > 100
        for m in fixed[::10]:  # every fix sent lies on the output track (to the 1e-7 deg encoding)
            d_m = np.hypot((tr.lat - m.lat * 1e-7) * 111_320.0,
                           (tr.lon - m.lon * 1e-7) * 111_320.0 * np.cos(np.radians(tr.lat)))
            assert d_m.min() < 0.05
    finally:
        stop.set()
        reader.join(timeout=5.0)
        conn.close()
