"""Sensor models: IMU (white noise + bias random walk + constant accelerometer bias), rangefinder,
barometer, compass, and ground truth (full state, GNSS positions).

IMU noise follows the continuous-time model used by Kalibr and EuRoC ``sensor.yaml`` files: for a sample
period ``dt`` the white noise has standard deviation ``noise_density / sqrt(dt)`` and the bias takes steps of
``random_walk * sqrt(dt)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from mapbuild.simulate.config import ImuConf, SensorsConf
from mapbuild.simulate.dynamics import Dynamics
from runtime.flight import ImuNoise
from runtime.frames import yaw_rad_to_heading_deg

F64 = NDArray[Any]  # numpy dtype algebra defeats mypy here; float64 by convention
I64 = NDArray[np.int64]


def sample_times_ns(duration_s: float, rate_hz: float) -> I64:
    """Sample instants ``round(k * 1e9 / rate)`` up to ``duration_s`` (integer ns, one clock for all)."""
    n = int(math.floor(duration_s * rate_hz + 1e-9)) + 1
    return np.round(np.arange(n) * (1e9 / rate_hz)).astype(np.int64)


@dataclass(frozen=True, eq=False)
class ImuSamples:
    t_ns: I64
    gyro: F64
    accel: F64
    gyro_true: F64
    accel_true: F64
    b_gyro: F64  # (N,3) total gyro bias
    b_accel: F64  # (N,3) total accelerometer bias (constant + random walk)
    accel_bias_const: F64
    noise: ImuNoise


def imu_noise(conf: ImuConf) -> ImuNoise:
    return ImuNoise(conf.gyroscope_noise_density, conf.gyroscope_random_walk,
                    conf.accelerometer_noise_density, conf.accelerometer_random_walk)


def simulate_imu(dyn: Dynamics, conf: ImuConf, rng: np.random.Generator, chunk: int = 20000) -> ImuSamples:
    t_ns = sample_times_ns(dyn.traj.duration, conf.rate_hz)
    t = t_ns * 1e-9
    gyro_true = np.empty((len(t), 3))
    accel_true = np.empty((len(t), 3))
    for s in range(0, len(t), chunk):
        tt = t[s: s + chunk]
        R = dyn.R_enu_body(tt)
        gyro_true[s: s + chunk] = dyn.angular_rate_body(tt)
        accel_true[s: s + chunk] = dyn.specific_force_body(tt, R)
    n = len(t)
    dt = 1.0 / conf.rate_hz
    # Draw every random number even when noise is off, so switching noise does not change other sensors.
    wg = rng.standard_normal((n, 3))
    wa = rng.standard_normal((n, 3))
    bg_steps = rng.standard_normal((n, 3))
    ba_steps = rng.standard_normal((n, 3))
    bg0 = rng.standard_normal(3) * conf.gyro_bias_init_std
    ba_const = rng.standard_normal(3) * conf.accel_bias_const_std
    if conf.accel_bias_const_range is not None:
        lo, hi = conf.accel_bias_const_range
        ba_const = np.sign(ba_const + (ba_const == 0)) * rng.uniform(lo, hi, 3)
    if conf.accel_bias_const is not None:
        ba_const = np.asarray(conf.accel_bias_const, float)
    if not conf.noise:
        zero = np.zeros((n, 3))
        return ImuSamples(t_ns, gyro_true.copy(), accel_true.copy(), gyro_true, accel_true, zero, zero.copy(),
                          np.zeros(3), imu_noise(conf))
    bg_steps[0] = 0.0
    ba_steps[0] = 0.0
    b_g = bg0 + np.cumsum(bg_steps * conf.gyroscope_random_walk * math.sqrt(dt), axis=0)
    b_a = ba_const + np.cumsum(ba_steps * conf.accelerometer_random_walk * math.sqrt(dt), axis=0)
    gyro = gyro_true + b_g + wg * conf.gyroscope_noise_density / math.sqrt(dt)
    accel = accel_true + b_a + wa * conf.accelerometer_noise_density / math.sqrt(dt)
    return ImuSamples(t_ns, gyro, accel, gyro_true, accel_true, b_g, b_a, ba_const, imu_noise(conf))


def accel_bias_calibration(imu: ImuSamples, conf: ImuConf, seed: int) -> F64 | None:
    """What an offline calibration of the IMU reports for its constant accelerometer bias (IMU frame): the
    true constant bias plus a calibration error of ``accel_bias_calibration_std`` per axis, or None when no
    calibration is simulated. Its own random stream (from ``seed``), so that it changes no other sensor."""
    if not conf.accel_calibration or conf.accel_bias_calibration_std is None:
        return None
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(202,)))
    err = rng.standard_normal(3) * float(conf.accel_bias_calibration_std) if conf.noise else np.zeros(3)
    return np.asarray(imu.accel_bias_const, float) + err


@dataclass(frozen=True, eq=False)
class ScalarSensors:
    range_t_ns: I64
    range_m: F64
    baro_t_ns: I64
    baro_m: F64
    heading_t_ns: I64
    heading_deg: F64


def heading_deg_of(R: F64) -> F64:
    """Compass heading (deg) of the body x axis projected on the horizontal plane."""
    return np.asarray(yaw_rad_to_heading_deg(np.arctan2(R[:, 1, 0], R[:, 0, 0])), dtype=float)


def simulate_scalars(dyn: Dynamics, conf: SensorsConf, rng: np.random.Generator) -> ScalarSensors:
    T = dyn.traj.duration
    on = 1.0 if conf.noise else 0.0
    # Rangefinder along body -z to the flat ground z = 0.
    tr = sample_times_ns(T, conf.range_rate_hz)
    R = dyn.R_enu_body(tr * 1e-9)
    pz = dyn.traj.position(tr * 1e-9)[:, 2]
    cos_tilt = R[:, 2, 2]
    rng_m = pz / np.maximum(cos_tilt, 1e-6) + on * conf.range_noise_m * rng.standard_normal(len(tr))
    ok = (cos_tilt > 0.1) & (rng_m < conf.range_max_m) & (rng_m > 0)
    # Barometer: altitude with a random-walk drift and white noise.
    tb = sample_times_ns(T, conf.baro_rate_hz)
    zb = dyn.traj.position(tb * 1e-9)[:, 2]
    steps = rng.standard_normal(len(tb)) * conf.baro_drift_m_per_sqrt_s * math.sqrt(1.0 / conf.baro_rate_hz)
    steps[0] = 0.0
    baro = zb + on * (conf.baro_offset_m + np.cumsum(steps) + conf.baro_noise_m * rng.standard_normal(len(tb)))
    # Compass: heading with a constant bias and white noise.
    th = sample_times_ns(T, conf.compass_rate_hz)
    hd = heading_deg_of(dyn.R_enu_body(th * 1e-9))
    hd = np.mod(hd + on * (conf.compass_bias_deg + conf.compass_noise_deg * rng.standard_normal(len(th))), 360.0)
    return ScalarSensors(tr[ok], rng_m[ok], tb, baro, th, hd)


@dataclass(frozen=True, eq=False)
class GroundTruthSamples:
    t_ns: I64
    p_enu: F64
    q_wxyz: F64
    v_enu: F64
    R_enu_body: F64


def ground_truth(dyn: Dynamics, t_ns: I64) -> GroundTruthSamples:
    t = t_ns * 1e-9
    R = dyn.R_enu_body(t)
    q = Rotation.from_matrix(R).as_quat()[:, [3, 0, 1, 2]]
    q = q * np.where(q[:, :1] < 0, -1.0, 1.0)
    # Keep the quaternion sign continuous (consumers interpolate).
    flips = np.concatenate([[1.0], np.sign(np.sum(q[1:] * q[:-1], axis=1))])
    q = q * np.cumprod(np.where(flips == 0, 1.0, flips))[:, None]
    return GroundTruthSamples(t_ns, dyn.traj.position(t), q, dyn.traj.derivative(t, 1), R)
