"""A consumer MEMS IMU with no accelerometer calibration in the flight (the usual real flight), through the real
VIO on a real simulated flight: no false resets, drift within bounds, and the vertical bias learned from the data.

The flight: 160x128 at 10 Hz over a generated map, a noisy JPEG camera (read noise 4 DN, 300 e- full well, quality
50, 12 ms exposure), and the consumer IMU of the issue (gyro noise 1.7e-4 rad/s/sqrt(Hz), turn-on bias 2e-3 rad/s;
accelerometer noise 1.5e-3 m/s^2/sqrt(Hz), constant bias 0.04-0.06 m/s^2 per axis); its sensor.yaml carries no
``accelerometer_bias``. Measured with the default settings: drift 0.86 % (range) and 1.04 % (baro), no reset; the
same route with the industrial IMU and a calibration 0.56 % / 0.42 %. The bounds below leave margin for another
machine's floating point (one seed's path is chaotic): the benchmark's per-cell targets (1 % / 2 %) are measured
at 640x512 over 600 m (``bench/vio.py``), not on this 90 m coarse flight."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from vio_helpers import fly_flight

pytestmark = pytest.mark.slow

TRUE_ACC_BIAS = (0.05, -0.04, 0.06)


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from mapbuild.simulate import Pattern
    from mapbuild.simulate import run as simulate
    from mapbuild.synthmap import SynthMapConf
    from mapbuild.synthmap import run as synth

    d = tmp_path_factory.mktemp("vio_consumer")
    ortho = synth(SynthMapConf(size_m=400.0, seed=3, origin=(500000.0, 5300000.0)), d / "a.tif")
    path = Path(simulate({
        "trajectory": {"pattern": Pattern.EIGHT, "altitude_m": 60.0, "speed_mps": 6.0, "duration_s": 20.0,
                       "length_m": 200.0},
        "camera": {"rate_hz": 10.0, "width": 160, "height": 128, "read_noise_dn": 4.0, "full_well_e": 300.0,
                   "image_format": "jpg", "jpeg_quality": 50, "exposure_ms": 12.0},
        "imu": {"gyroscope_noise_density": 1.7e-4, "gyroscope_random_walk": 2.0e-5, "gyro_bias_init_std": 2.0e-3,
                "accelerometer_noise_density": 1.5e-3, "accelerometer_random_walk": 2.0e-4,
                "accel_bias_const": list(TRUE_ACC_BIAS)},
        "seed": 4}, ortho, d / "flight"))
    # a flight without an offline calibration (a simulator that always writes one: remove it)
    f = path / "mav0" / "imu0" / "sensor.yaml"
    y = yaml.safe_load(f.read_text())
    y.pop("accelerometer_bias", None)
    f.write_text(yaml.safe_dump(y, sort_keys=False))
    return path


def _fly(path: Path, use_range: bool) -> tuple[Any, dict[str, float]]:
    from runtime.flight import Flight
    from runtime.vio.conf import make_conf
    from runtime.vio.pipeline import VioEstimator, conf_for_flight, flight_acc_bias

    fl = Flight.open(path)
    assert flight_acc_bias(fl) is None  # nothing to lean on: the bias must come from the data
    conf = conf_for_flight(make_conf("default", {"use_range": use_range, "use_baro": True}), fl)
    assert conf.imu.acc_bias_calib is None
    vio = VioEstimator(fl.camera, conf)
    rep, n = fly_flight(vio, fl, use_range=use_range)
    return vio, {**rep, "n": float(n)}


@pytest.mark.parametrize("use_range,max_drift_pct", [(True, 2.0), (False, 3.0)], ids=["range", "baro"])
def test_consumer_imu_without_calibration_tracks_without_resets(flight: Path, use_range: bool,
                                                                max_drift_pct: float) -> None:
    vio, rep = _fly(flight, use_range)
    assert vio.stats.resets == 0, [r for r in vio.stats.reasons if "reset" in r]
    assert rep["n"] > 100 and rep["drift_pct"] < max_drift_pct, rep
    # the health check saw every window and held: the flight set its own level
    level = vio.backend.residual_level
    assert level.median_px is not None and level.median_px < level.threshold_px
    # the vertical accelerometer bias was learned from the data (against gravity and the range or barometer) from
    # the zero it started at: measured 0.0594 / 0.0608 for 0.06. The horizontal axes trade off against the tilt
    # (observable only with attitude changes, measured 0.015-0.08 for 0.05 / -0.04): not asserted
    b = np.asarray(vio._last_kf.bias_acc)
    assert abs(b[2] - TRUE_ACC_BIAS[2]) < 0.3 * abs(TRUE_ACC_BIAS[2]), b
