"""Spatial verification of the VLAD shortlist (beyond the FoundLoc paper).

VLAD (FoundLoc Sec. III-B, AnyLoc) throws away where in the view each feature was: two places whose views
hold the same mix of field edges, roads and trees score alike. With the heading and the ground resolution
known, the view and the map differ only by a translation, so each shortlisted tile can be checked by
correlating the view with the map around it, keeping the layout VLAD ignored.

What is correlated is the *doubled-angle gradient orientation* field (orientation correlation, Fitch,
Kadyrov, Christmas & Kittler 2002), weighted by gradient magnitude:

    f(p) = |g(p)| * (cos 2 theta(p), sin 2 theta(p))

Doubling the angle makes an edge and the same edge with its contrast reversed equal (a field darker than
its neighbour one year and brighter the next, a road lighter or darker than the crop), while the
orientation still tells a north-south field edge from an east-west one. The score of a candidate tile is
the masked normalised cross-correlation ``<f_view, f_map(. + t)> / (|f_view| |f_map(. + t)|)`` maximised
over the translations ``t`` that put the view's nadir point inside the tile's own grid cell (a square of
one stride around its centre), so a neighbour of the right place cannot borrow the right place's peak.

Two stages use that score. A coarse *screen* (40 px working views) scores every tile of the map with the
correlation over the map's mosaic, block by block (:mod:`runtime.vpr.screen`; on a map too large for that,
the VLAD top ``coarse_k`` one by one) and keeps the best ``top_k``; *verification* at 128 px ranks those by
``score + vlad_weight * (vlad - best vlad)``: the correlation decides where it is confident and VLAD breaks
its near-ties. The screen exists because verification can only promote what reaches it, and the VLAD
shortlist was the limit. The peak also gives the nadir point's map position
to a working pixel (``Verified.en_map``), finer than the tile centre.

Chosen on real imagery (``bench/vpr_real.py``: NAIP aerial photographs of one place in ten different
years), not on generated maps. Pure image math on arrays: :class:`Verifier` reads the tiles through the
pack it is given.
"""

from __future__ import annotations

import enum
import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from runtime.pack.format import TILE_IMAGES, TILE_THUMBS
from runtime.vpr.mosaic import Reference, reference_from_tiles
from runtime.vpr.overview import overview_image, shrunk_tile
from runtime.vpr.prepare import PreparedView
from runtime.vpr.screen import MapRaster, MapScreen

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]
Mask = NDArray[np.bool_]


class Verification(enum.Enum):
    NONE = "none"  # VLAD order only (the paper)
    ORIENTATION = "orientation"  # orientation correlation of each shortlisted tile's cell (default)


@dataclass(frozen=True)
class VerifyConf:
    """Two stages, chosen on 720 NAIP views across ten years (``bench/vpr_real.py``), not on generated maps:
    a coarse screen keeps the best ``top_k`` of the candidates, verification at ``max_view_px`` ranks them.
    The right tile was in the VLAD top 10 / 30 / 60 for 79 / 94 / 99 % of those views, so screening more
    widens what verification can promote: R@1 0.86 (the VLAD top 30 verified) -> 0.93 (every tile of those
    88-tile maps screened, 30 verified), and 0.95 on 720 other views."""

    method: Verification = Verification.ORIENTATION
    top_k: int = 30  # candidates verified at the full working size
    # the screen correlates the view with the whole map (in blocks of ``screen_block_px``: runtime.vpr.screen)
    # when the map at the coarse size has at most this many megapixels, about 144 km^2 of 60 m tiles at 40 px;
    # larger maps screen the VLAD top ``coarse_k`` one by one. The map's pixels are what a screen costs
    whole_map_mpx: float = 64.0
    screen_block_px: int = 1024  # FFT size of a screen block (maps and regions that fit are one block)
    screen_cache_mb: float = 256.0  # block spectra kept between queries (12.6 MB per 1024 px block)
    # the heading search correlates the view at every ``heading_search_deg`` step with the whole map: 0.8-1.3 s
    # of one core per megapixel for 24 headings (bench/scale_vpr.py: NAIP at 1 m/px among NAIP and Autzen
    # look-alikes, 1 and 9.4 km^2), so on maps above this many megapixels at the coarse size (about 17 km^2) it
    # would cost 7-10 s or more per keyframe, and VLAD over ``n_rotations`` headings is used instead
    heading_search_mpx: float = 8.0
    coarse_k: int = 120  # VLAD candidates screened one by one on larger maps; at most top_k turns the screen off
    coarse_view_px: int = 40  # the screen's working size: 64 px was within noise at twice the cost
    coarse_blur_px: float = 0.7  # Gaussian sigma before the screen's gradients (working pixels)
    coarse_vlad_weight: float = 0.5  # the screen keeps the best of correlation + this * (VLAD - best VLAD)
    # the final rank: correlation + vlad_weight * (VLAD cosine - the best one). With a screen, VLAD has
    # already voted: 0 / 0.25 / 0.5 / 1 gave R@1 0.929 / 0.929 / 0.925 / 0.910, 0.25 the best worst pair
    vlad_weight: float = 0.25
    blur_px: float = 1.0  # Gaussian sigma before the gradients (working pixels)
    # working resolution: views are correlated at most this many pixels on a side (larger tiles are
    # downsampled with the view), which bounds the cost per candidate
    max_view_px: int = 128
    min_valid: float = 0.2  # views with less valid ground than this are not verified (VLAD order kept)
    # heading errors tried (the view turned about its nadir point, the best kept). Measured on 108 NAIP
    # views, R@1 at a heading error of 0 / 5 / 10 deg: one angle 0.86 / 0.86 / 0.65, these three
    # 0.85 / 0.87 / 0.82 (VLAD alone 0.50 / 0.46 / 0.43); a compass errs by that much near motors
    angles_deg: tuple[float, ...] = (-8.0, 0.0, 8.0)
    # with no heading given, the screen's correlation over the whole map is tried at headings this far apart
    # and the best peak's heading is verified as if it had been given (0: the VLAD search over
    # ``n_rotations`` headings instead). Measured on the Autzen dusk flight's first 14 keyframes (a town,
    # rendered elsewhere): the best of 24 headings was within one step of the compass, and its peak within
    # 30 m of the truth, for 12, with peaks of 0.42-0.87 against 0.28-0.52 elsewhere; VLAD over 4 headings
    # put none of the first 10 within 100 m. On NAIP farmland across years single frames fail either way.
    heading_search_deg: float = 15.0
    cache_tiles: int = 1024  # decoded tile images kept between queries (consecutive keyframes overlap)
    # a candidate's reference mosaic and its orientation field, kept between queries: consecutive keyframes
    # verify many of the same candidates (about 0.4 MB each at the working size)
    cache_references: int = 64

    @property
    def screens(self) -> bool:
        return self.coarse_k > self.top_k


@dataclass(frozen=True)
class Verified:
    """Per shortlisted tile, in the order given: the cell's correlation score and the nadir position there."""

    scores: F64  # (k,) normalised correlation in [-1, 1]; -1 where nothing could be compared
    en_map: F64  # (k, 2) the view's nadir point at the cell's correlation peak (pack CRS)


@dataclass(frozen=True)
class HeadingFound:
    """The heading search's answer: turn the view by ``angle_deg`` (clockwise, as if its heading were that
    much larger); ``score`` is that heading's best correlation anywhere on the map, ``runner_up`` the best
    of the headings more than one step away."""

    angle_deg: float
    score: float
    runner_up: float


@dataclass(frozen=True)
class _Work:
    """A view at one working size: its fields at every angle tried and where its nadir pixel is."""

    fields: list[tuple[F32, Mask]]
    nadir: F64  # the nadir pixel (col, row) of the working view
    tile_px: int  # tiles at this size have the view's working resolution
    blur_px: float
    reach_m: float  # how far the view reaches from its nadir point
    half_px: float  # half a grid cell, working pixels

    @property
    def shape(self) -> tuple[int, int]:
        return self.fields[0][1].shape  # type: ignore[return-value]


def orientation_field(image: U8, valid: Mask, blur_px: float) -> tuple[F32, Mask]:
    """Magnitude-weighted doubled-angle gradient field ``(H, W, 2)`` and the pixels it is defined on
    (valid pixels whose 5x5 neighbourhood is valid: the edge of the data is not an edge of the ground)."""
    gray = cv2.cvtColor(np.ascontiguousarray(image[..., :3]), cv2.COLOR_RGB2GRAY).astype(np.float32)
    if blur_px > 0:
        gray = np.asarray(cv2.GaussianBlur(gray, (0, 0), blur_px), np.float32)
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1)
    mag = np.hypot(gx, gy)
    inner = cv2.erode(np.asarray(valid, np.uint8), np.ones((5, 5), np.uint8)) > 0
    # |g| (cos 2t, sin 2t) = (gx^2 - gy^2, 2 gx gy) / |g|; no global contrast normalisation: the normalised
    # cross-correlation it feeds is invariant to a scale of either field
    denom = mag + 1e-6
    out = np.dstack([(gx * gx - gy * gy) / denom, (2.0 * gx * gy) / denom]).astype(np.float32)
    out[~inner] = 0.0
    return out, inner


def cell_placements(cell_px: F64, nadir_px: F64, half_px: float) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """First and last placements (template top-left ``(col, row)``, inclusive, not below 0) that put the
    view's nadir pixel inside the square cell ``cell_px +- half_px``; ``cell_px`` may be ``(n, 2)``."""
    lo = np.clip(np.ceil(cell_px - half_px - nadir_px), 0, None).astype(np.int64)
    return lo, np.floor(cell_px + half_px - nadir_px).astype(np.int64)


def cell_correlation(view_field: F32, view_mask: Mask, ref_field: F32, nadir_px: F64, cell_px: F64,
                     half_px: float) -> tuple[float, F64]:
    """Best masked normalised cross-correlation of the view over the reference with the view's nadir
    pixel inside the square cell ``cell_px +- half_px`` (reference pixels), and where that nadir lands.

    The reference must be padded so every such placement fits (:func:`_padded`)."""
    h, w = view_mask.shape
    # only the reference under the placements that put the nadir pixel inside the cell is correlated
    lo, hi = cell_placements(np.asarray(cell_px, float), np.asarray(nadir_px, float), half_px)
    x0, y0 = int(lo[0]), int(lo[1])
    x1, y1 = min(ref_field.shape[1] - w, int(hi[0])), min(ref_field.shape[0] - h, int(hi[1]))
    if h == 0 or w == 0 or x1 < x0 or y1 < y0:
        return -1.0, np.full(2, np.nan)
    crop = np.ascontiguousarray(ref_field[y0: y1 + h, x0: x1 + w])
    mask = np.repeat(view_mask.astype(np.float32)[..., None], 2, axis=2)
    res = cv2.matchTemplate(crop, view_field, cv2.TM_CCORR_NORMED, mask=mask)
    # flat reference areas give 0/0: no evidence, not a match
    res = np.nan_to_num(res, nan=-1.0, posinf=-1.0, neginf=-1.0)
    iy, ix = np.unravel_index(int(np.argmax(res)), res.shape)
    return float(res[iy, ix]), np.array([x0 + ix + nadir_px[0], y0 + iy + nadir_px[1]], float)


def check_conf(conf: VerifyConf, where: str = "verify") -> None:
    """Refuse settings no query can use, naming them as ``where.FIELD``."""
    from runtime.errors import ConfigError

    for name, least in (("top_k", 1), ("coarse_k", 0), ("max_view_px", 8), ("coarse_view_px", 8),
                        ("cache_references", 0), ("screen_block_px", 64)):
        if getattr(conf, name) < least:
            raise ConfigError(f"{where}.{name}", f"too small: {getattr(conf, name)} (at least {least})")
    if not (math.isfinite(conf.heading_search_deg) and 0 <= conf.heading_search_deg <= 90):
        raise ConfigError(f"{where}.heading_search_deg", f"must be between 0 and 90, got {conf.heading_search_deg}",
                          hint="0 searches the heading with VLAD over n_rotations headings instead")
    if not conf.angles_deg or not all(math.isfinite(a) for a in conf.angles_deg):
        raise ConfigError(f"{where}.angles_deg", f"needs at least one finite angle, got {list(conf.angles_deg)}",
                          hint="[0.0] verifies at the given heading only")
    for name in ("vlad_weight", "coarse_vlad_weight", "blur_px", "coarse_blur_px", "whole_map_mpx",
                 "heading_search_mpx", "screen_cache_mb"):
        v = getattr(conf, name)
        if not (math.isfinite(v) and v >= 0):
            raise ConfigError(f"{where}.{name}", f"must be a finite number >= 0, got {v}")


def rerank(vlad: F64, verified: F64, vlad_weight: float) -> NDArray[np.int64]:
    """Order of the shortlist (indices, best first): correlation + ``vlad_weight`` * (VLAD - best VLAD);
    ties keep the VLAD order."""
    v = np.asarray(vlad, float)
    key = np.asarray(verified, float) + vlad_weight * (v - (v.max() if v.size else 0.0))
    return np.asarray(np.argsort(-key, kind="stable"), np.int64)


class Verifier:
    """Verifies a view against shortlisted tiles of one pack (its full-size tile images: a pack slimmed
    with ``mapbuild export --onboard`` has none, and :attr:`available` is False)."""

    def __init__(self, pack: Any, conf: VerifyConf) -> None:

        check_conf(conf)
        self.pack = pack
        self.conf = conf
        self.available = conf.method is not Verification.NONE and bool(pack.has_array(TILE_IMAGES))
        self._tiles: OrderedDict[tuple[int, int], U8] = OrderedDict()
        self._fields: OrderedDict[tuple[Any, ...], tuple[Reference, F32]] = OrderedDict()
        self.field_hits = 0  # reference fields found in the cache (:meth:`_reference_field`)
        self._maps: dict[tuple[int, float, int], MapScreen] = {}

    @property
    def screens_whole_map(self) -> bool:
        """Whether the screen can see every tile (the map's coarse mosaic fits ``whole_map_mpx``) when the view
        covers about one tile footprint."""
        c = self.conf
        return self.available and c.screens and self._map_mpx(c.coarse_view_px) <= c.whole_map_mpx

    def verify(self, view: PreparedView, tile_ids: NDArray[np.int64], coarse: bool = False) -> Verified | None:
        """Scores of ``tile_ids`` for ``view`` (north-up, as prepared for the query) at the full working size,
        or the screen's coarse one; None when the view has too little valid ground or verification is not
        available."""
        work = self._work(view, coarse) if len(tile_ids) else None
        return None if work is None else self._scores(work, tile_ids)

    def _scores(self, work: _Work, tile_ids: NDArray[np.int64]) -> Verified:
        """Each tile's own-cell correlation with the view at ``work``'s size, one reference per tile."""
        grid = self.pack.grid
        scores = np.full(len(tile_ids), -1.0)
        en = np.full((len(tile_ids), 2), np.nan)
        h, w = work.shape
        pad = np.array([w, h], float)
        half_m = float(grid.stride_m) / 2 + work.reach_m
        near = [self._near(int(tid), half_m) for tid in np.asarray(tile_ids, np.int64)]
        self._prefetch({i for ids in near for i in ids}, work.tile_px)
        for i, ids in enumerate(near):
            ref, field = self._reference_field(ids, work.tile_px, work.blur_px)
            rfield = _padded(field, h, w)
            cell = ref.en_to_px(ref.anchor_en)[0] + pad
            s, px = max((cell_correlation(vf, vm, rfield, work.nadir, cell, work.half_px) for vf, vm in work.fields),
                        key=lambda r: r[0])
            scores[i] = s
            if np.isfinite(px).all():
                en[i] = ref.px_to_en(px - pad)[0]
        return Verified(scores, en)

    def screen(self, view: PreparedView, tile_ids: NDArray[np.int64], vlad: F64) -> NDArray[np.int64]:
        """Indices into ``tile_ids`` (a VLAD shortlist, best first, with its cosines ``vlad``) of the
        ``top_k`` worth verifying in full: the best by coarse correlation + ``coarse_vlad_weight`` * VLAD,
        over all of them when the whole map is screened at once, else over the first ``coarse_k``. The VLAD
        order's first ``top_k`` when the screen is off or cannot run."""
        n, k = len(tile_ids), self.conf.top_k
        if not self.conf.screens or n <= k:
            return np.arange(min(n, k), dtype=np.int64)
        work = self._work(view, coarse=True)
        if work is None:
            return np.arange(k, dtype=np.int64)
        scores = self._whole_map_scores(work, tile_ids)
        if scores is None:
            n = min(n, self.conf.coarse_k)
            scores = self._scores(work, tile_ids[:n]).scores
        return rerank(np.asarray(vlad, float)[:n], scores, self.conf.coarse_vlad_weight)[:k]

    @property
    def searches_heading(self) -> bool:
        """Whether :meth:`heading_search` can answer (a whole-map screen within ``heading_search_mpx`` and a
        search step)."""
        c = self.conf
        return (self.screens_whole_map and c.heading_search_deg > 0
                and self._map_mpx(c.coarse_view_px) <= c.heading_search_mpx)

    def heading_search(self, view: PreparedView) -> HeadingFound | None:
        """The heading at which ``view`` (prepared at any heading) best matches anywhere on the map: the
        screen's correlation over the whole map at every ``heading_search_deg`` step; None when the map cannot
        be screened at once or the view has too little valid ground."""
        if not self.searches_heading:
            return None
        step = float(self.conf.heading_search_deg)
        angles = tuple(float(a) for a in np.arange(0.0, 360.0, step))
        work = self._work(view, coarse=True, angles=angles)
        if work is None:
            return None
        peaks = self._map_screen(work).peaks(work.fields)
        best = int(np.argmax(peaks))
        apart = np.abs((np.asarray(angles) - angles[best] + 180.0) % 360.0 - 180.0) > 1.5 * step
        return HeadingFound(angles[best], float(peaks[best]), float(peaks[apart].max()) if apart.any() else -1.0)

    def _work(self, view: PreparedView, coarse: bool, angles: tuple[float, ...] | None = None) -> _Work | None:
        """The view at a working size (the screen's or the full one) with its fields at every angle tried
        (``angles``, default the configured ones); None when it has too little valid ground or verification
        is not available."""
        c = self.conf
        if not self.available or view.valid_fraction < c.min_valid:
            return None
        view_px, blur = (c.coarse_view_px, c.coarse_blur_px) if coarse else (c.max_view_px, c.blur_px)
        grid = self.pack.grid
        view_mpp = float(view.m_per_px) if view.m_per_px is not None else float(grid.gsd_m)
        # working tiles of a whole number of pixels, no larger than the view's working size allows
        side_m = view_mpp * max(view.valid.shape)
        tile_px = max(8, min(int(grid.tile_px), round(view_px * grid.footprint_m / side_m)))
        work_mpp = float(grid.footprint_m) / tile_px
        vimg, vvalid = _resample(view.image, view.valid, view_mpp / work_mpp)
        h, w = vvalid.shape
        off = np.asarray(view.centre_offset_en_m, float)
        nadir = np.array([(w - 1) / 2 - off[0] / work_mpp, (h - 1) / 2 + off[1] / work_mpp])
        fields = [orientation_field(*_turned(vimg, vvalid, nadir, a), blur) for a in (angles or c.angles_deg)]
        if fields[0][1].sum() < 16:
            return None
        # the map a placement can see: the cell, widened by the view's reach from its nadir point
        reach_m = float(np.max(np.abs(np.r_[nadir, w - 1 - nadir[0], h - 1 - nadir[1]]))) * work_mpp
        return _Work(fields, nadir, tile_px, blur, reach_m, float(grid.stride_m) / 2 / work_mpp)

    def _map_mpx(self, tile_px: int) -> float:
        """Megapixels of the whole map mosaicked with tiles of ``tile_px`` pixels."""
        e0, n0, e1, n1 = self.pack.bounds
        mpp = float(self.pack.grid.footprint_m) / tile_px
        return (e1 - e0) * (n1 - n0) / mpp**2 / 1e6

    def _whole_map_scores(self, work: _Work, tile_ids: NDArray[np.int64]) -> F64 | None:
        """Coarse scores of ``tile_ids`` from the correlation of the view over the map (each tile's best
        placement with the nadir point in its cell, as :func:`cell_correlation`), computed only over the blocks
        the tiles' cells meet (:class:`runtime.vpr.screen.MapScreen`); None when the map's mosaic at this
        working size exceeds ``whole_map_mpx``."""
        if self._map_mpx(work.tile_px) > self.conf.whole_map_mpx:
            return None
        screen = self._map_screen(work)
        t = self.pack.tiles
        ids = np.asarray(tile_ids, np.int64)
        cells = screen.raster.en_to_px(np.c_[t.easting[ids], t.northing[ids]]) + screen.pad  # padded pixels
        lo, hi = cell_placements(cells, work.nadir, work.half_px)
        return screen.cell_scores(work.fields, lo, hi)

    def _map_screen(self, work: _Work) -> MapScreen:
        """The map at ``work``'s tile size (read from the pack's stored overview: :mod:`runtime.vpr.overview`)
        for views up to ``work``'s size (padded in steps of 8 px, so a flight needs one or two), made on first
        use and kept for the next queries (altitudes change slowly)."""
        h, w = work.shape
        key = (work.tile_px, work.blur_px, 8 * math.ceil(max(h, w) / 8))
        if key not in self._maps:
            footprint = float(self.pack.grid.footprint_m)
            raster = MapRaster(overview_image(self.pack, footprint / work.tile_px), footprint / work.tile_px)
            while len(self._maps) >= 2:
                self._maps.pop(next(iter(self._maps)))
            c = self.conf
            self._maps[key] = MapScreen(raster, work.blur_px, key[2], orientation_field, c.screen_block_px,
                                        c.screen_cache_mb)
        return self._maps[key]

    def _near(self, tile_id: int, half_m: float) -> list[int]:
        """The tile, then every other tile overlapping the square ``half_m`` around its centre."""
        t = self.pack.tiles
        e, n = float(t.easting[tile_id]), float(t.northing[tile_id])
        b = t.bounds  # min_e, min_n, max_e, max_n
        near = np.flatnonzero((b[:, 2] > e - half_m) & (b[:, 0] < e + half_m)
                              & (b[:, 3] > n - half_m) & (b[:, 1] < n + half_m))
        return [tile_id] + [int(i) for i in near if int(i) != tile_id]

    def _reference(self, ids: list[int], tile_px: int) -> Reference:
        """Tiles ``ids`` at ``tile_px`` pixels mosaicked north-up; its anchor is the first one's centre."""
        t = self.pack.tiles
        return reference_from_tiles([self._tile(i, tile_px) for i in ids],
                                    np.stack([t.easting[ids], t.northing[ids]], axis=1),
                                    float(self.pack.grid.footprint_m) / tile_px, snap=True)

    def _reference_field(self, ids: list[int], tile_px: int, blur_px: float) -> tuple[Reference, F32]:
        """:meth:`_reference` and its :func:`orientation_field`, through the cache of recent candidates."""
        key = (tuple(ids), tile_px, blur_px)
        hit = self._fields.pop(key, None)
        if hit is None:
            ref = self._reference(ids, tile_px)
            hit = ref, orientation_field(ref.image, ref.valid, blur_px)[0]
        else:
            self.field_hits += 1
        self._fields[key] = hit
        while len(self._fields) > self.conf.cache_references:
            self._fields.popitem(last=False)
        return hit

    def _prefetch(self, tile_ids: set[int], px: int) -> None:
        """Read the uncached of ``tile_ids`` at once (each chunk decoded once), from the thumbnails when
        they are at least ``px`` pixels (the full images are several times larger to read and hash)."""
        todo = sorted(i for i in tile_ids if (i, px) not in self._tiles)
        if not todo:
            return
        thumbs = self.pack.has_array(TILE_THUMBS) and int(self.pack.array(TILE_THUMBS).shape[1]) >= px
        imgs = self.pack.tile_thumbs(todo) if thumbs else self.pack.tile_images(todo)
        for i, img in zip(todo, imgs, strict=True):
            self._keep((i, px), shrunk_tile(np.asarray(img), px))

    def _tile(self, tile_id: int, px: int) -> U8:
        """A tile image at ``px`` pixels (area-averaged; no-data stays black), through the cache."""
        img = self._tiles.pop((tile_id, px), None)
        if img is None:
            self._prefetch({tile_id}, px)
            img = self._tiles.pop((tile_id, px))
        self._keep((tile_id, px), img)
        return img

    def _keep(self, key: tuple[int, int], img: U8) -> None:
        self._tiles[key] = img
        while len(self._tiles) > self.conf.cache_tiles:
            self._tiles.popitem(last=False)


def _resample(image: U8, valid: Mask, s: float) -> tuple[U8, Mask]:
    """``image`` and ``valid`` scaled by ``s`` (area averaging when shrinking); the mask stays strict."""
    if abs(s - 1) < 1e-6:
        return image, np.asarray(valid, bool)
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    img = np.asarray(cv2.resize(image, None, fx=s, fy=s, interpolation=interp), np.uint8)
    val = cv2.resize(np.asarray(valid, np.float32), (img.shape[1], img.shape[0]), interpolation=cv2.INTER_AREA) > 0.99
    return img, val


def _turned(image: U8, valid: Mask, centre: F64, angle_deg: float) -> tuple[U8, Mask]:
    """The view turned by ``angle_deg`` (clockwise on screen, i.e. as if the heading were that much larger)
    about ``centre`` (its nadir pixel, which stays put)."""
    if angle_deg == 0.0:
        return image, valid
    M = cv2.getRotationMatrix2D((float(centre[0]), float(centre[1])), -angle_deg, 1.0)
    size = (image.shape[1], image.shape[0])
    img = np.asarray(cv2.warpAffine(image, M, size, flags=cv2.INTER_LINEAR), np.uint8)
    val = cv2.warpAffine(np.asarray(valid, np.uint8), M, size, flags=cv2.INTER_NEAREST) > 0
    return img, val


def _padded(field: F32, h: int, w: int) -> F32:
    """The reference field zero-padded by the view's size (``h`` rows, ``w`` columns) on every side, so
    placements that leave the mapped area are scored (on their overlap) instead of skipped; zero means 'no
    map here'. Padded pixel ``p`` is reference pixel ``p - (w, h)``."""
    return np.asarray(cv2.copyMakeBorder(field, h, h, w, w, cv2.BORDER_CONSTANT, value=(0.0, 0.0)), np.float32)


__all__ = [
    "HeadingFound", "Verification", "Verified", "Verifier", "VerifyConf", "cell_correlation", "cell_placements",
    "check_conf", "orientation_field", "rerank",
]
