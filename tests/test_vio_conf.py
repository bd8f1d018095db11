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


def test_calibration_from_sensor_yaml_never_from_the_simulators_truth(tmp_path):
    # the simulator's record of the TRUE bias in flight.yaml is no calibration: a real flight has no such thing
    fl = _flight(tmp_path / "a", metadata={"imu_biases": {"accel_const_mps2": [0.01, -0.02, 0.03]}})
    assert flight_acc_bias(fl) is None
    assert conf_for_flight(make_conf(), fl).imu.acc_bias_calib is None
    # sensor.yaml holds the calibration, and is rotated from the IMU frame into the body frame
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


def test_simulator_writes_a_calibration_with_a_calibration_error(tmp_path):
    """``mapbuild simulate`` writes sensor.yaml ``accelerometer_bias`` = true constant bias + a calibration error
    of ``accel_bias_calibration_std`` per axis (its own random stream), and that is what the VIO reads."""
    from types import SimpleNamespace

    from mapbuild.simulate import run
    from mapbuild.simulate.config import ImuConf
    from mapbuild.simulate.sensors import accel_bias_calibration
    from mapbuild.simulate.testmaps import make_test_map
    from runtime.flight import Flight

    conf = ImuConf()
    assert conf.accel_bias_calibration_std is not None and conf.accel_bias_calibration_std > 0
    truth = SimpleNamespace(accel_bias_const=np.array([0.02, -0.01, 0.03]))
    err = np.array([accel_bias_calibration(truth, conf, seed) for seed in range(400)]) - truth.accel_bias_const
    assert abs(err.mean()) < 0.2 * conf.accel_bias_calibration_std
    assert err.std() == pytest.approx(conf.accel_bias_calibration_std, rel=0.15)
    assert accel_bias_calibration(truth, ImuConf(accel_bias_calibration_std=None), 0) is None

    ortho = make_test_map(tmp_path / "m.tif", size_m=500.0, gsd_m=1.0, seed=7)
    out = run({"camera": {"width": 48, "height": 32}, "render": False, "seed": 3,
               "trajectory": {"duration_s": 1.0, "pattern": "random"}}, ortho, tmp_path / "fl")
    fl = Flight.open(out)
    true_b = np.array(fl.metadata["imu_biases"]["accel_const_mps2"])
    calib = np.array(flight_acc_bias(fl))
    assert calib == pytest.approx(fl.metadata["imu_biases"]["accel_calibration_mps2"])
    assert 0 < np.abs(calib - true_b).max() < 5 * conf.accel_bias_calibration_std
