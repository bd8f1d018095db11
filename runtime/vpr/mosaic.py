"""North-up reference mosaics of map tiles, in the pack CRS: what a query view is registered or verified
against (:mod:`runtime.vpr.verify`, :mod:`runtime.localize.registration`).

Pixel convention (written once here): pixel ``(col, row)`` has its centre at
``(nw_en[0] + (col + 0.5) m, nw_en[1] - (row + 0.5) m)`` with ``m = m_per_px``; row 0 is the north edge.
Pure function of images and tile geometry: no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]
Mask = NDArray[np.bool_]


@dataclass(frozen=True)
class Reference:
    """A north-up reference image in the map CRS: pixel (col, row) centre is at
    ``(nw_en[0] + (col + 0.5) m, nw_en[1] - (row + 0.5) m)`` with ``m = m_per_px``."""

    image: U8  # (H, W, 3) RGB
    valid: Mask
    nw_en: F64  # easting/northing of the outer north-west corner
    m_per_px: float
    anchor_en: F64  # the position offsets are reported against (the best tile's centre)

    def px_to_en(self, xy: F64) -> F64:
        xy = np.asarray(xy, float).reshape(-1, 2)
        return np.c_[self.nw_en[0] + (xy[:, 0] + 0.5) * self.m_per_px, self.nw_en[1] - (xy[:, 1] + 0.5) * self.m_per_px]

    def en_to_px(self, en: F64) -> F64:
        en = np.asarray(en, float).reshape(-1, 2)
        return np.c_[(en[:, 0] - self.nw_en[0]) / self.m_per_px - 0.5, (self.nw_en[1] - en[:, 1]) / self.m_per_px - 0.5]



def reference_from_tiles(images: Sequence[U8], centres_en: ArrayLike, m_per_px: float,
                         valids: Sequence[Mask] | None = None, snap: bool = False) -> Reference:
    """Mosaic of north-up tiles (same ground resolution) around the first one, which is the anchor.

    Tiles overlap when the stride is below the footprint; overlapping pixels are the same map pixels, so
    later tiles simply overwrite. Fractional pixel offsets are applied by resampling, or with ``snap``
    rounded to whole pixels (at most half a pixel of error, several times faster).
    """
    if len(images) == 0:
        raise ValueError("no tiles")
    cen = np.asarray(centres_en, float).reshape(-1, 2)
    sizes = np.array([(im.shape[1], im.shape[0]) for im in images], float)
    nw = np.c_[cen[:, 0] - sizes[:, 0] * m_per_px / 2, cen[:, 1] + sizes[:, 1] * m_per_px / 2]
    se = np.c_[cen[:, 0] + sizes[:, 0] * m_per_px / 2, cen[:, 1] - sizes[:, 1] * m_per_px / 2]
    e0, n0 = float(nw[:, 0].min()), float(nw[:, 1].max())
    w = int(math.ceil((se[:, 0].max() - e0) / m_per_px - 1e-6))
    h = int(math.ceil((n0 - se[:, 1].min()) / m_per_px - 1e-6))
    out = np.zeros((h, w, 3), np.uint8)
    valid = np.zeros((h, w), bool)
    for i, im in enumerate(images):
        v: Mask = np.asarray(valids[i], bool) if valids is not None else data_mask(im)
        dx, dy = (nw[i, 0] - e0) / m_per_px, (n0 - nw[i, 1]) / m_per_px
        ix, iy = int(round(dx)), int(round(dy))
        if snap or (abs(dx - ix) < 1e-3 and abs(dy - iy) < 1e-3):
            hh, ww = im.shape[:2]
            sl = np.s_[iy: iy + hh, ix: ix + ww]
            vv = v[: out[sl].shape[0], : out[sl].shape[1]]
            np.copyto(out[sl], im[: vv.shape[0], : vv.shape[1], :3], where=vv[..., None])
            valid[sl] |= vv
        else:  # resampled into the tile's own window of the mosaic (the rest would be no-data)
            hh, ww = im.shape[:2]
            x0, y0 = max(0, math.floor(dx) - 1), max(0, math.floor(dy) - 1)
            x1, y1 = min(w, math.ceil(dx) + ww + 1), min(h, math.ceil(dy) + hh + 1)
            M = np.array([[1.0, 0, dx - x0], [0, 1.0, dy - y0]])
            wim = cv2.warpAffine(np.ascontiguousarray(im[..., :3]), M, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR)
            wv = cv2.warpAffine(v.astype(np.uint8), M, (x1 - x0, y1 - y0), flags=cv2.INTER_NEAREST) > 0
            np.copyto(out[y0:y1, x0:x1], wim, where=wv[..., None])
            valid[y0:y1, x0:x1] |= wv
    return Reference(out, valid, np.array([e0, n0]), float(m_per_px), cen[0].copy())


def data_mask(im: U8) -> Mask:
    """Pixels with data: no-data is stored black (all three bands zero)."""
    return np.asarray((im[..., 0] | im[..., 1] | im[..., 2]) > 0, bool)


def downsample_reference(ref: Reference, m_per_px: float) -> Reference:
    """The same reference at a coarser resolution (same outer north-west corner)."""
    s = ref.m_per_px / m_per_px
    # with dsize empty, cv2.resize maps with exactly fx = fy = s, so the resolution is exactly m_per_px
    img = np.asarray(cv2.resize(ref.image, None, fx=s, fy=s, interpolation=cv2.INTER_AREA), np.uint8)
    val = cv2.resize(ref.valid.astype(np.float32), None, fx=s, fy=s, interpolation=cv2.INTER_AREA) > 0.99
    return Reference(img, val, ref.nw_en.copy(), float(m_per_px), ref.anchor_en.copy())


__all__ = ["Reference", "data_mask", "downsample_reference", "reference_from_tiles"]
