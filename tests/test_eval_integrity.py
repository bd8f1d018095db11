"""Integrity metrics on hand-built tracks whose answers are known row by row."""

from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.eval.integrity import IntegrityConf, confidently_wrong, integrity, row_durations

A, D, L = "aligned", "dead_reckoning", "lost"


def track(status: list[str], err_e: list[float], std: float | list[float] = 2.0, dt_s: float = 0.1,
          hpl: list[float] | None = None):  # type: ignore[no-untyped-def]
    """Rows every ``dt_s`` with the estimate ``err_e`` metres east of a truth moving north."""
    n = len(status)
    t = (np.arange(n) * dt_s * 1e9).astype(np.int64) + 1_700_000_000_000_000_000
    truth = np.stack([np.full(n, 500.0), 1000.0 + 10.0 * np.arange(n)], axis=1)
    est = truth + np.stack([np.asarray(err_e, float), np.zeros(n)], axis=1)
    s = np.broadcast_to(np.asarray(std, float), (n,)).astype(float)
    return integrity(t, est, s, s, status, truth, None if hpl is None else np.asarray(hpl, float))


def test_time_to_first_fix_and_aligned_fractions() -> None:
    r = track([D, D, D, A, A, L, A, A, A, A], [50, 50, 50, 1, 1, 5, 1, 1, 1, 1])
    assert r.time_to_first_fix_s == pytest.approx(0.3)
    # 6 aligned rows of 0.1 s each in 1.0 s of rows (the last one counted as a median interval)
    assert r.fraction_aligned == pytest.approx(0.6)
    assert r.fraction_aligned_after_fix == pytest.approx(6 / 7)
    assert r.duration_s == pytest.approx(0.9)
    assert r.aligned_rows == 6


def test_never_aligned_has_no_fix_and_no_aligned_errors() -> None:
    r = track([D] * 5, [100.0] * 5)
    assert math.isnan(r.time_to_first_fix_s)
    assert r.fraction_aligned == 0.0
    assert math.isnan(r.fraction_aligned_after_fix)
    assert math.isnan(r.max_error_aligned_m) and math.isnan(r.sigma_consistency)
    assert r.confidently_wrong_s == 0.0 and r.confidently_wrong_rows == 0


def test_confidently_wrong_needs_aligned_large_error_and_small_sigma() -> None:
    # row 1: 40 m off with σ = 2.8 m -> wrong; row 2: 40 m off with σ = 28 m -> honest; row 3: lost, 40 m -> not
    # counted; row 4: 12 m off with σ 1.4 m -> under the 15 m floor
    status = [A, A, A, L, A, A]
    err = [1.0, 40.0, 40.0, 40.0, 12.0, 1.0]
    std = [1.0, 2.0, 20.0, 2.0, 1.0, 1.0]
    r = track(status, err, std)
    assert r.confidently_wrong_rows == 1
    assert r.confidently_wrong_s == pytest.approx(0.1)
    assert r.max_error_aligned_m == pytest.approx(40.0)
    assert r.mean_error_aligned_m == pytest.approx((1 + 40 + 40 + 12 + 1) / 5)
    # within 3σ: rows 0 (1 <= 4.2), 2 (40 <= 84.9), 5; not rows 1 and 4 (12 > 4.2)
    assert r.sigma_consistency == pytest.approx(3 / 5)


def test_wrong_seconds_follow_row_intervals_not_row_counts() -> None:
    t = np.array([0, 1, 2, 5, 6], np.int64) * 1_000_000_000  # a 3 s gap after row 2
    truth = np.zeros((5, 2))
    est = np.array([[0, 0], [0, 0], [100, 0], [0, 0], [0, 0]], float)
    s = np.ones(5)
    r = integrity(t, est, s, s, [A] * 5, truth)
    assert r.confidently_wrong_rows == 1
    assert r.confidently_wrong_s == pytest.approx(3.0)


def test_nan_sigma_falls_back_to_floor_and_missing_truth_is_not_scored() -> None:
    aligned = np.array([True, True, True])
    wrong = confidently_wrong(np.array([20.0, 10.0, np.nan]), np.array([np.nan, np.nan, 1.0]), aligned)
    assert wrong.tolist() == [True, False, False]
    t = np.arange(3, dtype=np.int64) * 100_000_000
    truth = np.array([[0, 0], [np.nan, np.nan], [0, 0]], float)
    r = integrity(t, np.zeros((3, 2)), np.ones(3), np.ones(3), [A, A, A], truth)
    assert r.aligned_rows == 2


def test_custom_threshold() -> None:
    t = np.arange(2, dtype=np.int64) * 100_000_000
    est = np.array([[8.0, 0.0], [0.0, 0.0]])
    s = np.full(2, 0.5)
    assert integrity(t, est, s, s, [A, A], np.zeros((2, 2))).confidently_wrong_rows == 0
    tight = integrity(t, est, s, s, [A, A], np.zeros((2, 2)), conf=IntegrityConf(floor_m=5.0))
    assert tight.confidently_wrong_rows == 1


def test_hpl_consistency_only_with_hpl() -> None:
    assert track([A, A], [1.0, 1.0]).hpl_consistency is None
    r = track([D, A, A, A, A], [9, 2, 9, 30, 1], hpl=[1, 5, 5, 50, 0.5])
    # aligned rows: 2 <= 5 yes, 9 <= 5 no, 30 <= 50 yes, 1 <= 0.5 no
    assert r.hpl_consistency == pytest.approx(0.5)


def test_row_durations() -> None:
    assert row_durations(np.array([0], np.int64)).tolist() == [0.0]
    d = row_durations(np.array([0, 100_000_000, 200_000_000, 1_200_000_000], np.int64))
    assert d == pytest.approx([0.1, 0.1, 1.0, 0.1])


def test_mismatched_status_length_is_an_error() -> None:
    with pytest.raises(ValueError):
        integrity(np.arange(3, dtype=np.int64), np.zeros((3, 2)), np.ones(3), np.ones(3), [A, A], np.zeros((3, 2)))
