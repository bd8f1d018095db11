"""Sliding-window visual-inertial smoother on GTSAM (keyframe states X, V, B; ground landmarks L).

Factors per keyframe k (a fixed-lag factor graph in the sense of the FoundLoc paper's VIO, Sec. III-A):
- ``CombinedImuFactor(X[k-1], V[k-1], X[k], V[k], B[k-1], B[k])``: preintegrated IMU with bias
  random walk (Forster et al. 2017);
- the accelerometer-bias prior from offline calibration, on every keyframe: the bias is modelled as
  staying within ``acc_bias_sigma`` of its calibration (the paper's remedy for failures at speed,
  where an unconstrained bias absorbs scale). Its sigma is inflated by sqrt(keyframes per lag) so
  that one window holds about one calibration's worth of information;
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
  ground) then carries the ground's height between keyframes.

The window is a ``BatchFixedLagSmoother`` (Levenberg-Marquardt over the window, marginalisation of
everything older than ``lag_s`` into a Gaussian prior), so the cost per keyframe stays bounded.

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
marginalisation falls back from Cholesky to QR, so it had none at about half iSAM2's speed, within the
frame-rate budget. iSAM2 stays selectable (with QR by default, ``BackendConf.factorization``).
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

F64 = NDArray[np.float64]


class BackendError(RuntimeError):
    """The optimisation failed or its result is implausible; the estimator must reset."""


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
        self._oldest_stamp = conf.backend.landmark_window is LandmarkWindow.OLDEST_KEYFRAME

    # --- lifecycle ----------------------------------------------------------------------------------
    def start(self, t_ns: int, T_odom_body: F64, v_odom: F64, v_sigma: float, tilt_sigma: float,
              bias_gyro: F64, z_ground: float | None, pos_sigma: float = 1e-3, yaw_sigma: float = 1e-3,
              ground_sigma: float | None = 1.0) -> KfState:
        """A new window at ``T_odom_body``. ``z_ground``: the ground height under it (odometry frame) when known;
        with ``ground_sigma`` (m) it starts the ground chain (``BackendConf.ground_factors``), None: no chain."""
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
        pose = gtsam.Pose3(T_odom_body)
        ba0, ba_sigma = c.imu.acc_bias_prior()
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
                retry_qr: bool = False) -> None:
        try:
            self.smoother.update(g, vals, stamps)  # type: ignore[arg-type]
            return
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
            self.smoother.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), {})
            self.qr_retries += 1
        except RuntimeError as exc:
            raise BackendError("smoother update failed: " + " ".join(str(first).split())[:100]) from exc
        finally:
            params.setLinearSolverType(solver)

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
        c, bc = self.conf, self.conf.backend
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
        n_per_lag = max(bc.lag_s / max(c.frontend.kf_max_dt_s / 2, 0.05), 1.0)
        ba0, ba_sigma = c.imu.acc_bias_prior()
        g.add(gtsam.PriorFactorConstantBias(B(k), gtsam.imuBias.ConstantBias(
            np.asarray(ba0, float), self._gyro_bias0), gtsam.noiseModel.Diagonal.Sigmas(np.array(
                [ba_sigma * math.sqrt(n_per_lag)] * 3
                + [c.imu.gyro_bias_sigma * math.sqrt(n_per_lag)] * 3))))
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
        n_visual = self._add_visual(k, ts, tracks, g, vals, stamps) if tracks is not None else 0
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
                    vals: gtsam.Values, stamps: dict[int, float]) -> int:
        bc = self.conf.backend
        lin = self.smoother.getLinearizationPoint()
        n = 0
        seen = set()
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
            if self._ground:
                # a new landmark lies on the ground under this keyframe (near-flat ground, Huber for what is not)
                g.add(gtsam.BetweenFactorPoint3(G(k), L(j), np.zeros(3), self._relief_noise))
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

    def _covariance(self, est: gtsam.Values, k: int, pim: gtsam.PreintegratedCombinedMeasurements) -> F64:
        due = (self.kf_t[k] - self._cov_t_ns) * 1e-9 >= self.conf.backend.covariance_every_s
        if self.conf.backend.covariance and due:
            try:
                if isinstance(self.smoother, gtsam.IncrementalFixedLagSmoother):
                    cov = self.smoother.marginalCovariance(X(k))
                else:
                    cov = gtsam.Marginals(self.smoother.getFactors(), est).marginalCovariance(X(k))
                if np.isfinite(cov).all():
                    self._cov_t_ns = self.kf_t[k]
                    return np.asarray(cov)
            except RuntimeError:
                pass
        # fallback: previous keyframe's covariance grown by the IMU's
        Q = np.asarray(pim.preintMeasCov())[:6, :6]
        return np.asarray(self.cov + Q)

    def _forget(self, ts: float) -> None:
        horizon = ts - self.conf.backend.lag_s
        old = [j for j, t in self.lm_last.items() if t < horizon - 1.0]
        for j in old:
            del self.lm_last[j]
        for kk in [kk for kk in self.kf_t if kk < self.k - 2 and kk not in self.kf_pose]:
            del self.kf_t[kk]
