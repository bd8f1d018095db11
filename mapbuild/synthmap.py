"""A generated aerial orthophoto (km scale) for the simulator, the demo and the benchmarks.

The real maps in ``../shared/data`` are only 100-250 m wide, too small for place recognition over a
realistic search area. This module draws a plausible rural landscape at 0.3-1 m GSD from a seed:
agricultural parcels split into strips with their own crop rows, colours and tramlines, meadows, ploughed
soil, forests of individual crowns with shadows, hedgerows, villages with gabled roofs and shadows,
farmsteads, a meandering river and a lake, paved roads with markings, minor roads and dirt tracks, and
multi-scale noise everywhere (only water is smooth), so that no 60 m tile looks like another.

Design:
- :func:`make_layout` draws the *vector* scene once (parcels, lines, buildings, trees) in map metres
  (x east from the west edge, y south from the north edge). It is cheap and holds no raster.
- :func:`render_window` rasterises any pixel window of the scene; every random texture is a hash of
  global coordinates, so windows agree exactly and a map of any size is written block by block
  (:func:`run`) without holding the whole raster in memory.
- The same seed at another GSD gives the same landscape at another resolution (objects are in metres,
  periodic textures are band-limited to the pixel size so fine rows do not alias into moire).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from matplotlib.path import Path as MplPath
from numpy.typing import NDArray
from scipy.spatial import Voronoi

from mapbuild.errors import OutputError
from runtime.config import to_dict
from runtime.errors import ConfigError

# numpy's dtype algebra defeats mypy in this arithmetic-heavy module; arrays are float32 images and
# float64 metre coordinates by convention
F32 = NDArray[Any]
F64 = NDArray[Any]

_SHIFT = 3  # cv2 drawing sub-pixel bits: coordinates in 1/8 px keep block seams invisible
_SCALE = float(1 << _SHIFT)


@dataclass(frozen=True)
class SynthMapConf:
    """Settings of :func:`run`. ``origin`` is the map-CRS easting/northing of the north-west corner."""

    size_m: float = 1500.0
    gsd: float = 0.5
    epsg: int = 32633
    origin: tuple[float, float] = (500000.0, 5300000.0)
    seed: int = 0
    block_px: int = 1024
    tile_px: int = 256  # GeoTIFF internal tiling
    compress: str = "deflate"


class Land(IntEnum):
    CROP = 0
    RIPE = 1
    MAIZE = 2
    PLOUGHED = 3
    MEADOW = 4
    FOREST = 5
    VILLAGE = 6
    YARD = 7
    RAPESEED = 8


class LineKind(IntEnum):
    MARGIN = 0  # grassy field margin
    TRACK = 1  # dirt track with grass centre strip
    MINOR = 2  # narrow paved road
    MAJOR = 3  # paved road with lane markings
    STREET = 4  # village street
    RIVER = 5


# Typical top-of-canopy / surface colours in linear-ish RGB (0..1), from looking at real aerial imagery.
_LAND_RGB: dict[Land, tuple[tuple[float, float, float], float]] = {
    # (mean colour, per-field jitter)
    Land.CROP: ((0.33, 0.44, 0.20), 0.06),
    Land.RIPE: ((0.70, 0.62, 0.40), 0.06),
    Land.MAIZE: ((0.24, 0.36, 0.15), 0.04),
    Land.PLOUGHED: ((0.42, 0.36, 0.29), 0.06),
    Land.MEADOW: ((0.40, 0.50, 0.26), 0.06),
    Land.FOREST: ((0.13, 0.19, 0.10), 0.02),
    Land.VILLAGE: ((0.36, 0.46, 0.25), 0.04),
    Land.YARD: ((0.50, 0.48, 0.43), 0.04),
    Land.RAPESEED: ((0.78, 0.74, 0.26), 0.04),
}
_LAND_P = {
    Land.CROP: 0.24, Land.RIPE: 0.16, Land.MAIZE: 0.10, Land.PLOUGHED: 0.13, Land.MEADOW: 0.16,
    Land.FOREST: 0.13, Land.VILLAGE: 0.05, Land.RAPESEED: 0.03,
}
_ROOF_RGB = np.array(
    [(0.55, 0.26, 0.19), (0.48, 0.22, 0.16), (0.30, 0.30, 0.32), (0.42, 0.31, 0.24), (0.62, 0.61, 0.60),
     (0.36, 0.20, 0.16)], np.float32)
_ASPHALT = (0.40, 0.40, 0.41)
_WATER = (0.12, 0.18, 0.19)
_DIRT = (0.56, 0.49, 0.38)
_MARKING = (0.85, 0.85, 0.83)


# ------------------------------------------------------------------------------------------------
# hashing noise: every value is a function of global metres and the seed, so blocks agree exactly
# ------------------------------------------------------------------------------------------------
def _hash01(ix: NDArray[np.int64], iy: NDArray[np.int64], salt: int) -> F32:
    """Uniform [0, 1) from integer lattice coordinates (a splitmix64-style mixer)."""
    with np.errstate(over="ignore"):
        h = (ix.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)) ^ (
            iy.astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)) ^ np.uint64(salt & 0xFFFFFFFFFFFF)
        h ^= h >> np.uint64(31)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(27)
        h *= np.uint64(0x94D049BB133111EB)
        h ^= h >> np.uint64(31)
    return ((h >> np.uint64(40)).astype(np.float32) / np.float32(1 << 24)).astype(np.float32)


def _interp_matrix(g: F64) -> tuple[F32, NDArray[np.int64]]:
    """Dense smoothstep interpolation weights from lattice nodes to samples ``g`` (lattice units)."""
    i = np.floor(g).astype(np.int64)
    f = (g - i).astype(np.float32)
    f = f * f * (3 - 2 * f)
    i0 = int(i.min())
    m = np.zeros((len(g), int(i.max()) - i0 + 2), np.float32)
    rows = np.arange(len(g))
    m[rows, i - i0] = 1 - f
    m[rows, i - i0 + 1] = f
    return m, np.arange(i0, i0 + m.shape[1])


def value_noise(xs: F64, ys: F64, scale_m: float, salt: int) -> F32:
    """Smooth value noise in [-1, 1] on the grid ``ys[:, None] x xs[None, :]`` (metres), period ~scale.

    Bilinear (smoothstep) interpolation of hashed lattice values is separable, so it is two small matrix
    products ``Wy @ L @ Wx.T``: exact, and far cheaper than gathering four corners per pixel.
    """
    wx, lx = _interp_matrix(np.asarray(xs, float) / scale_m)
    wy, ly = _interp_matrix(np.asarray(ys, float) / scale_m)
    lat = 2 * _hash01(lx[None, :], ly[:, None], salt) - 1
    if wy.shape[1] <= wx.shape[1]:
        return ((wy @ lat) @ wx.T).astype(np.float32)
    return (wy @ (lat @ wx.T)).astype(np.float32)


def fbm(xs: F64, ys: F64, scales: tuple[float, ...], salt: int, gain: float = 0.6) -> F32:
    """Fractal sum of :func:`value_noise` octaves, roughly unit variance."""
    out = np.zeros((len(ys), len(xs)), np.float32)
    amp, total = 1.0, 0.0
    for k, s in enumerate(scales):
        out += amp * value_noise(xs, ys, s, salt * 131 + k)
        total += amp * amp
        amp *= gain
    return out / np.float32(math.sqrt(total) * 0.58)


def pixel_noise(xs: F64, ys: F64, gsd: float, salt: int) -> F32:
    """Per-pixel grain in [-1, 1] hashed from the global pixel index."""
    ix = np.round(xs / gsd).astype(np.int64)
    iy = np.round(ys / gsd).astype(np.int64)
    return 2 * _hash01(ix[None, :], iy[:, None], salt) - 1


# ------------------------------------------------------------------------------------------------
# layout (vector scene, metres)
# ------------------------------------------------------------------------------------------------
@dataclass
class Layout:
    size_m: float
    seed: int
    sun_az_deg: float  # azimuth of the sun, clockwise from north
    sun_elev_deg: float
    parcels: list[F64] = field(default_factory=list)  # polygons, (N, 2) metres
    # per field (= parcel strip) lookup tables, index parcel * MAX_STRIPS + strip
    strip_theta: F64 = field(default_factory=lambda: np.zeros(0))  # per parcel
    strip_bounds: F64 = field(default_factory=lambda: np.zeros((0, 0)))  # per parcel, u thresholds
    field_land: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    field_rgb: F32 = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    field_row_theta: F64 = field(default_factory=lambda: np.zeros(0))
    field_row_m: F64 = field(default_factory=lambda: np.zeros(0))
    field_row_amp: F64 = field(default_factory=lambda: np.zeros(0))
    field_tram_m: F64 = field(default_factory=lambda: np.zeros(0))
    lines: list[tuple[LineKind, F64, F64]] = field(default_factory=list)  # kind, (N,2) points, widths
    lakes: list[F64] = field(default_factory=list)
    buildings: list[tuple[F64, float, int, bool]] = field(default_factory=list)  # corners, height, roof, gable
    yards: list[F64] = field(default_factory=list)
    trees: F64 = field(default_factory=lambda: np.zeros((0, 6)))  # x, y, radius, height, shade, hue
    _tree_parts: list[F64] = field(default_factory=list)


MAX_STRIPS = 6


def _catmull(pts: F64, step: float) -> F64:
    """Sample a Catmull-Rom spline through ``pts`` every ~``step`` metres."""
    p = np.vstack([2 * pts[0] - pts[1], pts, 2 * pts[-1] - pts[-2]])
    out = []
    for i in range(1, len(p) - 2):
        p0, p1, p2, p3 = p[i - 1], p[i], p[i + 1], p[i + 2]
        n = max(2, int(np.linalg.norm(p2 - p1) / step))
        t = np.linspace(0, 1, n, endpoint=False)[:, None]
        out.append(0.5 * ((2 * p1) + (-p0 + p2) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t**2
                          + (-p0 + 3 * p1 - 3 * p2 + p3) * t**3))
    out.append(pts[-1:])
    return np.vstack(out)


def _meander(rng: np.random.Generator, size: float, step: float, wiggle: float) -> F64:
    """A path entering on one side and leaving on another, direction a smoothed random walk."""
    side = rng.integers(4)
    s = rng.uniform(0.15, 0.85) * size
    start, heading = {
        0: ((s, -50.0), math.pi / 2), 1: ((size + 50.0, s), math.pi),
        2: ((s, size + 50.0), -math.pi / 2), 3: ((-50.0, s), 0.0),
    }[int(side)]
    base = heading + rng.uniform(-0.4, 0.4)
    pts = [np.array(start, float)]
    dev, rate = 0.0, 0.0
    for _ in range(int(4 * size / step)):
        # the deviation from the general direction wanders but stays bounded, so the path meanders
        # without looping back on itself
        rate = 0.9 * rate + rng.normal(0, wiggle)
        dev = float(np.clip(dev + rate, -1.1, 1.1))
        if abs(dev) >= 1.1:
            rate = 0.0
        heading = base + dev
        pts.append(pts[-1] + step * np.array([math.cos(heading), math.sin(heading)]))
        p = pts[-1]
        if len(pts) > 20 and ((p < -60).any() or (p > size + 60).any()):
            break
    return np.array(pts)


def _clip_box(poly: F64, lo: float, hi: float) -> F64:
    """Sutherland-Hodgman clip of a convex polygon to the square [lo, hi]^2."""
    pts = [tuple(p) for p in poly]
    for axis, bound, keep_above in ((0, lo, True), (0, hi, False), (1, lo, True), (1, hi, False)):
        out: list[tuple[float, float]] = []
        for i, cur in enumerate(pts):
            prev = pts[i - 1]
            cin = cur[axis] >= bound if keep_above else cur[axis] <= bound
            pin = prev[axis] >= bound if keep_above else prev[axis] <= bound
            if cin != pin:
                t = (bound - prev[axis]) / (cur[axis] - prev[axis])
                out.append((prev[0] + t * (cur[0] - prev[0]), prev[1] + t * (cur[1] - prev[1])))
            if cin:
                out.append(cur)
        pts = out
        if not pts:
            break
    return np.array(pts, float).reshape(-1, 2)


def _poly_area(p: F64) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1))))


def _rect(c: F64, theta: float, length: float, width: float) -> F64:
    d = np.array([math.cos(theta), math.sin(theta)])
    n = np.array([-d[1], d[0]])
    return np.array([c + d * length / 2 + n * width / 2, c - d * length / 2 + n * width / 2,
                     c - d * length / 2 - n * width / 2, c + d * length / 2 - n * width / 2])


class _Occupancy:
    """A coarse raster of what is already taken (roads, water, buildings) to keep objects apart."""

    def __init__(self, size_m: float, cell_m: float = 2.0) -> None:
        self.cell = cell_m
        n = int(math.ceil(size_m / cell_m)) + 1
        self.grid = np.zeros((n, n), np.uint8)

    def line(self, pts: F64, width_m: float) -> None:
        ip = np.round(pts / self.cell * _SCALE).astype(np.int32)
        cv2.polylines(self.grid, [ip], False, 1, max(1, int(round(width_m / self.cell))), cv2.LINE_8, _SHIFT)

    def poly(self, pts: F64) -> None:
        cv2.fillPoly(self.grid, [np.round(pts / self.cell * _SCALE).astype(np.int32)], 1, cv2.LINE_8, _SHIFT)

    def free(self, pts: F64) -> NDArray[np.bool_]:
        ij = np.floor(pts / self.cell).astype(int)
        n = self.grid.shape[0]
        inside = (ij >= 0).all(1) & (ij < n).all(1)
        out = np.ones(len(pts), bool)
        out[inside] = self.grid[ij[inside, 1], ij[inside, 0]] == 0
        return out


def make_layout(size_m: float, seed: int) -> Layout:
    """Draw the vector scene of a ``size_m`` square map (metres, x east, y south from the NW corner)."""
    rng = np.random.default_rng(seed)
    lay = Layout(size_m=size_m, seed=seed, sun_az_deg=float(rng.uniform(120, 240)),
                 sun_elev_deg=float(rng.uniform(35, 60)))
    occ = _Occupancy(size_m)
    # The stages draw from one generator in this order: reordering them changes every map.
    vor, seeds = _parcels(lay, rng, size_m, pad=120.0)
    parcel_land = _land_use(lay, rng)
    lake = _water(lay, rng, occ, size_m)
    _roads(lay, rng, occ, size_m, vor, len(seeds))
    _settlements(lay, rng, occ, parcel_land)
    _trees_by_water(lay, rng, occ, size_m, lake)
    lay.trees = np.vstack([lay.trees, *lay._tree_parts])
    lay._tree_parts.clear()
    return lay


def _parcels(lay: Layout, rng: np.random.Generator, size_m: float, pad: float) -> tuple[Voronoi, F64]:
    """Field parcels into ``lay.parcels``; returns the Voronoi diagram and its seeds (roads follow its edges)."""
    # --- parcels: Voronoi cells of jittered seeds, elongated along a regional direction as in real
    # field systems: isotropic cells in a squeezed space, stretched back (seeds spaced to match) ---
    spacing = 115.0
    a = rng.uniform(0, math.pi)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    k = rng.uniform(1.3, 1.8)
    squeeze = rot @ np.diag([1.0 / k, 1.0]) @ rot.T
    half = 0.5 * size_m + pad
    g = np.arange(-half * k * 1.5, half * k * 1.5, spacing)
    q = np.array([(x, y) for x in g for y in g], float)
    q += rng.uniform(-0.45, 0.45, q.shape) * spacing
    seeds = q @ np.linalg.inv(squeeze).T + size_m / 2
    seeds = seeds[(np.abs(seeds - size_m / 2) < half + spacing).all(1)]
    far = np.array([(-5 * size_m, -5 * size_m), (6 * size_m, -5 * size_m), (-5 * size_m, 6 * size_m),
                    (6 * size_m, 6 * size_m)])
    vor = Voronoi(np.vstack([seeds, far]) @ squeeze.T)
    vor.vertices = vor.vertices @ np.linalg.inv(squeeze).T
    for i in range(len(seeds)):
        reg = vor.regions[vor.point_region[i]]
        if -1 in reg or len(reg) < 3:
            continue
        poly = _clip_box(vor.vertices[reg].astype(float), -pad / 2, size_m + pad / 2)
        if len(poly) >= 3 and _poly_area(poly) > 10:
            lay.parcels.append(poly)
    return vor, seeds


def _land_use(lay: Layout, rng: np.random.Generator) -> list[Land]:
    """Strips, land use and row pattern of every parcel's fields; returns each parcel's main land use."""
    n_par = len(lay.parcels)
    # --- land use per parcel strip ---
    lands = list(_LAND_P)
    probs = np.array([_LAND_P[k] for k in lands])
    probs /= probs.sum()
    lay.strip_theta = np.zeros(n_par)
    lay.strip_bounds = np.full((n_par, MAX_STRIPS - 1), np.inf)
    nf = n_par * MAX_STRIPS
    lay.field_land = np.zeros(nf, np.int64)
    lay.field_rgb = np.zeros((nf, 3), np.float32)
    lay.field_row_theta = np.zeros(nf)
    lay.field_row_m = np.ones(nf)
    lay.field_row_amp = np.zeros(nf)
    lay.field_tram_m = np.zeros(nf)
    parcel_land: list[Land] = []
    for p, poly in enumerate(lay.parcels):
        land_p = lands[int(rng.choice(len(lands), p=probs))]
        parcel_land.append(land_p)
        # strips follow the parcel's longest edge, like real strip farming
        e = np.roll(poly, -1, 0) - poly
        k = int(np.argmax(np.hypot(e[:, 0], e[:, 1])))
        theta = math.atan2(e[k, 1], e[k, 0]) + math.pi / 2
        lay.strip_theta[p] = theta
        u = poly @ np.array([math.cos(theta), math.sin(theta)])
        ns = 1 if land_p in (Land.FOREST, Land.VILLAGE) else int(rng.integers(1, MAX_STRIPS + 1))
        if ns > 1:
            cuts = np.sort(rng.uniform(0.1, 0.9, ns - 1))
            lay.strip_bounds[p, : ns - 1] = u.min() + cuts * (u.max() - u.min())
        row_dir = theta + math.pi / 2 + (rng.normal(0, 0.05) if rng.random() < 0.8 else rng.uniform(0, math.pi))
        for s in range(MAX_STRIPS):
            fid = p * MAX_STRIPS + s
            land = land_p if s == 0 or land_p in (Land.FOREST, Land.VILLAGE) else (
                lands[int(rng.choice(len(lands), p=probs))])
            if land in (Land.FOREST, Land.VILLAGE) and s > 0:
                land = Land.MEADOW
            base, jit = _LAND_RGB[land]
            rgb = np.clip(np.array(base) * (1 + rng.normal(0, jit * 2)) + rng.normal(0, jit * 0.5, 3), 0.03, 0.95)
            lay.field_land[fid] = int(land)
            lay.field_rgb[fid] = rgb
            lay.field_row_theta[fid] = row_dir + (rng.uniform(0, math.pi) if rng.random() < 0.15 else 0.0)
            lay.field_row_m[fid] = {Land.MAIZE: rng.uniform(0.7, 0.8), Land.PLOUGHED: rng.uniform(0.4, 1.8),
                                    Land.MEADOW: rng.uniform(3.0, 6.0)}.get(land, rng.uniform(0.9, 3.0))
            lay.field_row_amp[fid] = {Land.MEADOW: rng.uniform(0.0, 0.06), Land.FOREST: 0.0, Land.VILLAGE: 0.0,
                                      Land.PLOUGHED: rng.uniform(0.12, 0.25)}.get(land, rng.uniform(0.06, 0.2))
            lay.field_tram_m[fid] = rng.choice([18.0, 21.0, 24.0, 28.0]) if land in (
                Land.CROP, Land.RIPE, Land.RAPESEED) and rng.random() < 0.75 else 0.0
    return parcel_land


def _water(lay: Layout, rng: np.random.Generator, occ: _Occupancy, size_m: float) -> F64:
    """A river across the map and a lake; returns the lake's outline."""
    # --- water: a river crossing the map and a lake ---
    river = _meander(rng, size_m, 6.0, 0.05)
    rw = 14 + 6 * np.sin(np.cumsum(np.full(len(river), 0.01)) + rng.uniform(0, 6)) + rng.uniform(0, 6)
    lay.lines.append((LineKind.RIVER, river, rw))
    occ.line(river, float(rw.max()) + 6)
    lc = rng.uniform(0.2, 0.8, 2) * size_m
    ang = np.linspace(0, 2 * math.pi, 90, endpoint=False)
    r0 = rng.uniform(50, 110)
    wob = sum(rng.normal(0, 0.12 / (k + 1)) * np.cos(k * ang + rng.uniform(0, 6)) for k in range(1, 7))
    lake = np.c_[lc[0] + r0 * (1 + wob) * np.cos(ang), lc[1] + 0.7 * r0 * (1 + wob) * np.sin(ang)]
    lay.lakes.append(lake)
    occ.poly(lake)
    return lake


def _roads(lay: Layout, rng: np.random.Generator, occ: _Occupancy, size_m: float, vor: Voronoi, n_seeds: int) -> None:
    """Major roads, a straight one, and minor roads, tracks and margins (with hedgerows) on parcel edges."""
    # --- roads: major curved roads, a straight one, minor roads and tracks on parcel edges ---
    # roads may bridge the water but not run along it: redraw a road that overlaps it for long
    def along_water(pts: F64) -> bool:
        inside = (pts >= 0).all(1) & (pts < size_m).all(1)
        return bool(inside.any() and (~occ.free(pts[inside])).mean() > 0.04)

    for _ in range(2):
        for _try in range(12):
            ctrl = _meander(rng, size_m, 40.0, 0.06)[::3]
            if len(ctrl) >= 3 and not along_water(pts := _catmull(ctrl, 3.0)):
                w = rng.uniform(6.5, 9.0)
                lay.lines.append((LineKind.MAJOR, pts, np.full(len(pts), w)))
                occ.line(pts, w + 4)
                break
    for _try in range(12):
        a0 = rng.uniform(0, math.pi)
        c = rng.uniform(0.3, 0.7, 2) * size_m
        d = np.array([math.cos(a0), math.sin(a0)])
        straight = np.array([c + t * d for t in np.arange(-1.5 * size_m, 1.5 * size_m, 4.0)])
        if not along_water(straight):
            lay.lines.append((LineKind.MAJOR, straight, np.full(len(straight), rng.uniform(6.0, 7.5))))
            occ.line(straight, 10)
            break
    edges: set[tuple[int, int]] = set()
    for (a, b), rv in zip(vor.ridge_points, vor.ridge_vertices, strict=True):
        if -1 in rv or a >= n_seeds or b >= n_seeds:
            continue
        edges.add((rv[0], rv[1]))
    for v0, v1 in sorted(edges):
        p0, p1 = vor.vertices[v0], vor.vertices[v1]
        n = max(2, int(np.linalg.norm(p1 - p0) / 3))
        pts = np.linspace(p0, p1, n)
        r = rng.random()
        if r < 0.12:
            kind, w = LineKind.MINOR, rng.uniform(4.0, 5.5)
        elif r < 0.32:
            kind, w = LineKind.TRACK, rng.uniform(2.6, 3.4)
        else:
            kind, w = LineKind.MARGIN, rng.uniform(1.0, 3.0)
        # tracks are never ruler-straight
        if kind == LineKind.TRACK:
            nrm = np.array([-(p1 - p0)[1], (p1 - p0)[0]]) / (np.linalg.norm(p1 - p0) + 1e-9)
            pts = pts + nrm * (np.sin(np.linspace(0, math.pi, n)) * rng.normal(0, 3))[:, None]
        lay.lines.append((kind, pts, np.full(n, w)))
        if kind in (LineKind.MINOR, LineKind.TRACK):
            occ.line(pts, w + 2)
        elif rng.random() < 0.35:  # hedgerow on this margin
            k = max(1, int(np.linalg.norm(p1 - p0) / rng.uniform(4, 7)))
            t = rng.uniform(0, 1, k)[:, None]
            tp = p0 + t * (p1 - p0) + rng.normal(0, 1.0, (k, 2))
            _add_trees(lay, rng, tp, occ, r_range=(2.0, 4.5))


def _settlements(lay: Layout, rng: np.random.Generator, occ: _Occupancy, parcel_land: list[Land]) -> None:
    """Villages, forests, meadow trees and farmsteads on their parcels."""
    # --- villages and farmsteads ---
    for p, land in enumerate(parcel_land):
        poly = lay.parcels[p]
        if land == Land.VILLAGE:
            _village(lay, rng, poly, occ)
        elif land == Land.FOREST:
            _forest(lay, rng, poly, occ)
        elif land == Land.MEADOW and rng.random() < 0.4:
            area = _poly_area(poly)
            k = int(rng.poisson(area / 1500))
            _add_trees(lay, rng, _sample_in(rng, poly, k), occ, r_range=(2.5, 6.0))
        if land in (Land.CROP, Land.MEADOW, Land.PLOUGHED) and rng.random() < 0.12:
            _farmstead(lay, rng, poly, occ)


def _trees_by_water(lay: Layout, rng: np.random.Generator, occ: _Occupancy, size_m: float, lake: F64) -> None:
    """Riparian trees along the river and the lake shore, and a few solitary trees anywhere."""
    # riparian trees along the river and the lake shore
    for kind, pts, rw in lay.lines:
        if kind != LineKind.RIVER:
            continue
        dirs = np.gradient(pts, axis=0)
        nrm = np.c_[-dirs[:, 1], dirs[:, 0]] / (np.linalg.norm(dirs, axis=1, keepdims=True) + 1e-9)
        for side in (-1, 1):
            sel = rng.random(len(pts)) < 0.45
            tp = pts[sel] + side * nrm[sel] * (rw[sel, None] / 2 + rng.uniform(2, 7, (sel.sum(), 1)))
            _add_trees(lay, rng, tp, None, r_range=(2.5, 5.5))
    shore = lake * 1.0
    cen = lake.mean(0)
    for sc in (1.08, 1.16):
        tp = cen + (shore - cen) * sc + rng.normal(0, 2, shore.shape)
        _add_trees(lay, rng, tp[rng.random(len(tp)) < 0.5], None, r_range=(2.5, 5.0))
    # a few solitary trees anywhere
    _add_trees(lay, rng, rng.uniform(0, size_m, (int(size_m * size_m / 20000), 2)), occ, r_range=(2.5, 6.0))


def _sample_in(rng: np.random.Generator, poly: F64, k: int) -> F64:
    lo, hi = poly.min(0), poly.max(0)
    if k <= 0:
        return np.zeros((0, 2))
    frac = _poly_area(poly) / max(1e-6, float(np.prod(hi - lo)))
    cand = rng.uniform(lo, hi, (int(k / max(frac, 0.05)) + 8, 2))
    cand = cand[MplPath(poly).contains_points(cand)]
    return cand[:k]


def _add_trees(lay: Layout, rng: np.random.Generator, pts: F64, occ: _Occupancy | None,
               r_range: tuple[float, float]) -> None:
    if len(pts) == 0:
        return
    if occ is not None:
        pts = pts[occ.free(pts)]
    n = len(pts)
    r = rng.uniform(*r_range, n)
    h = r * rng.uniform(2.0, 3.2, n)
    shade = rng.normal(0, 1, n)
    hue = rng.normal(0, 1, n)
    lay._tree_parts.append(np.c_[pts, r, h, shade, hue])


def _forest(lay: Layout, rng: np.random.Generator, poly: F64, occ: _Occupancy) -> None:
    area = _poly_area(poly)
    # clearings and density vary so every part of a forest differs
    pts = _sample_in(rng, poly, int(area / rng.uniform(14, 26)))
    if len(pts) == 0:
        return
    keep = value_noise(pts[:, 0], np.zeros(1), 60.0, lay.seed + 7)[0] > -0.7
    keep &= value_noise(np.zeros(1), pts[:, 1], 45.0, lay.seed + 8)[:, 0] > -0.8
    conifer = rng.random() < 0.4
    _add_trees(lay, rng, pts[keep], occ, r_range=(1.6, 3.2) if conifer else (2.5, 5.5))


def _village(lay: Layout, rng: np.random.Generator, poly: F64, occ: _Occupancy) -> None:
    cen = poly.mean(0)
    theta = rng.uniform(0, math.pi)
    d = np.array([math.cos(theta), math.sin(theta)])
    n = np.array([-d[1], d[0]])
    ext = float(np.max(np.linalg.norm(poly - cen, axis=1)))
    path = MplPath(poly)
    block = rng.uniform(48, 62)
    for off in np.arange(-ext, ext, block):
        t = np.arange(-ext, ext, 2.0)
        line = cen + off * n + t[:, None] * d
        inside = path.contains_points(line)
        if inside.sum() < 10:
            continue
        idx = np.flatnonzero(inside)
        street = line[idx[0]: idx[-1] + 1]
        lay.lines.append((LineKind.STREET, street, np.full(len(street), rng.uniform(4.5, 6.0))))
        occ.line(street, 6)
        # houses on both sides of the street
        for side in (-1, 1):
            s = float(t[idx[0]]) + rng.uniform(4, 12)
            while s < float(t[idx[-1]]) - 6:
                length, width = rng.uniform(9, 15), rng.uniform(7.5, 11)
                setback = rng.uniform(3.5, 8) + width / 2 + 3
                c = cen + off * n + s * d + side * setback * n
                rect = _rect(c, theta + rng.normal(0, 0.03) + (math.pi / 2 if rng.random() < 0.25 else 0),
                             length, width)
                if path.contains_points(rect).all() and occ.free(rect).all() and occ.free(c[None])[0]:
                    lay.buildings.append((rect, float(rng.uniform(5, 9)), int(rng.integers(len(_ROOF_RGB))),
                                          rng.random() < 0.85))
                    occ.poly(rect)
                    # garden trees behind the house
                    if rng.random() < 0.6:
                        gt = c + side * n * rng.uniform(10, 18) + d * rng.normal(0, 4, (int(rng.integers(1, 4)), 1))
                        _add_trees(lay, rng, gt, occ, r_range=(1.8, 4.0))
                s += length + rng.uniform(6, 16)


def _farmstead(lay: Layout, rng: np.random.Generator, poly: F64, occ: _Occupancy) -> None:
    c = _sample_in(rng, poly, 1)
    if len(c) == 0:
        return
    c0 = c[0]
    theta = rng.uniform(0, math.pi)
    yard = _rect(c0, theta, rng.uniform(45, 70), rng.uniform(35, 55))
    if not MplPath(poly).contains_points(yard).all() or not occ.free(yard).all():
        return
    lay.yards.append(yard)
    d = np.array([math.cos(theta), math.sin(theta)])
    n = np.array([-d[1], d[0]])
    for k in range(int(rng.integers(2, 5))):
        bc = c0 + d * rng.uniform(-15, 15) + n * rng.uniform(-12, 12)
        rect = _rect(bc, theta + (math.pi / 2 if k % 2 else 0), rng.uniform(14, 32), rng.uniform(9, 16))
        if occ.free(rect).all():
            lay.buildings.append((rect, float(rng.uniform(5, 10)), int(rng.choice([2, 4, 4, 0])),
                                  rng.random() < 0.6))
            occ.poly(rect)
    occ.poly(yard)


# ------------------------------------------------------------------------------------------------
# rendering
# ------------------------------------------------------------------------------------------------
def _to_px(pts: F64, x0: float, y0: float, gsd: float) -> NDArray[np.int32]:
    """Metres -> fixed-point block pixel coordinates for cv2 (pixel centres at integer + 0.5 m/gsd)."""
    return np.round(((pts - (x0, y0)) / gsd - 0.5) * _SCALE).astype(np.int32)


def _bbox_hit(pts: F64, pad: float, x0: float, y0: float, x1: float, y1: float) -> bool:
    lo, hi = pts.min(0) - pad, pts.max(0) + pad
    return bool(lo[0] < x1 and hi[0] > x0 and lo[1] < y1 and hi[1] > y0)


@dataclass(frozen=True)
class _Window:
    """The block of map rendered at once: the requested window plus a margin, in metres and pixels."""

    gsd: float
    x0: float
    y0: float
    x1: float
    y1: float
    xs: F64  # pixel-centre eastings (metres from the map's west edge)
    ys: F64  # pixel-centre southings
    salt: int  # noise seed of the layout

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.ys), len(self.xs)


def render_window(lay: Layout, gsd: float, col0: int, row0: int, width: int, height: int) -> NDArray[np.uint8]:
    """Pixels ``[row0:row0+height, col0:col0+width]`` of the map at ``gsd`` as RGB uint8."""
    margin = int(math.ceil(40.0 / gsd))  # covers the largest shadow / crown spilling into the window
    W, H = width + 2 * margin, height + 2 * margin
    x0, y0 = (col0 - margin) * gsd, (row0 - margin) * gsd
    x1, y1 = x0 + W * gsd, y0 + H * gsd
    xs = x0 + (np.arange(W) + 0.5) * gsd
    ys = y0 + (np.arange(H) + 0.5) * gsd
    win = _Window(gsd, x0, y0, x1, y1, xs, ys, lay.seed * 1000)
    fid = _field_ids(lay, win)
    img = _fields(lay, win, fid)
    img, water = _water_and_lines(lay, win, img)
    img, tr, bsel = _shadows(lay, win, img, water)
    sun_az = math.radians(lay.sun_az_deg)
    light = np.array([math.sin(sun_az), -math.cos(sun_az)])  # toward the sun in map x/y
    _buildings(win, img, bsel, light)
    _crowns(win, img, tr, light)
    out = _finish(win, img, water)
    return out[margin: margin + height, margin: margin + width]


def _field_ids(lay: Layout, win: _Window) -> NDArray[np.int64]:
    """Field id (parcel * MAX_STRIPS + strip) of every pixel."""
    gsd, x0, y0, x1, y1, xs, ys, salt = win.gsd, win.x0, win.y0, win.x1, win.y1, win.xs, win.ys, win.salt
    H, W = win.shape
    # --- parcels and strips -> field id per pixel ---
    plabel = np.full((H, W), -1, np.int32)
    for p, poly in enumerate(lay.parcels):
        if _bbox_hit(poly, 1.0, x0, y0, x1, y1):
            cv2.fillPoly(plabel, [_to_px(poly, x0, y0, gsd)], p, cv2.LINE_8, _SHIFT)
    plabel = np.maximum(plabel, 0)
    th = lay.strip_theta[plabel]
    # boundaries warp gently so strips are not ruler-straight
    warp = 3.0 * value_noise(xs, ys, 70.0, salt + 1) + 1.0 * value_noise(xs, ys, 12.0, salt + 14)
    u = xs[None, :] * np.cos(th) + ys[:, None] * np.sin(th) + warp
    strip = (u[..., None] > lay.strip_bounds[plabel]).sum(-1)
    fid = plabel * MAX_STRIPS + strip
    del u, th, strip
    return np.asarray(fid, np.int64)


def _fields(lay: Layout, win: _Window, fid: NDArray[np.int64]) -> F32:
    """The fields' colour with rows, tramlines, vigour, patches and hue drift, (H, W, 3) float32."""
    gsd, xs, ys, salt = win.gsd, win.xs, win.ys, win.salt
    land = lay.field_land[fid]
    img = lay.field_rgb[fid].copy()  # (H, W, 3) float32
    # rows: a band-limited sinusoid (box-filter attenuation sinc(gsd/period) removes moire)
    rt = lay.field_row_theta[fid]
    rm = lay.field_row_m[fid]
    wob = 0.6 * value_noise(xs, ys, 25.0, salt + 2)
    v = xs[None, :] * np.cos(rt) + ys[:, None] * np.sin(rt) + wob
    att = np.abs(np.sinc(gsd / rm)).astype(np.float32)
    amp = (lay.field_row_amp[fid] * att).astype(np.float32)
    rows = np.cos(2 * np.pi * v / rm).astype(np.float32)
    # vigour of the crop varies within a field (soil, water), so rows fade in and out
    vig = fbm(xs, ys, (40.0, 15.0, 6.0), salt + 3)
    # patches (wet hollows, thin stands, weeds) break up large uniform fields
    patch = np.clip((fbm(xs, ys, (90.0, 35.0, 12.0), salt + 15) - 0.6) * 2.5, 0, 1)
    shade = 1 + amp * rows * (0.8 + 0.3 * vig) * (1 - 0.6 * patch) + 0.09 * vig - 0.16 * patch
    tram = lay.field_tram_m[fid]
    has_tram = tram > 0
    if has_tram.any():
        w = np.where(has_tram, tram, 1.0)
        q = (xs[None, :] * np.cos(rt + np.pi / 2) + ys[:, None] * np.sin(rt + np.pi / 2))
        q = np.mod(q + 1000 * w, w)
        # a pair of wheel tracks 1.8 m apart, ~0.5 m wide
        dd = np.minimum(np.abs(q - w / 2 + 0.9), np.abs(q - w / 2 - 0.9))
        tline = np.clip(1 - dd / max(0.35, gsd * 0.8), 0, 1).astype(np.float32) * has_tram
        img = img * (1 - 0.25 * tline[..., None]) + 0.25 * tline[..., None] * np.array(_DIRT, np.float32)
        del q, dd, tline, w
    del v, rows, rt, rm, att, amp, tram, has_tram
    # meadows and forest floor are blotchy rather than striped
    blot = fbm(xs, ys, (12.0, 5.0, 2.0), salt + 4)
    is_grass = (land == Land.MEADOW) | (land == Land.VILLAGE) | (land == Land.FOREST)
    shade = shade + is_grass * 0.08 * blot
    # bare soil shows wet and dry patches
    is_soil = (land == Land.PLOUGHED) | (land == Land.YARD)
    shade = shade + is_soil * 0.10 * fbm(xs, ys, (30.0, 8.0), salt + 5)
    img *= shade[..., None]
    # hue drift within fields: greener/yellower patches
    hue = fbm(xs, ys, (55.0, 20.0), salt + 6)
    img[..., 0] *= 1 + 0.06 * hue
    img[..., 2] *= 1 - 0.05 * hue
    del shade, blot, is_grass, is_soil, hue
    return img


def _water_and_lines(lay: Layout, win: _Window, img: F32) -> tuple[F32, F32]:
    """Yards, lakes, rivers, tracks and roads drawn over ``img``; returns it and the water mask."""
    gsd, x0, y0, x1, y1, xs, ys, salt = win.gsd, win.x0, win.y0, win.x1, win.y1, win.xs, win.ys, win.salt
    H, W = win.shape
    # --- yards, lakes, lines ---
    for yard in lay.yards:
        if _bbox_hit(yard, 0, x0, y0, x1, y1):
            cv2.fillPoly(img, [_to_px(yard, x0, y0, gsd)], _LAND_RGB[Land.YARD][0], cv2.LINE_8, _SHIFT)
    water = np.zeros((H, W), np.float32)
    for lake in lay.lakes:
        if _bbox_hit(lake, 10, x0, y0, x1, y1):
            cv2.fillPoly(img, [_to_px(_grow(lake, 4.0), x0, y0, gsd)], (0.40, 0.40, 0.30), cv2.LINE_8, _SHIFT)
            cv2.fillPoly(water, [_to_px(lake, x0, y0, gsd)], 1.0, cv2.LINE_8, _SHIFT)
    marks = np.zeros((H, W), np.float32)

    def draw(kinds: tuple[LineKind, ...]) -> None:
        for kind in kinds:
            for k2, pts, wid in lay.lines:
                if k2 == kind and _bbox_hit(pts, float(wid.max()) + 5, x0, y0, x1, y1):
                    _draw_line(img, water, marks, kind, pts, wid, x0, y0, gsd)

    draw((LineKind.MARGIN, LineKind.RIVER, LineKind.TRACK))
    if water.any():
        wrgb = np.array(_WATER, np.float32) * (1 + 0.10 * fbm(xs, ys, (80.0, 25.0), salt + 9))[..., None]
        wrgb[..., 1] += 0.02 * value_noise(xs, ys, 150.0, salt + 10)
        img = img * (1 - water[..., None]) + wrgb * water[..., None]
    # paved roads after the water: where they cross it they are bridges
    draw((LineKind.STREET, LineKind.MINOR, LineKind.MAJOR))
    bridge = np.zeros((H, W), np.float32)
    for k2, pts, wid in lay.lines:
        if k2 in (LineKind.STREET, LineKind.MINOR, LineKind.MAJOR) and _bbox_hit(pts, 20, x0, y0, x1, y1):
            cv2.polylines(bridge, [_to_px(pts, x0, y0, gsd)], False, 1.0, max(1, int(round((float(wid[0]) + 2) / gsd))),
                          cv2.LINE_8, _SHIFT)
    water = water * (1 - bridge)  # no water texture or shadow damping on bridges
    img = img * (1 - marks[..., None]) + np.array(_MARKING, np.float32) * marks[..., None]
    return img, water


def _shadows(lay: Layout, win: _Window, img: F32, water: F32) -> tuple[F32, F64, list[Any]]:
    """Tree and building shadows darken ``img``; returns it, the trees and the buildings in the window."""
    gsd, x0, y0, x1, y1 = win.gsd, win.x0, win.y0, win.x1, win.y1
    H, W = win.shape
    # --- shadows (trees and buildings), then buildings and crowns on top ---
    sun_az, sun_el = math.radians(lay.sun_az_deg), math.radians(lay.sun_elev_deg)
    sdir = np.array([-math.sin(sun_az), math.cos(sun_az)])  # shadow direction, map x east / y south
    slen = 1.0 / math.tan(sun_el)
    shadow: F32 = np.zeros((H, W), np.float32)
    trees = lay.trees
    tpad = 40.0
    sel = ((trees[:, 0] > x0 - tpad) & (trees[:, 0] < x1 + tpad) & (trees[:, 1] > y0 - tpad)
           & (trees[:, 1] < y1 + tpad))
    tr = trees[sel]
    bsel = [b for b in lay.buildings if _bbox_hit(b[0], 30, x0, y0, x1, y1)]
    for rect, hgt, _, _ in bsel:
        hull = cv2.convexHull(np.vstack([rect, rect + sdir * hgt * slen]).astype(np.float32))[:, 0, :]
        cv2.fillPoly(shadow, [_to_px(hull.astype(float), x0, y0, gsd)], 1.0, cv2.LINE_8, _SHIFT)
    for x, y, r, h, _, _ in tr:
        # the crown's shadow runs from the foot of the tree to the crown's projected top
        seg = np.array([[x, y], [x, y]]) + np.outer([0.2, 0.7], sdir * h * slen)
        cv2.polylines(shadow, [_to_px(seg, x0, y0, gsd)], False, 1.0, max(1, int(1.7 * r / gsd)), cv2.LINE_8, _SHIFT)
    shadow = cv2.GaussianBlur(shadow, (0, 0), max(0.6, 0.5 / gsd))
    img *= (1 - 0.55 * shadow * (1 - 0.4 * water))[..., None]
    del shadow
    return img, tr, bsel


def _buildings(win: _Window, img: F32, bsel: list[Any], light: F64) -> None:
    """Roofs into ``img``: gables lit on the sun's side, flat roofs with a parapet line."""
    gsd, x0, y0 = win.gsd, win.x0, win.y0
    for rect, _, roof, gable in bsel:
        col = _ROOF_RGB[roof]
        px = _to_px(rect, x0, y0, gsd)
        if gable:
            # ridge along the long side; the half facing the sun is brighter
            e01, e12 = rect[1] - rect[0], rect[2] - rect[1]
            if np.linalg.norm(e01) >= np.linalg.norm(e12):
                a, b, c, d = rect
            else:
                a, b, c, d = rect[1], rect[2], rect[3], rect[0]
            m1, m2 = (a + d) / 2, (b + c) / 2
            half1, half2 = np.array([a, b, m2, m1]), np.array([m1, m2, c, d])
            facing = float(np.dot(((a + b) / 2 - (m1 + m2) / 2), light)) > 0
            for half, lit in ((half1, facing), (half2, not facing)):
                cv2.fillPoly(img, [_to_px(half, x0, y0, gsd)], tuple(float(v) for v in col * (1.18 if lit else 0.78)),
                             cv2.LINE_8, _SHIFT)
            cv2.polylines(img, [_to_px(np.array([m1, m2]), x0, y0, gsd)], False,
                          tuple(float(v) for v in col * 0.6), 1, cv2.LINE_8, _SHIFT)
        else:
            cv2.fillPoly(img, [px], tuple(float(v) for v in col), cv2.LINE_8, _SHIFT)
            inner = (rect - rect.mean(0)) * 0.85 + rect.mean(0)
            cv2.polylines(img, [_to_px(inner, x0, y0, gsd)], True, tuple(float(v) for v in col * 0.85), 1,
                          cv2.LINE_8, _SHIFT)


def _crowns(win: _Window, img: F32, tr: F64, light: F64) -> None:
    """Tree crowns into ``img``."""
    gsd, x0, y0 = win.gsd, win.x0, win.y0
    # crowns: dark rim, body, and a highlight offset toward the sun
    base = np.array([0.12, 0.21, 0.09], np.float32)
    for x, y, r, _, shade_v, hue_v in tr:
        col = base * (1 + 0.18 * shade_v)
        col = col + np.array([0.02, 0.015, -0.005], np.float32) * hue_v
        for frac, gain, off in ((1.0, 0.8, 0.0), (0.72, 1.05, 0.18), (0.38, 1.35, 0.38)):
            c = np.array([x, y]) + light * r * off
            cc = _to_px(c[None], x0, y0, gsd)[0]
            rr = max(1, int(r * frac / gsd * _SCALE))
            cv2.circle(img, (int(cc[0]), int(cc[1])), rr, tuple(float(v) for v in col * gain), -1, cv2.LINE_8, _SHIFT)


def _finish(win: _Window, img: F32, water: F32) -> NDArray[np.uint8]:
    """Texture, grain and haze over the whole block, then gamma to uint8."""
    gsd, xs, ys, salt = win.gsd, win.xs, win.ys, win.salt
    # --- multi-scale texture everywhere; water stays smooth ---
    tex = 0.05 * fbm(xs, ys, (300.0, 120.0), salt + 11) + 0.05 * fbm(xs, ys, (4.0, 2.0, 1.0), salt + 12)
    grain = 0.035 * pixel_noise(xs, ys, gsd, salt + 13)
    img *= (1 + (tex + grain) * (1 - 0.7 * water))[..., None]
    # atmospheric haze lifts the shadows a little like in real aerial imagery
    lum = img @ np.array([0.3, 0.55, 0.15], np.float32)
    img = 0.75 * img + 0.25 * lum[..., None]
    img = 0.93 * img + 0.04 * np.array([0.55, 0.6, 0.68], np.float32)
    out = np.clip(np.power(np.clip(img, 0, 1), 1 / 1.15) * 255 + 0.5, 0, 255).astype(np.uint8)
    return out


def _grow(poly: F64, d: float) -> F64:
    c = poly.mean(0)
    v = poly - c
    n = np.linalg.norm(v, axis=1, keepdims=True) + 1e-9
    return c + v * (n + d) / n


def _draw_line(img: F32, water: F32, marks: F32, kind: LineKind, pts: F64, wid: F64, x0: float, y0: float,
               gsd: float) -> None:
    ip = _to_px(pts, x0, y0, gsd)

    def thick(w_m: float) -> int:
        return max(1, int(round(w_m / gsd)))

    if kind == LineKind.RIVER:
        # per-segment width; a muddy bank first
        for i in range(len(pts) - 1):
            seg = ip[i: i + 2]
            cv2.polylines(img, [seg], False, (0.38, 0.38, 0.28), thick(float(wid[i]) + 5), cv2.LINE_8, _SHIFT)
        for i in range(len(pts) - 1):
            cv2.polylines(water, [ip[i: i + 2]], False, 1.0, thick(float(wid[i])), cv2.LINE_8, _SHIFT)
        return
    w = float(wid[0])
    if kind == LineKind.MARGIN:
        cv2.polylines(img, [ip], False, (0.40, 0.47, 0.27), thick(w), cv2.LINE_8, _SHIFT)
    elif kind == LineKind.TRACK:
        cv2.polylines(img, [ip], False, _DIRT, thick(w), cv2.LINE_8, _SHIFT)
        cv2.polylines(img, [ip], False, (0.43, 0.47, 0.30), thick(0.8), cv2.LINE_8, _SHIFT)
    else:
        shoulder = 1.2 if kind == LineKind.MAJOR else 0.6
        cv2.polylines(img, [ip], False, (0.52, 0.50, 0.44), thick(w + 2 * shoulder), cv2.LINE_8, _SHIFT)
        tone = 0.92 if kind == LineKind.STREET else 1.0
        cv2.polylines(img, [ip], False, tuple(c * tone for c in _ASPHALT), thick(w), cv2.LINE_8, _SHIFT)
        if kind == LineKind.MAJOR:
            # wheel-worn lanes slightly darker, white edge lines and a dashed centre line
            d = np.gradient(pts, axis=0)
            nrm = np.c_[-d[:, 1], d[:, 0]] / (np.linalg.norm(d, axis=1, keepdims=True) + 1e-9)
            for off in (-w / 4, w / 4):
                cv2.polylines(img, [_to_px(pts + nrm * off, x0, y0, gsd)], False,
                              tuple(c * 0.9 for c in _ASPHALT), thick(1.2), cv2.LINE_8, _SHIFT)
            alpha = min(1.0, 0.15 / gsd * 1.6)
            for off in (-(w / 2 - 0.4), w / 2 - 0.4):
                cv2.polylines(marks, [_to_px(pts + nrm * off, x0, y0, gsd)], False, alpha, 1, cv2.LINE_8, _SHIFT)
            s = np.r_[0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
            on = np.mod(s, 12.0) < 4.0
            starts = np.flatnonzero(on & ~np.r_[False, on[:-1]])
            for a in starts:
                b = a
                while b + 1 < len(on) and on[b + 1]:
                    b += 1
                if b > a:
                    cv2.polylines(marks, [ip[a: b + 1]], False, alpha, 1, cv2.LINE_8, _SHIFT)


# ------------------------------------------------------------------------------------------------
# GeoTIFF output
# ------------------------------------------------------------------------------------------------
def check_conf(conf: SynthMapConf) -> None:
    from pyproj import CRS

    from runtime.geo import is_metric_projected

    if conf.size_m <= 0:
        raise ConfigError("--size-m", f"must be positive, got {conf.size_m}")
    if not 0.05 <= conf.gsd <= 10:
        raise ConfigError("--gsd", f"must be between 0.05 and 10 m/px, got {conf.gsd}")
    if conf.size_m / conf.gsd < 64:
        raise ConfigError("--size-m", f"{conf.size_m} m at {conf.gsd} m/px is under 64 px", hint="use a larger map")
    try:
        crs = CRS.from_epsg(conf.epsg)
    except Exception as exc:  # pyproj raises CRSError with a long message
        raise ConfigError("--epsg", f"unknown EPSG code {conf.epsg}") from exc
    if not is_metric_projected(crs):
        raise ConfigError("--epsg", f"EPSG:{conf.epsg} is not a metric projected CRS",
                          hint="use a UTM zone such as 32633")


def run(conf: SynthMapConf, out: Path) -> Path:
    """Write the map as a tiled RGB GeoTIFF with overviews; the resolved config is stored as a tag."""
    import rasterio
    from affine import Affine
    from rasterio.enums import Resampling

    check_conf(conf)
    out = Path(out)
    if not out.parent.is_dir():
        raise OutputError(out, "the parent directory does not exist")
    n = int(round(conf.size_m / conf.gsd))
    lay = make_layout(n * conf.gsd, conf.seed)
    profile = dict(
        driver="GTiff", width=n, height=n, count=3, dtype="uint8", crs=f"EPSG:{conf.epsg}",
        transform=Affine(conf.gsd, 0.0, conf.origin[0], 0.0, -conf.gsd, conf.origin[1]),
        tiled=True, blockxsize=conf.tile_px, blockysize=conf.tile_px, compress=conf.compress,
        photometric="RGB", interleave="pixel", BIGTIFF="IF_SAFER",
    )
    tmp = out.with_name(out.name + ".partial")
    try:
        with rasterio.open(tmp, "w", **profile) as dst:
            b = conf.block_px - conf.block_px % conf.tile_px if conf.block_px >= conf.tile_px else conf.tile_px
            for r0 in range(0, n, b):
                for c0 in range(0, n, b):
                    h, w = min(b, n - r0), min(b, n - c0)
                    block = render_window(lay, conf.gsd, c0, r0, w, h)
                    dst.write(np.moveaxis(block, 2, 0), window=rasterio.windows.Window(c0, r0, w, h))
            dst.update_tags(FOUNDLOC_SYNTHMAP=json.dumps(to_dict(conf)), TIFFTAG_SOFTWARE="foundloc mapbuild synth-map")
            factors = [f for f in (2, 4, 8, 16, 32, 64) if n // f >= 64]
            if factors:
                dst.build_overviews(factors, Resampling.average)
                dst.update_tags(ns="rio_overview", resampling="average")
        tmp.replace(out)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise OutputError(out, f"cannot write: {exc}") from exc
    return out


def conf_from_tags(tags: dict[str, str]) -> SynthMapConf | None:
    """The config a map was generated with, from its GeoTIFF tags (None for other GeoTIFFs)."""
    raw = tags.get("FOUNDLOC_SYNTHMAP")
    if raw is None:
        return None
    d = json.loads(raw)
    d["origin"] = tuple(d["origin"])
    return SynthMapConf(**{k: v for k, v in d.items() if k in {f.name for f in dataclasses.fields(SynthMapConf)}})


def water_mask(lay: Layout, gsd: float, col0: int, row0: int, width: int, height: int) -> NDArray[np.bool_]:
    """Where the window of :func:`render_window` shows open water (the lake and the river)."""
    x0, y0 = col0 * gsd, row0 * gsd
    water = np.zeros((height, width), np.uint8)
    for lake in lay.lakes:
        cv2.fillPoly(water, [_to_px(lake, x0, y0, gsd)], 1, cv2.LINE_8, _SHIFT)
    for kind, pts, wid in lay.lines:
        if kind == LineKind.RIVER:
            ip = _to_px(pts, x0, y0, gsd)
            for i in range(len(pts) - 1):
                cv2.polylines(water, [ip[i: i + 2]], False, 1, max(1, int(round(float(wid[i]) / gsd))),
                              cv2.LINE_8, _SHIFT)
    return water.astype(bool)
