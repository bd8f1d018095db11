"""Simulator end to end: determinism, every appearance condition renders, the CLI, flight.yaml."""

from __future__ import annotations

import hashlib
import itertools
import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from mapbuild.cli import app
from mapbuild.simulate import AppearanceConf, CameraConf, Light, Season, Style, Weather, load_conf, run
from mapbuild.simulate.appearance import params_for
from mapbuild.simulate.render import GroundMap, Pose, Renderer
from mapbuild.simulate.simulator import camera_from_conf
from mapbuild.simulate.testmaps import make_test_map
from runtime.flight import Flight
from runtime.frames import R_body_cam_nadir, rot_z

TINY = {"camera": {"width": 48, "height": 32}, "trajectory": {"duration_s": 1.0, "pattern": "random"}}


@pytest.fixture(scope="module")
def small_map(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_test_map(tmp_path_factory.mktemp("map") / "m.tif", size_m=500.0, gsd_m=1.0, seed=7)


def _digest(root: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(p for p in (root / "mav0").rglob("*") if p.is_file()):
        h.update(f.relative_to(root).as_posix().encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def test_deterministic_by_seed(small_map: Path, tmp_path: Path) -> None:
    a = run({**TINY, "seed": 3}, small_map, tmp_path / "a")
    b = run({**TINY, "seed": 3}, small_map, tmp_path / "b")
    c = run({**TINY, "seed": 4}, small_map, tmp_path / "c")
    d = run({**TINY, "seed": 3, "workers": 2}, small_map, tmp_path / "d")
    assert _digest(a) == _digest(b) == _digest(d)
    assert _digest(a) != _digest(c)
    fa, fc = Flight.open(a), Flight.open(c)
    assert fa.groundtruth is not None and fc.groundtruth is not None
    assert not np.allclose(fa.groundtruth.p_enu[0], fc.groundtruth.p_enu[0])  # start anywhere, by seed


def test_flight_is_complete_and_reproducible_from_its_yaml(small_map: Path, tmp_path: Path) -> None:
    out = run({**TINY, "seed": 9, "appearance": {"season": "dry"}}, small_map, tmp_path / "f")
    fl = Flight.open(out)
    assert len(fl) == 25 and fl.camera.width == 48
    assert len(fl.imu) == 201 and fl.imu.noise.gyroscope_noise_density == pytest.approx(2.3e-5)
    assert fl.range is not None and fl.baro is not None and fl.heading is not None
    assert fl.gnss is not None and len(fl.gnss) == 2 and fl.gnss_cam is not None and len(fl.gnss_cam) == 25
    gt = fl.groundtruth
    assert gt is not None and len(gt) == 201
    # gnss0 is the ground-truth position in WGS84.
    assert gt.origin is not None
    lat, lon, alt = gt.origin.to_geodetic(gt.p_enu[:1])
    assert fl.gnss.latitude[0] == pytest.approx(lat[0], abs=1e-9) and fl.gnss.altitude[0] == pytest.approx(alt[0])
    meta = fl.metadata
    assert meta["simulator"]["seed"] == 9 and meta["conditions"]["season"] == "dry"
    assert meta["map"]["sha256"] == hashlib.sha256(small_map.read_bytes()).hexdigest()
    # Everything needed to reproduce: the recorded config gives the identical flight.
    again = run(meta["config"], small_map, tmp_path / "again")
    assert _digest(again) == _digest(out)
    # Idempotent: the same config on the existing folder is kept as is.
    stamp = (out / "flight.yaml").stat().st_mtime_ns
    assert run(meta["config"], small_map, out) == out and (out / "flight.yaml").stat().st_mtime_ns == stamp


NON_NEUTRAL = (Season.AS_MAPPED, Light.NOON, Weather.CLEAR, Style.SATELLITE)


def test_every_condition_combination_renders(tmp_path: Path) -> None:
    # World-space transforms run on the whole map for each combination: keep the map tiny.
    gmap = GroundMap.load(make_test_map(tmp_path / "tiny.tif", size_m=240.0, gsd_m=2.0, seed=2))
    conf = CameraConf(width=24, height=16)
    cam = camera_from_conf(conf)
    pose = Pose(rot_z(0.4) @ R_body_cam_nadir, np.array([10.0, -20.0, 50.0]))
    ref = Renderer(gmap, cam, conf, params_for(AppearanceConf(style=Style.SATELLITE)), np.random.default_rng(0))
    base = ref.render(pose, np.random.default_rng(1)).astype(float)
    n = 0
    for season, light, weather, style in itertools.product(Season, Light, Weather, Style):
        p = params_for(AppearanceConf(season=season, light=light, weather=weather, style=style))
        img = Renderer(gmap, cam, conf, p, np.random.default_rng(0)).render(pose, np.random.default_rng(1))
        assert img.shape == (16, 24, 3) and img.dtype == np.uint8
        assert 5 < img.mean() < 250, (season, light, weather, style)
        if (season, light, weather, style) != NON_NEUTRAL:
            assert np.abs(img.astype(float) - base).mean() > 0.5, (season, light, weather, style)
        n += 1
    assert n == len(Season) * len(Light) * len(Weather) * len(Style)


def _frame(gmap: GroundMap, **appearance: object) -> np.ndarray:
    conf = CameraConf(width=64, height=48, noise=False)
    p = params_for(AppearanceConf(style=Style.SATELLITE, **appearance))  # type: ignore[arg-type]
    r = Renderer(gmap, camera_from_conf(conf), conf, p, np.random.default_rng(0))
    pose = Pose(rot_z(0.4) @ R_body_cam_nadir, np.array([10.0, -20.0, 100.0]))
    return r.render(pose, np.random.default_rng(1)).astype(float) / 255.0


def test_conditions_move_the_image_the_documented_way(small_map: Path) -> None:
    gmap = GroundMap.load(small_map)
    base = _frame(gmap)
    assert _frame(gmap, light=Light.DIM).mean() < base.mean() - 0.05
    assert _frame(gmap, light=Light.BRIGHT).mean() > base.mean() + 0.03
    snow = _frame(gmap, season=Season.SNOW)

    def whitish(im: np.ndarray) -> float:
        return float(((im.mean(axis=2) > 0.5) & (np.ptp(im, axis=2) < 0.1)).mean())

    assert snow.mean() > base.mean() + 0.03 and whitish(snow) > whitish(base) + 0.05
    dry, green = _frame(gmap, season=Season.DRY), _frame(gmap, season=Season.GREEN)
    assert (dry[..., 0] / (dry[..., 1] + 1e-3)).mean() > (green[..., 0] / (green[..., 1] + 1e-3)).mean() + 0.05
    haze = _frame(gmap, weather=Weather.HAZE)
    assert haze.std() < base.std() and haze.mean() > base.mean()
    assert _frame(gmap, weather=Weather.OVERCAST).std() < 0.85 * base.std()
    warm = _frame(gmap, light=Light.LOW_SUN)
    assert (warm[..., 0] - warm[..., 2]).mean() > (base[..., 0] - base[..., 2]).mean() + 0.03
    assert np.array_equal(_frame(gmap, season=Season.DRY, strength=0.0), base)
    dusk = _frame(gmap, light=Light.DUSK)  # darker, flatter and bluer than noon
    assert dusk.mean() < base.mean() - 0.05 and dusk.std() < 0.8 * base.std()
    assert (dusk[..., 2] - dusk[..., 0]).mean() > (base[..., 2] - base[..., 0]).mean() + 0.01


def test_cli_simulate(small_map: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "cli_flight"
    args = ["simulate", "--ortho", str(small_map), "--out", str(out), "--pattern", "lawnmower", "--loops", "1",
            "--altitude", "40", "--climb-to", "45", "--speed", "8", "--heading", "track", "--season", "autumn",
            "--light", "low-sun", "--weather", "haze", "--seed", "5", "--duration", "1", "--width", "40",
            "--height", "30", "--format", "jpg"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    fl = Flight.open(out)
    assert len(fl) == 25 and fl.frame_files[0].suffix == ".jpg"
    meta = yaml.safe_load((out / "flight.yaml").read_text())
    assert meta["conditions"] == {"season": "autumn", "light": "low-sun", "weather": "haze", "style": "camera",
                                  "strength": 1.0, "altitude_m": 40.0, "climb_to_m": 45.0, "pattern": "lawnmower",
                                  "loops": 1, "speed_mps": 8.0, "heading": "track", "imu_grade": "industrial",
                                  "accel_calibration": True, "camera_rate_hz": 24.0,
                                  "distortion": [-0.06, 0.008, 0.0, 0.0], "wind_mps": 3.0}
    assert fl.gnss_cam is not None
    speed = np.linalg.norm(np.diff(fl.groundtruth.p_enu[:, :2], axis=0), axis=1) * 200  # type: ignore[union-attr]
    assert np.median(speed) == pytest.approx(8.0, rel=0.1)
    res2 = runner.invoke(app, [*args[:-8], "--seed", "6", "--duration", "1"])
    assert res2.exit_code == 2 and "--overwrite" in res2.output
    res3 = runner.invoke(app, [*args, "--overwrite"])
    assert res3.exit_code == 0, res3.output
    bad = runner.invoke(app, ["simulate", "--ortho", str(tmp_path / "none.tif"), "--out", str(tmp_path / "x")])
    assert bad.exit_code == 2 and "none.tif" in bad.output
    cam = runner.invoke(app, ["simulate", "--ortho", str(small_map), "--out", str(tmp_path / "y"),
                              "--camera", str(tmp_path / "nocam.yaml")])
    assert cam.exit_code == 2 and "--camera" in cam.output


def test_custom_camera_yaml_and_config_coercion(small_map: Path, tmp_path: Path) -> None:
    cam = camera_from_conf(CameraConf(width=32, height=24, hfov_deg=80.0, distortion=(-0.1, 0.01, 0.0, 0.0)))
    cam.write_yaml(tmp_path / "sensor.yaml")
    out = run({**TINY, "camera": {"file": str(tmp_path / "sensor.yaml")}}, small_map, tmp_path / "cam")
    fl = Flight.open(out)
    assert fl.camera.width == 32 and math.isclose(fl.camera.hfov_deg, 80.0) and fl.camera.k1 == -0.1
    c = load_conf({"trajectory": {"pattern": "rectangle"}, "appearance": {"weather": "rain"}})
    assert c.trajectory.pattern.value == "rectangle" and c.appearance.weather is Weather.RAIN


def test_no_images_writes_sensors_only(small_map: Path, tmp_path: Path) -> None:
    out = run({**TINY, "render": False, "trajectory": {"duration_s": 2.0, "pattern": "eight", "speed_mps": 4.0}},
              small_map, tmp_path / "noimg")
    fl = Flight.open(out)
    assert len(fl) == 0 and len(fl.imu) == 401 and fl.metadata["counts"]["frames"] == 0
    assert not list((out / "mav0/cam0/data").iterdir())


def test_frames_move_as_the_written_ground_truth_says(small_map: Path, tmp_path: Path) -> None:
    """End to end through the files: image motion between frames equals the motion predicted from the
    written ground truth (timestamps, T_BS, quaternion convention, ENU ground plane all agree)."""
    import cv2
    from scipy.spatial.transform import Rotation, Slerp

    out = run({"camera": {"width": 320, "height": 256}, "seed": 2,
               "trajectory": {"duration_s": 1.0, "pattern": "rectangle", "altitude_m": 40.0},
               "dynamics": {"heading": "track"}}, small_map, tmp_path / "motion")
    fl = Flight.open(out)
    gt = fl.groundtruth
    assert gt is not None
    slerp = Slerp(gt.t_ns * 1e-9, Rotation.from_quat(gt.q_wxyz[:, [1, 2, 3, 0]]))
    T_bc = fl.camera.T_body_cam_matrix

    def pose(t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        R_wb = slerp([t_ns * 1e-9]).as_matrix()[0]
        p = np.array([np.interp(t_ns, gt.t_ns, gt.p_enu[:, k]) for k in range(3)])
        return R_wb @ T_bc[:3, :3], p + R_wb @ T_bc[:3, 3]

    errs = []
    for k in (3, 12):
        a, b = fl.image(k), fl.image(k + 6)
        ga, gb = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY), cv2.cvtColor(b, cv2.COLOR_RGB2GRAY)
        pts = cv2.goodFeaturesToTrack(ga, 200, 0.01, 8).reshape(-1, 2)
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(ga, gb, pts.astype(np.float32), None, winSize=(21, 21))
        ok = st.ravel() == 1
        Ra, ca = pose(int(fl.frame_t_ns[k]))
        Rb, cb = pose(int(fl.frame_t_ns[k + 6]))
        rays = fl.camera.bearings(pts[ok]) @ Ra.T
        ground = ca + (-ca[2] / rays[:, 2:3]) * rays
        pred = fl.camera.project((ground - cb) @ Rb)
        flow = np.linalg.norm(nxt.reshape(-1, 2)[ok] - pts[ok], axis=1)
        assert np.median(flow) > 3.0  # the camera really moved
        errs.append(np.linalg.norm(pred - nxt.reshape(-1, 2)[ok], axis=1))
    e = np.concatenate(errs)
    assert len(e) > 100 and np.median(e) < 0.3 and np.percentile(e, 90) < 1.0, (np.median(e), np.percentile(e, 90))


def test_sensor_noise_is_in_every_channel_and_grows_when_dim(tmp_path: Path) -> None:
    from mapbuild.simulate.testmaps import write_geotiff

    flat = write_geotiff(tmp_path / "flat.tif", np.full((200, 200, 3), 128, np.uint8), 1.0)
    gmap = GroundMap.load(flat)
    pose = Pose(rot_z(0.4) @ R_body_cam_nadir, np.array([0.0, 0.0, 30.0]))

    def stds(light: Light) -> np.ndarray:
        conf = CameraConf(width=64, height=48, vignetting=0.0, auto_exposure_jitter=0.0)
        p = params_for(AppearanceConf(style=Style.SATELLITE, light=light))
        img = Renderer(gmap, camera_from_conf(conf), conf, p, np.random.default_rng(0)).render(
            pose, np.random.default_rng(1)).astype(float)
        return img.reshape(-1, 3).std(axis=0)

    noon, dim = stds(Light.NOON), stds(Light.DIM)
    assert np.all(noon > 1.0) and np.all(noon < 6.0) and np.ptp(noon) < 0.5 * noon.mean()
    assert np.all(dim > noon)


def test_camera_time_offset_shows_the_later_scene(small_map: Path, tmp_path: Path) -> None:
    camera: dict[str, object] = {"width": 40, "height": 32, "noise": False}
    base = {"camera": camera, "seed": 1, "trajectory": {"duration_s": 1.0, "pattern": "eight"}}
    a = Flight.open(run(base, small_map, tmp_path / "a"))
    b = Flight.open(run({**base, "camera": {**camera, "time_offset_ms": 125.0}}, small_map, tmp_path / "b"))
    # 125 ms = 3 frames at 24 Hz: frame k of the delayed camera shows what frame k+3 shows without delay.
    assert len(b) == len(a) - 3
    assert np.array_equal(b.image(2), a.image(5)) and not np.array_equal(b.image(2), a.image(2))
