"""Distributed map build on a Dask cluster: tiling and description split into blocks of tiles.

``mapbuild build ... --scheduler tcp://HOST:PORT`` connects to a running cluster; ``--workers N`` starts a
local ``distributed.LocalCluster`` of N single-threaded worker processes; with neither the build runs in
process (this module is not used).

How the work is split, and why it is safe
------------------------------------------
* **Tiling.** The grid's cells (row-major candidates) are cut in blocks of ``block_tiles`` consecutive cells.
  Each worker opens the GeoTIFF(s) itself (one :class:`mapbuild.tiling.MosaicReader` per worker thread) and
  streams its cells through :func:`mapbuild.tiling.cut_cell`, the same function the in-process loop uses,
  so tiles are identical. Tile ids are assigned in grid order among *kept* cells, which a block cannot know
  before the earlier blocks finish, so a block writes its images into a staging Zarr array indexed by cell
  (one chunk per cell) and its rows into a marker file. When every block is done, placement tasks give the
  staged chunks their tile ids in the pack's ``tiles/images`` (one chunk per tile: the encoded chunk file is
  hard-linked, not decoded and encoded again) and ``tiles/thumbs`` (blocks aligned to its chunks, copied),
  and the client commits the rows to the table.
* **Description.** Tiles are described in blocks of ``block_tiles`` ids aligned to the chunks of the
  descriptor array; each worker loads the extractor once and reads its tiles from the pack. Without PCA
  the VLAD rows go straight into ``vpr/descriptors``; with PCA they go into a staging array, the client
  fits PCA on all of them (as the in-process stage does) and writes the projected descriptors.
* **No gather through the scheduler.** Tasks return only small summaries (rows of the tile table, counts);
  pixels and descriptors go from the worker straight into the pack's Zarr arrays with region writes. Every
  write covers whole chunks that no other task touches (Zarr v3, chunk-per-tile), so concurrent writers
  from different processes never race on a chunk, and the arrays' metadata is only written by the client.
* **Worker loss.** A block writes its marker (atomically, after its chunks) only when it is finished. A
  task on a worker that dies is rescheduled by Dask on the remaining workers and skips work whose marker
  exists; a build that is interrupted outright resumes (``mapbuild build`` again) from the markers, which
  live in :data:`mapbuild.pack_writer.STAGING_DIR` and are removed when the stage commits.
"""

from __future__ import annotations

import json
import os
import shutil
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mapbuild.pack_writer import STAGING_DIR, PackBuilder, PackWriter
from mapbuild.tiling import CellStatus, CutTiles, MosaicReader, SourceInfo, TileConf, cut_cell, inspect_source
from runtime.config import to_dict
from runtime.errors import ConfigError
from runtime.pack import format as fmt
from runtime.pack import hashing
from runtime.pack.reader import GridParams


@dataclass(frozen=True)
class DistConf:
    """How a distributed build splits its work (operational: does not change what is built)."""

    block_tiles: int = 64  # grid cells per tiling block, tiles per description block
    retries: int = 2  # extra attempts of a block whose task raised (a dead worker does not count)

    @classmethod
    def from_dask_config(cls) -> DistConf:
        """Defaults overridden by Dask's config (``foundloc.block-tiles``, ``foundloc.retries``: set them in
        ``~/.config/dask/*.yaml``, ``DASK_FOUNDLOC__BLOCK_TILES=...`` or ``dask.config.set``)."""
        import dask

        d = cls()
        return cls(
            block_tiles=int(dask.config.get("foundloc.block-tiles", d.block_tiles)),
            retries=int(dask.config.get("foundloc.retries", d.retries)),
        )


# --- the cluster ---------------------------------------------------------------------------------------
@contextmanager
def cluster(
    scheduler: str | None = None,
    workers: int | None = None,
    *,
    processes: bool = True,
    threads_per_worker: int = 1,
    connect_timeout_s: float = 15.0,
) -> Iterator[Any]:
    """A ``distributed.Client`` for the cluster at ``scheduler`` or a fresh ``LocalCluster`` of ``workers``
    worker processes; ``None`` (build in process) when neither is given."""
    if scheduler and workers is not None:
        raise ConfigError("workers", "give either a scheduler (an existing cluster) or a worker count (a local one)")
    if workers is not None and workers < 1:
        raise ConfigError("workers", f"must be >= 1, got {workers}")
    if not scheduler and not workers:
        yield None
        return
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            client = Client(scheduler, timeout=f"{connect_timeout_s}s")
        except (OSError, TimeoutError) as exc:
            raise ConfigError(
                "scheduler",
                f"cannot reach the Dask scheduler at {scheduler} ({exc})",
                hint="start it with `dask scheduler` and workers with `dask worker ADDRESS`, or use local workers",
            ) from None
        try:
            yield client
        finally:
            client.close()
        return
    assert workers is not None
    lc = LocalCluster(
        n_workers=int(workers),
        threads_per_worker=threads_per_worker,
        processes=processes,
        dashboard_address=None,
        # Workers are single-threaded (torch/GDAL use their own threads); keep BLAS from oversubscribing.
        env={"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"} if processes else None,
    )
    client = Client(lc)
    try:
        yield client
    finally:
        client.close()
        lc.close()


def _write_marker(path: Path, obj: Any) -> None:
    """Atomically (temp + rename): a marker that exists is a finished block."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    tmp.write_text(json.dumps(obj))
    os.replace(tmp, path)


def _read_marker(path: Path) -> Any | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _zarr_array(root: Path, name: str) -> Any:
    import zarr

    return zarr.open_array(store=str(root), path=name, mode="r+")


def _as_completed(client: Any, futures: list[Any]) -> Iterator[Any]:
    from distributed import as_completed

    for fut in as_completed(futures):
        yield fut.result()


# Per-thread caches on the workers (a worker thread serves many blocks; open the sources / load the model
# once). Keyed by thread because GDAL datasets and torch modules are not shared across threads.
_cache_lock = threading.Lock()
_cache: dict[tuple[Any, ...], Any] = {}


def _cached(key: tuple[Any, ...], make: Callable[[], Any]) -> Any:
    key = (threading.get_ident(), *key)
    with _cache_lock:
        if key in _cache:
            return _cache[key]
    value = make()
    with _cache_lock:
        _cache[key] = value
    return value


# --- tiling ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _TileJob:
    sources: tuple[str, ...]
    crs_wkt: str
    conf: TileConf
    grid: GridParams
    stage: str  # staging zarr group (images/thumbs indexed by grid cell)
    markers: str


def _tile_reader(job: _TileJob) -> tuple[MosaicReader, list[str], list[tuple[float, float, float, float]], Any]:
    from pyproj import CRS

    def make() -> tuple[MosaicReader, list[str], list[tuple[float, float, float, float]], Any]:
        infos: list[SourceInfo] = [inspect_source(Path(p)) for p in job.sources]
        crs = CRS.from_wkt(job.crs_wkt)
        reader = MosaicReader(infos, crs, job.conf.resampling)
        return reader, [s.path.name for s in infos], [s.bounds for s in reader.sources], crs

    return _cached(("tile", job.sources, job.crs_wkt, job.conf.resampling), make)  # type: ignore[no-any-return]


def tile_block(job: _TileJob, c0: int, c1: int) -> dict[str, Any]:
    """Cut grid cells ``[c0, c1)`` on this worker; stage kept images by cell; return the block's rows."""
    marker = Path(job.markers) / f"{c0:010d}.json"
    done = _read_marker(marker)
    if done is not None and done.get("c1") == c1:  # same block (the block size may have changed)
        return done  # type: ignore[no-any-return]
    import rasterio

    reader, names, boxes, crs = _tile_reader(job)
    images = _zarr_array(Path(job.stage), "images")
    thumbs = _zarr_array(Path(job.stage), "thumbs")
    rows: list[dict[str, Any]] = []
    n_invalid = n_outside = 0
    best = 0.0
    # the block's cells staged as one slice (zarr encodes its chunks concurrently; a cell not kept stays all
    # fill, which zarr does not store): one write per cell cost twice as much per tile
    img = np.zeros((c1 - c0, *images.shape[1:]), np.uint8)
    th = np.zeros((c1 - c0, *thumbs.shape[1:]), np.uint8)
    with rasterio.Env(GDAL_CACHEMAX=int(job.conf.gdal_cache_mb), GDAL_NUM_THREADS="1"):
        for cand in range(c0, c1):
            cell = cut_cell(reader, job.grid, job.conf, crs, names, boxes, cand)
            best = max(best, cell.valid_fraction)
            if cell.status is CellStatus.OUTSIDE:
                n_outside += 1
            elif cell.status is CellStatus.INVALID:
                n_invalid += 1
            else:
                assert cell.row is not None
                img[cand - c0], th[cand - c0] = cell.image, cell.thumb
                rows.append({"cand": cand, **cell.row})
    if rows:
        lo, hi = int(rows[0]["cand"]), int(rows[-1]["cand"]) + 1
        images[lo:hi] = img[lo - c0: hi - c0]
        thumbs[lo:hi] = th[lo - c0: hi - c0]
    out = {"c0": c0, "c1": c1, "rows": rows, "skipped_invalid": n_invalid, "skipped_outside": n_outside, "best": best}
    _write_marker(marker, out)
    return out


def place_block(stage: str, arrays: str, cands: Sequence[int], j0: int) -> int:
    """Copy staged cells ``cands`` to tile ids ``j0, j0+1, ...`` of the pack's image and thumbnail arrays
    (the block covers whole thumbnail chunks, so no other task writes them). Images go as their encoded chunk
    files when both arrays encode alike (one chunk per tile): nothing is decoded or encoded again."""
    s_img, s_th = _zarr_array(Path(stage), "images"), _zarr_array(Path(stage), "thumbs")
    d_img, d_th = _zarr_array(Path(arrays), fmt.TILE_IMAGES), _zarr_array(Path(arrays), fmt.TILE_THUMBS)
    if _same_encoding(s_img, d_img):
        for i, c in enumerate(cands):
            _link_chunk(Path(stage) / "images", s_img, int(c), Path(arrays) / fmt.TILE_IMAGES, d_img, j0 + i)
    else:
        for i, c in enumerate(cands):
            d_img[j0 + i] = s_img[int(c)]
    if len(cands):
        d_th[j0 : j0 + len(cands)] = np.stack([np.asarray(s_th[int(c)]) for c in cands])
    return len(cands)


def _same_encoding(a: Any, b: Any) -> bool:
    """Whether a chunk file of ``a`` is one of ``b`` (same codecs, chunk shape, dtype and fill value)."""
    ma, mb = a.metadata, b.metadata
    return bool(getattr(ma, "zarr_format", 0) == 3 and ma.codecs == mb.codecs and a.chunks == b.chunks
                and a.dtype == b.dtype and ma.fill_value == mb.fill_value)


def _link_chunk(src_dir: Path, src: Any, i: int, dst_dir: Path, dst: Any, j: int) -> None:
    """Row chunk ``i`` of ``src`` becomes row chunk ``j`` of ``dst``: a hard link on the pack's file system (a
    copy where links are not supported). The staged chunk stays until the stage commits, so a retried task or
    a resumed build links it again; a missing one is an all-fill chunk, which zarr does not store."""
    rest = (0,) * (len(src.shape) - 1)
    f = src_dir / src.metadata.encode_chunk_key((i, *rest))
    to = dst_dir / dst.metadata.encode_chunk_key((j, *rest))
    if not f.exists():
        to.unlink(missing_ok=True)
        return
    to.parent.mkdir(parents=True, exist_ok=True)
    tmp = to.with_name(f".{to.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        os.link(f, tmp)
    except OSError:
        shutil.copyfile(f, tmp)
    os.replace(tmp, to)


def _create_stage_array(group: Any, name: str, shape: tuple[int, ...]) -> None:
    if name in group and tuple(group[name].shape) == shape:
        return
    group.create_array(name, shape=shape, dtype=np.uint8, chunks=(1, *shape[1:]), fill_value=0, overwrite=True)


def tile_cutter(client: Any, dconf: DistConf | None = None) -> CutTiles:
    """The tile loop of :func:`mapbuild.tiling.run`, on ``client``'s cluster (pass as ``cut=``)."""
    dconf = dconf or DistConf.from_dask_config()

    def cut(
        builder: PackBuilder,
        reader: MosaicReader,
        grid: GridParams,
        conf: TileConf,
        infos: Sequence[SourceInfo],
        crs: Any,
        say: Callable[[str], None],
        on_batch: Callable[[int], None] | None,
    ) -> dict[str, Any]:
        import zarr

        n_cand = grid.n_rows * grid.n_cols
        start, skipped_invalid, skipped_outside = builder.progress()
        n0 = builder.n_done
        px, tpx = grid.tile_px, int(builder.array(fmt.TILE_THUMBS).shape[1])
        staging = builder.path / STAGING_DIR / "tile"
        markers = staging / f"blocks-from-{start}"
        markers.mkdir(parents=True, exist_ok=True)
        group = zarr.open_group(store=str(staging / "stage.zarr"), mode="a")
        _create_stage_array(group, "images", (n_cand, px, px, 3))
        _create_stage_array(group, "thumbs", (n_cand, tpx, tpx, 3))
        job = _TileJob(
            tuple(str(s.path) for s in infos), crs.to_wkt(), conf, grid, str(staging / "stage.zarr"), str(markers)
        )
        step = max(1, int(dconf.block_tiles))
        blocks = [(c0, min(c0 + step, n_cand)) for c0 in range(start, n_cand, step)]
        n_done_before = sum(1 for c0, _ in blocks if (markers / f"{c0:010d}.json").exists())
        if n_done_before:
            say(f"tile: {n_done_before} of {len(blocks)} blocks already done")
        say(f"tile: {n_cand - start} grid cells in {len(blocks)} blocks on {_n_workers(client)} Dask workers")
        futures = [
            client.submit(tile_block, job, c0, c1, pure=False, retries=dconf.retries, key=f"tile-block-{c0}-{id(job)}")
            for c0, c1 in blocks
        ]
        results: list[dict[str, Any]] = []
        kept = 0
        for res in _as_completed(client, futures):
            results.append(res)
            kept += len(res["rows"])
            if on_batch is not None:
                on_batch(n0 + kept)
        results.sort(key=lambda r: int(r["c0"]))
        rows = [r for res in results for r in res["rows"]]
        skipped_invalid += sum(int(r["skipped_invalid"]) for r in results)
        skipped_outside += sum(int(r["skipped_outside"]) for r in results)
        best = max([float(r["best"]) for r in results], default=0.0)
        n_new = len(rows)
        if n_new:
            for name in (fmt.TILE_IMAGES, fmt.TILE_THUMBS):
                arr = builder.array(name)
                arr.resize((n0 + n_new, *arr.shape[1:]))
            # Placement blocks end on thumbnail-chunk boundaries (tile images are one chunk per tile).
            tchunk = int(builder.array(fmt.TILE_THUMBS).chunks[0])
            pstep = max(tchunk, -(-step // tchunk) * tchunk)
            edges = sorted({n0, n0 + n_new, *range(-(-n0 // pstep) * pstep, n0 + n_new, pstep)})
            cands = [int(r["cand"]) for r in rows]
            arrays_root = str(builder.path / fmt.ARRAYS_NAME)
            pf = [
                client.submit(
                    place_block, job.stage, arrays_root, cands[a - n0 : b - n0], a, pure=False, retries=dconf.retries
                )
                for a, b in zip(edges[:-1], edges[1:], strict=True)
            ]
            placed = sum(_as_completed(client, pf))
            assert placed == n_new
        builder.commit_rows(
            [{k: v for k, v in r.items() if k != "cand"} for r in rows],
            next_candidate=n_cand,
            skipped_invalid=skipped_invalid,
            skipped_outside=skipped_outside,
        )
        shutil.rmtree(staging, ignore_errors=True)
        n_done = builder.n_done
        return {
            "n_candidates": n_cand,
            "n_tiles": n_done,
            "skipped_invalid": skipped_invalid,
            "skipped_outside": skipped_outside,
            "best_valid": best if n_done == 0 else 1.0,
        }

    return cut


def _n_workers(client: Any) -> int:
    return len(client.scheduler_info().get("workers", {}))


# --- description ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _DescribeJob:
    pack: str
    conf: Any  # VprConf
    centres: np.ndarray
    arrays: str
    target: str
    dtype: str
    markers: str


def describe_block(job: _DescribeJob, i0: int, i1: int) -> int:
    """VLAD of tiles ``[i0, i1)`` on this worker, written straight into ``job.target`` rows ``i0:i1``."""
    marker = Path(job.markers) / f"{i0:010d}.json"
    done = _read_marker(marker)
    if done is not None and done.get("i1") == i1:
        return i1 - i0
    from mapbuild.description import tile_vlad
    from runtime.features.extractor import make_extractor
    from runtime.pack import MapPack

    ec = job.conf.extractor
    extractor = _cached(("extractor", json.dumps(to_dict(ec), sort_keys=True)), lambda: make_extractor(ec))
    pack = _cached(("pack", job.pack), lambda: MapPack.open(job.pack, verify=False))
    partial = pack.tiles.valid_fraction < 0.999  # same rule as the in-process stage
    rows: list[np.ndarray] = []
    for a in range(i0, i1, max(1, job.conf.batch)):
        ids = list(range(a, min(a + job.conf.batch, i1)))
        images = list(pack.tile_images(ids))
        feats = extractor.extract_batch(images)
        rows.extend(
            tile_vlad(extractor, job.centres, job.conf, f, im if partial[j] else None)
            for j, f, im in zip(ids, feats, images, strict=True)
        )
    out = np.stack(rows).astype(np.float32).astype(job.dtype)
    _zarr_array(Path(job.arrays), job.target)[i0:i1] = out
    _write_marker(marker, {"i0": i0, "i1": i1})
    return i1 - i0


RAW_ARRAY = "vpr/raw_vlad"  # staging: VLAD before PCA (never committed)
#: PCA is fitted on all tiles up to this many (as in process), on a random sample of this many beyond:
#: the SVD of a 625k x 8192 matrix does not fit a ground station.
PCA_ROWS = 20_000


def pca_block(job: _DescribeJob, pca: Any, dtype: str, i0: int, i1: int) -> int:
    """Project staged VLAD rows ``[i0, i1)`` with the fitted PCA into ``vpr/descriptors`` (block = chunk)."""
    from runtime.vpr.retrieval import DESC_ARRAY

    raw = np.asarray(_zarr_array(Path(job.arrays), RAW_ARRAY)[i0:i1], np.float32)
    _zarr_array(Path(job.arrays), DESC_ARRAY)[i0:i1] = pca.apply(raw).astype(dtype)
    return i1 - i0


def describe(
    conf: Any,
    pack_path: Path,
    client: Any,
    *,
    dconf: DistConf | None = None,
    extractor: Any = None,
    overwrite: bool = False,
    quiet: bool = False,
    log: Callable[[str], None] | None = None,
) -> np.ndarray:
    """`mapbuild.description.run` on ``client``'s cluster: same stage record, same descriptors
    (within float rounding of the PCA product), then the same index stage."""
    from mapbuild import description
    from mapbuild.progress import progress_bar
    from runtime.features.extractor import check_identity, make_extractor
    from runtime.pack import MapPack
    from runtime.vpr.pca import Pca
    from runtime.vpr.retrieval import DESC_ARRAY, PCA_COMPONENTS, PCA_MEAN, VOCAB_ARRAY

    say = log or (lambda _m: None)
    dconf = dconf or DistConf.from_dask_config()
    pack_path = Path(pack_path)
    pack = MapPack.open(pack_path)
    vst = pack.require_stage("vocab", hint="run `mapbuild vocab PACK` first")
    request = description.describe_request(conf, vst["vocab_sha256"])
    old = pack.manifest["stages"].get(description.STAGE)
    extractor = extractor or make_extractor(conf.extractor)
    if old and not overwrite and old["config"].get("request") == request and pack.has_array(DESC_ARRAY):
        return description.run(conf, pack_path, extractor=extractor, quiet=quiet, log=say)
    check_identity(vst["extractor"], extractor.identity, where="vocabulary")
    t0 = time.perf_counter()
    centres = np.asarray(pack.load(VOCAB_ARRAY), np.float32)
    n, dim = pack.n_tiles, int(centres.shape[0] * centres.shape[1])
    use_pca = bool(conf.pca.dim)
    target = RAW_ARRAY if use_pca else DESC_ARRAY
    dtype = np.dtype(np.float32 if use_pca or not conf.float16 else np.float16)
    step = max(1, int(dconf.block_tiles))
    staging = pack_path / STAGING_DIR / f"describe-{hashing.json_hash(request)[:16]}"
    with PackWriter.open(pack_path) as w:
        w.drop_stage(description.INDEX_STAGE)
        _, reused = w.open_or_create_array(
            target, (n, dim), dtype, chunks=(min(step, max(n, 1)), dim), per_tile=True, onboard=not use_pca
        )
        if not reused:
            shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir(parents=True, exist_ok=True)
        job = _DescribeJob(
            str(pack_path),
            conf,
            centres,
            str(pack_path / fmt.ARRAYS_NAME),
            target,
            dtype.str,
            str(staging),
        )
        blocks = [(i0, min(i0 + step, n)) for i0 in range(0, n, step)]
        say(f"describe: {n} tiles in {len(blocks)} blocks on {_n_workers(client)} Dask workers")
        futures = [
            client.submit(describe_block, job, a, b, pure=False, retries=dconf.retries, key=f"describe-{a}-{id(job)}")
            for a, b in blocks
        ]
        with progress_bar(n, "describe: tiles", quiet=quiet) as update:
            for k in _as_completed(client, futures):
                update(int(k))
        pca = None
        arrays = [DESC_ARRAY]
        if use_pca:
            raw = w.array(RAW_ARRAY)
            rows = np.arange(n) if n <= PCA_ROWS else np.sort(np.random.default_rng(0).choice(n, PCA_ROWS, False))
            pca = Pca.fit(
                np.asarray(raw.get_orthogonal_selection((rows, slice(None))), np.float32), conf.pca.dim, conf.pca.whiten
            )
            say(f"describe: PCA {dim} -> {pca.dim}{' (whitened)' if pca.whiten else ''} (fitted on {len(rows)} tiles)")
            sdt = np.dtype(np.float16 if conf.float16 else np.float32)
            w.create_array(DESC_ARRAY, (n, pca.dim), sdt, chunks=(min(step, max(n, 1)), pca.dim), per_tile=True)
            pf = [
                client.submit(pca_block, job, pca, sdt.str, a, b, pure=False, retries=dconf.retries) for a, b in blocks
            ]
            for _ in _as_completed(client, pf):
                pass
            w.write_array(PCA_MEAN, pca.mean)
            w.write_array(PCA_COMPONENTS, pca.components)
            w.delete_array(RAW_ARRAY)
            arrays += [PCA_MEAN, PCA_COMPONENTS]
            out_dim = pca.dim
        else:
            out_dim = dim
        config = description.stage_config(request, conf, extractor.identity, vst, pca, out_dim)
        w.commit_stage(
            description.STAGE,
            config,
            arrays=arrays,
            summary={"seconds": time.perf_counter() - t0, "n_tiles": n, "dask_workers": _n_workers(client)},
        )
    shutil.rmtree(pack_path / STAGING_DIR, ignore_errors=True)
    desc32 = np.asarray(MapPack.open(pack_path).load(DESC_ARRAY), np.float32)
    say(f"describe: {n} tiles x {out_dim} on the cluster in {time.perf_counter() - t0:.1f} s")
    description.build_index(conf, pack_path, desc32, overwrite=overwrite, log=say)
    return desc32


__all__ = ["RAW_ARRAY", "DistConf", "cluster", "describe", "describe_block", "place_block", "tile_block", "tile_cutter"]
