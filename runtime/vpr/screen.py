"""The map screen in blocks: a view's orientation correlation (:mod:`runtime.vpr.verify`) at every placement
on the map, at a cost and memory that grow with the area screened, not with the square of the map's side.

The map's orientation field at the screen's working resolution is cut into square *blocks* of
``block_px`` pixels (the FFT size), overlapping by the largest view the screen serves (``pad``), so that the
placements of the view's top-left corner tile the map without gaps: block ``(i, j)`` answers the placements
``[j B, (j + 1) B) x [i B, (i + 1) B)`` with ``B = block_px - pad``. A block's three spectra (the field's two
channels and its energy, for the masked normalised cross-correlation of
:func:`runtime.vpr.verify.cell_correlation`) are made on first use from the pack's stored overview, read by
window, and kept in a cache of bounded size; the view's spectra are made once per block size. Circular
correlation within a block equals the linear one at every placement read (the view, at most ``pad`` on a
side, stays inside the block).

A request that needs only part of the map (the tiles near a position prior) is answered by one block cut to
that part when it fits in ``block_px``: the screen of a region costs the region's pixels. A small map is one
such block, so its spectra are made once and every query reuses them.

Windows of the map line up with one downsample of the whole overview: the working resolution is
``footprint / tile_px`` and the overview's ``footprint / T``, so the scale is the rational ``tile_px / T = p / q``
and crops that start on a multiple of ``q`` overview pixels map pixel for pixel onto the whole-map
downsample (``cv2.resize`` with ``INTER_AREA``, as :func:`runtime.vpr.mosaic.downsample_reference`).
Pure image math on arrays; the map image is read through whatever array-like it is given.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
U8 = NDArray[np.uint8]
Mask = NDArray[np.bool_]
FieldFn = Callable[[U8, Mask, float], tuple[F32, Mask]]

# context read around a window so that its blur, gradients and the 5x5 validity erosion see what the whole
# map's would: 3 sigma of the blur plus the Sobel and erosion reach, in working pixels
_CONTEXT_PX = 8


@dataclass(frozen=True)
class MapImage:
    """The map image a screen reads: ``array`` (H, W, 3) uint8, black where there is no data, sliceable
    (a zarr array reads only the chunks a window touches); its outer north-west corner ``nw_en`` and
    resolution ``m_per_px``."""

    array: Any
    nw_en: F64
    m_per_px: float

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.array.shape[0]), int(self.array.shape[1])


class MapRaster:
    """The map at a working resolution ``m_per_px`` (at most the image's), read in windows: what
    :meth:`window` returns is what one ``INTER_AREA`` downsample of the whole image holds there."""

    def __init__(self, image: MapImage, m_per_px: float) -> None:
        self.image = image
        self.m_per_px = float(m_per_px)
        self.nw_en = np.asarray(image.nw_en, float)
        self.scale = image.m_per_px / self.m_per_px  # working pixels per image pixel
        self._same = abs(self.scale - 1.0) < 1e-9
        # a rational scale p / q: crops starting on multiples of q image pixels line up with the whole downsample
        frac = Fraction(self.scale).limit_denominator(1024)
        exact = abs(float(frac) - self.scale) < 1e-9 * self.scale
        self._step_src, self._step_out = (frac.denominator, frac.numerator) if exact else (0, 0)
        h, w = image.shape
        self.shape = (h, w) if self._same else (round(h * self.scale), round(w * self.scale))

    def en_to_px(self, en: F64) -> F64:
        """Working pixel (col, row) of map positions (the convention of :class:`runtime.vpr.mosaic.Reference`)."""
        en = np.asarray(en, float).reshape(-1, 2)
        return np.c_[(en[:, 0] - self.nw_en[0]) / self.m_per_px - 0.5,
                     (self.nw_en[1] - en[:, 1]) / self.m_per_px - 0.5]

    def px_to_en(self, xy: F64) -> F64:
        xy = np.asarray(xy, float).reshape(-1, 2)
        return np.c_[self.nw_en[0] + (xy[:, 0] + 0.5) * self.m_per_px, self.nw_en[1] - (xy[:, 1] + 0.5) * self.m_per_px]

    def window(self, x0: int, y0: int, w: int, h: int) -> tuple[U8, Mask]:
        """Working pixels ``[x0, x0 + w) x [y0, y0 + h)`` (any integers: outside the map is no-data)."""
        img = np.zeros((h, w, 3), np.uint8)
        valid = np.zeros((h, w), bool)
        H, W = self.shape
        ax0, ay0, ax1, ay1 = max(0, x0), max(0, y0), min(W, x0 + w), min(H, y0 + h)
        if ax1 <= ax0 or ay1 <= ay0:
            return img, valid
        (sx0, ox0), (sx1, _) = self._src(ax0), self._src(ax1, up=True)
        (sy0, oy0), (sy1, _) = self._src(ay0), self._src(ay1, up=True)
        src = np.asarray(self.image.array[sy0:sy1, sx0:sx1], np.uint8)[..., :3]
        if self._same:
            small, ok = src, _data(src)
        else:
            small = np.asarray(cv2.resize(src, None, fx=self.scale, fy=self.scale, interpolation=cv2.INTER_AREA),
                               np.uint8)
            ok = cv2.resize(_data(src).astype(np.float32), None, fx=self.scale, fy=self.scale,
                            interpolation=cv2.INTER_AREA) > 0.99
        cx, cy = ax0 - ox0, ay0 - oy0  # the window's first pixel in the resampled crop
        part = np.s_[ay0 - y0: ay1 - y0, ax0 - x0: ax1 - x0]
        hh, ww = ay1 - ay0, ax1 - ax0
        got = small[cy: cy + hh, cx: cx + ww]
        img[part][: got.shape[0], : got.shape[1]] = got
        valid[part][: got.shape[0], : got.shape[1]] = ok[cy: cy + hh, cx: cx + ww]
        return img, valid

    def _src(self, out_px: int, up: bool = False) -> tuple[int, int]:
        """The image pixel a crop starts (or, ``up``, ends) at for working pixel ``out_px``, and the working
        pixel that crop's first pixel is."""
        if self._same:
            return out_px, out_px
        if self._step_src:  # slicing past the image's end stops at it
            k = (math.ceil(out_px / self._step_out) if up else out_px // self._step_out)
            return k * self._step_src, k * self._step_out
        s = (math.ceil((out_px + 1) / self.scale) + 1) if up else max(0, math.floor(out_px / self.scale) - 1)
        return s, round(s * self.scale)


def _fast_len(n: int) -> int:
    """The smallest FFT size of at least ``n`` that factors into 2, 3 and 5."""
    return int(cv2.getOptimalDFTSize(int(n)))


def _dft(a: F32, shape: tuple[int, int]) -> F32:
    """The spectrum of ``a`` zero-padded to ``shape``, in OpenCV's packed real layout (CCS): OpenCV is loaded
    anyway, and ``scipy.fft`` would add a quarter of a second to every short command's start."""
    h, w = a.shape
    buf = np.zeros(shape, np.float32)
    buf[:h, :w] = a
    return np.asarray(cv2.dft(buf, nonzeroRows=h), np.float32)


def _correlation(pairs: Sequence[tuple[F32, F32]], shape: tuple[int, int], rows: int) -> F32:
    """The circular cross-correlation ``sum_i a_i (*) b_i`` from the pairs' spectra (``b`` conjugated), its
    first ``rows`` rows (the rest is left unset by the inverse transform)."""
    acc: Any = None
    for a, b in pairs:
        prod = cv2.mulSpectrums(a, b, 0, conjB=True)
        acc = prod if acc is None else cv2.add(acc, prod)
    return np.asarray(cv2.dft(acc, flags=cv2.DFT_INVERSE | cv2.DFT_REAL_OUTPUT | cv2.DFT_SCALE, nonzeroRows=rows),
                      np.float32)


def _view_spectra(vf: F32, vm: Mask, shape: tuple[int, int]) -> tuple[Any, Any, Any, float]:
    """A view field's spectra (two channels, mask) at a block's FFT shape, and its energy."""
    t0, t1, tm = (_dft(np.ascontiguousarray(a, np.float32), shape) for a in (vf[..., 0], vf[..., 1], vm))
    return t0, t1, tm, float(np.sum(vf.astype(np.float64) ** 2))


def _data(im: U8) -> Mask:
    return np.asarray((im[..., 0] | im[..., 1] | im[..., 2]) > 0, bool)


@dataclass(frozen=True)
class _Block:
    """Placements ``[x0, x0 + pw) x [y0, y0 + ph)`` (padded working pixels) and the FFT shape serving them."""

    x0: int
    y0: int
    pw: int
    ph: int
    shape: tuple[int, int]


class _Spectra:
    """A block's field spectra and the largest energy in it (the FFT's rounding scale)."""

    def __init__(self, field: F32, shape: tuple[int, int]) -> None:
        energy = np.asarray(field[..., 0] ** 2 + field[..., 1] ** 2, np.float32)
        self.spectra = [_dft(np.ascontiguousarray(a, np.float32), shape)
                        for a in (field[..., 0], field[..., 1], energy)]
        self.scale = float(np.max(energy)) if energy.size else 0.0
        self.nbytes = sum(int(s.nbytes) for s in self.spectra)


class MapScreen:
    """Correlates views of at most ``pad`` pixels a side with the whole map at one working resolution, block
    by block (see the module notes). Placements are the view's top-left corner in *padded* pixels: padded
    pixel ``p`` is working pixel ``p - pad``, so placements that leave the map by up to a view are scored on
    their overlap."""

    def __init__(self, raster: MapRaster, blur_px: float, pad: int, field_fn: FieldFn, block_px: int = 1024,
                 cache_mb: float = 256.0) -> None:
        self.raster = raster
        self.blur_px = float(blur_px)
        self.pad = int(pad)
        self.block_px = max(int(block_px), 2 * self.pad + 16)
        self.cache_bytes = cache_mb * 1e6
        self._field_fn = field_fn
        self._cache: OrderedDict[tuple[int, int, int, int], _Spectra] = OrderedDict()
        self.blocks_made = 0  # block spectra computed (not found in the cache)

    @property
    def mpx(self) -> float:
        """Megapixels of the padded map at this resolution."""
        h, w = self.raster.shape
        return (h + 2 * self.pad) * (w + 2 * self.pad) / 1e6

    def placement_shape(self, h: int, w: int) -> tuple[int, int]:
        """Placements of an ``h`` x ``w`` view (rows, cols): the view inside the padded map."""
        H, W = self.raster.shape
        return H + 2 * self.pad - h + 1, W + 2 * self.pad - w + 1

    def blocks(self, box: tuple[int, int, int, int], view_hw: tuple[int, int]) -> list[_Block]:
        """Blocks serving the placements ``box`` = (x0, y0, x1, y1), end exclusive, of a view of ``view_hw``
        pixels: one cut to the box when it fits in ``block_px``, else the aligned blocks that meet it (for views
        of at most ``pad`` pixels a side, which the aligned layout overlaps by)."""
        x0, y0, x1, y1 = box
        vh, vw = view_hw
        if x1 <= x0 or y1 <= y0:
            return []
        if max(x1 - x0 + vw, y1 - y0 + vh) <= self.block_px:
            shape = (_fast_len(y1 - y0 + vh - 1), _fast_len(x1 - x0 + vw - 1))
            return [_Block(x0, y0, x1 - x0, y1 - y0, shape)]
        if max(vh, vw) > self.pad:
            raise ValueError(f"a view of {vw} x {vh} px is larger than the screen's padding {self.pad}")
        b = self.block_px - self.pad
        out = []
        for j0 in range(y0 // b, (y1 - 1) // b + 1):
            for i0 in range(x0 // b, (x1 - 1) // b + 1):
                out.append(_Block(i0 * b, j0 * b, b, b, (self.block_px, self.block_px)))
        return out

    def ncc_blocks(self, fields: Sequence[tuple[F32, Mask]], box: tuple[int, int, int, int] | None = None,
                   keys: Sequence[Any] | None = None, view_cache: dict[Any, Any] | None = None
                   ) -> Iterator[tuple[_Block, list[F32]]]:
        """Per block meeting ``box`` (default: every placement), the NCC of each view field at the block's
        placements (``ph`` x ``pw``, clipped to the map's placements); -1 where no map is seen. The views'
        spectra are kept in ``view_cache`` under ``(keys[i], FFT shape)`` when both are given (callers that
        correlate the same views with many boxes of one size)."""
        h, w = fields[0][1].shape
        ph, pw = self.placement_shape(h, w)
        x0, y0, x1, y1 = box if box is not None else (0, 0, pw, ph)
        x0, y0, x1, y1 = max(0, x0), max(0, y0), min(pw, x1), min(ph, y1)
        cache: dict[Any, Any] = view_cache if view_cache is not None and keys is not None else {}
        names = list(keys) if keys is not None else list(range(len(fields)))
        for blk in self.blocks((x0, y0, x1, y1), (h, w)):
            spec = self._spectra(blk)
            views = []
            for name, (vf, vm) in zip(names, fields, strict=True):
                if (name, blk.shape) not in cache:
                    cache[(name, blk.shape)] = _view_spectra(vf, vm, blk.shape)
                views.append(cache[(name, blk.shape)])
            vh, vw = min(blk.ph, ph - blk.y0), min(blk.pw, pw - blk.x0)
            out = []
            f0, f1, fe = spec.spectra
            for t0, t1, tm, norm in views:
                if not norm > 0:  # a view without gradients correlates with nothing
                    out.append(np.full((vh, vw), -1.0, np.float32))
                    continue
                num = _correlation(((f0, t0), (f1, t1)), blk.shape, vh)[:vh, :vw]
                energy = _correlation(((fe, tm),), blk.shape, vh)[:vh, :vw]
                # below the FFT's rounding of the block's largest energy the map under the view is flat or absent
                floor = 1e-5 * max(spec.scale, 1e-12)
                res = np.asarray(num / np.sqrt(np.maximum(energy, floor) * norm), np.float32)
                np.clip(res, -1.0, 1.0, out=res)
                res[energy <= floor] = -1.0
                out.append(res)
            yield blk, out

    def cell_scores(self, fields: Sequence[tuple[F32, Mask]], lo: I64, hi: I64) -> F64:
        """Per cell ``i``, the best NCC of any field over the placements ``lo[i] .. hi[i]`` ((col, row), both
        inclusive, padded pixels); -1 for a cell with no placement on the map."""
        out = np.full(len(lo), -1.0)
        if not len(lo):
            return out
        box = (int(lo[:, 0].min()), int(lo[:, 1].min()), int(hi[:, 0].max()) + 1, int(hi[:, 1].max()) + 1)
        for blk, res in self.ncc_blocks(fields, box):
            best = res[0] if len(res) == 1 else np.maximum.reduce(res)
            bh, bw = best.shape
            cx0 = np.clip(lo[:, 0] - blk.x0, 0, None)
            cy0 = np.clip(lo[:, 1] - blk.y0, 0, None)
            cx1 = np.minimum(hi[:, 0] - blk.x0 + 1, bw)
            cy1 = np.minimum(hi[:, 1] - blk.y0 + 1, bh)
            for i in np.flatnonzero((cx1 > cx0) & (cy1 > cy0)):
                out[i] = max(out[i], float(best[cy0[i]: cy1[i], cx0[i]: cx1[i]].max()))
        return out

    def ncc(self, field: F32, mask: Mask) -> F32:
        """The NCC of one view field at every placement (rows, cols of :meth:`placement_shape`), stitched from
        the blocks: memory of the whole map's placements, for callers that search the surface itself."""
        h, w = mask.shape
        out = np.full(self.placement_shape(h, w), -1.0, np.float32)
        for blk, (res,) in self.ncc_blocks([(field, mask)]):
            out[blk.y0: blk.y0 + res.shape[0], blk.x0: blk.x0 + res.shape[1]] = res
        return out

    def peaks(self, fields: Sequence[tuple[F32, Mask]]) -> F64:
        """Per field, its best NCC anywhere on the map."""
        out = np.full(len(fields), -1.0)
        for _, res in self.ncc_blocks(fields):
            for i, r in enumerate(res):
                if r.size:
                    out[i] = max(out[i], float(r.max()))
        return out

    def _spectra(self, blk: _Block) -> _Spectra:
        key = (blk.x0, blk.y0, *blk.shape)
        hit = self._cache.pop(key, None)
        if hit is None:
            hit = _Spectra(self._field(blk.x0 - self.pad, blk.y0 - self.pad, blk.shape), blk.shape)
            self.blocks_made += 1
        self._cache[key] = hit
        while len(self._cache) > 1 and sum(s.nbytes for s in self._cache.values()) > self.cache_bytes:
            self._cache.popitem(last=False)
        return hit

    def _field(self, x0: int, y0: int, shape: tuple[int, int]) -> F32:
        """The orientation field of working pixels ``[x0, x0 + w) x [y0, y0 + h)``, computed with context."""
        c = _CONTEXT_PX
        h, w = shape
        img, valid = self.raster.window(x0 - c, y0 - c, w + 2 * c, h + 2 * c)
        field = self._field_fn(img, valid, self.blur_px)[0]
        return np.ascontiguousarray(field[c: c + h, c: c + w])


__all__ = ["MapImage", "MapRaster", "MapScreen"]
