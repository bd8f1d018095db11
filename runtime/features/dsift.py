"""Dense upright RootSIFT computed for the whole grid at once (no per-keypoint work).

Lowe's descriptor (IJCV 2004, Sec. 6.1) at one scale and angle 0 on a regular grid, as ``cv2.SIFT.compute``
gives it for upright grid keypoints, as two matrix products instead of one window walk per keypoint. The
gradient magnitude is split into 8 orientation channels (linear interpolation between bins). A keypoint's
cell ``(j, i)`` sums a channel weighted by Lowe's trilinear (here: bilinear, per channel) bin weight times
his Gaussian window, both centred on the keypoint; that weight is a product of a row factor and a column
factor, ``w_j(y - ky) w_i(x - kx)`` with ``w_i(u) = tri((u - c_i) / bin) * exp(-u^2 / (2 sigma^2))``, so
all cells of all keypoints are ``Wy @ channel @ Wx`` with ``Wx[x, (i, kx)] = w_i(x - kx)``. Then Lowe's
normalisation (L2, clip at 0.2, L2) and RootSIFT's (Arandjelovic & Zisserman 2012: L1, square root).

The same conventions as OpenCV (x right, y up: ``atan2(up - down, right - left)``; the image taken as
blurred by 0.5 px and blurred to 1.6 px; spatial bins 3 x the scale ``size / 2`` wide; sigma half the
descriptor width), so its descriptors are OpenCV's to rounding (mean cosine 0.9995 on real aerial tiles)
at a tenth of the CPU. A pack still records which implementation described it
(:class:`runtime.features.base.SiftImpl`) and is queried with that one. Pure function of the image.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

F32 = NDArray[np.float32]
N_ORI = 8  # orientation bins
N_CELLS = 4  # spatial bins per side
CLIP = 0.2  # Lowe's clip of the L2-normalised histogram
BASE_SIGMA, INPUT_SIGMA = 1.6, 0.5  # SIFT's base blur, and the blur the input is taken to have


def dense_rootsift(grey: NDArray[Any], ys: NDArray[np.int64], xs: NDArray[np.int64], size: float) -> F32:
    """(len(ys) * len(xs), 128) RootSIFT of ``grey`` at the grid keypoints (row ``ys[a]``, column ``xs[b]``,
    row-major) of diameter ``size`` px; each row in OpenCV's order (cell row, cell column, orientation)."""
    g = cv2.GaussianBlur(grey.astype(np.float32), (0, 0), math.sqrt(BASE_SIGMA**2 - INPUT_SIGMA**2))
    dx = np.zeros_like(g)
    dy = np.zeros_like(g)
    dx[:, 1:-1] = g[:, 2:] - g[:, :-2]
    dy[1:-1, :] = g[:-2, :] - g[2:, :]  # up minus down: y points up, as in OpenCV's descriptor
    chans = _orientation_channels(np.hypot(dx, dy), np.arctan2(dy, dx))  # (8, H, W)
    h, w = g.shape
    ny, nx = len(ys), len(xs)
    wx = _cell_weights(w, xs, size).transpose(1, 0, 2).reshape(w, N_CELLS * nx)  # [x, (i, kx)]
    wy = _cell_weights(h, ys, size).transpose(0, 2, 1).reshape(N_CELLS * ny, h)  # [(j, ky), y]
    cols = (chans.reshape(N_ORI * h, w) @ wx).reshape(N_ORI, h, N_CELLS * nx)
    cells = (wy @ cols).reshape(N_ORI, N_CELLS, ny, N_CELLS, nx)  # [o, j, ky, i, kx]
    d = np.ascontiguousarray(cells.transpose(2, 4, 1, 3, 0)).reshape(ny * nx, N_CELLS * N_CELLS * N_ORI)
    return _normalise(d)


def _cell_weights(n: int, centres: NDArray[np.int64], size: float) -> F32:
    """(4, n, K): pixel ``u``'s weight in cell ``i`` of the keypoint at ``centres[k]`` along one axis."""
    bin_px = 1.5 * size
    offsets = (np.arange(N_CELLS) - (N_CELLS - 1) / 2) * bin_px
    sigma = 0.5 * N_CELLS * bin_px
    u = np.arange(n, dtype=float)[None, :, None] - np.asarray(centres, float)[None, None, :]
    tri = np.maximum(0.0, 1.0 - np.abs(u - offsets[:, None, None]) / bin_px)
    return (tri * np.exp(-(u * u) / (2 * sigma * sigma))).astype(np.float32)


def _orientation_channels(mag: F32, ori: F32) -> F32:
    """(8, H, W): the gradient magnitude split between the two nearest of 8 orientation bins."""
    o = np.mod(ori, 2 * np.pi) * (N_ORI / (2 * np.pi))
    lo = np.floor(o)
    frac = (o - lo).astype(np.float32)
    b0 = lo.astype(np.int64) % N_ORI
    chans = np.zeros((N_ORI, *mag.shape), np.float32)
    np.put_along_axis(chans, b0[None], (mag * (1 - frac))[None], axis=0)
    np.put_along_axis(chans, ((b0 + 1) % N_ORI)[None], (mag * frac)[None], axis=0)  # never b0: no overwrite
    return chans


def _normalise(d: F32) -> F32:
    """Lowe's L2 / clip / L2, then RootSIFT's L1 and square root."""
    d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
    np.minimum(d, CLIP, out=d)
    d /= np.maximum(d.sum(axis=1, keepdims=True), 1e-12)  # (L2 then L1 is L1: the second L2 cancels)
    return np.sqrt(d, out=d)
