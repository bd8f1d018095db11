"""The overview stage of a map pack: the whole map as one north-up mosaic at
:data:`runtime.vpr.overview.OVERVIEW_TILE_PX` pixels per tile footprint, which the runtime's coarse screen
and heading search downsample instead of mosaicking every tile in every process (format and use:
:mod:`runtime.vpr.overview`). Made from the pack's own tiles, so it needs only the tile stage."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

from mapbuild.pack_writer import PackWriter
from mapbuild.progress import progress_bar
from runtime.pack import MapPack
from runtime.vpr.overview import OVERVIEW_ARRAY, OVERVIEW_STAGE, OVERVIEW_TILE_PX, mosaic_from_tiles

STAGE = OVERVIEW_STAGE
CHUNK_PX = 512  # a query reads the whole array; chunks bound what one decode holds


def run(pack_path: Path, *, tile_px: int = OVERVIEW_TILE_PX, overwrite: bool = False, quiet: bool = False,
        log: Callable[[str], None] | None = None) -> bool:
    """Store the overview of the pack at ``pack_path``; skipped when it is current. True when written."""
    say = log or (lambda _m: None)
    config = {"tile_px": int(tile_px)}
    with PackWriter.open(pack_path) as w:
        if not overwrite and w.stage_is_current(STAGE, config):
            say("overview: up to date")
            return False
    t0 = time.perf_counter()
    pack = MapPack.open(pack_path, verify=False)  # PackWriter.open verified it
    with progress_bar(pack.n_tiles, "overview: tiles", quiet=quiet) as update:
        ref = mosaic_from_tiles(pack, int(tile_px), on_batch=update)
    h, w_px = ref.image.shape[:2]
    with PackWriter.open(pack_path) as w:
        w.write_array(OVERVIEW_ARRAY, ref.image, chunks=(min(h, CHUNK_PX), min(w_px, CHUNK_PX), 3))
        w.commit_stage(STAGE, config, arrays=[OVERVIEW_ARRAY],
                       summary={"nw_en": [float(v) for v in ref.nw_en], "m_per_px": ref.m_per_px,
                                "shape": [int(h), int(w_px)], "seconds": time.perf_counter() - t0})
    say(f"overview: {w_px} x {h} px at {ref.m_per_px:.2f} m/px in {time.perf_counter() - t0:.1f} s")
    return True


__all__ = ["STAGE", "run"]
