"""Frame conventions, rotations, geodesy and camera model (runtime/frames.py, geo.py, camera.py)."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pyproj import CRS

from runtime import frames
from runtime.camera import PinholeRadTan
from runtime.config import resolve, to_dict
from runtime.errors import ConfigError, FlightFormatError
from runtime.geo import LocalENU, from_lonlat, is_metric_projected, to_lonlat, utm_epsg

angles = st.floats(-math.pi + 1e-3, math.pi - 1e-3)


@settings(max_examples=60, deadline=None)
@given(angles, st.floats(-1.4, 1.4), angles)
def test_rpy_and_quaternion_round_trip(roll: float, pitch: float, yaw: float) -> None:
    R = frames.R_from_rpy(roll, pitch, yaw)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.allclose(frames.rpy_from_R(R), (roll, pitch, yaw), atol=1e-9)
    q = frames.R_to_quat_wxyz(R)
    assert np.allclose(frames.quat_wxyz_to_R(q), R, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-3.1, 3.1), min_size=3, max_size=3))
def test_so3_exp_log_inverse(phi: list[float]) -> None:
    R = frames.so3_exp(phi)
    assert np.allclose(frames.so3_exp(frames.so3_log(R)), R, atol=1e-9)


def test_so3_exp_of_rows_is_each_rows_rotation() -> None:
    phi = np.array([[0.0, 0.0, 0.0], [1e-7, -2e-7, 3e-8], [0.3, -1.2, 2.0], [0.0, 0.0, np.pi]])
    Rs = frames.so3_exp(phi)
    assert Rs.shape == (4, 3, 3)
    for p, R in zip(phi, Rs, strict=True):
        assert np.allclose(R, gtsam.Rot3.Expmap(p).matrix(), atol=1e-12)  # an independent implementation
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
        if np.linalg.norm(p) < 3:
            assert np.allclose(frames.so3_log(R), p, atol=1e-9)
    assert np.allclose(Rs[3], np.diag([-1.0, -1.0, 1.0]), atol=1e-12)  # pi about z


def test_heading_yaw_conventions() -> None:
    # North (0 deg) is +y in ENU = yaw pi/2; east (90 deg) is yaw 0; heading is clockwise.
    assert frames.heading_deg_to_yaw_rad(0.0) == pytest.approx(math.pi / 2)
    assert frames.heading_deg_to_yaw_rad(90.0) == pytest.approx(0.0)
    assert frames.heading_deg_to_yaw_rad(180.0) == pytest.approx(-math.pi / 2)
    for h in (0.0, 45.0, 181.0, 359.0):
        assert frames.yaw_rad_to_heading_deg(frames.heading_deg_to_yaw_rad(h)) == pytest.approx(h)


def test_nadir_camera_looks_down_with_image_top_forward() -> None:
    R = frames.R_body_cam_nadir
    assert np.allclose(R @ [0, 0, 1], [0, 0, -1])  # optical axis down
    assert np.allclose(R @ [0, -1, 0], [1, 0, 0])  # image up (-y_cam) is body forward
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_utm_zone_and_metric_crs() -> None:
    assert utm_epsg(-91.99, 46.84) == 32615  # Brighton Beach, Duluth
    assert utm_epsg(115.2, -8.6) == 32750  # Bali
    assert is_metric_projected(CRS.from_epsg(32615))
    assert not is_metric_projected(CRS.from_epsg(4326))
    assert not is_metric_projected(CRS.from_epsg(3857))
    e, n = from_lonlat(CRS.from_epsg(32615), [-91.99], [46.84])
    lon, lat = to_lonlat(CRS.from_epsg(32615), e, n)
    assert lon[0] == pytest.approx(-91.99, abs=1e-9) and lat[0] == pytest.approx(46.84, abs=1e-9)


def test_local_enu_round_trip_and_axes() -> None:
    enu = LocalENU(46.84, -91.99, 200.0)
    p = enu.to_enu([46.84 + 0.001], [-91.99], [200.0])[0]
    assert p[1] == pytest.approx(111.2, abs=0.5) and abs(p[0]) < 1e-6  # north is +y
    lat, lon, alt = enu.to_geodetic([[100.0, -50.0, 20.0]])
    assert np.allclose(enu.to_enu(lat, lon, alt)[0], [100.0, -50.0, 20.0], atol=1e-6)


def test_camera_projection_and_bearings_invert() -> None:
    cam = PinholeRadTan.from_hfov(640, 512, 100.0, distortion=(-0.05, 0.01, 1e-4, -1e-4))
    assert cam.hfov_deg == pytest.approx(100.0)
    rng = np.random.default_rng(0)
    p = np.column_stack([rng.uniform(-40, 40, 50), rng.uniform(-30, 30, 50), np.full(50, 60.0)])
    uv = cam.project(p)
    rays = cam.bearings(uv)
    assert np.allclose(rays, p / np.linalg.norm(p, axis=1, keepdims=True), atol=1e-7)


def test_camera_yaml_round_trip_and_errors(tmp_path) -> None:
    cam = PinholeRadTan.from_hfov(320, 256, 90.0, distortion=(0.01, 0.0, 0.0, 0.0))
    cam.write_yaml(tmp_path / "sensor.yaml")
    assert PinholeRadTan.from_yaml(tmp_path / "sensor.yaml") == cam
    (tmp_path / "bad.yaml").write_text("resolution: [10]\n")
    with pytest.raises(FlightFormatError, match="bad.yaml"):
        PinholeRadTan.from_yaml(tmp_path / "bad.yaml")


def test_config_resolve_layers_and_unknown_key() -> None:
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class Inner:
        a: int = 1
        b: float = 2.0

    @dataclass(frozen=True)
    class Outer:
        name: str = "x"
        inner: Inner = Inner()

    conf = resolve(Outer, {"inner": {"a": 5}}, {"name": "y", "inner": {"b": 3.0}})
    assert conf == Outer("y", Inner(5, 3.0))
    assert to_dict(conf) == {"name": "y", "inner": {"a": 5, "b": 3.0}}
    with pytest.raises(ConfigError, match="nope"):
        resolve(Outer, {"nope": 1})
