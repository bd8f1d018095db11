"""VIO configuration: enum coercion, the accelerometer-bias calibration prior and where it comes from."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from runtime.errors import ConfigError, FlightFormatError
from runtime.flight.reader import ImuNoise as FlightImuNoise
from runtime.vio.conf import Factorization, Smoother, make_conf
from runtime.vio.pipeline import conf_for_flight, flight_acc_bias


def _flight(root: Path, sensor_extra: dict | None = None, metadata: dict | None = None,
            R_body_imu: np.ndarray | None = None) -> SimpleNamespace:
    """What conf_for_flight reads of a runtime.flight.Flight, with a real imu0/sensor.yaml on disk."""
    d = root / "mav0" / "imu0"
    d.mkdir(parents=True)
    y = {"sensor_type": "imu", "rate_hz": 200.0, "gyroscope_noise_density": 2.3e-5,
         "gyroscope_random_walk": 1e-6, "accelerometer_noise_density": 4.2e-4,
         "accelerometer_random_walk": 2e-5, **(sensor_extra or {})}
    (d / "sensor.yaml").write_text(yaml.safe_dump(y))
    T = np.eye(4)
    if R_body_imu is not None:
        T[:3, :3] = R_body_imu
    imu = SimpleNamespace(noise=FlightImuNoise(2.3e-5, 1e-6, 4.2e-4, 2e-5), T_body_imu=T)
    return SimpleNamespace(path=root, imu=imu, metadata=metadata or {})


def test_enum_values_are_accepted_by_value():
    c = make_conf("default", {"backend": {"smoother": "incremental", "factorization": "CHOLESKY"}})
    assert c.backend.smoother is Smoother.INCREMENTAL
    assert c.backend.factorization is Factorization.CHOLESKY
    assert make_conf().backend.smoother is Smoother.BATCH
    with pytest.raises(ConfigError, match="smoother"):
        make_conf("default", {"backend": {"smoother": "sometimes"}})


def test_acc_bias_prior_default_and_calibrated():
    imu = make_conf().imu
    assert imu.acc_bias_prior() == ((0.0, 0.0, 0.0), imu.acc_bias_sigma)
    cal = make_conf("default", {"imu": {"acc_bias_calib": (0.1, -0.2, 0.05)}}).imu
    mean, sigma = cal.acc_bias_prior()
    assert mean == (0.1, -0.2, 0.05) and sigma == cal.acc_bias_calib_sigma < imu.acc_bias_sigma


def test_calibration_from_flight_metadata_and_sensor_yaml(tmp_path):
    # the simulator's record in flight.yaml
    fl = _flight(tmp_path / "a", metadata={"imu_biases": {"accel_const_mps2": [0.01, -0.02, 0.03]}})
    assert flight_acc_bias(fl) == pytest.approx((0.01, -0.02, 0.03))
    assert conf_for_flight(make_conf(), fl).imu.acc_bias_calib == pytest.approx((0.01, -0.02, 0.03))
    # sensor.yaml wins, and is rotated from the IMU frame into the body frame
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    fl = _flight(tmp_path / "b", {"accelerometer_bias": [0.05, 0.0, -0.01]},
                 {"imu_biases": {"accel_const_mps2": [9, 9, 9]}}, R_body_imu=R)
    assert flight_acc_bias(fl) == pytest.approx((0.0, 0.05, -0.01))
    # none recorded: zero-mean prior; an explicit conf value is never overridden
    fl = _flight(tmp_path / "c")
    assert flight_acc_bias(fl) is None and conf_for_flight(make_conf(), fl).imu.acc_bias_calib is None
    fl = _flight(tmp_path / "d", metadata={"imu_biases": {"accel_const_mps2": [0.01, -0.02, 0.03]}})
    explicit = make_conf("default", {"imu": {"acc_bias_calib": (0.0, 0.0, 0.0)}})
    assert conf_for_flight(explicit, fl).imu.acc_bias_calib == (0.0, 0.0, 0.0)


def test_malformed_calibration_names_the_file(tmp_path):
    fl = _flight(tmp_path / "a", {"accelerometer_bias": [0.1, "x"]})
    with pytest.raises(FlightFormatError, match="sensor.yaml"):
        flight_acc_bias(fl)
