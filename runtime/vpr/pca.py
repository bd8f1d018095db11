"""Optional PCA (with whitening) of VLAD vectors, fitted on the map's descriptors (AnyLoc's PCA option).

Whitening divides each principal axis by its standard deviation; axes whose variance is numerically zero
(fewer map tiles than dimensions) are dropped rather than amplified. Output rows are L2-normalised again
so inner product stays cosine similarity.

A singular vector is defined up to its sign, and LAPACK's choice follows the arithmetic path (BLAS kernel,
``OPENBLAS_CORETYPE``, the order of the tiles): each axis is oriented so that its largest-magnitude entry is
positive (scikit-learn's ``svd_flip`` rule on the components). Fit and projection work in float64 and
round once to float32, which absorbs the kernels' last-bit differences (bar the rare value that lies
within them of a float32 rounding boundary), so the same map gives the same descriptors, PCA hash and pack
id on every machine.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

F32 = NDArray[np.float32]
_APPLY_ROWS = 1024  # rows per float64 block in Pca.apply: bounded memory for wide raw VLAD


@dataclass(frozen=True)
class PcaConf:
    dim: int | None = None  # None: no PCA
    whiten: bool = True


@dataclass(frozen=True)
class Pca:
    mean: F32  # (D,)
    components: F32  # (d, D) rows: principal axes, already divided by sqrt(eigval) when whitened
    whiten: bool

    @property
    def dim(self) -> int:
        return int(self.components.shape[0])

    @property
    def hash(self) -> str:
        h = hashlib.sha256(np.ascontiguousarray(self.mean, np.float32).tobytes())
        h.update(np.ascontiguousarray(self.components, np.float32).tobytes())
        return h.hexdigest()

    def apply(self, x: NDArray[np.floating]) -> F32:
        """Project and re-normalise rows of ``x``. Computed in float64 and rounded once to float32, so that
        BLAS kernels, whose float32 products differ in the last bits, give the same stored descriptors."""
        x = np.atleast_2d(np.asarray(x))
        mean = self.mean.astype(np.float64)
        comps_t = self.components.astype(np.float64).T
        out = np.empty((len(x), self.dim), np.float32)
        for i in range(0, len(x), _APPLY_ROWS):
            y = (x[i : i + _APPLY_ROWS].astype(np.float64) - mean) @ comps_t
            out[i : i + _APPLY_ROWS] = y / np.maximum(np.linalg.norm(y, axis=1, keepdims=True), 1e-12)
        return out

    @classmethod
    def fit(cls, x: NDArray[np.floating], dim: int, whiten: bool = True) -> Pca:
        x = np.asarray(x, dtype=np.float64)
        mean = x.mean(axis=0)
        # SVD of the centred data (n x D with n << D for most packs) is cheaper than the D x D covariance.
        _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
        var = s**2 / max(len(x) - 1, 1)
        keep = int(min(dim, int((var > var.max() * 1e-9).sum()) if var.size else 0))
        if keep < 1:
            raise ValueError("PCA needs at least two distinct descriptors")
        comps = _fix_signs(vt[:keep])
        if whiten:
            comps = comps / np.sqrt(var[:keep])[:, None]
        return cls(mean.astype(np.float32), comps.astype(np.float32), whiten)


def _fix_signs(vt: NDArray[np.float64]) -> NDArray[np.float64]:
    """Flip each row of ``vt`` so that its largest-|v| entry is positive (the sign LAPACK leaves open)."""
    if not vt.size:
        return vt
    big = vt[np.arange(len(vt)), np.argmax(np.abs(vt), axis=1)]
    return vt * np.where(big < 0, -1.0, 1.0)[:, None]
