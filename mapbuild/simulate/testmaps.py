"""Small generated GeoTIFFs for tests and benchmarks of the simulator (real GeoTIFFs via rasterio).

Not a realistic map generator (that is :mod:`mapbuild.synthmap`): a textured patchwork of fields, trees and
roads, enough for geometry, sensor and speed tests.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from mapbuild.simulate.appearance import noise_field
from runtime.geo import from_lonlat, utm_epsg


def textured_rgb(h: int, w: int, gsd_m: float, seed: int = 0) -> NDArray[np.uint8]:
    rng = np.random.default_rng(seed)
    fields = noise_field((h, w), 60.0 / gsd_m, rng, octaves=2)
    trees = noise_field((h, w), 15.0 / gsd_m, rng)
    fine = noise_field((h, w), 1.5 / gsd_m, rng, octaves=2)
    img = np.zeros((h, w, 3), np.float32)
    palette = np.array([[0.42, 0.52, 0.25], [0.60, 0.55, 0.35], [0.35, 0.45, 0.20], [0.55, 0.50, 0.42]], np.float32)
    cls = np.clip(((fields + 2.0) / 4.0 * len(palette)).astype(int), 0, len(palette) - 1)
    img[:] = palette[cls]
    tree = (trees > 1.0)[..., None]
    img = np.where(tree, np.array([0.16, 0.26, 0.12], np.float32), img)
    img *= (1.0 + 0.12 * fine)[..., None]
    layer = np.zeros((h, w), np.uint8)
    for _ in range(max(2, int(w * gsd_m / 150))):
        p0 = (int(rng.uniform(0, w)), 0)
        p1 = (int(rng.uniform(0, w)), h - 1)
        cv2.line(layer, p0, p1, 1, max(1, int(6 / gsd_m)))
        q0 = (0, int(rng.uniform(0, h)))
        q1 = (w - 1, int(rng.uniform(0, h)))
        cv2.line(layer, q0, q1, 1, max(1, int(5 / gsd_m)))
    for _ in range(int(w * h * gsd_m**2 / 4000)):
        c = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
        s = int(rng.uniform(6, 16) / gsd_m)
        cv2.rectangle(layer, c, (c[0] + s, c[1] + s), 2, -1)
    img = np.where((layer == 1)[..., None], np.array([0.45, 0.45, 0.47], np.float32), img)
    img = np.where((layer == 2)[..., None], np.array([0.65, 0.35, 0.30], np.float32), img)
    return np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)


def write_geotiff(path: str | Path, rgb: NDArray[np.uint8], gsd_m: float, *, lat: float = 46.5, lon: float = 7.4,
                  epsg: int | None = None, alpha: NDArray[np.bool_] | None = None) -> Path:
    """Write an RGB(A) GeoTIFF with its centre at (lat, lon) in a UTM CRS, north-up at ``gsd_m``."""
    import rasterio
    from affine import Affine
    from pyproj import CRS

    path = Path(path)
    h, w = rgb.shape[:2]
    epsg = epsg or utm_epsg(lon, lat)
    cx, cy = from_lonlat(CRS.from_epsg(epsg), [lon], [lat])
    tf = Affine(gsd_m, 0.0, float(cx[0]) - w * gsd_m / 2, 0.0, -gsd_m, float(cy[0]) + h * gsd_m / 2)
    count = 4 if alpha is not None else 3
    with rasterio.open(path, "w", driver="GTiff", width=w, height=h, count=count, dtype="uint8",
                       crs=f"EPSG:{epsg}", transform=tf) as ds:
        for i in range(3):
            ds.write(rgb[..., i], i + 1)
        if alpha is not None:
            ds.write((alpha * 255).astype(np.uint8), 4)
            ds.colorinterp = [rasterio.enums.ColorInterp.red, rasterio.enums.ColorInterp.green,
                              rasterio.enums.ColorInterp.blue, rasterio.enums.ColorInterp.alpha]
    return path


def make_test_map(path: str | Path, size_m: float = 1200.0, gsd_m: float = 0.5, seed: int = 0, **kw: float) -> Path:
    n = int(round(size_m / gsd_m))
    return write_geotiff(path, textured_rgb(n, n, gsd_m, seed), gsd_m, **kw)  # type: ignore[arg-type]


# --- hard ground for trackers and place recognition -----------------------------------------------------------
def canopy_rgb(h: int, w: int, gsd_m: float, seed: int = 0, crown_m: float = 5.0) -> NDArray[np.uint8]:
    """Closed forest canopy seen from above: touching tree crowns about ``crown_m`` across (domes lit from
    one side, dark gaps between), in low-contrast greens that change slowly over 100 m-size stands, with a
    few tracks and clearings. Self-similar at the scale of a frame: what a feature tracker and a place
    recogniser find hardest on land."""
    rng = np.random.default_rng(seed)
    cell = crown_m / gsd_m
    gh, gw = int(math.ceil(h / cell)) + 3, int(math.ceil(w / cell)) + 3
    jit = rng.uniform(0.1, 0.9, (gh, gw, 2))
    rad = rng.uniform(0.5, 0.8, (gh, gw)) * cell
    tone = rng.standard_normal((gh, gw)).astype(np.float32)
    height = np.full((h, w), -1.0, np.float32)
    crown_tone = np.zeros((h, w), np.float32)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    iy0, ix0 = np.floor(ys / cell).astype(np.int64), np.floor(xs / cell).astype(np.int64)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            iy, ix = iy0 + dy + 1, ix0 + dx + 1
            cy = (iy - 1 + jit[iy, ix, 0]) * cell
            cx = (ix - 1 + jit[iy, ix, 1]) * cell
            r = rad[iy, ix]
            hh = 1.0 - ((ys - cy) ** 2 + (xs - cx) ** 2) / (r * r)
            better = hh > height
            height = np.where(better, hh, height)
            crown_tone = np.where(better, tone[iy, ix], crown_tone)
    dome = np.sqrt(np.clip(height, 0.0, 1.0))
    # Sun from the south-west-ish: the lit side of each dome is brighter.
    gy, gx = np.gradient(dome)
    shade = np.clip(0.75 + 3.0 * (0.6 * gx - 0.8 * gy) * cell / 4.0, 0.35, 1.15)
    stands = noise_field((h, w), 120.0 / gsd_m, rng, octaves=2)
    base = np.array([0.19, 0.28, 0.14], np.float32)  # sRGB of sunlit broadleaf canopy in aerial surveys
    tint = np.array([0.02, 0.025, 0.005], np.float32)
    img = base + tint * stands[..., None] + 0.012 * crown_tone[..., None]
    img = img * shade[..., None]
    gap = np.clip(-height * 3.0, 0.0, 1.0)[..., None]
    img = img * (1 - gap) + np.array([0.05, 0.07, 0.04], np.float32) * gap
    img *= (1.0 + 0.05 * noise_field((h, w), 0.8 / gsd_m, rng, octaves=2))[..., None]
    layer = np.zeros((h, w), np.uint8)
    for _ in range(max(1, int(w * gsd_m / 400))):
        pts = np.cumsum(rng.normal(0, 3.0 / gsd_m, (60, 2)), axis=0)
        pts = (pts - pts[0] + [rng.uniform(0, w), 0]).astype(np.int32)
        pts[:, 1] = np.linspace(0, h - 1, len(pts)).astype(np.int32)
        cv2.polylines(layer, [pts.reshape(-1, 1, 2)], False, 1, max(1, int(3.5 / gsd_m)))
    for _ in range(max(1, int(w * h * gsd_m**2 / 1.5e5))):
        c = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
        cv2.ellipse(layer, c, (int(rng.uniform(8, 25) / gsd_m), int(rng.uniform(6, 18) / gsd_m)),
                    float(rng.uniform(0, 180)), 0, 360, 2, -1)
    img = np.where((layer == 1)[..., None], np.array([0.30, 0.27, 0.22], np.float32), img)
    meadow = np.array([0.26, 0.33, 0.16], np.float32) * (1 + 0.08 * noise_field((h, w), 3.0 / gsd_m, rng))[..., None]
    img = np.where((layer == 2)[..., None], meadow, img)
    return np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)


def make_canopy_map(path: str | Path, size_m: float = 800.0, gsd_m: float = 0.5, seed: int = 0,
                    **kw: float) -> Path:
    """A square forest-canopy GeoTIFF (:func:`canopy_rgb`)."""
    n = int(round(size_m / gsd_m))
    return write_geotiff(path, canopy_rgb(n, n, gsd_m, seed), gsd_m, **kw)  # type: ignore[arg-type]


def rescaled_copy(src: str | Path, dst: str | Path, factor: float) -> Path:
    """``src``'s RGB bands (a real orthophoto) as a GeoTIFF whose pixels are ``factor`` times the size on the
    ground, about the same centre and in the same CRS, with the source's no-data mask as alpha. A 5 m/px
    aerial survey at ``factor=0.1`` is a 0.5 m/px map of a place ten times smaller: real texture at the
    scale a drone flies over (its features are ten times smaller than in reality; say so where it is used).
    A 4th band that is not marked alpha (NAIP's near-infrared) is dropped."""
    import rasterio
    from affine import Affine

    if not factor > 0:
        raise ValueError(f"factor must be > 0, not {factor}")
    with rasterio.open(src) as ds:
        bands = [1, 2, 3] if ds.count >= 3 else [1, 1, 1]
        data = ds.read(bands)
        mask = ds.dataset_mask() > 0
        tf, crs, w, h = ds.transform, ds.crs, ds.width, ds.height
    cx, cy = tf @ (w / 2.0, h / 2.0)
    ntf = Affine(tf.a * factor, tf.b * factor, 0.0, tf.d * factor, tf.e * factor, 0.0)
    ox, oy = ntf @ (w / 2.0, h / 2.0)
    ntf = Affine(ntf.a, ntf.b, cx - ox, ntf.d, ntf.e, cy - oy)
    dst = Path(dst)
    with rasterio.open(dst, "w", driver="GTiff", width=w, height=h, count=4, dtype=data.dtype, crs=crs,
                       transform=ntf) as out:
        out.write(data, [1, 2, 3])
        out.write(np.where(mask, np.iinfo(data.dtype).max if data.dtype.kind == "u" else 1, 0).astype(data.dtype), 4)
        out.colorinterp = [rasterio.enums.ColorInterp.red, rasterio.enums.ColorInterp.green,
                           rasterio.enums.ColorInterp.blue, rasterio.enums.ColorInterp.alpha]
        out.update_tags(source=str(Path(src).name), ground_scale_factor=str(factor))
    return dst


def holed_copy(src: str | Path, dst: str | Path, fraction: float = 0.15, blob_m: float = 60.0,
               seed: int = 0) -> Path:
    """``src`` with about ``fraction`` of its valid area made no-data (alpha 0) in soft blobs about
    ``blob_m`` across: a map with holes (cloud masks, missing survey strips) for a pack, while the flight is
    rendered from the complete ``src``."""
    import rasterio

    with rasterio.open(src) as ds:
        bands = [1, 2, 3] if ds.count >= 3 else [1, 1, 1]
        data = ds.read(bands)
        mask = ds.dataset_mask() > 0
        profile = ds.profile.copy()
        gsd = float(math.sqrt(abs(ds.transform.a * ds.transform.e - ds.transform.b * ds.transform.d)))
    rng = np.random.default_rng(seed)
    f = noise_field(mask.shape, blob_m / gsd, rng, octaves=1)
    thr = float(np.quantile(f[mask], 1.0 - fraction)) if mask.any() else math.inf
    keep = mask & (f < thr)
    profile.update(count=4, photometric="RGB", nodata=None)
    profile.pop("nodata", None)
    dst = Path(dst)
    with rasterio.open(dst, "w", **profile) as out:
        out.write(data, [1, 2, 3])
        out.write(np.where(keep, np.iinfo(data.dtype).max if data.dtype.kind == "u" else 1, 0).astype(data.dtype), 4)
        out.colorinterp = [rasterio.enums.ColorInterp.red, rasterio.enums.ColorInterp.green,
                           rasterio.enums.ColorInterp.blue, rasterio.enums.ColorInterp.alpha]
    return dst


def rescaled_copy_upper_left(src: str | Path, dst: str | Path, factor: float) -> Path:
    """:func:`rescaled_copy` keeping ``src``'s upper-left corner instead of its centre: how a survey's
    geotransform is scaled when only the pixel size is changed (origin and CRS kept), so that flights
    rendered from a map scaled that way line up with a pack built from another year scaled the same way."""
    import rasterio
    from affine import Affine

    out = rescaled_copy(src, dst, factor)
    with rasterio.open(src) as ds:
        x0, y0 = ds.transform.c, ds.transform.f
    with rasterio.open(out, "r+") as ds:
        t = ds.transform
        ds.transform = Affine(t.a, t.b, x0, t.d, t.e, y0)
    return out
