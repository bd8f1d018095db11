"""Integrity of the fix: which alignment of the odometry to the map the evidence supports, when a fix is
earned, when an earned fix is in doubt, and how far the position may be off (pure math, no I/O).

FoundLoc (He et al. 2023, Sec. III-C) anchors the EKF on the first trusted sliding-window alignment. A
false-positive cluster that the window happens to fit (a street of look-alike parking lots, a field edge
repeated along a road) then becomes a confident wrong fix. Here the window's alignments are only
*hypotheses* (:class:`Hypothesis`), kept several at a time, and each keyframe's VPR observation
``(q, C)`` (the map position of the keyframe, a registration fix or a filtered tile) is evidence scored
against every one of them.

Evidence and likelihood. Under hypothesis ``h = (psi, t)`` keyframe ``i`` at odom position ``p_i`` is
expected at ``h(p_i) = R(psi) p_i + t`` with covariance ``S_i = C_i + J_i Sigma_h J_i^T + (f d_i)^2 I``
(``Sigma_h`` the hypothesis' own covariance, ``f`` the odometry drift fraction, ``d_i`` the odometry
distance to the hypothesis' centre of support). A keyframe is either a true observation or a false
positive anywhere on the map (area ``A``), so its likelihood ratio against "a false positive" is

    lambda_i(h) = (1 - eps) N(q_i; h(p_i), S_i) A + eps,        clipped to [eps, lambda_max]

and ``log L(h) = sum_i log lambda_i(h)``. The clip matters: a false registration is as precise as a true
one, so no single keyframe may count for more than ``lambda_max``; agreement has to come from many.

A fix is earned (:meth:`IntegrityMonitor.confirmed`) by the best hypothesis when

- at least ``min_support`` keyframes agree with it within the ``gate_prob`` Mahalanobis gate,
- they span ``min_extent_strides`` tile strides of track, or half of that with a heading change of
  ``min_turn_deg`` (a yaw is only seen over distance, a wrong one is exposed by a turn),
- at least ``min_recent_ratio`` of the keyframes since its first supporter agree, and the newest
  ``recent_agree`` all do (a false cluster is local in time: a hypothesis that stopped collecting support
  is not one to fly on),
- ``log L(best) - log L(runner-up) >= log(min_lr)``, the runner-up being the best *distinct* hypothesis
  (another place or a yaw ``distinct_yaw_deg`` apart) or, when there is none, a hypothesis with no support;
- the runner-up does not *contest* it: when the runner-up alone explains ``min_support`` keyframes that the
  best does not (a repeated structure, a displaced look-alike track: a systematic confusion, whose
  keyframes are not independent evidence), the best must explain ``min_support`` more of its own, whatever
  the likelihood ratio says;
- and, where a compass exists, the hypothesis' yaw agrees with the compass within ``compass_sigmas`` times
  the compass noise measured in flight (:class:`CompassTrack`). A disagreeing yaw is *suspect*: the fix then
  needs ``suspect_factor`` times the support, extent and margin (a biased compass must not stop a fix, and a
  wrong yaw must not pass quietly); it is counted. An accepted strip match whose yaw agrees with the
  hypothesis' overrules the compass (``compass_overruled``): two independent yaws, one of them from the ground
  flown with neither compass nor tiles in it, against one sensor; the fix is then earned as without a compass.

After the fix (:meth:`IntegrityMonitor.on_innovation`) every keyframe's normalised innovation squared against
the EKF is tested: a gross one (beyond the ``gross_prob`` chi-square(2) quantile) confirmed by a second within
``gross_confirm`` keyframes, or a sustained one (the sum over the last ``monitor_window`` keyframes beyond the
``monitor_prob`` chi-square(2 W) quantile) says the fix is in doubt: the fusion declares ``lost``, keeps only
the evidence since the inconsistency began and earns a fix again. A distinct hypothesis whose margin over the
anchored one reaches ``min_lr`` takes over (:meth:`IntegrityMonitor.challenger`).

Protection level (:func:`protection_level`): the radius the horizontal error exceeds with probability at most
``integrity_risk`` under the fused covariance: for a 2-D Gaussian, ``P(|e| > k sqrt(lambda_max)) <= exp(-k^2/2)``,
so ``HPL = sqrt(-2 ln risk) sqrt(lambda_max(P))``.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from runtime.localize.alignment import (
    AlignConf,
    Alignment,
    align_window,
    fit_covariance,
    procrustes_yaw,
    track_extent,
)

F64 = NDArray[np.float64]
RIVAL_MIN = 3  # keyframes a rival hypothesis is fitted from


@dataclass(frozen=True)
class IntegrityConf:
    """Settings of the hypothesis test and the monitor (module docstring).

    The gates and the monitor's thresholds are chi-square quantiles of the measured covariances, not distances.
    The evidence counts were set from the tile geometry and checked, not fitted, on the independent Autzen
    flight at dusk (with, without and with a +30 deg compass), the generated hard set (canopy, town, fields
    across years, dusk) and replays with injected false-positive clusters (``bench/integrity.py``)."""

    enabled: bool = True  # False: the window's first trusted alignment anchors (the paper's behaviour)
    max_hypotheses: int = 4  # kept at a time (the anchored one always among them)
    # keyframes kept as evidence: the rivals are scored on all of it (a look-alike must outweigh everything the
    # true alignment explained, not only the last window), with the drift over the distance in each gate
    evidence: int = 64
    outlier_prob: float = 0.3  # prior share of keyframes whose VPR observation is a false positive
    lambda_max: float = 20.0  # the most one keyframe can count for (likelihood ratio)
    gate_prob: float = 0.997  # a keyframe agrees with a hypothesis inside this Mahalanobis gate
    min_support: int = 6  # agreeing keyframes: one more than the window alignment's own minimum
    # three distinct tile positions: hovering over one look-alike is one piece of evidence, not several
    min_extent_strides: float = 2.0
    min_turn_deg: float = 30.0  # a turn this large halves the extent needed (it exposes a wrong yaw)
    min_recent_ratio: float = 0.5  # of the keyframes since the hypothesis' first supporter
    recent_agree: int = 2  # the newest keyframes must all agree: a false cluster is local in time
    min_lr: float = 1000.0  # likelihood ratio over the best distinct rival
    distinct_yaw_deg: float = 10.0  # hypotheses closer than this in yaw and ...
    distinct_strides: float = 0.5  # ... than this on the evidence are the same
    compass_sigmas: float = 3.0
    compass_floor_deg: float = 3.0  # a magnetometer's error beyond its scatter (soft iron, local field)
    suspect_factor: float = 2.0  # support, extent and margin multiplier for a yaw the compass contradicts
    gross_prob: float = 1.0 - 1e-6  # chi-square(2) quantile of a gross innovation
    gross_confirm: int = 3  # keyframes within which a second, agreeing gross innovation confirms the first
    monitor_window: int = 5  # keyframes of the sustained test
    monitor_prob: float = 0.999  # its chi-square(2 W) quantile
    integrity_risk: float = 1e-7  # per row, for the protection level


def check_conf(conf: IntegrityConf, name: str = "integrity") -> None:
    """Values no run can use, named by setting (``name.field``)."""
    from runtime.errors import ConfigError

    probs = ("outlier_prob", "gate_prob", "gross_prob", "monitor_prob", "integrity_risk", "min_recent_ratio")
    for f in probs:
        v = getattr(conf, f)
        if not isinstance(v, (int, float)) or not 0.0 < float(v) < 1.0:
            raise ConfigError(f"{name}.{f}", f"must be a probability strictly between 0 and 1, got {v!r}")
    counts = ("max_hypotheses", "evidence", "min_support", "gross_confirm", "monitor_window")
    for f in counts:
        v = getattr(conf, f)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ConfigError(f"{name}.{f}", f"must be a whole number of at least 1, got {v!r}")
    for f in ("lambda_max", "min_lr", "suspect_factor"):
        v = getattr(conf, f)
        if not isinstance(v, (int, float)) or not float(v) >= 1.0:
            raise ConfigError(f"{name}.{f}", f"must be a number of at least 1, got {v!r}")


class Verdict(enum.Enum):
    """What one keyframe's innovation says about the fix."""

    CONSISTENT = "consistent"
    SUSPECT = "suspect"  # inconsistent, not (yet) confirmed
    GROSS = "gross"  # a gross inconsistency confirmed: the fix is in doubt
    SUSTAINED = "sustained"  # the recent innovations together are inconsistent: the fix is in doubt

    @property
    def in_doubt(self) -> bool:
        return self in (Verdict.GROSS, Verdict.SUSTAINED)


@dataclass(frozen=True)
class Evidence:
    """One keyframe's VPR observation: odom position, map position and its covariance."""

    t_ns: int
    p_odom: F64  # (2,)
    q_map: F64  # (2,)
    cov: F64  # (2, 2)


@dataclass
class Hypothesis:
    """An alignment of the odometry to the map under test."""

    ident: int
    alignment: Alignment
    log_l: float = 0.0
    support: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))
    recent_ratio: float = 0.0
    compass_suspect: bool = False


@dataclass
class IntegrityCounts:
    hypotheses: int = 0  # distinct hypotheses opened
    confirmations: int = 0
    suspect_confirmations: int = 0  # fixes earned against the compass (with the stricter evidence)
    compass_rejections: int = 0  # confirmations held back because the yaw disagreed with the compass
    compass_overruled: int = 0  # compass objections set aside: an accepted strip match's yaw agreed instead
    contested: int = 0  # keyframes at which a rival's own support held the best hypothesis back
    gross: int = 0
    sustained: int = 0
    takeovers: int = 0


class CompassTrack:
    """The compass' view of the odom frame's map yaw, ``yaw_map_odom = yaw_map_body(compass) - yaw_odom_body``,
    and its noise measured in flight (robust scatter of the recent samples)."""

    def __init__(self, maxlen: int = 64) -> None:
        self._s: deque[float] = deque(maxlen=maxlen)

    def add(self, yaw_map_odom: float) -> None:
        if math.isfinite(yaw_map_odom):
            self._s.append(float(yaw_map_odom))

    def clear(self) -> None:
        self._s.clear()

    @property
    def n(self) -> int:
        return len(self._s)

    def estimate(self) -> tuple[float, float] | None:
        """Circular mean and standard deviation (rad; 1.4826 MAD) of the samples; None with fewer than 3."""
        if len(self._s) < 3:
            return None
        a = np.asarray(self._s)
        mean = math.atan2(float(np.mean(np.sin(a))), float(np.mean(np.cos(a))))
        dev = np.abs(np.angle(np.exp(1j * (a - mean))))
        return mean, 1.4826 * float(np.median(dev))


def _rot(yaw: float) -> F64:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def wrap(a: float) -> float:
    return math.remainder(a, 2 * math.pi)


def protection_level(cov: F64, integrity_risk: float) -> float:
    """Horizontal protection level (m) of a 2x2 position covariance (module docstring)."""
    c = np.asarray(cov, float)[:2, :2]
    if not np.isfinite(c).all():
        return math.inf
    lam = float(np.max(np.linalg.eigvalsh(0.5 * (c + c.T))))
    return math.sqrt(-2.0 * math.log(integrity_risk)) * math.sqrt(max(lam, 0.0))


class IntegrityMonitor:
    """Hypotheses, their evidence, the fix's confirmation and the innovation monitor (module docstring).

    ``stride_m``: the pack's tile stride (distances scale with it); ``area_m2``: the map's area (where a false
    positive may land)."""

    def __init__(self, conf: IntegrityConf, stride_m: float, area_m2: float, align: AlignConf) -> None:
        self.conf = conf
        self.stride = float(stride_m)
        self.area = max(float(area_m2), self.stride**2)
        self.align = align
        self.evidence: deque[Evidence] = deque(maxlen=max(int(conf.evidence), 2))
        self.hypotheses: list[Hypothesis] = []
        self.anchored: int | None = None  # ident of the hypothesis the fix rests on
        self.compass = CompassTrack()
        # (map yaw of the odom frame, tolerance) of the latest accepted strip match (see _compass_suspect)
        self._strip_yaw: tuple[float, float] | None = None
        self.counts = IntegrityCounts()
        self.drift_frac = 0.02
        self._next_id = 0
        self._nis: deque[float] = deque(maxlen=max(int(conf.monitor_window), 1))
        self._gross_age: int | None = None  # keyframes since the last gross innovation
        self._gross_nu: tuple[F64, F64] | None = None  # that innovation and its covariance
        self._doubt_ns: int | None = None  # the fix is in doubt since this keyframe (support counts from it)
        from scipy.stats import chi2  # lazily: scipy.stats is most of a short command's start-up

        self._gate = float(chi2.ppf(conf.gate_prob, df=2))
        self._gross = float(chi2.ppf(conf.gross_prob, df=2))
        w = max(int(conf.monitor_window), 1)
        self._sustained = float(chi2.ppf(conf.monitor_prob, df=2 * w))

    # --- evidence -----------------------------------------------------------------------------------
    def on_keyframe(self, t_ns: int, p_odom: F64, q_map: F64, cov: F64) -> None:
        """A keyframe's VPR observation: new evidence for and against every hypothesis."""
        self.evidence.append(Evidence(int(t_ns), np.asarray(p_odom, float)[:2].copy(),
                                      np.asarray(q_map, float)[:2].copy(), np.asarray(cov, float)[:2, :2].copy()))
        self._seed_rival()
        self._score_all()

    def propose(self, al: Alignment | None) -> None:
        """A window alignment (any, trusted or not) as a hypothesis; merged into an equal one if there is."""
        if al is None or int(np.sum(al.inliers)) < 2:
            return
        for h in self.hypotheses:
            if self._same(h.alignment, al):
                return
        self.counts.hypotheses += 1
        self.hypotheses.append(Hypothesis(self._next_id, al))
        self._next_id += 1
        self._score_all()

    def shift(self, jump: F64) -> None:
        """The odometry jumped by ``jump`` (odom frame): the evidence and hypotheses move with it."""
        J = np.asarray(jump, float)[:2]
        self.evidence = deque((Evidence(e.t_ns, e.p_odom + J, e.q_map, e.cov) for e in self.evidence),
                              maxlen=self.evidence.maxlen)
        for h in self.hypotheses:
            h.alignment = replace(h.alignment, t=h.alignment.t - h.alignment.rotate(J))

    def doubt_since(self, t_ns: int) -> None:
        """The fix is in doubt from the keyframe at ``t_ns`` on: the next fix must be earned on support from
        then on, while the older evidence still scores the rivals (so a look-alike seen right after a false
        alarm cannot outscore the alignment that explained everything before it)."""
        self._doubt_ns = int(t_ns)

    def on_odometry_reset(self) -> None:
        """A new odom frame: the evidence and hypotheses no longer apply."""
        self.evidence.clear()
        self.hypotheses.clear()
        self.compass.clear()
        self._strip_yaw = None
        self._doubt_ns = None
        self._reset_monitor()

    def on_compass(self, yaw_map_odom: float) -> None:
        self.compass.add(yaw_map_odom)

    def on_strip_yaw(self, yaw_map_odom: float, tolerance_rad: float) -> None:
        """An accepted strip match's yaw of the odom frame: the ground flown, matched over every yaw, with no
        compass and no tile in it."""
        self._strip_yaw = (float(yaw_map_odom), float(tolerance_rad))

    # --- the fix ------------------------------------------------------------------------------------
    def ranked(self) -> list[Hypothesis]:
        return sorted(self.hypotheses, key=lambda h: -h.log_l)

    def rival(self, h: Hypothesis) -> Hypothesis | None:
        """The best hypothesis distinct from ``h`` (None when there is none)."""
        rivals = [o for o in self.hypotheses if o is not h and not self._same(o.alignment, h.alignment)]
        return max(rivals, key=lambda o: o.log_l, default=None)

    def margin(self, h: Hypothesis) -> float:
        """``log L(h)`` minus that of the best hypothesis distinct from it (0 when there is none)."""
        r = self.rival(h)
        return h.log_l - max(r.log_l if r is not None else 0.0, 0.0)

    def contested(self, h: Hypothesis, factor: float = 1.0) -> bool:
        """A distinct rival explains ``min_support`` keyframes that ``h`` does not, and ``h`` does not explain
        ``min_support`` more of its own: a systematic confusion (a repeated structure, a displaced look-alike
        track) rather than scattered false positives. Its keyframes are then not independent evidence, so
        the likelihood ratio, which counts each as such, cannot settle between the two. All the evidence
        counts, after a doubt too: a stream that explains the present is no more likely the truth than one
        that explained the past (a false stream can come first or last), so it must outnumber it."""
        r = self.rival(h)
        if r is None or len(r.support) != len(h.support):
            return False
        need = math.ceil(self.conf.min_support * factor)
        theirs = int(np.sum(r.support & ~h.support))
        ours = int(np.sum(h.support & ~r.support))
        return theirs >= need and ours - theirs < need

    def confirmed(self) -> Hypothesis | None:
        """The hypothesis that has earned a fix, or None (module docstring)."""
        ranked = self.ranked()
        if not ranked:
            return None
        h = ranked[0]
        suspect = self._compass_suspect(h)
        if h.compass_suspect != suspect:
            h.compass_suspect = suspect
        factor = self.conf.suspect_factor if suspect else 1.0
        if not self._earned(h, factor):
            if suspect and self._earned(h, 1.0):
                self.counts.compass_rejections += 1
            self.counts.contested += int(self.contested(h, factor))
            return None
        self.counts.confirmations += 1
        self.counts.suspect_confirmations += int(suspect)
        self.counts.compass_overruled += int(not suspect and self.compass.estimate() is not None
                                             and self._strip_agrees(h) and self._compass_disagrees(h))
        self._doubt_ns = None
        self.anchored = h.ident
        self._reset_monitor()
        self.anchored = h.ident
        return h

    def challenger(self) -> Hypothesis | None:
        """A distinct hypothesis that now beats the anchored one by the confirmation margin and has earned a
        fix by itself: it should take over."""
        cur = self._by_id(self.anchored)
        best = self.ranked()[0] if self.hypotheses else None
        if cur is None or best is None or best is cur or self._same(best.alignment, cur.alignment):
            return None
        if best.log_l - cur.log_l < math.log(self.conf.min_lr) or not self._earned(best, 1.0):
            return None
        self.counts.takeovers += 1
        return best

    def _earned(self, h: Hypothesis, factor: float) -> bool:
        c = self.conf
        since = self._since()
        support = h.support & since if len(since) == len(h.support) else h.support
        n = int(support.sum())
        p = np.array([e.p_odom for e in self.evidence])[support] if n else np.zeros((0, 2))
        extent, turn = track_extent(p), _turn_deg(p)
        spread = extent >= c.min_extent_strides * self.stride * factor or (
            extent >= 0.5 * c.min_extent_strides * self.stride * factor and turn >= c.min_turn_deg)
        recent = h.support[-c.recent_agree:] if c.recent_agree > 0 else h.support[:0]
        return bool(n >= math.ceil(c.min_support * factor) and spread and h.recent_ratio >= c.min_recent_ratio
                    and len(recent) == c.recent_agree and recent.all()
                    and self.margin(h) >= factor * math.log(c.min_lr) and not self.contested(h, factor))

    def _since(self) -> NDArray[np.bool_]:
        """Which keyframes of the evidence count towards a fix: those since the doubt (all without one)."""
        return np.array([e.t_ns >= (self._doubt_ns or 0) for e in self.evidence], bool)

    def _compass_disagrees(self, h: Hypothesis) -> bool:
        est = self.compass.estimate()
        if est is None:
            return False
        mean, sd = est
        sig = math.sqrt(sd**2 / max(self.compass.n, 1) + math.radians(self.conf.compass_floor_deg) ** 2
                        + h.alignment.yaw_std_rad**2 + sd**2)
        return abs(wrap(h.alignment.yaw - mean)) > self.conf.compass_sigmas * sig

    def _compass_suspect(self, h: Hypothesis) -> bool:
        if not self._compass_disagrees(h):
            return False
        # Two independent yaws against the compass: an accepted strip match (which never sees the compass or
        # a tile) agreeing with the tile evidence's yaw says the compass is the one that is off. The hypothesis
        # still has to earn its fix as without a compass, which is never easier than that.
        return not self._strip_agrees(h)

    def _strip_agrees(self, h: Hypothesis) -> bool:
        return self._strip_yaw is not None and abs(wrap(h.alignment.yaw - self._strip_yaw[0])) <= self._strip_yaw[1]

    # --- after the fix ------------------------------------------------------------------------------
    def on_innovation(self, nu: F64, S: F64) -> Verdict:
        """One keyframe's innovation ``nu`` (observation minus fused state) with its covariance ``S``.

        A gross innovation is confirmed only by a second one that agrees with it (their difference inside the
        gate of their summed covariances): a wrong fix displaces every later observation the same way, while
        two false positives land in unrelated places. Gross ones stay out of the sustained sum, which looks for
        a moderate inconsistency that persists."""
        nu = np.asarray(nu, float)[:2]
        S = np.asarray(S, float)[:2, :2]
        nis = float(nu @ np.linalg.solve(S, nu))
        if not math.isfinite(nis):
            return Verdict.CONSISTENT
        if self._gross_age is not None:
            self._gross_age += 1
            if self._gross_age > self.conf.gross_confirm:
                self._gross_age, self._gross_nu = None, None
        if nis > self._gross:
            first = self._gross_nu
            if first is not None:
                d = nu - first[0]
                if float(d @ np.linalg.solve(S + first[1], d)) <= self._gate:
                    self.counts.gross += 1
                    self._reset_monitor()
                    return Verdict.GROSS
            self._gross_age, self._gross_nu = 0, (nu.copy(), S.copy())
            return Verdict.SUSPECT
        self._nis.append(nis)
        if len(self._nis) == self._nis.maxlen and sum(self._nis) > self._sustained:
            self.counts.sustained += 1
            self._reset_monitor()
            return Verdict.SUSTAINED
        return Verdict.SUSPECT if nis > self._gate else Verdict.CONSISTENT

    def _reset_monitor(self) -> None:
        self._nis.clear()
        self._gross_age, self._gross_nu = None, None
        self.anchored = None

    # --- internals ----------------------------------------------------------------------------------
    def _by_id(self, ident: int | None) -> Hypothesis | None:
        return next((h for h in self.hypotheses if h.ident == ident), None)

    def _same(self, a: Alignment, b: Alignment) -> bool:
        if abs(wrap(a.yaw - b.yaw)) > math.radians(self.conf.distinct_yaw_deg):
            return False
        ps = np.array([e.p_odom for e in self.evidence]) if self.evidence else np.zeros((1, 2))
        return bool(np.max(np.linalg.norm(a.apply(ps) - b.apply(ps), axis=1))
                    <= self.conf.distinct_strides * self.stride)

    def _seed_rival(self) -> None:
        """A fit of the evidence the best hypothesis does not explain (sequential RANSAC), from as few as
        ``RIVAL_MIN`` keyframes: a rival must exist before the best one's margin over it means anything."""
        if not self.hypotheses:
            return
        best = self.ranked()[0]
        rest = [e for e, s in zip(self.evidence, best.support, strict=False) if not s]
        if len(rest) >= RIVAL_MIN:
            self.propose(self._fit(rest, replace(self.align, min_keyframes=RIVAL_MIN, min_inliers=RIVAL_MIN)))

    def _fit(self, ev: list[Evidence], conf: AlignConf) -> Alignment | None:
        return align_window(np.array([e.p_odom for e in ev]), np.array([e.q_map for e in ev]),
                            np.array([e.cov for e in ev]), self.stride, conf)

    def _score_all(self) -> None:
        for h in self.hypotheses:
            self._refine(h)
            self._score(h)
        # merge hypotheses that refined onto each other; keep the strongest few
        kept: list[Hypothesis] = []
        for h in self.ranked():
            if h.ident == self.anchored or not any(self._same(h.alignment, k.alignment) for k in kept):
                kept.append(h)
        keep_ids = {h.ident for h in kept[: self.conf.max_hypotheses]} | {self.anchored}
        self.hypotheses = [h for h in kept if h.ident in keep_ids]

    def _residuals(self, al: Alignment) -> tuple[F64, F64]:
        """Mahalanobis distances squared and the Gaussian densities of the evidence under ``al``."""
        ev = list(self.evidence)
        p = np.array([e.p_odom for e in ev])
        q = np.array([e.q_map for e in ev])
        centre = p.mean(0)
        r = q - al.apply(p)
        d2 = np.empty(len(ev))
        dens = np.empty(len(ev))
        for i, e in enumerate(ev):
            drift = (self.drift_frac * float(np.linalg.norm(e.p_odom - centre))) ** 2
            S = e.cov + al.cov_at(e.p_odom) + drift * np.eye(2)
            S = 0.5 * (S + S.T) + 1e-6 * np.eye(2)
            d2[i] = float(r[i] @ np.linalg.solve(S, r[i]))
            dens[i] = math.exp(-0.5 * d2[i]) / (2 * math.pi * math.sqrt(max(float(np.linalg.det(S)), 1e-12)))
        return d2, dens

    def _refine(self, h: Hypothesis) -> None:
        """Refit the hypothesis on the evidence inside its gate (weighted Procrustes) with the covariance of
        that fit (it shrinks as support grows; the window fit's would keep a wide gate far from the origin)."""
        if len(self.evidence) < 3:
            return
        d2, _ = self._residuals(h.alignment)
        m = d2 <= self._gate
        if m.sum() < 3:
            return
        ev = [e for e, k in zip(self.evidence, m, strict=True) if k]
        p, q, C = (np.array([getattr(e, a) for e in ev]) for a in ("p_odom", "q_map", "cov"))
        w = np.array([1.0 / max(float(np.trace(c)), 1e-6) for c in C])
        yaw, t = procrustes_yaw(p, q, w)
        res = q - (p @ _rot(yaw).T + t)
        h.alignment = replace(h.alignment, yaw=float(yaw), t=t, cov=fit_covariance(p, C, yaw, res, np.ones(len(p))))

    def alone_suffices(self, nu: F64, S: F64) -> bool:
        """Whether one keyframe's innovation ``nu`` (covariance ``S``) against the fix is a true observation with
        the gate's probability under the evidence model (module docstring): odds ``(1 - eps) N(nu; 0, S) A / eps``
        of at least ``gate_prob / (1 - gate_prob)``. A wide ``S`` (the filter's std grown over a blind stretch or
        a VIO restart) spreads the density until a look-alike hundreds of metres off is about as likely as the
        truth: one keyframe then does not suffice, two that agree do."""
        c = self.conf
        S = np.asarray(S, float)
        det = float(np.linalg.det(S))
        if not det > 0.0:
            return True
        dens = math.exp(-0.5 * float(nu @ np.linalg.solve(S, nu))) / (2.0 * math.pi * math.sqrt(det))
        odds = (1.0 - c.outlier_prob) * dens * self.area / c.outlier_prob
        return odds >= c.gate_prob / (1.0 - c.gate_prob)

    def _score(self, h: Hypothesis) -> None:
        c = self.conf
        if not self.evidence:
            h.log_l, h.support = 0.0, np.zeros(0, bool)
            return
        d2, dens = self._residuals(h.alignment)
        lam = np.clip((1.0 - c.outlier_prob) * dens * self.area + c.outlier_prob, c.outlier_prob, c.lambda_max)
        h.log_l = float(np.sum(np.log(lam)))
        h.support = d2 <= self._gate
        first = int(np.argmax(h.support)) if h.support.any() else len(h.support)
        h.recent_ratio = float(h.support[first:].mean()) if first < len(h.support) else 0.0


def _turn_deg(p: F64, min_step_m: float = 10.0) -> float:
    """Spread of the track's direction between successive supporting keyframes (deg): 0 on a straight line."""
    if len(p) < 3:
        return 0.0
    d = np.diff(p, axis=0)
    d = d[np.linalg.norm(d, axis=1) >= min_step_m]
    if len(d) < 2:
        return 0.0
    a = np.arctan2(d[:, 1], d[:, 0])
    rel = np.angle(np.exp(1j * (a - a[0])))
    return float(np.degrees(np.max(rel) - np.min(rel)))
