"""``foundloc run`` integration: pack choice among installed packs (``--packs``), onboard-slimmed packs,
the registration heading fed back into the next queries, and ROS bag replay (``--bag``).

One small world per module: two generated 400 m maps 2 km apart, their packs (weights-free quick preset),
installed with ``foundloc pack install``, and a 20 s simulated flight over the first (about 40 s to build).
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from runtime.cli import app
from runtime.output import read_trajectory

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    from mapbuild.build import run as build
    from mapbuild.simulate import Pattern
    from mapbuild.simulate import run as simulate
    from mapbuild.synthmap import SynthMapConf
    from mapbuild.synthmap import run as synth

    d = tmp_path_factory.mktemp("integ")
    w: dict[str, Path] = {"dir": d, "packs": d / "packs"}
    for name, seed, origin in (("a", 3, (500000.0, 5300000.0)), ("b", 11, (502000.0, 5300000.0))):
        ortho = synth(SynthMapConf(size_m=400.0, seed=seed, origin=origin), d / f"{name}.tif")
        w[f"ortho_{name}"] = Path(ortho)
        w[f"pack_{name}"] = Path(build([ortho], d / f"{name}.fpack", tile_preset="quick", quiet=True))
        res = CliRunner().invoke(app, ["pack", "install", str(w[f"pack_{name}"]), "--dir", str(w["packs"])])
        assert res.exit_code == 0, res.output
    w["flight"] = Path(simulate({"trajectory": {"pattern": Pattern.EIGHT, "altitude_m": 60.0, "speed_mps": 6.0,
                                                "duration_s": 20.0, "length_m": 200.0},
                                 "camera": {"rate_hz": 10.0, "width": 160, "height": 128}, "seed": 4},
                                w["ortho_a"], d / "flight"))
    return w


def _run(*args: Any) -> Any:
    return CliRunner().invoke(app, ["run", *[str(a) for a in args]])


def _doc(out: Path) -> dict[str, Any]:
    return json.loads((out / "run.json").read_text())


def _pack_id(pack: Path) -> str:
    from runtime.pack import MapPack

    return MapPack.open(pack, verify=False).pack_id


def _centre_latlon(pack: Path) -> tuple[float, float]:
    from runtime.pack import MapPack

    lon0, lat0, lon1, lat1 = MapPack.open(pack, verify=False).bounds_wgs84
    return (lat0 + lat1) / 2, (lon0 + lon1) / 2


@pytest.fixture(scope="module")
def kidnapped(world: dict[str, Path]) -> tuple[Path, Any]:
    out = world["dir"] / "kidnapped"
    res = _run("--packs", world["packs"], "--flight", world["flight"], "--out", out, "--probe-s", 20)
    assert res.exit_code == 0, res.output
    return out, res


# --- 1. --packs -----------------------------------------------------------------------------------------------
def test_packs_kidnapped_tries_each_and_uses_the_covering_one(world: dict[str, Path],
                                                              kidnapped: tuple[Path, Any]) -> None:
    out, res = kidnapped
    doc = _doc(out)
    sel = doc["pack_selection"]
    assert sel["method"] == "probe" and len(sel["candidates"]) == 2 and len(sel["probes"]) == 2
    assert Path(sel["chosen"]).name == "a.fpack" and doc["pack"]["pack_id"] == _pack_id(world["pack_a"])
    by_name = {Path(p["pack"]).name: p for p in sel["probes"]}
    # The other pack (a different generated map 2 km away) must never anchor the track: that would be a false
    # fix. Whether the flight's own map gets a trusted alignment within this 20 s, 160x128 flight sits at the
    # edge of what the alignment needs (the first fix comes at about 20 s), so the property asserted is that
    # the probe ranks it strictly above the other on the evidence it has (alignment, registrations, scores).
    from runtime.localize.pack_choice import _rank

    assert by_name["b.fpack"]["trusted_alignments"] == 0
    assert _rank(by_name["a.fpack"]) > _rank(by_name["b.fpack"])
    assert by_name["a.fpack"]["registered"] > by_name["b.fpack"]["registered"] or \
        by_name["a.fpack"]["trusted_alignments"] > 0
    assert "pack: a.fpack (chosen by probe among 2" in res.output
    assert doc["complete"] and doc["counts"]["frames"] == len(read_trajectory(out / "trajectory.csv").t_ns)


def test_packs_with_prior_picks_the_covering_pack_without_probing(world: dict[str, Path]) -> None:
    for name in ("a", "b"):
        lat, lon = _centre_latlon(world[f"pack_{name}"])
        out = world["dir"] / f"prior_{name}"
        res = _run("--packs", world["packs"], "--prior-lat", lat, "--prior-lon", lon, "--flight", world["flight"],
                   "--out", out, "--max-frames", 3, "--quiet")
        assert res.exit_code == 0, res.output
        doc = _doc(out)
        assert doc["pack_selection"]["method"] == "prior" and "probes" not in doc["pack_selection"]
        assert doc["pack"]["pack_id"] == _pack_id(world[f"pack_{name}"])
        assert not (out / "probe").exists()


def test_pack_and_packs_are_exclusive_and_errors_name_the_options(world: dict[str, Path]) -> None:
    out = world["dir"] / "bad"
    res = _run("--pack", world["pack_a"], "--packs", world["packs"], "--flight", world["flight"], "--out", out)
    assert res.exit_code == 2 and "--pack" in res.output and "--packs" in res.output
    res = _run("--pack", world["pack_a"], "--prior-lat", 47.8, "--prior-lon", 15.0, "--flight", world["flight"],
               "--out", out)
    assert res.exit_code == 2 and "--prior-lat" in res.output
    res = _run("--packs", world["packs"], "--prior-lat", 47.8, "--flight", world["flight"], "--out", out)
    assert res.exit_code == 2 and "--prior-lon" in res.output
    res = _run("--flight", world["flight"], "--out", out)
    assert res.exit_code == 2 and "--pack" in res.output
    empty = world["dir"] / "no_packs"
    empty.mkdir()
    res = _run("--packs", empty, "--flight", world["flight"], "--out", out)
    assert res.exit_code == 2 and "no map packs installed" in res.output


# --- 2. onboard-slimmed packs -----------------------------------------------------------------------------------
def test_onboard_slimmed_pack_runs_without_registration(world: dict[str, Path], kidnapped: tuple[Path, Any]) -> None:
    from mapbuild.cli import app as mapbuild_app

    d = world["dir"]
    res = CliRunner().invoke(mapbuild_app, ["export", str(world["pack_a"]), str(d / "a_onboard.tar"), "--onboard"])
    assert res.exit_code == 0, res.output
    res = CliRunner().invoke(app, ["pack", "install", str(d / "a_onboard.tar"), "--dir", str(d / "slim")])
    assert res.exit_code == 0, res.output
    from runtime.pack import MapPack

    slim = d / "slim" / "a.fpack"
    assert not MapPack.open(slim, verify=False).has_array("tiles/images")
    out = d / "slim_run"
    res = _run("--pack", slim, "--flight", world["flight"], "--out", out, "--odometry",
               kidnapped[0] / "odometry.npz", "--quiet")
    assert res.exit_code == 0, res.output
    c = _doc(out)["counts"]
    assert any("registration skipped" in n and "tiles/images" in n for n in _doc(out)["notes"])
    assert c["retrievals"] >= 3 and c["vpr_failures"] == 0 and c["registered"] == 0
    full = _doc(kidnapped[0])
    assert full["counts"]["registered"] >= 1 and full["notes"] == []  # the full pack does register


# --- 3. registration heading feedback ---------------------------------------------------------------------------
def test_registration_heading_orients_the_next_queries(world: dict[str, Path], kidnapped: tuple[Path, Any],
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """With a compass 12 deg off and before the track is anchored, the first keyframe is orthorectified with
    the compass heading; once a registration is accepted, the next keyframes use its heading, which is close
    to the true one (without the feedback they keep the compass error)."""
    from runtime.flight import Flight
    from runtime.localize import pipeline as pl
    from runtime.localize.fusion import HeadingSource
    from runtime.localize.vio_ip import initial_pose_from_truth
    from runtime.pack import MapPack

    flight = world["dir"] / "flight_bad_compass"
    shutil.copytree(world["flight"], flight)
    csv = flight / "mav0" / "heading0" / "data.csv"
    lines = csv.read_text().splitlines()
    csv.write_text("\n".join([lines[0]] + [f"{t},{(float(h) + 12.0) % 360.0:.6f}"
                                          for t, h in (line.split(",") for line in lines[1:])]) + "\n")
    jobs: list[Any] = []
    real = pl.make_query

    def recording(pack: Any, fl: Any, conf: Any) -> Any:
        q = real(pack, fl, conf)

        def query(job: Any) -> Any:
            r = q(job)
            jobs.append((job, r.yaw_map_body))
            return r

        return query

    monkeypatch.setattr(pl, "make_query", recording)
    odo = pl.RecordedOdometry(kidnapped[0] / "odometry.npz")
    fl = Flight.open(flight)
    pack = MapPack.open(world["pack_a"], verify=False)

    def errors_deg(source: HeadingSource) -> list[float]:
        out = []
        for job, yaw in jobs:
            if (job.yaw_map_body is not None and job.heading_source is source) or \
                    (source is HeadingSource.COMPASS and job.yaw_map_body is None):
                d = yaw - initial_pose_from_truth(fl, pack, job.t_ns)[1]
                out.append(abs(math.degrees(math.atan2(math.sin(d), math.cos(d)))))
        return out

    srcs = {}
    for feedback in (True, False):
        jobs.clear()
        conf = pl.PipelineConf(sync_vpr=True, registration_heading=feedback)
        doc = pl.run(conf, pl.RunInputs(world["pack_a"], flight, world["dir"] / f"head_{feedback}"), odometry=odo)
        srcs[feedback] = doc["counts"]["heading_sources"]
        if feedback:
            fed, compass_fed = errors_deg(HeadingSource.REGISTRATION), errors_deg(HeadingSource.COMPASS)
        else:
            compass_only = errors_deg(HeadingSource.COMPASS)
    assert srcs[True].get("compass", 0) >= 1 and srcs[True].get("registration", 0) >= 2
    assert "registration" not in srcs[False]
    assert min(compass_fed + compass_only) > 8.0  # the compass error the queries start with
    assert len(compass_only) >= 3 and min(compass_only) > 8.0  # ... and keep without the feedback
    assert len(fed) >= 2 and max(fed) < 3.0  # ... the registration heading corrects


def test_without_a_compass_the_screen_finds_the_heading(world: dict[str, Path], kidnapped: tuple[Path, Any],
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """No compass folder and nothing anchored yet: the first keyframes' heading is searched by the whole-map
    screen, which finds it within one search step, and the registrations that follow orient the next ones."""
    from runtime.flight import Flight
    from runtime.localize import pipeline as pl
    from runtime.localize.fusion import HeadingSource
    from runtime.localize.vio_ip import initial_pose_from_truth
    from runtime.pack import MapPack
    from runtime.vpr.verify import VerifyConf

    flight = world["dir"] / "flight_no_compass"
    shutil.copytree(world["flight"], flight)
    shutil.rmtree(flight / "mav0" / "heading0")
    found: list[tuple[Any, Any]] = []
    real = pl.make_query

    def recording(pack: Any, fl: Any, conf: Any) -> Any:
        q = real(pack, fl, conf)

        def query(job: Any) -> Any:
            r = q(job)
            found.append((job, r))
            return r

        return query

    monkeypatch.setattr(pl, "make_query", recording)
    odo = pl.RecordedOdometry(kidnapped[0] / "odometry.npz")
    doc = pl.run(pl.PipelineConf(sync_vpr=True), pl.RunInputs(world["pack_a"], flight, world["dir"] / "no_compass"),
                 odometry=odo)
    fl = Flight.open(flight)
    pack = MapPack.open(world["pack_a"], verify=False)
    searched = [(j, r) for j, r in found if r.heading_source is HeadingSource.SEARCH]
    assert searched and searched[0][0] is found[0][0] and found[0][0].compass_deg is None
    step = VerifyConf().heading_search_deg
    errs = []
    for job, r in searched:
        d = r.yaw_map_body - initial_pose_from_truth(fl, pack, job.t_ns)[1]
        errs.append(abs(math.degrees(math.atan2(math.sin(d), math.cos(d)))))
    assert sum(e <= step for e in errs) >= max(1, len(errs) // 2)
    assert doc["counts"]["heading_sources"].get("registration", 0) >= 2


def test_keyframe_queries_use_the_vertical_height(world: dict[str, Path], kidnapped: tuple[Path, Any],
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """The rangefinder measures along the body's -z axis; a keyframe is orthorectified with the height above
    the ground, ``range * cos(tilt)`` with the VIO's attitude, not the slant range: against the true height
    (flat ground at z = 0) it is closer than the raw range on a flight that leans into its drag and turns."""
    from runtime.flight import Flight
    from runtime.frames import quat_wxyz_to_R
    from runtime.localize import pipeline as pl

    jobs: list[Any] = []
    real = pl.make_query

    def recording(pack: Any, fl: Any, conf: Any) -> Any:
        q = real(pack, fl, conf)

        def query(job: Any) -> Any:
            jobs.append(job)
            return q(job)

        return query

    monkeypatch.setattr(pl, "make_query", recording)
    odo = pl.RecordedOdometry(kidnapped[0] / "odometry.npz")
    pl.run(pl.PipelineConf(sync_vpr=True, registration=False), pl.RunInputs(world["pack_a"], world["flight"],
           world["dir"] / "height"), odometry=odo)
    fl = Flight.open(world["flight"])
    gt, rng = fl.groundtruth, fl.range
    assert gt is not None and rng is not None and len(jobs) >= 5
    height, slant, tilt = [], [], []
    for job in jobs:
        i = int(np.argmin(np.abs(gt.t_ns - job.t_ns)))
        j = int(np.argmin(np.abs(rng.t_ns - job.t_ns)))
        R = quat_wxyz_to_R(gt.q_wxyz[i])
        tilt.append(math.degrees(math.acos(R[2, 2])))
        height.append(abs(job.agl_m - gt.p_enu[i, 2]))
        slant.append(abs(float(rng.values[j]) - gt.p_enu[i, 2]))
    assert float(np.median(tilt)) > 4.0  # the flight leans: slant and vertical differ by > 0.15 m at 60 m
    assert float(np.median(height)) < 0.5 * float(np.median(slant))
    assert max(height) < 0.5  # the range noise (5 cm) and the VIO's tilt error, never the lean


def test_registration_yaw_sign_convention() -> None:
    from runtime.frames import rot_z
    from runtime.localize.fusion import HeadingSource
    from runtime.localize.query import QueryResult, RegistrationOutcome, registration_yaw_map_odom

    R_odom_body = rot_z(0.3)
    # the query assumed map yaw 1.0 rad; the registration says the true heading is 10 deg clockwise of it
    ok = RegistrationOutcome(True, None, 40, 10.0, np.zeros(2), np.eye(2))
    res = QueryResult(np.zeros(1, np.int64), np.ones(1), np.zeros((1, 2)), HeadingSource.COMPASS, 1.0, 60.0, None, ok)
    y = registration_yaw_map_odom(res, R_odom_body)
    assert y == pytest.approx(1.0 - math.radians(10.0) - 0.3)
    refused = RegistrationOutcome(False, "few-inliers", 3, 1.0)
    assert registration_yaw_map_odom(QueryResult(res.tile_ids, res.scores, res.en_map, HeadingSource.COMPASS, 1.0,
                                                 60.0, None, refused), R_odom_body) is None
    assert res.registered is not None and QueryResult(res.tile_ids, res.scores, res.en_map).registered is None


# --- 4. --bag ---------------------------------------------------------------------------------------------------
def test_run_on_a_ros2_bag_equals_the_run_on_its_flight(world: dict[str, Path], kidnapped: tuple[Path, Any]) -> None:
    """``foundloc run --bag`` streams the bag (nothing converted) and localizes as on the flight it was written
    from; the bag's NavSatFix truth goes to OUT/truth, which ``foundloc eval OUT`` scores against."""
    import yaml

    from runtime.sources import Stream, open_source
    from runtime.sources.bagwrite import BagFormat, ImageEncoding, write_bag

    topics = {Stream.CAMERA: "/cam/image_raw", Stream.IMU: "/imu", Stream.RANGE: "/range", Stream.BARO: "/baro",
              Stream.HEADING: "/hdg", Stream.GNSS: "/fix"}
    with open_source(flight=world["flight"], include_ground_truth=True) as src:
        samples = list(src)
        camera = src.camera
    bag = write_bag(world["dir"] / "flight_bag", samples, topics, fmt=BagFormat.ROS2_MCAP,
                    image_encoding=ImageEncoding.RGB8, camera=camera)
    # a bag carries no IMU calibration: the flight's noise densities and accelerometer-bias calibration
    imu_yaml = world["dir"] / "bag_imu.yaml"
    # (the flight's sensor.yaml, with its accelerometer_bias calibration, serves as the bag's --imu-yaml)
    y = yaml.safe_load((world["flight"] / "mav0" / "imu0" / "sensor.yaml").read_text())
    imu_yaml.write_text(yaml.safe_dump(y))
    out = world["dir"] / "bag_run"
    args = ["--pack", world["pack_a"], "--bag", bag, "--image-topic", "/cam/image_raw", "--imu-topic", "/imu",
            "--range-topic", "/range", "--baro-topic", "/baro", "--heading-topic", "/hdg", "--gnss-topic", "/fix",
            "--imu-yaml", imu_yaml, "--out", out, "--max-frames", 60, "--sync-vpr", "--quiet"]
    res = _run(*args)
    assert res.exit_code == 0, res.output
    doc = _doc(out)
    assert doc["bag"]["path"] == str(bag) and doc["bag"]["streamed"] and doc["source"]["kind"] == "bag"
    assert not (out / "flight").exists()  # streamed, not converted
    assert doc["flight"]["path"] == str(out / "truth") and doc["counts"]["frames"] == 60
    ref = world["dir"] / "bag_ref"
    res = _run("--pack", world["pack_a"], "--flight", world["flight"], "--out", ref, "--max-frames", 60,
               "--sync-vpr", "--quiet")
    assert res.exit_code == 0, res.output
    a, b = read_trajectory(out / "trajectory.csv"), read_trajectory(ref / "trajectory.csv")
    assert np.array_equal(a.t_ns, b.t_ns) and a.status == b.status and np.allclose(a.en, b.en, atol=1e-3)
    ev = CliRunner().invoke(app, ["eval", str(out), "--no-plots"])
    assert ev.exit_code == 0, ev.output  # the bag's NavSatFix became the ground truth
    i = args.index("--max-frames")
    res = _run(*args[:i], "--max-frames", 40, "--quiet")  # another configuration streams the bag again
    assert res.exit_code == 0, res.output
    assert _doc(out)["counts"]["frames"] == 40


def test_bag_options_errors(world: dict[str, Path]) -> None:
    out = world["dir"] / "bad_bag"
    res = _run("--pack", world["pack_a"], "--flight", world["flight"], "--bag", world["dir"] / "x.mcap",
               "--image-topic", "/c", "--imu-topic", "/i", "--out", out)
    assert res.exit_code == 2 and "--flight" in res.output and "--bag" in res.output
    res = _run("--pack", world["pack_a"], "--bag", world["dir"] / "x.mcap", "--imu-topic", "/i", "--out", out)
    assert res.exit_code == 2 and "--image-topic" in res.output
    res = _run("--pack", world["pack_a"], "--flight", world["flight"], "--imu-topic", "/i", "--out", out)
    assert res.exit_code == 2 and "--imu-topic" in res.output and "--bag" in res.output
