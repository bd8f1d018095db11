"""The description stages of a map pack: VLAD descriptors of every tile (optionally PCA-whitened; stage
``describe``) and the search index over them (stage ``index``); layout in :mod:`runtime.vpr.retrieval`.
:mod:`mapbuild.distributed` runs the same stage on a Dask cluster."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mapbuild.pack_writer import PackWriter
from mapbuild.progress import progress_bar
from runtime.config import to_dict
from runtime.features.extractor import Extractor, check_identity, make_extractor
from runtime.pack import MapPack
from runtime.vpr import index as vindex
from runtime.vpr.conf import VprConf
from runtime.vpr.index import IndexKind
from runtime.vpr.pca import Pca
from runtime.vpr.retrieval import (
    DESC_ARRAY,
    INDEX_BLOB,
    PCA_COMPONENTS,
    PCA_MEAN,
    VOCAB_ARRAY,
    feature_keep_mask,
    nonblack,
)
from runtime.vpr.vlad import vlad

STAGE = "describe"
INDEX_STAGE = "index"


def describe_request(conf: VprConf, vocab_sha: str) -> dict[str, Any]:
    return {
        "extractor": to_dict(conf.extractor),
        "vlad": to_dict(conf.vlad),
        "pca": to_dict(conf.pca),
        "float16": conf.float16,
        "vocab_sha256": vocab_sha,
    }


def tile_vlad(
    extractor: Extractor, centres: np.ndarray, conf: VprConf, feats: np.ndarray, image: np.ndarray | None
) -> np.ndarray:
    """VLAD of one tile's features; ``image`` given (tiles with no-data) leaves the tiler's no-data fill
    (black) out, as for query views. Shared with the distributed describe (mapbuild.distributed)."""
    if image is not None:
        keep = feature_keep_mask(extractor, nonblack(image), conf.query.min_valid_patch)
        feats = feats if keep is None else feats[keep]
    return vlad(feats, centres, conf.vlad)



def stage_config(request: Any, conf: Any, identity: dict[str, Any], vocab_stage: dict[str, Any], pca: Any,
                 dim: int) -> dict[str, Any]:
    """The describe stage's record in the manifest (what the pack id hashes): one definition for the
    in-process and the distributed build, which must give the same pack."""
    return {
        "request": request,
        "vpr": to_dict(conf),
        "extractor": identity,
        "vocab_sha256": vocab_stage["vocab_sha256"],
        "pca_sha256": pca.hash if pca else None,
        "dim": dim,
    }

def run(
    conf: VprConf,
    pack_path: Path,
    *,
    overwrite: bool = False,
    extractor: Extractor | None = None,
    quiet: bool = False,
    log: Callable[[str], None] | None = None,
    cache: dict[int, np.ndarray] | None = None,
) -> np.ndarray:
    """Describe every tile with the pack's vocabulary, then build the index. Skips what is current."""
    say = log or (lambda _m: None)
    pack = MapPack.open(pack_path)
    vst = pack.require_stage("vocab", hint="run `mapbuild vocab PACK` first")
    extractor = extractor or make_extractor(conf.extractor)
    check_identity(vst["extractor"], extractor.identity, where="vocabulary")
    request = describe_request(conf, vst["vocab_sha256"])
    old = pack.manifest["stages"].get(STAGE)
    if old and not overwrite and old["config"].get("request") == request and pack.has_array(DESC_ARRAY):
        say("describe: up to date")
        desc = np.asarray(pack.load(DESC_ARRAY), np.float32)
    else:
        t0 = time.perf_counter()
        centres = np.asarray(pack.load(VOCAB_ARRAY), np.float32)
        ids = np.arange(pack.n_tiles)
        rows: list[np.ndarray] = []
        with progress_bar(len(ids), "describe: tiles", quiet=quiet) as update:
            cache = cache or {}
            partial = pack.tiles.valid_fraction < 0.999
            for i in range(0, len(ids), conf.batch):
                b = ids[i : i + conf.batch]
                todo = [int(j) for j in b if int(j) not in cache]
                if todo:
                    cache.update(zip(todo, extractor.extract_batch(list(pack.tile_images(todo))), strict=True))
                for j in b:
                    f = cache.pop(int(j))
                    rows.append(tile_vlad(extractor, centres, conf, f, pack.tile_image(int(j)) if partial[j] else None))
                update(len(b))
        raw = np.stack(rows).astype(np.float32)
        pca = None
        if conf.pca.dim:
            pca = Pca.fit(raw, conf.pca.dim, conf.pca.whiten)
            desc = pca.apply(raw)
            say(f"describe: PCA {raw.shape[1]} -> {pca.dim}{' (whitened)' if pca.whiten else ''}")
        else:
            desc = raw
        stored = desc.astype(np.float16 if conf.float16 else np.float32)
        config = stage_config(request, conf, extractor.identity, vst, pca, int(desc.shape[1]))
        arrays = [DESC_ARRAY]
        with PackWriter.open(pack_path) as w:
            w.drop_stage(INDEX_STAGE)  # the index indexes these descriptors: it is stale now
            w.write_array(DESC_ARRAY, stored, per_tile=True, chunks=(min(len(stored), 4096), stored.shape[1]))
            if pca is not None:
                w.write_array(PCA_MEAN, pca.mean)
                w.write_array(PCA_COMPONENTS, pca.components)
                arrays += [PCA_MEAN, PCA_COMPONENTS]
            w.commit_stage(
                STAGE, config, arrays=arrays, summary={"seconds": time.perf_counter() - t0, "n_tiles": len(stored)}
            )
        desc = stored.astype(np.float32)
        say(f"describe: {len(stored)} tiles x {stored.shape[1]} ({stored.dtype}) in {time.perf_counter() - t0:.1f} s")
    build_index(conf, pack_path, desc, overwrite=overwrite, log=say)
    return desc


def build_index(
    conf: VprConf,
    pack_path: Path,
    desc: np.ndarray,
    *,
    overwrite: bool = False,
    log: Callable[[str], None] | None = None,
) -> None:
    """Commit the ``index`` stage: a serialized approximate index, or (exact) nothing but the record."""
    say = log or (lambda _m: None)
    pack = MapPack.open(pack_path)
    request = {"index": to_dict(conf.index), "descriptors_sha256": pack.manifest["arrays"][DESC_ARRAY]["sha256"]}
    old = pack.manifest["stages"].get(INDEX_STAGE)
    if old and not overwrite and old["config"].get("request") == request:
        say("index: up to date")
        return
    t0 = time.perf_counter()
    blobs = []
    with PackWriter.open(pack_path) as w:
        if conf.index.kind is not IndexKind.FLAT:
            idx = vindex.build_index(desc, conf.index)
            w.write_blob(INDEX_BLOB, vindex.serialize(idx))
            blobs.append(INDEX_BLOB)
        w.commit_stage(
            INDEX_STAGE,
            {"request": request, "index": to_dict(conf.index)},
            blobs=blobs,
            summary={"seconds": time.perf_counter() - t0},
        )
    say(f"index: {conf.index.kind.value} over {len(desc)} descriptors")
