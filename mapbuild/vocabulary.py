"""The VLAD vocabulary stage of a map pack: spherical k-means of dense features sampled from the pack's tiles
(and optional extra imagery), or a vocabulary imported from another pack; committed as stage ``vocab``.

Errors name the configuration field at fault (``from_vocab``, ``extra``); the ``mapbuild vocab`` command
maps them to its options.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mapbuild.pack_writer import PackWriter
from mapbuild.progress import Progress, progress_bar
from runtime.config import to_dict
from runtime.errors import ConfigError
from runtime.features.extractor import Extractor, make_extractor
from runtime.pack import MapPack, hashing
from runtime.vpr.conf import VprConf, _merge, conf_from_dict, resolve_vpr
from runtime.vpr.retrieval import VOCAB_ARRAY
from runtime.vpr.vocab import Vocabulary, fit_vocabulary, sample_features

STAGE = "vocab"


def vocab_request(conf: VprConf, source: str) -> dict[str, Any]:
    """What determines the vocabulary; the stage is current when this matches what the pack recorded."""
    return {"extractor": to_dict(conf.extractor), "vocab": to_dict(conf.vocab), "source": source}


def tile_batches(pack: MapPack, ids: np.ndarray, batch: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    for i in range(0, len(ids), batch):
        b = ids[i : i + batch]
        yield b, pack.tile_images(b)


FeatureCache = dict[int, np.ndarray]


def pack_features(
    pack: MapPack,
    extractor: Extractor,
    ids: np.ndarray,
    batch: int,
    update: Progress,
    cache: FeatureCache | None = None,
) -> Iterator[np.ndarray]:
    for b, imgs in tile_batches(pack, ids, batch):
        feats = extractor.extract_batch(list(imgs))
        if cache is not None:
            cache.update({int(i): f for i, f in zip(b, feats, strict=True)})
        yield from feats
        update(len(b))


def cache_fits(pack: MapPack, extractor: Extractor, max_bytes: int = 512 << 20) -> bool:
    """Whether all tiles' dense features fit in ``max_bytes`` (then build extracts them only once)."""
    return pack.n_tiles * len(extractor.positions) * extractor.dim * 4 <= max_bytes


def run(
    conf: VprConf,
    pack_path: Path,
    *,
    from_vocab: Path | None = None,
    overwrite: bool = False,
    extractor: Extractor | None = None,
    quiet: bool = False,
    log: Callable[[str], None] | None = None,
    cache: FeatureCache | None = None,
    extra: list[Path] | None = None,
) -> Vocabulary:
    """Fit (or import) the vocabulary and commit the ``vocab`` stage. Skips when already current.

    ``extra``: more images (files, or folders of .jpg/.png/.tif) whose features join the tiles' in k-means,
    e.g. imagery of other seasons or other maps of the same kind of terrain."""
    say = log or (lambda _m: None)
    pack = MapPack.open(pack_path)
    extractor = extractor or make_extractor(conf.extractor)
    extra_files = _image_files(extra or [])
    source = "pack" if from_vocab is None else f"file:{Vocabulary.load(from_vocab).hash}"
    if extra_files and from_vocab is None:
        source += "+extra:" + hashing.json_hash([hashing.sha256_file(f) for f in extra_files])
    request = vocab_request(conf, source)
    old = pack.manifest["stages"].get(STAGE)
    if old and not overwrite and old["config"].get("request") == request and pack.has_array(VOCAB_ARRAY):
        say(f"vocab: up to date ({old['config']['vocab_sha256'][:12]})")
        return Vocabulary(np.asarray(pack.load(VOCAB_ARRAY), np.float32), old["config"]["extractor"])
    t0 = time.perf_counter()
    if from_vocab is not None:
        voc = Vocabulary.load(from_vocab)
        voc.check_extractor(extractor.identity)
        if voc.dim != extractor.dim:
            raise ConfigError(
                "from_vocab", f"vocabulary is {voc.dim}-D, the extractor gives {extractor.dim}-D features"
            )
    else:
        ids = np.arange(pack.n_tiles)
        rng = np.random.default_rng(conf.vocab.seed)
        # Enough tiles for max_features at per_image each; all of them on small packs.
        n_use = min(len(ids), max(1, -(-conf.vocab.max_features // conf.vocab.per_image)))
        ids = np.sort(rng.choice(ids, n_use, replace=False))

        def extra_features(update: Progress) -> Iterator[np.ndarray]:
            for f in extra_files:
                img = cv2.imread(str(f), cv2.IMREAD_COLOR)
                if img is None:
                    raise ConfigError("extra", f"{f}: not a readable image")
                yield extractor(np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), np.uint8))
                update(1)

        # Extra imagery first: sample_features stops at max_features, and the pack's tiles are plentiful.
        with progress_bar(len(ids) + len(extra_files), "vocab: features", quiet=quiet) as update:
            x = sample_features(
                itertools.chain(extra_features(update), pack_features(pack, extractor, ids, conf.batch, update, cache)),
                conf.vocab,
            )
        say(f"vocab: k-means of {len(x)} features into {conf.vocab.n_clusters} clusters")
        voc = fit_vocabulary(x, conf.vocab, extractor.identity)
    config = {"request": request, "vpr": to_dict(conf), "extractor": extractor.identity, "vocab_sha256": voc.hash}
    with PackWriter.open(pack_path) as w:
        w.write_array(VOCAB_ARRAY, voc.centres, attrs={"sha256": voc.hash})
        w.commit_stage(
            STAGE,
            config,
            arrays=[VOCAB_ARRAY],
            summary={"seconds": time.perf_counter() - t0, **{k: v for k, v in voc.meta.items()}},
        )
    say(f"vocab: {voc.n_clusters} x {voc.dim} ({voc.hash[:12]}) in {time.perf_counter() - t0:.1f} s")
    return voc


def _image_files(paths: list[Path]) -> list[Path]:
    out: list[Path] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            out += sorted(q for q in p.rglob("*") if q.suffix.lower() in (".jpg", ".jpeg", ".png", ".tif", ".tiff"))
        elif p.is_file():
            out.append(p)
        else:
            raise ConfigError("extra", f"{p} does not exist")
    return out


def export(pack_path: Path, out: Path) -> Path:
    """Write the pack's vocabulary to ``out`` (.npz) for reuse on other maps of the same extractor."""
    pack = MapPack.open(pack_path)
    cfg = pack.require_stage(STAGE, hint="run `mapbuild vocab PACK` first")
    voc = Vocabulary(
        np.asarray(pack.load(VOCAB_ARRAY), np.float32),
        cfg["extractor"],
        {"from_pack": pack.pack_id, "vocab": cfg["vpr"]["vocab"]},
    )
    return voc.save(out)


def conf_for(pack_path: Path | None, preset: str | None, overrides: dict[str, Any]) -> VprConf:
    """The VPR config: an explicit preset, else the pack's recorded one, else the default preset."""
    if preset is None and pack_path is not None and Path(pack_path).exists():
        pack = MapPack.open(pack_path)
        for st in ("describe", STAGE):
            if st in pack.manifest["stages"]:
                base = to_dict(conf_from_dict(VprConf, pack.manifest["stages"][st]["config"]["vpr"]))
                return conf_from_dict(VprConf, _merge(base, to_dict(overrides)))
    return resolve_vpr(preset, overrides)
