"""IMU preintegration on GTSAM's on-manifold model (Forster et al., combined with bias evolution).

:func:`preintegration_params` turns the Kalibr/EuRoC continuous-time densities into GTSAM's covariances.
:class:`ImuBuffer` keeps the raw samples in time order (dropping duplicates and out-of-order ones,
reporting gaps) and integrates any interval ``[t0, t1]`` with the sample-and-hold rule, splitting
the samples at the interval ends so that a camera frame between two IMU samples is handled exactly.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

import gtsam
import numpy as np
from numpy.typing import NDArray

from runtime.frames import GRAVITY_MPS2, so3_exp
from runtime.vio.conf import ImuConf

F64 = NDArray[np.float64]


def preintegration_params(conf: ImuConf, imu_rate_hz: float = 200.0) -> gtsam.PreintegrationCombinedParams:
    """Z-up navigation frame (gravity ``-g`` along z) and the noise model of ``conf``."""
    del imu_rate_hz  # GTSAM takes densities (per sqrt(Hz)) and scales by dt itself
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(GRAVITY_MPS2)
    p.setGyroscopeCovariance(np.eye(3) * conf.gyro_noise**2)
    p.setAccelerometerCovariance(np.eye(3) * conf.acc_noise**2)
    p.setIntegrationCovariance(np.eye(3) * conf.integration_sigma**2)
    p.setBiasOmegaCovariance(np.eye(3) * conf.gyro_walk**2)
    p.setBiasAccCovariance(np.eye(3) * conf.acc_walk**2)
    return p


@dataclass
class GapReport:
    longest_gap_s: float
    n_samples: int


class ImuBuffer:
    """Time-ordered IMU samples with exact interval integration."""

    def __init__(self, max_age_s: float = 30.0) -> None:
        self.t: list[int] = []
        self.gyro: list[F64] = []
        self.acc: list[F64] = []
        self.n_dropped = 0
        self.max_age_ns = int(max_age_s * 1e9)

    def add(self, t_ns: int, gyro: F64, acc: F64) -> bool:
        """Append one sample; returns False (and counts it) when it is a duplicate, out of order or not finite."""
        g, a = np.asarray(gyro, float), np.asarray(acc, float)
        if (self.t and t_ns <= self.t[-1]) or not (np.isfinite(g).all() and np.isfinite(a).all()):
            self.n_dropped += 1
            return False
        self.t.append(int(t_ns))
        self.gyro.append(g)
        self.acc.append(a)
        if len(self.t) > 64 and self.t[-1] - self.t[0] > self.max_age_ns:
            k = len(self.t) // 2
            del self.t[:k], self.gyro[:k], self.acc[:k]
        return True

    @property
    def last_t_ns(self) -> int | None:
        return self.t[-1] if self.t else None

    def window(self, t0_ns: int, t1_ns: int) -> tuple[NDArray[np.int64], F64, F64]:
        i0 = max(bisect.bisect_right(self.t, t0_ns) - 1, 0)
        i1 = bisect.bisect_right(self.t, t1_ns)
        return np.array(self.t[i0:i1], np.int64), np.array(self.gyro[i0:i1]), np.array(self.acc[i0:i1])

    def max_gap_s(self, t0_ns: int, t1_ns: int) -> float:
        ts, _, _ = self.window(t0_ns, t1_ns)
        pts = np.concatenate([[t0_ns], ts[(ts > t0_ns) & (ts < t1_ns)], [t1_ns]])
        if self.t and self.t[-1] < t1_ns:
            pts = np.append(pts[:-1], [self.t[-1], t1_ns])
        return float(np.max(np.diff(pts)) * 1e-9) if len(pts) > 1 else 0.0

    def saturated(self, t0_ns: int, t1_ns: int, acc_max: float, gyro_max: float) -> tuple[int, int] | None:
        """The span of samples around a clip in ``(t0, t1]`` (a sample at or beyond 98 % of the full-scale range on
        any axis: a chip clips there), or None.

        The span reaches over the contiguous samples beyond a tenth of the gyro's range (200 deg/s for a 2000 deg/s
        chip, more than a multirotor turns) or a quarter of the accelerometer's (4 g): the ringing around a clip
        (the chip's anti-aliasing filter; measured on the independent flights' stop, 28-100 rad/s for 10-20 ms
        either side of the clipped samples) is no measurement either."""
        i0 = bisect.bisect_right(self.t, t0_ns)
        i1 = bisect.bisect_right(self.t, t1_ns)
        if i1 <= i0:
            return None
        g = np.abs(np.array(self.gyro[i0:i1])).max(axis=1)
        a = np.abs(np.array(self.acc[i0:i1])).max(axis=1)
        bad = np.flatnonzero((a >= 0.98 * acc_max) | (g >= 0.98 * gyro_max))
        if len(bad) == 0:
            return None
        lo, hi = i0 + int(bad[0]), i0 + int(bad[-1])

        def ringing(k: int) -> bool:
            return bool(np.abs(self.gyro[k]).max() > 0.1 * gyro_max or np.abs(self.acc[k]).max() > 0.25 * acc_max)

        while lo > 0 and ringing(lo - 1):
            lo -= 1
        while hi + 1 < len(self.t) and ringing(hi + 1):
            hi += 1
        return self.t[lo], self.t[hi]

    def integrate(self, pim: gtsam.PreintegratedCombinedMeasurements | gtsam.PreintegratedImuMeasurements,
                  t0_ns: int, t1_ns: int) -> int:
        """Integrate ``[t0, t1]`` into ``pim`` (sample-and-hold); returns the number of samples used."""
        if t1_ns <= t0_ns or not self.t:
            return 0
        dt, g, acc = self._pieces(t0_ns, t1_ns)
        # GTSAM rotates the acceleration by the attitude at the start of the step, a first-order
        # error at 200 Hz on a turning multirotor (~1 cm/s after 5 s); rotating it by half the
        # step's rotation uses the mid-step attitude instead (second order).
        acc_mid = np.einsum("nij,nj->ni", so3_exp((g - pim.biasHat().gyroscope()) * (dt / 2)[:, None]), acc)
        for k in range(len(dt)):
            pim.integrateMeasurement(acc_mid[k], g[k], float(dt[k]))
        return len(dt)

    def _pieces(self, t0_ns: int, t1_ns: int) -> tuple[F64, F64, F64]:
        """Pieces of ``[t0, t1]`` between samples (durations in s) with the linearly interpolated sample at their
        midpoint (second-order accurate; plain sample-and-hold is first order). Past the last sample the last
        value is held."""
        n_all = len(self.t)
        i0 = max(bisect.bisect_right(self.t, t0_ns) - 1, 0)
        i1 = bisect.bisect_right(self.t, t1_ns)
        if i1 <= i0:
            return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
        j1 = min(i1 + 1, n_all)  # the samples and the one after them (the interpolation's right end)
        t = np.array(self.t[i0:j1], np.int64)
        gyro, acc = np.array(self.gyro[i0:j1]), np.array(self.acc[i0:j1])
        n = i1 - i0
        has_next = np.arange(i0 + 1, i1 + 1) < n_all
        t_next = np.where(has_next, t[np.minimum(np.arange(1, n + 1), len(t) - 1)], t1_ns)
        a = np.maximum(t[:n], t0_ns)
        b = np.minimum(t_next, t1_ns)
        keep = b > a
        interp = has_next & (t_next > t[:n])
        w = np.where(interp, ((a + b) / 2 - t[:n]) / np.where(interp, t_next - t[:n], 1), 0.0)[:, None]
        k1 = np.minimum(np.arange(1, n + 1), len(t) - 1)
        g = (1 - w) * gyro[:n] + w * gyro[k1]
        ac = (1 - w) * acc[:n] + w * acc[k1]
        return (b - a)[keep] * 1e-9, g[keep], ac[keep]

    def rotation(self, t0_ns: int, t1_ns: int, gyro_bias: F64) -> F64:
        """Body rotation ``R_b0_b1`` from the gyro alone (for the frontend's prediction)."""
        R = np.eye(3)
        if t1_ns <= t0_ns or not self.t:
            return R
        dt, g, _ = self._pieces(t0_ns, t1_ns)
        for dR in so3_exp((g - gyro_bias) * dt[:, None]):
            R = R @ dR
        return R
