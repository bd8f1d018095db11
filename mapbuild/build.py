"""A complete map pack in one go: tiles, the overview mosaic, VLAD vocabulary, tile descriptors and search
index (the stages of :mod:`mapbuild.tiling`, :mod:`mapbuild.overview`, :mod:`mapbuild.vocabulary`,
:mod:`mapbuild.description`, in process or on a Dask cluster through :mod:`mapbuild.distributed`). Each
stage shows a progress bar with an ETA."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mapbuild import description, distributed, overview, tiling, vocabulary
from mapbuild.progress import progress_bar
from runtime.errors import ConfigError
from runtime.features.extractor import make_extractor
from runtime.pack import MapPack
from runtime.pack.format import MANIFEST_NAME, MAP_ACCURACY_KEY
from runtime.pack.reader import read_manifest
from runtime.vpr.conf import resolve_vpr


def run(
    orthos: list[Path],
    out: Path,
    *,
    preset: str | None = None,
    tile_preset: str | None = None,
    tile_overrides: dict[str, object] | None = None,
    vpr_overrides: dict[str, object] | None = None,
    from_vocab: Path | None = None,
    overwrite: bool = False,
    quiet: bool = False,
    log: object = None,
    scheduler: str | None = None,
    workers: int | None = None,
    map_accuracy_m: float | None = None,
) -> Path:
    """Tile ``orthos`` into a pack at ``out``, fit the vocabulary, describe the tiles and build the index;
    on the Dask cluster at ``scheduler`` or a local one of ``workers`` processes when given. Each stage is
    idempotent: a rerun skips what is already current. ``map_accuracy_m`` (the orthophotos' horizontal
    accuracy, 1-sigma per axis) goes into the manifest for the runtime's reported std."""
    if map_accuracy_m is not None:
        check_map_accuracy(map_accuracy_m)
    say = log if callable(log) else (lambda _m: None)
    with distributed.cluster(scheduler, workers) as client:
        path = _run(
            orthos, out, preset, tile_preset, tile_overrides, vpr_overrides, from_vocab, overwrite, quiet, say, client
        )
    if map_accuracy_m is not None:
        declare_map_accuracy(path, map_accuracy_m)
    return path


def check_map_accuracy(accuracy_m: float) -> None:
    if not (math.isfinite(accuracy_m) and accuracy_m >= 0):
        raise ConfigError("map_accuracy_m", f"must be a distance of 0 m or more, got {accuracy_m}",
                          hint="the orthophoto's horizontal accuracy, 1-sigma per axis (a 95 % CE of 6 m is 2.5 m)")


def declare_map_accuracy(pack: Path, accuracy_m: float) -> None:
    """Record the map's horizontal accuracy against the Earth (1-sigma per axis, metres) in the manifest of
    ``pack``. It describes the map, not its content: the pack id stays."""
    from mapbuild.pack_writer import write_json_atomic

    check_map_accuracy(accuracy_m)
    manifest = read_manifest(pack)
    manifest[MAP_ACCURACY_KEY] = float(accuracy_m)
    write_json_atomic(pack / MANIFEST_NAME, manifest)


def _run(
    orthos: list[Path],
    out: Path,
    preset: str | None,
    tile_preset: str | None,
    tile_overrides: dict[str, object] | None,
    vpr_overrides: dict[str, object] | None,
    from_vocab: Path | None,
    overwrite: bool,
    quiet: bool,
    say: Callable[[str], None],
    client: Any,
) -> Path:
    tconf = tiling.resolve_conf(tile_preset, **(tile_overrides or {}))
    vconf = resolve_vpr(preset, vpr_overrides)
    extractor = make_extractor(vconf.extractor)  # first: missing weights fail before any tiling work
    infos = [tiling.inspect_source(Path(p)) for p in orthos] if orthos else []
    n_cells = 0
    if infos:
        crs = tiling.choose_crs(infos)
        bs = [tiling.bounds_in(crs, s) for s in infos]
        bounds = (min(b[0] for b in bs), min(b[1] for b in bs), max(b[2] for b in bs), max(b[3] for b in bs))
        grid = tiling.plan_grid(bounds, tconf)
        n_cells = grid.n_rows * grid.n_cols
    # The tiler reports tiles kept; cells below --min-valid are skipped, so the bar may end short of 100%.
    with progress_bar(n_cells, "tile: tiles (of grid cells)", quiet=quiet) as update:
        done = [0]

        def on_batch(n_done: int) -> None:
            update(n_done - done[0])
            done[0] = n_done

        cut = distributed.tile_cutter(client) if client is not None else None
        res = tiling.run(tconf, orthos, out, overwrite=overwrite, log=say, on_batch=on_batch, cut=cut)
    overview.run(Path(res.path), overwrite=overwrite, quiet=quiet, log=say)
    fits = client is None and vocabulary.cache_fits(MapPack.open(res.path), extractor)  # workers extract their own
    cache: dict[int, np.ndarray] | None = {} if fits else None
    vocabulary.run(
        vconf,
        res.path,
        from_vocab=from_vocab,
        overwrite=overwrite,
        quiet=quiet,
        log=say,
        extractor=extractor,
        cache=cache,
    )
    if client is not None:
        distributed.describe(vconf, res.path, client, extractor=extractor, overwrite=overwrite, quiet=quiet, log=say)
    else:
        description.run(vconf, res.path, overwrite=overwrite, quiet=quiet, log=say, extractor=extractor, cache=cache)
    return Path(res.path)
