"""Configuration of the VIO stages: frozen dataclasses with defaults, named presets merged over them."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

from runtime.config import coerce_enum_fields, resolve


class RansacModel(enum.Enum):
    """Outlier model of the frame-to-frame RANSAC (see :mod:`runtime.vio.frontend` for the measurement)."""

    HOMOGRAPHY = "homography"
    ESSENTIAL = "essential"


class Smoother(enum.Enum):
    """``BATCH`` (default): Levenberg-Marquardt over the window at each keyframe (damped, so it survives
    the window's poor conditioning); ``INCREMENTAL``: iSAM2 fixed-lag smoother (relinearises only what
    changed; undamped, hence ``BackendConf.factorization``; see :mod:`runtime.vio.backend`)."""

    BATCH = "batch"
    INCREMENTAL = "incremental"


class Factorization(enum.Enum):
    """Linear solver of the iSAM2 smoother. ``QR`` factors the whitened Jacobian itself; ``CHOLESKY``
    factors its normal equations, whose condition number is the square of the Jacobian's (see
    :mod:`runtime.vio.backend` for why that matters here)."""

    QR = "QR"
    CHOLESKY = "CHOLESKY"


class LandmarkWindow(enum.Enum):
    """When a landmark leaves the fixed-lag window (is marginalised); see ``Backend._landmark_stamp``."""

    # one lag after it was last seen: a long track keeps its long-baseline constraints (the accurate choice;
    # measured before the ground chain: on short low-resolution flights the other lost scale, 3.4 % -> 26 % on the
    # integration flight; since then no worse there, but see backend.py: this one invents scale information)
    LAST_SEEN = "last-seen"
    # with its oldest observing keyframe: the marginal prior stays on poses only and sparse, ~4x cheaper per
    # keyframe at 640x512 24 Hz (bench/realtime.py); a track outliving the window restarts as a new landmark
    OLDEST_KEYFRAME = "oldest-keyframe"


class Placement(enum.Enum):
    """Where the back end's smoother runs (:mod:`runtime.vio.remote`). ``INLINE``: in the caller's thread, each
    keyframe's frame waits for its update and reports the smoothed state. ``PROCESS``: in a process of its own;
    the keyframe's frame reports the IMU prediction and the smoothed state is taken at the next keyframe, so the
    frame path never waits for an optimisation (GTSAM holds the GIL while it optimises: a thread would not do)."""

    INLINE = "inline"
    PROCESS = "process"


class WhenBusy(enum.Enum):
    """What a keyframe's frame does while the back end's process still updates the keyframe before
    (``Placement.PROCESS``). ``WAIT``: it waits, so that a replay's output does not depend on the machine's timing.
    ``DEFER``: the keyframe moves to a later frame, for at most ``BackendConf.defer_max_s`` (then it waits), so
    that a machine that falls behind postpones keyframes instead of delaying frames. ``AUTO``: ``foundloc run``
    defers when paced or live and waits in a replay as fast as possible; the estimator alone waits."""

    AUTO = "auto"
    WAIT = "wait"
    DEFER = "defer"


@dataclass(frozen=True)
class FrontendConf:
    max_features: int = 180
    grid_cols: int = 8
    grid_rows: int = 6
    min_distance_px: int = 18
    quality_level: float = 0.005
    block_size: int = 5
    klt_win: int = 21
    klt_levels: int = 3
    klt_max_err: float = 30.0
    ransac: RansacModel = RansacModel.HOMOGRAPHY
    ransac_thresh_px: float = 1.5
    min_tracked: int = 25  # below this the frame is "textureless" for the VIO
    kf_parallax_px: float = 18.0  # rotation-compensated median flow since the last keyframe
    kf_min_track_ratio: float = 0.55
    kf_max_dt_s: float = 0.8
    kf_min_dt_s: float = 0.12

    def __post_init__(self) -> None:
        coerce_enum_fields(self)


@dataclass(frozen=True)
class ImuConf:
    """Continuous-time IMU noise (Kalibr/EuRoC densities) and the offline bias calibration."""

    gyro_noise: float = 1.7e-4
    acc_noise: float = 2.0e-3
    gyro_walk: float = 2.0e-5
    acc_walk: float = 3.0e-3
    integration_sigma: float = 1e-4
    # applied to a flight's datasheet densities, then floored: a robustness factor for airframe vibration a
    # datasheet leaves out (measured in pipeline.conf_for_flight with bench/vio.py --imu-consistency)
    noise_inflation: float = 3.0
    min_gyro_noise: float = 1e-4
    min_acc_noise: float = 2e-3
    min_gyro_walk: float = 1e-5
    min_acc_walk: float = 1e-4
    # Offline accelerometer-bias calibration (body frame, m/s^2). None: the flight's own calibration when
    # it records one (imu0/sensor.yaml ``accelerometer_bias``, see ``pipeline.flight_acc_bias``), otherwise zero.
    acc_bias_calib: tuple[float, float, float] | None = None
    acc_bias_sigma: float = 0.05  # m/s^2: spread of an uncalibrated bias about zero (MEMS turn-on bias)
    acc_bias_calib_sigma: float = 0.01  # m/s^2: residual uncertainty once calibrated (temperature, ageing)
    gyro_bias_sigma: float = 5e-3  # rad/s
    # Full-scale range of the chip (the consumer class: MPU-6000 / ICM-20602 +-16 g, +-2000 deg/s; BMI088 +-24 g).
    # A sample at or beyond 98 % of it is clipped (or, from a recorder that does not clip, outside what the chip
    # measures): the increment over it is no measurement, and the estimator bridges it (pipeline, "IMU shock")
    acc_range_mps2: float = 16.0 * 9.80665
    gyro_range_rads: float = 2000.0 * 3.141592653589793 / 180.0
    shock_window_s: float = 1.0  # a window failing this soon after clipped samples failed on them: no reset
    gap_s: float = 0.05  # a hole in the IMU stream longer than this degrades the estimate
    max_gap_s: float = 0.5  # beyond this the estimator resets

    def acc_bias_prior(self) -> tuple[tuple[float, float, float], float]:
        """Mean and per-axis sigma of the accelerometer-bias prior (the paper's calibration prior)."""
        if self.acc_bias_calib is None:
            return (0.0, 0.0, 0.0), self.acc_bias_sigma
        return tuple(float(x) for x in self.acc_bias_calib), self.acc_bias_calib_sigma  # type: ignore[return-value]


@dataclass(frozen=True)
class BackendConf:
    lag_s: float = 3.0
    smoother: Smoother = Smoother.BATCH
    pixel_sigma: float = 1.0
    huber_k: float = 1.5
    max_iterations: int = 8
    range_sigma_m: float = 0.3
    baro_sigma_m: float = 1.5
    # Ground under the keyframes (``Backend._ground_step``): the rangefinder's footprint G[k] ties the range to the
    # landmarks, which is what makes it a scale measurement (see runtime/vio/backend.py); off, the range (or
    # baro) only pins the camera's z and the scale comes from the IMU alone (measured: 4 % off along straight legs)
    ground_factors: bool = True
    # a new landmark's height about the ground under its keyframe (Huber); without a range at the keyframe, in
    # proportion to the camera's height over that ground (scale-invariant: ``backend.relief_factor``)
    ground_relief_sigma_m: float = 2.0
    ground_slope: float = 0.05  # terrain-height change per metre travelled between keyframes (1 sigma)
    ground_step_sigma_m: float = 0.05  # floor of that change per keyframe
    range_bearing_sigma_rad: float = 0.02  # rangefinder beam direction about body -z
    min_landmark_views: int = 2
    min_parallax_deg: float = 0.5
    max_reproj_px: float = 4.0
    max_speed_mps: float = 80.0
    max_acc_bias: float = 1.5
    max_gyro_bias: float = 0.2
    # Consistency with the images (``Backend._check_images``, ``runtime.vio.health``): the estimator resets when the
    # converged window's typical reprojection residual is over a threshold derived from the flight's own measured
    # noise, at ``inconsistent_keyframes`` keyframes in a row: ``window_residual_ratio`` x the median of its healthy
    # windows so far, ``window_residual_track_ratio`` x the tracker's frame-to-frame noise (FrameTracks.track_noise_px),
    # at least the floor, at most the ceiling ``max_window_residual_px`` (which is also the threshold until the first
    # ``window_residual_min_history`` windows have passed); max_window_residual_px 0 turns the check off. Measured on
    # our renderer (160x128 and 640x512): healthy windows 0.2-0.72 px, 2-10x the tracker noise (0.065 px clean,
    # 0.16-0.23 px with a noisy JPEG camera); the divergence of tests/test_vio_health.py 0.2 -> 1.6 px in 4 s, 30 px
    # by 11 s. See runtime/vio/health.py.
    max_window_residual_px: float = 20.0  # five landmark gates (max_reproj_px): no healthy window is that far off
    window_residual_floor_px: float = 4.0  # the landmark gate (max_reproj_px): a typical residual under it is accepted
    window_residual_ratio: float = 3.0
    window_residual_track_ratio: float = 15.0
    window_residual_history: int = 60  # keyframes (~20-40 s): follows a change of scene or light slowly
    window_residual_min_history: int = 3
    inconsistent_keyframes: int = 3
    covariance: bool = True
    covariance_every_s: float = 1.0  # the marginal covariance costs more than an update; IMU growth between
    factorization: Factorization = Factorization.QR
    lm_lambda_initial: float = 1e-5  # Levenberg-Marquardt damping at each keyframe's first iteration
    lm_max_retries: int = 3  # failed damped trials before a continuation iteration stops (Backend._optimise)
    landmark_window: LandmarkWindow = LandmarkWindow.LAST_SEEN
    placement: Placement = Placement.INLINE  # ``foundloc run`` runs it in a process (runtime.localize.conf)
    # A keyframe due while the back end's process still updates the one before (WhenBusy): auto defers it in paced
    # and live runs and waits in a replay as fast as possible (its output then does not depend on the machine)
    when_busy: WhenBusy = WhenBusy.AUTO
    # The longest a keyframe is deferred, then it waits. Paced on the independent flights the update took 63-72 ms
    # (p99 191 ms) against a keyframe every 0.55 s: 0.3 s more gives the back end 1.5x that interval, and a keyframe
    # that late still shares most tracks with the one before (a keyframe comes at least every kf_max_dt_s 0.8 s)
    defer_max_s: float = 0.3

    def __post_init__(self) -> None:
        coerce_enum_fields(self)


@dataclass(frozen=True)
class InitConf:
    window_s: float = 1.0
    static_gyro_std: float = 0.02  # rad/s
    static_acc_std: float = 0.15  # m/s^2
    static_gyro_mean: float = 0.02  # rad/s: above this a steady turn, not rest (gyro turn-on bias is smaller)
    static_flow_px: float = 0.3  # de-rotated image motion per frame below which the camera is at rest
    moving_tilt_sigma_rad: float = 0.1  # covers a 6 deg bank taken for gravity in a steady turn
    static_tilt_sigma_rad: float = 0.01
    moving_speed_sigma: float = 15.0  # m/s, when the initial velocity is unknown
    flow_window_s: float = 5.0  # window of the flow alignment (in motion, no rangefinder)
    # In motion with no rangefinder, a barometer gives the height for the flow velocity, when its altitude
    # is relative to ground level (autopilots report it relative to the take-off point): AGL = baro -
    # baro_ground_m. Without it (or when the ground is far from the take-off elevation), set baro_agl off
    # and the flow-inertial alignment needs a manoeuvre instead.
    baro_agl: bool = True
    baro_ground_m: float = 0.0
    baro_agl_rel_sigma: float = 0.1  # relative uncertainty of that height (terrain relief, baro drift)


@dataclass(frozen=True)
class GateConf:
    """The metric check of the scale before ``tracking`` (:mod:`runtime.vio.flowcheck`): the VIO's displacement
    against the flow's (ground-plane homography translation times the height) over ``baseline_s``, over the last
    ``window_s``. Needs a height: the rangefinder, else the barometer over ground (``InitConf.baro_agl``)."""

    enabled: bool = True
    # 0.5 s: ten times a 20 Hz frame pair, so a per-frame attitude error of the de-rotation (measured +-0.4 px at
    # hover on the independent flights, +-2 m/s per pair) weighs a tenth in velocity; short enough that the
    # frontend keeps most tracks over it at 10 m/s and 70 m
    baseline_s: float = 0.5
    window_s: float = 2.0  # four independent baselines: the scatter (the measured noise) is from them
    min_samples: int = 10
    # the disagreement, in its measured sigmas, beyond which the scale is wrong: 3 (a 2-D normal exceeds it 1.1 % of
    # the time; the sigma is measured on the flight, so a noisier sensor widens the gate with it)
    max_z: float = 3.0
    # the gate passes only once the window's motion resolves the scale this well, so that a 1.3x scale is outside 3
    # sigmas (the independent flights started 18 % and 34 % off over their first 2 s of motion, 1.3x and 2.7x in
    # earlier reports); at rest the scale is not observed and the first start waits for motion
    max_rel_sigma: float = 0.1
    # floors of the sigma: the flat-ground flow metric's own accuracy in a tilted cruise (0.0 +- 0.3 %, measured for
    # initialise.velocity_from_flow) with a 3x margin; and at rest a tenth of a pixel of de-rotation error over the
    # baseline at 70 m (f 270 px): 0.1 * 70 / 270 / 0.5 = 0.05 m/s
    min_rel_sigma: float = 0.01
    min_sigma_mps: float = 0.05
    reinit_keyframes: int = 2  # keyframes in a row outside the gate before the window starts again


@dataclass(frozen=True)
class VioConf:
    frontend: FrontendConf = field(default_factory=FrontendConf)
    imu: ImuConf = field(default_factory=ImuConf)
    backend: BackendConf = field(default_factory=BackendConf)
    init: InitConf = field(default_factory=InitConf)
    gate: GateConf = field(default_factory=GateConf)
    use_range: bool = True
    use_baro: bool = True
    soft_reset_window_s: float = 5.0  # a second failure within this falls back to a full re-initialisation
    max_degraded_s: float = 10.0  # IMU-only propagation longer than this resets the estimator


PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "fast": {"frontend": {"max_features": 120, "klt_levels": 2}, "backend": {"max_iterations": 5}},
    "accurate": {"frontend": {"max_features": 250}, "backend": {"lag_s": 4.0, "max_iterations": 12}},
    "no_altitude": {"use_range": False, "use_baro": False},
    # real time at 24 Hz 640x512 on 2 cores (bench/realtime.py); drift measured on 60 s 24 Hz flights is the
    # default's (0.08 % / 0.32 %), but it is less accurate on low-rate, low-resolution cameras
    "realtime": {"backend": {"landmark_window": "oldest-keyframe"}},
    # the range (or baro) on the camera's z only, the landmarks free in height: for A/B against the ground chain
    "no_ground": {"backend": {"ground_factors": False}},
}


def make_conf(preset: str = "default", overrides: dict[str, Any] | None = None) -> VioConf:
    from runtime.errors import ConfigError

    if preset not in PRESETS:
        raise ConfigError("vio preset", f"unknown preset {preset!r}", hint=f"choose one of {sorted(PRESETS)}")
    return resolve(VioConf, PRESETS[preset], overrides)
