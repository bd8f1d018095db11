"""The pose between camera frames from the IMU alone: the last keyframe's smoothed state carried forward by
the preintegrated IMU (Forster et al. 2017, eq. 38 as GTSAM's ``NavState`` prediction), with the
preintegration's position covariance.

This is what the estimator itself predicts between keyframes; the localization uses it for output rows at
camera rate while no frame comes (a camera gap). The integration is extended piece by piece, so a long gap
costs the same per prediction. Pure math, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import gtsam
import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from runtime.vio.pipeline import VioEstimator

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class PosePrediction:
    T_odom_body: F64  # 4x4
    cov_p_odom: F64  # 3x3 position covariance of the preintegration, odom frame


class ImuPredictor:
    """Predictions for one :class:`runtime.vio.pipeline.VioEstimator` through its public state
    (:attr:`VioEstimator.keyframe_state`, ``pim_params``, ``imu``). :meth:`reset` after every camera frame
    (the next prediction integrates afresh from the keyframe)."""

    def __init__(self, vio: VioEstimator) -> None:
        self.vio = vio
        self._open: tuple[int, gtsam.PreintegratedCombinedMeasurements, int] | None = None  # (kf t, pim, t done)

    def reset(self) -> None:
        self._open = None

    def predict(self, t_ns: int) -> PosePrediction | None:
        """``T_odom_body`` at ``t_ns`` and its position covariance; None before the VIO has started, at or
        before its last keyframe, or when the prediction is not finite."""
        kf = self.vio.keyframe_state
        if kf is None or t_ns <= kf.t_ns:
            return None
        bias = gtsam.imuBias.ConstantBias(kf.bias_acc, kf.bias_gyro)
        if self._open is None or self._open[0] != kf.t_ns or t_ns < self._open[2]:
            self._open = (kf.t_ns, gtsam.PreintegratedCombinedMeasurements(self.vio.pim_params, bias), kf.t_ns)
        k_t, pim, t_done = self._open
        self.vio.imu.integrate(pim, t_done, t_ns)
        self._open = (k_t, pim, t_ns)
        if pim.deltaTij() <= 0:
            return None
        nav = pim.predict(gtsam.NavState(gtsam.Pose3(kf.T_odom_body), kf.v_odom), bias)
        R = kf.T_odom_body[:3, :3]
        cov = R @ np.asarray(pim.preintMeasCov())[3:6, 3:6] @ R.T
        T = np.asarray(nav.pose().matrix(), float)
        if not (np.isfinite(T).all() and np.isfinite(cov).all()):
            return None
        return PosePrediction(T, cov)
