"""The localization loop through its public API: the fusion owning the camera-gap covariance and the query
heading (pure, synthetic streams); the frame loop's event methods on a real flight and pack; the run
configuration (presets, ``--conf FILE``, options) written whole into ``run.json``, from which
``foundloc run --conf OUT/run.json`` repeats the run row for row.

The world (generated orthophoto -> quick pack -> 8 s simulated flight) is the reliability tests' one, built
once per session (``reliability_helpers``)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from reliability_helpers import WORLD_CACHE, build_world
from test_localize_fusion import STRIDE, _candidates, _scenario
from typer.testing import CliRunner

from runtime.cli import app
from runtime.localize.fusion import Baseline, Fusion, FusionConf, HeadingSource
from runtime.types import FixStatus


# --- the fusion: camera gaps and the query heading (no I/O) ---------------------------------------------------
def _aligned_pair(n: int = 700) -> tuple[Fusion, Fusion, Any, Any, Any, int]:
    """Two fusions fed the same kidnapped-start stream until the first is aligned; the frame index reached."""
    t, truth, p_odom = _scenario(1, n_frames=n)
    rng = np.random.default_rng(7)
    pair = (Fusion(FusionConf(), STRIDE, truth[0], 1000.0), Fusion(FusionConf(), STRIDE, truth[0], 1000.0))
    for i in range(n):
        for f in pair:
            f.on_vio(int(t[i] * 1e9), p_odom[i])
        if i % 25 == 0 and i >= 5:
            cand = _candidates(rng, truth[i - 5])
            for f in pair:
                f.on_retrieval(int(t[i - 5] * 1e9), p_odom[i - 5], cand)
        if pair[0].status is FixStatus.ALIGNED and i % 25 == 10:
            return pair[0], pair[1], t, truth, p_odom, i
    raise AssertionError("the synthetic stream never aligned")


def test_fusion_owns_the_camera_gap_covariance() -> None:
    """Rows of a camera gap carry the fused covariance plus the prediction's variance; the variance stays on
    the rows after the gap until the fusion accepts a correction, then the fused covariance holds again."""
    gap, twin, t, truth, p_odom, i0 = _aligned_pair()
    var = 0.0
    for k in range(1, 11):  # 1 s without frames; the twin gets the same positions as ordinary frames
        i = i0 + k
        var = 0.5 * k
        a = gap.on_camera_gap(int(t[i] * 1e9), p_odom[i], var, int(k * 1e8))
        b = twin.on_vio(int(t[i] * 1e9), p_odom[i])
        assert gap.in_camera_gap and a.status is b.status is FixStatus.ALIGNED
        np.testing.assert_allclose(a.cov, b.cov + var * np.eye(2), atol=1e-9)
        np.testing.assert_allclose(a.en_map, b.en_map)
    assert gap.counts.camera_gaps == 1 and gap.counts.gap_rows == 10
    assert gap.counts.longest_camera_gap_ns == int(1e9)
    rng = np.random.default_rng(3)
    corrected_at = None
    for i in range(i0 + 11, len(t)):
        a, b = gap.on_vio(int(t[i] * 1e9), p_odom[i]), twin.on_vio(int(t[i] * 1e9), p_odom[i])
        assert not gap.in_camera_gap
        extra = float(a.cov[0, 0] - b.cov[0, 0])
        if corrected_at is None:
            assert extra == pytest.approx(var, abs=1e-9)  # the gap's drift is not corrected yet
        else:
            assert extra == pytest.approx(0.0, abs=1e-9)
            break
        if i % 25 == 0:
            before = gap.counts.updates["instant"]
            cand = _candidates(rng, truth[i - 5], n_false=0)
            for f in (gap, twin):
                f.on_retrieval(int(t[i - 5] * 1e9), p_odom[i - 5], cand)
            if gap.counts.updates["instant"] > before:
                corrected_at = i
    assert corrected_at is not None


def test_map_accuracy_is_reported_never_filtered() -> None:
    """A map's own accuracy enters the reported covariance (and so the HPL and GPS_INPUT) in full, on every
    row, however many fixes there are; the filter itself, and so the position, is that of a map declared
    exact."""
    t, truth, p_odom = _scenario(1, n_frames=700)
    rng = np.random.default_rng(7)
    exact, mapped = Fusion(FusionConf(), STRIDE, truth[0], 1000.0), \
        Fusion(FusionConf(map_accuracy_m=2.5), STRIDE, truth[0], 1000.0)
    aligned = 0
    for i in range(len(t)):
        a, b = exact.on_vio(int(t[i] * 1e9), p_odom[i]), mapped.on_vio(int(t[i] * 1e9), p_odom[i])
        np.testing.assert_allclose(b.en_map, a.en_map)
        np.testing.assert_allclose(b.cov, a.cov + 2.5**2 * np.eye(2), atol=1e-9)
        assert a.hpl_m is not None and b.hpl_m is not None and b.hpl_m > a.hpl_m
        aligned += a.status is FixStatus.ALIGNED
        if i % 25 == 0 and i >= 5:
            cand = _candidates(rng, truth[i - 5])
            for f in (exact, mapped):
                f.on_retrieval(int(t[i - 5] * 1e9), p_odom[i - 5], cand)
    assert aligned > 100 and float(np.sqrt(b.cov[0, 0])) >= 2.5


def test_query_heading_alignment_first_then_registration() -> None:
    f = Fusion(FusionConf(), STRIDE, np.zeros(2), 1000.0)
    assert f.query_heading(0.2) == (None, None)
    f.on_registration_heading(1.0)
    yaw, src = f.query_heading(0.2)
    assert src is HeadingSource.REGISTRATION and yaw == pytest.approx(1.2)
    assert f.query_heading(0.2, registration=False) == (None, None)
    aligned, *_ = _aligned_pair()
    aligned.on_registration_heading(5.0)  # once anchored the alignment's heading wins
    assert aligned.alignment is not None
    yaw, src = aligned.query_heading(0.2)
    assert src is HeadingSource.ALIGNMENT and yaw == pytest.approx(aligned.alignment.yaw + 0.2)


# --- the frame loop on a real flight ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    if "w" not in WORLD_CACHE:
        WORLD_CACHE["w"] = build_world(tmp_path_factory.mktemp("relworld"))
    return WORLD_CACHE["w"]


def _cli(*args: object) -> Any:
    return CliRunner().invoke(app, ["run", *[str(a) for a in args]])


@pytest.fixture(scope="module")
def first_run(world: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run with the VIO and VPR, configured by options away from the defaults."""
    out = tmp_path_factory.mktemp("loop") / "first"
    res = _cli("--pack", world["pack"], "--flight", world["flight"], "--out", out, "--sync-vpr", "-k", 6,
               "--keyframe-every-s", 0.5, "--quiet")
    assert res.exit_code == 0, res.output
    return out


def test_frame_loop_events(world: dict[str, Path], first_run: Path, tmp_path: Path) -> None:
    """Frames, sensor samples, a camera gap and a query result, each through its event method."""
    from runtime.flight import Flight
    from runtime.localize.conf import PipelineConf
    from runtime.localize.loop import FrameLoop, MapGeometry
    from runtime.localize.odometry import RecordedOdometry
    from runtime.localize.query import QueryJob, QueryResult, RegistrationOutcome
    from runtime.localize.recorders import OdometryLog, RetrievalLog
    from runtime.localize.worker import Done
    from runtime.output import TrajectoryWriter, read_trajectory
    from runtime.pack import MapPack
    from runtime.sources import CameraFrame, ImuSample, SourceSpec

    fl = Flight.open(world["flight"])
    t_frames = [int(x) for x in fl.frame_t_ns]
    gap = [t for t in t_frames if 3.0 <= (t - t_frames[0]) * 1e-9 < 4.0]  # these frames never come
    with np.load(first_run / "odometry.npz") as d:
        keep = ~np.isin(d["t_ns"], gap)
        np.savez(tmp_path / "odometry.npz", t_ns=d["t_ns"][keep], T_odom_body=d["T_odom_body"][keep],
                 status=d["status"][keep])
    pack = MapPack.open(world["pack"], verify=False)
    e0, n0, e1, n1 = pack.bounds
    out = tmp_path / "out"
    out.mkdir()
    loop_out = TrajectoryWriter(out)
    loop = FrameLoop(PipelineConf(), geometry=MapGeometry(40.0, np.array([(e0 + e1) / 2, (n0 + n1) / 2]), 300.0),
                     odometry=RecordedOdometry(tmp_path / "odometry.npz"), worker=None, external=[],
                     writer=loop_out, sinks=[], odometry_log=OdometryLog(out), retrieval_log=RetrievalLog(out, True),
                     truth=None, truth_flight=fl, pack=pack, live=False, has_range=False, has_heading=False,
                     say=lambda s: None, n_known=None)
    source = SourceSpec(flight=world["flight"]).open(decode_images=False)
    gap_seen = False
    with loop_out:
        for s in source:
            if isinstance(s, CameraFrame):
                if s.t_ns in gap:
                    continue
                loop.on_frame(s)
                assert loop.state.pending and loop.state.pending[-1].t_ns == s.t_ns  # waits for its completion
            else:
                loop.on_sample(s)
            loop.on_pending(s.t_ns)
            assert not loop.state.pending  # no range/compass in this loop: every frame completes at once
            if isinstance(s, ImuSample):
                loop.on_camera_gap(s.t_ns)
                fusion = loop.state.fusion
                gap_seen |= fusion is not None and fusion.in_camera_gap
        source.close()
        fusion = loop.state.fusion
        assert fusion is not None and gap_seen and not fusion.in_camera_gap
        # a registered query result: fused, counted, logged, and its heading handed to the fusion
        t = t_frames[10]
        job = QueryJob(t, 10, np.zeros((1, 1, 3), np.uint8), np.eye(3), np.zeros(3), 60.0, None, None)
        reg = RegistrationOutcome(True, None, 50, 2.0, np.array([(e0 + e1) / 2, (n0 + n1) / 2]), np.eye(2))
        res = QueryResult(np.array([0, 1]), np.array([0.9, 0.5]), np.stack([pack.tiles.en[0], pack.tiles.en[1]]),
                          HeadingSource.COMPASS, 0.5, 60.0, None, reg)
        loop.on_query_results([Done(job, res, None, 0.01)])
        loop.retrieval_log.close()
    assert loop.state.n_registered == 1 and loop.state.heading_sources == {"compass": 1}
    assert fusion.registration_yaw_map_odom == pytest.approx(0.5 - np.radians(2.0))
    assert fusion.counts.retrievals == 1
    assert (out / "retrievals.csv").read_text().count("\n") == 3
    tr = read_trajectory(out / "trajectory.csv")
    assert tr.t_ns.tolist() == t_frames  # a row at every camera time, through the gap too
    assert fusion.counts.gap_rows == len(gap) and fusion.counts.camera_gaps == 1
    sd = np.hypot(tr.std[:, 0], tr.std[:, 1])
    in_gap = np.isin(tr.t_ns, gap)
    # the prediction's uncertainty grows through the gap (on top of the dead-reckoning std, written to 1 mm)
    assert np.all(np.diff(sd[in_gap]) >= 0) and sd[in_gap][-1] > sd[in_gap][0]


def test_run_reports_the_packs_map_accuracy(world: dict[str, Path], first_run: Path, tmp_path: Path) -> None:
    """A pack that declares its map's accuracy: the run records the value it used in ``run.json`` and every
    row's std covers it; ``pipeline.fusion.map_accuracy_m`` overrides the pack's."""
    from mapbuild.build import declare_map_accuracy
    from runtime.output import read_trajectory

    pack = tmp_path / "declared.fpack"
    shutil.copytree(world["pack"], pack)
    declare_map_accuracy(pack, 3.0)
    odo = first_run / "odometry.npz"
    for conf, want in ((None, 3.0), ({"pipeline": {"fusion": {"map_accuracy_m": 0.5}}}, 0.5)):
        out = tmp_path / f"run-{want}"
        extra: list[object] = []
        if conf is not None:
            (tmp_path / "conf.yaml").write_text(yaml.safe_dump(conf))
            extra = ["--conf", tmp_path / "conf.yaml"]
        res = _cli("--pack", pack, "--flight", world["flight"], "--out", out, "--odometry", odo, "--quiet", *extra)
        assert res.exit_code == 0, res.output
        doc = json.loads((out / "run.json").read_text())
        assert doc["config"]["pipeline"]["fusion"]["map_accuracy_m"] == want
        tr = read_trajectory(out / "trajectory.csv")
        assert np.all(tr.std >= want - 1e-3)
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump({"pipeline": {"fusion": {"map_accuracy_m": -1.0}}}))
    res = _cli("--pack", pack, "--flight", world["flight"], "--out", tmp_path / "bad", "--conf",
               tmp_path / "bad.yaml", "--quiet")
    assert res.exit_code == 2 and "pipeline.fusion.map_accuracy_m" in res.output
    assert not (tmp_path / "bad" / "trajectory.csv").exists()


# --- the run configuration --------------------------------------------------------------------------------------
def test_run_json_holds_the_whole_configuration(world: dict[str, Path], first_run: Path) -> None:
    from runtime.flight import Flight

    doc = json.loads((first_run / "run.json").read_text())
    conf = doc["config"]
    assert set(conf) == {"pipeline", "vio", "vpr"}
    assert conf["pipeline"]["top_k"] == 6 and conf["pipeline"]["sync_vpr"] is True
    assert conf["pipeline"]["keyframes"]["every_s"] == 0.5
    # the VIO's configuration as the VIO ran: with the flight's IMU noise (inflated, floored)
    imu, noise = conf["vio"]["imu"], Flight.open(world["flight"]).imu.noise
    k = imu["noise_inflation"]
    assert imu["gyro_noise"] == pytest.approx(max(k * noise.gyroscope_noise_density, imu["min_gyro_noise"]))
    assert imu["acc_walk"] == pytest.approx(max(k * noise.accelerometer_random_walk, imu["min_acc_walk"]))


def test_conf_run_json_repeats_the_run(world: dict[str, Path], first_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "again"
    res = _cli("--conf", first_run / "run.json", "--pack", world["pack"], "--flight", world["flight"], "--out", out,
               "--quiet")
    assert res.exit_code == 0, res.output
    assert (out / "trajectory.csv").read_text() == (first_run / "trajectory.csv").read_text()
    a, b = (json.loads((d / "run.json").read_text()) for d in (first_run, out))
    assert a["config"] == b["config"] and a["counts"] == b["counts"]


def test_a_paced_run_defers_busy_vio_keyframes_and_a_replay_waits(world: dict[str, Path], first_run: Path,
                                                                    tmp_path: Path) -> None:
    """``vio.backend.when_busy`` auto: paced (or live) the VIO defers a keyframe while its back end is busy, a replay
    as fast as possible waits (its output independent of the machine); run.json records the policy used."""
    from runtime.errors import ConfigError
    from runtime.localize.conf import resolve_run_conf, resolve_when_busy
    from runtime.vio.conf import WhenBusy

    out = tmp_path / "paced"
    res = _cli("--pack", world["pack"], "--flight", world["flight"], "--out", out, "--realtime", "--speed", 2,
               "--quiet")
    assert res.exit_code == 0, res.output
    paced, fast = (json.loads((d / "run.json").read_text()) for d in (out, first_run))
    assert paced["config"]["vio"]["backend"]["when_busy"] == "defer"
    assert fast["config"]["vio"]["backend"]["when_busy"] == "wait" and fast["vio_backend_deferred"] == 0
    assert paced["config_requested"]["vio"]["backend"]["when_busy"] == "auto"  # what a rerun compares
    assert isinstance(paced["vio_backend_deferred"], int) and paced["counts"]["frames"] > 0
    # the summary says when the run skipped work to keep its frames on time (a timing of this machine)
    assert ("fell behind" in res.output) == bool(paced["counts"]["keyframes_dropped"] or paced["vio_backend_deferred"])
    rc = resolve_run_conf({"vio": {"backend": {"when_busy": "wait"}}})
    assert resolve_when_busy(rc.vio, paced=True).backend.when_busy is WhenBusy.WAIT  # a policy asked for is kept
    with pytest.raises(ConfigError, match="vio.backend.defer_max_s"):
        resolve_run_conf({"vio": {"backend": {"defer_max_s": -0.1}}})


def test_conf_file_layers_and_option_errors(world: dict[str, Path], first_run: Path, tmp_path: Path) -> None:
    """Presets, then the file, then the options given; errors name the option, or the file's setting."""
    f = tmp_path / "run.yaml"
    f.write_text(yaml.safe_dump({"pipeline": {"top_k": 3, "keyframes": {"every_m": 7.0}, "baseline": "nf"},
                                 "vio": {"frontend": {"max_features": 150}}, "vpr": {"exact_index": True}}))
    replay = ["--pack", world["pack"], "--flight", world["flight"], "--retrievals", first_run / "retrievals.csv",
              "--odometry", first_run / "odometry.npz", "--quiet"]
    out = tmp_path / "layered"
    res = _cli("--conf", f, "-k", 4, "--out", out, *replay)
    assert res.exit_code == 0, res.output
    conf = json.loads((out / "run.json").read_text())["config_requested"]
    assert conf["pipeline"]["top_k"] == 4 and conf["pipeline"]["keyframes"] == {"every_m": 7.0, "every_s": 4.0,
                                                                                "min_interval_s": 1.0}
    assert conf["pipeline"]["baseline"] == Baseline.NF.value and conf["vpr"]["exact_index"] is True
    assert conf["vio"]["frontend"]["max_features"] == 150
    res = _cli("--conf", f, "--vio-preset", "realtime", "--out", tmp_path / "preset", *replay)
    assert res.exit_code == 0, res.output
    vio = json.loads((tmp_path / "preset" / "run.json").read_text())["config_requested"]["vio"]
    from runtime.config import resolve, to_dict
    from runtime.localize.conf import RUN_VIO
    from runtime.vio.conf import PRESETS, VioConf

    # another preset given: the file's VIO settings were its own (the run's placement of the back end stays)
    assert vio == to_dict(resolve(VioConf, PRESETS["realtime"], RUN_VIO))
    assert vio["backend"]["placement"] == "process" and vio["backend"]["landmark_window"] == "oldest-keyframe"
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"pipeline": {"top_kk": 3}}))
    res = _cli("--conf", bad, "--out", tmp_path / "x", *replay)
    assert res.exit_code == 2 and "pipeline.top_kk" in res.output and "top_k" in res.output
    res = _cli("--speed", 0, "--out", tmp_path / "x", *replay)
    assert res.exit_code == 2 and "--speed" in res.output and "pipeline" not in res.output
    res = _cli("--vio-preset", "nope", "--out", tmp_path / "x", *replay)
    assert res.exit_code == 2 and "--vio-preset" in res.output and "default" in res.output
    res = _cli("--conf", tmp_path / "missing.yaml", "--out", tmp_path / "x", *replay)
    assert res.exit_code == 2 and "--conf" in res.output


def test_imu_prediction_api(world: dict[str, Path]) -> None:
    """``runtime.vio.predict``: nothing before the VIO starts; then a finite pose whose covariance grows with
    the time since the last frame, the same whether the integration was extended piece by piece or redone."""
    from runtime.localize.conf import PipelineConf
    from runtime.localize.odometry import VioOdometry
    from runtime.sources import CameraFrame, SourceSpec
    from runtime.types import VioStatus
    from runtime.vio.predict import ImuPredictor

    source = SourceSpec(flight=world["flight"]).open(decode_images=True)
    odo = VioOdometry(source, PipelineConf())
    assert odo.vio.keyframe_state is None and ImuPredictor(odo.vio).predict(10**18) is None
    n, tracked, t_last = 0, 0, 0
    stream = iter(source)
    for s in stream:
        if isinstance(s, CameraFrame):
            _, status = odo.frame(n, s.t_ns, s.image)
            n, t_last = n + 1, s.t_ns
            tracked += status is VioStatus.TRACKING
            if tracked >= 10:
                break
        else:
            odo.feed(s)
    assert tracked >= 10 and odo.vio.keyframe_state is not None
    for s in stream:  # one more second of IMU, no frames
        if not isinstance(s, CameraFrame):
            odo.feed(s)
        if s.t_ns > t_last + 1_000_000_000:
            break
    source.close()
    pred = ImuPredictor(odo.vio)
    steps = [pred.predict(t_last + k * 100_000_000) for k in range(1, 9)]
    assert all(p is not None and np.isfinite(p.T_odom_body).all() for p in steps)
    var = [float(np.trace(p.cov_p_odom)) for p in steps if p is not None]
    assert np.all(np.diff(var) > 0)
    pred.reset()
    fresh = pred.predict(t_last + 800_000_000)
    assert fresh is not None and steps[-1] is not None
    np.testing.assert_allclose(fresh.T_odom_body, steps[-1].T_odom_body, atol=1e-6)
