"""Pure-math tests of filtering (DBSCAN), gravity-constrained alignment and the position EKF."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from runtime.frames import rot_z
from runtime.localize.alignment import AlignConf, align_rigid_3d, align_window, procrustes_yaw
from runtime.localize.ekf import PositionEkf, shift_observation
from runtime.localize.filtering import ClusterSize, FilterConf, filter_candidates

STRIDE = 40.0


# --- filtering -----------------------------------------------------------------------------------------
def test_dbscan_removes_planted_false_positives() -> None:
    rng = np.random.default_rng(1)
    truth = np.array([1000.0, 2000.0])
    good = truth + rng.uniform(-STRIDE, STRIDE, size=(5, 2))  # neighbouring tiles of the true place
    bad = np.array([[5000.0, 2000.0], [1000.0, 9000.0], [-3000.0, -100.0], [7000.0, 7000.0]])
    en = np.vstack([bad[:2], good, bad[2:]])  # false positives ranked first, like an aliased scene
    obs = filter_candidates(en, None, STRIDE)
    assert obs is not None
    assert obs.keep.tolist() == [False, False, True, True, True, True, True, False, False]
    assert np.linalg.norm(obs.en_map - truth) < STRIDE
    # The covariance is at least the tile quantisation and covers the cluster spread.
    assert np.all(np.linalg.eigvalsh(obs.cov) >= STRIDE**2 / 12 - 1e-9)


def test_dbscan_all_singletons_gives_no_observation_and_nf_keeps_all() -> None:
    en = np.array([[0.0, 0.0], [1000.0, 0.0], [0.0, 1000.0]])
    assert filter_candidates(en, None, STRIDE) is None
    nf = filter_candidates(en, None, STRIDE, FilterConf(enabled=False))
    assert nf is not None and nf.n_kept == 3


def test_dbscan_cluster_size_count_vs_rank_weighted() -> None:
    a = np.array([[0.0, 0.0], [30.0, 0.0]])  # a pair ranked first
    b = np.array([[2000.0, 0.0], [2030.0, 10.0], [2000.0, 40.0]])  # a triple further down the list
    en, sc = np.vstack([a, b]), np.array([0.9, 0.8, 0.7, 0.6, 0.5])
    obs = filter_candidates(en, sc, STRIDE, FilterConf(size=ClusterSize.COUNT))
    assert obs is not None and obs.keep.tolist() == [False, False, True, True, True]
    obs = filter_candidates(en, sc, STRIDE, FilterConf(size=ClusterSize.RANK_WEIGHTED))
    assert obs is not None and obs.keep.tolist() == [True, True, False, False, False]
    # ... and a singleton ranked first never survives: the triple at ranks 1-3 wins under both measures
    en2 = np.vstack([[[-5000.0, 0.0]], b, a])
    for size in ClusterSize:
        obs = filter_candidates(en2, None, STRIDE, FilterConf(size=size))
        assert obs is not None and obs.keep.tolist() == [False, True, True, True, False, False]


# --- alignment -----------------------------------------------------------------------------------------
def _straight_track(n: int, length: float, z: float = 80.0) -> np.ndarray:
    s = np.linspace(0.0, length, n)
    return np.stack([s, 0.3 * s, np.full(n, z)], axis=1)


def test_gravity_constrained_alignment_recovers_yaw_on_collinear_track() -> None:
    rng = np.random.default_rng(2)
    p_odom = _straight_track(20, 400.0)
    yaw_true, t_true = math.radians(117.0), np.array([5.0e5, 4.2e6])
    R = rot_z(yaw_true)[:2, :2]
    q = p_odom[:, :2] @ R.T + t_true + rng.normal(0, 5.0, size=(20, 2))
    al = align_window(p_odom, q, np.repeat((25.0 * np.eye(2))[None], 20, 0), STRIDE)
    assert al is not None and al.trusted
    assert abs(math.degrees(math.remainder(al.yaw - yaw_true, 2 * math.pi))) < 2.0
    assert np.linalg.norm(al.apply(p_odom[-1]) - (R @ p_odom[-1, :2] + t_true)) < 10.0


def _rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(Ra.T @ Rb) - 1.0) / 2.0, -1.0, 1.0)))


def test_unconstrained_alignment_is_degenerate_on_collinear_track() -> None:
    rng = np.random.default_rng(3)
    n = 20
    p_odom = _straight_track(n, 400.0)
    R_true = rot_z(math.radians(117.0))
    q3 = p_odom @ R_true.T + np.array([5.0e5, 4.2e6, 0.0])
    q3_noisy = q3 + np.hstack([rng.normal(0, 5.0, (n, 2)), np.zeros((n, 1))])
    # A 1 mm vertical wiggle of the odometry (5000x below the map noise), orthogonal to the line's
    # parameter so that it only touches the rotation about the line. Which rotation the SVD returns for
    # the exact line is the LAPACK kernel's choice, so the test asserts what the perturbations do instead.
    s = np.linspace(0.0, 1.0, n)
    wiggle = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
    A = np.stack([np.ones(n), s], axis=1)
    wiggle -= A @ np.linalg.lstsq(A, wiggle, rcond=None)[0]
    wiggle *= 1e-3 / np.abs(wiggle).max()
    fits = []
    for sign in (1.0, -1.0):
        p = p_odom.copy()
        p[:, 2] += sign * wiggle
        R, t, S = align_rigid_3d(p, q3_noisy)
        # The cross-covariance of a line has rank one: the degeneracy shows in the singular values ...
        assert S[1] / S[0] < 1e-6
        # ... and the fit of the line itself still succeeds,
        assert np.linalg.norm((R @ p_odom[-1] + t)[:2] - q3[-1, :2]) < 20.0
        fits.append(R)
    # ... but the rotation about the line is not determined: mirrored millimetre wiggles turn the fit by
    # far more than any noise could (the exact answer is half a turn), tilting "up" away from gravity.
    assert _rotation_angle_deg(fits[0], fits[1]) > 90.0
    tilts = [math.degrees(math.acos(np.clip((R @ np.array([0, 0, 1.0]))[2], -1, 1))) for R in fits]
    assert max(tilts) > 10.0
    # The gravity-constrained fit of the same data does not care about the wiggle.
    yaws = []
    for sign in (1.0, -1.0):
        p = p_odom.copy()
        p[:, 2] += sign * wiggle
        al = align_window(p, q3_noisy[:, :2], np.repeat((25.0 * np.eye(2))[None], n, 0), STRIDE)
        assert al is not None and al.trusted
        yaws.append(al.yaw)
    assert abs(math.remainder(yaws[0] - yaws[1], 2 * math.pi)) < 1e-9


def test_alignment_rejects_outliers_and_flags_ambiguity() -> None:
    rng = np.random.default_rng(4)
    # An L-shaped track, 12 keyframes, 4 gross outliers
    s = np.linspace(0, 300, 12)
    p = np.stack([np.minimum(s, 150), np.maximum(s - 150, 0), np.zeros(12)], axis=1)
    yaw, t = 0.7, np.array([100.0, -50.0])
    q = p[:, :2] @ rot_z(yaw)[:2, :2].T + t + rng.normal(0, 4.0, (12, 2))
    q[[1, 5, 8, 10]] += rng.uniform(500, 2000, (4, 2))
    C = np.repeat((16.0 * np.eye(2))[None], 12, 0)
    al = align_window(p, q, C, STRIDE)
    assert al is not None and al.trusted
    assert not al.inliers[[1, 5, 8, 10]].any() and al.inliers.sum() == 8
    assert abs(al.yaw - yaw) < math.radians(3)
    # Two equally supported placements: not trusted.
    q2 = p[:, :2] @ rot_z(yaw)[:2, :2].T + t + rng.normal(0, 4.0, (12, 2))
    q2[6:] += np.array([3000.0, 0.0])
    amb = align_window(p, q2, C, STRIDE)
    assert amb is None or not amb.trusted


def test_alignment_not_trusted_on_short_track() -> None:
    p = _straight_track(8, 15.0)
    q = p[:, :2] + 3.0
    al = align_window(p, q, np.repeat((100.0 * np.eye(2))[None], 8, 0), STRIDE, AlignConf(min_pair_m=1.0))
    assert al is not None and not al.trusted


@settings(max_examples=25, deadline=None)
@given(yaw=st.floats(-math.pi, math.pi), tx=st.floats(-1e5, 1e5), ty=st.floats(-1e5, 1e5))
def test_procrustes_exact_on_noise_free_data(yaw: float, tx: float, ty: float) -> None:
    p = np.random.default_rng(0).uniform(-200, 200, (6, 2))
    q = p @ rot_z(yaw)[:2, :2].T + np.array([tx, ty])
    y, t = procrustes_yaw(p, q)
    assert abs(math.remainder(y - yaw, 2 * math.pi)) < 1e-9
    assert np.allclose(t, [tx, ty], atol=1e-6)


# --- EKF -----------------------------------------------------------------------------------------------
def _simulate_nees(seed: int, sigma_d: float, sigma_z: float, steps: int = 200) -> np.ndarray:
    rng = np.random.default_rng(seed)
    yaw = rng.uniform(-math.pi, math.pi)
    Rz = rot_z(yaw)[:2, :2]
    x = np.zeros(2)
    P0 = 100.0 * np.eye(2)
    ekf = PositionEkf(x + rng.multivariate_normal([0, 0], P0), P0)
    nees = []
    for k in range(steps):
        d_true = rng.normal(0, 3.0, 2)
        x = x + Rz @ d_true
        d_meas = d_true + rng.normal(0, sigma_d, 2)  # odom-frame noise, rotated by the filter
        ekf.propagate(d_meas, yaw, 0.0, Q_d=sigma_d**2 * np.eye(2))
        if k % 10 == 0:
            z = x + rng.normal(0, sigma_z, 2)
            ekf.update(z, sigma_z**2 * np.eye(2), gated=False)
        e = x - ekf.x
        nees.append(float(e @ np.linalg.solve(ekf.P, e)))
    return np.array(nees)


@settings(max_examples=8, deadline=None)
@given(sigma_d=st.floats(0.05, 1.0), sigma_z=st.floats(2.0, 30.0))
def test_ekf_nees_is_consistent(sigma_d: float, sigma_z: float) -> None:
    runs = np.array([_simulate_nees(s, sigma_d, sigma_z) for s in range(30)])
    mean_nees = float(runs.mean())  # 30 runs x 200 steps: expected 2 (the state dimension)
    assert 1.6 < mean_nees < 2.4


def test_ekf_overconfident_filter_fails_nees() -> None:
    """The NEES check can fail: a filter told the odometry is 10x better than it is is inconsistent."""
    rng = np.random.default_rng(0)
    x = np.zeros(2)
    ekf = PositionEkf(x, np.eye(2))
    nees = []
    for _ in range(200):
        d = rng.normal(0, 3.0, 2)
        x = x + d
        ekf.propagate(d + rng.normal(0, 1.0, 2), 0.0, 0.0, Q_d=0.01 * np.eye(2))
        e = x - ekf.x
        nees.append(float(e @ np.linalg.solve(ekf.P, e)))
    assert np.mean(nees) > 10


def test_ekf_gate_rejects_outlier_and_shift_moves_late_observation() -> None:
    ekf = PositionEkf(np.array([0.0, 0.0]), 25.0 * np.eye(2))
    assert not ekf.update(np.array([500.0, 0.0]), 100.0 * np.eye(2)).accepted
    assert np.allclose(ekf.x, 0.0)
    assert ekf.update(np.array([5.0, 0.0]), 100.0 * np.eye(2)).accepted
    z, R = shift_observation(np.array([1.0, 2.0]), np.eye(2), np.array([10.0, 0.0, 3.0]), math.pi / 2, 0.01)
    assert np.allclose(z, [1.0, 12.0]) and R[0, 0] > 1.0


@pytest.mark.parametrize("yaw_var", [0.0, 0.01])
def test_ekf_yaw_uncertainty_inflates_across_track(yaw_var: float) -> None:
    ekf = PositionEkf(np.zeros(2), np.eye(2))
    ekf.propagate(np.array([100.0, 0.0]), 0.0, yaw_var, Q_d=np.zeros((2, 2)))
    assert ekf.P[1, 1] == pytest.approx(1.0 + 1e4 * yaw_var + 1e-4)


def _mixed_window(rng: np.random.Generator, yaw: float, t: np.ndarray) -> tuple[np.ndarray, ...]:
    """A 400 m track seen by 16 tile-level fixes (25 m std) and 4 sub-tile fixes (3 m std)."""
    n = 20
    s = np.linspace(0.0, 400.0, n)
    p = np.stack([s, 60.0 * np.sin(s / 80.0)], axis=1)
    sd = np.full(n, 25.0)
    sd[[4, 9, 14, 19]] = 3.0
    q = p @ rot_z(yaw)[:2, :2].T + t + rng.standard_normal((n, 2)) * sd[:, None]
    return p, q, sd[:, None, None] ** 2 * np.eye(2)[None]


def test_window_alignment_weights_the_fixes_it_claims_to_rest_on() -> None:
    """The window fit weighs each keyframe by its observation's information, as its covariance assumes: the
    yaw errors it makes are those its std states (NEES about 1), where an equal-weight fit of the same windows,
    pulled by the tile-level fixes, is several of its std off."""
    rng = np.random.default_rng(11)
    yaw, t = math.radians(-12.0), np.array([500.0, -300.0])
    nees = []
    for _ in range(200):
        p, q, C = _mixed_window(rng, yaw, t)
        al = align_window(p, q, C, STRIDE, AlignConf(inlier_strides=5.0))
        assert al is not None
        nees.append((al.yaw - yaw) ** 2 / al.cov[0, 0])
    assert 0.6 < float(np.mean(nees)) < 1.6

