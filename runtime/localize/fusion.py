"""The fusion state machine: filtered VPR -> sliding-window alignment -> EKF -> status (no I/O, no threads).

It consumes VIO positions at camera rate (:meth:`Fusion.on_vio`) and VPR results by keyframe capture time
(:meth:`Fusion.on_retrieval`, possibly late), and emits one :class:`FusedState` per frame. The
kidnapped start and failure handling:

- ``dead_reckoning`` until the first *trusted* alignment (see :mod:`runtime.localize.alignment`); the
  output meanwhile is the latest VPR observation (or nothing known: the map centre) with an uncertainty
  that grows with the distance flown since, because the heading needed to carry it along is unknown;
- ``aligned`` once anchored: the EKF (:mod:`runtime.localize.ekf`) runs on the anchored odometry;
- ``lost`` when several consecutive VPR observations fail the EKF gate, or trusted alignments keep
  disagreeing with the EKF (a wrong alignment, e.g. from a consistent false-positive cluster): the next
  trusted alignment re-anchors the filter and the status returns to ``aligned``.

Time without visual tracking (``on_vio`` told the VIO is ``degraded``, ``reset`` or re-initialising, or an
interval between frames over ``blind.max_frame_gap_s``; rows written during a camera gap carry their own
IMU prediction uncertainty, :meth:`Fusion.on_camera_gap`): the odometry then runs on the IMU alone and its
error grows with time (:func:`runtime.localize.ekf.blind_std`, plus any motion the odometry misses while it
holds or restarts, or the VIO's own covariance growth when that is larger), so the reported covariance
grows with it. The anchored corrector and late VPR observations cannot reduce that part (it is common to
them and the state: ``common_var`` in :meth:`PositionEkf.update`); keyframes before the blind stretch weigh
less in the next alignment, and leave the window beyond ``blind.window_drift_m``. The status stays
``aligned`` (the alignment is not in doubt; the honest std says how far the position can be off, and
consumers gate on it, e.g. the MAVLink output's ``max_horizontal_std_m``); gate rejections of observations
captured without visual tracking (a black or blurred image) do not count towards ``lost``. Fixes resume as
soon as VPR observations of trackable frames pass the (then wider) gate.

The fusion also owns the heading the VPR queries are orthorectified with (:meth:`Fusion.query_heading`):
the alignment's once anchored, before that the last accepted registration's.

The paper's baselines (Table II) are selected with :class:`Baseline`.
"""

from __future__ import annotations

import bisect
import enum
import math
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from runtime.localize.alignment import AlignConf, Alignment, align_window
from runtime.localize.ekf import Corrector, EkfConf, PositionEkf, blind_std, shift_observation
from runtime.localize.filtering import FilterConf, FilteredObservation, filter_candidates
from runtime.localize.integrity import IntegrityConf, IntegrityMonitor, Verdict, protection_level
from runtime.localize.strip import StripEvidence, StripFixConf
from runtime.types import FixStatus, VioStatus

F64 = NDArray[np.float64]


class HeadingSource(enum.Enum):
    """Where the heading a keyframe was orthorectified with came from."""

    ALIGNMENT = "alignment"  # the trusted alignment of the odometry to the map
    REGISTRATION = "registration"  # the last accepted sub-tile registration, before the track is anchored
    COMPASS = "compass"
    # the compass turned by a probe offset: compass-guided queries have stopped registering (a biased compass)
    COMPASS_PROBE = "compass-probe"
    SEARCH = "search"  # none known: several headings tried, the best-scoring kept


class LostReason(enum.Enum):
    """Why a fix was put in doubt (``run.json`` counts them)."""

    REJECTIONS = "rejections"  # consecutive keyframes outside the EKF gate
    GROSS = "gross-innovation"  # a gross innovation confirmed by a second
    SUSTAINED = "sustained-innovation"  # the recent innovations together inconsistent
    DISAGREEMENT = "alignment-disagreement"  # consecutive trusted window alignments off the EKF
    TAKEOVER = "takeover"  # a distinct hypothesis explains the evidence far better
    ODOMETRY_RESET = "odometry-reset"  # the odometry restarted in a new frame
    WIDE = "too-wide"  # the fix's std grew until one keyframe cannot tell its place from a look-alike


class Baseline(enum.Enum):
    """Methods of the paper's Table II."""

    VIO_IP = "vio-ip"  # VIO with the known initial pose (position and heading)
    VPR_ONLY = "vpr-only"  # mean of the top-3 retrieved tile positions per keyframe
    NF = "nf"  # FoundLoc without DBSCAN filtering (top-1 candidate as the observation)
    FULL = "full"  # FoundLoc


@dataclass(frozen=True)
class BlindConf:
    """Position error growth while the odometry has no visual tracking (:func:`runtime.localize.ekf.blind_std`).

    Generic consumer-MEMS VIO values, not fitted to any flight, and the same model as the pipeline's
    camera-gap rows (``PipelineConf.gap_velocity_sigma_mps`` / ``gap_accel_sigma_mps2``): the VIO's velocity
    is good to about 0.3 m/s when tracking stops; what the IMU alone leaves unmodelled after the VIO's bias
    and tilt estimates is about 0.05 m/s^2 (a 0.3 deg tilt error puts that much gravity into the horizontal).
    A VIO that also reports its covariance (``cov_odom``) raises this when its own growth is larger."""

    vel_sigma_mps: float = 0.3
    acc_sigma_mps2: float = 0.05
    max_frame_gap_s: float = 0.5  # a longer interval between two frames is time without vision
    # An odometry step faster than this is a discontinuity (an estimator restarting from a placeholder pose),
    # not motion: the position is held and the distance the drone flies meanwhile counts as error.
    max_speed_mps: float = 60.0
    history: int = 8192  # accrued-drift entries kept for late observations (bounded memory on long flights)
    # A keyframe whose odometry drifted by more than this (std, accrued without vision) relative to the newest
    # leaves the alignment window: the fit is unweighted and robust only to outliers beyond the inlier
    # threshold, so a smaller step between the odometry before and after a blind stretch would bias it; the
    # window refills from the keyframes after (the alignment in use stays until then).
    window_drift_m: float = 3.0


@dataclass(frozen=True)
class DriftConf:
    """The odometry's drift fraction measured in flight (:meth:`Fusion._measure_drift`), instead of assumed.

    Between two registration fixes the map displacement they show and the odometry displacement mapped by the
    alignment differ by the odometry's error over that stretch (scale, the alignment's yaw error, drift) plus
    the two fixes' own errors; with ``e`` that difference, ``L`` the distance and ``C1, C2`` the fixes'
    covariances, ``(|e|^2 - tr C1 - tr C2) / L^2`` estimates ``f^2`` times a chi-square(2) variable, so the
    median over the last ``window`` pairs divided by its median (2 ln 2) estimates the drift fraction ``f``
    (robust to a wrong fix, which spoils two pairs). The EKF uses it where it exceeds ``EkfConf.drift_frac``
    (a young VIO's scale can be 20 % off; a 2 % assumption then made the filter trust a 5 m error)."""

    enabled: bool = True
    window: int = 5
    min_pair_m: float = 5.0  # shorter pairs measure the fixes' noise, not the drift
    max_frac: float = 0.3


@dataclass(frozen=True)
class FusionConf:
    filter: FilterConf = field(default_factory=FilterConf)
    align: AlignConf = field(default_factory=AlignConf)
    ekf: EkfConf = field(default_factory=EkfConf)
    lost_after_rejections: int = 4  # consecutive gated-out VPR observations
    realign_after_disagreements: int = 3  # consecutive trusted alignments off the EKF
    vpr_only_top: int = 3
    anchored_updates: bool = True  # long-term-memory corrector on/off (for ablations)
    # The map's own horizontal accuracy against the Earth, 1-sigma per axis (m): its georeferencing error is
    # common to every fix, so no number of fixes shrinks it. Added to the reported covariance (std, HPL,
    # GPS_INPUT), not to the filter. None: what the pack declares (`mapbuild build --map-accuracy-m`), else 0.
    map_accuracy_m: float | None = None
    # Successive alignments share up to N-1 of their N keyframes, so feeding each one to the EKF as an
    # independent observation counts every keyframe up to N times; scaling its covariance by N keeps the
    # information per update at about one keyframe's worth (measured: NEES much closer to 2).
    anchored_decorrelate: bool = True
    # Added in quadrature to a registration fix's own (inlier-fit) standard deviation: what the fit cannot
    # see (VIO drift and timing between capture and fusion, tilt, relief). Without it the filter became
    # overconfident (NEES ~200) and gated out correct fixes on the e2e flight.
    registration_floor_m: float = 1.5
    # Registrations of the same ground (keyframes closer than this in the odometry, e.g. while hovering) share
    # their error (the same texture, the same relief, the same tile): the k-th one's covariance is scaled by k,
    # so repeating a view does not shrink the std as independent fixes would.
    same_ground_m: float = 15.0
    blind: BlindConf = field(default_factory=BlindConf)
    drift: DriftConf = field(default_factory=DriftConf)
    # when a window alignment may anchor the filter and when a fix is in doubt (runtime.localize.integrity)
    integrity: IntegrityConf = field(default_factory=IntegrityConf)
    # when accepted strip matches (runtime.localize.strip) anchor the filter
    strip: StripFixConf = field(default_factory=StripFixConf)


@dataclass(frozen=True)
class FusedState:
    t_ns: int
    en_map: F64  # (2,)
    cov: F64  # (2, 2)
    status: FixStatus
    yaw_map_odom: float | None  # alignment yaw (rad) when anchored
    hpl_m: float | None = None  # horizontal protection level (runtime.localize.integrity); None: not computed


@dataclass
class _Kf:
    t_ns: int
    p_odom: F64
    q_map: F64
    cov: F64


@dataclass
class FusionCounts:
    frames: int = 0
    retrievals: int = 0
    filtered_out: int = 0
    alignments: int = 0
    trusted_alignments: int = 0
    reanchors: int = 0
    lost_events: int = 0
    blind_frames: int = 0  # frames (and gap rows) without visual tracking
    odometry_jumps: int = 0  # odometry steps over blind.max_speed_mps, held instead of applied
    window_drops: int = 0  # keyframes dropped from the alignment window after a blind stretch
    camera_gaps: int = 0  # episodes of rows written without a camera frame
    gap_rows: int = 0
    longest_camera_gap_ns: int = 0
    updates: dict[str, int] = field(default_factory=lambda: {c.value: 0 for c in Corrector})
    lost_reasons: dict[str, int] = field(default_factory=lambda: {r.value: 0 for r in LostReason})
    rejections: dict[str, int] = field(default_factory=lambda: {c.value: 0 for c in Corrector})
    strip_fixes: int = 0  # accepted strip matches fused
    strip_anchors: int = 0  # fixes earned by strip matches on different ground agreeing
    restart_keyframes: int = 0  # VPR observations not fused: captured while the VIO restarted (no position)


class Fusion:
    """See the module docstring. ``stride_m`` is the pack's tile stride; ``map_centre`` its centre."""

    def __init__(
        self,
        conf: FusionConf,
        stride_m: float,
        map_centre: F64,
        map_radius_m: float,
        baseline: Baseline = Baseline.FULL,
        initial_pose: tuple[F64, float] | None = None,
    ) -> None:
        """``initial_pose`` (VIO+IP only): the map position of the body at the first frame and the yaw of
        ``R_map_odom`` (rad)."""
        self.conf = conf
        self.stride = float(stride_m)
        self.baseline = Baseline(baseline)
        self.counts = FusionCounts()
        self.status = FixStatus.DEAD_RECKONING
        self.alignment: Alignment | None = None
        self.ekf: PositionEkf | None = None
        self.window: deque[_Kf] = deque(maxlen=conf.align.window)
        self.integrity = IntegrityMonitor(conf.integrity, self.stride, math.pi * float(map_radius_m) ** 2, conf.align)
        self._doubt: deque[tuple[int, bool]] = deque(maxlen=max(conf.integrity.monitor_window, 1))
        self.first_fix_ns: int | None = None
        self._p_last: F64 | None = None
        self._centre = np.asarray(map_centre, float)[:2]
        self._radius = float(map_radius_m)
        self._guess: tuple[F64, F64, F64, int] | None = None  # (en, cov, p_odom, capture time of the guess)
        self._rejections = 0
        self._streak_t0 = 0  # capture time of the first observation of the current rejection streak
        self._disagreements = 0
        self._initial_pose = initial_pose
        self._vpr_hold: tuple[F64, F64] | None = None
        # Time without visual tracking (see the module docstring).
        self._t_frame: int | None = None  # last on_vio frame
        self._t_visual: int | None = None  # last frame with visual tracking
        self._blind_var = 0.0  # variance accrued in the current blind period
        self._held_m = 0.0
        self._vio_var0: float | None = None
        self._v_odom = np.zeros(2)  # odom velocity from tracked frames (distance flown while the odometry holds)
        self._restarting = False  # the VIO reset and has not tracked since: its steps are not to be trusted
        self._cum = 0.0  # blind variance accrued over the flight; _cum_hist its history, _cum_base before it
        self._cum_hist: deque[tuple[int, float]] = deque(maxlen=max(int(conf.blind.history), 2))
        self._cum_base = 0.0
        self._blind_spans: deque[list[int]] = deque(maxlen=256)  # [start, end] capture-time spans, bounded
        self._restart_spans: deque[list[int]] = deque(maxlen=256)  # the same, from a VIO reset to tracking again
        # The measured drift fraction (DriftConf): the previous registration fix and the recent pair samples.
        self._last_fix: tuple[int, F64, F64, F64] | None = None
        self._drift_samples: deque[float] = deque(maxlen=max(int(conf.drift.window), 1))
        self.drift_frac = float(conf.ekf.drift_frac)
        # Map yaw of the odom frame from the last accepted registration (see query_heading).
        self.registration_yaw_map_odom: float | None = None
        # A camera gap's added uncertainty (see on_camera_gap): 2x2 on the rows, the gap's state, and the
        # correction counts when frames returned (None: not yet)
        self._gap_extra: F64 | None = None
        self.in_camera_gap = False
        self._gap_marker: tuple[int, int] | None = None
        self._jumps: deque[tuple[int, F64]] = deque(maxlen=64)  # odometry discontinuities (time, jump)
        self._reg_ground: deque[F64] = deque(maxlen=16)  # odom positions of the recent registration fixes
        self.strips = StripEvidence(conf.strip)  # the accepted strip matches of this odom frame
        self._map_var = float(conf.map_accuracy_m or 0.0) ** 2
        if baseline is Baseline.VIO_IP and initial_pose is None:
            raise ValueError("the vio-ip baseline needs the initial pose")

    # --- frame path ---------------------------------------------------------------------------------
    def on_vio(self, t_ns: int, p_odom: F64, vio_status: VioStatus | None = None,
               cov_odom: F64 | None = None) -> FusedState:
        """Propagate with the VIO position of a camera frame and return the fused state of that frame.

        ``vio_status`` (None: tracking) and ``cov_odom`` (the VIO's 6x6 ``[rotation, position]`` pose
        covariance or its 3x3/2x2 position block; optional) say when the odometry runs without vision:
        then the covariance grows with time (module docstring). After a camera gap the gap's uncertainty
        stays on the states until the fusion accepts a correction the gap's drift does not share (an
        instant or registration fix, or a re-anchoring: the anchored corrector maps the same odometry)."""
        self.in_camera_gap = False
        return self._with_hpl(self._with_gap(self._propagate(t_ns, p_odom, vio_status, cov_odom)))

    def on_camera_gap(self, t_ns: int, p_odom: F64, var_m2: float, since_frame_ns: int) -> FusedState:
        """The state at ``t_ns`` while no camera frame comes, from the odometry's IMU prediction ``p_odom``
        whose position error since the last frame (``since_frame_ns`` ago) has variance ``var_m2``
        (:func:`camera_gap_variance`), added to the fused covariance. The status is the fusion's
        (``aligned`` stays ``aligned``: the alignment is not in doubt, the std says how far the position may
        be off, and consumers such as the MAVLink output gate on it)."""
        if not self.in_camera_gap:
            self.counts.camera_gaps += 1
        self.in_camera_gap = True
        self.counts.gap_rows += 1
        self.counts.longest_camera_gap_ns = max(self.counts.longest_camera_gap_ns, int(since_frame_ns))
        self._gap_extra = float(var_m2) * np.eye(2)
        self._gap_marker = None
        return self._with_hpl(self._with_gap(self._propagate(t_ns, p_odom)))

    def _with_hpl(self, st: FusedState) -> FusedState:
        """The reported state: the filter's covariance plus the map's own error, and its protection level."""
        cov = st.cov + self._map_var * np.eye(2) if self._map_var else st.cov
        return replace(st, cov=cov, hpl_m=protection_level(cov, self.conf.integrity.integrity_risk))

    def _corrections(self) -> tuple[int, int]:
        c = self.counts
        return int(c.updates.get("instant", 0) + c.updates.get("registration", 0)), int(c.reanchors)

    def _with_gap(self, st: FusedState) -> FusedState:
        if self._gap_extra is None:
            return st
        if not self.in_camera_gap:
            mark = self._corrections()
            if self._gap_marker is None:
                self._gap_marker = mark
            elif mark != self._gap_marker:  # corrected since the gap: the fused covariance holds again
                self._gap_extra = None
                return st
        return replace(st, cov=st.cov + self._gap_extra)

    def _propagate(self, t_ns: int, p_odom: F64, vio_status: VioStatus | None = None,
                   cov_odom: F64 | None = None) -> FusedState:
        p = np.asarray(p_odom, float)[:3]
        self.counts.frames += 1
        vs = VioStatus.TRACKING if vio_status is None else VioStatus(vio_status)
        dt = max((t_ns - self._t_frame) * 1e-9, 0.0) if self._t_frame is not None else 0.0
        held = False  # an odometry jump: no motion this frame, and the missed motion counts as error
        if self._p_last is None:
            self._p_last = p
            if self.baseline is Baseline.VIO_IP and self.ekf is None:
                self._start_vio_ip(p)
        elif float(np.linalg.norm(p[:2] - self._p_last[:2])) > self.conf.blind.max_speed_mps * max(dt, 0.05) + 1.0:
            held = True
            self.counts.odometry_jumps += 1
            self._on_jump(t_ns, p - self._p_last)
        d = np.zeros(3) if held else p - self._p_last
        self._p_last = p
        visual = vs is VioStatus.TRACKING and not held and dt <= self.conf.blind.max_frame_gap_s
        if vs in (VioStatus.RESET, VioStatus.INITIALISING):
            # a restarted VIO drifts differently (its scale is young): its drift is measured afresh
            self._drift_samples.clear()
            self._last_fix = None
        restarting = (self._restarting or vs is VioStatus.RESET) and not visual
        if restarting and not self._restarting:
            self._restart_spans.append([t_ns, t_ns])
        elif restarting:
            self._restart_spans[-1][1] = t_ns
        self._restarting = restarting
        if visual and dt > 0.0:
            self._v_odom = 0.7 * self._v_odom + 0.3 * d[:2] / dt
        # A resetting or re-initialising VIO reports placeholder covariances (1e2, 1e6), not its uncertainty.
        vio_cov = cov_odom if vs in (VioStatus.TRACKING, VioStatus.DEGRADED) else None
        inc = self._accrue_blind(t_ns, dt, visual, d[:2], vio_cov)
        self._t_frame = t_ns
        if self.baseline is Baseline.VPR_ONLY:
            return self._vpr_only_state(t_ns)
        if self.ekf is not None and self.alignment is not None:
            # the EKF's drift model: a fraction of the distance flown since its last update, correlated
            # along the way (not white per frame), plus the alignment's yaw uncertainty across it
            self.ekf.propagate(d, self.alignment.yaw, self.alignment.cov[0, 0])
            self.ekf.inflate(inc)
            return FusedState(t_ns, self.ekf.x.copy(), self.ekf.P.copy(), self.status, self.alignment.yaw)
        if self.ekf is not None:
            # Anchored before an odometry reset: the heading is unknown until re-aligned, so the position
            # is held with an uncertainty growing with the distance flown.
            step = float(np.linalg.norm(d[:2]))
            self.ekf.P = self.ekf.P + (step**2 + 2.0 * step * float(np.sqrt(self.ekf.P[0, 0]))) * np.eye(2)
            self.ekf.inflate(inc)
            return FusedState(t_ns, self.ekf.x.copy(), self.ekf.P.copy(), self.status, None)
        return FusedState(t_ns, *self._dead_reckoning_guess(p), self.status, None)

    def _on_jump(self, t_ns: int, jump: F64) -> None:
        """The odometry jumped by ``jump`` (a discontinuity, not motion): what is held in odom coordinates
        from before it moves with it, so that later motion continues from the new pose and older keyframes
        still fit the same alignment (a jump to a placeholder and back cancels out)."""
        J = np.asarray(jump, float)[:3].copy()
        self._jumps.append((int(t_ns), J))
        for k in self.window:
            k.p_odom = k.p_odom + J
        self.integrity.shift(J[:2])
        self._reg_ground = deque((g + J[:2] for g in self._reg_ground), maxlen=self._reg_ground.maxlen)
        if self.alignment is not None:
            self.alignment = replace(self.alignment, t=self.alignment.t - self.alignment.rotate(J))
        if self._guess is not None:
            en, cov, p0, t0 = self._guess
            self._guess = (en, cov, p0 + J, t0)
        if self._last_fix is not None:
            t1, p1, z1, c1 = self._last_fix
            self._last_fix = (t1, p1 + J, z1, c1)

    def _jump_since(self, t_ns: int) -> F64:
        """The odometry jumps after ``t_ns``: added to an odom position captured then (a late query)."""
        return sum((J for t, J in self._jumps if t > t_ns), np.zeros(3))

    # --- time without visual tracking ---------------------------------------------------------------------
    def _accrue_blind(self, t_ns: int, dt: float, visual: bool, step: F64, cov_odom: F64 | None) -> float:
        """Variance to add for this frame (0 while tracked); bookkeeping of the blind drift history.

        ``step``: the odometry's horizontal step this frame. Motion the odometry misses while blind (it
        holds its pose through an IMU gap) is the shortfall against the last tracked speed, counted in full as
        error; an IMU-only step at that speed adds nothing there. After a reset, until the VIO tracks again,
        every step's difference from the last tracked velocity counts in full: the restarting window's velocity
        and scale are its guesses. Measured on the independent Autzen flight, whose VIO reset after a 5 g
        manoeuvre: its restarting steps ran at 0.5-31 m/s against the drone's 10 m/s, the error grew 4 m/s, and
        the shortfall alone grew the std by 2.5 m/s (error 44 m at 16.8 m std three seconds later)."""
        vio_var = _horizontal_var(cov_odom)
        if visual:
            self._t_visual, self._blind_var, self._held_m, self._vio_var0 = t_ns, 0.0, 0.0, vio_var
            return 0.0
        if self._t_visual is None:  # not tracked yet: the start's uncertainty covers it
            return 0.0
        b = self.conf.blind
        self.counts.blind_frames += 1
        if self._restarting:
            self._held_m += float(np.linalg.norm(np.asarray(step, float) - self._v_odom * dt))
        else:
            self._held_m += max(float(np.linalg.norm(self._v_odom)) * dt - float(np.linalg.norm(step)), 0.0)
        var = blind_std((t_ns - self._t_visual) * 1e-9, b.vel_sigma_mps, b.acc_sigma_mps2, self._held_m) ** 2
        if vio_var is not None and self._vio_var0 is not None:
            var = max(var, vio_var - self._vio_var0)
        inc = max(var - self._blind_var, 0.0)
        self._blind_var += inc
        span = self._blind_spans[-1] if self._blind_spans else None
        if span is not None and span[1] >= self._t_visual:
            span[1] = t_ns
        else:
            self._blind_spans.append([self._t_visual + 1, t_ns])
        if inc > 0.0:
            if len(self._cum_hist) == self._cum_hist.maxlen:
                self._cum_base = self._cum_hist[0][1]
            self._cum += inc
            self._cum_hist.append((t_ns, self._cum))
        return inc

    def _cum_at(self, t_ns: int) -> float:
        h = self._cum_hist
        if not h or t_ns >= h[-1][0]:
            return self._cum
        i = bisect.bisect_right(h, t_ns, key=lambda e: e[0])
        return h[i - 1][1] if i > 0 else self._cum_base

    def blind_var_since(self, t_ns: int) -> float:
        """Odometry drift variance (m^2, isotropic) accrued without visual tracking since ``t_ns``."""
        return self._cum - self._cum_at(t_ns)

    def _restarting_at(self, t_ns: int) -> bool:
        """Whether the VIO was restarting at ``t_ns`` (a keyframe captured after the last frame, the restart still
        on, counts: the frame's odometry comes after its keyframe's query in a replay)."""
        if self._restarting and self._restart_spans and t_ns >= self._restart_spans[-1][0]:
            return True
        return any(a <= t_ns <= b for a, b in self._restart_spans)

    def _blind_at(self, t_ns: int) -> bool:
        return any(a <= t_ns <= b for a, b in self._blind_spans)

    def _q_d(self, d: F64) -> F64:
        """Odometry increment covariance from the drift model (the drift fraction in use, of the distance
        flown): the VIO's own marginal covariance is not used (a fixed-lag smoother's marginals are not
        increments)."""
        step = float(np.linalg.norm(d[:2]))
        return (self.drift_frac * step) ** 2 * np.eye(2)

    def _measure_drift(self, t_ns: int, p_odom: F64, z: F64, C: F64) -> None:
        """One pair sample of the odometry drift fraction from this registration fix and the previous one
        (:class:`DriftConf`); sets the EKF's drift fraction from the robust estimate."""
        conf = self.conf.drift
        last, self._last_fix = self._last_fix, (t_ns, p_odom.copy(), z.copy(), C.copy())
        if not conf.enabled or last is None or self.alignment is None or t_ns <= last[0]:
            return
        if self.blind_var_since(last[0]) > 0.0:  # time without vision in between: the blind model covers it
            return
        dp = p_odom[:2] - last[1][:2]
        dist = float(np.linalg.norm(dp))
        if dist < conf.min_pair_m:
            return
        e = (z - last[2]) - self.alignment.rotate(dp)
        sample = (float(e @ e) - float(np.trace(C)) - float(np.trace(last[3]))) / dist**2
        if not math.isfinite(sample):
            return
        self._drift_samples.append(sample)
        f2 = max(float(np.median(np.asarray(self._drift_samples))), 0.0) / (2.0 * math.log(2.0))
        self.drift_frac = max(float(self.conf.ekf.drift_frac), min(math.sqrt(f2), conf.max_frac))
        if self.ekf is not None:
            self.ekf.set_drift_frac(self.drift_frac)

    def _dead_reckoning_guess(self, p: F64) -> tuple[F64, F64]:
        if self._guess is None:
            return self._centre.copy(), self._radius**2 * np.eye(2)
        en, cov, p0, t0 = self._guess
        flown = float(np.linalg.norm(p[:2] - p0[:2]))
        return en.copy(), cov + (flown**2 + self.blind_var_since(t0)) * np.eye(2)

    def _start_vio_ip(self, p: F64) -> None:
        assert self._initial_pose is not None
        en0, yaw = self._initial_pose
        R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        t = np.asarray(en0, float)[:2] - R @ p[:2]
        self.alignment = Alignment(yaw=yaw, t=t, cov=np.diag([1e-6, 1e-6, 1e-6]), trusted=True)
        self.ekf = PositionEkf(np.asarray(en0, float)[:2], 1e-2 * np.eye(2), self.conf.ekf)
        self.status = FixStatus.ALIGNED

    def restart_vio_ip(self, initial_pose: tuple[F64, float], p_odom: F64) -> None:
        """VIO+IP after a VIO restart: re-anchored on the known pose at that time (map position of the body and
        yaw of ``R_map_odom``), as the paper's baseline would be."""
        if self.baseline is not Baseline.VIO_IP:
            raise ValueError("restart_vio_ip is for the vio-ip baseline")
        self._initial_pose = initial_pose
        p = np.asarray(p_odom, float)[:3]
        self._start_vio_ip(p)
        self._p_last = p

    def _vpr_only_state(self, t_ns: int) -> FusedState:
        if self._vpr_hold is None:
            return FusedState(t_ns, self._centre.copy(), self._radius**2 * np.eye(2), FixStatus.DEAD_RECKONING, None)
        return FusedState(t_ns, self._vpr_hold[0].copy(), self._vpr_hold[1].copy(), FixStatus.ALIGNED, None)

    # --- VPR path -----------------------------------------------------------------------------------
    def observation(self, en_candidates: F64, scores: F64 | None) -> FilteredObservation | None:
        """The keyframe's VPR observation under the selected baseline."""
        en = np.asarray(en_candidates, float).reshape(-1, 2)
        if len(en) == 0:
            return None
        quant = self.stride**2 / 12.0 * np.eye(2)
        if self.baseline is Baseline.NF:
            return FilteredObservation(en[0].copy(), quant, np.eye(len(en), dtype=bool)[0],
                                       np.zeros(len(en), np.int64), 1)
        if self.baseline is Baseline.VPR_ONLY:
            top = en[: self.conf.vpr_only_top]
            d = top - top.mean(0)
            keep = np.arange(len(en)) < len(top)
            return FilteredObservation(top.mean(0), quant + d.T @ d / len(top), keep, np.zeros(len(en), np.int64),
                                       len(top))
        return filter_candidates(en, scores, self.stride, self.conf.filter)

    def on_retrieval(self, t_capture_ns: int, p_odom_capture: F64, en_candidates: F64,
                     scores: F64 | None = None, registered: tuple[F64, F64] | None = None
                     ) -> FilteredObservation | None:
        """Fuse the VPR candidates of the keyframe captured at ``t_capture_ns`` (odom position given).

        ``registered`` (FULL only): a sub-tile registration fix ``(en, cov)`` of the same keyframe against
        the kept cluster's tiles. It replaces the tile-level observation in the alignment window
        (refined position) and corrects the EKF as the third corrector, instead of the instant one.
        """
        self.counts.retrievals += 1
        obs = self.observation(en_candidates, scores)
        if obs is None:
            self.counts.filtered_out += 1
            return None
        pc = np.asarray(p_odom_capture, float)[:3] + self._jump_since(int(t_capture_ns))
        if self.baseline is Baseline.VPR_ONLY:
            self._vpr_hold = (obs.en_map, obs.cov)
            if self.first_fix_ns is None:
                self.first_fix_ns = t_capture_ns
            return obs
        if self.baseline is Baseline.VIO_IP:
            return obs
        if self._restarting_at(int(t_capture_ns)):
            # Where a restarting VIO put the keyframe is its new window's guess (velocity and scale not yet
            # checked against the flow), and the filter's std has grown with it: a look-alike hundreds of metres
            # off then passes the update's gate. Measured on the independent Autzen flight's replay with a
            # displaced copy of the true track on its last keyframes, just after a VIO reset: fused, they moved
            # the fix 286 m, for 1 s under a std that did not cover it.
            self.counts.restart_keyframes += 1
            return obs
        q, C, kind = obs.en_map, obs.cov, Corrector.INSTANT
        if registered is not None and self.baseline is Baseline.FULL:
            q, C, kind = np.asarray(registered[0], float)[:2], np.asarray(registered[1], float)[:2, :2], \
                Corrector.REGISTRATION
            self._measure_drift(int(t_capture_ns), pc, q, C)
            C = (C + self.conf.registration_floor_m**2 * np.eye(2)) * self._same_ground(pc)
        self._guess = (q.copy(), C.copy(), pc.copy(), int(t_capture_ns))
        self.window.append(_Kf(t_capture_ns, pc, q.copy(), C.copy()))
        # (a frame the VIO could not track is no evidence for a hypothesis)
        if self.conf.integrity.enabled and not self._blind_at(t_capture_ns):
            self.integrity.drift_frac = self.drift_frac
            self.integrity.on_keyframe(t_capture_ns, pc, q, C)
        self._realign(t_capture_ns)
        self._instant_update(pc, q, C, kind, t_capture_ns)
        return obs

    def _same_ground(self, p_capture: F64) -> float:
        """1 + the recent registration fixes of the same ground as ``p_capture`` (odom)."""
        near = sum(1 for p in self._reg_ground if float(np.linalg.norm(p - p_capture[:2])) < self.conf.same_ground_m)
        self._reg_ground.append(p_capture[:2].copy())
        return float(1 + near)

    def on_registration(self, t_capture_ns: int, p_odom_capture: F64, en_map: F64, cov: F64) -> bool:
        """A registration fix arriving separately from its keyframe's retrieval: refines that keyframe's
        window entry and corrects the EKF (third corrector). The pipeline passes registrations through
        ``on_retrieval(..., registered=)`` instead, which avoids a second, correlated update."""
        for kf in self.window:
            if kf.t_ns == t_capture_ns:
                kf.q_map, kf.cov = np.asarray(en_map, float)[:2].copy(), np.asarray(cov, float)[:2, :2].copy()
        return self._instant_update(np.asarray(p_odom_capture, float)[:3], np.asarray(en_map, float)[:2],
                                    np.asarray(cov, float)[:2, :2], Corrector.REGISTRATION, t_capture_ns)

    def on_strip(self, t_capture_ns: int, p_odom_capture: F64, en_map: F64, cov: F64, yaw_map_odom: float,
                 travel_m: float) -> bool:
        """An accepted strip match ending at the keyframe captured at ``t_capture_ns``
        (:mod:`runtime.localize.strip`): its yaw orthorectifies the next queries; unanchored (or lost), it
        anchors the filter once it agrees with one on other ground (:class:`StripEvidence`). True when it did:
        the match is then in the filter's state and must not be fused again as the keyframe's observation."""
        if self.baseline is not Baseline.FULL:
            return False
        self.counts.strip_fixes += 1
        pc = np.asarray(p_odom_capture, float)[:3] + self._jump_since(int(t_capture_ns))
        self.registration_yaw_map_odom = float(yaw_map_odom)
        self.integrity.on_strip_yaw(float(yaw_map_odom), math.radians(self.conf.strip.agree_yaw_deg))
        al = self.strips.add(int(t_capture_ns), pc, float(yaw_map_odom), en_map, cov, travel_m)
        if al is None or (self.ekf is not None and self.status is FixStatus.ALIGNED):
            return False
        p_now = self._now_odom(pc)
        drift = (self.drift_frac * float(np.linalg.norm(p_now[:2] - pc[:2]))) ** 2
        R = al.cov_at(p_now) + (drift + self.blind_var_since(int(t_capture_ns))) * np.eye(2)
        self.counts.strip_anchors += 1
        self._anchor(al, al.apply(p_now), R, int(t_capture_ns))
        return True

    def on_odometry_reset(self) -> None:
        """The VIO restarted in a new odom frame: the window and the alignment no longer apply."""
        self.strips.clear()
        self.window.clear()
        self._p_last = None
        self._guess = None
        self._last_fix = None  # a new odom frame (and a new VIO's scale): the drift is measured afresh
        self._reg_ground.clear()
        self._drift_samples.clear()
        self.drift_frac = float(self.conf.ekf.drift_frac)
        if self.baseline in (Baseline.VPR_ONLY,):
            return
        self.alignment = None
        self.integrity.on_odometry_reset()
        if self.status is FixStatus.ALIGNED:
            self.status = FixStatus.LOST
            self.counts.lost_events += 1
            self.counts.lost_reasons[LostReason.ODOMETRY_RESET.value] += 1

    def on_compass(self, yaw_map_odom: float) -> None:
        """The map yaw of the odom frame a compass reading implies (compass map yaw of the body minus the
        odometry's yaw of the body at the same time): checks the alignment hypotheses' yaw."""
        self.integrity.on_compass(float(yaw_map_odom))

    def heading_yaw_map_body(self, yaw_odom_body: float) -> float | None:
        """Map yaw of the body from the alignment, for the query orthorectification (None before)."""
        if self.alignment is None or self.status is FixStatus.DEAD_RECKONING:
            return None
        return self.alignment.yaw + yaw_odom_body

    def on_registration_heading(self, yaw_map_odom: float) -> None:
        """The map yaw of the odom frame an accepted registration implies (``query.registration_yaw_map_odom``)."""
        self.registration_yaw_map_odom = float(yaw_map_odom)

    def query_heading(self, yaw_odom_body: float, *, registration: bool = True
                      ) -> tuple[float | None, HeadingSource | None]:
        """Map yaw of the body to orthorectify a keyframe with, and where it came from: the alignment's;
        before the track is anchored (``registration``) the last accepted registration's, the best heading
        estimate until then; ``(None, None)`` when neither is known (the query falls back to the compass
        or a search)."""
        yaw = self.heading_yaw_map_body(yaw_odom_body)
        if yaw is not None:
            return yaw, HeadingSource.ALIGNMENT
        if registration and self.registration_yaw_map_odom is not None:
            return self.registration_yaw_map_odom + yaw_odom_body, HeadingSource.REGISTRATION
        return None, None

    # --- internals ----------------------------------------------------------------------------------
    def _now_odom(self, fallback: F64) -> F64:
        return self._p_last if self._p_last is not None else fallback

    def _realign(self, t_ns: int) -> None:
        kfs = list(self.window)
        # Keyframe odom positions relative to the newest one: drift accrued without vision in between makes
        # the older ones less certain (isotropic, added to their observation covariance), or, beyond
        # blind.window_drift_m, unusable in the same fit.
        newest = max((k.t_ns for k in kfs), default=0)
        c_new = self._cum_at(newest)
        keep = [k for k in kfs if c_new - self._cum_at(k.t_ns) <= self.conf.blind.window_drift_m**2]
        if len(keep) < len(kfs):
            self.counts.window_drops += len(kfs) - len(keep)
            self.window.clear()
            self.window.extend(keep)
            kfs = keep
        if len(kfs) < self.conf.align.min_keyframes:
            return
        covs = np.array([k.cov + max(c_new - self._cum_at(k.t_ns), 0.0) * np.eye(2) for k in kfs])
        al = align_window(np.array([k.p_odom for k in kfs]), np.array([k.q_map for k in kfs]),
                          covs, self.stride, self.conf.align)
        self.counts.alignments += 1
        if self.conf.integrity.enabled:
            self.integrity.propose(al)
        if al is not None and al.trusted:
            self.counts.trusted_alignments += 1
        p_now = self._now_odom(kfs[-1].p_odom)
        if self.ekf is None or self.status is FixStatus.LOST:
            self._earn_fix(al, kfs, p_now, t_ns)
            return
        if self.conf.integrity.enabled:
            rival = self.integrity.challenger()
            if rival is not None:  # a distinct hypothesis now explains the evidence far better: it takes over
                self.counts.lost_events += 1
                self.counts.lost_reasons[LostReason.TAKEOVER.value] += 1
                self._anchor_hypothesis(rival.alignment, int(rival.support.sum()), p_now, t_ns)
                return
        if al is None or not al.trusted:
            return
        z, R = al.apply(p_now), al.cov_at(p_now)
        if self.conf.anchored_decorrelate:
            R = R * len(kfs)
        common = self._common_since_inliers(al, kfs)
        if self.ekf.nis(z, R, common) > self.ekf.gate:
            self._disagreements += 1
            if self._disagreements >= self.conf.realign_after_disagreements:
                # The filter sits on a wrong alignment: trusted evidence has pointed elsewhere repeatedly.
                if self.conf.integrity.enabled:
                    self._declare_lost(min(k.t_ns for k in kfs), LostReason.DISAGREEMENT)
                else:
                    self.counts.lost_events += 1
                    self._anchor(al, z, R, t_ns)
            return
        self._disagreements = 0
        self.alignment = al
        if self.conf.anchored_updates:
            self._count(Corrector.ANCHORED, self.ekf.update(z, R, gated=True, common_var=common,
                                                            rebase=False).accepted)

    def _common_since_inliers(self, al: Alignment, kfs: list[_Kf]) -> float:
        """The odometry since the newest keyframe the fit rests on (an inlier: an outlier, e.g. a black frame's
        junk retrieval, constrains nothing) maps the present; its drift is shared with the state."""
        newest = max((k.t_ns for k in kfs), default=0)
        inl = al.inliers if len(al.inliers) == len(kfs) else np.ones(len(kfs), bool)
        return self.blind_var_since(max((k.t_ns for k, m in zip(kfs, inl, strict=True) if m), default=newest))

    def _earn_fix(self, al: Alignment | None, kfs: list[_Kf], p_now: F64, t_ns: int) -> None:
        """Not anchored (or lost): anchor on the hypothesis that has earned a fix (the window's trusted
        alignment itself when the integrity test is off)."""
        if not self.conf.integrity.enabled:
            if al is not None and al.trusted:
                R = al.cov_at(p_now) * (len(kfs) if self.conf.anchored_decorrelate else 1)
                self._anchor(al, al.apply(p_now), R + self._common_since_inliers(al, kfs) * np.eye(2), t_ns)
            return
        h = self.integrity.confirmed()
        if h is not None:
            self._anchor_hypothesis(h.alignment, int(h.support.sum()), p_now, t_ns)

    def _anchor_hypothesis(self, al: Alignment, n_support: int, p_now: F64, t_ns: int) -> None:
        R = al.cov_at(p_now) * (max(n_support, 1) if self.conf.anchored_decorrelate else 1)
        newest = self.integrity.evidence[-1].t_ns if self.integrity.evidence else t_ns
        self._anchor(al, al.apply(p_now), R + self.blind_var_since(newest) * np.eye(2), t_ns)

    def _declare_lost(self, since_ns: int, reason: LostReason) -> None:
        """The fix is in doubt: ``lost`` until a hypothesis earns a fix on the evidence since ``since_ns``."""
        self.status = FixStatus.LOST
        self.counts.lost_events += 1
        self.counts.lost_reasons[reason.value] += 1
        self._rejections = 0
        self._disagreements = 0
        kept = [k for k in self.window if k.t_ns >= since_ns]
        self.window.clear()
        self.window.extend(kept)
        self.integrity.doubt_since(since_ns)

    def _anchor(self, al: Alignment, z: F64, R: F64, t_ns: int) -> None:
        if self.ekf is not None:
            self.counts.reanchors += 1
        self.alignment = al
        self.ekf = PositionEkf(z, R + 1e-6 * np.eye(2), self.conf.ekf)
        self.ekf.set_drift_frac(self.drift_frac)
        self.status = FixStatus.ALIGNED
        self._rejections = 0
        self._disagreements = 0
        if self.first_fix_ns is None:
            self.first_fix_ns = t_ns

    def _instant_update(self, p_capture: F64, en: F64, cov: F64, kind: Corrector, t_capture_ns: int) -> bool:
        if self.ekf is None or self.alignment is None:
            return False
        d = self._now_odom(p_capture) - p_capture
        z, R = shift_observation(en, cov, d, self.alignment.yaw, self.alignment.cov[0, 0],
                                 self._q_d(d))
        # The odometry's drift along d is in the carried observation and, as far as the state was propagated
        # along the same d since its last update, in the state too: that shared part tells the update nothing
        # (left out of the gain, kept in P, as the blind drift).
        shared = min((self.drift_frac * float(np.linalg.norm(d[:2]))) ** 2, self.ekf.drift_var())
        R_own, common = R - shared * np.eye(2), self.blind_var_since(t_capture_ns) + shared
        innovation = self.ekf.innovation(z, R_own, common)
        if not self._alone(kind, t_capture_ns, R, innovation):
            return False
        res = self.ekf.update(z, R_own, gated=True, common_var=common)
        self._count(kind, res.accepted)
        if (self.conf.integrity.enabled and self.status is FixStatus.ALIGNED and kind is not Corrector.ANCHORED
                and not self._blind_at(t_capture_ns) and self._monitor(*innovation, t_capture_ns)):
            return res.accepted
        # A rejected observation of a frame the VIO could not track (black, blurred) is no evidence against
        # the alignment: it does not count towards ``lost``.
        if kind in (Corrector.INSTANT, Corrector.REGISTRATION) and (res.accepted or not self._blind_at(t_capture_ns)):
            if res.accepted:
                self._rejections = 0
            else:
                if self._rejections == 0:
                    self._streak_t0 = t_capture_ns
                self._rejections += 1
                if self._rejections >= self.conf.lost_after_rejections and self.status is FixStatus.ALIGNED:
                    self.status = FixStatus.LOST
                    self.counts.lost_events += 1
                    self.counts.lost_reasons[LostReason.REJECTIONS.value] += 1
                    # The keyframes before the streak agreed with the alignment now in doubt: drop them so
                    # the next alignment rests on the evidence that contradicted it.
                    kept = [k for k in self.window if k.t_ns >= self._streak_t0]
                    self.window.clear()
                    self.window.extend(kept)
        return res.accepted

    def _alone(self, kind: Corrector, t_capture_ns: int, R: F64, innovation: tuple[F64, F64]) -> bool:
        """Whether the fix may take this keyframe's observation: always, unless its std has grown wider than the
        observation's and so wide that one keyframe is no longer a true observation with the gate's probability
        (:meth:`IntegrityMonitor.alone_suffices`). Then the fix is in doubt (``lost``, reason ``too-wide``) and is
        earned again like the first: by several keyframes, over distance, with a margin over any rival. Why not
        two agreeing keyframes instead: a displaced copy of the track (a systematic confusion) agrees with
        itself. Measured on the independent Autzen flight's replay with such a copy on its last two keyframes,
        just after a VIO restart had grown the std to 100 m: fused as a pair, they moved the fix 239 m under a
        30 m std."""
        if not (self.conf.integrity.enabled and self.status is FixStatus.ALIGNED and kind is not Corrector.ANCHORED):
            return True
        assert self.ekf is not None
        wide = float(np.linalg.eigvalsh(self.ekf.P)[-1]) > float(np.linalg.eigvalsh(np.asarray(R, float))[-1])
        if not wide or self.integrity.alone_suffices(*innovation):
            return True
        self._declare_lost(int(t_capture_ns), LostReason.WIDE)
        return False

    def _monitor(self, nu: F64, S: F64, t_capture_ns: int) -> bool:
        """The integrity monitor's verdict on a keyframe's innovation; True when it put the fix in doubt
        (``lost``, the evidence kept from the first inconsistent keyframe of the recent ones)."""
        verdict = self.integrity.on_innovation(nu, S)
        self._doubt.append((int(t_capture_ns), verdict is not Verdict.CONSISTENT))
        if not verdict.in_doubt:
            return False
        since = min((t for t, bad in self._doubt if bad), default=int(t_capture_ns))
        self._doubt.clear()
        self._declare_lost(since, LostReason.GROSS if verdict is Verdict.GROSS else LostReason.SUSTAINED)
        return True

    def _count(self, kind: Corrector, accepted: bool) -> None:
        (self.counts.updates if accepted else self.counts.rejections)[kind.value] += 1


def camera_gap_variance(dt_s: float, cov_pred: F64, velocity_sigma_mps: float, accel_sigma_mps2: float) -> float:
    """Horizontal position variance (m^2, isotropic) of an odometry prediction ``dt_s`` after the last frame:
    the prediction's own covariance (white-noise preintegration, ``cov_pred``, 3x3 odom frame: its largest
    horizontal eigenvalue, as the odometry's horizontal axes are not the map's before the alignment) plus
    ``(sigma_v t)^2 + (0.5 sigma_a t^2)^2`` for the velocity error of the last state and the acceleration the
    prediction leaves unmodelled."""
    c = np.asarray(cov_pred, float)[:2, :2]
    lam = float(np.max(np.linalg.eigvalsh(0.5 * (c + c.T)))) if np.isfinite(c).all() else 0.0
    return max(lam, 0.0) + (velocity_sigma_mps * dt_s) ** 2 + (0.5 * accel_sigma_mps2 * dt_s * dt_s) ** 2


def _horizontal_var(cov: F64 | None) -> float | None:
    """Mean horizontal position variance of a VIO covariance (6x6 ``[rot, pos]``, or a 3x3/2x2 position block)."""
    if cov is None:
        return None
    c = np.asarray(cov, float)
    if c.shape == (6, 6):
        c = c[3:5, 3:5]
    elif c.shape in ((3, 3), (2, 2)):
        c = c[:2, :2]
    else:
        return None
    v = 0.5 * float(np.trace(c))
    return v if math.isfinite(v) else None
