"""False-positive filtering of VPR candidates with DBSCAN (FoundLoc, He et al. 2023, Sec. III).

The top-K tiles retrieved for one keyframe are clustered by position: correct candidates of a keyframe
are neighbouring tiles of the true place (tiles overlap, so they lie within about one stride of each
other), while false positives scatter over the map. DBSCAN with ``eps`` tied to the tile stride keeps the
largest cluster (by count as in the paper, or rank-weighted: :class:`ClusterSize`); singletons (DBSCAN
noise) are dropped. The filtered observation of the keyframe is the cluster's best-ranked member (or its
score-weighted centroid: :class:`ClusterPosition`), with a covariance from the cluster's spread plus the
tile quantisation (a correct tile only says "within stride/2", variance stride^2/12 per axis).
Measured on ``bench/table2.py --quick``: best-ranked member 9.4 m mean ATE vs 13.9 m for the centroid
(neighbouring tiles are offset by a whole stride, so averaging them biases the position).

Pure math: no I/O.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


class ClusterSize(enum.Enum):
    """How "largest" is measured when choosing the cluster to keep."""

    COUNT = "count"  # number of candidates (the paper); ties go to the cluster holding the best rank
    RANK_WEIGHTED = "rank-weighted"  # sum of 1/(1+rank): a cluster near the top of the list outweighs a
    # larger one assembled from low-ranked candidates (aliased textures often repeat far down the list)


class ClusterPosition(enum.Enum):
    """Which position of the kept cluster becomes the keyframe's observation."""

    CENTROID = "centroid"  # score-weighted centroid of the cluster
    BEST = "best"  # the best-ranked member (the cluster only vouches for it)


@dataclass(frozen=True)
class FilterConf:
    """DBSCAN settings. ``eps`` is ``eps_strides`` tile strides, so it scales with the pack."""

    eps_strides: float = 1.5
    min_samples: int = 2  # a cluster needs two mutually close candidates: singletons are noise
    enabled: bool = True  # False: every candidate kept (an ablation; the NF baseline uses the top-1)
    size: ClusterSize = ClusterSize.RANK_WEIGHTED  # measured: fewer wrong clusters than COUNT on sim flights
    position: ClusterPosition = ClusterPosition.BEST  # measured on bench/table2.py: 9.4 vs 13.9 m ATE


@dataclass(frozen=True)
class FilteredObservation:
    """The VPR observation of one keyframe after filtering: a map position with its covariance."""

    en_map: F64  # (2,) easting, northing in the pack CRS
    cov: F64  # (2, 2) m^2
    keep: NDArray[np.bool_]  # (K,) candidates kept
    labels: NDArray[np.int64]  # (K,) DBSCAN labels (-1 noise)
    n_kept: int


def filter_candidates(
    en_map: F64, scores: F64 | None, stride_m: float, conf: FilterConf = FilterConf()
) -> FilteredObservation | None:
    """Keep the largest DBSCAN cluster of candidate positions ``en_map`` (K, 2), best first.

    Ties between equally large clusters go to the one with the best-ranked member (retrieval order
    carries the matcher's confidence). Returns ``None`` when every candidate is a singleton.
    With ``conf.enabled`` False every candidate is kept (NF baseline).
    """
    en = np.asarray(en_map, dtype=float).reshape(-1, 2)
    k = len(en)
    if k == 0:
        return None
    w = _weights(scores, k)
    if not conf.enabled:
        keep = np.ones(k, dtype=bool)
        labels = np.zeros(k, dtype=np.int64)
    else:
        if stride_m <= 0:
            raise ValueError(f"stride_m must be positive, got {stride_m}")
        from sklearn.cluster import DBSCAN  # lazily: sklearn is most of a short command's start-up

        labels = DBSCAN(eps=conf.eps_strides * stride_m, min_samples=conf.min_samples).fit_predict(en)
        labels = labels.astype(np.int64)
        clusters = [c for c in np.unique(labels) if c >= 0]
        if not clusters:
            return None
        rank_w = 1.0 / (1.0 + np.arange(k))

        def size(c: int) -> tuple[float, int]:
            m = labels == c
            main = float(m.sum()) if ClusterSize(conf.size) is ClusterSize.COUNT else float(rank_w[m].sum())
            return (main, -int(np.argmax(m)))  # among equals, the one holding the best rank

        best = max(clusters, key=size)
        keep = labels == best
    pts, ww = en[keep], w[keep]
    ww = ww / ww.sum()
    centre = ww @ pts
    d = pts - centre
    spread = (d * ww[:, None]).T @ d
    if ClusterPosition(conf.position) is ClusterPosition.BEST:
        centre = en[int(np.argmax(keep))].copy()
    quant = stride_m**2 / 12.0 if stride_m > 0 else 0.0
    cov = spread + quant * np.eye(2)
    return FilteredObservation(en_map=centre, cov=cov, keep=keep, labels=labels, n_kept=int(keep.sum()))


def _weights(scores: F64 | None, k: int) -> F64:
    """Positive weights from retrieval scores; uniform when scores are absent or not comparable."""
    if scores is None:
        return np.ones(k)
    s = np.asarray(scores, dtype=float).reshape(-1)
    if len(s) != k or not np.all(np.isfinite(s)):
        return np.ones(k)
    s = s - s.min()
    if s.max() <= 0:
        return np.ones(k)
    # Shifted so the worst kept candidate still counts: scores are similarities, not probabilities.
    return 0.5 + s / s.max()
