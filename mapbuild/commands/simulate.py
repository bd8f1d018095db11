"""``mapbuild simulate``: simulate a flight over an orthophoto (camera frames, IMU, range, baro, compass,
ground truth) in the flight recording format."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from mapbuild.simulate import (
    AppearanceConf,
    CameraConf,
    DynamicsConf,
    HeadingMode,
    ImageFormat,
    ImuGrade,
    Light,
    Pattern,
    Season,
    SimConf,
    Style,
    TrajectoryConf,
    Weather,
    imu_grade_conf,
    run,
)
from runtime.cli_common import OutOpt, OverwriteOpt, SeedOpt, error_boundary
from runtime.errors import ConfigError


@error_boundary
def simulate(
    ortho: Annotated[Path, typer.Option("--ortho", help="Orthophoto GeoTIFF the flight is rendered from.")],
    out: OutOpt,
    pattern: Annotated[Pattern, typer.Option("--pattern", help="Route: eight (~880 m), rectangle (~1000 m), "
                                                               "lawnmower survey or random smooth.")] = Pattern.EIGHT,
    loops: Annotated[int, typer.Option("--loops", help="Loops of the pattern (lawnmower: survey passes).")] = 1,
    altitude: Annotated[float, typer.Option("--altitude", help="Altitude above ground (m).")] = 50.0,
    climb_to: Annotated[float | None, typer.Option("--climb-to", help="Climb smoothly to this altitude (m).")] = None,
    speed: Annotated[float, typer.Option("--speed", help="Ground speed (m/s).")] = 10.0,
    heading: Annotated[HeadingMode, typer.Option("--heading", help="Body heading: north, track or random.")]
    = HeadingMode.NORTH,
    season: Annotated[Season, typer.Option("--season", help="Season change of the world.")] = Season.AS_MAPPED,
    light: Annotated[Light, typer.Option("--light", help="Lighting condition (dusk: dark, flat, noisy).")]
    = Light.NOON,
    weather: Annotated[Weather, typer.Option("--weather", help="Weather condition.")] = Weather.CLEAR,
    style: Annotated[Style, typer.Option("--style", help="Image style: camera response or satellite-like.")]
    = Style.CAMERA,
    strength: Annotated[float, typer.Option("--strength", help="Scale of every condition's effect (0..1.5).")] = 1.0,
    camera: Annotated[Path | None, typer.Option("--camera", help="Camera sensor.yaml (EuRoC pinhole radtan); "
                                                                 "default: 100 deg HFOV global shutter.")] = None,
    width: Annotated[int, typer.Option("--width", help="Image width (px) when no --camera.")] = 640,
    height: Annotated[int, typer.Option("--height", help="Image height (px) when no --camera.")] = 512,
    rate: Annotated[float, typer.Option("--rate", help="Frame rate (Hz) when no --camera.")] = 24.0,
    distortion: Annotated[tuple[float, float], typer.Option(
        "--distortion", help="Radial distortion k1 k2 of the camera when no --camera (rendered and written to "
                             "its sensor.yaml as radial-tangential).")] = (-0.06, 0.008),
    mount_pitch: Annotated[float, typer.Option("--mount-pitch", help="Camera mount tilt forward (deg) about "
                                                                     "body y; 0 = nadir.")] = 0.0,
    mount_roll: Annotated[float, typer.Option("--mount-roll", help="Camera mount rotated about body x (deg, "
                                                                   "right-hand: positive looks left).")] = 0.0,
    mount_yaw: Annotated[float, typer.Option("--mount-yaw", help="Camera turned about its optical axis (deg): "
                                                                 "0 = image-up is body-forward.")] = 0.0,
    imu_grade: Annotated[ImuGrade, typer.Option(
        "--imu-grade", help="IMU sensor grade (docs/sensors.md): tactical (gyro 3.5e-6 rad/s/sqrt(Hz), accel "
                            "1e-4 m/s^2/sqrt(Hz)); industrial (2.3e-5, 4.2e-4; bias 0.02 m/s^2); consumer "
                            "MEMS (1.7e-4, 1.5e-3; gyro bias 2e-3 rad/s, accel bias 0.03-0.06 m/s^2 "
                            "per axis).")] = ImuGrade.INDUSTRIAL,
    accel_calibration: Annotated[bool, typer.Option(
        "--accel-calibration/--no-accel-calibration",
        help="Write an offline accelerometer-bias calibration (imu0 sensor.yaml accelerometer_bias) with the "
             "grade's calibration error; --no-accel-calibration writes none, as on most real flights.")] = True,
    wind: Annotated[float, typer.Option("--wind", help="Mean wind speed (m/s); the multirotor leans into it.")]
    = 3.0,
    gust: Annotated[float, typer.Option("--gust", help="Gust standard deviation per horizontal axis (m/s).")]
    = 1.0,
    duration: Annotated[float | None, typer.Option("--duration", help="Cut the flight after this many seconds "
                                                                     "(random: route duration, default 120).")] = None,
    margin: Annotated[float, typer.Option("--margin", help="The drone stays this far (m) inside the map's "
                                                           "valid extent; about half the frame's ground "
                                                           "footprint keeps no-data out of the frames.")] = 10.0,
    hover: Annotated[float, typer.Option("--hover", help="Hover this many seconds before flying off.")] = 0.0,
    takeoff_accel: Annotated[float, typer.Option("--takeoff-accel", help="Peak acceleration (m/s^2) from the "
                                                                         "--hover to cruise speed.")] = 1.5,
    end_hover: Annotated[float, typer.Option("--end-hover", help="Stop at the end of the flight and hover this "
                                                                 "many seconds (0: end at cruise).")] = 0.0,
    stop_decel: Annotated[float, typer.Option("--stop-decel", help="Peak deceleration (m/s^2) of that stop "
                                                                   "(9.8: a hard stop).")] = 9.8,
    image_format: Annotated[ImageFormat, typer.Option("--format", help="Frame file format.")] = ImageFormat.PNG,
    no_images: Annotated[bool, typer.Option("--no-images", help="Write sensors and ground truth only.")] = False,
    workers: Annotated[int, typer.Option("--workers", help="Processes rendering frames (same result for any).")] = 1,
    seed: SeedOpt = 0,
    overwrite: OverwriteOpt = False,
) -> None:
    """Simulate a multirotor flight over ORTHO and write it to OUT (EuRoC/ASL layout + optional sensors)."""
    if not 0.0 <= strength <= 1.5:
        raise ConfigError("--strength", f"{strength} is outside 0..1.5")
    if not 0.0 <= wind <= 20.0 or not 0.0 <= gust <= 10.0:
        raise ConfigError("--wind" if not 0.0 <= wind <= 20.0 else "--gust", "outside 0..20 m/s (gust 0..10)",
                          hint="a small multirotor cannot hold its route in stronger wind")
    if not 1.0 <= rate <= 240.0:
        raise ConfigError("--rate", f"{rate} Hz is outside 1..240 Hz", hint="real drone cameras record 10-30 Hz")
    if camera is not None and not camera.is_file():
        raise ConfigError("--camera", f"{camera} not found", hint="pass a EuRoC camera sensor.yaml")
    conf = SimConf(
        trajectory=TrajectoryConf(pattern=pattern, loops=loops, altitude_m=altitude, climb_to_m=climb_to,
                                  speed_mps=speed, duration_s=duration, start_hover_s=hover,
                                  start_accel_mps2=takeoff_accel, end_hover_s=end_hover,
                                  end_decel_mps2=stop_decel, margin_m=margin),
        dynamics=DynamicsConf(heading=heading, wind_mps=wind, gust_mps=gust),
        camera=CameraConf(file=str(camera) if camera else None, width=width, height=height, rate_hz=rate,
                          distortion=(distortion[0], distortion[1], 0.0, 0.0), mount_pitch_deg=mount_pitch,
                          mount_roll_deg=mount_roll, mount_yaw_deg=mount_yaw, image_format=image_format),
        imu=imu_grade_conf(imu_grade, accel_calibration=accel_calibration),
        appearance=AppearanceConf(season=season, light=light, weather=weather, style=style, strength=strength),
        seed=seed, render=not no_images, overwrite=overwrite, workers=workers,
    )

    last = [-1]

    def progress(i: int, n: int) -> None:
        pct = 100 * i // n
        if pct // 10 != last[0]:
            last[0] = pct // 10
            typer.echo(f"  frame {i}/{n}", err=True)

    path = run(conf, ortho, out, progress=progress)
    typer.echo(str(path))
