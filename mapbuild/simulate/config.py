"""Configuration of ``mapbuild simulate``: frozen dataclasses with realistic defaults, merged with
:func:`runtime.config.resolve`. The resolved configuration is written into every flight's ``flight.yaml``.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from runtime.config import coerce_fields, resolve
from runtime.errors import ConfigError


class Pattern(enum.Enum):
    EIGHT = "eight"  # the paper's "Pattern Eight", about 880 m per loop
    RECTANGLE = "rectangle"  # the paper's "Pattern Rectangle", about 1000 m per loop
    LAWNMOWER = "lawnmower"  # survey lines with U-turns
    RANDOM = "random"  # random smooth route


class HeadingMode(enum.Enum):
    NORTH = "north"  # body x fixed to true north (the paper's flights)
    TRACK = "track"  # body x along the velocity
    RANDOM = "random"  # random initial heading with a slow random wander


class Season(enum.Enum):
    AS_MAPPED = "as-mapped"  # vegetation as in the orthophoto
    GREEN = "green"  # lush spring/summer green
    DRY = "dry"  # late summer: yellow-brown, less saturated vegetation
    AUTUMN = "autumn"  # patchy orange/red foliage
    SNOW = "snow"  # sparse snow on open ground and vegetation


class Light(enum.Enum):
    NOON = "noon"  # neutral exposure and white balance
    BRIGHT = "bright"  # over-exposed, harsh
    DIM = "dim"  # under-exposed, noisy
    LOW_SUN = "low-sun"  # warm, darker, brightness gradient across the frame
    CLOUD_SHADOWS = "cloud-shadows"  # large soft moving-cloud shadows on the ground
    DUSK = "dusk"  # after sunset: dark, flat, cool skylight, high sensor gain (noisy), longer exposure


class Weather(enum.Enum):
    CLEAR = "clear"
    HAZE = "haze"  # aerosol haze with airlight (range-dependent)
    OVERCAST = "overcast"  # flat light: lower contrast and saturation, cool
    RAIN = "rain"  # wet darker ground, haze, rain streaks


class Style(enum.Enum):
    SATELLITE = "satellite"  # the drone sees the map's own colours and sharpness
    CAMERA = "camera"  # a drone camera's response: sharper, different tone curve and colour matrix


class ImuGrade(enum.Enum):
    """Named IMU sensor grades (numbers in :data:`IMU_GRADES` and docs/sensors.md)."""

    TACTICAL = "tactical"  # fibre-optic gyros, servo accelerometers
    INDUSTRIAL = "industrial"  # a good MEMS unit (Epson M-G365 class): the simulator's defaults
    CONSUMER = "consumer"  # a flight-controller MEMS chip (MPU/ICM/BMI class), as on most small drones


class ImageFormat(enum.Enum):
    PNG = "png"
    JPG = "jpg"


@dataclass(frozen=True)
class TrajectoryConf:
    pattern: Pattern = Pattern.EIGHT
    loops: int = 1
    altitude_m: float = 50.0  # above the (flat) ground
    climb_to_m: float | None = None  # climb smoothly to this altitude during the flight
    climb_rate_mps: float = 2.0
    speed_mps: float = 10.0
    length_m: float | None = None  # one loop's length; None: eight 880 m, rectangle 1000 m
    duration_s: float | None = None  # random: route duration (default 120 s); others: cut after this time
    margin_m: float = 10.0  # the drone stays this far inside the map's extent
    scale_to_fit: bool = True  # shrink a pattern that does not fit the map (recorded in flight.yaml)
    max_tilt_deg: float = 30.0  # turns tighter than this needs at the given speed are rejected
    smoothing_s: float = 1.5  # Gaussian time smoothing of the route (makes it C-infinity)
    lawnmower_spacing_m: float | None = None  # None: 60 % of the frame's ground footprint
    lawnmower_area_m: tuple[float, float] | None = None  # None: as much of the map as fits, up to 600 x 400 m
    center_enu: tuple[float, float] | None = None  # pattern centre; None: random inside the map
    rotation_deg: float | None = None  # pattern rotation; None: random
    start_phase: float | None = None  # where on a closed loop to start, 0..1; None: random
    start_hover_s: float = 0.0  # hover this long at the start, then accelerate (VIO initialisation)
    start_accel_mps2: float = 1.5  # peak acceleration from hover to cruise
    # a stop at the end: at most this deceleration (m/s^2; 1 g ~ a hard stop, the drone pitched back ~45 deg), then
    # end_hover_s of hover; 0: no stop (the flight ends at cruise)
    end_hover_s: float = 0.0
    end_decel_mps2: float = 9.8


@dataclass(frozen=True)
class DynamicsConf:
    heading: HeadingMode = HeadingMode.NORTH
    wind_mps: float = 3.0  # mean wind speed (direction random by seed)
    gust_mps: float = 1.0  # gust standard deviation per horizontal axis
    drag_per_s: float = 0.25  # linear air drag of the airframe (m/s^2 per m/s of airspeed)
    vibration_deg: float = 0.05  # angular vibration amplitude per axis
    vibration_hz: tuple[float, ...] = (7.3, 11.9, 16.1)
    heading_wander_deg: float = 30.0  # heading=random: slow wander amplitude around the initial heading


@dataclass(frozen=True)
class CameraConf:
    """Global-shutter nadir camera like the paper's payload. ``file`` (a sensor.yaml) overrides the model."""

    file: str | None = None
    width: int = 640
    height: int = 512
    hfov_deg: float = 100.0
    rate_hz: float = 24.0
    distortion: tuple[float, float, float, float] = (-0.06, 0.008, 0.0, 0.0)  # k1, k2, p1, p2 (radial-tangential)
    # Mounting (written as the camera's T_BS): at zero the camera looks straight down with image-up =
    # body-forward (x); the tilts rotate it about body y (pitch, positive looks forward) and body x
    # (roll, right-hand: positive looks left); yaw turns the image about the optical axis (positive:
    # image-up turns from body-forward towards body-right). R_body_cam = Rx(roll) Ry(-pitch) R_nadir Rz(yaw).
    mount_pitch_deg: float = 0.0
    mount_roll_deg: float = 0.0
    mount_yaw_deg: float = 0.0
    lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # camera position in the body frame
    exposure_ms: float = 4.0  # motion blur integrates over this time
    time_offset_ms: float = 0.0  # frames show the scene at t + offset but are stamped t (camera-IMU delay)
    image_format: ImageFormat = ImageFormat.PNG
    jpeg_quality: int = 90
    read_noise_dn: float = 0.5  # Gaussian read noise in linear 8-bit DN (about 3 DN in deep shadows after gamma)
    full_well_e: float = 2500.0  # photo-electrons at saturation (sets shot noise; lower = noisier)
    vignetting: float = 0.35  # 0: none, 1: full cos^4 fall-off
    auto_exposure_jitter: float = 0.03  # relative frame-to-frame exposure fluctuation
    nodata_rgb: tuple[int, int, int] = (0, 0, 0)  # colour of pixels that see outside the map
    noise: bool = True  # False: no sensor noise, blur or exposure jitter (geometry tests)


@dataclass(frozen=True)
class ImuConf:
    """The IMU. Defaults are the ``industrial`` grade (:data:`IMU_GRADES`), like an Epson M-G365 (datasheet:
    gyro angle random walk 0.08 deg/sqrt(h) = 2.3e-5 rad/s/sqrt(Hz), bias instability 1.2 deg/h; accelerometer
    velocity random walk 0.025 m/s/sqrt(h) = 4.2e-4 m/s^2/sqrt(Hz), bias instability 12 ug). The random walks
    are the usual Kalibr-style continuous densities derived from the bias instabilities, rounded up.

    ``grade`` names the preset the numbers came from; :func:`load_conf` expands a layer's ``imu.grade`` into
    the preset's numbers (keys given beside it in the same layer win)."""

    grade: ImuGrade = ImuGrade.INDUSTRIAL
    rate_hz: float = 200.0
    gyroscope_noise_density: float = 2.3e-5  # rad s^-1 Hz^-1/2
    gyroscope_random_walk: float = 1.0e-6  # rad s^-2 Hz^-1/2
    accelerometer_noise_density: float = 4.2e-4  # m s^-2 Hz^-1/2
    accelerometer_random_walk: float = 2.0e-5  # m s^-3 Hz^-1/2
    gyro_bias_init_std: float = 5.0e-5  # rad/s per axis, turn-on bias (about 10 deg/h)
    accel_bias_const_std: float = 0.02  # m/s^2 per axis: a constant (turn-on) bias a calibration can remove
    # m/s^2: when set, each axis's constant bias has a magnitude drawn uniformly in [lo, hi] and a random
    # sign (instead of the Gaussian of accel_bias_const_std): a consumer chip's bias is rarely near zero
    accel_bias_const_range: tuple[float, float] | None = None
    accel_bias_const: tuple[float, float, float] | None = None  # explicit constant bias (overrides the draw)
    # Whether the flight carries an offline calibration of that constant bias (sensor.yaml
    # ``accelerometer_bias``). Real flights usually do not: then nothing is written and the VIO must
    # estimate the bias from the data.
    accel_calibration: bool = True
    # m/s^2 per axis: error of that calibration (what it leaves after temperature and turn-on changes);
    # None also means no calibration
    accel_bias_calibration_std: float | None = 0.01
    noise: bool = True  # False: exact specific force and rate (no noise, no bias)


# Sensor grades: overrides of ImuConf. Noise densities are white-noise densities (Allan deviation at 1 s
# for a 1 Hz bandwidth), random walks the Kalibr-style bias random-walk densities. The numbers are from the
# datasheets of each class's typical parts (docs/sensors.md gives the derivation).
IMU_GRADES: dict[ImuGrade, dict[str, Any]] = {
    # KVH 1750 class: gyro ARW 0.012 deg/sqrt(h) = 3.5e-6 rad/s/sqrt(Hz), bias instability 0.1 deg/h;
    # accelerometer VRW 0.006 m/s/sqrt(h) = 1.0e-4 m/s^2/sqrt(Hz), turn-on bias about 0.5 mg
    ImuGrade.TACTICAL: {
        "gyroscope_noise_density": 3.5e-6, "gyroscope_random_walk": 1.0e-7,
        "accelerometer_noise_density": 1.0e-4, "accelerometer_random_walk": 2.0e-6,
        "gyro_bias_init_std": 5.0e-6, "accel_bias_const_std": 0.005, "accel_bias_calibration_std": 0.002,
    },
    ImuGrade.INDUSTRIAL: {},  # the ImuConf defaults
    # MPU-6000 / ICM-20602 / BMI088 class: gyro noise 0.01 deg/s/sqrt(Hz) = 1.7e-4 rad/s/sqrt(Hz), turn-on
    # bias 2e-3 rad/s (0.1 deg/s) per axis, bias instability about 10 deg/h; accelerometer noise
    # 150 ug/sqrt(Hz) = 1.5e-3 m/s^2/sqrt(Hz), turn-on bias 3-6 mg (0.03-0.06 m/s^2) per axis
    ImuGrade.CONSUMER: {
        "gyroscope_noise_density": 1.7e-4, "gyroscope_random_walk": 2.0e-5,
        "accelerometer_noise_density": 1.5e-3, "accelerometer_random_walk": 2.0e-4,
        "gyro_bias_init_std": 2.0e-3, "accel_bias_const_range": (0.03, 0.06),
        "accel_bias_calibration_std": 0.015,
    },
}


def imu_grade_conf(grade: ImuGrade, **overrides: Any) -> ImuConf:
    """The :class:`ImuConf` of ``grade`` with ``overrides`` on top."""
    return resolve(ImuConf, {"grade": grade}, IMU_GRADES[grade], overrides)


@dataclass(frozen=True)
class SensorsConf:
    range_rate_hz: float = 20.0
    range_noise_m: float = 0.05
    range_max_m: float = 200.0
    baro_rate_hz: float = 25.0
    baro_noise_m: float = 0.15
    baro_drift_m_per_sqrt_s: float = 0.02  # random-walk drift
    baro_offset_m: float = 0.0
    compass_rate_hz: float = 10.0
    compass_noise_deg: float = 1.0
    compass_bias_deg: float = 2.0
    gnss_rate_hz: float = 1.0  # gnss0 (ground truth, like the paper's GPS); gnss_cam0 is at frame rate
    noise: bool = True


@dataclass(frozen=True)
class AppearanceConf:
    season: Season = Season.AS_MAPPED
    light: Light = Light.NOON
    weather: Weather = Weather.CLEAR
    style: Style = Style.CAMERA
    strength: float = 1.0  # scales every condition's effect, 0 (none) .. 1 (preset) .. 1.5 (extreme)


@dataclass(frozen=True)
class SimConf:
    trajectory: TrajectoryConf = field(default_factory=TrajectoryConf)
    dynamics: DynamicsConf = field(default_factory=DynamicsConf)
    camera: CameraConf = field(default_factory=CameraConf)
    imu: ImuConf = field(default_factory=ImuConf)
    sensors: SensorsConf = field(default_factory=SensorsConf)
    appearance: AppearanceConf = field(default_factory=AppearanceConf)
    seed: int = 0
    name: str | None = None
    ground_altitude_m: float = 0.0  # ellipsoidal height of the flat ground (the ENU origin's altitude)
    render: bool = True  # False: write sensors and ground truth only (fast IMU/trajectory tests)
    max_frames: int | None = None
    workers: int = 1  # processes rendering frames (same images for any number)
    overwrite: bool = False


def coerce(cls: type[Any], d: Mapping[str, Any]) -> dict[str, Any]:
    """A mapping (e.g. ``flight.yaml``'s ``config`` or CLI overrides) with Enum values given by their value and
    tuples given as lists, converted to the field types of ``cls``; unknown keys are left for ``resolve`` to
    reject."""
    return coerce_fields(cls, d)


def _expand_grade(layer: Mapping[str, Any]) -> dict[str, Any]:
    """``layer`` with an ``imu.grade`` replaced by the grade's numbers under the layer's own ``imu`` keys."""
    out = dict(layer)
    imu = out.get("imu")
    if isinstance(imu, Mapping) and imu.get("grade") is not None:
        try:
            grade = ImuGrade(imu["grade"])
        except ValueError:
            raise ConfigError("imu.grade", f"{imu['grade']!r} is not a sensor grade",
                              hint=f"one of {[g.value for g in ImuGrade]}") from None
        out["imu"] = {**IMU_GRADES[grade], **imu, "grade": grade}
    return out


def load_conf(*layers: Mapping[str, Any] | None) -> SimConf:
    """:class:`SimConf` from mappings merged over the defaults (values may be plain YAML/JSON types).
    A layer's ``imu.grade`` brings that grade's numbers (:data:`IMU_GRADES`) with it."""
    return resolve(SimConf, *[coerce(SimConf, _expand_grade(layer)) if layer else None for layer in layers])
