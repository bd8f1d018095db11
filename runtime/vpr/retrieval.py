"""Retrieval against a map pack: load the pack's extractor, vocabulary, PCA and index once, then describe
and search query views (FoundLoc Sec. III-B; the runtime pipeline calls :meth:`Retriever.retrieve` per
keyframe). Nothing here imports rasterio or dask.

Pack contents written by ``mapbuild vocab`` / ``mapbuild describe`` (stage configs in the manifest):

``vocab`` stage     array ``vpr/vocab`` (K, D) float32 unit centres; config: the resolved VPR config,
                    ``extractor`` (identity) and ``vocab_sha256``.
``describe`` stage  array ``vpr/descriptors`` (N, d) float16/32, row = tile id; with PCA also
                    ``vpr/pca_mean`` (D,) and ``vpr/pca_components`` (d, D); config adds ``pca_sha256``.
``index`` stage     blob ``vpr/index.faiss`` (``faiss.serialize_index``) when the index is approximate;
                    the exact ``IndexFlatIP`` is rebuilt from the descriptors at load (same bytes).

:meth:`Retriever.query` re-ranks the VLAD shortlist by spatial verification against the pack's tile images
(:mod:`runtime.vpr.verify`, beyond the paper) when the heading is known and the pack has its tile images.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from runtime.camera import PinholeRadTan
from runtime.errors import PackIncompleteError, PackIntegrityError
from runtime.features.extractor import Extractor, ExtractorConf, Precision, check_identity, make_extractor
from runtime.timing import StageClock
from runtime.vpr import index as vindex
from runtime.vpr.conf import VprConf, conf_from_dict
from runtime.vpr.pca import Pca
from runtime.vpr.prepare import PreparedView, ViewCentre, prepare_view
from runtime.vpr.verify import HeadingFound, Verification, Verified, Verifier, VerifyConf, rerank
from runtime.vpr.vlad import vlad

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

VOCAB_ARRAY = "vpr/vocab"
DESC_ARRAY = "vpr/descriptors"
PCA_MEAN = "vpr/pca_mean"
PCA_COMPONENTS = "vpr/pca_components"
INDEX_BLOB = "vpr/index.faiss"


def feature_keep_mask(
    extractor: Extractor, valid: NDArray[np.bool_] | None, min_frac: float
) -> NDArray[np.bool_] | None:
    """Features whose support is at least ``min_frac`` valid (``None``: keep all). Patches that saw
    only the black outside of a rotated/rectified view would otherwise be aggregated as content."""
    if valid is None or valid.all():
        return None
    h, w = extractor.conf.input_hw
    m = cv2.resize(valid.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    k = max(1, extractor.support_px)
    frac = cv2.blur(m, (k, k), borderType=cv2.BORDER_CONSTANT)
    pos = np.clip(np.round(extractor.positions).astype(int), 0, [w - 1, h - 1])
    keep = frac[pos[:, 1], pos[:, 0]] >= min_frac
    # An almost empty view: describing everything beats describing nothing.
    return keep if keep.sum() >= max(8, 0.05 * len(keep)) else None


def nonblack(image: NDArray[np.uint8]) -> NDArray[np.bool_] | None:
    """Pixels that are not exactly (0, 0, 0), the tiler's no-data fill; ``None`` when there is none."""
    black = (image[..., :3] == 0).all(axis=2)
    return ~black if black.any() else None


def describe(
    extractor: Extractor,
    centres: F32,
    conf: VprConf,
    pca: Pca | None,
    images: list[NDArray[np.uint8]],
    valids: list[NDArray[np.bool_] | None] | None = None,
    clock: StageClock | None = None,
) -> F32:
    """(B, d) global descriptors (VLAD, then PCA when the pack has one) of a batch of views; ``clock`` times
    the stages ``extract`` (the backbone) and ``vlad``."""
    clock = clock if clock is not None else StageClock()
    with clock("extract"):
        feats = extractor.extract_batch(images)
    with clock("vlad"):
        out = []
        for i, f in enumerate(feats):
            keep = feature_keep_mask(extractor, valids[i], conf.query.min_valid_patch) if valids else None
            out.append(vlad(f if keep is None else f[keep], centres, conf.vlad))
        d = np.stack(out)
        return pca.apply(d) if pca is not None else d


@dataclass(frozen=True)
class QueryResult:
    tile_ids: NDArray[np.int64]
    scores: F32
    en_map: F64  # (k, 2) tile centres in the pack CRS
    lonlat: F64  # (k, 2)
    heading_deg: float  # heading used (given, or the best of the tried ones)
    view: PreparedView
    seconds: dict[str, float] = field(default_factory=dict)
    # spatial verification (runtime.vpr.verify), None when it did not run: per returned tile, its cell's
    # correlation score and the view's nadir position at the correlation peak
    verified: Verified | None = None
    heading_found: HeadingFound | None = None  # the whole-map screen's heading search, when it chose the heading


class Retriever:
    """A pack's VPR model, loaded once. ``retrieve(view, k)`` is all the runtime needs per keyframe."""

    def __init__(
        self, pack: Any, conf: VprConf, extractor: Extractor, centres: F32, pca: Pca | None, index: Any,
        verify: VerifyConf | None = None,
    ) -> None:
        self.pack = pack
        self.conf = conf
        self.extractor = extractor
        self.centres = centres
        self.pca = pca
        self.index = index
        self.verifier = Verifier(pack, verify or VerifyConf())

    # --- loading -------------------------------------------------------------------------------------
    @classmethod
    def from_pack(
        cls,
        pack: Any,
        *,
        extractor: Extractor | None = None,
        precision: Precision | None = None,
        threads: int | None = None,
        exact: bool = False,
        compile: bool | None = None,
        verify: VerifyConf | None = None,
        memory_mb: float | None = None,
    ) -> Retriever:
        """Load from a :class:`runtime.pack.MapPack` (or its path). ``extractor`` overrides the pack's own
        (it must have the same identity); ``precision``/``compile`` tune the pack's own; ``threads`` is recorded
        in its configuration for the entry point to apply (:func:`runtime.features.tuning.tune_process`: thread
        counts are the process's); ``exact`` ignores an approximate index; ``verify`` configures the
        spatial verification of :meth:`query` (default :class:`VerifyConf`)."""
        if isinstance(pack, (str, Path)):
            from runtime.pack import MapPack

            pack = MapPack.open(pack)
        hint = "run `mapbuild describe PACK` (or `mapbuild build`)"
        vst = pack.require_stage("vocab", hint="run `mapbuild vocab PACK` then `mapbuild describe PACK`")
        dst = pack.require_stage("describe", hint=hint)
        conf = conf_from_dict(VprConf, dst["vpr"])
        if extractor is None:
            ec: ExtractorConf = conf.extractor
            if precision is not None:
                ec = replace(ec, precision=precision)
            if threads is not None:
                ec = replace(ec, threads=threads)
            if compile is not None:
                ec = replace(ec, compile=compile)
            extractor = make_extractor(ec)
        check_identity(dst["extractor"], extractor.identity)
        centres = np.asarray(pack.load(VOCAB_ARRAY), dtype=np.float32)
        if vst.get("vocab_sha256") != dst.get("vocab_sha256"):
            raise PackIncompleteError(
                f"{pack.path}: descriptors were computed with another vocabulary",
                hint="rerun `mapbuild describe PACK --overwrite`",
            )
        pca = None
        if pack.has_array(PCA_MEAN):
            pca = Pca(
                np.asarray(pack.load(PCA_MEAN), np.float32),
                np.asarray(pack.load(PCA_COMPONENTS), np.float32),
                bool(conf.pca.whiten),
            )
            if pca.hash != dst.get("pca_sha256"):
                raise PackIntegrityError(
                    f"{pack.path}: the PCA arrays do not match the describe stage's record",
                    hint="rerun `mapbuild describe PACK --overwrite`",
                )
        ist = pack.stages.get("index")
        vc = verify or VerifyConf()
        approximate = not exact and ist is not None and pack.has_blob(INDEX_BLOB)
        if memory_mb is not None:
            check_memory(pack, approximate, vc, memory_mb)
        if approximate:
            index = vindex.deserialize(pack.blob(INDEX_BLOB), conf_from_dict(vindex.IndexConf, ist["index"]))
        else:
            # Only the exact index needs the descriptors in RAM (an approximate one holds its own codes).
            # read in slices, each checked against the pack's hashes: the float16 array is not held beside the index
            index = vindex.exact_index(pack.checked(DESC_ARRAY))
        return cls(pack, conf, extractor, centres, pca, index, vc)

    # --- per query -----------------------------------------------------------------------------------
    @property
    def tile_px(self) -> int:
        return int(self.pack.grid.tile_px)

    @property
    def m_per_px(self) -> float:
        return float(self.pack.grid.gsd_m)

    def prepare(self, image: NDArray[np.uint8], **kwargs: Any) -> PreparedView:
        """:func:`runtime.vpr.prepare.prepare_view` at this pack's tile size and ground resolution."""
        kwargs.setdefault("out_px", self.tile_px)
        kwargs.setdefault("m_per_px", self.m_per_px)
        return prepare_view(image, **kwargs)

    def describe(self, views: list[PreparedView | NDArray[np.uint8]], clock: StageClock | None = None) -> F32:
        imgs = [v.image if isinstance(v, PreparedView) else v for v in views]
        # Plain arrays (e.g. tile crops) get the same rule as the pack's tiles: exact black is no-data fill.
        valids = [v.valid if isinstance(v, PreparedView) else nonblack(v) for v in views]
        return describe(self.extractor, self.centres, self.conf, self.pca, imgs, valids, clock)

    def search(self, desc: F32, k: int) -> tuple[NDArray[np.int64], F32]:
        ids, scores = vindex.search(self.index, desc, k)
        return ids, scores

    def retrieve(self, view: PreparedView | NDArray[np.uint8], k: int = 10) -> tuple[NDArray[np.int64], F32]:
        """Top-``k`` tile ids (= rows of the pack's tile table) and cosine scores, best first."""
        ids, scores = self.search(self.describe([view]), k)
        keep = ids[0] >= 0
        return ids[0][keep], scores[0][keep]

    def query(
        self,
        image: NDArray[np.uint8],
        *,
        camera: PinholeRadTan | None = None,
        heading_deg: float | None = None,
        agl_m: float | None = None,
        R_world_cam: F64 | None = None,
        k: int = 10,
        centre: ViewCentre = ViewCentre.NADIR,
    ) -> QueryResult:
        """Prepare (north-up, rescaled when ``camera`` and ``agl_m`` are known), describe, search. With no
        heading (and no ``R_world_cam``) the whole-map screen's heading search picks one
        (:meth:`Verifier.heading_search`), or, on a map too large to screen at once,
        ``conf.query.n_rotations`` headings are tried and the one whose best VLAD match scores highest is
        kept. With a known (or screened) heading the VLAD top ``verify.top_k`` (at least ``k``) are
        re-ranked by spatial verification (:mod:`runtime.vpr.verify`) before the best ``k`` are returned."""
        clock = StageClock()
        known = heading_deg is not None or R_world_cam is not None
        found = None
        if not known and self.verifier.searches_heading:
            with clock("heading_search"):
                found = self.verifier.heading_search(
                    self.prepare(image, camera=camera, heading_deg=0.0, agl_m=agl_m, centre=centre))
            if found is not None:
                heading_deg, known = found.angle_deg, True
        if known:
            headings: list[float | None] = [heading_deg]
        else:
            n = max(1, self.conf.query.n_rotations)
            headings = [360.0 * i / n for i in range(n)]
        with clock("prepare"):
            views = [self.prepare(image, camera=camera, heading_deg=h, agl_m=agl_m, R_world_cam=R_world_cam,
                                  centre=centre) for h in headings]
        desc = self.describe(list(views), clock)
        with clock("search"):
            ids, scores = self.search(desc, self.shortlist(k, known))
        best = int(np.argmax(scores[:, 0]))
        keep = ids[best] >= 0
        tid, sc = ids[best][keep], scores[best][keep]
        tid, sc, checked = self.verified(views[best], tid, sc, k, clock) if known else (tid[:k], sc[:k], None)
        t = self.pack.tiles
        en = np.stack([t.easting[tid], t.northing[tid]], axis=1).astype(float)
        ll = np.stack([t.lon[tid], t.lat[tid]], axis=1).astype(float)
        secs = {name: wall for name, (_, wall) in clock.stages.items()}  # wall seconds per stage
        return QueryResult(tid, sc, en, ll, views[best].heading_deg, views[best], secs, checked, found)


    def shortlist(self, k: int, heading_known: bool) -> int:
        """How many VLAD candidates to search for ``k`` answers: spatial verification, which runs only with
        a known heading, re-ranks a longer list."""
        v = self.verifier
        if not (heading_known and v.available):
            return k
        # a screen of the whole map needs every tile's VLAD cosine, which a flat search gives cheaply
        return max(k, int(self.index.ntotal)) if v.screens_whole_map else max(k, v.conf.top_k, v.conf.coarse_k)

    def verified(
        self, view: PreparedView, tile_ids: NDArray[np.int64], scores: Any, k: int,
        clock: StageClock | None = None,
    ) -> tuple[NDArray[np.int64], Any, Verified | None]:
        """The best ``k`` of a VLAD shortlist (ids and their VLAD scores, best first), re-ranked by spatial
        verification of ``view`` (:mod:`runtime.vpr.verify`) with its result in the same order; the VLAD
        order and None when verification does not run. ``clock`` times the stages ``screen`` and ``verify``."""
        clock = clock if clock is not None else StageClock()
        with clock("screen"):
            keep = self.verifier.screen(view, tile_ids, np.asarray(scores, float))
        tile_ids, scores = tile_ids[keep], scores[keep]
        with clock("verify"):
            checked = self.verifier.verify(view, tile_ids)
        if checked is None:
            return tile_ids[:k], scores[:k], None
        order = rerank(np.asarray(scores, float), checked.scores, self.verifier.conf.vlad_weight)[:k]
        return tile_ids[order], scores[order], Verified(checked.scores[order], checked.en_map[order])


def check_memory(pack: Any, approximate: bool, verify: VerifyConf, memory_mb: float) -> None:
    """Refuse, naming ``vpr.memory_mb``, a pack whose search would hold more than ``memory_mb``: the index
    (the exact one's vectors, or the approximate one's serialised codes) and the screen's block cache."""
    from runtime.errors import ConfigError

    if approximate:
        index_b = len(pack.blob(INDEX_BLOB))
    else:
        n, d = (int(v) for v in pack.array(DESC_ARRAY).shape)
        index_b = vindex.exact_index_bytes(n, d)
    need = index_b / 1e6 + (verify.screen_cache_mb if verify.method is not Verification.NONE else 0.0)
    if need > memory_mb:
        raise ConfigError(
            "vpr.memory_mb",
            f"{pack.path}: the map's search needs about {need:.0f} MB ({index_b / 1e6:.0f} MB of index for "
            f"{pack.n_tiles} tiles), over the budget of {memory_mb:g} MB",
            hint="raise vpr.memory_mb if the board has the memory, lower vpr.verify.screen_cache_mb, or rebuild "
                 "the pack with a compact index (mapbuild build --pca 256 --index auto)",
        )


def check_pack_extractor(pack: Any, identity: dict[str, Any]) -> None:
    """Raise :class:`ExtractorMismatchError` unless ``identity`` matches the extractor of the pack's descriptors."""
    dst = pack.require_stage("describe", hint="run `mapbuild describe PACK`")
    check_identity(dst["extractor"], identity)


__all__ = [
    "QueryResult",
    "Retriever",
    "check_memory",
    "check_pack_extractor",
    "describe",
    "feature_keep_mask",
    "nonblack",
]
