"""EKF on the world (map) position of the body (FoundLoc, He et al. 2023, Sec. III: fusion).

State ``x = (e, n)`` in the pack CRS, covariance ``P``.

Propagation from anchored odometry: with the alignment yaw ``psi`` and the VIO displacement ``d`` (odom
frame) between two frames,

    x+ = x + R_z(psi) d,          P+ = P + R Q_d R^T + (R J d) s_psi^2 (R J d)^T + q_min I

where ``Q_d`` is the odometry increment covariance (the fusion uses a drift model, a fraction of the
distance flown) and ``s_psi`` the alignment yaw standard deviation, so an uncertain heading inflates the
covariance in proportion to the distance flown.

Correctors (all position observations ``z = x + v``, ``v ~ N(0, R)``, standard Kalman update, Joseph form):
- *anchored* (long-term memory): the VIO position mapped by the current alignment; ``R`` from the
  alignment covariance (:meth:`runtime.localize.alignment.Alignment.cov_at`);
- *instant*: the latest filtered VPR observation; ``R`` from the DBSCAN cluster spread and tile size;
- *registration*: a sub-tile registration fix (issue 7) with its own covariance.

Time without visual tracking (the VIO on the IMU alone, re-initialising, or no camera frames): the
odometry error then grows with time, not with the distance flown, so the fusion adds the variance of
:func:`blind_std` (an initial velocity error integrated, plus an acceleration error -- attitude and
accelerometer bias -- integrated twice) with :meth:`PositionEkf.inflate`. That drift is shared by the state
and by any observation carried to the present along the same odometry (the anchored corrector maps the
present odom position; a late VPR observation is shifted by the odometry since its capture), so it tells
the update nothing: :meth:`PositionEkf.update` takes it out of ``P`` for the gain and puts it back after
(``common_var``), and the uncertainty it represents is only removed by observations made after it.

Each update is gated on the normalised innovation squared ``nu^T S^-1 nu`` against the chi-square
quantile with 2 degrees of freedom. Late observations (a VPR result arrives after its keyframe's capture)
are shifted to the present by the odometry between capture and now (:func:`shift_observation`).

Pure math: no I/O.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

F64 = NDArray[np.float64]
_J = np.array([[0.0, -1.0], [1.0, 0.0]])


class Corrector(enum.Enum):
    ANCHORED = "anchored"
    INSTANT = "instant"
    REGISTRATION = "registration"


@dataclass(frozen=True)
class EkfConf:
    gate_prob: float = 0.997  # chi-square gate (2 dof) of every corrector
    q_min_m2: float = 1e-4  # per-step process noise floor (unmodelled motion)
    drift_frac: float = 0.02  # VIO position drift std per metre flown when VIO gives no covariance


@dataclass(frozen=True)
class UpdateResult:
    accepted: bool
    nis: float
    gate: float


class PositionEkf:
    """2-D position filter; see the module docstring for the equations."""

    def __init__(self, x0: F64, P0: F64, conf: EkfConf = EkfConf()) -> None:
        self.conf = conf
        self.x = np.asarray(x0, float).reshape(2).copy()
        self.P = np.asarray(P0, float).reshape(2, 2).copy()
        self.gate = float(chi2.ppf(conf.gate_prob, df=2))

    def propagate(self, d_odom: F64, yaw: float, yaw_var: float = 0.0, Q_d: F64 | None = None) -> None:
        """Advance by the odom displacement ``d_odom`` (2|3,) rotated by the alignment yaw."""
        d = np.asarray(d_odom, float)[:2]
        c, s = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, -s], [s, c]])
        self.x = self.x + R @ d
        if Q_d is None:
            Q_d = (self.conf.drift_frac * float(np.linalg.norm(d))) ** 2 * np.eye(2)
        g = R @ _J @ d
        self.P = self.P + R @ np.asarray(Q_d, float)[:2, :2] @ R.T + yaw_var * np.outer(g, g)
        self.P = self.P + self.conf.q_min_m2 * np.eye(2)
        self.P = 0.5 * (self.P + self.P.T)

    def inflate(self, var_m2: float) -> None:
        """Add isotropic position variance (time without visual tracking; see the module docstring)."""
        if var_m2 > 0.0:
            self.P = self.P + float(var_m2) * np.eye(2)

    def _own(self, common_var: float) -> tuple[F64, float]:
        """``P`` less the isotropic ``common_var`` it shares with an observation (clipped so what is left
        stays positive definite: updates since may already have removed part of it)."""
        c = min(max(float(common_var), 0.0), max(float(np.linalg.eigvalsh(self.P)[0]) - 1e-6, 0.0))
        return self.P - c * np.eye(2), c

    def nis(self, z: F64, R: F64, common_var: float = 0.0) -> float:
        nu = np.asarray(z, float)[:2] - self.x
        S = self._own(common_var)[0] + np.asarray(R, float)
        return float(nu @ np.linalg.solve(S, nu))

    def update(self, z: F64, R: F64, *, gated: bool = True, common_var: float = 0.0) -> UpdateResult:
        """Kalman update with a position observation; rejected (state unchanged) outside the gate.

        ``common_var``: isotropic odometry drift variance that the observation shares with the state (both
        carried along the same odometry since the observation's epoch): left out of the gain and of the
        gate, and kept in ``P`` (the observation cannot reduce it)."""
        Rm = np.asarray(R, float).reshape(2, 2)
        P, c = self._own(common_var)
        nu = np.asarray(z, float)[:2] - self.x
        S = P + Rm
        d2 = float(nu @ np.linalg.solve(S, nu))
        if gated and d2 > self.gate:
            return UpdateResult(False, d2, self.gate)
        K = P @ np.linalg.inv(S)
        I_K = np.eye(2) - K
        self.x = self.x + K @ nu
        self.P = I_K @ P @ I_K.T + K @ Rm @ K.T + c * np.eye(2)
        self.P = 0.5 * (self.P + self.P.T)
        return UpdateResult(True, d2, self.gate)

    @property
    def std(self) -> F64:
        return np.sqrt(np.clip(np.diag(self.P), 0.0, None))


def blind_std(tau_s: float, vel_sigma_mps: float, acc_sigma_mps2: float, held_m: float = 0.0) -> float:
    """Horizontal position error std after ``tau_s`` seconds without visual tracking: the velocity error
    when tracking stopped integrated once, an acceleration error (a tilt error projects gravity into the
    horizontal: 1 deg is 0.17 m/s^2; plus accelerometer bias) integrated twice, plus ``held_m``, the distance
    flown while the odometry held its position (re-initialising: the motion is not in the odometry at all).
    Non-decreasing in ``tau_s`` and ``held_m``."""
    t = max(float(tau_s), 0.0)
    return vel_sigma_mps * t + 0.5 * acc_sigma_mps2 * t * t + max(float(held_m), 0.0)


def shift_observation(z_capture: F64, R_capture: F64, d_odom: F64, yaw: float, yaw_var: float = 0.0,
                      Q_d: F64 | None = None) -> tuple[F64, F64]:
    """Carry an observation of the position at capture time to now along the odometry ``d_odom``."""
    d = np.asarray(d_odom, float)[:2]
    c, s = math.cos(yaw), math.sin(yaw)
    Rz = np.array([[c, -s], [s, c]])
    g = Rz @ _J @ d
    Qd = np.zeros((2, 2)) if Q_d is None else np.asarray(Q_d, float)[:2, :2]
    z = np.asarray(z_capture, float)[:2] + Rz @ d
    return z, np.asarray(R_capture, float) + Rz @ Qd @ Rz.T + yaw_var * np.outer(g, g)
