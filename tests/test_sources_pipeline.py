"""The pipeline on sensor streams (:mod:`runtime.sources`): a flight folder replays exactly as the index-based
loop did, a ROS 2 bag streams without conversion, live camera + MAVLink sensors run ``foundloc run``, camera
gaps are dead-reckoned at camera rate, and the run's bookkeeping stays bounded in memory.

One small real world (generated orthophoto -> quick pack -> 8 s simulated flight, shared with the reliability
tests through ``reliability_helpers``)."""

from __future__ import annotations

import bisect
import json
import math
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import yaml
from reliability_helpers import WORLD_CACHE, build_world, copy
from typer.testing import CliRunner

import runtime.localize.pipeline as pl
from runtime.cli import app
from runtime.localize.fusion import Baseline, Fusion
from runtime.localize.recorders import OdometryLog
from runtime.localize.sensors import Nearest
from runtime.localize.worker import Durations
from runtime.output import read_trajectory
from runtime.sources import SourceSpec, Stream, mavlink_link, open_source
from runtime.types import FixStatus, VioStatus


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    if "w" not in WORLD_CACHE:
        WORLD_CACHE["w"] = build_world(tmp_path_factory.mktemp("relworld"))
    return WORLD_CACHE["w"]


CONF = pl.PipelineConf(sync_vpr=True, keyframes=pl.KeyframeConf(every_s=0.5))


@pytest.fixture(scope="module")
def full_run(world: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("full") / "run"
    doc = pl.run(CONF, pl.RunInputs(world["pack"], world["flight"], out))
    return out, doc


def _frames(flight: Path) -> list[str]:
    return (flight / "mav0" / "cam0" / "data.csv").read_text().splitlines()


# --- 1. a flight folder through the stream gives what the index-based loop gave ----------------------------------
def test_streamed_vio_equals_the_index_based_vio(world: dict[str, Path], full_run: tuple[Path, dict]) -> None:
    """The poses the pipeline recorded (VIO fed from the time-ordered stream) equal the VIO of
    :func:`runtime.vio.pipeline.run` fed the flight's arrays by index (all IMU, range and baro samples up to
    each frame's timestamp, then the frame), with the configuration the pipeline's odometry uses."""
    from runtime.flight import Flight
    from runtime.vio.pipeline import flight_events
    from runtime.vio.pipeline import run as vio_run

    out, doc = full_run
    assert doc["complete"] and doc["source"]["kind"] == "flight"
    assert doc["counts"]["keyframes_submitted"] >= 4 and doc["counts"]["gap_rows"] == 0
    fl = Flight.open(world["flight"])
    with open_source(flight=world["flight"]) as src:
        vio_conf = pl.VioOdometry(src, CONF).vio.conf
    want = list(vio_run(fl.camera, vio_conf, flight_events(fl, use_range=vio_conf.use_range,
                                                           use_baro=vio_conf.use_baro)))
    with np.load(out / "odometry.npz") as d:
        t, T, status = d["t_ns"], d["T_odom_body"], [VioStatus(str(s)) for s in d["status"]]
    assert t.tolist() == fl.frame_t_ns.tolist()
    assert status == [e.status for e in want]
    np.testing.assert_array_equal(T, np.stack([e.T_odom_body for e in want]))
    assert sum(s is not VioStatus.INITIALISING for s in status) > len(status) // 2  # the VIO did run


def test_stream_loop_fuses_as_the_index_based_loop(world: dict[str, Path], full_run: tuple[Path, dict],
                                                   tmp_path: Path) -> None:
    """Replaying the run's own poses and VPR candidates (``--odometry`` + ``--retrievals``) through the stream
    gives, row for row, what the index-based loop computes with the same fusion: per frame i, the
    candidates captured up to t_i at the odom position interpolated at their capture time, then the frame."""
    from runtime.pack import MapPack

    out, _ = full_run
    replay = tmp_path / "replay"
    doc = pl.run(CONF, pl.RunInputs(world["pack"], world["flight"], replay, out / "retrievals.csv"),
                 odometry=pl.RecordedOdometry(out / "odometry.npz"))
    got = read_trajectory(replay / "trajectory.csv")

    pack = MapPack.open(world["pack"], verify=False)
    e0, n0, e1, n1 = pack.bounds
    fusion = Fusion(CONF.fusion, float(pack.grid.stride_m), np.array([(e0 + e1) / 2, (n0 + n1) / 2]),
                    0.5 * math.hypot(e1 - e0, n1 - n0), Baseline.FULL)
    ext = pl._external_retrievals(out / "retrievals.csv", pack)
    assert len(ext) == doc["counts"]["keyframes_submitted"] >= 4
    with np.load(out / "odometry.npz") as d:
        t_ns, P, vio = d["t_ns"], d["T_odom_body"][:, :3, 3], [VioStatus(str(v)) for v in d["status"]]
    want_en, want_std, want_status, k = [], [], [], 0
    for i, t in enumerate(t_ns.tolist()):
        while k < len(ext) and ext[k][0] <= t:
            te, en, sc = ext[k]
            k += 1
            p = np.array([np.interp(te, t_ns[: i + 1], P[: i + 1, j]) for j in range(3)])
            fusion.on_retrieval(te, p, en, sc)
        st = fusion.on_vio(t, P[i], vio[i])  # recorded poses carry the VIO status, no covariance
        want_en.append(st.en_map)
        want_std.append(np.sqrt(np.diag(st.cov)))
        want_status.append(st.status)
    assert got.t_ns.tolist() == t_ns.tolist() and got.status == want_status
    np.testing.assert_allclose(got.en, np.array(want_en), atol=1e-3)  # the CSV's millimetres
    np.testing.assert_allclose(got.std, np.array(want_std), atol=1e-3)
    assert doc["counts"]["retrievals"] == len(ext)


def test_nearest_sample_as_the_index_based_lookup() -> None:
    """The stream's range/compass lookup for a keyframe picks the sample the index-based replay picked
    (nearest on either side within 1 s, the earlier on a tie), and says when it may pick it: not before a
    later sample could no longer be closer."""

    def old_nearest(ts: list[int], vs: list[float], t: int) -> float | None:
        if not ts:
            return None
        j = bisect.bisect_left(ts, t)
        k = min((c for c in (j - 1, j) if 0 <= c < len(ts)), key=lambda c: abs(ts[c] - t))
        return None if abs(ts[k] - t) > 1_000_000_000 else vs[k]

    rng = np.random.default_rng(5)
    for _ in range(200):
        ts = sorted({int(x) for x in rng.integers(0, 4_000_000_000, rng.integers(0, 12))})
        vs = rng.normal(size=len(ts)).tolist()
        t = int(rng.integers(0, 4_000_000_000))
        nb = Nearest(True, True)
        decided = None
        # the rest of the stream: these samples, and a clock that moves on to 6 s after them
        events = sorted([(x, v) for x, v in zip(ts, vs, strict=True)] + [(int(c), None) for c in
                        rng.integers(0, 6_000_000_000, 30)], key=lambda e: e[0])
        for now, v in events + [(10_000_000_000, None)]:
            if v is not None:
                nb.push(now, v)
            if decided is None and nb.resolved(t, now):
                decided = nb.value(t)
                break
        assert decided == old_nearest(ts, vs, t)
    assert Nearest(False, True).resolved(5, 0) and Nearest(True, False).resolved(5, 0)


# --- 2. a ROS 2 bag streamed: the same run, nothing converted -----------------------------------------------------
def test_bag_streamed_equals_the_flight(world: dict[str, Path], full_run: tuple[Path, dict], tmp_path: Path) -> None:
    from runtime.sources.bagwrite import BagFormat, ImageEncoding, write_bag

    topics = {Stream.CAMERA: "/cam/image_raw", Stream.IMU: "/imu", Stream.RANGE: "/range", Stream.BARO: "/baro",
              Stream.HEADING: "/hdg", Stream.GNSS: "/fix"}
    with open_source(flight=world["flight"], include_ground_truth=True) as src:
        bag = write_bag(tmp_path / "bag", list(src), topics, fmt=BagFormat.ROS2_MCAP,
                        image_encoding=ImageEncoding.RGB8, camera=src.camera)
    # a bag carries no IMU calibration: the flight's noise densities and accelerometer-bias calibration
    imu_yaml = tmp_path / "imu.yaml"
    # (the flight's sensor.yaml, with its accelerometer_bias calibration, serves as the bag's --imu-yaml)
    y = yaml.safe_load((world["flight"] / "mav0" / "imu0" / "sensor.yaml").read_text())
    imu_yaml.write_text(yaml.safe_dump(y))
    spec = SourceSpec(bag=bag, image_topic="/cam/image_raw", imu_topic="/imu", range_topic="/range",
                      baro_topic="/baro", heading_topic="/hdg", gnss_topic="/fix", imu_yaml=imu_yaml,
                      include_ground_truth=True)
    out = tmp_path / "out"
    doc = pl.run(CONF, pl.RunInputs(world["pack"], None, out, source=spec))
    ref = read_trajectory(full_run[0] / "trajectory.csv")
    got = read_trajectory(out / "trajectory.csv")
    assert got.t_ns.tolist() == ref.t_ns.tolist() and got.status == ref.status
    # Range is float32 in a bag: the orthorectified keyframe differs in the last bits, which can move one
    # sub-tile registration by a few decimetres, and the EKF carries that on (measured: 77 % of the 162 rows
    # equal, the rest within 0.34 m, below the registration's own noise floor)
    d = np.linalg.norm(got.en - ref.en, axis=1)
    assert np.median(d) < 1e-3 and d.max() < 0.5, (np.mean(d < 1e-3), d.max())
    # the same keyframes retrieve the same best tiles with the same VLAD scores to 1e-2, and nearly the same
    # candidates. Range is float32 in a bag, so the orthorectified view differs in the last bits: near-equal
    # candidates may swap ranks (VLAD scores measured within 9e-3), and spatial verification, which keeps
    # the best top_k of a longer shortlist, may trade the last of them for one just outside
    ra, rb = (np.loadtxt(d / "retrievals.csv", delimiter=",", skiprows=1) for d in (out, full_run[0]))
    np.testing.assert_array_equal(ra[:, :2], rb[:, :2])
    np.testing.assert_array_equal(ra[ra[:, 1] == 0, 2], rb[rb[:, 1] == 0, 2])
    np.testing.assert_allclose(ra[ra[:, 1] == 0, 3], rb[rb[:, 1] == 0, 3], atol=1e-2)
    for key in np.unique(ra[:, 0]):
        ta, tb = (set(r[r[:, 0] == key, 2].tolist()) for r in (ra, rb))
        assert len(ta & tb) >= 0.8 * len(tb), (key, sorted(ta ^ tb))
    assert doc["source"]["kind"] == "bag" and not (out / "flight").exists()  # streamed, not converted
    # the NavSatFix truth went to OUT/truth (never to the localizer), which eval scores against
    assert doc["flight"]["path"] == str(out / pl.TRUTH_DIR)
    ev = CliRunner().invoke(app, ["eval", str(out), "--no-plots"])
    assert ev.exit_code == 0, ev.output
    ev_ref = CliRunner().invoke(app, ["eval", str(full_run[0]), "--flight", str(world["flight"]), "--no-plots"])
    assert ev_ref.exit_code == 0, ev_ref.output
    a = json.loads((out / "eval.json").read_text())
    b = json.loads((full_run[0] / "eval.json").read_text())
    assert a["ate"]["mean"] == pytest.approx(b["ate"]["mean"], abs=0.1)


# --- 3. camera gaps: rows at camera rate, dead-reckoned, then fixes again -----------------------------------------
def _drop_frames(flight: Path, out: Path, t0_s: float, t1_s: float) -> tuple[Path, list[int], list[int]]:
    """A copy of ``flight`` whose camera delivered nothing between t0 and t1 (the frames are gone from data.csv)."""
    fl = copy(flight, out)
    lines = _frames(fl)
    rows = [ln for ln in lines[1:] if ln.strip()]
    t = [int(r.split(",")[0]) for r in rows]
    keep = [r for r, ti in zip(rows, t, strict=True) if not t0_s <= (ti - t[0]) * 1e-9 < t1_s]
    (fl / "mav0" / "cam0" / "data.csv").write_text("\n".join([lines[0], *keep]) + "\n")
    return fl, t, [int(r.split(",")[0]) for r in keep]


def test_camera_gap_rows_with_recorded_odometry(world: dict[str, Path], full_run: tuple[Path, dict],
                                                tmp_path: Path) -> None:
    """VIO+IP (aligned from the first tracked frame) on recorded poses, with 2 s of the camera missing: the
    rows go on at camera rate with a growing uncertainty (the status stays aligned: the alignment is not in
    doubt), and the gap's uncertainty stays on the rows after it (nothing corrects VIO+IP)."""
    flight, t_all, t_kept = _drop_frames(world["flight"], tmp_path / "gap", 4.5, 6.5)
    with np.load(full_run[0] / "odometry.npz") as d:
        keep = np.isin(d["t_ns"], t_kept)
        np.savez(tmp_path / "odometry.npz", t_ns=d["t_ns"][keep], T_odom_body=d["T_odom_body"][keep],
                 status=d["status"][keep])
    conf = pl.PipelineConf(baseline=Baseline.VIO_IP)
    out = tmp_path / "out"
    doc = pl.run(conf, pl.RunInputs(world["pack"], flight, out),
                 odometry=pl.RecordedOdometry(tmp_path / "odometry.npz"))
    tr = read_trajectory(out / "trajectory.csv")
    assert tr.t_ns.tolist() == t_all  # every 100 ms, through the gap too
    gap = np.array([t not in set(t_kept) for t in t_all])
    c = doc["counts"]
    assert c["gap_rows"] == int(gap.sum()) == 20 and c["camera_gaps"] == 1 and c["camera_frames"] == len(t_kept)
    assert c["longest_camera_gap_s"] == pytest.approx(2.0, abs=1e-6)
    status = np.array([s.value for s in tr.status])
    i0, i1 = int(np.argmax(gap)), len(gap) - int(np.argmax(gap[::-1]))  # first gap row, first row after
    assert status[i0 - 1] == "aligned" and set(status[gap]) == {"aligned"} and status[i1] == "aligned"
    sd = np.hypot(tr.std[:, 0], tr.std[:, 1])
    assert np.all(np.diff(sd[i0 - 1:i1]) > 0)  # grows through the gap
    assert sd[i1] >= sd[i1 - 1] - 1e-3 and sd[-1] >= sd[i1]  # the gap's uncertainty stays (no correction)
    assert np.isfinite(tr.en).all()
    # constant-velocity extrapolation stays within its reported uncertainty of the recorded VIO+IP track
    ref = read_trajectory(_vio_ip_recorded(world, full_run, tmp_path) / "trajectory.csv")
    err = np.linalg.norm(tr.en[gap] - ref.en[gap], axis=1)
    assert np.all(err < 3 * sd[gap]), (err, sd[gap])


def _vio_ip_recorded(world: dict[str, Path], full_run: tuple[Path, dict], tmp_path: Path) -> Path:
    out = tmp_path / "vio_ip_ref"
    pl.run(pl.PipelineConf(baseline=Baseline.VIO_IP), pl.RunInputs(world["pack"], world["flight"], out),
           odometry=pl.RecordedOdometry(full_run[0] / "odometry.npz"))
    return out


def test_camera_gap_rows_from_the_imu_prediction(world: dict[str, Path], full_run: tuple[Path, dict],
                                                  tmp_path: Path) -> None:
    """The real VIO through a 1.5 s camera gap: the rows between the frames are its IMU prediction, within
    the reported uncertainty of what the VIO gave with the frames there (VIO+IP, aligned before the gap)."""
    flight, t_all, t_kept = _drop_frames(world["flight"], tmp_path / "gap", 5.0, 6.5)
    out = tmp_path / "out"
    doc = pl.run(pl.PipelineConf(baseline=Baseline.VIO_IP), pl.RunInputs(world["pack"], flight, out))
    tr = read_trajectory(out / "trajectory.csv")
    assert tr.t_ns.tolist() == t_all and doc["counts"]["gap_rows"] == 15
    gap = ~np.isin(tr.t_ns, t_kept)
    ref = read_trajectory(_vio_ip_recorded(world, full_run, tmp_path) / "trajectory.csv")
    before = (~gap) & (tr.t_ns < tr.t_ns[gap][0]) & np.array([s is FixStatus.ALIGNED for s in tr.status])
    assert before.sum() >= 10  # the VIO tracked and VIO+IP was aligned before the gap
    np.testing.assert_allclose(tr.en[before], ref.en[before], atol=1e-3)  # the same VIO until the gap
    assert set(np.array(tr.status)[gap]) == {FixStatus.ALIGNED}
    sd = np.hypot(tr.std[:, 0], tr.std[:, 1])
    assert np.all(np.diff(sd[gap]) > 0)
    err = np.linalg.norm(tr.en[gap] - ref.en[gap], axis=1)
    assert np.all(err < 3 * sd[gap]), (err, sd[gap])


# --- 4. live sensors: foundloc run on an OpenCV camera (a video file) and a MAVLink IMU on loopback ------------
def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Autopilot(threading.Thread):
    """Sends HEARTBEAT and HIGHRES_IMU at 200 Hz (level, at rest: -g on the FRD z axis) to the runtime."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.conn = mavlink_link.mavutil().mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1,
                                                              source_component=1)
        self.stop = threading.Event()

    def run(self) -> None:
        t0, n = time.monotonic(), 0
        while not self.stop.is_set():
            now = time.monotonic() - t0
            while n < now * 200:  # catch up after a scheduling delay: the stamps stay at 200 Hz
                if n % 200 == 0:
                    self.conn.mav.heartbeat_send(2, 3, 0, 0, 4)
                self.conn.mav.highres_imu_send(int(n * 5000), 0.0, 0.0, -9.81, 0.0, 0.0, 0.0, 0, 0, 0, 1013.0, 0,
                                               0, 20.0, 0x3F)
                n += 1
            time.sleep(0.002)

    def close(self) -> None:
        self.stop.set()
        self.join(timeout=2)
        self.conn.close()


class _GpsReceiver(threading.Thread):
    """The autopilot's side of ``--mavlink``: decodes every GPS_INPUT."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.conn = mavlink_link.mavutil().mavlink_connection("udpin:127.0.0.1:0", source_system=1,
                                                              source_component=1)
        self.port = int(self.conn.port.getsockname()[1])
        self.msgs: list[Any] = []
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            m = self.conn.recv_match(type="GPS_INPUT", blocking=True, timeout=0.1)
            if m is not None:
                self.msgs.append(m)

    def close(self) -> None:
        self.stop.set()
        self.join(timeout=2)
        self.conn.close()


N_LIVE = 40


def _hover_video(world: dict[str, Path], path: Path, n: int) -> Path:
    """A 10 Hz video file of one rendered view of the map (a hovering drone's camera)."""
    first = cv2.imread(str(world["flight"] / "mav0" / "cam0" / "data" / "0.png"))
    assert first is not None
    h, w = first.shape[:2]
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 10.0, (w, h))
    for _ in range(n):
        wr.write(first)
    wr.release()
    return path


def test_foundloc_run_on_live_camera_and_mavlink(world: dict[str, Path], tmp_path: Path) -> None:
    """A hovering drone: a camera (a video file of one rendered view of the map, played at 10 Hz through
    OpenCV) and an autopilot at rest sending HIGHRES_IMU over UDP; the rows go to a GPS_INPUT listener."""
    video = _hover_video(world, tmp_path / "cam.avi", N_LIVE)
    cam_yaml = world["flight"] / "mav0" / "cam0" / "sensor.yaml"
    port = _free_udp_port()
    ap, gps = _Autopilot(port), _GpsReceiver()
    ap.start()
    gps.start()
    out = tmp_path / "live"
    try:
        res = CliRunner().invoke(app, ["run", "--pack", str(world["pack"]), "--live-camera", str(video),
                                       "--mavlink-in", f"udpin:127.0.0.1:{port}", "--camera", str(cam_yaml),
                                       "--mavlink", f"udpout:127.0.0.1:{gps.port}", "--out", str(out),
                                       "--keyframe-every-s", "1", "--quiet"])
        time.sleep(0.3)
    finally:
        ap.close()
        gps.close()
    assert res.exit_code == 0, res.output
    doc = json.loads((out / "run.json").read_text())
    assert doc["complete"] and doc["source"]["kind"] == "live" and doc["source"]["mavlink"].startswith("udpin:")
    c = doc["counts"]
    assert c["camera_frames"] >= N_LIVE - 8  # a loaded machine may drop a few, and says so: every frame the camera
    assert c["camera_frames"] + c["frames_dropped"] == N_LIVE  # gave was localized or counted as dropped
    # ... and the command's own summary says what it skipped, or nothing when it skipped nothing
    assert (f"{c['frames_dropped']} camera frames dropped" in res.output) == (c["frames_dropped"] > 0)
    assert ("fell behind" in res.output) == (c["frames_dropped"] + c["keyframes_dropped"]
                                             + (doc["vio_backend_deferred"] or 0) > 0)
    tr = read_trajectory(out / "trajectory.csv")
    assert len(tr.t_ns) == c["camera_frames"] + c["gap_rows"] and np.all(np.diff(tr.t_ns) > 0)
    assert abs(tr.t_ns[-1] * 1e-9 - time.time()) < 60  # host clock stamps
    assert np.isfinite(tr.en).all() and (tr.std > 0).all()
    with np.load(out / "odometry.npz") as d:  # the VIO ran on the MAVLink IMU
        assert len(d["t_ns"]) == c["camera_frames"]
    assert c["keyframes_submitted"] >= 1
    # the autopilot got GPS_INPUT for the rows: no fix (the kidnapped start never aligned on 2.5 s)
    assert gps.msgs and all(m.fix_type == 1 for m in gps.msgs)


def test_live_run_stops_cleanly_on_sigterm_and_a_restart_keeps_the_previous_run(world: dict[str, Path],
                                                                                 tmp_path: Path) -> None:
    """``systemctl stop`` on the drone: SIGTERM ends the live run with complete outputs (``run.json``
    complete and ``interrupted``, every row whole, ``odometry.npz``); a restart keeps the earlier run."""
    video = _hover_video(world, tmp_path / "cam.avi", 600)  # a minute: longer than the test waits
    out = tmp_path / "run"
    out.mkdir()
    (out / "trajectory.csv").write_text("the flight before the restart\n")
    port = _free_udp_port()
    ap = _Autopilot(port)
    ap.start()
    cam_yaml = world["flight"] / "mav0" / "cam0" / "sensor.yaml"
    cmd = [sys.executable, "-m", "runtime.cli", "run", "--pack", str(world["pack"]), "--live-camera", str(video),
           "--mavlink-in", f"udpin:127.0.0.1:{port}", "--camera", str(cam_yaml), "--out", str(out), "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 180
        csv = out / "trajectory.csv"
        while time.monotonic() < deadline and proc.poll() is None:
            if csv.is_file() and csv.read_text().count("\n") > 15:
                break
            time.sleep(0.2)
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        ap.close()
    assert proc.returncode == 0, err
    doc = json.loads((out / "run.json").read_text())
    assert doc["complete"] and doc["interrupted"] and doc["counts"]["camera_frames"] < 600
    tr = read_trajectory(out / "trajectory.csv")
    lines = (out / "trajectory.csv").read_text().splitlines()
    assert len(tr.t_ns) == len(lines) - 1 == doc["counts"]["camera_frames"] + doc["counts"]["gap_rows"]
    with np.load(out / "odometry.npz") as d:
        assert len(d["t_ns"]) == doc["counts"]["camera_frames"]
    kept = [p for p in tmp_path.iterdir() if p.name.startswith("run.")]
    assert len(kept) == 1 and (kept[0] / "trajectory.csv").read_text() == "the flight before the restart\n"


def test_live_options_errors(world: dict[str, Path], tmp_path: Path) -> None:
    def run(*args: str) -> Any:
        return CliRunner().invoke(app, ["run", "--pack", str(world["pack"]), "--out", str(tmp_path / "o"), *args])

    cam = str(world["flight"] / "mav0" / "cam0" / "sensor.yaml")
    res = run("--live-camera", "0", "--camera", cam)
    assert res.exit_code == 2 and "--mavlink-in" in res.output
    res = run("--live-camera", "0", "--mavlink-in", "udpin:127.0.0.1:14550")
    assert res.exit_code == 2 and "--camera" in res.output
    res = run("--live-camera", "0", "--flight", str(world["flight"]), "--mavlink-in", "udpin:127.0.0.1:1")
    assert res.exit_code == 2 and "--flight" in res.output and "--live-camera" in res.output
    res = run("--flight", str(world["flight"]), "--mavlink-in", "udpin:127.0.0.1:1")
    assert res.exit_code == 2 and "--mavlink-in" in res.output
    res = run("--live-camera", str(tmp_path / "nope.avi"), "--mavlink-in", "udpin:127.0.0.1:1", "--camera", cam)
    assert res.exit_code == 2 and "cannot open camera" in res.output


# --- 5. bounded bookkeeping ------------------------------------------------------------------------------------
def test_odometry_log_streams_chunks_into_the_npz(tmp_path: Path) -> None:
    log = OdometryLog(tmp_path, chunk=3)
    rng = np.random.default_rng(0)
    T = rng.normal(size=(10, 4, 4))
    st = [list(VioStatus)[i % 4] for i in range(10)]
    for i in range(10):
        log.add(1000 + i, T[i], st[i])
    assert len(log._t) < 3  # at most one chunk in memory
    log.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["odometry.npz"]
    odo = pl.RecordedOdometry(tmp_path / "odometry.npz")
    assert odo.t_ns.tolist() == list(range(1000, 1010)) and odo.status == st
    np.testing.assert_array_equal(odo.T, T)


def test_latency_histogram_percentiles() -> None:
    rng = np.random.default_rng(1)
    v = rng.lognormal(-4.0, 1.0, 20000)
    s = Durations()
    for x in v:
        s.add(float(x))
    summ = s.summary()
    assert summ["n"] == len(v) and summ["max_ms"] == pytest.approx(v.max() * 1e3)
    assert summ["mean_ms"] == pytest.approx(v.mean() * 1e3)
    for q in (50, 90, 99):
        assert summ[f"p{q}_ms"] == pytest.approx(np.percentile(v, q) * 1e3, rel=0.015)
    assert s.counts.nbytes < 20_000  # the same memory whatever the flight's length


def test_odometry_log_disk_full_leaves_no_partial_files(tmp_path: Path) -> None:
    """A failed side write abandons odometry.npz (counted) and leaves no partial files."""
    log = OdometryLog(tmp_path, chunk=1)

    class Full:
        def write(self, b: bytes) -> int:
            raise OSError(28, "No space left on device")

        def close(self) -> None:
            pass

    assert log._files is not None
    log._files["T"] = Full()
    log.add(1, np.eye(4), VioStatus.TRACKING)
    log.close()
    assert log.errors == 1 and "No space" in (log.last_error or "")
    assert list(tmp_path.iterdir()) == []
