"""Is the fused covariance honest in normal flight? The EKF's odometry drift model and the drift
fraction the fusion measures in flight, on synthetic streams (pure math, seconds).

The odometry's error is mostly a constant scale and heading error, the same for every frame: the filter's
drift must grow with the distance flown since its last update, independent of the camera rate. The model
before (an independent ``(f |d|)^2`` per frame) is the control that fails each check. The real pipeline's
consistency (err/std and NEES over whole simulated flights) is measured in ``bench/faults.py``."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_localize_fusion import CENTRE, STRIDE, _candidates, _scenario

from runtime.localize.ekf import EkfConf, PositionEkf
from runtime.localize.fusion import DriftConf, Fusion, FusionConf
from runtime.types import FixStatus

FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _straight(ekf: PositionEkf, n: int, length: float, white: bool) -> None:
    d = np.array([length / n, 0.0])
    for _ in range(n):
        if white:  # the model before: an independent drift per frame
            ekf.propagate(d, 0.0, 0.0, Q_d=(ekf.conf.drift_frac * length / n) ** 2 * np.eye(2))
        else:
            ekf.propagate(d, 0.0, 0.0)


@pytest.mark.parametrize("white", [False, True])
def test_drift_covariance_does_not_depend_on_the_frame_rate(white: bool) -> None:
    """200 m flown in 20 or in 400 frames: the same drift (2 % of 200 m = 4 m), not 20x less at 20x the rate."""
    conf = EkfConf(drift_frac=0.02, q_min_m2=0.0)
    P = {}
    for n in (20, 400):
        ekf = PositionEkf(np.zeros(2), 1e-2 * np.eye(2), conf)
        _straight(ekf, n, 200.0, white)
        P[n] = ekf.P
    if white:  # the control: the old model depends on the rate and is far too small
        assert P[400][0, 0] < 0.1 * P[20][0, 0] and P[400][0, 0] < 1.0
    else:
        np.testing.assert_allclose(P[400], P[20], rtol=1e-9)
        assert P[20][0, 0] == pytest.approx(1e-2 + 16.0)


@pytest.mark.parametrize("white", [False, True])
def test_nees_with_a_constant_scale_and_heading_error(white: bool) -> None:
    """Odometry with a constant scale and heading error (each ~ N(0, f^2), per flight) along random curved
    paths: the dead-reckoned error's NEES averages about 2 (at most: a curved path is shorter than flown);
    the per-frame model is overconfident by the number of frames."""
    f = 0.05
    rng = np.random.default_rng(0)
    nees = []
    for _run in range(200):
        s, dpsi = rng.normal(0, f, 2)
        M = np.array([[1 + s, -dpsi], [dpsi, 1 + s]])
        x = np.zeros(2)
        ekf = PositionEkf(x, 1e-2 * np.eye(2), EkfConf(drift_frac=f, q_min_m2=0.0))
        h = rng.uniform(-math.pi, math.pi)
        for _k in range(100):
            h += rng.normal(0, 0.1)
            d = np.array([math.cos(h), math.sin(h)]) * rng.uniform(0.5, 2.0)
            x = x + d
            dm = M @ d
            if white:
                ekf.propagate(dm, 0.0, 0.0, Q_d=(f * float(np.linalg.norm(dm))) ** 2 * np.eye(2))
            else:
                ekf.propagate(dm, 0.0, 0.0)
        e = x - ekf.x
        nees.append(float(e @ np.linalg.solve(ekf.P, e)))
    m = float(np.mean(nees))
    if white:
        assert m > 20.0
    else:
        assert 1.0 < m < 2.6


@FAST
@given(seq=st.lists(st.tuples(st.floats(-20, 20), st.floats(-20, 20), st.floats(-math.pi, math.pi),
                              st.floats(0.0, 0.05), st.floats(0.0, 0.5), st.sampled_from([0, 1, 2]),
                              st.floats(-50, 50), st.floats(-50, 50), st.floats(0.5, 1e3)),
                    min_size=1, max_size=40),
       p0=st.floats(1.0, 1e5))
def test_drift_model_covariance_psd_and_never_shrinks_without_a_fix(seq: list, p0: float) -> None:
    """Any sequence of moves (turning back included), changing yaw variances and drift fractions, and
    updates that rebase or keep the drift: P stays symmetric PSD and finite, dead reckoning never shrinks it
    in any direction, an accepted update never grows it in any direction."""
    ekf = PositionEkf(np.zeros(2), p0 * np.eye(2), EkfConf())
    for dx, dy, yaw, yaw_var, frac, upd, ze, zn, r in seq:
        ekf.set_drift_frac(frac)
        before = ekf.P.copy()
        ekf.propagate(np.array([dx, dy, 0.0]), yaw, yaw_var)
        assert np.allclose(ekf.P, ekf.P.T) and np.isfinite(ekf.P).all()
        assert np.linalg.eigvalsh(ekf.P - before).min() >= -1e-7 * max(1.0, np.abs(before).max())
        if upd:
            before = ekf.P.copy()
            res = ekf.update(np.array([ze, zn]), r * np.eye(2), rebase=upd == 1)
            assert np.linalg.eigvalsh(ekf.P).min() >= -1e-9 and np.isfinite(ekf.x).all()
            if res.accepted:
                assert np.linalg.eigvalsh(before - ekf.P).min() >= -1e-6 * max(1.0, np.abs(before).max())
            # the next move starts from a PSD reference whatever was kept of the drift
            ekf.propagate(np.zeros(3), 0.0, 0.0)
            assert np.linalg.eigvalsh(ekf.P).min() >= -1e-9


def _fly(scale: float, conf: FusionConf, seed: int = 0) -> tuple[np.ndarray, float]:
    """10 Hz VIO whose scale is ``scale`` times the truth's, VPR candidates and a 0.5 m registration fix per
    2.5 s (0.5 s late). Returns err/std of the aligned frames and the fusion's drift fraction at the end."""
    t, truth, p = _scenario(seed, n_frames=1500)
    p = p.copy()
    p[:, :2] = (p[:, :2] - p[0, :2]) * scale + p[0, :2]
    rng = np.random.default_rng(seed + 10)
    f = Fusion(conf, STRIDE, CENTRE, 2000.0)
    r = []
    for i in range(len(t)):
        s = f.on_vio(int(t[i] * 1e9), p[i])
        j = i - 5
        if j >= 0 and j % 25 == 0:
            f.on_retrieval(int(t[j] * 1e9), p[j], _candidates(rng, truth[j]),
                           registered=(truth[j] + rng.normal(0, 0.5, 2), 0.25 * np.eye(2)))
        if s.status is FixStatus.ALIGNED:
            r.append(float(np.linalg.norm(s.en_map - truth[i])) / math.sqrt(float(np.trace(s.cov))))
    return np.array(r), f.drift_frac


def test_fusion_measures_the_odometry_drift_between_fixes() -> None:
    """A VIO 10 % off in scale (a young VIO, or a wrong altitude prior): the fusion measures about that drift
    from pairs of registration fixes and stays honest (truth within 3 sigma); with the measurement off
    (the assumed 2 %) most frames are over-confident. An accurate VIO keeps the assumed 2 %."""
    on, f_on = _fly(1.10, FusionConf())
    off, f_off = _fly(1.10, dataclasses.replace(FusionConf(), drift=DriftConf(enabled=False)))
    assert len(on) > 1000 and np.mean(on > 3.0) < 0.01 and 0.05 < f_on <= 0.15
    # (the integrity monitor puts part of the over-confident stretch in doubt: those rows are not aligned)
    assert f_off == pytest.approx(0.02) and np.mean(off > 3.0) > 0.25
    good, f_good = _fly(1.0, FusionConf())
    assert f_good < 0.03 and np.mean(good > 3.0) < 0.01  # as honest as the measured case (one seed: not 0 exactly)
