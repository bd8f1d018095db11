"""Integrity of the fix: hypotheses earn a fix only on evidence a wrong one would not collect, the monitor
puts a fix in doubt on confirmed inconsistency (not on one false positive), the protection level bounds the
error, and the fusion never anchors on a consistent false-positive track."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from runtime.frames import rot_z
from runtime.localize.alignment import AlignConf, align_window
from runtime.localize.fusion import Fusion, FusionConf
from runtime.localize.integrity import IntegrityConf, IntegrityMonitor, Verdict, protection_level
from runtime.types import FixStatus

STRIDE = 40.0
CENTRE = np.array([500_000.0, 4_000_000.0])
REG_SD = 2.0  # a registration fix's standard deviation (m)


def _track(n: int, step: float = 20.0, turn_deg: float = 0.0) -> np.ndarray:
    """Odom positions of ``n`` keyframes ``step`` apart, turning ``turn_deg`` in total (an arc)."""
    head = np.radians(np.linspace(0.0, turn_deg, n))
    d = step * np.stack([np.cos(head), np.sin(head)], axis=1)
    return np.cumsum(d, axis=0) - d[0]


def _monitor(**conf: object) -> IntegrityMonitor:
    return IntegrityMonitor(IntegrityConf(**conf), STRIDE, math.pi * 2000.0**2, AlignConf())  # type: ignore[arg-type]


def _feed(mon: IntegrityMonitor, p: np.ndarray, q: np.ndarray, sd: float = REG_SD) -> None:
    for i, (pi, qi) in enumerate(zip(p, q, strict=True)):
        mon.on_keyframe(int(i * 2e9), pi, qi, sd**2 * np.eye(2))
        n = i + 1
        if n >= 5:
            P, Q = p[max(0, n - 24):n], q[max(0, n - 24):n]
            mon.propose(align_window(P, Q, np.tile(sd**2 * np.eye(2), (len(P), 1, 1)), STRIDE))


def _mapped(p: np.ndarray, yaw: float, t: np.ndarray) -> np.ndarray:
    return p @ rot_z(yaw)[:2, :2].T + t


def test_true_track_earns_a_fix_once_spread_over_distance() -> None:
    rng = np.random.default_rng(0)
    p = _track(12, step=20.0)
    q = _mapped(p, 0.7, CENTRE) + rng.normal(0, REG_SD, p.shape)
    mon = _monitor()
    _feed(mon, p[:4], q[:4])
    assert mon.confirmed() is None  # four keyframes: too few, however well they agree
    _feed(mon, p, q)
    h = mon.confirmed()
    assert h is not None
    assert abs(math.remainder(h.alignment.yaw - 0.7, 2 * math.pi)) < math.radians(2)
    assert np.linalg.norm(h.alignment.apply(p[-1]) - _mapped(p[-1:], 0.7, CENTRE)[0]) < 4 * REG_SD


def test_short_track_is_not_enough() -> None:
    """Eight agreeing keyframes within 35 m: the yaw is not seen yet, so no fix."""
    rng = np.random.default_rng(1)
    p = _track(8, step=5.0)
    q = _mapped(p, -0.4, CENTRE) + rng.normal(0, REG_SD, p.shape)
    mon = _monitor()
    _feed(mon, p, q)
    assert mon.confirmed() is None


def test_two_equally_supported_places_give_no_fix() -> None:
    """Half the keyframes on the true track, half on a consistent copy 300 m away with another yaw (a
    look-alike street): neither hypothesis has the margin, so no fix until the evidence decides."""
    rng = np.random.default_rng(2)
    p = _track(16, step=20.0, turn_deg=60.0)
    true_q = _mapped(p, 0.3, CENTRE) + rng.normal(0, REG_SD, p.shape)
    fake_q = _mapped(p, 0.3 + math.radians(40), CENTRE + np.array([300.0, -150.0])) + rng.normal(0, REG_SD, p.shape)
    q = np.where((np.arange(len(p)) % 2 == 0)[:, None], true_q, fake_q)
    mon = _monitor()
    _feed(mon, p, q)
    assert len(mon.hypotheses) >= 2
    assert mon.confirmed() is None
    # ... and the true place wins once later keyframes agree with it only
    p2 = np.vstack([p, p[-1] + _track(10, step=20.0)[1:] + (p[-1] - p[-2])])
    q2 = np.vstack([q, _mapped(p2[len(p):], 0.3, CENTRE) + rng.normal(0, REG_SD, (len(p2) - len(p), 2))])
    _feed(mon, p2, q2)
    h = mon.confirmed()
    assert h is not None and abs(math.remainder(h.alignment.yaw - 0.3, 2 * math.pi)) < math.radians(3)


def test_a_displaced_copy_with_more_keyframes_does_not_win_on_likelihood() -> None:
    """Eight keyframes on the true track, then ten on a copy of it displaced 300 m (a look-alike track,
    consistent with the odometry): the copy's likelihood margin passes ``min_lr``, but the true track
    contests it (it alone explains eight keyframes), so neither earns a fix."""
    rng = np.random.default_rng(5)
    p = _track(18, step=20.0, turn_deg=40.0)
    true_q = _mapped(p, 0.5, CENTRE) + rng.normal(0, REG_SD, p.shape)
    fake_q = _mapped(p, 0.5, CENTRE + np.array([300.0, 0.0])) + rng.normal(0, REG_SD, p.shape)
    q = np.where((np.arange(len(p)) < 8)[:, None], true_q, fake_q)
    mon = _monitor()
    _feed(mon, p, q)
    best = mon.ranked()[0]
    assert mon.margin(best) >= math.log(mon.conf.min_lr)  # the likelihood alone would fix on the copy
    assert mon.contested(best)
    assert mon.confirmed() is None


@pytest.mark.parametrize("compass_offset_deg,suspect", [(1.0, False), (35.0, True)])
def test_compass_disagreement_makes_a_hypothesis_suspect(compass_offset_deg: float, suspect: bool) -> None:
    rng = np.random.default_rng(3)
    p = _track(8, step=20.0)
    q = _mapped(p, 0.7, CENTRE) + rng.normal(0, REG_SD, p.shape)
    mon = _monitor()
    for _ in range(10):
        mon.on_compass(0.7 + math.radians(compass_offset_deg) + rng.normal(0, math.radians(2)))
    _feed(mon, p, q)
    h = mon.confirmed()
    assert (h is None) is suspect  # a suspect yaw needs twice the evidence
    if suspect:
        assert mon.counts.compass_rejections >= 1
        p2 = _track(30, step=20.0)
        _feed(mon, p2, _mapped(p2, 0.7, CENTRE) + rng.normal(0, REG_SD, p2.shape))
        h = mon.confirmed()
        assert h is not None and h.compass_suspect and mon.counts.suspect_confirmations == 1


@pytest.mark.parametrize("strip_offset_deg,overruled", [(2.0, True), (35.0, False), (15.0, False)])
def test_a_strip_yaw_overrules_a_biased_compass(strip_offset_deg: float, overruled: bool) -> None:
    """A compass 35 deg off, and an accepted strip match's yaw: agreeing with the tile evidence (within the
    strip agreement), it overrules the compass and the fix is earned as without one; agreeing with the compass
    instead, or with neither, it leaves the hypothesis suspect (twice the evidence)."""
    rng = np.random.default_rng(3)
    p = _track(8, step=20.0)
    q = _mapped(p, 0.7, CENTRE) + rng.normal(0, REG_SD, p.shape)
    mon = _monitor()
    for _ in range(10):
        mon.on_compass(0.7 + math.radians(35.0) + rng.normal(0, math.radians(2)))
    mon.on_strip_yaw(0.7 + math.radians(strip_offset_deg), math.radians(6.0))
    _feed(mon, p, q)
    h = mon.confirmed()
    assert (h is not None) is overruled
    if overruled:
        assert h is not None and not h.compass_suspect and mon.counts.compass_overruled == 1
    else:
        assert mon.counts.compass_rejections >= 1 and mon.counts.compass_overruled == 0


def _innovations(mon: IntegrityMonitor, nus: np.ndarray, S: np.ndarray) -> list[Verdict]:
    return [mon.on_innovation(nu, S) for nu in nus]


def test_consistent_innovations_rarely_put_the_fix_in_doubt() -> None:
    rng = np.random.default_rng(4)
    S = np.diag([4.0, 9.0])
    v = _innovations(_monitor(), rng.multivariate_normal([0, 0], S, 4000), S)
    doubt = np.mean([x.in_doubt for x in v])
    assert doubt < 0.005  # the chi-square tests' false-alarm rates are 1e-3 and below


def test_one_false_positive_is_no_doubt_but_a_confirmed_one_is() -> None:
    S = 4.0 * np.eye(2)
    mon = _monitor()
    v = _innovations(mon, np.array([[0.5, -0.3], [250.0, 40.0], [0.2, 0.4], [-300.0, 500.0], [0.1, 0.0]]), S)
    assert not any(x.in_doubt for x in v)  # two gross innovations pointing to unrelated places
    v = _innovations(mon, np.array([[120.0, -80.0], [1.0, 0.0], [121.0, -78.0]]), S)
    assert v[-1] is Verdict.GROSS  # the second agrees with the first: the estimate is off by ~(120, -80)


def test_sustained_moderate_bias_puts_the_fix_in_doubt() -> None:
    S = 4.0 * np.eye(2)
    gate = math.sqrt(chi2.ppf(0.997, 2) * 4.0)
    nu = np.array([0.8 * gate, 0.0])  # each one inside the gate
    v = _innovations(_monitor(), np.tile(nu, (8, 1)), S)
    assert Verdict.SUSTAINED in v and not any(x is Verdict.GROSS for x in v)


def test_protection_level_bounds_the_error_at_its_risk() -> None:
    rng = np.random.default_rng(5)
    cov = np.array([[9.0, 3.0], [3.0, 4.0]])
    hpl = protection_level(cov, 1e-3)
    e = rng.multivariate_normal([0, 0], cov, 200_000)
    assert np.mean(np.linalg.norm(e, axis=1) > hpl) <= 1e-3
    assert protection_level(cov, 1e-7) > hpl > 3.0 * math.sqrt(np.linalg.eigvalsh(cov)[-1])
    assert protection_level(np.full((2, 2), np.nan), 1e-7) == math.inf


# --- the fusion ------------------------------------------------------------------------------------------
def _flight(n_frames: int, hz: float = 10.0, speed: float = 10.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, truth map positions, odom positions): an S-curve, the odom frame yawed by 1.1 rad."""
    t = np.arange(n_frames) / hz
    s = speed * t
    truth = CENTRE + np.stack([s, 120.0 * np.sin(s / 250.0)], axis=1)
    p = (truth - truth[0]) @ rot_z(-1.1)[:2, :2].T
    return t, truth, np.hstack([p, np.full((n_frames, 1), 70.0)])


def _fly(f: Fusion, t: np.ndarray, truth: np.ndarray, p: np.ndarray, obs, every: int = 20,
         jump_at: int | None = None) -> tuple[np.ndarray, np.ndarray, list[FixStatus]]:
    rng = np.random.default_rng(7)
    err, sig, status = [], [], []
    offset = np.zeros(3)
    for i in range(len(t)):
        if jump_at is not None and i == jump_at:
            offset = np.array([35.0, -20.0, 0.0])  # the odometry restarts elsewhere (a discontinuity)
        pi = p[i] + offset
        if i % every == 0:
            f.on_retrieval(int(t[i] * 1e9), pi, *obs(rng, i))
        st = f.on_vio(int(t[i] * 1e9), pi)
        err.append(float(np.linalg.norm(st.en_map - truth[i])))
        sig.append(float(np.sqrt(np.trace(st.cov))))
        status.append(st.status)
    return np.array(err), np.array(sig), status


def _registered(truth: np.ndarray, rng: np.random.Generator, i: int) -> tuple[np.ndarray, None, tuple]:
    z = truth[i] + rng.normal(0, REG_SD, 2)
    cand = truth[i] + rng.normal(0, 10.0, (6, 2))
    return cand, None, (z, REG_SD**2 * np.eye(2))


def _fake_track(truth: np.ndarray) -> np.ndarray:
    """A displaced, rotated copy of the track: a look-alike district whose registrations agree with each other."""
    return (truth - truth[0]) @ rot_z(0.6)[:2, :2].T + truth[0] + np.array([260.0, 180.0])


def test_fusion_never_anchors_on_a_consistent_false_track() -> None:
    """The first four keyframes and then one in three agree with a look-alike district's copy of the track,
    the others with the truth: the fusion fixes on the truth and is never aligned and far off."""
    t, truth, p = _flight(900)
    fake = _fake_track(truth)

    def obs(rng: np.random.Generator, i: int) -> tuple:
        k = i // 20
        return _registered(fake if k < 4 or k % 3 == 1 else truth, rng, i)

    err, sig, status = _fly(Fusion(FusionConf(), STRIDE, CENTRE, 2000.0), t, truth, p, obs)
    aligned = np.array([s is FixStatus.ALIGNED for s in status])
    assert aligned.any()
    assert not (aligned & (err > np.maximum(3 * sig, 15.0))).any()


def test_a_wrong_fix_is_put_in_doubt_and_replaced() -> None:
    """The first twelve keyframes agree with the look-alike copy (nothing can tell it from the truth yet, so a
    wrong fix is earned on them), then every one with the truth: the monitor declares ``lost`` within two
    keyframes and the true alignment takes over."""
    t, truth, p = _flight(1200)
    fake = _fake_track(truth)
    f = Fusion(FusionConf(), STRIDE, CENTRE, 2000.0)
    err, sig, status = _fly(f, t, truth, p, lambda rng, i: _registered(fake if i // 20 < 12 else truth, rng, i))
    aligned = np.array([s is FixStatus.ALIGNED for s in status])
    wrong = aligned & (err > np.maximum(3 * sig, 15.0))
    truth_from = 12 * 20
    assert wrong[:truth_from].any()  # the premise: the look-alike was indistinguishable
    assert not wrong[truth_from + 2 * 20:].any()
    assert f.counts.lost_events >= 1
    assert aligned[-100:].all() and np.max(err[-100:]) < 15.0


def test_fusion_fixes_on_true_registrations_and_is_honest() -> None:
    t, truth, p = _flight(900)
    err, sig, status = _fly(Fusion(FusionConf(), STRIDE, CENTRE, 2000.0), t, truth, p,
                            lambda rng, i: _registered(truth, rng, i))
    aligned = np.array([s is FixStatus.ALIGNED for s in status])
    assert aligned.any() and t[int(np.argmax(aligned))] < 30.0
    assert np.mean(err[aligned] <= 3 * sig[aligned]) >= 0.99
    assert np.all(aligned[int(np.argmax(aligned)):])  # honest innovations never put the fix in doubt


def test_an_odometry_jump_does_not_freeze_the_estimate() -> None:
    """A discontinuity of the odometry (a restart from a placeholder pose) is skipped, not held forever:
    the estimate keeps following the drone after it."""
    t, truth, p = _flight(900)
    f = Fusion(FusionConf(), STRIDE, CENTRE, 2000.0)
    err, sig, status = _fly(f, t, truth, p, lambda rng, i: _registered(truth, rng, i), jump_at=400)
    assert f.counts.odometry_jumps == 1
    aligned = np.array([s is FixStatus.ALIGNED for s in status])
    late = aligned & (np.arange(len(t)) > 500)
    assert late.sum() > 300 and np.max(err[late]) < 15.0


def test_hovering_over_one_place_does_not_shrink_the_std() -> None:
    """After a fix, the drone hovers for two minutes while every keyframe's registration of the same ground
    carries the same 2.5 m error (the same texture and relief each time): the std must keep covering it."""
    t, truth, p = _flight(600)
    f = Fusion(FusionConf(), STRIDE, CENTRE, 2000.0)
    _fly(f, t, truth, p, lambda rng, i: _registered(truth, rng, i))
    assert f.status is FixStatus.ALIGNED
    bias = np.array([2.5, 0.0])
    rng = np.random.default_rng(8)
    ratio = []
    for k in range(1, 1201):  # 10 Hz, a keyframe every 4 s
        tk = int((t[-1] + k / 10.0) * 1e9)
        if k % 40 == 0:
            z = truth[-1] + bias + rng.normal(0, 0.2, 2)
            f.on_retrieval(tk, p[-1], truth[-1] + rng.normal(0, 10.0, (6, 2)), None, (z, 0.2**2 * np.eye(2)))
        st = f.on_vio(tk, p[-1])
        ratio.append(float(np.linalg.norm(st.en_map - truth[-1])) / math.sqrt(float(np.trace(st.cov))))
    assert max(ratio) <= 3.0


def test_bad_integrity_settings_are_refused_by_name() -> None:
    from runtime.errors import ConfigError
    from runtime.localize.conf import resolve_run_conf

    for setting, value in (("gate_prob", 1.5), ("min_support", "x"), ("min_lr", 0.5), ("evidence", 0)):
        with pytest.raises(ConfigError, match=f"pipeline.fusion.integrity.{setting}"):
            resolve_run_conf({"pipeline": {"fusion": {"integrity": {setting: value}}}})
    with pytest.raises(ConfigError, match="pipeline.compass_probe_after"):
        resolve_run_conf({"pipeline": {"compass_probe_after": 0}})


def test_a_compass_probe_turns_the_query_heading() -> None:
    """A probe offset turns the compass heading the keyframe is orthorectified with, and says so."""
    from runtime.localize.fusion import HeadingSource
    from runtime.localize.query import QueryJob, _headings

    job = QueryJob(0, 0, np.zeros((2, 2), np.uint8), np.eye(3), np.zeros(3), 70.0, None, 30.0)
    (plain,), src = _headings(job, 0.0, 4)
    assert src is HeadingSource.COMPASS
    (turned,), src = _headings(QueryJob(**{**job.__dict__, "compass_offset_deg": 20.0}), 0.0, 4)
    assert src is HeadingSource.COMPASS_PROBE
    assert math.degrees(math.remainder(plain - turned, 2 * math.pi)) == pytest.approx(20.0)


def test_a_vio_restart_widens_the_std_and_no_look_alike_takes_the_fix_then() -> None:
    """After a fix the VIO resets and its new window runs 60 % fast and 25 deg off for 10 s (its velocity and scale
    are guesses until it tracks), while a displaced copy of the track answers the queries. The std must cover
    the restart's error, and no single look-alike may move the wide fix: the fusion is never aligned and far off.
    (Before: the std grew with the odometry's shortfall only, 0.3 m/s, while the error grew 6 m/s.)"""
    from runtime.types import VioStatus

    t, truth, p = _flight(1300)
    fake = truth + np.array([300.0, 0.0])
    f = Fusion(FusionConf(), STRIDE, CENTRE, 2000.0)
    rng = np.random.default_rng(9)
    R = rot_z(math.radians(25.0))
    odo, err, sig, status = p[0].copy(), [], [], []
    for i in range(len(t)):
        step = p[i] - p[i - 1] if i else np.zeros(3)
        restarting = 600 <= i < 700
        if restarting:
            step = 1.6 * (R @ step)
        odo = odo + step
        vs = VioStatus.RESET if i == 600 else VioStatus.INITIALISING if restarting else VioStatus.TRACKING
        if i % 20 == 0:
            f.on_retrieval(int(t[i] * 1e9), odo, *_registered(fake if 600 <= i < 900 else truth, rng, i))
        st = f.on_vio(int(t[i] * 1e9), odo, vs)
        err.append(float(np.linalg.norm(st.en_map - truth[i])))
        sig.append(float(np.sqrt(np.trace(st.cov))))
        status.append(st.status)
    err_a, sig_a = np.array(err), np.array(sig)
    aligned = np.array([s is FixStatus.ALIGNED for s in status])
    assert aligned[:600].any() and aligned[590]  # the premise: fixed before the restart
    assert err_a[700] > 40.0  # ... and the restart put the odometry far off
    assert not (aligned & (err_a > np.maximum(3 * sig_a, 15.0))).any()
    assert f.counts.restart_keyframes >= 4  # the look-alikes of the restart itself were not fused


def test_one_keyframe_suffices_only_while_the_fix_is_narrow() -> None:
    """The odds of a true observation against a look-alike anywhere on the map (the evidence model): a narrow
    fix takes one agreeing keyframe; a fix whose std has grown to 200 m (on this 12.6 km2 map) does not, even
    dead on its estimate (its density is then a look-alike's); the bound is the gate's probability."""
    mon = _monitor()
    c = mon.conf
    assert mon.alone_suffices(np.array([3.0, -2.0]), 5.0**2 * np.eye(2))
    assert not mon.alone_suffices(np.zeros(2), 200.0**2 * np.eye(2))
    # where it flips: the density at which the odds equal gate_prob / (1 - gate_prob)
    need = c.gate_prob / (1 - c.gate_prob) * c.outlier_prob / ((1 - c.outlier_prob) * mon.area)
    sigma = math.sqrt(1.0 / (2 * math.pi * need))  # the std whose peak density is that
    assert mon.alone_suffices(np.zeros(2), (0.99 * sigma) ** 2 * np.eye(2))
    assert not mon.alone_suffices(np.zeros(2), (1.01 * sigma) ** 2 * np.eye(2))
