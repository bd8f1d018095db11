"""The barometer-only scale: flow velocity of a tilted camera, the scale-invariant ground tie, one bias prior."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, G, L, X
from vio_helpers import camera

from runtime.frames import GRAVITY_MPS2, rot_x, rot_z
from runtime.vio.backend import Backend, relief_factor
from runtime.vio.conf import make_conf
from runtime.vio.imu import preintegration_params
from runtime.vio.initialise import velocity_from_flow


@pytest.mark.parametrize("tilt_deg", [0.0, 16.0, 25.0])
def test_flow_velocity_of_a_tilted_camera(tilt_deg):
    """A drone in cruise leans into its airspeed, so its nadir camera also moves along its own axis. Exact flow of
    ground points (plane z = 0) seen from 80 m by a camera tilted about a horizontal axis, moving at 10 m/s:
    the speed must come out right (dropping the along-axis motion read it short by ~cos^2(tilt), 7.6 % at 16 deg,
    which a barometer-only VIO then keeps as its scale until the first manoeuvre)."""
    cam = camera()
    K = cam.K
    R_odom_cam = rot_z(0.3) @ rot_x(np.pi + np.radians(tilt_deg))  # camera z down, then tilted
    v = np.array([9.36, -3.51, 0.0])
    dt = 1.0 / 12.0
    c1 = np.array([0.0, 0.0, 80.0])
    c0 = c1 - v * dt
    rng = np.random.default_rng(0)
    uv1 = np.column_stack([rng.uniform(20, 620, 200), rng.uniform(20, 490, 200)])
    rays = (R_odom_cam @ (np.linalg.inv(K) @ np.column_stack([uv1, np.ones(200)]).T)).T
    lam = -c1[2] / rays[:, 2]
    P = c1 + lam[:, None] * rays  # on the ground
    pc0 = (P - c0) @ R_odom_cam  # camera 0 axes (same attitude: no rotation between the frames)
    uv0 = (pc0 / pc0[:, 2:3]) @ K.T
    vel = velocity_from_flow(uv0[:, :2], uv1, K, np.eye(3), dt, 80.0, R_odom_cam)
    assert vel is not None
    assert np.linalg.norm(vel[:2] - v[:2]) < 0.01 * np.linalg.norm(v)


def _tie_values(scale: float) -> gtsam.Values:
    """A camera 50 m over a ground point and three landmarks near the ground, the scene scaled about the camera."""
    cam_t = np.array([1.0, 2.0, 0.3])
    vals = gtsam.Values()
    vals.insert(X(0), gtsam.Pose3(gtsam.Rot3.RzRyRx(0.2, -0.1, 0.5), cam_t))
    vals.insert(G(0), cam_t + scale * (np.array([0.0, 0.0, -49.0]) - cam_t))
    for i, z in enumerate([-48.5, -52.0, -60.0]):
        vals.insert(L(i), cam_t + scale * (np.array([10.0 * i, 3.0, z]) - cam_t))
    return vals


def test_relief_tie_is_scale_invariant_where_the_metric_one_is_not():
    """The landmark-on-the-ground tie measures the landmark's height relative to the camera's height over the
    ground: scaling the scene about the camera leaves it unchanged, whereas the metric tie's residual shrinks
    with the scene (the pull on the scale that a barometer cannot hold)."""
    noise = gtsam.noiseModel.Isotropic.Sigma(1, 2.0)
    metric = gtsam.BetweenFactorPoint3(G(0), L(2), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 2.0))
    for i in range(3):
        f = relief_factor(X(0), G(0), L(i), 50.0, noise)
        r1 = np.asarray(f.unwhitenedError(_tie_values(1.0)))
        r2 = np.asarray(f.unwhitenedError(_tie_values(0.9)))
        assert abs(r1[0]) > 0.1 and r2 == pytest.approx(r1, rel=1e-9)
    assert metric.error(_tie_values(0.9)) < 0.85 * metric.error(_tie_values(1.0))


def test_relief_tie_jacobians_match_numerical():
    vals = _tie_values(1.0)
    f = relief_factor(X(0), G(0), L(1), 50.0, gtsam.noiseModel.Isotropic.Sigma(1, 2.0))
    A, _ = f.linearize(vals).jacobian()
    e0 = np.asarray(f.unwhitenedError(vals))
    cols = []
    for key, dim in [(X(0), 6), (G(0), 3), (L(1), 3)]:
        for d in range(dim):
            dx = np.zeros(dim)
            dx[d] = 1e-6
            moved = gtsam.Values(vals)
            moved.update(key, vals.atPose3(key).retract(dx) if dim == 6 else vals.atPoint3(key) + dx)
            cols.append((np.asarray(f.unwhitenedError(moved)) - e0) / 1e-6)
    assert np.allclose(np.array(cols).T / 2.0, A, atol=1e-6)  # A is whitened (sigma 2 m)


def test_accelerometer_bias_prior_is_applied_once():
    """The calibration is one measurement of the bias: a prior on B[0] only, carried on by the bias random walk
    (a prior on every keyframe accumulates in the marginal and holds the bias far tighter than the calibration)."""
    conf = make_conf("default", {"imu": {"acc_bias_calib": (0.01, 0.02, 0.0)}})
    params = preintegration_params(conf.imu)
    be = Backend(camera(), conf, params)
    T = np.eye(4)
    T[2, 3] = 0.0
    be.start(0, T, np.zeros(3), 0.05, 0.01, np.zeros(3), None)
    bias = gtsam.imuBias.ConstantBias(np.array([0.01, 0.02, 0.0]), np.zeros(3))
    for k in range(1, 5):
        pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
        for _ in range(40):
            pim.integrateMeasurement(np.array([0.0, 0.0, GRAVITY_MPS2]) + bias.accelerometer(), np.zeros(3), 0.005)
        be.add_keyframe(int(k * 0.2e9), pim, None, None, 0.0)
    graph = be.smoother.getFactors()
    priors = [graph.at(i) for i in range(graph.size())
              if graph.at(i) is not None and isinstance(graph.at(i), gtsam.PriorFactorConstantBias)]
    assert len(priors) == 1 and priors[0].keys()[0] == B(0)
