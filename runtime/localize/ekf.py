"""EKF on the world (map) position of the body (FoundLoc, He et al. 2023, Sec. III: fusion).

State ``x = (e, n)`` in the pack CRS, covariance ``P``.

Propagation from anchored odometry: with the alignment yaw ``psi`` and the VIO displacement ``d`` (odom
frame) between two frames, ``x+ = x + R_z(psi) d``. The odometry's error is not white per frame: a yaw error
of the alignment, a scale error and the VIO's slow drift are the same for every frame, so the error of the
dead-reckoned position grows with the distance flown, not with its square root (summing an independent
``(f |d|)^2`` per frame made the covariance depend on the camera rate and shrink it by sqrt(frames): a
4-5 m error under a 0.7 m std on the simulated flights). The filter therefore keeps the odometry
displacement ``D`` and the path length ``L`` since its reference epoch (the last update, or the start) and

    P(t) = P_ref + (f L)^2 I + (R J D) s_psi^2 (R J D)^T + sum(R Q_d R^T) + n q_min I

with ``f`` = ``drift_frac`` (a fraction of the distance flown), ``s_psi`` the alignment yaw standard
deviation (an uncertain heading inflates the covariance across the displacement), ``Q_d`` an optional
independent (white) covariance per increment, and ``q_min`` a per-step floor. ``P(t)`` is recomputed from
``P_ref`` at every step (so it stays PSD when ``D`` shrinks on a turn back) and becomes the new ``P_ref``
after an update. Correlation across updates (the same yaw error before and after a fix) is not modelled:
a fix resets the drift, as a position-only filter must.

Correctors (all position observations ``z = x + v``, ``v ~ N(0, R)``, standard Kalman update, Joseph form):
- *anchored* (long-term memory): the VIO position mapped by the current alignment; ``R`` from the
  alignment covariance (:meth:`runtime.localize.alignment.Alignment.cov_at`);
- *instant*: the latest filtered VPR observation; ``R`` from the DBSCAN cluster spread and tile size;
- *registration*: a sub-tile registration fix with its own covariance.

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
        from scipy.stats import chi2  # lazily: scipy.stats is most of a short command's start-up

        self.gate = float(chi2.ppf(conf.gate_prob, df=2))
        # Odometry since the reference epoch (module docstring): the drift covariance ``_V`` in ``P`` is
        # recomputed from the displacement ``_D`` (odom frame) and the path length ``_L``.
        self._D = np.zeros(2)
        self._L = 0.0
        self._V = np.zeros((2, 2))
        self._f_ref = 0.0
        self._yaw_var_ref = 0.0
        # drift fraction in use: conf.drift_frac, or more where the fusion measured more (set_drift_frac)
        self.drift_frac = float(conf.drift_frac)

    def set_drift_frac(self, frac: float) -> None:
        """Use drift fraction ``frac`` (never below ``conf.drift_frac``) for the drift since the last update
        and from now on: the next :meth:`propagate` recomputes that drift with it."""
        f = float(frac)
        self.drift_frac = max(float(self.conf.drift_frac), f if math.isfinite(f) else 0.0)

    def propagate(self, d_odom: F64, yaw: float, yaw_var: float = 0.0, Q_d: F64 | None = None,
                  drift: bool | None = None) -> None:
        """Advance by the odom displacement ``d_odom`` (2|3,) rotated by the alignment yaw. ``Q_d``: an
        independent (white) covariance of this increment (odom frame), which replaces the
        distance-proportional drift unless ``drift=True``; without it the drift model applies."""
        drift = Q_d is None if drift is None else drift
        d = np.asarray(d_odom, float)[:2]
        c, s = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, -s], [s, c]])
        self.x = self.x + R @ d
        base = self.P - self._V  # P_ref plus what was added since (white increments, inflation)
        if Q_d is not None:
            base = base + R @ np.asarray(Q_d, float)[:2, :2] @ R.T
        base = base + self.conf.q_min_m2 * np.eye(2)
        self._D = self._D + d
        self._L += float(np.linalg.norm(d)) if drift else 0.0
        # the largest drift fraction and yaw variance since the reference: the position already carried
        # along with a worse heading or odometry keeps that error when a better alignment or estimate comes
        self._f_ref = max(self._f_ref, self.drift_frac)
        self._yaw_var_ref = max(self._yaw_var_ref, float(yaw_var) if math.isfinite(yaw_var) else 0.0)
        g = R @ _J @ self._D
        V = (self._f_ref * self._L) ** 2 * np.eye(2) + self._yaw_var_ref * np.outer(g, g)
        # Never less than before (dead reckoning does not shrink the uncertainty): flying back along the
        # same line would cancel a pure yaw error, but the rest of the odometry's error does not cancel.
        w, U = np.linalg.eigh(V - self._V)
        self._V = self._V + (U * np.clip(w, 0.0, None)) @ U.T
        self.P = base + self._V
        self.P = 0.5 * (self.P + self.P.T)

    def drift_var(self) -> float:
        """Isotropic odometry drift variance (``(f L)^2``) accrued in ``P`` since the last update."""
        return (self._f_ref * self._L) ** 2

    def _rebase(self) -> None:
        """The present ``P`` becomes the reference: drift from here on starts at zero."""
        self._D = np.zeros(2)
        self._L = 0.0
        self._V = np.zeros((2, 2))
        self._f_ref = 0.0
        self._yaw_var_ref = 0.0

    def inflate(self, var_m2: float) -> None:
        """Add isotropic position variance (time without visual tracking; see the module docstring)."""
        if var_m2 > 0.0:
            self.P = self.P + float(var_m2) * np.eye(2)

    def _own(self, common_var: float) -> tuple[F64, float]:
        """``P`` less the isotropic ``common_var`` it shares with an observation (clipped so what is left
        stays positive definite: updates since may already have removed part of it)."""
        c = min(max(float(common_var), 0.0), max(float(np.linalg.eigvalsh(self.P)[0]) - 1e-6, 0.0))
        return self.P - c * np.eye(2), c

    def innovation(self, z: F64, R: F64, common_var: float = 0.0) -> tuple[F64, F64]:
        """Innovation ``z - x`` and its covariance, as :meth:`update` would test them."""
        return np.asarray(z, float)[:2] - self.x, self._own(common_var)[0] + np.asarray(R, float)

    def nis(self, z: F64, R: F64, common_var: float = 0.0) -> float:
        nu = np.asarray(z, float)[:2] - self.x
        S = self._own(common_var)[0] + np.asarray(R, float)
        return float(nu @ np.linalg.solve(S, nu))

    def update(self, z: F64, R: F64, *, gated: bool = True, common_var: float = 0.0,
               rebase: bool = True) -> UpdateResult:
        """Kalman update with a position observation; rejected (state unchanged) outside the gate.

        ``common_var``: isotropic odometry drift variance that the observation shares with the state (both
        carried along the same odometry since the observation's epoch): left out of the gain and of the
        gate, and kept in ``P`` (the observation cannot reduce it). ``rebase=False``: the odometry drift
        since the last update keeps growing from where it is (a weak update that leaves that drift in place,
        e.g. the anchored corrector, whose gain is a few percent)."""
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
        if rebase or self._L <= 0.0:
            self._rebase()
        else:
            # The drift keeps growing from where it is, scaled down only as far as the posterior needs so
            # that P - V stays PSD (largest s^2 <= 1 with P - s^2 V >= 0: a generalized eigenvalue).
            from scipy.linalg import eigh

            s2 = min(1.0, float(eigh(self.P, self._V + 1e-12 * np.eye(2), eigvals_only=True)[0])) * (1.0 - 1e-9)
            s2 = max(s2, 0.0)
            self._D, self._L, self._V = self._D * math.sqrt(s2), self._L * math.sqrt(s2), self._V * s2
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
