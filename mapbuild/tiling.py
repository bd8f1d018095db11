"""The tile stage: cut one or more orthophoto GeoTIFFs into a north-up grid of square tiles in a metric CRS
and write them as a new map pack (layout in :mod:`runtime.pack`).

Geometry. Tiles are cut in the source's CRS when it is projected in metres, otherwise in the UTM zone of
the map's centre, so ``stride``/``footprint`` are true ground metres even for EPSG:4326 or Web Mercator
inputs. The grid's north-west corner (``origin``) is the map's north-west corner rounded outwards to whole
metres; tile (row, col) is centred at ``origin + (footprint/2 + col*stride, -(footprint/2 + row*stride))``
and spans ``footprint`` metres, sampled at ``gsd = footprint / tile_px`` with pixel edges on the tile's
edges (so the tile centre is the corner shared by its four central pixels).

Reading is streamed: each tile (and the preview) is warped on its own through a rasterio ``WarpedVRT``
built for exactly that tile's pixel grid, from the coarsest overview that is still at least as fine as the
tile (GDAL's ``OVERVIEW_LEVEL``), with a kernel resampler that GDAL widens when downsampling (cubic by
default), which is what anti-aliases. GDAL's block cache is capped so memory does not grow with the map.

Mosaics: sources are read in the order given; where several cover a pixel the first valid one wins (as
``rasterio.merge``'s default). Validity comes from the source's alpha band, no-data value or mask band; area
outside every source is invalid. Which bands are colour and which is alpha is read from the GeoTIFF's colour
interpretation and GDAL's mask flags (:func:`band_roles`): a fourth band is alpha only when the file says so,
so a 4-band red/green/blue/near-infrared file (NAIP) is cut from bands 1-3 with band 4 ignored. The bands used
are recorded per source in the manifest (``bands_used``) and shown by ``mapbuild inspect``.
8-bit sources are copied as they are; other types are stretched linearly to 8 bits between the 0.5 and 99.5
percentiles of a decimated read (one range for all three bands, so colours keep their balance), which is
recorded in the stage summary.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import os
import shutil
import threading
import time
import warnings
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pyproj import CRS

from mapbuild.errors import InputError, OutputError
from mapbuild.pack_writer import PackBuilder, output_error_from_oserror
from runtime.config import resolve, to_dict
from runtime.errors import ConfigError
from runtime.geo import WGS84, is_metric_projected, to_lonlat, transformer, utm_epsg
from runtime.pack import format as fmt
from runtime.pack import hashing
from runtime.pack.reader import GridParams, read_manifest


class Resampler(str, enum.Enum):
    """GDAL warp kernels offered for tiles (all are widened by GDAL when downsampling)."""

    CUBIC = "cubic"
    LANCZOS = "lanczos"
    BILINEAR = "bilinear"
    AVERAGE = "average"


@dataclass(frozen=True)
class TileConf:
    stride_m: float = 40.0
    footprint_m: float = 60.0
    tile_px: int = 500
    min_valid: float = 0.8
    thumb_px: int = 128
    resampling: Resampler = Resampler.CUBIC
    preview_max_px: int = 2048
    batch_tiles: int = 16
    gdal_cache_mb: int = 128
    threads: int = 0  # tiles cut at once, each thread with its own GDAL datasets (0: one per CPU, at most 4)


#: Named presets merged over :class:`TileConf`'s defaults. ``paper``: the FoundLoc paper's 40 m / 60 m grid.
PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "paper": {"stride_m": 40.0, "footprint_m": 60.0, "tile_px": 500},
    "quick": {"tile_px": 256, "thumb_px": 64},
}

_OPTION = {
    "stride_m": "--stride",
    "footprint_m": "--footprint",
    "tile_px": "--tile-px",
    "min_valid": "--min-valid",
    "thumb_px": "thumb_px",
    "preview_max_px": "preview_max_px",
    "batch_tiles": "batch_tiles",
    "gdal_cache_mb": "gdal_cache_mb",
    "threads": "threads",
}

MIN_TILE_PX, MAX_TILE_PX = 16, 4096
#: Settings that change how a build runs, not what it makes: ignored when deciding whether a pack is current.
OPERATIONAL = frozenset({"batch_tiles", "gdal_cache_mb", "threads"})


def content_conf(conf_dict: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in conf_dict.items() if k not in OPERATIONAL}


def check_conf(conf: TileConf) -> None:
    """Refuse settings that cannot make a useful pack; the error names the option."""
    for name in ("stride_m", "footprint_m"):
        v = getattr(conf, name)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ConfigError(_OPTION[name], f"must be a positive number of metres, got {v}")
    if not MIN_TILE_PX <= int(conf.tile_px) <= MAX_TILE_PX:
        raise ConfigError(
            "--tile-px", f"{conf.tile_px} is not a sensible tile size", hint=f"use {MIN_TILE_PX}..{MAX_TILE_PX}"
        )
    if not 0.0 <= conf.min_valid <= 1.0:
        raise ConfigError("--min-valid", f"must be a fraction in [0, 1], got {conf.min_valid}")
    if conf.stride_m > 10 * conf.footprint_m:
        raise ConfigError("--stride", f"{conf.stride_m} m leaves huge gaps between {conf.footprint_m} m tiles")
    if conf.thumb_px < 8:
        raise ConfigError("thumb_px", f"must be >= 8, got {conf.thumb_px}")
    for name in ("preview_max_px", "batch_tiles", "gdal_cache_mb"):
        if int(getattr(conf, name)) < 1:
            raise ConfigError(_OPTION[name], "must be >= 1")
    if int(conf.threads) < 0:
        raise ConfigError(_OPTION["threads"], f"must be >= 0 (0: one per CPU), got {conf.threads}")


# --- sources -------------------------------------------------------------------------------------------
class MaskSource(str, enum.Enum):
    """Where a source's validity comes from."""

    ALPHA = "alpha"  # an alpha band (colour interpretation alpha, or GDAL's mask flags name one)
    NODATA = "nodata"  # a no-data value: a pixel is invalid where its colour bands all hold it
    INTERNAL = "internal"  # a per-dataset mask band (.msk / internal TIFF mask)
    NONE = "none"  # every pixel is valid


@dataclass(frozen=True)
class BandRoles:
    rgb: tuple[int, int, int]  # 1-based band indexes used as R, G, B
    alpha: int | None
    mask: MaskSource
    ignored: tuple[int, ...]


def band_roles(interps: Sequence[Any], mask_flags: Sequence[Sequence[Any]], nodata: float | None) -> BandRoles | None:
    """Decide which bands are colour and where validity comes from, from the colour interpretation and
    GDAL's mask flags only (never from the file's name or a band count alone).

    A band is alpha only when its colour interpretation says so, or when GDAL's mask flags of the first band
    say the dataset mask is an alpha band (``per_dataset | alpha``; then the band GDAL marks ``all_valid`` as
    its own mask, the alpha band itself, is it). A fourth band of undefined interpretation, as in NAIP
    (red, green, blue, near-infrared), is therefore colour-free data and ignored, not taken for alpha.
    R, G, B come from their interpretations when all three are present, else from the first three non-alpha
    bands (NAIP tags band 1 "gray" and the rest "undefined"), else the one band is replicated (grey).
    ``None`` when no band is left for colour."""
    from rasterio.enums import ColorInterp, MaskFlags

    n = len(interps)
    alpha = next((i + 1 for i, ci in enumerate(interps) if ci == ColorInterp.alpha), None)
    first = set(mask_flags[0]) if mask_flags else set()
    if alpha is None and {MaskFlags.per_dataset, MaskFlags.alpha} <= first:
        own = [i + 1 for i, f in enumerate(mask_flags) if MaskFlags.all_valid in f and MaskFlags.alpha not in f]
        alpha = own[-1] if own else n
    colour = [i + 1 for i in range(n) if i + 1 != alpha]
    if not colour:
        return None
    by_interp = {ci: i + 1 for i, ci in enumerate(interps)}
    if all(c in by_interp for c in (ColorInterp.red, ColorInterp.green, ColorInterp.blue)):
        rgb = (by_interp[ColorInterp.red], by_interp[ColorInterp.green], by_interp[ColorInterp.blue])
    elif len(colour) >= 3:
        rgb = (colour[0], colour[1], colour[2])
    else:  # grey: replicate the one colour band
        rgb = (colour[0], colour[0], colour[0])
    if alpha is not None:
        mask = MaskSource.ALPHA
    elif nodata is not None or MaskFlags.nodata in first:
        mask = MaskSource.NODATA
    elif MaskFlags.per_dataset in first:
        mask = MaskSource.INTERNAL
    else:
        mask = MaskSource.NONE
    ignored = tuple(b for b in range(1, n + 1) if b not in rgb and b != alpha)
    return BandRoles(rgb=rgb, alpha=alpha, mask=mask, ignored=ignored)


@dataclass(frozen=True)
class SourceInfo:
    path: Path
    crs: CRS
    width: int
    height: int
    transform: tuple[float, float, float, float, float, float]
    dtype: str
    count: int
    rgb: tuple[int, int, int]  # 1-based band indexes used as R, G, B
    alpha: int | None  # 1-based alpha band, if any (see band_roles)
    nodata: float | None
    overviews: tuple[int, ...]
    size: int
    mask: MaskSource = MaskSource.NONE
    ignored: tuple[int, ...] = ()  # 1-based bands neither colour nor mask (e.g. near-infrared)

    def bands_dict(self) -> dict[str, Any]:
        """Which bands the tiler used, as recorded in the manifest and shown by ``mapbuild inspect``."""
        return {
            "rgb": list(self.rgb),
            "alpha": self.alpha,
            "mask": self.mask.value,
            "nodata": self.nodata,
            "ignored": list(self.ignored),
        }

    @property
    def res(self) -> tuple[float, float]:
        return (abs(self.transform[0]), abs(self.transform[4]))

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        a, _, c, _, e, f = self.transform
        xs = (c, c + a * self.width)
        ys = (f, f + e * self.height)
        return (min(xs), min(ys), max(xs), max(ys))


def inspect_source(path: Path) -> SourceInfo:
    """Open ``path`` and check it can be tiled; raises :class:`InputError` naming the file otherwise."""
    import rasterio
    from rasterio.errors import NotGeoreferencedWarning, RasterioIOError

    if not path.exists():
        raise InputError(path, "no such file")
    if path.is_dir():
        raise InputError(path, "is a directory, not a GeoTIFF")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)  # reported below as "has no CRS"
            ds = rasterio.open(path)
    except RasterioIOError:
        raise InputError(path, "not a GeoTIFF (GDAL cannot read it)", hint="give an orthophoto .tif") from None
    with ds:
        if ds.driver not in ("GTiff", "COG"):
            raise InputError(path, f"not a GeoTIFF (it is {ds.driver})", hint="convert it with gdal_translate")
        if ds.crs is None:
            raise InputError(path, "has no CRS", hint="assign one, e.g. gdal_edit.py -a_srs EPSG:32615")
        t = ds.transform
        if t.b != 0.0 or t.d != 0.0:
            raise InputError(
                path,
                "rotated or sheared geotransform is not supported",
                hint="make it north-up first: gdalwarp -t_srs <its CRS> in.tif north_up.tif",
            )
        if t.a <= 0 or t.e >= 0:
            if t.is_identity:
                raise InputError(path, "has no georeferencing (identity geotransform)")
            raise InputError(path, "flipped geotransform is not supported", hint="rewrite it north-up with gdalwarp")
        dtype = ds.dtypes[0]
        if np.dtype(dtype).kind not in "uif":
            raise InputError(path, f"unsupported data type {dtype}")
        roles = band_roles(list(ds.colorinterp), [list(f) for f in ds.mask_flag_enums], ds.nodata)
        if roles is None:
            raise InputError(path, "has no colour band")
        try:
            crs = CRS.from_wkt(ds.crs.to_wkt())
        except Exception:
            raise InputError(path, "CRS cannot be understood by PROJ") from None
        return SourceInfo(
            path=path,
            crs=crs,
            width=ds.width,
            height=ds.height,
            transform=(t.a, t.b, t.c, t.d, t.e, t.f),
            dtype=dtype,
            count=ds.count,
            rgb=roles.rgb,
            alpha=roles.alpha,
            nodata=None if ds.nodata is None else float(ds.nodata),
            mask=roles.mask,
            ignored=roles.ignored,
            overviews=tuple(ds.overviews(1)),
            size=path.stat().st_size,
        )


def choose_crs(sources: Sequence[SourceInfo]) -> CRS:
    """The sources' CRS when they share one projected in metres, else the UTM zone of the map's centre."""
    first = sources[0].crs
    if is_metric_projected(first) and all(s.crs == first for s in sources[1:]):
        return first
    lons, lats = [], []
    for s in sources:
        b = transformer(s.crs, WGS84).transform_bounds(*s.bounds, densify_pts=21)
        lons += [b[0], b[2]]
        lats += [b[1], b[3]]
    lon_c = (min(lons) + max(lons)) / 2
    lat_c = (min(lats) + max(lats)) / 2
    return CRS.from_epsg(utm_epsg(lon_c, lat_c))


def bounds_in(crs: CRS, s: SourceInfo) -> tuple[float, float, float, float]:
    if s.crs == crs:
        return s.bounds
    b = transformer(s.crs, crs).transform_bounds(*s.bounds, densify_pts=51)
    return (float(b[0]), float(b[1]), float(b[2]), float(b[3]))


def ground_res(crs: CRS, s: SourceInfo) -> float:
    """Source pixel size in pack-CRS metres (at the source's centre; geometric mean of both axes)."""
    if s.crs == crs:
        return math.sqrt(s.res[0] * s.res[1])
    a, _, c, _, e, f = s.transform
    cx, cy = c + a * s.width / 2, f + e * s.height / 2
    tr = transformer(s.crs, crs)
    x0, y0 = tr.transform(cx, cy)
    x1, y1 = tr.transform(cx + a, cy)
    x2, y2 = tr.transform(cx, cy + e)
    return math.sqrt(math.hypot(x1 - x0, y1 - y0) * math.hypot(x2 - x0, y2 - y0))


def plan_grid(bounds: tuple[float, float, float, float], conf: TileConf) -> GridParams:
    """Tile grid covering ``bounds`` (pack CRS) with a whole-metre north-west origin."""
    minx, miny, maxx, maxy = bounds
    origin_e, origin_n = math.floor(minx), math.ceil(maxy)
    F, S = conf.footprint_m, conf.stride_m

    def count(extent: float) -> int:
        return max(1, math.ceil((extent - F) / S - 1e-9) + 1)

    return GridParams(
        stride_m=float(S),
        footprint_m=float(F),
        tile_px=int(conf.tile_px),
        origin_e=float(origin_e),
        origin_n=float(origin_n),
        n_rows=count(origin_n - miny),
        n_cols=count(maxx - origin_e),
    )


# --- reading ---------------------------------------------------------------------------------------------
@dataclass
class _Scaling:
    lo: float = 0.0
    hi: float = 255.0
    identity: bool = True


@dataclass
class _Src:
    info: SourceInfo
    bounds: tuple[float, float, float, float]
    gsd_m: float
    scaling: _Scaling
    same_crs: bool
    datasets: dict[int, Any] = field(default_factory=dict)  # overview level (-1 = full) -> open dataset


class MosaicReader:
    """Warps any pack-CRS, north-up pixel grid out of the sources; one bounded read per call."""

    def __init__(self, sources: Sequence[SourceInfo], crs: CRS, resampling: Resampler) -> None:
        import rasterio.crs
        from rasterio.enums import Resampling

        self.crs = crs
        self._rio_crs = rasterio.crs.CRS.from_wkt(crs.to_wkt())
        self._resampling = Resampling[resampling.value]
        self.sources = [
            _Src(
                info=s,
                bounds=bounds_in(crs, s),
                gsd_m=ground_res(crs, s),
                scaling=_scaling(s),
                same_crs=s.crs == crs,
            )
            for s in sources
        ]

    def _dataset(self, src: _Src, target_gsd: float) -> Any:
        import rasterio

        level = -1
        for i, factor in enumerate(src.info.overviews):
            if src.gsd_m * factor <= target_gsd * (1 + 1e-6):
                level = i
        if level not in src.datasets:
            kw = {} if level < 0 else {"overview_level": level}
            src.datasets[level] = rasterio.open(src.info.path, **kw)
        return src.datasets[level]

    def read(
        self, bounds: tuple[float, float, float, float], width: int, height: int
    ) -> tuple[NDArray[np.uint8], NDArray[np.bool_], NDArray[np.int64]]:
        """(rgb (h,w,3) uint8, valid (h,w), valid pixel count per source) of the box ``bounds``."""
        from affine import Affine
        from rasterio.vrt import WarpedVRT

        minx, miny, maxx, maxy = bounds
        gsd = (maxx - minx) / width
        transform = Affine(gsd, 0.0, minx, 0.0, -(maxy - miny) / height, maxy)
        rgb = np.zeros((height, width, 3), np.uint8)
        valid = np.zeros((height, width), bool)
        counts = np.zeros(len(self.sources), np.int64)
        for k, src in enumerate(self.sources):
            sb = src.bounds
            if sb[0] >= maxx or sb[2] <= minx or sb[1] >= maxy or sb[3] <= miny:
                continue
            ds = self._dataset(src, gsd)
            direct = self._read_direct(ds, src, bounds, width, height)
            if direct is not None:
                bands, ok = direct
            else:
                kw: dict[str, Any] = {} if src.info.alpha else {"add_alpha": True}
                with WarpedVRT(
                    ds,
                    crs=self._rio_crs,
                    transform=transform,
                    width=width,
                    height=height,
                    resampling=self._resampling,
                    **kw,
                ) as vrt:
                    alpha_idx = src.info.alpha or vrt.count
                    bands = vrt.read(indexes=[*src.info.rgb, alpha_idx])
                ok = bands[3].astype(np.float32) >= 0.5 * alpha_max(bands.dtype)
            take = ok & ~valid
            if not take.any():
                continue
            colour = _to_uint8(np.moveaxis(bands[:3], 0, -1), src.scaling)
            if take.all():
                rgb[...] = colour
            else:
                np.copyto(rgb, colour, where=take[..., None])
            valid |= take
            counts[k] = int(take.sum())
        return rgb, valid, counts

    def _read_direct(
        self, ds: Any, src: _Src, bounds: tuple[float, float, float, float], width: int, height: int
    ) -> tuple[np.ndarray, NDArray[np.bool_]] | None:
        """For a source already in the pack CRS the box is an axis-aligned window, and a resampled window
        read (GDAL RasterIO: the same kernels, widened when downsampling) replaces the warper, which is ~30x
        slower per tile. Output pixels not wholly inside the raster are left invalid. ``None`` when the
        source needs reprojecting."""
        from rasterio.enums import MaskFlags, Resampling
        from rasterio.windows import Window

        if not src.same_crs:
            return None
        t = ds.transform
        minx, miny, maxx, maxy = bounds
        gx, gy = (maxx - minx) / width, (maxy - miny) / height
        rminx, rmaxy = t.c, t.f
        rmaxx, rminy = t.c + t.a * ds.width, t.f + t.e * ds.height
        eps = 1e-6
        j0 = max(0, math.ceil((rminx - minx) / gx - eps))
        j1 = min(width, math.floor((rmaxx - minx) / gx + eps))
        i0 = max(0, math.ceil((maxy - rmaxy) / gy - eps))
        i1 = min(height, math.floor((maxy - rminy) / gy + eps))
        n_idx = 4 if src.info.alpha else 3
        bands = np.zeros((n_idx, height, width), dtype=ds.dtypes[0])
        ok = np.zeros((height, width), bool)
        if j1 <= j0 or i1 <= i0:
            return bands[:3], ok
        col0 = (minx + j0 * gx - t.c) / t.a
        row0 = (t.f - (maxy - i0 * gy)) / -t.e
        win = Window(col0, row0, (j1 - j0) * gx / t.a, (i1 - i0) * gy / -t.e)
        idx = [*src.info.rgb, src.info.alpha] if src.info.alpha else list(src.info.rgb)
        shape = (i1 - i0, j1 - j0)
        sub = ds.read(indexes=idx, window=win, out_shape=(len(idx), *shape), resampling=self._resampling)
        bands[:, i0:i1, j0:j1] = sub
        if src.info.alpha:
            ok[i0:i1, j0:j1] = sub[3].astype(np.float32) >= 0.5 * alpha_max(sub.dtype)
        elif src.info.nodata is None and MaskFlags.all_valid in ds.mask_flag_enums[src.info.rgb[0] - 1]:
            ok[i0:i1, j0:j1] = True
        else:
            # A no-data value is per band: a pixel is no-data where every colour band holds it, so a
            # genuinely black red channel (water, shadow) does not punch holes in the map.
            for b in dict.fromkeys(src.info.rgb):
                mask = ds.read_masks(b, window=win, out_shape=shape, resampling=Resampling.nearest)
                ok[i0:i1, j0:j1] |= mask > 0
        return bands[:3], ok

    def copy(self) -> MosaicReader:
        """A reader of the same sources with datasets of its own (a GDAL dataset is not thread-safe)."""
        new = object.__new__(MosaicReader)
        new.crs, new._rio_crs, new._resampling = self.crs, self._rio_crs, self._resampling
        new.sources = [dataclasses.replace(s, datasets={}) for s in self.sources]
        return new

    def close(self) -> None:
        for src in self.sources:
            for ds in src.datasets.values():
                ds.close()
            src.datasets.clear()


def alpha_max(dtype: Any) -> float:
    """Opaque alpha value GDAL assumes for a band type (its SRC/DST_ALPHA_MAX defaults)."""
    return {np.dtype(np.uint16): 65535.0, np.dtype(np.int16): 32767.0}.get(np.dtype(dtype), 255.0)


def _to_uint8(x: np.ndarray, s: _Scaling) -> NDArray[np.uint8]:
    if s.identity:
        return x.astype(np.uint8, copy=False)
    y = (x.astype(np.float32) - s.lo) * (255.0 / max(s.hi - s.lo, 1e-9))
    return np.clip(np.rint(y), 0, 255).astype(np.uint8)


def _scaling(s: SourceInfo, max_px: int = 1024) -> _Scaling:
    """Radiometric scaling to 8 bits from a decimated read (uses overviews; bounded memory)."""
    import rasterio
    from rasterio.enums import Resampling

    if np.dtype(s.dtype) == np.uint8:
        return _Scaling()
    f = max(1.0, max(s.width, s.height) / max_px)
    h, w = max(1, round(s.height / f)), max(1, round(s.width / f))
    with rasterio.open(s.path) as ds:
        bands = ds.read(
            indexes=list(dict.fromkeys(s.rgb)), out_shape=(len(set(s.rgb)), h, w), resampling=Resampling.nearest
        ).astype(np.float64)
        mask = ds.read_masks(s.rgb[0], out_shape=(h, w), resampling=Resampling.nearest) > 0
        if s.alpha:
            a = ds.read(s.alpha, out_shape=(h, w), resampling=Resampling.nearest)
            mask &= a >= 0.5 * alpha_max(a.dtype)
    vals = bands[:, mask]
    if vals.size == 0:
        top = float(np.iinfo(s.dtype).max) if np.dtype(s.dtype).kind in "ui" else 1.0
        return _Scaling(lo=0.0, hi=top, identity=False)
    lo, hi = float(np.percentile(vals, 0.5)), float(np.percentile(vals, 99.5))
    if hi <= lo:
        hi = lo + 1.0
    return _Scaling(lo=lo, hi=hi, identity=False)


# --- the stage -------------------------------------------------------------------------------------------
#: The tile loop: (builder, reader, grid, conf, sources, crs, log, on_batch) -> summary dict.
CutTiles = Callable[..., dict[str, Any]]


@dataclass(frozen=True)
class TileResult:
    path: Path
    n_tiles: int
    n_candidates: int
    skipped_invalid: int
    skipped_outside: int
    resumed: bool
    up_to_date: bool
    seconds: float


def _check_out(out: Path, overwrite: bool) -> str | None:
    """Check the output path; returns ``"existing"`` when a complete pack is already there."""
    if out.suffix != fmt.PACK_SUFFIX:
        raise ConfigError(
            "--out", f"{out}: a map pack path must end with {fmt.PACK_SUFFIX}", hint=f"e.g. {out.stem}{fmt.PACK_SUFFIX}"
        )
    if out.exists():
        if out.is_dir() and not any(out.iterdir()):
            return None
        if not fmt.is_pack_dir(out):
            raise OutputError(out, "exists and is not a map pack", hint="choose another --out or move it away")
        return "existing"
    parent = out.parent
    probe = parent
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise OutputError(out, f"not writable ({probe} is not a directory)", hint="choose another --out")
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = parent / f".{out.name}.probe-{os.getpid()}"
        tmp.write_bytes(b"")
        tmp.unlink()
    except OSError as exc:
        raise OutputError(
            out, f"not writable ({exc.strerror})", hint="choose another --out or fix permissions"
        ) from None
    return None


def run(
    conf: TileConf,
    sources: Sequence[Path],
    out: Path,
    *,
    overwrite: bool = False,
    log: Callable[[str], None] | None = None,
    on_batch: Callable[[int], None] | None = None,
    cut: CutTiles | None = None,
) -> TileResult:
    """Tile ``sources`` into the new pack ``out``. Skips (returns ``up_to_date``) when ``out`` already holds
    this exact build; resumes an interrupted build of the same inputs and settings unless ``overwrite``.
    ``on_batch(n_tiles_done)`` runs after each committed batch. ``cut`` replaces the in-process tile loop
    (same signature as :func:`_cut_tiles`; :func:`mapbuild.distributed.tile_cutter` cuts on a Dask cluster)."""
    t0 = time.perf_counter()
    say = log or (lambda _m: None)
    check_conf(conf)
    if not sources:
        raise ConfigError("ORTHO", "give at least one GeoTIFF")
    out = Path(out)
    state = _check_out(out, overwrite)
    plan = _plan(conf, sources)
    if state == "existing":
        done = _existing(out, plan, overwrite, say)
        if done is not None:
            return done
    import rasterio

    builder: PackBuilder | None = None
    reader = MosaicReader(plan.infos, plan.crs, conf.resampling)
    try:
        with rasterio.Env(GDAL_CACHEMAX=int(conf.gdal_cache_mb), GDAL_NUM_THREADS="1"):
            builder, resumed = PackBuilder.start(
                out, _manifest_base(plan), build_key=plan.build_key, tile_px=conf.tile_px, thumb_px=_thumb_px(conf)
            )
            if resumed:
                say(f"resuming the unfinished build in {builder.path} ({builder.n_done} tiles done)")
            path, summary = _build(builder, reader, plan, cut or _cut_tiles, say, on_batch, overwrite, t0)
    except OSError as exc:
        if builder is not None:
            builder.close()
        raise _output_error(out, exc) from None
    except BaseException:
        if builder is not None:
            builder.close()
        raise
    finally:
        reader.close()
    say(
        f"{path}: {summary['n_tiles']} tiles of {summary['n_candidates']} grid cells "
        f"({summary['skipped_invalid']} skipped below --min-valid {conf.min_valid:g}, "
        f"{summary['skipped_outside']} outside the map)"
    )
    return TileResult(
        path,
        int(summary["n_tiles"]),
        int(summary["n_candidates"]),
        int(summary["skipped_invalid"]),
        int(summary["skipped_outside"]),
        resumed,
        False,
        time.perf_counter() - t0,
    )


@dataclass(frozen=True)
class _Plan:
    """Everything decided before any pixel is read: sources, pack CRS, extent, grid and build identity."""

    conf: TileConf
    infos: list[SourceInfo]
    crs: CRS
    bounds: tuple[float, float, float, float]
    grid: GridParams
    sha: list[str]
    conf_dict: dict[str, Any]
    build_key: str


def _plan(conf: TileConf, sources: Sequence[Path]) -> _Plan:
    infos = [inspect_source(Path(p)) for p in sources]
    crs = choose_crs(infos)
    per_src = [bounds_in(crs, s) for s in infos]
    bounds = (
        min(b[0] for b in per_src),
        min(b[1] for b in per_src),
        max(b[2] for b in per_src),
        max(b[3] for b in per_src),
    )
    w_m, h_m = bounds[2] - bounds[0], bounds[3] - bounds[1]
    if w_m < conf.footprint_m or h_m < conf.footprint_m:
        raise InputError(
            infos[0].path,
            f"the map covers {w_m:.1f} m x {h_m:.1f} m, smaller than one {conf.footprint_m:g} m tile",
            hint="use a smaller --footprint or a larger map",
        )
    sha = [hashing.sha256_file(s.path) for s in infos]
    conf_dict = to_dict(conf)
    build_key = hashing.json_hash(
        {"schema": fmt.SCHEMA_VERSION, "sources": sha, "conf": content_conf(conf_dict), "crs": crs.to_wkt()}
    )
    return _Plan(conf, infos, crs, bounds, plan_grid(bounds, conf), sha, conf_dict, build_key)


def _existing(out: Path, plan: _Plan, overwrite: bool, say: Callable[[str], None]) -> TileResult | None:
    """The result for a pack already at ``out``: up to date (skip), or ``None`` to rebuild with ``overwrite``."""
    old = read_manifest(out)
    same = (
        old.get("complete") is True
        and [s.get("sha256") for s in old.get("sources", [])] == plan.sha
        and content_conf((old.get("stages", {}).get(fmt.TILE_STAGE) or {}).get("config") or {})
        == content_conf(plan.conf_dict)
    )
    if same and not overwrite:
        say(f"{out}: already built from these inputs with these settings; skipping (use --overwrite to redo)")
        n_cand = plan.grid.n_rows * plan.grid.n_cols
        return TileResult(out, int(old["n_tiles"]), n_cand, 0, 0, False, True, 0.0)
    if not overwrite:
        raise OutputError(
            out,
            "already holds a pack built from other inputs or settings",
            hint="rerun with --overwrite to replace it",
        )
    return None


def _manifest_base(plan: _Plan) -> dict[str, Any]:
    lonlat_b = transformer(plan.crs, WGS84).transform_bounds(*plan.bounds, densify_pts=21)
    return {
        "sources": [
            {
                "name": s.path.name,
                "path": str(s.path.resolve()),
                "size": s.size,
                "sha256": h,
                "crs_wkt": s.crs.to_wkt(),
                "width": s.width,
                "height": s.height,
                "res": list(s.res),
                "dtype": s.dtype,
                "bands": s.count,
                "bands_used": s.bands_dict(),
            }
            for s, h in zip(plan.infos, plan.sha, strict=True)
        ],
        "crs": {"epsg": plan.crs.to_epsg(), "wkt": plan.crs.to_wkt(), "name": plan.crs.name},
        "grid": plan.grid.to_dict(),
        "bounds": {"pack_crs": list(plan.bounds), "wgs84": [float(v) for v in lonlat_b]},
    }


def _build(
    builder: PackBuilder,
    reader: MosaicReader,
    plan: _Plan,
    cut: CutTiles,
    say: Callable[[str], None],
    on_batch: Callable[[int], None] | None,
    overwrite: bool,
    t0: float,
) -> tuple[Path, dict[str, Any]]:
    """Preview, tiles, summary; the finished pack's path and the stage summary."""
    conf, infos = plan.conf, plan.infos
    if not builder.has_preview():
        img, transform = _preview(reader, plan.bounds, plan.grid, conf)
        builder.set_preview(img, transform)
    summary = cut(builder, reader, plan.grid, conf, infos, plan.crs, say, on_batch)
    if summary["n_tiles"] == 0:
        partial = builder.path
        builder.close()
        shutil.rmtree(partial, ignore_errors=True)
        raise ConfigError(
            "--min-valid",
            f"no tile of {', '.join(str(s.path) for s in infos)} has {conf.min_valid:.0%} valid pixels "
            f"(best {summary['best_valid']:.0%})",
            hint="lower --min-valid or use a smaller --footprint",
        )
    summary["scaling"] = [
        {"source": s.info.path.name, "lo": s.scaling.lo, "hi": s.scaling.hi, "identity": s.scaling.identity}
        for s in reader.sources
    ]
    summary["seconds"] = round(time.perf_counter() - t0, 3)
    return builder.finish(plan.conf_dict, summary, overwrite=overwrite), summary


def _output_error(out: Path, exc: OSError) -> OutputError:
    """The error for an OS failure while writing; it says where an unfinished build was kept."""
    err = output_error_from_oserror(out, exc)
    partial = fmt.partial_path(out)
    if partial.exists():
        return OutputError(
            out,
            f"{err.message.split(': ', 1)[-1]}; the unfinished build is kept in {partial} and resumes on rerun",
            hint=err.hint,
        )
    return err


def _thumb_px(conf: TileConf) -> int:
    return min(conf.thumb_px, conf.tile_px)


def _preview(
    reader: MosaicReader, bounds: tuple[float, float, float, float], grid: GridParams, conf: TileConf
) -> tuple[NDArray[np.uint8], tuple[float, float, float, float, float, float]]:
    w_m, h_m = bounds[2] - bounds[0], bounds[3] - bounds[1]
    finest = min(s.gsd_m for s in reader.sources)
    gsd = max(max(w_m, h_m) / conf.preview_max_px, finest, grid.gsd_m)
    pw, ph = max(1, math.ceil(w_m / gsd)), max(1, math.ceil(h_m / gsd))
    box = (bounds[0], bounds[3] - ph * gsd, bounds[0] + pw * gsd, bounds[3])
    rgb, valid, _ = reader.read(box, pw, ph)
    rgb[~valid] = 255  # no-data drawn white under plots
    return rgb, (gsd, 0.0, bounds[0], 0.0, -gsd, bounds[3])


class CellStatus(enum.Enum):
    KEPT = "kept"
    INVALID = "invalid"  # below --min-valid
    OUTSIDE = "outside"  # no source overlaps the cell


@dataclass(frozen=True)
class Cell:
    """One grid cell, cut: its table row (without ``id``), image and thumbnail when kept."""

    status: CellStatus
    valid_fraction: float
    row: dict[str, Any] | None = None
    image: NDArray[np.uint8] | None = None
    thumb: NDArray[np.uint8] | None = None


def cut_cell(
    reader: MosaicReader,
    grid: GridParams,
    conf: TileConf,
    crs: CRS,
    names: Sequence[str],
    src_boxes: Sequence[tuple[float, float, float, float]],
    cand: int,
) -> Cell:
    """Cut grid cell ``cand`` (row-major). Pure function of the sources and settings, so the in-process
    loop and the distributed blocks (:mod:`mapbuild.distributed`) make identical tiles."""
    import cv2

    F, px = grid.footprint_m, grid.tile_px
    r, c = divmod(cand, grid.n_cols)
    e, n = (float(v) for v in grid.centre(r, c))
    box = (e - F / 2, n - F / 2, e + F / 2, n + F / 2)
    if not any(b[0] < box[2] and b[2] > box[0] and b[1] < box[3] and b[3] > box[1] for b in src_boxes):
        return Cell(CellStatus.OUTSIDE, 0.0)
    rgb, valid, counts = reader.read(box, px, px)
    frac = float(valid.mean())
    if frac < conf.min_valid or frac == 0.0:
        return Cell(CellStatus.INVALID, frac)
    lon, lat = to_lonlat(crs, e, n)
    row = {
        "row": r,
        "col": c,
        "easting": e,
        "northing": n,
        "lat": float(lat),
        "lon": float(lon),
        "min_e": box[0],
        "min_n": box[1],
        "max_e": box[2],
        "max_n": box[3],
        "valid_fraction": frac,
        "source": names[int(np.argmax(counts))],
    }
    t = _thumb_px(conf)
    thumb = np.asarray(cv2.resize(rgb, (t, t), interpolation=cv2.INTER_AREA), np.uint8)
    return Cell(CellStatus.KEPT, frac, row, rgb, thumb)


def _cut_tiles(
    builder: PackBuilder,
    reader: MosaicReader,
    grid: GridParams,
    conf: TileConf,
    infos: Sequence[SourceInfo],
    crs: CRS,
    say: Callable[[str], None],
    on_batch: Callable[[int], None] | None,
) -> dict[str, Any]:
    n_cand = grid.n_rows * grid.n_cols
    thumb = _thumb_px(conf)
    start, skipped_invalid, skipped_outside = builder.progress()
    px = grid.tile_px
    rows: list[dict[str, Any]] = []
    images: list[np.ndarray] = []
    thumbs: list[np.ndarray] = []
    best = 0.0
    names = [s.path.name for s in infos]
    src_boxes = [s.bounds for s in reader.sources]

    def flush(next_candidate: int) -> None:
        shape = (0, px, px, 3)
        builder.add_tiles(
            rows,
            np.stack(images) if images else np.zeros(shape, np.uint8),
            np.stack(thumbs) if thumbs else np.zeros((0, thumb, thumb, 3), np.uint8),
            next_candidate=next_candidate,
            skipped_invalid=skipped_invalid,
            skipped_outside=skipped_outside,
        )
        rows.clear()
        images.clear()
        thumbs.clear()
        if on_batch is not None:
            on_batch(builder.n_done)

    report_every = max(200, n_cand // 10)  # about ten progress lines on big maps, none on small ones

    def cut(r: MosaicReader, cand: int) -> Cell:
        return cut_cell(r, grid, conf, crs, names, src_boxes, cand)

    for cand, cell in _cells(reader, cut, range(start, n_cand), tile_threads(conf)):
        if cand > start and cand % report_every == 0:
            say(f"  {cand}/{n_cand} grid cells ({builder.n_done + len(rows)} tiles kept)")
        best = max(best, cell.valid_fraction)
        if cell.status is CellStatus.OUTSIDE:
            skipped_outside += 1
            continue
        if cell.status is CellStatus.INVALID:
            skipped_invalid += 1
        else:
            assert cell.row is not None and cell.image is not None and cell.thumb is not None
            rows.append(cell.row)
            images.append(cell.image)
            thumbs.append(cell.thumb)
        if len(rows) >= conf.batch_tiles:
            flush(cand + 1)
    flush(n_cand)
    n_done = builder.n_done
    return {
        "n_candidates": n_cand,
        "n_tiles": n_done,
        "skipped_invalid": skipped_invalid,
        "skipped_outside": skipped_outside,
        "best_valid": best if n_done == 0 else 1.0,
    }


def tile_threads(conf: TileConf) -> int:
    """Threads that cut tiles: ``conf.threads``, or one per CPU this process may use, at most 4 (the warper
    releases the GIL; beyond 4 the source reads contend)."""
    if conf.threads > 0:
        return int(conf.threads)
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        n = os.cpu_count() or 1
    return max(1, min(4, n))


def _cells(reader: MosaicReader, cut: Callable[[MosaicReader, int], Cell], cands: range, threads: int
           ) -> Iterator[tuple[int, Cell]]:
    """``(cand, cut(reader, cand))`` in candidate order, cut on ``threads`` threads with a reader each and a
    bounded look-ahead (memory stays a few batches of tiles however large the map)."""
    if threads <= 1:
        for cand in cands:
            yield cand, cut(reader, cand)
        return
    local = threading.local()
    readers: list[MosaicReader] = []
    lock = threading.Lock()

    def job(cand: int) -> Cell:
        r = getattr(local, "reader", None)
        if r is None:
            r = local.reader = reader.copy()
            with lock:
                readers.append(r)
        return cut(r, cand)

    it = iter(cands)
    try:
        with ThreadPoolExecutor(threads, thread_name_prefix="tile") as ex:
            ahead: deque[tuple[int, Future[Cell]]] = deque((c, ex.submit(job, c)) for c in _take(it, 4 * threads))
            while ahead:
                cand, fut = ahead.popleft()
                nxt = next(it, None)
                if nxt is not None:
                    ahead.append((nxt, ex.submit(job, nxt)))
                yield cand, fut.result()
    finally:
        for r in readers:
            r.close()


def _take(it: Iterator[int], n: int) -> list[int]:
    return [c for _, c in zip(range(n), it, strict=False)]


def resolve_conf(preset: str | None = None, **overrides: Any) -> TileConf:
    if preset is not None and preset not in PRESETS:
        raise ConfigError("--preset", f"unknown preset {preset!r}", hint=f"choose one of {', '.join(PRESETS)}")
    return resolve(TileConf, PRESETS.get(preset or "default"), overrides)
