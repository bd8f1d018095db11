"""The whole map as one north-up mosaic, stored in the pack at build time (stage ``overview``): what the
coarse screen and the heading search of :mod:`runtime.vpr.verify` correlate a view with.

Without it every process mosaics all of the pack's tiles on its first query (every tile image decoded and
shrunk: seconds on a 1 km^2 map, minutes on 100 km^2). The stored mosaic has ``tile_px`` pixels per tile
footprint, finer than the screen's working size, so a query only area-downsamples it
(:func:`runtime.vpr.mosaic.downsample_reference`). No-data is black, as in the tiles (data is never black:
:func:`shrunk_tile`). A pack without the stage (built by an older ``mapbuild``) still works: the mosaic is
then made from the tiles, once per process, with a message naming ``mapbuild upgrade``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from runtime.pack.format import TILE_THUMBS
from runtime.vpr.mosaic import Reference, data_mask, downsample_reference, reference_from_tiles
from runtime.vpr.screen import MapImage

log = logging.getLogger(__name__)

U8 = NDArray[np.uint8]

OVERVIEW_STAGE = "overview"
OVERVIEW_ARRAY = "overview/image"
# pixels per tile footprint: the screen works at 40 (``VerifyConf.coarse_view_px``) for a view of one
# footprint, so the stored mosaic is downsampled, never upsampled, for views down to 0.6 footprints
OVERVIEW_TILE_PX = 64


def shrunk_tile(img: U8, px: int) -> U8:
    """A tile image at ``px`` pixels, area-averaged; no-data stays black and data never turns black."""
    if img.shape[0] == px:
        return img
    small = cv2.resize(img, (px, px), interpolation=cv2.INTER_AREA)
    keep = cv2.resize(data_mask(img).astype(np.float32), (px, px), interpolation=cv2.INTER_AREA) > 0.99
    return np.where(keep[..., None], np.maximum(small, 1), 0).astype(np.uint8)


def mosaic_from_tiles(pack: Any, tile_px: int, on_batch: Callable[[int], None] | None = None,
                      batch: int = 64) -> Reference:
    """Every tile of ``pack`` at ``tile_px`` pixels per footprint (from the thumbnails when they are that
    large), mosaicked north-up (snapped to whole pixels); ``on_batch(n)`` after each ``batch`` tiles."""
    t = pack.tiles
    ids = list(range(len(t.easting)))
    # the thumbnails when they are large enough: a fraction of the images to read and hash
    thumbs = pack.has_array(TILE_THUMBS) and int(pack.array(TILE_THUMBS).shape[1]) >= tile_px
    read = pack.tile_thumbs if thumbs else pack.tile_images
    imgs: list[U8] = []
    for i0 in range(0, len(ids), batch):
        imgs += [shrunk_tile(np.asarray(im), tile_px) for im in read(ids[i0: i0 + batch])]
        if on_batch is not None:
            on_batch(len(ids[i0: i0 + batch]))
    return reference_from_tiles(imgs, np.c_[t.easting, t.northing], float(pack.grid.footprint_m) / tile_px,
                                snap=True)


def stored_overview(pack: Any) -> Reference | None:
    """The pack's stored mosaic, or None when the pack has no ``overview`` stage."""
    st = pack.manifest["stages"].get(OVERVIEW_STAGE)
    if st is None or not pack.has_array(OVERVIEW_ARRAY):
        return None
    s = st["summary"]
    img = np.asarray(pack.load(OVERVIEW_ARRAY), np.uint8)
    return Reference(img, data_mask(img), np.asarray(s["nw_en"], float), float(s["m_per_px"]),
                     np.asarray(s["nw_en"], float))


# stored overviews up to this size are read whole and checked against their hash; larger ones (maps of tens
# of km^2) are read by window as the screen needs them, each window's rows checked against the block hashes
# the pack records for large arrays (MapPack.checked)
WHOLE_READ_BYTES = 64 << 20


def overview_image(pack: Any, m_per_px: float) -> MapImage:
    """The map image the screen (:class:`runtime.vpr.screen.MapRaster`) reads to work at ``m_per_px``: the
    stored overview when it is at least that fine (read whole when small, by window when large), else a mosaic
    of the tiles at that resolution made now (slow; logged once, as :func:`overview_at`)."""
    st = pack.manifest["stages"].get(OVERVIEW_STAGE)
    if st is not None and pack.has_array(OVERVIEW_ARRAY) and float(st["summary"]["m_per_px"]) <= m_per_px * 1.001:
        arr = pack.array(OVERVIEW_ARRAY)
        nbytes = int(np.prod(arr.shape))
        data = pack.load(OVERVIEW_ARRAY) if nbytes <= WHOLE_READ_BYTES else pack.checked(OVERVIEW_ARRAY)
        return MapImage(data, np.asarray(st["summary"]["nw_en"], float), float(st["summary"]["m_per_px"]))
    ref = overview_at(pack, m_per_px)
    return MapImage(ref.image, ref.nw_en, ref.m_per_px)


def overview_at(pack: Any, m_per_px: float, stored: Reference | None = None) -> Reference:
    """The whole map at ``m_per_px`` (or finer by less than a thousandth): the stored mosaic downsampled,
    or, when the pack has none fine enough, a mosaic of its tiles made now (slow; logged once)."""
    ref = stored if stored is not None else stored_overview(pack)
    if ref is not None and ref.m_per_px <= m_per_px * 1.001:
        return ref if abs(ref.m_per_px - m_per_px) < 1e-9 else downsample_reference(ref, m_per_px)
    if ref is None:
        log.warning("%s has no overview (a pack of an older mapbuild): mosaicking its %d tiles for the screen; "
                    "run `mapbuild upgrade %s` once to store it", pack.path, pack.n_tiles, pack.path)
    tile_px = max(8, round(float(pack.grid.footprint_m) / m_per_px))
    return mosaic_from_tiles(pack, tile_px)


__all__ = ["OVERVIEW_ARRAY", "OVERVIEW_STAGE", "OVERVIEW_TILE_PX", "mosaic_from_tiles", "overview_at", "overview_image",
           "shrunk_tile", "stored_overview"]
