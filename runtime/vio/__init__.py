"""Monocular visual-inertial odometry for a nadir camera (FoundLoc's VIO stage). Pure math, no file I/O (the
back end's process talks over a pipe).

Stages (one module each):
    :mod:`~runtime.vio.frontend`    grid Shi-Tomasi corners, gyro-predicted pyramidal KLT, homography RANSAC,
                                    track management, keyframe selection
    :mod:`~runtime.vio.imu`         IMU buffer and GTSAM combined preintegration (mid-step attitude)
    :mod:`~runtime.vio.initialise`  gravity alignment (static / in motion), velocity from flow and range,
                                    flow-inertial alignment (in motion without a rangefinder)
    :mod:`~runtime.vio.backend`     GTSAM fixed-lag smoother: CombinedImuFactor, projection factors to ground
                                    landmarks, accelerometer-bias prior, range / baro altitude factors
    :mod:`~runtime.vio.remote`      the back end in a process of its own (``backend.placement: process``,
                                    what ``foundloc run`` uses): the frame path never waits for the smoother
    :mod:`~runtime.vio.pipeline`    :class:`VioEstimator` state machine (status, resets), ``run_on_flight``
    :mod:`~runtime.vio.metrics`     4-DoF (position + yaw) alignment, drift and scale error
    :mod:`~runtime.vio.synthetic`   analytic trajectories, exact IMU and rendered frames (tests, bench)

Use::

    vio = VioEstimator(camera, make_conf("default"))
    vio.feed_imu(t_ns, gyro, acc); vio.feed_range(t_ns, r)     # in time order
    est = vio.feed_frame(t_ns, image)                          # runtime.types.VioEstimate, one per frame
    if est.is_keyframe: kf = vio.last_keyframe                 # runtime.types.Keyframe for VPR

    for est in run_on_flight(Flight.open(path), conf): ...     # the thin adapter over a flight reader

The odometry frame is gravity-aligned (z up), its yaw and origin are those of the body at initialisation.
"""

from typing import Any

from runtime.vio.conf import PRESETS, RansacModel, Smoother, VioConf, make_conf


def __getattr__(name: str) -> Any:
    # the estimator (and GTSAM) loads on first use: reading a flight's settings needs only the configuration
    if name in ("VioEstimator", "run", "run_on_flight"):
        from runtime.vio import pipeline

        return getattr(pipeline, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["PRESETS", "RansacModel", "Smoother", "VioConf", "VioEstimator", "make_conf", "run", "run_on_flight"]
