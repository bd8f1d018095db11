"""The fusion state machine on synthetic VIO + VPR streams: kidnapped start, baselines, wrong alignment."""

from __future__ import annotations

import math

import numpy as np

from runtime.frames import rot_z
from runtime.localize.fusion import Baseline, Fusion, FusionConf
from runtime.types import FixStatus

STRIDE = 40.0
CENTRE = np.array([500_000.0, 4_000_000.0])


def lawnmower_truth(n_frames: int, speed: float = 8.0, hz: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """(t, map positions) of a lawnmower around CENTRE: 300 m legs 60 m apart, flown at ``speed``."""
    t = np.arange(n_frames) / hz
    s = speed * t
    leg = 300.0
    k = np.floor(s / (leg + 60)).astype(int)
    u = s - k * (leg + 60)
    x = np.where(u < leg, np.where(k % 2 == 0, u, leg - u), np.where(k % 2 == 0, leg, 0.0))
    y = 60.0 * k + np.where(u < leg, 0.0, u - leg)
    return t, CENTRE + np.stack([x, y], 1) - 150.0


def _scenario(seed: int, n_frames: int = 1800, speed: float = 8.0, hz: float = 10.0):
    """Truth in the map (a lawnmower), VIO = truth in a yawed/offset odom frame with a slow drift."""
    rng = np.random.default_rng(seed)
    t, truth = lawnmower_truth(n_frames, speed, hz)
    yaw_odom_map = 1.1
    R = rot_z(-yaw_odom_map)[:2, :2]
    drift = np.cumsum(rng.normal(0, 0.02, (n_frames, 2)), 0)
    p_odom = np.hstack([(truth - truth[0]) @ R.T + drift, np.full((n_frames, 1), 90.0)])
    return t, truth, p_odom


def _candidates(rng: np.random.Generator, truth_en: np.ndarray, k: int = 8, n_false: int = 3) -> np.ndarray:
    good = truth_en + rng.normal(0, STRIDE / 3, (k - n_false, 2))
    bad = CENTRE + rng.uniform(-2000, 2000, (n_false, 2))
    c = np.vstack([good, bad])
    rng.shuffle(c)
    return c


def _run(fusion: Fusion, t, truth, p_odom, cand_fn, kf_every: int = 25):
    rng = np.random.default_rng(99)
    out = []
    for i in range(len(t)):
        st = fusion.on_vio(int(t[i] * 1e9), p_odom[i])
        out.append(st)
        # The VPR result of keyframe i arrives 5 frames later (late measurement).
        j = i - 5
        if j >= 0 and j % kf_every == 0:
            fusion.on_retrieval(int(t[j] * 1e9), p_odom[j], cand_fn(rng, j, truth[j]))
    err = np.array([np.linalg.norm(s.en_map - truth[i]) for i, s in enumerate(out)])
    status = [s.status for s in out]
    return err, status


def test_kidnapped_start_fixes_and_tracks() -> None:
    t, truth, p = _scenario(0)
    f = Fusion(FusionConf(), STRIDE, CENTRE, 2000.0)
    err, status = _run(f, t, truth, p, lambda rng, j, tr: _candidates(rng, tr))
    assert status[0] is FixStatus.DEAD_RECKONING
    first = status.index(FixStatus.ALIGNED)
    assert t[first] < 60.0
    after = err[first:]
    assert np.mean(after) < STRIDE / 2 and np.max(after[len(after) // 4:]) < STRIDE
    assert all(s is FixStatus.ALIGNED for s in status[first:])


def test_baselines_with_false_positives_ranked_first() -> None:
    """40 % of keyframes have a false positive ranked first: the per-keyframe VPR-only estimate jumps
    across the map, while FoundLoc (DBSCAN) and NF (top-1 into the alignment's RANSAC) both stay within
    half a stride: the window alignment's outlier rejection carries NF here."""
    t, truth, p = _scenario(1)

    def cands(rng, j, tr):
        c = _candidates(rng, tr)
        if rng.random() < 0.4:  # an aliased keyframe: a false positive ranked first
            c = np.vstack([CENTRE + rng.uniform(-2000, 2000, (1, 2)), c])
        return c

    errs = {}
    for b in (Baseline.FULL, Baseline.NF, Baseline.VPR_ONLY):
        e, st = _run(Fusion(FusionConf(), STRIDE, CENTRE, 2000.0, baseline=b), t, truth, p, cands)
        aligned = np.array([s is not FixStatus.DEAD_RECKONING for s in st])
        errs[b] = float(np.mean(e[aligned])) if aligned.any() else math.inf
    assert errs[Baseline.FULL] < STRIDE / 2 and errs[Baseline.NF] < STRIDE / 2
    assert errs[Baseline.VPR_ONLY] > 5 * max(errs[Baseline.FULL], errs[Baseline.NF])


def test_wrong_alignment_is_detected_and_recovered() -> None:
    t, truth, p = _scenario(2, n_frames=2400)
    offset = np.array([900.0, -700.0])

    def cands(rng, j, tr):
        if t[j] < 40.0:  # the first 40 s look consistently like another place
            return _candidates(rng, tr + offset, n_false=2)
        return _candidates(rng, tr)

    f = Fusion(FusionConf(), STRIDE, CENTRE, 2000.0)
    err, status = _run(f, t, truth, p, cands)
    first = status.index(FixStatus.ALIGNED)
    assert err[first] > 500  # it did anchor on the wrong place first
    assert f.counts.reanchors >= 1 and f.counts.lost_events >= 1
    tail = err[int(0.6 * len(err)):]
    assert np.mean(tail) < STRIDE / 2
    assert status[-1] is FixStatus.ALIGNED


def test_vio_ip_baseline_is_dead_reckoning_from_known_pose() -> None:
    t, truth, p = _scenario(3)
    d0 = truth[10] - truth[0]
    yaw = math.atan2(d0[1], d0[0]) - math.atan2(p[10, 1] - p[0, 1], p[10, 0] - p[0, 0])
    f = Fusion(FusionConf(), STRIDE, CENTRE, 2000.0, baseline=Baseline.VIO_IP, initial_pose=(truth[0], yaw))
    err, status = _run(f, t, truth, p, lambda rng, j, tr: _candidates(rng, tr))
    assert all(s is FixStatus.ALIGNED for s in status)
    assert err[0] < 1e-6 and np.max(err) < 30.0
