"""faiss inner-product search over unit descriptors (cosine similarity): exact and approximate.

``FLAT`` (``IndexFlatIP``) is exact and the default: at pack sizes up to ~1e4 tiles it is already well
under the paper's 1.8 ms matching time. For large packs ``HNSW`` (graph, no training, works at any size)
or ``IVFPQ`` (inverted lists + product quantisation, needs ``>= 39 * nlist`` training vectors; pair with
PCA to keep codes short) trade a little recall for speed and memory (bench/vpr.py measures both).
Indices are stored in the pack as ``faiss.serialize_index`` bytes.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any

import faiss
import numpy as np
from numpy.typing import NDArray

from runtime.errors import ConfigError

F32 = NDArray[np.float32]


class IndexKind(enum.Enum):
    FLAT = "flat"
    HNSW = "hnsw"
    IVFPQ = "ivfpq"
    AUTO = "auto"  # chosen by pack size (flat / HNSW / IVF-PQ + fp16 re-ranking): runtime.vpr.large


@dataclass(frozen=True)
class IndexConf:
    kind: IndexKind = IndexKind.FLAT
    hnsw_m: int = 32
    hnsw_ef_construction: int = 80
    hnsw_ef_search: int = 64
    ivf_nlist: int | None = None  # None: about 4 sqrt(n)
    ivf_nprobe: int = 16
    pq_m: int | None = None  # sub-quantisers; None: dim/4 rounded to a divisor of dim
    pq_bits: int = 8
    pq_refine: int = 0  # > 0: re-rank this many times k PQ candidates exactly (keeps the vectors in memory)


def build_index(x: NDArray[np.floating], conf: IndexConf) -> faiss.Index:
    x = np.ascontiguousarray(x, dtype=np.float32)
    n, d = x.shape
    index: faiss.Index
    if conf.kind is IndexKind.AUTO:
        from runtime.vpr.large import build_large_index

        return build_large_index(x)
    if conf.kind is IndexKind.FLAT:
        index = faiss.IndexFlatIP(d)
    elif conf.kind is IndexKind.HNSW:
        index = faiss.IndexHNSWFlat(d, conf.hnsw_m, faiss.METRIC_INNER_PRODUCT)
        index.hnsw.efConstruction = conf.hnsw_ef_construction
        index.hnsw.efSearch = conf.hnsw_ef_search
    else:
        nlist = conf.ivf_nlist or max(1, int(4 * math.sqrt(n)))
        m = conf.pq_m or _divisor_near(d, max(1, d // 4))
        if d % m:
            raise ConfigError("pq_m", f"{m} sub-quantisers must divide the descriptor dimension {d}")
        need = max(39 * nlist, 2**conf.pq_bits)
        if n < need:
            raise ConfigError(
                "index",
                f"IVF-PQ with nlist={nlist} needs >= {need} descriptors to train, the pack has {n}",
                hint="use --index flat or hnsw for small packs",
            )
        quant = faiss.IndexFlatIP(d)
        index = faiss.IndexIVFPQ(quant, d, nlist, m, conf.pq_bits, faiss.METRIC_INNER_PRODUCT)
        index.train(x)
        index.nprobe = conf.ivf_nprobe
        if conf.pq_refine > 0:
            index = faiss.IndexRefineFlat(index)
            index.k_factor = float(conf.pq_refine)
    index.add(x)
    return index


# an exact index over more float32 bytes than this holds the vectors in float16 instead: the pack stores its
# descriptors in float16 (VprConf.float16), so nothing is lost, and a 100 km^2 map of 8192-D VLAD (62,500
# tiles) needs 1 GB instead of 2
EXACT_F32_BYTES = 512 << 20
_ADD_ROWS = 8192  # rows converted and added at a time: bounded peak memory beside the stored array


def exact_index(x: Any) -> faiss.Index:
    """Exact inner-product search over the rows of ``x`` (an array, or anything sliceable along its rows with a
    ``shape``): ``IndexFlatIP`` (float32, BLAS), or over
    :data:`EXACT_F32_BYTES` a float16 ``IndexScalarQuantizer`` (the same scores on float16 descriptors)."""
    n, d = x.shape
    index: faiss.Index
    if n * d * 4 <= EXACT_F32_BYTES:
        index = faiss.IndexFlatIP(d)
    else:
        index = faiss.IndexScalarQuantizer(d, faiss.ScalarQuantizer.QT_fp16, faiss.METRIC_INNER_PRODUCT)
    for i in range(0, n, _ADD_ROWS):
        index.add(np.ascontiguousarray(x[i: i + _ADD_ROWS], dtype=np.float32))
    return index


def exact_index_bytes(n: int, d: int) -> int:
    """What :func:`exact_index` holds for ``n`` vectors of dimension ``d``."""
    return n * d * (4 if n * d * 4 <= EXACT_F32_BYTES else 2)


def _divisor_near(d: int, target: int) -> int:
    divs = [k for k in range(1, d + 1) if d % k == 0]
    return min(divs, key=lambda k: (abs(k - target), k))


def serialize(index: faiss.Index) -> bytes:
    return bytes(faiss.serialize_index(index).tobytes())


def deserialize(blob: bytes, conf: IndexConf | None = None) -> faiss.Index:
    index = faiss.deserialize_index(np.frombuffer(blob, dtype=np.uint8))
    if conf is not None:
        set_search_params(index, conf)
    return index


def set_search_params(index: faiss.Index, conf: IndexConf) -> None:
    if conf.kind is IndexKind.AUTO:
        from runtime.vpr.large import set_large_params

        set_large_params(index)
        return
    if isinstance(index, faiss.IndexHNSW):
        index.hnsw.efSearch = conf.hnsw_ef_search
    if isinstance(index, faiss.IndexRefine):
        index.k_factor = float(max(1, conf.pq_refine))
        index = index.base_index
    ivf = faiss.try_extract_index_ivf(index)
    if ivf is not None:
        ivf.nprobe = conf.ivf_nprobe


def search(index: faiss.Index, q: NDArray[np.floating], k: int) -> tuple[NDArray[np.int64], F32]:
    """(ids, scores) best first, each (Q, k'); k' = min(k, ntotal). Missing results (-1) are dropped by
    truncating to the smallest count any query got."""
    q = np.ascontiguousarray(np.atleast_2d(q), dtype=np.float32)
    k = max(1, min(int(k), int(index.ntotal)))
    scores, ids = index.search(q, k)
    return ids.astype(np.int64), scores.astype(np.float32)
