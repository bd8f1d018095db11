"""Strip matching: the ground the VIO has flown over, mosaicked, matched against the map (beyond the paper).

A 60 m tile of farmland is part of one field, whose crop changes every year; a few hundred metres of track
hold field boundaries, roads, shelter belts and shores, which persist. The VIO knows how its keyframes fit
together, so the keyframes of the last ``window_m`` of track are orthorectified with their VIO attitude and
height into one mosaic in the odometry frame (:class:`LocalMosaic`), and that mosaic is correlated with the
whole map (:class:`StripMatcher`): the orientation correlation of :mod:`runtime.vpr.verify` over the map's
spectrum, generalised to a mosaic of any shape and to a search over the one absolute yaw of the whole strip
(the odometry's yaw is arbitrary, its relative yaw good). The answer is the map pose of the odometry frame
(yaw, translation), which places the newest keyframe; the VIO's drift over the window is the error budget.

Integrity: a match is *accepted* only when its peak beats the best peak of every distinct hypothesis (another
place, or a yaw more than ``distinct_steps`` steps away) by ``min_ratio``, and one accepted match is not a
fix: :class:`StripEvidence` wants a second on mostly new ground that agrees with it. Measured by
``bench/strip.py`` on the independent NAIP flight (2012 at dusk) against maps of 2010, 2014, 2016 and 2020 and
on flights simulated over other years, each also against a mirror image of its map (the same fields and
statistics, no true place): right matches reached ratios of 1.8-4.5 once the window held the ground flown
after take-off, wrong ones and the mirrored maps' at most 1.35, and the wrong ones never agreed with each
other. The margin is calibrated only with the full yaw search (``yaw_range_deg`` 180: every distinct yaw
competes), so that search is what runs until the fusion has a trusted alignment; with one, the search narrows
to ``aligned_range_deg`` around its yaw and the fusion's innovation gate judges the result.

Memory: at most ``max_keyframes`` views of ``view_px``-square at ``m_per_px`` (64 x 113 x 113 x 3 bytes, about
2.5 MB at the defaults over a 70 m-high 90-degree lens) and the map's spectrum at ``m_per_px`` (three complex
planes of the padded map: about 30 MB for 1 km^2). CPU per match: one mosaic, and per yaw tried one rotation,
one orientation field and five FFTs of the map padded by half the strip's diagonal (``bench/realtime.py``
reports the ms per match).

Maps whose padded map exceeds ``max_map_mpx`` are searched coarse to fine (:class:`Search`): every yaw and
placement at ``coarse_m_per_px`` over the map in blocks (:class:`runtime.vpr.screen.MapScreen`, cost linear in
the area, memory bounded by ``screen_cache_mb``), then the ``coarse_candidates`` best distinct hypotheses at
``m_per_px`` near their place and yaw. The acceptance ratio is then the best refined hypothesis over the
other refined ones, which miss sharp fine rivals whose coarse score is low: its ratios run higher than the
exact search's, for wrong matches too (1.42 at most over five mirrored maps against 1.29), so it has its own
threshold, ``coarse_min_ratio`` (docs/design/strip.md, "Large maps"). Beyond ``max_coarse_mpx`` at the coarse
resolution the matcher stays off (``run.json`` ``counts.strip.search`` says why).
Pure image math on arrays plus the pack's stored overview; no threads.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from runtime.localize.alignment import Alignment

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]
Mask = NDArray[np.bool_]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StripConf:
    """Chosen on real imagery (``bench/strip.py``: the independent NAIP flight, 2012 at dusk, against maps of
    four other years and mirrored copies of them; flights simulated over two more years), not on generated
    maps: at 2 m/px and 3-degree yaw steps windows from 150 m of track on put the newest keyframe within 8 m
    and the yaw within 3 deg once they held ground flown after take-off (150 m windows were no earlier right
    than 200 m ones, and less precise); at 3-4 m/px windows shorter than 300-400 m matched a wrong place.

    The coarse-to-fine search of maps over ``max_map_mpx`` (docs/design/strip.md, "Large maps"), on the same
    strips of three flights as the exact search, over the 2014 map, mirrored maps of five years and the 105 km^2
    map of ``bench/scale_vpr.py``: at 8 m/px the true pose ranked 259th-1383rd among the coarse hypotheses at
    105 km^2, at 4 m/px first; ``coarse_min_ratio`` is above every mirrored-map ratio (1.42) by the exact
    search's relative margin (1.5 over 1.35)."""

    enabled: bool = True
    m_per_px: float = 2.0  # mosaic and map resolution
    window_m: float = 200.0  # track mosaicked (the newest keyframes whose track to the newest is this long)
    min_track_m: float = 150.0  # no match on less track than this
    every_m: float = 40.0  # track between two matches
    min_interval_s: float = 5.0  # flight time between two matches (CPU: a full yaw search costs seconds)
    step_deg: float = 3.0  # yaw step of the search
    yaw_range_deg: float = 180.0  # +- searched without a trusted alignment (180: every yaw)
    aligned_range_deg: float = 6.0  # +- searched around a trusted alignment's yaw
    min_ratio: float = 1.5  # accepted when the peak beats every distinct hypothesis by this (wrong ones: <= 1.35)
    distinct_steps: float = 2.5  # yaws further apart than this many steps are distinct hypotheses
    exclusion_m: float = 30.0  # peaks further apart than this are distinct places
    blur_px: float = 1.0  # Gaussian sigma before the gradients (mosaic pixels)
    sigma_px: float = 1.5  # std per axis of an accepted match's position (mosaic pixels; measured 1-3.5 px)
    scale_step: float = 0.03  # the scale check: scales 1 +- this tried at the best yaw (0: none)
    max_keyframes: int = 64  # memory bound of the mosaic
    max_map_mpx: float = 2.0  # the exact search's limit (padded megapixels at m_per_px); above: coarse to fine
    coarse_m_per_px: float = 4.0  # the coarse stage's resolution (a whole multiple of m_per_px, rounded)
    coarse_step_deg: float = 6.0  # the coarse stage's yaw step
    coarse_candidates: int = 64  # distinct (place, yaw) hypotheses of the coarse stage refined at m_per_px
    coarse_min_ratio: float = 1.6  # min_ratio of a coarse-to-fine search (its rivals are the refined ones)
    max_coarse_mpx: float = 64.0  # the coarse stage's limit (padded megapixels at coarse_m_per_px); above: off
    screen_cache_mb: float = 256.0  # block spectra kept per resolution (maps over max_map_mpx)
    screen_block_px: int = 1024  # FFT size of a block of the coarse-to-fine search (at least twice the padding)


def check_conf(conf: StripConf, where: str = "pipeline.strip") -> None:
    """Refuse settings no match can use, naming them as ``where.FIELD``."""
    from runtime.errors import ConfigError

    for name in ("m_per_px", "window_m", "step_deg", "min_ratio", "max_map_mpx", "sigma_px", "coarse_m_per_px",
                 "coarse_step_deg", "max_coarse_mpx", "screen_cache_mb", "coarse_min_ratio"):
        v = getattr(conf, name)
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"{where}.{name}", f"must be a finite number > 0, got {v}")
    for name in (
        "min_track_m",
        "every_m",
        "min_interval_s",
        "exclusion_m",
        "blur_px",
        "distinct_steps",
        "aligned_range_deg",
    ):
        v = getattr(conf, name)
        if not (math.isfinite(v) and v >= 0):
            raise ConfigError(f"{where}.{name}", f"must be a finite number >= 0, got {v}")
    if not (0 < conf.yaw_range_deg <= 180):
        raise ConfigError(f"{where}.yaw_range_deg", f"must be in (0, 180], got {conf.yaw_range_deg}")
    if not (0 <= conf.scale_step < 0.5):
        raise ConfigError(f"{where}.scale_step", f"must be in [0, 0.5), got {conf.scale_step}")
    if conf.max_keyframes < 2:
        raise ConfigError(f"{where}.max_keyframes", f"too small: {conf.max_keyframes} (at least 2)")
    if conf.screen_block_px < 64:
        raise ConfigError(f"{where}.screen_block_px", f"too small: {conf.screen_block_px} (at least 64)")
    if conf.coarse_candidates < 2:
        raise ConfigError(f"{where}.coarse_candidates", f"too small: {conf.coarse_candidates} (at least 2)")


@dataclass(frozen=True)
class Strip:
    """A rendered mosaic in the odometry frame: pixel (col, row) centre at
    ``(nw_odom[0] + (col + 0.5) m, nw_odom[1] - (row + 0.5) m)``, ``m = m_per_px``."""

    image: U8
    valid: Mask
    nw_odom: F64
    m_per_px: float
    t_ns: int  # the newest keyframe's capture time
    p_odom: F64  # the newest keyframe's odometry position (3,)
    track_m: float  # track length mosaicked
    n_keyframes: int
    view_px: int  # the largest keyframe view's side

    def odom_to_px(self, p: F64) -> F64:
        p = np.asarray(p, float)
        m = self.m_per_px
        return np.array([(p[0] - self.nw_odom[0]) / m - 0.5, (self.nw_odom[1] - p[1]) / m - 0.5])


class Search(Enum):
    """How a strip is searched over the map (``strips.csv`` ``search``)."""

    EXACT = "exact"  # every placement and yaw at m_per_px (padded maps up to max_map_mpx)
    COARSE_TO_FINE = "coarse-to-fine"  # every placement and yaw at coarse_m_per_px, the best refined


@dataclass(frozen=True)
class StripMatch:
    """The best pose of a strip on the map: ``q_map = R(yaw) p_odom + t``; ``en_map`` is the newest keyframe's."""

    t_ns: int
    p_odom: F64
    en_map: F64
    cov: F64  # (2, 2)
    yaw_map_odom: float  # radians
    peak: float  # normalised orientation correlation at the best pose
    runner_up: float  # the best peak of a distinct hypothesis (-1: none)
    accepted: bool
    n_yaws: int
    full_search: bool  # every yaw was tried (the acceptance margin is calibrated for this search)
    track_m: float
    cpu_s: float
    travel_m: float = 0.0  # odometry track from the odometry frame's start to the newest keyframe
    scale: float = 1.0  # map metres per odometry metre that correlated best (the VIO's scale, checked)
    search: Search = Search.EXACT  # how the map was searched

    @property
    def ratio(self) -> float:
        return self.peak / self.runner_up if self.runner_up > 0 else math.inf

    def record(self) -> dict[str, Any]:
        return {
            "accepted": self.accepted,
            "peak": round(self.peak, 4),
            "runner_up": round(self.runner_up, 4),
            "yaw_map_odom_deg": round(math.degrees(self.yaw_map_odom), 2),
            "n_yaws": self.n_yaws,
            "full_search": self.full_search,
            "track_m": round(self.track_m, 1),
            "cpu_ms": round(1e3 * self.cpu_s, 1),
            "scale": self.scale,
            "search": self.search.value,
        }


@dataclass(frozen=True)
class StripFixConf:
    """When accepted strip matches anchor the fusion (:class:`StripEvidence`). Two accepted matches whose
    windows see mostly different ground (their newest keyframes ``separation_m`` of track apart, half of that
    in a straight line) must place each other inside the gate of their combined errors, with no accepted match
    between or after them disagreeing. A wrong match recurs on the same ground (consecutive windows share most
    of it) but not on new ground, where it would have to hit the same wrong pose by chance.

    ``separation_m`` chosen on real imagery (``bench/strip.py``'s rule table: the independent NAIP flight
    against maps of four other years, flights simulated over two more, each also over a mirrored map): at 120
    m every pair confirmed right (errors 0.7-4.3 m) and no mirrored map confirmed at any separation from 80 m;
    at 200 m (windows sharing no ground) the first fix came 12 s later on every independent pair."""

    enabled: bool = True
    separation_m: float = 120.0  # of track: two 200 m windows share at most 80 m of ground
    yaw_sigma_deg: float = 2.0  # of one match (measured within 3 deg at 3-deg steps)
    agree_yaw_deg: float = 6.0  # two steps of the search
    gate_chi2: float = 9.21  # chi-square(2) 99 %
    drift_frac: float = 0.02  # odometry drift over the separation (consumer VIO)


class StripEvidence:
    """The accepted strip matches of one odometry frame, and whether they have earned a fix."""

    def __init__(self, conf: StripFixConf) -> None:
        self.conf = conf
        # (t, p_odom, yaw, t_map, cov, travel)
        self._fixes: deque[tuple[int, F64, float, F64, F64, float]] = deque(maxlen=16)
        self.confirmations = 0

    def clear(self) -> None:
        self._fixes.clear()

    def add(
        self, t_ns: int, p_odom: F64, yaw_map_odom: float, en_map: F64, cov: F64, travel_m: float
    ) -> Alignment | None:
        """An accepted match; the alignment it confirms with an earlier one on other ground, or None."""
        c = self.conf
        p = np.asarray(p_odom, float)[:2]
        R = _rot2(yaw_map_odom)
        t = np.asarray(en_map, float)[:2] - R @ p
        new = (int(t_ns), p.copy(), float(yaw_map_odom), t, np.asarray(cov, float)[:2, :2].copy(), float(travel_m))
        agree = [self._agree(f, new) for f in self._fixes]
        # a disagreeing match breaks the chain: only the matches after it can confirm
        last_bad = max((i for i, a in enumerate(agree) if not a), default=-1)
        chain = list(self._fixes)[last_bad + 1 :]
        self._fixes.append(new)
        apart = [
            f
            for f in chain
            if travel_m - f[5] >= c.separation_m and float(np.linalg.norm(f[1] - p)) >= 0.5 * c.separation_m
        ]
        if not c.enabled or not apart:
            return None
        self.confirmations += 1
        sy = math.radians(c.yaw_sigma_deg)
        cov3 = np.diag([sy**2, new[4][0, 0], new[4][1, 1]])
        return Alignment(
            yaw=new[2], t=t, cov=cov3, inliers=np.ones(len(chain) + 1, bool), extent_m=c.separation_m, trusted=True
        )

    def _agree(self, a: tuple[int, F64, float, F64, F64, float], b: tuple[int, F64, float, F64, F64, float]) -> bool:
        c = self.conf
        if abs(_wrap_deg(math.degrees(a[2] - b[2]))) > c.agree_yaw_deg:
            return False
        lever = float(np.linalg.norm(a[1] - b[1]))
        d = (_rot2(b[2]) @ a[1] + b[3]) - (_rot2(a[2]) @ a[1] + a[3])  # a's keyframe under b's pose vs a's
        S = a[4] + b[4] + ((c.drift_frac * lever) ** 2 + (math.radians(c.yaw_sigma_deg) * lever) ** 2) * np.eye(2)
        return float(d @ np.linalg.solve(S, d)) <= c.gate_chi2


def _rot2(yaw: float) -> F64:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


# a registration within this chi-square (2 dof, 99 %) of an accepted strip match agrees with it
AGREE_CHI2 = 9.21
# the coarse stage's views' spectra held at once (a group of yaws): 12.6 MB per yaw at 1024 px blocks
_COARSE_VIEWS_MB = 128.0


@dataclass
class StripCounts:
    """What the run's strip matches did (``run.json`` ``strip``)."""

    matches: int = 0
    accepted: int = 0
    full_searches: int = 0  # matches over every yaw (no trusted alignment yet)
    cpu_ms: list[float] = field(default_factory=list)
    search: str | None = None  # how the map is searched (Search's value), or "off: " and why (a map too large)

    def add(self, m: StripMatch) -> None:
        self.matches += 1
        self.accepted += int(m.accepted)
        self.full_searches += int(m.full_search)
        self.cpu_ms.append(1e3 * m.cpu_s)

    def record(self) -> dict[str, Any]:
        cpu = np.asarray(self.cpu_ms, float)
        return {
            "matches": self.matches,
            "accepted": self.accepted,
            "full_searches": self.full_searches,
            "cpu_ms_p50": round(float(np.median(cpu)), 1) if cpu.size else None,
            "cpu_ms_max": round(float(cpu.max()), 1) if cpu.size else None,
            "search": self.search,
        }


class LocalMosaic:
    """The newest keyframes' odometry-frame views (north = odometry +y), within ``window_m`` of track."""

    def __init__(self, conf: StripConf) -> None:
        self.conf = conf
        self._kfs: deque[tuple[int, F64, U8, Mask]] = deque(maxlen=conf.max_keyframes)

    def __len__(self) -> int:
        return len(self._kfs)

    def clear(self) -> None:
        self._kfs.clear()

    def add(self, t_ns: int, p_odom: F64, image: U8, valid: Mask) -> None:
        """A keyframe's view centred on its nadir point, at ``m_per_px``, in the odometry frame."""
        self._kfs.append((int(t_ns), np.asarray(p_odom, float)[:3].copy(), image, valid))
        while len(self._kfs) > 2 and self._track(1) >= self.conf.window_m:
            self._kfs.popleft()

    def track_m(self) -> float:
        return self._track(0)

    def _track(self, start: int) -> float:
        p = np.array([k[1][:2] for k in list(self._kfs)[start:]])
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0

    def render(self) -> Strip | None:
        """The views averaged where they overlap (later VIO poses are not re-read: each view is placed with the
        pose it was captured with); None when empty."""
        if not self._kfs:
            return None
        m = self.conf.m_per_px
        P = np.array([k[1][:2] for k in self._kfs])
        half = max(max(k[3].shape) for k in self._kfs) / 2 + 1
        e0, n1 = float(P[:, 0].min()) - half * m, float(P[:, 1].max()) + half * m
        w = int(math.ceil((P[:, 0].max() - P[:, 0].min()) / m + 2 * half)) + 1
        h = int(math.ceil((P[:, 1].max() - P[:, 1].min()) / m + 2 * half)) + 1
        acc = np.zeros((h, w, 3), np.float32)
        cnt = np.zeros((h, w), np.float32)
        for _, p, img, val in self._kfs:
            vh, vw = val.shape
            c0 = int(round((p[0] - e0) / m - 0.5 - (vw - 1) / 2))
            r0 = int(round((n1 - p[1]) / m - 0.5 - (vh - 1) / 2))
            wgt = val.astype(np.float32)
            acc[r0 : r0 + vh, c0 : c0 + vw] += img.astype(np.float32) * wgt[..., None]
            cnt[r0 : r0 + vh, c0 : c0 + vw] += wgt
        valid = cnt > 0
        image = np.asarray(acc / np.maximum(cnt, 1.0)[..., None], np.uint8)
        newest = self._kfs[-1]
        return Strip(
            image,
            valid,
            np.array([e0, n1]),
            m,
            newest[0],
            newest[1].copy(),
            self.track_m(),
            len(self._kfs),
            int(max(max(k[3].shape) for k in self._kfs)),
        )


@dataclass(frozen=True)
class _Peak:
    """One hypothesis of the search: its correlation, yaw (degrees), the newest keyframe's padded map pixel at
    ``m_per_px`` and the best correlation of its own surface away from it (-1: not searched)."""

    peak: float
    yaw: float
    at: F64
    second: float = -1.0


class StripMatcher:
    """Correlates strips with the whole map of one pack at ``m_per_px``. Up to ``max_map_mpx`` every placement
    and yaw is scored at that resolution (:attr:`Search.EXACT`); larger maps are searched coarse to fine
    (:attr:`Search.COARSE_TO_FINE`): every placement and yaw at ``coarse_m_per_px`` and ``coarse_step_deg``,
    block by block, then the ``coarse_candidates`` best distinct hypotheses again at ``m_per_px`` near their
    place and yaw. The acceptance ratio is then taken among the refined hypotheses (measured against the exact
    search's on the same strips: ``bench/strip.py``)."""

    def __init__(self, pack: Any, conf: StripConf) -> None:
        check_conf(conf)
        self.pack = pack
        self.conf = conf
        self._screens: dict[tuple[float, int], Any] = {}  # by (m_per_px, padding)
        self._rasters: dict[float, Any] = {}
        self.refused: str | None = None  # why the matcher is off (a map too large), once known
        self.search: Search | None = None  # how this map is searched, once known
        self._coarse_k = max(1, int(round(conf.coarse_m_per_px / conf.m_per_px)))  # coarse pixel, in fine ones

    def match(self, strip: Strip, yaw_deg: float | None = None, range_deg: float | None = None) -> StripMatch | None:
        """The strip's best map pose over the yaws ``yaw_deg +- range_deg`` (default: every yaw); None when the
        map is too large for the matcher or the strip too small to correlate."""
        c0 = time.thread_time()
        c = self.conf
        rng = c.yaw_range_deg if range_deg is None or yaw_deg is None else min(float(range_deg), 180.0)
        centre = 0.0 if yaw_deg is None else float(yaw_deg)
        search = self._search_for(strip)
        if search is None or int(strip.valid.sum()) < 64:
            return None
        px_new = strip.odom_to_px(strip.p_odom)
        if search is Search.EXACT:
            screen = self._screen(c.m_per_px, self._pad(strip.valid.shape), whole=True)
            peaks = self._exact(screen, strip, px_new, _yaw_grid(centre, rng, c.step_deg))
            n_yaws = len(peaks)
        else:
            pad = self._pad(strip.valid.shape)
            # a refinement box is one block: the turned strip (its diagonal, twice the padding) and the box
            screen = self._screen(c.m_per_px, pad, whole=False, min_block_px=4 * pad)
            coarse_yaws = _yaw_grid(centre, rng, c.coarse_step_deg)
            peaks = self._coarse_to_fine(screen, strip, px_new, coarse_yaws, centre, rng)
            n_yaws = len(coarse_yaws)
        if not peaks:
            return None
        best = max(peaks, key=lambda p: p.peak)
        runner = best.second
        for p in peaks:
            far = float(np.linalg.norm(p.at - best.at)) * c.m_per_px > c.exclusion_m
            if far or abs(_wrap_deg(p.yaw - best.yaw)) > c.distinct_steps * c.step_deg:
                runner = max(runner, p.peak)
        box = None if search is Search.EXACT else self._box_at(strip, best.yaw, best.at, px_new)
        scale = self._scale_check(screen, strip, px_new, best.peak, best.yaw, box)
        en = screen.raster.px_to_en(best.at - screen.pad)[0]
        ratio = best.peak / runner if runner > 0 else math.inf  # of the search's own peaks: what was calibrated
        need = c.min_ratio if search is Search.EXACT else c.coarse_min_ratio
        sigma = c.sigma_px * c.m_per_px
        return StripMatch(
            strip.t_ns,
            strip.p_odom,
            en,
            sigma**2 * np.eye(2),
            math.radians(best.yaw),
            best.peak,
            runner,
            bool(ratio >= need and best.peak > 0),
            n_yaws,
            rng >= 180.0,
            strip.track_m,
            time.thread_time() - c0,
            scale=scale,
            search=search,
        )

    def _exact(self, screen: Any, strip: Strip, px_new: F64, yaws: F64) -> list[_Peak]:
        """Every yaw at every placement: per yaw its peak and the best of its surface away from the peak."""
        c = self.conf
        out = []
        for yaw in yaws:
            peak, at, ncc, (ix, iy) = self._place(screen, strip, px_new, float(yaw), 1.0)
            out.append(_Peak(peak, float(yaw), at, _second_peak(ncc, ix, iy, c.exclusion_m / c.m_per_px)))
        return out

    def _coarse_to_fine(self, screen: Any, strip: Strip, px_new: F64, coarse_yaws: F64, centre: float,
                        rng: float) -> list[_Peak]:
        """The coarse stage's ``coarse_candidates`` best distinct hypotheses, each refined at ``m_per_px`` over
        the yaws within one coarse step of its own (inside the range searched) and the placements within 1.5
        coarse pixels of its place. The strip is turned onto one square canvas (its diagonal) at every yaw, so
        that a candidate's yaws share one map block and every candidate's boxes one FFT size."""
        from runtime.vpr.verify import orientation_field

        c = self.conf
        side = int(math.ceil(math.hypot(*strip.valid.shape))) + 2
        turned: dict[float, tuple[F32, Mask, F64]] = {}
        view_cache: dict[Any, Any] = {}
        half = int(round(c.coarse_step_deg / c.step_deg))
        out = []
        for _, yaw_c, centre_en in self._coarse_candidates(strip, coarse_yaws):
            yaws = [round((yaw_c + k * c.step_deg) % 360.0, 6) for k in range(-half, half + 1)]
            yaws = [y for y in yaws if rng >= 180.0 or abs(_wrap_deg(y - centre)) <= rng + 1e-9]
            for y in yaws:
                if y not in turned:
                    img, val, M = _rotated(strip.image, strip.valid, y, canvas=side)
                    f, m = orientation_field(img, val, c.blur_px)
                    turned[y] = (f, m, M)
            if not yaws:
                continue
            at_c = screen.raster.en_to_px(centre_en)[0] + screen.pad - (side - 1) / 2.0
            got = list(screen.ncc_blocks([turned[y][:2] for y in yaws], self._box(at_c), yaws, view_cache))
            if not got:
                continue
            blk, res = got[0]
            for y, ncc in zip(yaws, res, strict=True):
                if not ncc.size:
                    continue
                iy, ix = np.unravel_index(int(np.argmax(ncc)), ncc.shape)
                M = turned[y][2]
                at = M[:, :2] @ px_new + M[:, 2] + np.array([blk.x0 + ix, blk.y0 + iy], float)
                out.append(_Peak(float(ncc[iy, ix]), y, at))
        return out

    def _coarse_candidates(self, strip: Strip, yaws: F64) -> list[tuple[float, float, F64]]:
        """(correlation, yaw, map position of the strip's centre) of the coarse stage's best distinct hypotheses:
        per yaw the local maxima of the correlation surface at ``coarse_m_per_px``, then the best first, dropping
        any within ``exclusion_m`` and one coarse step of a better one."""
        c = self.conf
        found = sorted(self._coarse_peaks(strip, yaws), key=lambda h: -h[0])
        kept: list[tuple[float, float, F64]] = []
        at = np.zeros((c.coarse_candidates, 2))
        yaw_kept = np.zeros(c.coarse_candidates)
        for hyp in found:
            n = len(kept)
            near = np.hypot(*(at[:n] - hyp[2]).T) <= c.exclusion_m
            close = np.abs((yaw_kept[:n] - hyp[1] + 180.0) % 360.0 - 180.0) <= 1.5 * c.coarse_step_deg
            if not np.any(near & close):
                at[n], yaw_kept[n] = hyp[2], hyp[1]
                kept.append(hyp)
                if len(kept) == c.coarse_candidates:
                    break
        return kept

    def _coarse_peaks(self, strip: Strip, yaws: F64) -> list[tuple[float, float, F64]]:
        """Per yaw the ``coarse_candidates`` best local maxima of the coarse correlation surface, as (correlation,
        yaw, map position of the strip's centre). The yaws go in groups, each over the map block by block
        (:meth:`MapScreen.ncc_blocks`), so that a block's spectra are made once per group even when the map's
        blocks outgrow the cache, and the views' spectra of a group stay within ``_COARSE_VIEWS_MB``."""
        from runtime.vpr.verify import orientation_field

        c = self.conf
        small = _downsampled(strip, self._coarse_k)
        side = int(math.ceil(math.hypot(*small.valid.shape))) + 2  # one square canvas for every yaw
        # blocks overlap by the padding, which must hold the turned strip; steps of 32 px (one or two per flight)
        screen = self._screen(small.m_per_px, 32 * math.ceil(side / 32), whole=False)
        r = max(1, int(math.ceil(c.exclusion_m / small.m_per_px)))
        half = np.full(2, (side - 1) / 2.0)
        per_view = 3 * screen.block_px * (screen.block_px // 2 + 1) * 8  # a view's three spectra at a block
        group = max(1, int(_COARSE_VIEWS_MB * 1e6 // per_view))
        found: list[tuple[float, float, F64]] = []
        for g0 in range(0, len(yaws), group):
            fields = []
            for yaw in yaws[g0: g0 + group]:
                img, val, _ = _rotated(small.image, small.valid, float(yaw), canvas=side)
                fields.append(orientation_field(img, val, c.blur_px))
            best: list[list[tuple[float, float, F64]]] = [[] for _ in fields]
            for blk, res in screen.ncc_blocks(fields):
                for i, ncc in enumerate(res):
                    _off_map_centres(ncc, half, screen.pad, screen.raster.shape, (blk.x0, blk.y0))
                    for iy, ix in _local_maxima(ncc, r, c.coarse_candidates):
                        xy = np.array([blk.x0 + ix, blk.y0 + iy], float) + half - screen.pad
                        best[i].append((float(ncc[iy, ix]), float(yaws[g0 + i]), screen.raster.px_to_en(xy)[0]))
            for peaks in best:  # the yaw's best over all blocks
                found += sorted(peaks, key=lambda h: -h[0])[: c.coarse_candidates]
        return found

    def _box(self, at: F64) -> tuple[int, int, int, int]:
        """Placements within 1.5 coarse pixels (and a fine pixel of rounding) of ``at``."""
        r = int(math.ceil(1.5 * self._coarse_k)) + 1
        x, y = int(round(float(at[0]))), int(round(float(at[1])))
        return (x - r, y - r, x + r + 1, y + r + 1)

    def _box_at(self, strip: Strip, yaw: float, at_new: F64, px_new: F64) -> tuple[int, int, int, int]:
        """The refinement box around the placement that puts the newest keyframe on ``at_new`` at ``yaw``."""
        M, _ = _turn(strip.valid.shape, yaw)
        return self._box(np.asarray(at_new, float) - (M[:, :2] @ px_new + M[:, 2]))

    def _place(self, screen: Any, strip: Strip, px_new: F64, yaw: float, scale: float,
               box: tuple[int, int, int, int] | None = None) -> tuple[float, F64, Any, Any]:
        """The best placement (within ``box``, default every one) of the strip turned by ``yaw`` and scaled by
        ``scale``: its peak, the newest keyframe's padded map pixel there, the correlation surface and the
        peak's cell in it."""
        from runtime.vpr.verify import orientation_field

        img, val, M = _rotated(strip.image, strip.valid, yaw, scale)
        f, m = orientation_field(img, val, self.conf.blur_px)
        if box is None:
            ncc, x0, y0 = screen.ncc(f, m), 0, 0
        else:
            got = list(screen.ncc_blocks([(f, m)], box))
            if not got or not got[0][1][0].size:
                return -1.0, np.zeros(2), np.full((1, 1), -1.0, np.float32), (0, 0)
            blk, (ncc,) = got[0]
            x0, y0 = blk.x0, blk.y0
        iy, ix = np.unravel_index(int(np.argmax(ncc)), ncc.shape)
        at = M[:, :2] @ px_new + M[:, 2] + np.array([x0 + ix, y0 + iy], float)
        return float(ncc[iy, ix]), at, ncc, (int(ix), int(iy))

    def _scale_check(self, screen: Any, strip: Strip, px_new: F64, peak: float, yaw: float,
                     box: tuple[int, int, int, int] | None) -> float:
        """The scale (map metres per odometry metre) among ``1 +- scale_step`` that correlates best at the best
        yaw. It checks the mosaic's layout (the VIO) against its content (the orthorectified views); the
        position stays the scale-1 one, which the VIO's measured scale supports (module docstring)."""
        c = self.conf
        best = (peak, 1.0)
        if c.scale_step > 0:
            for s in (1.0 - c.scale_step, 1.0 + c.scale_step):
                p = self._place(screen, strip, px_new, yaw, s, box)[0]
                if p > best[0]:
                    best = (p, s)
        return best[1]

    def _pad(self, shape: tuple[int, int]) -> int:
        """Padding of the map for a strip of ``shape``: half its diagonal (a turned strip fits in its diagonal;
        placements read are those with the strip's centre on the map, half of it off at most), in steps of
        32 px so that a flight needs one or two."""
        return int(32 * math.ceil((0.5 * math.hypot(*shape) + 2) / 32))

    def _search_for(self, strip: Strip) -> Search | None:
        """The search this map gets: exact when the largest padded map the window can need is within
        ``max_map_mpx``, coarse to fine within ``max_coarse_mpx`` at ``coarse_m_per_px``; None (and
        :attr:`refused` set) beyond."""
        if self.refused is not None or self.search is not None:
            return self.search
        c = self.conf
        e0, n0, e1, n1 = self.pack.bounds
        m_c = c.m_per_px * self._coarse_k

        def mpx(m: float, sides: float) -> float:  # padded by half the strip's worst diagonal ``sides`` times
            worst = math.sqrt(2.0) * (c.window_m + strip.view_px * c.m_per_px) / m
            return ((e1 - e0) / m + sides * worst) * ((n1 - n0) / m + sides * worst) / 1e6

        if mpx(c.m_per_px, 1.0) <= c.max_map_mpx:
            self.search = Search.EXACT
        elif mpx(m_c, 2.0) <= c.max_coarse_mpx:
            self.search = Search.COARSE_TO_FINE
            log.info("strip matching coarse to fine: the map at %s m/px is %.1f Mpx, over pipeline.strip."
                     "max_map_mpx %s", c.m_per_px, mpx(c.m_per_px, 1.0), c.max_map_mpx)
        else:
            self.refused = (
                f"the map at {m_c} m/px padded for the strip is up to {mpx(m_c, 2.0):.1f} Mpx, over "
                f"pipeline.strip.max_coarse_mpx {c.max_coarse_mpx}"
            )
            log.warning("strip matching off: %s", self.refused)
        return self.search

    def _screen(self, m_per_px: float, pad: int, whole: bool, min_block_px: int = 0) -> Any:
        """The map's block screen (:class:`runtime.vpr.screen.MapScreen`) at ``m_per_px`` padded by ``pad``:
        one block of the whole padded map (``whole``: the exact search reads the whole surface at once), else
        blocks of ``screen_block_px`` in a cache of ``screen_cache_mb``; two paddings kept per resolution."""
        from runtime.vpr.overview import overview_image
        from runtime.vpr.screen import MapRaster, MapScreen
        from runtime.vpr.verify import orientation_field

        key = (float(m_per_px), int(pad))
        if key not in self._screens:
            if m_per_px not in self._rasters:
                self._rasters[m_per_px] = MapRaster(overview_image(self.pack, m_per_px), m_per_px)
            raster = self._rasters[m_per_px]
            same = [k for k in self._screens if k[0] == key[0]]
            while len(same) >= 2:
                self._screens.pop(same.pop(0))
            if whole:
                worst = math.sqrt(2.0) * (self.conf.window_m / m_per_px) + 4 * pad
                side = int(max(raster.shape)) + 2 * pad + int(worst) + 64
                self._screens[key] = MapScreen(raster, self.conf.blur_px, pad, orientation_field, block_px=side,
                                               cache_mb=float("inf"))
            else:
                self._screens[key] = MapScreen(raster, self.conf.blur_px, pad, orientation_field,
                                               block_px=max(self.conf.screen_block_px, min_block_px),
                                               cache_mb=self.conf.screen_cache_mb)
        return self._screens[key]


def _yaw_grid(centre: float, rng: float, step: float) -> F64:
    """The yaws (degrees) ``centre +- rng`` at ``step``; every ``step`` from 0 when ``rng`` is 180."""
    if rng >= 180.0:
        return np.arange(0.0, 360.0, step)
    n = int(math.floor(rng / step + 1e-9))
    return np.asarray(centre + step * np.arange(-n, n + 1), float)


def _downsampled(strip: Strip, k: int) -> Strip:
    """The strip at ``k`` times its pixel size (area average; a coarse pixel is valid when all of it is), its
    outer north-west corner kept."""
    if k <= 1:
        return strip
    h, w = strip.valid.shape
    H, W = -(-h // k), -(-w // k)
    img = np.zeros((H * k, W * k, 3), np.uint8)
    val = np.zeros((H * k, W * k), np.float32)
    img[:h, :w], val[:h, :w] = strip.image, strip.valid
    small = np.asarray(cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA), np.uint8)
    ok = cv2.resize(val, (W, H), interpolation=cv2.INTER_AREA) > 0.999
    return replace(strip, image=small, valid=ok, m_per_px=strip.m_per_px * k,
                   view_px=max(1, strip.view_px // k))


def _off_map_centres(ncc: NDArray[Any], half: F64, pad: int, hw: tuple[int, int],
                     origin: tuple[int, int] = (0, 0)) -> None:
    """Set to -1 the placements (padded top-left; ``ncc[0, 0]`` is placement ``origin``) that put the strip's
    centre off the map: a strip mostly off the map is scored on a sliver, which a small overlap can fit by
    chance."""
    H, W = hw
    x0, y0 = origin
    x_lo, y_lo = int(math.ceil(pad - half[0])) - x0, int(math.ceil(pad - half[1])) - y0
    x_hi, y_hi = int(math.floor(pad + W - 1 - half[0])) - x0, int(math.floor(pad + H - 1 - half[1])) - y0
    ncc[:, : max(0, x_lo)] = -1.0
    ncc[: max(0, y_lo)] = -1.0
    ncc[:, max(0, x_hi + 1):] = -1.0
    ncc[max(0, y_hi + 1):] = -1.0


def _local_maxima(ncc: NDArray[Any], radius: int, n: int) -> list[tuple[int, int]]:
    """(row, col) of the best pixel of each of the ``n`` best cells of side ``radius``: the surface's ``n``
    best peaks at least a cell apart (a peak on a cell's edge may also give its neighbour's best, which the
    caller's suppression over places and yaws removes)."""
    surf = np.asarray(ncc, np.float32)
    h, w = surf.shape
    r = max(1, int(radius))
    H, W = -(-h // r), -(-w // r)
    cells = np.full((H * r, W * r), -1.0, np.float32)
    cells[:h, :w] = surf
    rows = cells.reshape(H, r, W * r)
    best = rows[:, 0].copy()
    for i in range(1, r):  # the rows of a cell first (contiguous), then its columns: numpy is slow on small axes
        np.maximum(best, rows[:, i], out=best)
    flat = best.reshape(H * W, r).max(axis=1)
    k = min(n, int((flat > -1.0).sum()))
    if k <= 0:
        return []
    top = np.argpartition(-flat, k - 1)[:k]
    top = top[np.argsort(-flat[top])]
    out = []
    for c in top:
        y0, x0 = (int(c) // W) * r, (int(c) % W) * r
        dy, dx = np.unravel_index(int(np.argmax(cells[y0: y0 + r, x0: x0 + r])), (r, r))
        out.append((y0 + int(dy), x0 + int(dx)))
    return out


class StripTracker:
    """The strip matching of one run, owned by the thread that runs the keyframe queries: each keyframe's
    odometry-frame view joins the mosaic, and every ``every_m`` / ``min_interval_s`` the strip is matched.
    The odometry epoch (the number of VIO resets) tells it when the odometry frame changed."""

    def __init__(self, pack: Any, camera: Any, conf: StripConf) -> None:
        self.conf = conf
        self.camera = camera
        self.mosaic = LocalMosaic(conf)
        self.matcher = StripMatcher(pack, conf)
        self.epoch = 0
        self._travel = 0.0  # odometry track since the epoch began
        self._p_prev: F64 | None = None
        self._last: tuple[int, float] | None = None  # (t_ns, travel) of the last match

    def on_keyframe(
        self,
        t_ns: int,
        image: U8,
        R_odom_body: F64,
        p_odom: F64,
        agl_m: float | None,
        epoch: int,
        aligned_yaw_map_odom: float | None = None,
    ) -> StripMatch | None:
        """Add the keyframe; the match of the strip it ends when one is due. ``aligned_yaw_map_odom``: a
        trusted alignment's yaw (the search narrows around it), None: every yaw is searched."""
        if epoch != self.epoch:
            self.on_odometry_reset(epoch)
        if not self.conf.enabled or agl_m is None or not agl_m > 0 or self.matcher.refused is not None:
            return None
        view = self._view(image, R_odom_body, float(agl_m))
        p = np.asarray(p_odom, float)
        if self._p_prev is not None:
            self._travel += float(np.linalg.norm(p[:2] - self._p_prev[:2]))
        self._p_prev = p.copy()
        self.mosaic.add(t_ns, p, view.image, view.valid)
        if not self._due(t_ns) or self.mosaic.track_m() < self.conf.min_track_m:
            return None
        strip = self.mosaic.render()
        if strip is None:
            return None
        self._last = (int(t_ns), self._travel)
        if aligned_yaw_map_odom is None:
            m = self.matcher.match(strip)
        else:
            m = self.matcher.match(strip, math.degrees(aligned_yaw_map_odom), self.conf.aligned_range_deg)
        return None if m is None else replace(m, travel_m=self._travel)

    @property
    def search(self) -> str | None:
        """How the map is searched (:class:`Search`'s value), ``"off: "`` and why, or None before the first
        match."""
        m = self.matcher
        if m.refused is not None:
            return f"off: {m.refused}"
        return None if m.search is None else m.search.value

    def on_odometry_reset(self, epoch: int) -> None:
        """The VIO restarted in a new frame: the views placed in the old one no longer fit."""
        self.epoch = epoch
        self.mosaic.clear()
        self._travel, self._p_prev, self._last = 0.0, None, None

    def _due(self, t_ns: int) -> bool:
        if self._last is None:
            return True
        t, travel = self._last
        return (t_ns - t) * 1e-9 >= self.conf.min_interval_s and self._travel - travel >= self.conf.every_m

    def _view(self, image: U8, R_odom_body: F64, agl_m: float) -> Any:
        """The keyframe orthorectified onto the ground in the odometry frame (north = odometry +y), centred on
        its nadir point, large enough for the whole image footprint of a level camera."""
        from runtime.vpr.prepare import ViewCentre, prepare_view

        cam = self.camera
        side_m = 1.15 * agl_m * max(cam.width / cam.fu, cam.height / cam.fv)
        n = int(side_m / self.conf.m_per_px) | 1
        R = np.asarray(R_odom_body, float) @ cam.T_body_cam_matrix[:3, :3]
        return prepare_view(
            image,
            out_px=n,
            camera=cam,
            R_world_cam=R,
            agl_m=agl_m,
            m_per_px=self.conf.m_per_px,
            centre=ViewCentre.NADIR,
        )


def _turn(shape: tuple[int, int], yaw_deg: float, scale: float = 1.0, canvas: int | None = None
          ) -> tuple[F64, tuple[int, int]]:
    """The 2x3 pixel map that turns an image of ``shape`` by ``yaw_deg`` (counter-clockwise: north-up images
    turn as the ENU plane does) and scales it by ``scale`` about its centre, onto a canvas that holds all of it
    (or a square one of side ``canvas``) with the image's centre at the canvas's; and the canvas (width,
    height)."""
    h, w = shape
    c = ((w - 1) / 2.0, (h - 1) / 2.0)
    M = cv2.getRotationMatrix2D(c, yaw_deg, scale)
    cs, sn = abs(M[0, 0]), abs(M[0, 1])
    nw, nh = (canvas, canvas) if canvas else (int(h * sn + w * cs) + 2, int(h * cs + w * sn) + 2)
    M[0, 2] += (nw - 1) / 2.0 - c[0]
    M[1, 2] += (nh - 1) / 2.0 - c[1]
    return np.asarray(M, float), (nw, nh)


def _rotated(image: U8, valid: Mask, yaw_deg: float, scale: float = 1.0, canvas: int | None = None
             ) -> tuple[U8, Mask, F64]:
    """The odometry-frame mosaic turned into the map frame by ``yaw_deg`` and scaled by ``scale`` (:func:`_turn`),
    and the 2x3 pixel map of that turn."""
    M, (nw, nh) = _turn(valid.shape, yaw_deg, scale, canvas)
    img = np.asarray(cv2.warpAffine(image, M, (nw, nh), flags=cv2.INTER_LINEAR), np.uint8)
    val = cv2.warpAffine(np.asarray(valid, np.uint8), M, (nw, nh), flags=cv2.INTER_NEAREST) > 0
    return img, val, M


def _second_peak(ncc: NDArray[Any], ix: int, iy: int, radius_px: float) -> float:
    """The best correlation more than ``radius_px`` from the peak at (ix, iy)."""
    r = int(math.ceil(radius_px))
    masked = ncc.copy()
    masked[max(0, iy - r) : iy + r + 1, max(0, ix - r) : ix + r + 1] = -1.0
    return float(masked.max()) if masked.size else -1.0


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


__all__ = [
    "AGREE_CHI2",
    "LocalMosaic",
    "Search",
    "Strip",
    "StripConf",
    "StripCounts",
    "StripMatch",
    "StripMatcher",
    "StripEvidence",
    "StripFixConf",
    "StripTracker",
    "check_conf",
]
