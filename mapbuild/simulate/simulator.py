"""``run(conf, ortho_path, out_dir) -> Path``: simulate one flight over an orthophoto and write it in the
flight recording format (``runtime.flight``)."""

from __future__ import annotations

import dataclasses
import math
import shutil
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from mapbuild import __version__
from mapbuild.errors import OutputError
from mapbuild.simulate import trajectory as trajectory_mod
from mapbuild.simulate.appearance import params_for
from mapbuild.simulate.config import CameraConf, ImageFormat, SimConf, load_conf
from mapbuild.simulate.dynamics import Dynamics
from mapbuild.simulate.render import GroundMap, Pose, Renderer
from mapbuild.simulate.sensors import (
    accel_bias_calibration,
    ground_truth,
    sample_times_ns,
    simulate_imu,
    simulate_scalars,
)
from runtime.camera import PinholeRadTan
from runtime.config import to_dict
from runtime.flight import FlightWriter
from runtime.flight import format as ff
from runtime.frames import R_body_cam_nadir, make_T, rot_x, rot_y, rot_z

F64 = np.ndarray


def camera_from_conf(conf: CameraConf) -> PinholeRadTan:
    if conf.file:
        cam = PinholeRadTan.from_yaml(conf.file)
        return dataclasses.replace(cam, rate_hz=cam.rate_hz or conf.rate_hz)
    cam = PinholeRadTan.from_hfov(conf.width, conf.height, conf.hfov_deg, rate_hz=conf.rate_hz,
                                  distortion=conf.distortion)
    R_body_cam = (rot_x(math.radians(conf.mount_roll_deg)) @ rot_y(-math.radians(conf.mount_pitch_deg))
                  @ R_body_cam_nadir @ rot_z(math.radians(conf.mount_yaw_deg)))
    T = make_T(R_body_cam, conf.lever_arm_m)
    return dataclasses.replace(cam, T_body_cam=tuple(tuple(r) for r in T.tolist()))


def _streams(seed: int) -> dict[str, np.random.Generator]:
    names = ["trajectory", "dynamics", "imu", "sensors", "world", "frames"]
    seeds = np.random.SeedSequence(seed).spawn(len(names))
    return {n: np.random.default_rng(s) for n, s in zip(names, seeds, strict=True)}


@dataclasses.dataclass(eq=False)
class Simulation:
    """Everything a flight is made of, before writing (tests and benchmarks use it directly)."""

    conf: SimConf
    gmap: GroundMap
    camera: PinholeRadTan
    traj: trajectory_mod.Trajectory
    dyn: Dynamics
    rngs: dict[str, np.random.Generator]

    @classmethod
    def create(cls, conf: SimConf, ortho_path: str | Path, gmap: GroundMap | None = None) -> Simulation:
        rngs = _streams(conf.seed)
        gmap = gmap or GroundMap.load(ortho_path, conf.ground_altitude_m)
        camera = camera_from_conf(conf.camera)
        vfov = 2 * math.atan2(camera.height / 2.0, camera.fv)
        footprint = 2 * conf.trajectory.altitude_m * math.tan(vfov / 2)
        traj = trajectory_mod.build(conf.trajectory, gmap.area(conf.trajectory.margin_m), footprint,
                                    rngs["trajectory"])
        return cls(conf, gmap, camera, traj, Dynamics(traj, conf.dynamics, rngs["dynamics"]), rngs)

    def camera_pose(self, t_s: float) -> Pose:
        R_wb = self.dyn.R_enu_body(np.array([t_s]))[0]
        p = self.traj.position(np.array([t_s]))[0]
        T_bc = self.camera.T_body_cam_matrix
        return Pose(R_wb @ T_bc[:3, :3], p + R_wb @ T_bc[:3, 3])

    def image_motion_px(self, t_s: float) -> tuple[float, float]:
        """Where the ground point at the image centre moves during the exposure (pixels)."""
        e = self.conf.camera.exposure_ms * 1e-3
        if e <= 0:
            return 0.0, 0.0
        pose = self.camera_pose(t_s)
        ray = pose.R_enu_cam @ np.array([0.0, 0.0, 1.0])
        if ray[2] >= -1e-6:
            return 0.0, 0.0
        g = pose.c_enu + (-pose.c_enu[2] / ray[2]) * ray
        uv = []
        for dt in (-e / 2, e / 2):
            ps = self.camera_pose(t_s + dt)
            uv.append(self.camera.project(ps.R_enu_cam.T @ (g - ps.c_enu))[0])
        d = uv[1] - uv[0]
        return float(d[0]), float(d[1])


def _exposure_gains(n: int, jitter: float, rng: np.random.Generator) -> F64:
    """Auto exposure hunting: a smooth AR(1) fluctuation around 1 (time constant about 1 s at 24 Hz)."""
    a = 0.96
    x = np.zeros(n)
    e = rng.standard_normal(n) * math.sqrt(1 - a * a)
    for i in range(1, n):
        x[i] = a * x[i - 1] + e[i]
    return 1.0 + jitter * x


_WORKER: tuple[Simulation, Renderer] | None = None


def _render_one(job: tuple[int, int, float]) -> np.ndarray:
    """Frame ``i`` at ``t_ns``: its random stream depends only on (seed, i), so any worker order gives the
    same images."""
    assert _WORKER is not None
    sim, renderer = _WORKER
    i, t_ns, gain = job
    rng = np.random.default_rng(np.random.SeedSequence(sim.conf.seed, spawn_key=(101, i)))
    ts = t_ns * 1e-9 + sim.conf.camera.time_offset_ms * 1e-3
    blur = sim.image_motion_px(ts) if sim.conf.camera.noise else (0.0, 0.0)
    return renderer.render(sim.camera_pose(ts), rng, blur_px=blur, exposure_gain=gain)


def _render_frames(sim: Simulation, renderer: Renderer, jobs: list[tuple[int, int, float]],
                   workers: int) -> Iterator[np.ndarray]:
    global _WORKER
    _WORKER = (sim, renderer)
    try:
        if workers <= 1 or len(jobs) < 2 * workers:
            yield from map(_render_one, jobs)
            return
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        # fork: workers inherit the renderer (map pyramid) without pickling it.
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("fork")) as ex:
            yield from ex.map(_render_one, jobs, chunksize=4)
    finally:
        _WORKER = None


def run(conf: SimConf | Mapping[str, Any] | None, ortho_path: str | Path, out_dir: str | Path,
        progress: Callable[[int, int], None] | None = None) -> Path:
    """Simulate a flight over ``ortho_path`` into ``out_dir`` (a flight folder) and return its path.

    Idempotent: an existing flight written with the same configuration and map is kept; anything else at
    ``out_dir`` is an error unless ``conf.overwrite``. The flight is written to ``OUT.partial`` and renamed
    when complete, so an interrupted run never leaves a flight that looks finished.
    """
    if conf is None or isinstance(conf, Mapping):
        conf = load_conf(conf or {})
    out = Path(out_dir)
    ortho_path = Path(ortho_path)
    conf_dict = to_dict(conf)
    # Settings that do not change the flight's content.
    comparable = {k: v for k, v in conf_dict.items() if k not in ("overwrite", "workers")}
    if out.exists():
        meta_path = out / ff.FLIGHT_YAML
        if not conf.overwrite:
            if meta_path.is_file():
                meta = yaml.safe_load(meta_path.read_text()) or {}
                from mapbuild.simulate.render import file_sha256

                old = {k: v for k, v in (meta.get("config") or {}).items() if k not in ("overwrite", "workers")}
                if old == comparable and meta.get("map", {}).get("sha256") == file_sha256(ortho_path):
                    return out
            raise OutputError(out, "already exists and holds a different flight", hint="pass --overwrite")
    sim = Simulation.create(conf, ortho_path)
    rngs = sim.rngs
    imu = simulate_imu(sim.dyn, conf.imu, rngs["imu"])
    scal = simulate_scalars(sim.dyn, conf.sensors, rngs["sensors"])
    gt = ground_truth(sim.dyn, imu.t_ns)
    origin = sim.gmap.origin
    frame_t = sample_times_ns(sim.traj.duration, sim.camera.rate_hz)
    seen_t = frame_t * 1e-9 + conf.camera.time_offset_ms * 1e-3
    frame_t = frame_t[(seen_t >= 0) & (seen_t <= sim.traj.duration)]  # the scene must exist when seen
    if conf.max_frames is not None:
        frame_t = frame_t[: conf.max_frames]
    params = params_for(conf.appearance)

    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    with FlightWriter(tmp, image_format=conf.camera.image_format.value,
                      jpeg_quality=conf.camera.jpeg_quality) as w:
        calib = accel_bias_calibration(imu, conf.imu, conf.seed)
        w.write_imu(imu.t_ns, imu.gyro, imu.accel, rate_hz=conf.imu.rate_hz, noise=imu.noise,
                    accelerometer_bias=calib)
        w.write_range(scal.range_t_ns, scal.range_m, rate_hz=conf.sensors.range_rate_hz,
                      noise_m=conf.sensors.range_noise_m)
        w.write_baro(scal.baro_t_ns, scal.baro_m, rate_hz=conf.sensors.baro_rate_hz,
                     noise_m=conf.sensors.baro_noise_m)
        w.write_heading(scal.heading_t_ns, scal.heading_deg, rate_hz=conf.sensors.compass_rate_hz,
                        noise_deg=conf.sensors.compass_noise_deg, bias_deg=conf.sensors.compass_bias_deg)
        w.write_groundtruth(gt.t_ns, gt.p_enu, gt.q_wxyz, gt.v_enu, imu.b_gyro, imu.b_accel, origin)
        tg = sample_times_ns(sim.traj.duration, conf.sensors.gnss_rate_hz)
        for folder, times in ((ff.GNSS, tg), (ff.GNSS_CAM, frame_t)):
            lat, lon, alt = origin.to_geodetic(sim.traj.position(times * 1e-9))
            w.write_gnss(times, lat, lon, alt, folder=folder, comment="ground truth, WGS84 ellipsoidal altitude")
        w.write_camera(sim.camera)
        if conf.render:
            renderer = Renderer(sim.gmap, sim.camera, conf.camera, params, rngs["world"])
            gains = _exposure_gains(len(frame_t), conf.camera.auto_exposure_jitter if conf.camera.noise else 0.0,
                                    rngs["frames"])
            jobs = [(i, int(t), float(gains[i])) for i, t in enumerate(frame_t)]
            for i, img in enumerate(_render_frames(sim, renderer, jobs, conf.workers)):
                w.add_frame(jobs[i][1], img)
                if progress is not None:
                    progress(i + 1, len(frame_t))
        meta = {
            "name": conf.name or out.name,
            "simulator": {"tool": "mapbuild simulate", "version": __version__, "seed": conf.seed},
            "conditions": {
                "season": conf.appearance.season.value, "light": conf.appearance.light.value,
                "weather": conf.appearance.weather.value, "style": conf.appearance.style.value,
                "strength": conf.appearance.strength, "altitude_m": conf.trajectory.altitude_m,
                "climb_to_m": conf.trajectory.climb_to_m, "pattern": conf.trajectory.pattern.value,
                "loops": conf.trajectory.loops, "speed_mps": conf.trajectory.speed_mps,
                "heading": conf.dynamics.heading.value, "imu_grade": conf.imu.grade.value,
                "accel_calibration": calib is not None, "camera_rate_hz": sim.camera.rate_hz,
                "distortion": [sim.camera.k1, sim.camera.k2, sim.camera.p1, sim.camera.p2],
                "wind_mps": conf.dynamics.wind_mps,
            },
            "map": {"path": str(ortho_path.resolve()), "sha256": sim.gmap.sha256, "epsg": sim.gmap.epsg,
                    "crs_wkt": sim.gmap.crs_wkt, "gsd_m": sim.gmap.gsd_m,
                    "size_px": [int(sim.gmap.rgb.shape[1]), int(sim.gmap.rgb.shape[0])]},
            "enu": {
                "origin": {"latitude": origin.lat0, "longitude": origin.lon0, "altitude": origin.alt0},
                "definition": "local ENU at the geodetic point of the map centre; the ground is the plane z=0",
                "A_px_enu": sim.gmap.A_px_enu.tolist(),
                "A_px_enu_note": "map pixel-centre (col, row) = A @ (x_e, y_n, 1); affine fit to "
                                 "pixel->CRS->WGS84->ENU",
                "fit_residual_px": sim.gmap.fit_residual_px,
            },
            "trajectory": sim.traj.info,
            "wind": {"mean_enu_mps": sim.dyn.wind_mean.tolist()},
            # the truth; the VIO reads only sensor.yaml (and a calibration only when one was made)
            "imu_biases": {"accel_const_mps2": imu.accel_bias_const.tolist(),
                           **({} if calib is None else {"accel_calibration_mps2": calib.tolist()}),
                           "gyro_initial_radps": imu.b_gyro[0].tolist()},
            "counts": {"frames": int(len(frame_t)) if conf.render else 0, "imu": int(len(imu.t_ns)),
                       "duration_s": float(sim.traj.duration)},
            "appearance_params": dataclasses.asdict(params),
            "config": conf_dict,
        }
        w.write_metadata(meta)
    if out.exists():
        shutil.rmtree(out)
    tmp.rename(out)
    return out


__all__ = ["ImageFormat", "Simulation", "camera_from_conf", "run"]
