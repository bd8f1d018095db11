"""Camera blackout: while the VIO runs on the IMU alone the reported covariance must grow honestly, the
truth stay inside it, the status stay sane, and fixes resume when images return.

The fusion (pure logic) on synthetic streams: VIO positions with an IMU-only drift during a 10 s blackout
(statuses ``degraded``), VPR junk meanwhile, registration fixes around it; the old behaviour (no VIO status:
on a slow drone the std stays nearly flat, the truth leaves 3 sigma) is the control that shows the checks can
fail. The real
pipeline on a rendered flight with 10 s of black frames is ``python bench/faults.py`` (camera-black-10s:
std growth, monotonic, worst error/std, next fix), a minute-scale run kept out of the suite."""

from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.frames import rot_z
from runtime.localize.fusion import Fusion, FusionConf
from runtime.localize.integrity import IntegrityConf
from runtime.types import FixStatus, VioStatus
from tests.test_localize_fusion import lawnmower_truth

STRIDE = 40.0
CENTRE = np.array([500_000.0, 4_000_000.0])
HZ = 10.0
BLACK = (40.0, 50.0)  # s


def _truth(n: int, speed: float = 8.0) -> tuple[np.ndarray, np.ndarray]:
    return lawnmower_truth(n, speed, HZ)


def _blackout_streams(seed: int, v_err: float, a_err: float,
                      speed: float = 8.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    """Truth, VIO odom positions and statuses: slow drift while tracking; during the blackout an IMU-only
    error ``v_err * tau + a_err * tau^2 / 2`` (kept afterwards: the VIO resumes from where it drifted)."""
    rng = np.random.default_rng(seed)
    t, truth = _truth(900, speed)
    tau = np.clip(t - BLACK[0], 0.0, BLACK[1] - BLACK[0])
    ang = rng.uniform(0, 2 * math.pi)
    blind = (v_err * tau + 0.5 * a_err * tau**2)[:, None] * np.array([math.cos(ang), math.sin(ang)])
    drift = np.cumsum(rng.normal(0, 0.02, (len(t), 2)), 0) + blind
    R = rot_z(-1.1)[:2, :2]
    p_odom = np.hstack([(truth - truth[0]) @ R.T + drift, np.full((len(t), 1), 90.0)])
    status = [VioStatus.DEGRADED if BLACK[0] <= x < BLACK[1] else VioStatus.TRACKING for x in t]
    return t, truth, p_odom, status


def _fly(fusion: Fusion, t: np.ndarray, truth: np.ndarray, p_odom: np.ndarray, status: list | None,
         seed: int = 7) -> tuple[np.ndarray, np.ndarray, list[FixStatus], list[int]]:
    """Frames at 10 Hz, a VPR result (tile candidates and a 1 m registration fix) per 2.5 s arriving 0.5 s
    late; keyframes captured in the blackout retrieve junk (a black image matches arbitrary tiles) and do
    not register. Returns error, std, status, accepted-update counts per frame."""
    rng = np.random.default_rng(seed)
    err, sd, st, acc = [], [], [], []
    for i in range(len(t)):
        s = fusion.on_vio(int(t[i] * 1e9), p_odom[i], status[i] if status is not None else None)
        j = i - 5
        if j >= 0 and j % 25 == 0:
            if BLACK[0] <= t[j] < BLACK[1]:
                cands = CENTRE + rng.uniform(-1500, 1500, (8, 2))
                reg = None
            else:
                cands = np.vstack([truth[j] + rng.normal(0, STRIDE / 3, (5, 2)),
                                   CENTRE + rng.uniform(-1500, 1500, (3, 2))])
                reg = (truth[j] + rng.normal(0, 1.0, 2), np.eye(2))  # a sub-tile registration fix, 1 m
            fusion.on_retrieval(int(t[j] * 1e9), p_odom[j], cands, registered=reg)
        err.append(float(np.linalg.norm(s.en_map - truth[i])))
        sd.append(float(math.sqrt(s.cov[0, 0] + s.cov[1, 1])))
        st.append(s.status)
        acc.append(fusion.counts.updates["instant"] + fusion.counts.updates["registration"])
    return np.array(err), np.array(sd), st, acc


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_blackout_std_grows_covers_truth_and_fixes_resume(seed: int) -> None:
    t, truth, p, status = _blackout_streams(seed, v_err=0.3, a_err=0.05)
    f = Fusion(FusionConf(), STRIDE, CENTRE, 2000.0)
    err, sd, st, acc = _fly(f, t, truth, p, status)
    ins = (t >= BLACK[0]) & (t < BLACK[1])
    i0, i1 = int(np.argmax(ins)), int(np.flatnonzero(ins)[-1])
    assert st[i0 - 1] is FixStatus.ALIGNED and sd[i0 - 1] < STRIDE / 2  # aligned before the blackout
    assert np.all(np.diff(sd[i0 - 1:i1 + 1]) >= -1e-9), "the std shrank while nothing could correct the drift"
    assert sd[i1] > 3 * sd[i0 - 1] and sd[i1] > 5.0  # it grew with the IMU-only time (model: 5.5 m at 10 s)
    assert np.all(err[ins] <= 3 * sd[ins]), (err[ins] / sd[ins]).max()  # the truth stays within 3 sigma
    assert all(s is FixStatus.ALIGNED for s in st[i0:i1 + 1])  # junk rejected in the blackout is not 'lost'
    assert f.counts.window_drops > 0  # keyframes from before the blackout no longer fit the same alignment
    # fixes resume: accepted VPR updates within 10 s after, the error and the std come back down
    after = (t >= BLACK[1]) & (t < BLACK[1] + 10.0)
    j = int(np.flatnonzero(after)[-1])
    assert acc[j] > acc[i1] and st[j] is FixStatus.ALIGNED
    assert sd[j] < 0.5 * sd[i1] and err[j] < STRIDE / 2 and err[j] <= 3 * sd[j]


def test_without_the_vio_status_the_blackout_is_trusted_control() -> None:
    """The control: fed no VIO status (the behaviour before), a blackout of a slow drone (2 m/s: the drift
    that grows with the distance flown stays small, the IMU-only error grows with time) leaves the std
    nearly flat and the truth outside 3 sigma -- what the test above guards against; told the status, the
    same streams stay within 3 sigma."""
    t, truth, p, status = _blackout_streams(0, v_err=0.3, a_err=0.05, speed=2.0)
    ins = (t >= BLACK[0]) & (t < BLACK[1])
    i1 = int(np.flatnonzero(ins)[-1])
    # the paper's anchoring (first trusted alignment), so that the slow drone is aligned before the blackout
    conf = FusionConf(integrity=IntegrityConf(enabled=False))
    err, sd, _st, _acc = _fly(Fusion(conf, STRIDE, CENTRE, 2000.0), t, truth, p, None)
    assert sd[i1] < 3.0 and np.any(err[ins] > 3 * sd[ins])
    err, sd, _st, _acc = _fly(Fusion(conf, STRIDE, CENTRE, 2000.0), t, truth, p, status)
    assert np.all(err[ins] <= 3 * sd[ins]) and sd[i1] > 5.0


def test_long_frame_interval_counts_as_time_without_vision() -> None:
    """No frame for 10 s, then a tracked one (its odometry integrated across the gap on the IMU): without any
    status the interval alone is blind time, so the std grows to cover the drift of the gap."""
    t, truth, p, _status = _blackout_streams(3, v_err=0.3, a_err=0.05)
    sds = {}
    for gap in (False, True):
        f = Fusion(FusionConf(), STRIDE, CENTRE, 2000.0)
        rng = np.random.default_rng(1)
        for i in range(len(t)):
            if gap and BLACK[0] <= t[i] < BLACK[1]:
                continue
            s = f.on_vio(int(t[i] * 1e9), p[i])
            if i >= 5 and (i - 5) % 25 == 0 and not (gap and BLACK[0] <= t[i - 5] < BLACK[1]):
                f.on_retrieval(int(t[i - 5] * 1e9), p[i - 5], truth[i - 5] + rng.normal(0, STRIDE / 3, (5, 2)),
                               registered=(truth[i - 5] + rng.normal(0, 1.0, 2), np.eye(2)))
            if t[i] >= BLACK[1]:
                break
        assert s.status is FixStatus.ALIGNED
        sds[gap] = math.sqrt(s.cov[0, 0] + s.cov[1, 1])
        if gap:
            assert f.counts.blind_frames == 1 and np.linalg.norm(s.en_map - truth[i]) <= 3 * sds[gap]
    assert sds[True] > 5.0 > 2.0 > sds[False]


def test_restarting_vio_placeholder_pose_is_held_not_applied() -> None:
    """A VIO re-initialising after a reset reports a placeholder pose (the origin) until it restarts at its
    last good pose: that jump is held, counted, and the distance flown meanwhile counts as error."""
    t, truth, p, _ = _blackout_streams(4, v_err=0.0, a_err=0.0)
    f = Fusion(FusionConf(), STRIDE, CENTRE, 2000.0)
    rng = np.random.default_rng(2)
    for i in range(400):
        f.on_vio(int(t[i] * 1e9), p[i], VioStatus.TRACKING)
        if i >= 5 and (i - 5) % 25 == 0:
            f.on_retrieval(int(t[i - 5] * 1e9), p[i - 5], truth[i - 5] + rng.normal(0, STRIDE / 3, (5, 2)))
    x0 = f.ekf.x.copy() if f.ekf is not None else None
    assert x0 is not None
    s = f.on_vio(int(t[400] * 1e9), p[399], VioStatus.RESET)
    sds = []
    for i in range(401, 420):  # 2 s re-initialising: the estimator's pose is the identity
        s = f.on_vio(int(t[i] * 1e9), np.zeros(3), VioStatus.INITIALISING)
        sds.append(math.sqrt(s.cov[0, 0] + s.cov[1, 1]))
        assert np.linalg.norm(s.en_map - x0) < 5.0  # held, not thrown to the odom origin
    # one discontinuity (to the placeholder), then the placeholder's own steps (none)
    assert f.counts.odometry_jumps == 1 and np.all(np.diff(sds) > 0)
    assert np.linalg.norm(truth[419] - s.en_map) <= 3 * sds[-1]  # ~16 m flown while held: inside 3 sigma

