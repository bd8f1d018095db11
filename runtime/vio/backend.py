"""Sliding-window visual-inertial smoother on GTSAM (keyframe states X, V, B; ground landmarks L).

Factors per keyframe k (a fixed-lag factor graph in the sense of the FoundLoc paper's VIO, Sec. III-A):
- ``CombinedImuFactor(X[k-1], V[k-1], X[k], V[k], B[k-1], B[k])``: preintegrated IMU with bias
  random walk (Forster et al. 2017);
- the accelerometer-bias prior from offline calibration (the paper's remedy for failures at speed, where
  an unconstrained bias absorbs scale), once, on the window's first bias ``B[0]`` (``start``): the bias
  random walk carries it on and the marginalisation keeps it. It used to be repeated on every keyframe
  with its sigma inflated by sqrt(keyframes per lag), meant as one calibration's worth per window; but
  the marginal prior keeps every window's share, so over a flight the bias was held to about a sixth
  of the calibration's sigma (steady state of those priors against the bias walk: 0.0016 for 0.01 m/s^2)
  and could not learn a 2-sigma calibration error from the turns (measured: a 1 km barometer-only
  lawnmower kept 0.015 m/s^2 of its 0.021 error to the end; prior once: 0.003);
- ``GenericProjectionFactorCal3_S2(X[k], L[j])`` with the camera extrinsics, Huber-robust, for every
  tracked ground point seen in at least two keyframes with enough parallax. Explicit landmarks
  rather than smart factors keep the fixed-lag marginalisation exact: a landmark leaves the window
  (is marginalised) one lag after it was last seen (``LandmarkWindow.LAST_SEEN``, the default), or with
  its oldest observing keyframe (``OLDEST_KEYFRAME``, preset ``realtime``: the marginal prior stays on poses
  only and sparse, see ``Backend._landmark_stamp``; a longer track restarts as a new landmark);
- the ground chain (``BackendConf.ground_factors``, default; see ``_ground_step``): a point ``G[k]`` per
  keyframe where the rangefinder's beam (body -z) meets the ground, a ``BearingRangeFactor3D(X[k], G[k])``
  with the measured range, a random walk of the ground's height from ``G[k-1]`` over the distance flown
  (near-flat ground), and each new landmark tied in height to ``G[k]`` (Huber, ``ground_relief_sigma_m``).
  This is what makes the range a *scale* measurement: it fixes the camera's height over the tracked
  ground points. The earlier model, a ``GPSFactor`` on ``z(X[k]) = z_ground + range * cos(tilt)`` (still
  used with ``ground_factors`` off), fixed only the camera's z, left the landmarks free in height, so the
  scale came from the IMU alone: measured on a 1 km lawnmower at 80 m, the landmarks settled 6 m above the
  true ground and the speed was 8 % short along the straight legs (scale error 4.1 %, now 0.1 %);
- barometer, when there is no rangefinder: ``z(X[k]) = baro - baro_0`` as a ``GPSFactor`` whose horizontal
  sigmas are effectively infinite; the ground chain (started at the baro's height over the take-off
  ground) then carries the ground's height between keyframes. There nothing measures the camera's height
  over ``G[k]``, so the landmark ties are scale-invariant (``relief_factor``): a metric tie pulls the scale
  down with every landmark (measured with the bias-prior and flow-velocity fixes, 1 km lawnmowers at 80 and 50 m: scale
  error 2.34 / 2.35 % before, 1.22 / 0.02 % after). What is left there is the information: in a straight
  cruise at constant speed nothing measures the scale (the IMU sees no acceleration, the baro no height
  change), so it holds only what the initial height prior (10 %) gave. Measured on that lawnmower (80 m, first
  leg 500 m straight), the speed's marginal sigma at 12.8 s: 8.3 % from a full batch over all data since the
  start (``lag_s`` 100), i.e. no information gained; 7.4 % in the 3 s window with
  ``LandmarkWindow.OLDEST_KEYFRAME``; but 2.1 % with the default ``LAST_SEEN``, whose speed error was then
  -3.1 % (full batch -0.3 %). So the default window *manufactures* scale information when keyframes are
  marginalised under landmarks that stay (the inconsistency of sliding-window estimators that first-estimate
  Jacobians address), and is confidently wrong by 1.5 of its own sigmas until the first turn makes the
  scale observable (``bench/vio.py --scale-sigma``). ``OLDEST_KEYFRAME`` is consistent there, but its scale
  is then free along the leg and the flight's scale error is no better (1.37 %).

The window is a ``BatchFixedLagSmoother`` (Levenberg-Marquardt over the window, marginalisation of
everything older than ``lag_s`` into a Gaussian prior), so the cost per keyframe stays bounded. Its iterations
stop once the window has converged (``Backend._optimise``: the smoother's own loop spent most of its time in
damped searches at the minimum) and the pose covariance is read off the root of one elimination
(``Backend._window_marginal``); measured at 640x512 12 Hz, one core: 16 -> 39 frames/s, same drift.

Why batch and not iSAM2 (``Smoother.INCREMENTAL``), measured: with iSAM2's default Cholesky, 5 of 8
benchmark runs threw ``IndeterminantLinearSystem`` (and reset) although the window's problem is well
posed: the Hessian of the window at the failure (all factors, at the linearisation point) is positive
definite, with no variable lacking factors, but its condition number is 1e13. Its largest eigenvalues
(3e10) are the bias random walk between consecutive keyframes (``CombinedImuFactor``: a tactical-grade
gyro walk over 0.3 s), its smallest (3e-3) the depth of ground points triangulated at low parallax.
Cholesky factors the normal equations, so it needs about cond(J)^2 = cond(H) < 1/eps; iSAM2 never
damps, so a rounding-negative pivot aborts the update. Raising the parallax and observation gates of the
landmarks (2 deg, 3 views) lifted the smallest eigenvalue only to 4e-3 and did not stop the failures;
iSAM2 with QR (which factors the Jacobian, cond 4e6) had none but ran at 16 frames/s; Levenberg-Marquardt
adds a damping term to the diagonal and retries on a failed factorisation, and the batch smoother's
marginalisation falls back from Cholesky to QR, so it had none, then at about half iSAM2's speed (before the
converged stop above). iSAM2 stays selectable (with QR by default, ``BackendConf.factorization``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, G, L, V, X
from numpy.typing import NDArray

from runtime.camera import PinholeRadTan
from runtime.vio.conf import LandmarkWindow, Smoother, VioConf
from runtime.vio.frontend import FrameTracks
from runtime.vio.health import ResidualLevel

F64 = NDArray[np.float64]


def relief_factor(x_key: int, g_key: int, l_key: int, agl0_m: float,
                  noise: gtsam.noiseModel.Base) -> gtsam.CustomFactor:
    """Landmark ``l_key`` lies on the ground at ``g_key`` (the footprint under the camera ``x_key``): the residual
    ``agl0 (z_L - z_G) / (z_X - z_G)``, in metres near where it was made (``agl0``, the camera's height over the
    ground then), under ``noise`` (the relief sigma, Huber).

    The landmark's height over the ground is measured *relative to the camera's height over it*, so the factor is
    invariant to the scale of the scene about the camera: it says "on the ground plane", not "this far below the
    camera". Why, measured: the metric tie ``z_L - z_G ~ N(0, sigma)`` (a ``BetweenFactorPoint3`` per landmark)
    has residuals that shrink with the scene, so every tied landmark pulls the scale down (the Neyman-Scott bias
    of a metric prior on many nuisance heights). At 2.8 s into a barometer-only 50 m lawnmower its gradient
    along the scale, +3.5, was held only by the initial ground prior (-2.4) and the velocity prior (-1.0): the
    scale was 2.6 % short there, and 6.6 % by the end of the first straight leg as the ties accumulated. A
    rangefinder holds the scale against that pull; a barometer (which pins only the camera's z) does not.

    One factor per landmark: a factor over all of a keyframe's landmarks (fewer Python callbacks) joins them
    into one clique and was 35 % slower per frame in elimination fill-in."""
    agl0 = float(agl0_m)

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        pose = v.atPose3(x_key)
        zg = float(v.atPoint3(g_key)[2])
        a = float(v.atPoint3(l_key)[2]) - zg
        b = max(float(pose.translation()[2]) - zg, 1.0)
        if H is not None:
            hx = np.zeros((1, 6))
            hx[0, 3:] = (-agl0 * a / (b * b)) * pose.rotation().matrix()[2, :]
            H[0] = hx
            H[1] = np.array([[0.0, 0.0, agl0 * (a / b - 1.0) / b]])
            H[2] = np.array([[0.0, 0.0, agl0 / b]])
        return np.array([agl0 * a / b])

    return gtsam.CustomFactor(noise, [x_key, g_key, l_key], error)


# Error decrease (cost units: half a chi-square unit each) below which a damped search is not worth running when the
# undamped step failed (see ``Backend._converged``); the first keyframes' failed steps promise 100s.
_MIN_SEARCH_GAIN = 1.0


class BackendError(RuntimeError):
    """The optimisation failed or its result is implausible; the estimator must reset."""


class InconsistentStateError(BackendError):
    """The window's state contradicts its measurements (``Backend._check_images``): its velocity and scale are
    not to be carried into the next window."""


@dataclass
class KfState:
    t_ns: int
    index: int
    T_odom_body: F64
    v_odom: F64
    bias_acc: F64
    bias_gyro: F64
    cov_pose: F64  # 6x6 [rot, pos] in the odom frame
    n_visual: int  # projection factors added at this keyframe


@dataclass
class _Track:
    obs: list[tuple[int, F64]] = field(default_factory=list)  # (kf index, undistorted uv)
    lm: int | None = None  # landmark index while it is in the window
    used_k: int = -1  # newest keyframe whose observation went into a (since marginalised) landmark


class Backend:
    def __init__(self, camera: PinholeRadTan, conf: VioConf, pim_params: gtsam.PreintegrationCombinedParams):
        self.camera = camera
        self.conf = conf
        self.params = pim_params
        self.cal = gtsam.Cal3_S2(camera.fu, camera.fv, 0.0, camera.cu, camera.cv)
        self.body_P_cam = gtsam.Pose3(camera.T_body_cam_matrix)
        bc = conf.backend
        self._relief_noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(bc.huber_k),
            gtsam.noiseModel.Isotropic.Sigma(1, bc.ground_relief_sigma_m))
        self._relief_noise3 = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(bc.huber_k),
            gtsam.noiseModel.Diagonal.Sigmas(np.array([1e4, 1e4, bc.ground_relief_sigma_m])))
        self._ground = False
        self.pix_noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(bc.huber_k), gtsam.noiseModel.Isotropic.Sigma(2, bc.pixel_sigma))
        lm = gtsam.LevenbergMarquardtParams()
        lm.setMaxIterations(bc.max_iterations)
        lm.setlambdaInitial(bc.lm_lambda_initial)
        self.lm_params = lm
        self.started = False
        self.qr_retries = 0  # updates that Cholesky failed and QR completed (see _update)
        self.window_residual_px: float | None = None  # the last window's typical reprojection residual
        self._inconsistent = 0  # keyframes in a row over the residual threshold (runtime.vio.health)
        # the flight's own level of that residual: it outlives the windows (it measures the sensor and the scene)
        self.residual_level = ResidualLevel(conf.backend)
        self._oldest_stamp = conf.backend.landmark_window is LandmarkWindow.OLDEST_KEYFRAME

    # --- lifecycle ----------------------------------------------------------------------------------
    def start(self, t_ns: int, T_odom_body: F64, v_odom: F64, v_sigma: float, tilt_sigma: float,
              bias_gyro: F64, z_ground: float | None, pos_sigma: float = 1e-3, yaw_sigma: float = 1e-3,
              ground_sigma: float | None = 1.0, *, bias_acc: F64 | None = None) -> KfState:
        """A new window at ``T_odom_body``. ``z_ground``: the ground height under it (odometry frame) when known;
        with ``ground_sigma`` (m) it starts the ground chain (``BackendConf.ground_factors``), None: no chain.
        ``bias_acc``: the accelerometer bias the previous window learned (a restart), the prior's mean in place of
        the calibration's (``ImuConf.acc_bias_prior``) with the same sigma; None: the calibration's."""
        c = self.conf
        self.smoother: gtsam.BatchFixedLagSmoother | gtsam.IncrementalFixedLagSmoother
        if c.backend.smoother is Smoother.BATCH:
            self.smoother = gtsam.BatchFixedLagSmoother(c.backend.lag_s, self.lm_params)
        else:
            isam = gtsam.ISAM2Params()
            isam.setRelinearizeThreshold(0.05)
            isam.relinearizeSkip = 1
            isam.setFactorization(c.backend.factorization.value)
            self.smoother = gtsam.IncrementalFixedLagSmoother(c.backend.lag_s, isam)
        self.k = 0
        self.t0_ns = t_ns
        self.tracks: dict[int, _Track] = {}
        self.kf_t: dict[int, int] = {0: t_ns}
        self.kf_pose: dict[int, gtsam.Pose3] = {}
        self.next_lm = 0
        self.lm_last: dict[int, float] = {}  # landmark -> time last seen (s)
        self.z_ground = z_ground
        self._gyro_bias0 = np.asarray(bias_gyro, float)
        self._cov_t_ns = t_ns
        self.window_residual_px, self._inconsistent = None, 0
        pose = gtsam.Pose3(T_odom_body)
        ba0, ba_sigma = c.imu.acc_bias_prior()
        if bias_acc is not None:
            ba0 = tuple(float(x) for x in bias_acc)  # type: ignore[assignment]
        bias = gtsam.imuBias.ConstantBias(np.asarray(ba0, float), np.asarray(bias_gyro, float))
        g = gtsam.NonlinearFactorGraph()
        vals = gtsam.Values()
        # rotation sigmas in the body tangent: yaw is free in the odometry frame, but it must be fixed
        # to pin the gauge; tilt from gravity alignment
        g.add(gtsam.PriorFactorPose3(X(0), pose, gtsam.noiseModel.Diagonal.Sigmas(
            np.array([tilt_sigma, tilt_sigma, yaw_sigma, pos_sigma, pos_sigma, pos_sigma]))))
        g.add(gtsam.PriorFactorVector(V(0), np.asarray(v_odom, float), gtsam.noiseModel.Isotropic.Sigma(3, v_sigma)))
        g.add(gtsam.PriorFactorConstantBias(B(0), bias, gtsam.noiseModel.Diagonal.Sigmas(np.array(
            [ba_sigma] * 3 + [c.imu.gyro_bias_sigma] * 3))))
        vals.insert(X(0), pose)
        vals.insert(V(0), np.asarray(v_odom, float))
        vals.insert(B(0), bias)
        stamps = {X(0): 0.0, V(0): 0.0, B(0): 0.0}
        self._ground = c.backend.ground_factors and z_ground is not None and ground_sigma is not None
        if self._ground:
            assert z_ground is not None and ground_sigma is not None
            p = pose.translation()
            vals.insert(G(0), np.array([p[0], p[1], z_ground]))
            g.add(gtsam.PriorFactorPoint3(G(0), np.array([p[0], p[1], z_ground]),
                                          gtsam.noiseModel.Diagonal.Sigmas(np.array([1e4, 1e4, ground_sigma]))))
            self._add_footprint(0, pose, None, z_ground, g)
            stamps[G(0)] = 0.0
        self._update(g, vals, stamps)
        self.started = True
        self.pose, self.vel, self.bias = pose, np.asarray(v_odom, float), bias
        self.kf_pose[0] = pose
        self.cov = np.diag([tilt_sigma**2, tilt_sigma**2, yaw_sigma**2] + [pos_sigma**2] * 3)
        return self._state(t_ns, 0)

    @property
    def ground_chain(self) -> bool:
        """Whether the window carries the ground chain (``_ground_step``)."""
        return self._ground

    def add_initial_tracks(self, tracks: FrameTracks) -> None:
        """Observations of the first keyframe (landmarks are made once a second keyframe sees them)."""
        for tid, uv in zip(tracks.ids.tolist(), tracks.uv, strict=True):
            self.tracks[tid] = _Track([(0, np.asarray(uv, float))])

    def _update(self, g: gtsam.NonlinearFactorGraph, vals: gtsam.Values, stamps: dict[int, float],
                retry_qr: bool = False) -> gtsam.FixedLagSmootherResult:
        try:
            return self.smoother.update(g, vals, stamps)  # type: ignore[arg-type]
        except RuntimeError as exc:  # IndeterminantLinearSystem, cheirality, ...
            if not retry_qr or not isinstance(self.smoother, gtsam.BatchFixedLagSmoother):
                raise BackendError("smoother update failed: " + " ".join(str(exc).split())[:100]) from exc
            first = exc
        # Cholesky factors the normal equations (cond(H) ~ 1e13 here, see the module doc), so a rounding-negative
        # pivot can abort an update of a well-posed window; QR factors the Jacobian (cond ~ 1e6) but costs ~3x as
        # much per update. The failed update has already added the new factors and values (the batch smoother
        # inserts, then optimises, then marginalises), so the retry is an empty update with QR, once. Only for a
        # keyframe with visual factors (``retry_qr``): a window without vision that fails is degenerate, not
        # unlucky, and the estimator must reset (measured: after a 1 s IMU gap QR "succeeds" there and the
        # estimator stays DEGRADED without ever triangulating again).
        params = self.smoother.params()
        solver = params.getLinearSolverType()
        params.setLinearSolverType("MULTIFRONTAL_QR")
        try:
            result = self.smoother.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), {})
            self.qr_retries += 1
            return result
        except RuntimeError as exc:
            raise BackendError("smoother update failed: " + " ".join(str(first).split())[:100]) from exc
        finally:
            params.setLinearSolverType(solver)

    def _optimise(self, g: gtsam.NonlinearFactorGraph, vals: gtsam.Values, stamps: dict[int, float],
                  retry_qr: bool, ts_prev: float) -> None:
        """One keyframe's Levenberg-Marquardt over the window, stopped once it has converged, then the
        marginalisation: what one smoother update does, without its futile damped searches.

        The batch smoother's own loop (``BatchFixedLagSmoother::optimize``) learns that it has converged only from
        one more iteration, and when that iteration's undamped step does not decrease the error it retries with
        ten times the damping each time up to ``lambdaUpperBound``: 11 more eliminations of the window. Measured
        at 640x512 (eight at 50 m, 167 keyframes): 42 keyframes ended in such a search and 41 of them gained
        nothing (the one that did was the first keyframe); searches and confirming iterations were ~3/4 of the
        backend's time. So the iterations run one smoother update at a time, ``_converged`` decides from one
        undamped step whether another is worth it, and a last update marginalises the converged window.

        Until that last update the new variables' timestamps are held at ``ts_prev`` (the previous keyframe's), so
        that nothing leaves the window before it has converged, as in one smoother update: the marginal prior
        keeps the linearisation point its variables have then (first-estimate Jacobians), which should be the
        converged one, not the first iteration's.

        The continuation's damped search is capped too: an iteration gives up after ``lm_max_retries`` failed
        trials (damping x10 each), or one more than the first iteration needed, instead of climbing to
        ``lambdaUpperBound`` (10 trials from 1e-5). Those late searches were where a barometer-only window
        spent its time: its scale is weakly observed, so an undamped step fails more often. Measured on the
        1 km matrix flights (``bench/vio.py``, baro): lawnmower snow 19.7 -> 30.3 fps, eight rain 20.7 -> 27.9
        fps, drift and scale within the spread that any change of the damping schedule gives there. A fixed
        cap alone is not enough: on the integration tests' 160x128 flight (eight, 60 m, seed 4) a window that
        needed damping 1e-1 was left unconverged by a 1e-2 cap, marginalised, and the track diverged silently
        (drift 106 %); so the cap follows the first iteration's damping. The first iteration keeps the full
        search: a new keyframe's window may need the damping. The last update only marginalises."""
        assert isinstance(self.smoother, gtsam.BatchFixedLagSmoother)
        params = self.smoother.params()
        n_max, lambda_max, error_tol = params.getMaxIterations(), params.getlambdaUpperBound(), params.getErrorTol()
        empty = gtsam.NonlinearFactorGraph(), gtsam.Values()
        try:
            params.setMaxIterations(1)
            first = self._update(g, vals, {key: min(t, ts_prev) for key, t in stamps.items()}, retry_qr)
            if n_max > 1 and not self._converged():
                # one decade past the damping the first iteration's step needed (its trials - 1), at least
                # lm_max_retries decades
                decades = max(self.conf.backend.lm_max_retries, first.getIntermediateSteps())
                params.setMaxIterations(n_max - 1)
                params.setlambdaUpperBound(params.getlambdaInitial() * params.getlambdaFactor() ** decades)
                self._update(*empty, {}, retry_qr)
            # the window is at its minimum: only the marginalisation (an error at or under errorTol ends the
            # smoother's optimize() before its first linearisation)
            params.setErrorTol(math.inf)
            self._update(*empty, stamps, retry_qr)
        finally:
            params.setMaxIterations(n_max)
            params.setlambdaUpperBound(lambda_max)
            params.setErrorTol(error_tol)

    def _converged(self) -> bool:
        """Whether more iterations of the window would not gain anything worth an elimination each.

        Converged by the smoother's own tolerance (``relativeErrorTol`` of the window's error, or
        ``absoluteErrorTol``) when the undamped Gauss-Newton step promises less (the linear model's decrement) or
        changes the error by less either way (GTSAM's own Levenberg-Marquardt stops on that in ``tryLambda``).
        Also when that step *increases* the error while the model promises less than ``_MIN_SEARCH_GAIN``: the
        damped search would then chase a decrease the statistics cannot tell from zero (the window's error is a
        sum over ~1000 residuals), and it did not find one (measured above; the model's first-estimate
        linearisation of the marginal prior's variables is not the error's own gradient there). The next
        keyframe optimises the window again anyway."""
        smoother = self.smoother
        assert isinstance(smoother, gtsam.BatchFixedLagSmoother)
        params = smoother.params()
        factors = smoother.getFactors()
        theta = smoother.getLinearizationPoint()
        # the window's error now (the smoother reports the one before its marginalisation)
        error = factors.error(smoother.calculateEstimate())
        tol = max(params.getRelativeErrorTol() * error, params.getAbsoluteErrorTol())
        lin = factors.linearize(theta)
        try:
            step = lin.optimize()
        except RuntimeError:  # undamped and indefinite: leave it to the damped iterations
            return False
        promised = lin.error(smoother.getDelta()) - lin.error(step)
        if promised <= tol:
            return True
        change = error - factors.error(theta.retract(step))
        return abs(change) <= tol or (change < 0 and promised < _MIN_SEARCH_GAIN)

    def _state(self, t_ns: int, k: int, n_visual: int = 0) -> KfState:
        R = self.pose.rotation().matrix()
        J = np.zeros((6, 6))
        J[:3, :3] = R
        J[3:, 3:] = R
        return KfState(t_ns, k, self.pose.matrix(), self.vel.copy(), self.bias.accelerometer().copy(),
                       self.bias.gyroscope().copy(), J @ self.cov @ J.T, n_visual)

    # --- one keyframe -------------------------------------------------------------------------------
    def add_keyframe(self, t_ns: int, pim: gtsam.PreintegratedCombinedMeasurements, tracks: FrameTracks | None,
                     range_m: float | None = None, baro_z: float | None = None) -> KfState:
        bc = self.conf.backend
        k_prev, k = self.k, self.k + 1
        ts = (t_ns - self.t0_ns) * 1e-9
        g = gtsam.NonlinearFactorGraph()
        vals = gtsam.Values()
        stamps: dict[int, float] = {}
        pred = pim.predict(gtsam.NavState(self.pose, self.vel), self.bias)
        pose_pred = pred.pose()
        vals.insert(X(k), pose_pred)
        vals.insert(V(k), pred.velocity())
        vals.insert(B(k), self.bias)
        for key in (X(k), V(k), B(k)):
            stamps[key] = ts
        g.add(gtsam.CombinedImuFactor(X(k_prev), V(k_prev), X(k), V(k), B(k_prev), B(k), pim))
        # no bias prior here: the calibration prior sits on B(0) only (``start``, see the module docstring)
        p = pose_pred.translation()
        has_range = range_m is not None and math.isfinite(range_m)
        if self._ground:
            self._ground_step(k, ts, pose_pred, range_m if has_range else None, g, vals, stamps)
        elif has_range and self.z_ground is not None:
            assert range_m is not None
            cos_tilt = float(pose_pred.rotation().matrix()[2, 2])
            z = self.z_ground + range_m * cos_tilt
            g.add(gtsam.GPSFactor(X(k), np.array([p[0], p[1], z]),
                                  gtsam.noiseModel.Diagonal.Sigmas(np.array([1e4, 1e4, bc.range_sigma_m]))))
        if not has_range and baro_z is not None and math.isfinite(baro_z):
            g.add(gtsam.GPSFactor(X(k), np.array([p[0], p[1], baro_z]),
                                  gtsam.noiseModel.Diagonal.Sigmas(np.array([1e4, 1e4, bc.baro_sigma_m]))))
        self.kf_t[k] = t_ns
        self.kf_pose[k] = pose_pred
        n_visual = self._add_visual(k, ts, tracks, g, vals, stamps, has_range) if tracks is not None else 0
        if tracks is not None:
            self.residual_level.add_tracking(tracks.track_noise_px)
        if isinstance(self.smoother, gtsam.BatchFixedLagSmoother):
            self._optimise(g, vals, stamps, n_visual > 0, (self.kf_t[k_prev] - self.t0_ns) * 1e-9)
        else:
            self._update(g, vals, stamps, retry_qr=n_visual > 0)
        if isinstance(self.smoother, gtsam.IncrementalFixedLagSmoother):
            for _ in range(max(bc.max_iterations // 4, 1)):  # extra iSAM2 relinearisation passes
                self._update(gtsam.NonlinearFactorGraph(), gtsam.Values(), {})
        est = self.smoother.calculateEstimate()
        self.k = k
        self.pose = est.atPose3(X(k))
        self.vel = np.asarray(est.atVector(V(k)))
        self.bias = est.atConstantBias(B(k))
        if self._ground and est.exists(G(k)):
            self.z_ground = float(est.atPoint3(G(k))[2])  # the latest ground height, for AGL consumers
        for kk in list(self.kf_pose):
            if est.exists(X(kk)):
                self.kf_pose[kk] = est.atPose3(X(kk))
            else:
                del self.kf_pose[kk]
        self._check()
        self._check_images(est)
        self.cov = self._covariance(est, k, pim)
        self._forget(ts)
        return self._state(t_ns, k, n_visual)

    def _add_footprint(self, k: int, pose: gtsam.Pose3, range_m: float | None, z_ground: float,
                       g: gtsam.NonlinearFactorGraph) -> None:
        """``G[k]`` is where the rangefinder's beam (body -z) meets the ground: a bearing-range factor from
        ``X[k]``. Without a range the bearing alone (with a free range) keeps ``G[k]`` under the body, so
        that its horizontal position is well conditioned while its height comes from the chain."""
        bc = self.conf.backend
        if range_m is None:
            range_m, sigma_r = max(float(pose.translation()[2]) - z_ground, 1.0), 1e3
        else:
            sigma_r = bc.range_sigma_m
        g.add(gtsam.BearingRangeFactor3D(X(k), G(k), gtsam.Unit3(np.array([0.0, 0.0, -1.0])), float(range_m),
                                         gtsam.noiseModel.Diagonal.Sigmas(np.array(
                                             [bc.range_bearing_sigma_rad] * 2 + [sigma_r]))))

    def _ground_step(self, k: int, ts: float, pose: gtsam.Pose3, range_m: float | None,
                     g: gtsam.NonlinearFactorGraph, vals: gtsam.Values, stamps: dict[int, float]) -> None:
        """The ground chain at keyframe ``k``: ``G[k]`` under the body (``_add_footprint``), its height a
        random walk from ``G[k-1]`` over the distance flown (near-flat ground), and (``_add_visual``) every
        landmark made at ``k`` tied to it in height. Through these the rangefinder measures the camera's height
        over the landmarks, i.e. the scale of the visual structure; a range on the camera's z alone does not
        (measured on a 1 km lawnmower at 80 m: the landmarks settled 6 m above the true ground and the speed
        was 8 % short along the straight legs, where the IMU does not observe the scale). A barometer (no
        rangefinder) gets the same from the chain: the ground's height is remembered while the baro pins
        the camera's."""
        bc = self.conf.backend
        prev = self.kf_pose.get(k - 1)
        lin = self.smoother.getLinearizationPoint()
        z_prev = float(lin.atPoint3(G(k - 1))[2]) if lin.exists(G(k - 1)) else self.z_ground
        assert z_prev is not None
        R = pose.rotation().matrix()
        p = pose.translation()
        guess = p + R @ np.array([0.0, 0.0, -range_m]) if range_m is not None else np.array([p[0], p[1], z_prev])
        vals.insert(G(k), guess)
        stamps[G(k)] = ts
        self._add_footprint(k, pose, range_m, z_prev, g)
        if lin.exists(G(k - 1)) and prev is not None:
            step = float(np.linalg.norm((p - prev.translation())[:2]))
            sz = math.hypot(bc.ground_step_sigma_m, bc.ground_slope * step)
            g.add(gtsam.BetweenFactorPoint3(G(k - 1), G(k), np.zeros(3),
                                            gtsam.noiseModel.Diagonal.Sigmas(np.array([1e4, 1e4, sz]))))

    def _add_visual(self, k: int, ts: float, tracks: FrameTracks, g: gtsam.NonlinearFactorGraph,
                    vals: gtsam.Values, stamps: dict[int, float], ranged: bool = False) -> int:
        bc = self.conf.backend
        lin = self.smoother.getLinearizationPoint()
        n = 0
        seen = set()
        tied: list[int] = []  # landmarks made at this keyframe, tied to the ground under it
        for tid, uv in zip(tracks.ids.tolist(), tracks.uv, strict=True):
            seen.add(tid)
            tr = self.tracks.setdefault(tid, _Track())
            tr.obs.append((k, np.asarray(uv, float)))
            if tr.lm is not None and lin.exists(L(tr.lm)):
                g.add(gtsam.GenericProjectionFactorCal3_S2(uv, self.pix_noise, X(k), L(tr.lm), self.cal,
                                                           self.body_P_cam))
                if not self._oldest_stamp:
                    stamps[L(tr.lm)] = ts  # LAST_SEEN: one lag after this observation
                # else the landmark keeps the stamp of its oldest keyframe (see _landmark_stamp)
                self.lm_last[tr.lm] = ts
                tr.used_k = k
                n += 1
                continue
            tr.lm = None
            # observations whose keyframe is still in the window and that no marginalised landmark used (their
            # information is in the marginal prior already: reusing them would count them twice; a variant that
            # reused the last one drifted 0.45 % against 0.32 % on a 60 s 24 Hz rectangle, with a QR change too)
            used = tr.used_k if self._oldest_stamp else -1
            obs = [(kk, u) for kk, u in tr.obs if kk > used and (kk == k or lin.exists(X(kk)))]
            tr.obs = obs
            if len(obs) < bc.min_landmark_views:
                continue
            point = self._triangulate(obs)
            if point is None:
                continue
            j = self.next_lm
            self.next_lm += 1
            tr.lm = j
            vals.insert(L(j), point)
            stamps[L(j)] = self._landmark_stamp(obs[0][0], ts) if self._oldest_stamp else ts
            self.lm_last[j] = ts
            tr.used_k = k
            for kk, u in obs:
                g.add(gtsam.GenericProjectionFactorCal3_S2(u, self.pix_noise, X(kk), L(j), self.cal, self.body_P_cam))
                n += 1
            tied.append(j)
        if self._ground and tied and vals.exists(G(k)):
            # the new landmarks lie on the ground under this keyframe (near-flat ground, Huber for what is not).
            # With a range at this keyframe the camera's height over G[k] is measured, which holds the metric tie's
            # pull on the scale (``relief_factor``; measured: range-mode scale within 0.3 %), and the tie stays a
            # C++ factor (a Python ``CustomFactor`` costs 25 us a linearisation against 1.3 us); without one
            # (barometer, or none) the tie must not pull the scale: ``relief_factor``.
            agl0 = float(vals.atPose3(X(k)).translation()[2] - vals.atPoint3(G(k))[2])
            for j in tied:
                g.add(gtsam.BetweenFactorPoint3(G(k), L(j), np.zeros(3), self._relief_noise3) if ranged
                      else relief_factor(X(k), G(k), L(j), max(agl0, 1.0), self._relief_noise))
        for tid in [t for t in self.tracks if t not in seen]:
            del self.tracks[tid]  # the frontend lost it; its landmark stays until marginalised
        return n

    def _landmark_stamp(self, k_oldest: int, ts: float) -> float:
        """Smoother timestamp of a new landmark: that of its oldest observing keyframe, so that both leave the
        window in the same update.

        Why, measured (``bench/realtime.py``; 640x512, 24 Hz): a landmark stamped when it was *last* seen
        outlives the keyframes that observed it, so marginalising a keyframe turns its projection factors
        into one dense prior over every landmark it saw (a 163-variable ``LinearContainerFactor``, ~500
        dense dimensions). Every LM iteration and every marginalisation then factors that dense block:
        300 ms CPU per keyframe, 7x the 24 Hz frame budget. Marginalised together with its oldest keyframe,
        a landmark leaves only a prior on the poses that saw it (tens of dimensions). The marginalisation
        stays exact; a track that outlives the window restarts as a new landmark from its later
        observations only (``_Track.used_k``), so no observation is counted twice."""
        return min((self.kf_t[k_oldest] - self.t0_ns) * 1e-9, ts)

    def _triangulate(self, obs: list[tuple[int, F64]]) -> F64 | None:
        bc = self.conf.backend
        cams = [self.kf_pose[kk].compose(self.body_P_cam) for kk, _ in obs]
        rays = []
        for cam, (_, u) in zip(cams, obs, strict=True):
            r = cam.rotation().matrix() @ np.linalg.solve(self.cal.K(), np.array([u[0], u[1], 1.0]))
            rays.append(r / np.linalg.norm(r))
        cosang = float(np.clip(rays[0] @ rays[-1], -1, 1))
        if math.degrees(math.acos(cosang)) < bc.min_parallax_deg:
            return None
        try:
            pt = gtsam.triangulatePoint3(gtsam.Pose3Vector(cams), self.cal, [u for _, u in obs], 1e-9, True)
        except RuntimeError:
            return None
        pt = np.asarray(pt, float)
        for cam, (_, u) in zip(cams, obs, strict=True):
            pc = cam.transformTo(pt)
            if pc[2] <= 1.0:
                return None
            proj = self.cal.K() @ (pc / pc[2])
            if np.hypot(proj[0] - u[0], proj[1] - u[1]) > bc.max_reproj_px:
                return None
        return pt

    def _check(self) -> None:
        bc = self.conf.backend
        ok = (np.isfinite(self.pose.matrix()).all() and np.isfinite(self.vel).all()
              and np.linalg.norm(self.vel) < bc.max_speed_mps
              and np.linalg.norm(self.bias.accelerometer()) < bc.max_acc_bias
              and np.linalg.norm(self.bias.gyroscope()) < bc.max_gyro_bias)
        if not ok:
            raise BackendError(f"implausible state: |v|={np.linalg.norm(self.vel):.1f} m/s, "
                                 f"|ba|={np.linalg.norm(self.bias.accelerometer()):.2f}, "
                                 f"|bg|={np.linalg.norm(self.bias.gyroscope()):.3f}")

    def _check_images(self, est: gtsam.Values) -> None:
        """Reset a window that no longer explains its images: its typical residual over the threshold derived from
        this flight's own healthy windows (:class:`runtime.vio.health.ResidualLevel`, ``BackendConf``).

        Why: a window can converge to, or be marginalised at, a wrong state that is still plausible to
        ``_check``: on the 160x128 test flight, with the damped search capped too low, the scale grew tenfold
        over 20 s at ordinary speeds and biases, and nothing reset. The images notice at once: the projection
        factors' mean Huber loss per observation rose from ~0.1 to 5 within 1.6 s of the start and to 50 later,
        while a converged window keeps it near 0.15 (0.5 px). The residual is read as the one whose Huber loss is
        that mean (``r = sqrt(2 e)`` below the Huber corner ``k``, ``e / k + k / 2`` above), in pixels. The threshold
        is relative to the flight's level, not a pixel constant: a noisier sensor's healthy window is typically a few
        pixels off and must not reset (see :mod:`runtime.vio.health`). A few keyframes in a row, because one
        window can be briefly poor (a burst of mistracked points before the Huber loss and the gate drop them).
        Cost: 2-4.5 ms per keyframe at 640x512 (~1700 factors in the window, one Python call each)."""
        bc = self.conf.backend
        if bc.max_window_residual_px <= 0:
            return
        factors = self.smoother.getFactors()
        total, n = 0.0, 0
        for i in range(factors.size()):
            f = factors.at(i)
            if isinstance(f, gtsam.GenericProjectionFactorCal3_S2):
                total += f.error(est)
                n += 1
        if n == 0:
            self.window_residual_px = None
            return
        e, k = total / n, bc.huber_k
        r = math.sqrt(2.0 * e) if e <= 0.5 * k * k else e / k + 0.5 * k
        self.window_residual_px = r * bc.pixel_sigma
        over = self.residual_level.exceeds(self.window_residual_px)
        self._inconsistent = self._inconsistent + 1 if over else 0
        if self._inconsistent >= bc.inconsistent_keyframes:
            raise InconsistentStateError(f"window inconsistent with its images: typical reprojection residual "
                                         f"{self.window_residual_px:.1f} px over {self.residual_level.describe()} "
                                         f"at {self._inconsistent} keyframes in a row")

    def _covariance(self, est: gtsam.Values, k: int, pim: gtsam.PreintegratedCombinedMeasurements) -> F64:
        due = (self.kf_t[k] - self._cov_t_ns) * 1e-9 >= self.conf.backend.covariance_every_s
        if self.conf.backend.covariance and due:
            try:
                if isinstance(self.smoother, gtsam.IncrementalFixedLagSmoother):
                    cov = self.smoother.marginalCovariance(X(k))
                else:
                    cov = self._window_marginal(est, X(k))
                if np.isfinite(cov).all():
                    self._cov_t_ns = self.kf_t[k]
                    return np.asarray(cov)
            except RuntimeError:
                pass
        # fallback: previous keyframe's covariance grown by the IMU's
        Q = np.asarray(pim.preintMeasCov())[:6, :6]
        return np.asarray(self.cov + Q)

    def _window_marginal(self, est: gtsam.Values, key: int) -> F64:
        """Marginal covariance of ``key`` over the window at ``est``: what ``gtsam.Marginals`` computes (the
        window linearised, eliminated multifrontally with Cholesky, the marginal of ``key`` from the Bayes tree),
        with ``key`` ordered last and its marginal read off the root. Why: the marginal of one variable from a
        Bayes tree eliminates every other variable of its clique and of the path to the root, and here the root
        clique holds the dense marginal prior of the window (~550 dimensions at 640x512); measured, ``Marginals``
        took 120-130 ms per call, of which the elimination ~20 ms. Ordered last, ``key`` is the root's last
        frontal variable and its marginal is a 6x6 inverse (the same matrix to 1e-8, relative)."""
        gfg = self.smoother.getFactors().linearize(est)
        order = gtsam.Ordering.ColamdConstrainedLastGaussianFactorGraph(gfg, [key])
        tree = gfg.eliminateMultifrontal(order)
        root = tree.roots()[0].conditional()
        keys = root.keys()  # the root has no parents: all its keys are frontal
        if keys[len(keys) - 1] != key or root.get_model() is not None:
            return np.asarray(tree.marginalCovariance(key))
        # ``key`` is the root's last frontal variable: the last rows of its upper-triangular R involve ``key``
        # alone, so they are its marginal (information R_kk^T R_kk; Cholesky conditionals are unit-whitened)
        R = np.asarray(root.R())[-6:, -6:]
        return np.asarray(np.linalg.inv(R.T @ R))

    def _forget(self, ts: float) -> None:
        horizon = ts - self.conf.backend.lag_s
        old = [j for j, t in self.lm_last.items() if t < horizon - 1.0]
        for j in old:
            del self.lm_last[j]
        for kk in [kk for kk in self.kf_t if kk < self.k - 2 and kk not in self.kf_pose]:
            del self.kf_t[kk]
