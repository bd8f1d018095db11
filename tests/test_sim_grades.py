"""Simulator sensor realism through the CLI and the written files: IMU grades (noise density measured on
the written csv), the offline calibration present or absent, camera distortion rendered as written, the
camera mount written as T_BS, the multirotor leaning into the wind."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from mapbuild.cli import app
from mapbuild.simulate import IMU_GRADES, ImuGrade, Simulation, imu_grade_conf, load_conf
from mapbuild.simulate.appearance import AppearanceParams
from mapbuild.simulate.config import CameraConf
from mapbuild.simulate.render import GroundMap, Pose, Renderer
from mapbuild.simulate.sensors import simulate_imu
from mapbuild.simulate.simulator import camera_from_conf
from mapbuild.simulate.testmaps import holed_copy, make_test_map, rescaled_copy, write_geotiff
from runtime.flight import Flight
from runtime.frames import R_body_cam_nadir


@pytest.fixture(scope="module")
def grade_map(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_test_map(tmp_path_factory.mktemp("gm") / "m.tif", size_m=800.0, gsd_m=4.0, seed=2)


def _simulate(args: list[str]) -> None:
    res = CliRunner().invoke(app, ["simulate", *args])
    assert res.exit_code == 0, res.output


def _allan_dev(x: np.ndarray, m: int) -> np.ndarray:
    """Overlapping Allan deviation of rate samples ``x`` (N,3) at cluster size ``m`` (IEEE Std 952)."""
    theta = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    d = theta[2 * m:] - 2 * theta[m:-m] + theta[: -2 * m]
    return np.sqrt(np.mean(d * d, axis=0) / (2.0 * m * m))


def _noise_of_written_imu(out: Path) -> tuple[Flight, np.ndarray, np.ndarray]:
    """The written IMU csv minus the exact rates and specific force of the same flight (from flight.yaml's
    resolved configuration with noise off: the same random streams, so the same motion)."""
    fl = Flight.open(out)
    conf = load_conf(fl.metadata["config"], {"imu": {"noise": False}, "render": False})
    sim = Simulation.create(conf, fl.metadata["map"]["path"])
    truth = simulate_imu(sim.dyn, conf.imu, sim.rngs["imu"])
    assert np.array_equal(truth.t_ns, fl.imu.t_ns)
    return fl, fl.imu.gyro - truth.gyro_true, fl.imu.accel - truth.accel_true


@pytest.mark.parametrize("grade", list(ImuGrade))
def test_written_imu_has_the_grades_noise(grade_map: Path, tmp_path: Path, grade: ImuGrade) -> None:
    out = tmp_path / grade.value
    _simulate(["--ortho", str(grade_map), "--out", str(out), "--no-images", "--imu-grade", grade.value,
               "--duration", "60", "--pattern", "rectangle", "--seed", "4"])
    fl, eg, ea = _noise_of_written_imu(out)
    c = imu_grade_conf(grade)
    assert fl.imu.noise.gyroscope_noise_density == c.gyroscope_noise_density  # sensor.yaml states the grade
    assert fl.imu.noise.accelerometer_random_walk == c.accelerometer_random_walk
    rate = fl.imu.rate_hz
    # White-noise density from the Allan deviation on the -1/2 slope (tau 0.05-0.5 s): sigma(tau) sqrt(tau).
    for m in (10, 40, 100):
        tau = m / rate
        n_g = _allan_dev(eg - eg.mean(axis=0), m) * math.sqrt(tau)
        n_a = _allan_dev(ea - ea.mean(axis=0), m) * math.sqrt(tau)
        np.testing.assert_allclose(n_g, c.gyroscope_noise_density, rtol=0.15)
        np.testing.assert_allclose(n_a, c.accelerometer_noise_density, rtol=0.15)
    # Turn-on biases: the mean error over the first second is the recorded truth, of the grade's size.
    b = fl.metadata["imu_biases"]
    np.testing.assert_allclose(ea[: int(rate)].mean(axis=0), b["accel_const_mps2"],
                               atol=5 * c.accelerometer_noise_density + 1e-4)
    np.testing.assert_allclose(eg[: int(rate)].mean(axis=0), b["gyro_initial_radps"],
                               atol=5 * c.gyroscope_noise_density + 1e-5)
    acc = np.abs(b["accel_const_mps2"])
    if c.accel_bias_const_range is not None:
        lo, hi = c.accel_bias_const_range
        assert np.all((acc >= lo) & (acc <= hi))
    else:
        assert acc.max() < 5 * c.accel_bias_const_std
    assert np.abs(b["gyro_initial_radps"]).max() < 5 * c.gyro_bias_init_std


def test_consumer_grade_is_the_documented_mems_part() -> None:
    c = imu_grade_conf(ImuGrade.CONSUMER)
    assert (c.gyroscope_noise_density, c.gyro_bias_init_std, c.accelerometer_noise_density) == (1.7e-4, 2e-3, 1.5e-3)
    assert c.accel_bias_const_range == (0.03, 0.06)
    # Grades are ordered: each noisier than the one above it in every density and bias.
    keys = ("gyroscope_noise_density", "gyroscope_random_walk", "accelerometer_noise_density",
            "accelerometer_random_walk", "gyro_bias_init_std")
    t, i = imu_grade_conf(ImuGrade.TACTICAL), imu_grade_conf(ImuGrade.INDUSTRIAL)
    for k in keys:
        assert getattr(t, k) < getattr(i, k) < getattr(c, k), k
    assert IMU_GRADES[ImuGrade.INDUSTRIAL] == {}  # the simulator's defaults
    # A layer's grade brings its numbers; a key beside it wins.
    lc = load_conf({"imu": {"grade": "consumer", "rate_hz": 400.0}})
    assert lc.imu.gyroscope_noise_density == 1.7e-4 and lc.imu.rate_hz == 400.0 and lc.imu.grade is ImuGrade.CONSUMER


def test_accel_calibration_written_only_when_asked(grade_map: Path, tmp_path: Path) -> None:
    common = ["--ortho", str(grade_map), "--no-images", "--imu-grade", "consumer", "--duration", "5", "--seed", "1"]
    _simulate([*common, "--out", str(tmp_path / "none"), "--no-accel-calibration"])
    _simulate([*common, "--out", str(tmp_path / "cal"), "--accel-calibration"])
    none = yaml.safe_load((tmp_path / "none/mav0/imu0/sensor.yaml").read_text())
    cal = yaml.safe_load((tmp_path / "cal/mav0/imu0/sensor.yaml").read_text())
    assert "accelerometer_bias" not in none and "accelerometer_bias" in cal
    meta_none = yaml.safe_load((tmp_path / "none/flight.yaml").read_text())
    meta_cal = yaml.safe_load((tmp_path / "cal/flight.yaml").read_text())
    assert "accel_calibration_mps2" not in meta_none["imu_biases"] and not meta_none["conditions"]["accel_calibration"]
    # The calibration is the true constant bias up to the grade's calibration error.
    truth = np.asarray(meta_cal["imu_biases"]["accel_const_mps2"])
    std = imu_grade_conf(ImuGrade.CONSUMER).accel_bias_calibration_std
    assert std is not None
    assert 0 < np.abs(np.asarray(cal["accelerometer_bias"]) - truth).max() < 5 * std
    np.testing.assert_allclose(meta_none["imu_biases"]["accel_const_mps2"], truth)  # same sensor either way
    # The runtime reads the flight either way.
    assert Flight.open(tmp_path / "none").imu is not None


def test_mount_and_distortion_written_as_given(grade_map: Path, tmp_path: Path) -> None:
    out = tmp_path / "mount"
    _simulate(["--ortho", str(grade_map), "--out", str(out), "--duration", "1", "--width", "64", "--height", "48",
               "--rate", "20", "--mount-pitch", "5", "--mount-roll", "-3", "--mount-yaw", "10",
               "--distortion", "-0.1", "0.02", "--wind", "8", "--seed", "2"])
    y = yaml.safe_load((out / "mav0/cam0/sensor.yaml").read_text())
    assert y["distortion_model"] == "radial-tangential" and y["distortion_coefficients"] == [-0.1, 0.02, 0.0, 0.0]
    assert y["rate_hz"] == 20.0
    T = np.asarray(y["T_BS"]["data"], float).reshape(4, 4)
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    # Optical axis (camera z in the body, FLU): forward by the pitch, to the left (+y) by a right-hand roll
    # about body x of -3 deg, i.e. 3 deg to the right.
    z = R[:, 2]
    assert math.degrees(math.acos(-z[2])) == pytest.approx(math.hypot(5.0, 3.0), abs=0.05)
    assert math.degrees(math.atan2(z[0], -z[2])) == pytest.approx(5.0, abs=0.05)
    assert z[1] < 0
    # Image-up (-camera y) turned 10 deg from body-forward towards body-right (-y).
    up = -R[:, 1]
    assert math.degrees(math.atan2(-up[1], up[0])) == pytest.approx(10.0, abs=0.3)
    # Zero mount: the nadir convention, image-up = body-forward.
    R0 = camera_from_conf(CameraConf()).T_body_cam_matrix[:3, :3]
    np.testing.assert_allclose(R0, R_body_cam_nadir, atol=1e-15)
    np.testing.assert_allclose(-R0[:, 1], [1.0, 0.0, 0.0], atol=1e-15)
    meta = yaml.safe_load((out / "flight.yaml").read_text())
    assert meta["conditions"]["wind_mps"] == 8.0 and np.linalg.norm(meta["wind"]["mean_enu_mps"]) == pytest.approx(8.0)


@pytest.mark.parametrize("option,value", [("--wind", "35"), ("--rate", "0"), ("--imu-grade", "navigation")])
def test_bad_sensor_options_name_the_option(grade_map: Path, tmp_path: Path, option: str, value: str) -> None:
    res = CliRunner().invoke(app, ["simulate", "--ortho", str(grade_map), "--out", str(tmp_path / "x"),
                                   "--no-images", "--duration", "1", option, value])
    assert res.exit_code == 2 and option in res.output and not (tmp_path / "x").exists()


def test_multirotor_leans_into_the_wind(grade_map: Path) -> None:
    """Hovering in a steady wind, the thrust (body z) tilts upwind by atan(drag * wind / g)."""
    conf = load_conf({"trajectory": {"duration_s": 8.0, "start_hover_s": 6.0, "pattern": "random"},
                      "dynamics": {"wind_mps": 6.0, "gust_mps": 0.0, "vibration_deg": 0.0}, "seed": 3})
    sim = Simulation.create(conf, grade_map)
    R = sim.dyn.R_enu_body(np.linspace(0.5, 3.0, 20))
    z = R[:, :, 2]
    w = sim.dyn.wind_mean / np.linalg.norm(sim.dyn.wind_mean)
    tilt = np.degrees(np.arccos(z[:, 2]))
    expect = math.degrees(math.atan(conf.dynamics.drag_per_s * 6.0 / 9.80665))
    np.testing.assert_allclose(tilt, expect, atol=0.05)
    assert np.all(z[:, :2] @ w[:2] < 0)  # thrust leans against the wind: body z points upwind


LINE_N, LINE_GSD = 800, 0.2  # a 160 m map
LINE_COL = LINE_N // 2 + int(12.0 / LINE_GSD)


def _line_map(path: Path, n: int = LINE_N, gsd: float = LINE_GSD) -> Path:
    """A dark map with one bright straight road along grid north, 12 m east of the centre (on a UTM central
    meridian, so grid north is true north)."""
    img = np.full((n, n, 3), 30, np.uint8)
    img[:, LINE_COL - 3: LINE_COL + 4] = 230
    return write_geotiff(path, img, gsd, lat=46.5, lon=9.0)


def _line_columns(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    g = img.astype(float).mean(axis=2)
    rows, cols = [], []
    for v in range(4, g.shape[0] - 4):
        w = np.clip(g[v] - 130.0, 0, None)
        if w.sum() > 0:
            rows.append(v)
            cols.append(float((w * np.arange(len(w))).sum() / w.sum()))
    return np.asarray(rows, float), np.asarray(cols)


@pytest.mark.parametrize("k1,k2", [(-0.06, 0.008), (0.0, 0.0)])
def test_rendered_lines_curve_as_the_distortion_says(tmp_path: Path, k1: float, k2: float) -> None:
    """A straight road off the image centre renders where the radial model x_d = x (1 + k1 r^2 + k2 r^4)
    of its ground points puts it (computed here independently of the camera class): straight without
    distortion, bowed with its ends bent towards the centre with k1 < 0 (barrel)."""
    gmap = GroundMap.load(_line_map(tmp_path / "line.tif"))
    conf = CameraConf(width=320, height=256, hfov_deg=90.0, distortion=(k1, k2, 0.0, 0.0), noise=False,
                      vignetting=0.0)
    cam = camera_from_conf(conf)
    r = Renderer(gmap, cam, conf, AppearanceParams(), np.random.default_rng(0))
    alt = 40.0
    R_enu_body = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # body x = north, nadir
    pose = Pose(R_enu_body @ R_body_cam_nadir, np.array([0.0, 0.0, alt]))
    rows, cols = _line_columns(r.render(pose, np.random.default_rng(0)))
    assert len(rows) > 200

    # Camera x = east, camera y = south (image-up = body-forward = north).
    p0, p1 = gmap.px_to_enu(np.array([[LINE_COL, 0.0], [LINE_COL, LINE_N - 1.0]]))

    def image_of(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        g = p0 + s[:, None] * (p1 - p0)
        x, y = g[:, 0] / alt, -g[:, 1] / alt
        rr = x * x + y * y
        f = 1 + k1 * rr + k2 * rr * rr
        return cam.cu + cam.fu * x * f, cam.cv + cam.fv * y * f

    lo, hi = np.zeros(len(rows)), np.ones(len(rows))
    for _ in range(60):  # bisection along the road for the ground point imaged on each row
        mid = 0.5 * (lo + hi)
        below = image_of(mid)[1] > rows  # v grows southwards; s grows from the map's top (north) row
        lo, hi = np.where(below, lo, mid), np.where(below, mid, hi)
    u_pred = image_of(0.5 * (lo + hi))[0]
    np.testing.assert_allclose(cols, u_pred, atol=0.3)
    coef = np.polyfit(rows - cam.cv, cols, 2)
    bow = coef[0] * (cam.height / 2) ** 2  # column change from the middle row to the top and bottom rows
    if k1 == 0.0:
        assert abs(bow) < 0.2
    else:
        assert bow < -1.0  # barrel: the ends of a line right of the centre bend in (to smaller u)


def test_real_survey_rescaled_and_holed_for_flights(shared_data: Path, tmp_path: Path) -> None:
    """NAIP (5 m/px) as a 1 m/px map about the same centre, with holes for a pack; a flight over it."""
    import rasterio

    src = shared_data / "naip_multitemporal" / "m_4709963_se_14_1_20180716.tif"
    dst = rescaled_copy(src, tmp_path / "naip_x0.2.tif", 0.2)
    with rasterio.open(src) as a, rasterio.open(dst) as b:
        assert b.res == pytest.approx((a.res[0] * 0.2, a.res[1] * 0.2))
        ca, cb = a.transform @ (a.width / 2, a.height / 2), b.transform @ (b.width / 2, b.height / 2)
        assert cb == pytest.approx(ca) and b.crs == a.crs
        assert np.array_equal(a.read([1, 2, 3]), b.read([1, 2, 3])) and (b.dataset_mask() > 0).all()
    holed = holed_copy(dst, tmp_path / "holes.tif", fraction=0.15, blob_m=60.0, seed=1)
    with rasterio.open(holed) as h:
        valid = h.dataset_mask() > 0
    assert 0.80 < valid.mean() < 0.90
    # Holes are blobs, not speckle: most invalid pixels have invalid neighbours all round.
    inv = ~valid
    inner = inv[1:-1, 1:-1] & inv[:-2, 1:-1] & inv[2:, 1:-1] & inv[1:-1, :-2] & inv[1:-1, 2:]
    assert inner.sum() > 0.9 * inv.sum()
    out = tmp_path / "f"
    _simulate(["--ortho", str(dst), "--out", str(out), "--duration", "1", "--width", "48", "--height", "40",
               "--altitude", "95", "--margin", "240", "--seed", "3"])
    fl = Flight.open(out)
    assert fl.metadata["map"]["gsd_m"] == pytest.approx(1.0)
    img = fl.image(0)
    assert len(fl) == 25 and img.mean() > 20 and img.std() > 5  # real texture, not no-data
