"""Large packs (city-size maps, ~1e5..1e6 tiles): an approximate index chosen by size, PCA fitted on a
sample, and search restricted to a region around a prior position.

Sizing (bench/scale.py measures all of it). A 1,000 km^2 map at a 40 m stride has ~625,000 tiles. VLAD is
8192..49152-D, so descriptors are PCA-whitened first (``dim`` 256: AnyLoc/NetVLAD practice; whitening
also improves recall because it down-weights the bursty directions shared by all tiles). Whitened
descriptors are close to isotropic, the worst case for indices that prune by partitioning space or by
graph navigation, so the large-pack index does not prune; it makes the full scan cheap:

``n < flat_max``      exact ``IndexFlatIP`` (brute force: fast enough and nothing is lost).
``n < scan_max``      ``PQ{d/4}x4fs,Refine(SQfp16)``: every tile's 4-bit product-quantised code (d/8 bytes)
                      is scored with SIMD fast-scan (faiss FastScan: look-up tables in registers), and the
                      best ``k_factor * k`` (1280 for k=10) candidates are re-ranked exactly with float16
                      copies of the vectors. Measured at 625k tiles x 256-D with isotropic distractors and
                      800 real-map queries: 0.0 points of Recall@1 lost against exact search with
                      k_factor 64 (0.25 with 32), 0.6 with 64 on bench/scale.py's 500 queries, about 2 ms
                      of one core per query; k_factor 128 leaves margin for ~0.5 ms more. IVF1024 (37% of
                      the lists probed, 8-bit PQ) lost 2.6 points and HNSW32 (efSearch 256) 11 points, both
                      slower. Memory per tile at d=256: 32 (codes) + 512 (fp16) bytes, so 625k tiles
                      ~ 0.34 GB.
otherwise             the same behind ``IVF{2 sqrt(n)}`` probing 30% of the lists (beyond ~4M tiles the
                      fp16 copies alone exceed a 2 GB board: split the map into packs instead).

Region restriction (:class:`RegionSearch`, used by the runtime's keyframe query): once the fusion is
anchored by a trusted alignment it passes the fused position and covariance; the tiles within ``n_sigma``
standard deviations (plus half a footprint) are scored exactly (their vectors are reconstructed from the
index: a few hundred dot products, found through a (row, col) grid, so the cost is the region's, not the
pack's), and the whole map is searched when there is no prior, the prior is vague, or the regional best is
weak: not a distinct peak (:class:`RegionConf`). Measured on the bench/scale.py real-map set (256-D whitened
VLAD, 800 queries, threshold 3): a right prior is answered from the region for ~85% of queries, a wrong one
for ~1.5% (the rest fall back to the whole map).
Nothing here imports rasterio or dask.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any

import faiss
import numpy as np
from numpy.typing import NDArray

from runtime.vpr.pca import Pca

F32 = NDArray[np.float32]
I64 = NDArray[np.int64]


@dataclass(frozen=True)
class LargeIndexConf:
    flat_max: int = 20_000  # below this, exact search
    # HNSW below this (and above flat_max); 0: never. Measured on 625k whitened 256-D descriptors: HNSW32
    # lost 11 points of Recall@1 at efSearch 256 (graph search fails in high intrinsic dimension).
    hnsw_max: int = 0
    hnsw_m: int = 32
    hnsw_ef_search: int = 128
    # Below this, a 4-bit PQ fast-scan of every tile + fp16 re-ranking; above, an IVF in front of it.
    scan_max: int = 4_000_000
    nlist: int | None = None  # IVF only. None: 2 sqrt(n), capped so that every list trains on >= 39 vectors
    nprobe: int | None = None  # None: probe_frac of the lists
    probe_frac: float = 0.3
    pq_m: int | None = None  # 4-bit sub-quantisers; None: d / 4 (4-D sub-vectors, d / 8 bytes per tile)
    k_factor: int = 128  # re-rank k_factor * k PQ candidates with the fp16 vectors
    train_max: int = 200_000  # vectors used to train the quantisers


def factory_string(n: int, d: int, conf: LargeIndexConf = LargeIndexConf()) -> str:
    """The faiss ``index_factory`` description chosen for ``n`` vectors of dimension ``d``."""
    if n < conf.flat_max:
        return "Flat"
    if n < conf.hnsw_max:
        return f"HNSW{conf.hnsw_m},Flat"
    m = conf.pq_m or max(2, d // 4)
    while m > 1 and (d % m or m % 2):  # sub-vectors must tile the vector; fast-scan packs codes in pairs
        m -= 1
    pq = f"PQ{m}x4fs,Refine(SQfp16)"
    if n < conf.scan_max:
        return pq
    nlist = conf.nlist or int(2 * math.sqrt(n))
    nlist = max(1, min(nlist, min(n, conf.train_max) // 39))
    return f"IVF{nlist},{pq}"


def build_large_index(
    x: NDArray[np.floating], conf: LargeIndexConf = LargeIndexConf(), *, seed: int = 0
) -> faiss.Index:
    """Train (on at most ``conf.train_max`` rows) and fill the size-appropriate inner-product index."""
    x = np.ascontiguousarray(x, dtype=np.float32)
    n, d = x.shape
    spec = factory_string(n, d, conf)
    index = faiss.index_factory(d, spec, faiss.METRIC_INNER_PRODUCT)
    if not index.is_trained:
        rng = np.random.default_rng(seed)
        train = x if n <= conf.train_max else x[np.sort(rng.choice(n, conf.train_max, replace=False))]
        index.train(train)
    # Add in slices: faiss copies its input, so one call would double peak memory on big packs.
    for i in range(0, n, 65536):
        index.add(x[i : i + 65536])
    set_large_params(index, conf)
    return index


def set_large_params(index: faiss.Index, conf: LargeIndexConf = LargeIndexConf()) -> None:
    """Search-time settings (not all are serialised by faiss): efSearch, nprobe, refine k_factor."""
    idx = faiss.downcast_index(index)
    if isinstance(idx, faiss.IndexRefine):
        idx.k_factor = float(conf.k_factor)
    hnsw = idx if isinstance(idx, faiss.IndexHNSW) else None
    if hnsw is not None:
        hnsw.hnsw.efSearch = conf.hnsw_ef_search
    ivf = faiss.try_extract_index_ivf(idx)
    if ivf is not None:
        ivf.nprobe = conf.nprobe or max(1, math.ceil(conf.probe_frac * ivf.nlist))


def fit_pca_sampled(
    x: NDArray[np.floating], dim: int, *, whiten: bool = True, max_rows: int = 20_000, seed: int = 0
) -> Pca:
    """:meth:`Pca.fit` on at most ``max_rows`` random rows: the SVD of all rows of a 625k x 8192 matrix
    does not fit a ground station, and ~20k rows pin down 256 principal axes well."""
    n = len(x)
    rows = np.arange(n) if n <= max_rows else np.sort(np.random.default_rng(seed).choice(n, max_rows, replace=False))
    return Pca.fit(np.asarray(x[rows], np.float32), dim, whiten)


def index_bytes(index: faiss.Index) -> int:
    """Size of the serialised index (what a pack carries and, for these index types, about what it
    occupies in RAM)."""
    return int(faiss.serialize_index(index).nbytes)


# --- region restriction ------------------------------------------------------------------------------
def reconstruct(index: faiss.Index, ids: NDArray[np.integer]) -> F32:
    """The stored vectors of ``ids`` (fp16 re-ranking copies for IVF-PQ + Refine, the vectors themselves
    for flat and HNSW)."""
    sel: NDArray[np.int64] = np.ascontiguousarray(ids, dtype=np.int64)
    idx = faiss.downcast_index(index)
    ivf = faiss.try_extract_index_ivf(idx)
    if isinstance(idx, faiss.IndexRefine):
        idx = faiss.downcast_index(idx.refine_index)
    elif ivf is not None:
        ivf.make_direct_map(True)  # IVF alone: lossy PQ reconstruction, still a fair regional ranking
    if len(sel) == 0:
        return np.zeros((0, index.d), np.float32)
    return np.asarray(idx.reconstruct_batch(sel), np.float32)


class RegionOutcome(enum.Enum):
    """How a :class:`RegionSearch` answered (recorded per keyframe by the runtime)."""

    REGION = "region"  # from the tiles near the prior
    NO_PRIOR = "no-prior"  # no trusted prior yet: whole map
    OFF = "off"  # disabled, or the pack is below ``min_pack_tiles``: whole map
    VAGUE = "vague"  # the prior's radius exceeds ``max_radius_m``: whole map
    FEW_TILES = "few-tiles"  # too few tiles near the prior to judge the result: whole map
    WEAK = "weak"  # the regional best is not a distinct peak: whole map


@dataclass(frozen=True)
class RegionConf:
    """Region restriction around a position prior (see :class:`RegionSearch`).

    Radius: ``n_sigma`` standard deviations of the prior along its worst axis plus half a tile footprint (a
    tile is relevant while the drone may be over it), at least ``min_radius_strides`` strides (so that the
    region holds tiles that do not overlap the best one, which the weak test needs), at most
    ``max_radius_m`` (a vaguer prior saves nothing: whole map).

    Weak (fall back to the whole map): the best regional tile must stand out as a *distinct peak*. Its
    margin over the best regional tile that does not overlap it (centres more than a footprint apart), in
    robust standard deviations of the regional scores (1.4826 MAD), must be at least ``min_margin_z``. Around
    the true place the matching tile and its overlapping neighbours rise far above the rest of the region;
    in a region that does not contain the place every tile is background, and the best one is only the
    maximum of a few hundred background scores, with a runner-up just below it. The statistic is a ratio of
    score differences, so it does not depend on the descriptor's score scale (bench/scale.py measures the
    two distributions and the threshold). ``min_score`` (cosine, off by default) adds an absolute floor.
    """

    enabled: bool = True
    # Below this many tiles the exact whole-map search is already sub-millisecond and lets the DBSCAN filter
    # see the whole map's candidates; the restriction pays off on large packs (time and far aliases).
    min_pack_tiles: int = 20_000
    n_sigma: float = 3.0
    min_radius_strides: float = 4.0
    max_radius_m: float = 1500.0
    min_tiles: int = 16
    min_margin_z: float = 3.0
    min_score: float = -1.0


@dataclass(frozen=True)
class RegionResult:
    ids: I64  # (k,) tile ids, best first
    scores: F32  # (k,) cosine scores
    regional: bool  # True: answered from the region; False: the whole map was searched
    outcome: RegionOutcome = RegionOutcome.NO_PRIOR
    row: int = 0  # which query descriptor (of several headings) won
    radius_m: float | None = None
    margin_z: float | None = None  # the distinct-peak statistic of the regional search, when computed

    def record(self) -> dict[str, Any]:
        """What the runtime logs per keyframe."""
        return {"outcome": self.outcome.value, "radius_m": self.radius_m, "margin_z": self.margin_z}


def peak_margin_z(scores: NDArray[np.floating], en: NDArray[np.floating], separation_m: float) -> float | None:
    """The distinct-peak statistic of :class:`RegionConf` for regional ``scores`` of tiles at ``en`` (n, 2):
    (best - best of the tiles more than ``separation_m`` from it) / (1.4826 MAD of the scores). ``None`` when
    no tile is that far from the best."""
    s = np.asarray(scores, np.float64)
    b = int(np.argmax(s))
    far = np.sum((np.asarray(en, np.float64) - np.asarray(en, np.float64)[b]) ** 2, axis=1) > separation_m**2
    if not far.any():
        return None
    spread = 1.4826 * float(np.median(np.abs(s - np.median(s))))
    return float((s[b] - s[far].max()) / max(spread, 1e-9))


class RegionSearch:
    """Top-k tiles for query descriptors, searching the tiles near a position prior first (exactly: their
    vectors are reconstructed from the index, a few hundred dot products) and the whole map through
    ``index`` otherwise (see :class:`RegionConf` for the radius and the weak test). Tiles are found through
    a dense (row, col) -> id grid, so a regional search costs the region, not the pack."""

    def __init__(self, index: faiss.Index, grid: Any, tiles: Any, conf: RegionConf = RegionConf()) -> None:
        self.index = index
        self.conf = conf
        self.stride = float(grid.stride_m)
        self.footprint = float(grid.footprint_m)
        self._e0 = float(grid.origin_e) + self.footprint / 2
        self._n0 = float(grid.origin_n) - self.footprint / 2
        self._east = np.asarray(tiles.easting, np.float64)
        self._north = np.asarray(tiles.northing, np.float64)
        self._cell = np.full((int(grid.n_rows), int(grid.n_cols)), -1, np.int64)
        self._cell[np.asarray(tiles.row), np.asarray(tiles.col)] = np.arange(len(self._east))
        self.active = conf.enabled and len(self._east) >= conf.min_pack_tiles

    def radius(self, prior_cov: NDArray[np.floating]) -> float:
        """Search radius (m) for a prior with this (2, 2) covariance (m^2)."""
        c = np.asarray(prior_cov, np.float64)[:2, :2]
        sigma = math.sqrt(max(float(np.linalg.eigvalsh(0.5 * (c + c.T)).max()), 0.0))
        return max(self.conf.n_sigma * sigma + self.footprint / 2, self.conf.min_radius_strides * self.stride)

    def tiles_within(self, e: float, n: float, radius_m: float) -> I64:
        """Ids of tiles whose centres lie within ``radius_m`` of (e, n)."""
        rows, cols = self._cell.shape
        c0 = max(0, math.floor((e - radius_m - self._e0) / self.stride))
        c1 = min(cols - 1, math.ceil((e + radius_m - self._e0) / self.stride))
        r0 = max(0, math.floor((self._n0 - (n + radius_m)) / self.stride))
        r1 = min(rows - 1, math.ceil((self._n0 - (n - radius_m)) / self.stride))
        if c1 < c0 or r1 < r0:
            return np.zeros(0, np.int64)
        ids = self._cell[r0 : r1 + 1, c0 : c1 + 1].ravel()
        ids = ids[ids >= 0]
        d2 = (self._east[ids] - e) ** 2 + (self._north[ids] - n) ** 2
        return np.asarray(ids[d2 <= radius_m**2], np.int64)

    def search(
        self,
        q: NDArray[np.floating],
        k: int,
        prior: tuple[NDArray[np.floating], NDArray[np.floating]] | None = None,
    ) -> RegionResult:
        """Best top-``k`` over the rows of ``q`` (B, d) (e.g. the views of several headings), best first.
        ``prior``: (easting/northing (2,), covariance (2, 2)) in the pack CRS, or ``None``."""
        qv = np.ascontiguousarray(np.atleast_2d(np.asarray(q, np.float32)))
        if not self.active:
            return self._whole_map(qv, k, RegionOutcome.OFF)
        if prior is None:
            return self._whole_map(qv, k, RegionOutcome.NO_PRIOR)
        en, cov = np.asarray(prior[0], np.float64).reshape(-1)[:2], prior[1]
        radius = self.radius(cov)
        if radius > self.conf.max_radius_m:
            return self._whole_map(qv, k, RegionOutcome.VAGUE, radius)
        cand = self.tiles_within(float(en[0]), float(en[1]), radius)
        if len(cand) < max(2, self.conf.min_tiles):
            return self._whole_map(qv, k, RegionOutcome.FEW_TILES, radius)
        s_all = reconstruct(self.index, cand) @ qv.T  # (n, B)
        row = int(np.argmax(s_all.max(axis=0)))
        s = s_all[:, row]
        margin = peak_margin_z(s, np.stack([self._east[cand], self._north[cand]], axis=1), self.footprint)
        if margin is None:
            return self._whole_map(qv, k, RegionOutcome.FEW_TILES, radius)
        top = np.argsort(-s, kind="stable")[: max(1, k)]
        if margin < self.conf.min_margin_z or float(s[top[0]]) < self.conf.min_score:
            return self._whole_map(qv, k, RegionOutcome.WEAK, radius, margin)
        return RegionResult(cand[top], s[top].astype(np.float32), True, RegionOutcome.REGION, row, radius, margin)

    def _whole_map(
        self, qv: F32, k: int, outcome: RegionOutcome, radius: float | None = None, margin: float | None = None
    ) -> RegionResult:
        kk = max(1, min(int(k), int(self.index.ntotal)))
        scores, ids = self.index.search(qv, kk)
        row = int(np.argmax(scores[:, 0]))
        keep = ids[row] >= 0
        return RegionResult(
            ids[row][keep].astype(np.int64), scores[row][keep].astype(np.float32), False, outcome, row, radius, margin
        )


def search_near(
    index: faiss.Index,
    q: NDArray[np.floating],
    k: int,
    *,
    grid: Any,
    tiles: Any,
    prior: tuple[NDArray[np.floating], NDArray[np.floating]] | None,
    conf: RegionConf = RegionConf(),
) -> RegionResult:
    """One-off :meth:`RegionSearch.search` (the runtime keeps a :class:`RegionSearch` per pack)."""
    return RegionSearch(index, grid, tiles, conf).search(q, k, prior)


__all__ = [
    "LargeIndexConf",
    "RegionConf",
    "RegionOutcome",
    "RegionResult",
    "RegionSearch",
    "build_large_index",
    "factory_string",
    "fit_pca_sampled",
    "index_bytes",
    "peak_margin_z",
    "reconstruct",
    "retrieve_near",
    "search_near",
    "set_large_params",
]


def retrieve_near(
    retriever: Any,
    view: Any,
    prior: tuple[NDArray[np.floating], NDArray[np.floating]] | None,
    k: int = 10,
    conf: RegionConf = RegionConf(),
) -> RegionResult:
    """:func:`search_near` for a :class:`runtime.vpr.retrieval.Retriever` and a prepared view (or tile-like
    image): describe once, search the region around the prior first."""
    desc = retriever.describe([view])
    return search_near(
        retriever.index, desc, k, grid=retriever.pack.grid, tiles=retriever.pack.tiles, prior=prior, conf=conf
    )
