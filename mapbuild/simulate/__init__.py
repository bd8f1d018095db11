"""Flight simulator (``mapbuild simulate``): trajectories, multirotor dynamics, sensors, rendering of camera
frames from an orthophoto, appearance changes. Python API::

    from mapbuild.simulate import run, SimConf
    flight_dir = run({"trajectory": {"pattern": Pattern.EIGHT}, "seed": 3}, "map.tif", "out/flight")

``conf`` is a :class:`SimConf` or a mapping merged over its defaults (nested sections as mappings, Enum
values as their strings, e.g. ``{"trajectory": {"pattern": "rectangle", "start_hover_s": 5}}``).

In memory, without writing a flight (tests, benchmarks)::

    sim = Simulation.create(load_conf({...}), "map.tif")
    sim.traj.position(t), sim.traj.derivative(t, 1)       # ENU position / velocity (quintic spline)
    sim.dyn.R_enu_body(t), sim.dyn.angular_rate_body(t)   # attitude, body rates
    imu = sensors.simulate_imu(sim.dyn, conf.imu, sim.rngs["imu"])   # .gyro/.accel (+ _true, biases)
    sim.camera_pose(t_s)                                  # Pose(R_enu_cam, c_enu) for render.Renderer
"""

from mapbuild.simulate.config import (
    IMU_GRADES,
    AppearanceConf,
    CameraConf,
    DynamicsConf,
    HeadingMode,
    ImageFormat,
    ImuConf,
    ImuGrade,
    Light,
    Pattern,
    Season,
    SensorsConf,
    SimConf,
    Style,
    TrajectoryConf,
    Weather,
    imu_grade_conf,
    load_conf,
)
from mapbuild.simulate.simulator import Simulation, camera_from_conf, run

__all__ = [
    "IMU_GRADES", "AppearanceConf", "CameraConf", "DynamicsConf", "HeadingMode", "ImageFormat", "ImuConf",
    "ImuGrade", "Light", "Pattern",
    "Season", "SensorsConf", "SimConf", "Simulation", "Style", "TrajectoryConf", "Weather", "camera_from_conf",
    "imu_grade_conf", "load_conf",
    "run",
]
