"""The map pack: the file a drone carries (format version :data:`SCHEMA_VERSION`).

Layout of ``NAME.fpack/`` (a directory)
---------------------------------------
``manifest.json``   identity and contents, validated by ``schemas/mappack.schema.json``:
                    ``schema_version`` (semver of the *format*), ``pack_id`` (sha256 of the content, see
                    :func:`runtime.pack.hashing.pack_id`), ``complete``, ``created``/``updated``, ``tool``,
                    ``sources`` (name, size, sha256, ...), ``crs`` (``epsg``, ``wkt``), ``grid``,
                    ``bounds`` (``pack_crs`` and ``wgs84``), ``n_tiles``, ``tables``, ``arrays``,
                    ``blobs``, ``stages`` (stage -> resolved ``config``, ``arrays``, ``blobs``, time),
                    ``preview``.
``tiles.duckdb``    table ``tiles``: one row per tile, ids 0..N-1 (columns: :data:`format.TILE_COLUMNS`).
``arrays.zarr/``    Zarr v3 group. The tile stage writes ``tiles/images`` (N, px, px, 3) uint8, one chunk
                    per tile, zstd; ``tiles/thumbs`` (N, t, t, 3) uint8; ``preview/image`` (H, W, 3) uint8.
                    Row ``i`` of every *per-tile* array belongs to tile id ``i``.
``blobs/``          opaque files (e.g. a serialized faiss index), each hash-checked on read.

Only what the manifest lists exists: an array or blob written but not committed by its stage (an
interrupted stage) is invisible to readers and overwritten by the rerun.

Reading (runtime, onboard; no rasterio/dask)
--------------------------------------------
>>> from runtime.pack import MapPack
>>> pack = MapPack.open("brighton.fpack")          # verify=True: schema, version, table hash, shapes
>>> pack.crs, pack.grid.stride_m, pack.grid.footprint_m, pack.grid.tile_px, pack.grid.origin
>>> pack.grid.gsd_m                                 # metres per tile pixel
>>> t = pack.tiles                                  # TileTable of numpy arrays, index == tile id
>>> t.id, t.row, t.col, t.easting, t.northing, t.lat, t.lon, t.bounds, t.valid_fraction, t.source
>>> img = pack.tile_image(3)                        # (px, px, 3) uint8, north-up, row 0 = north edge
>>> pack.has_array("vpr/descriptors"); pack.array("vpr/descriptors")  # read-only zarr; [:] -> numpy
>>> pack.load("vpr/descriptors")                    # numpy; pack.array_attrs(name) -> dict
>>> pack.has_blob("vpr/faiss.index"); pack.blob("vpr/faiss.index")    # bytes, sha256-checked
>>> pack.stages["tile"]                             # stage name -> resolved config dict
>>> pack.require_stage("describe")                  # config, or PackIncompleteError saying what to run
>>> pack.nearest_tile(e, n); pack.nearest_tiles(e, n, k=4); pack.tiles_within(e, n, 80.0)
>>> pack.from_lonlat(lon, lat); pack.to_lonlat(e, n); pack.covers_lonlat(lon, lat)
>>> image, (a, b, c, d, e, f) = pack.preview()      # whole-map image + affine in the pack CRS
>>> pack.verify_contents()                          # hash every array and blob (slow: whole pack)

Errors (all :class:`runtime.errors.PackError`): :class:`PackNotFoundError` (no such path / not a pack),
:class:`PackIncompleteError` (unfinished build, or a stage/array/blob the caller needs is absent),
:class:`PackVersionError` (incompatible ``schema_version``), :class:`PackIntegrityError` (hash, schema or
shape mismatch). Messages name the path and say what to do.

Writing (ground station): :mod:`mapbuild.pack_writer`
------------------------------------------------------
>>> from mapbuild.pack_writer import PackWriter
>>> with PackWriter.open("brighton.fpack") as w:   # an existing, complete pack
...     if w.stage_is_current("describe", conf_dict): ...      # idempotent stages: skip
...     w.write_array("vpr/descriptors", desc, per_tile=True, attrs={"extractor": "dinov2_vitb14"})
...     z = w.create_array("vpr/big", shape, dtype, chunks=(1024, 768), per_tile=True)  # stream: z[i:j] = x
...     w.write_blob("vpr/faiss.index", faiss.serialize_index(index).tobytes())
...     w.commit_stage("describe", conf_dict, arrays=["vpr/descriptors"], blobs=["vpr/faiss.index"])
``commit_stage`` hashes the listed arrays/blobs, records the stage's resolved config, recomputes the pack
id and rewrites the manifest atomically (temp file + rename). ``w.drop_stage(name)`` forgets a stage and
deletes its arrays/blobs (for ``--overwrite``). Nothing is visible to readers before ``commit_stage``.
``write_array(..., onboard=False)`` / ``write_blob(..., onboard=False)`` mark build-time data (caches) that
``mapbuild export --onboard`` leaves out; that export also drops ``tiles/images`` (keeping ``tiles/thumbs``),
so runtime code that wants full-size tiles checks ``pack.has_array(TILE_IMAGES)`` first.

Packs on the drone: :mod:`runtime.pack.store`
---------------------------------------------
>>> from runtime.pack import store
>>> store.candidate_packs(packs_dir, (lat, lon))   # packs covering a rough prior, nearest first
>>> store.candidate_packs(packs_dir, None)         # kidnapped: every installed pack, largest first
>>> [MapPack.open(p.path) for p in ...]            # InstalledPack: path, name, pack_id, bounds_wgs84, ...
>>> store.packs_to_try(pack, packs_dir, prior)  # one pack, or a directory of installed packs -> paths
>>> store.install(archive_or_dir, packs_dir); store.installed_packs(packs_dir); store.remove(packs_dir, id)
Archive format (``mapbuild export``): :mod:`runtime.pack.archive`.
"""

from runtime.pack.format import (
    ARRAYS_NAME,
    BLOBS_DIR,
    MANIFEST_NAME,
    PACK_SUFFIX,
    PREVIEW_IMAGE,
    SCHEMA_VERSION,
    TABLE_NAME,
    TILE_IMAGES,
    TILE_STAGE,
    TILE_THUMBS,
)
from runtime.pack.reader import GridParams, MapPack, TileTable

__all__ = [
    "ARRAYS_NAME",
    "BLOBS_DIR",
    "MANIFEST_NAME",
    "PACK_SUFFIX",
    "PREVIEW_IMAGE",
    "SCHEMA_VERSION",
    "TABLE_NAME",
    "TILE_IMAGES",
    "TILE_STAGE",
    "TILE_THUMBS",
    "GridParams",
    "MapPack",
    "TileTable",
]
