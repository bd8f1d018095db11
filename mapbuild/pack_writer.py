"""Writing map packs: the tile stage's atomic builder and the API later stages use to add to a pack.

See :mod:`runtime.pack` for the layout. Two entry points:

* :class:`PackBuilder` (tile stage): builds a new pack in the temporary sibling ``.NAME.fpack.partial``
  (resumable: rows committed to the table mark finished tiles) and renames it into place in
  :meth:`PackBuilder.finish`, so an interrupted build never leaves a pack that looks complete.
* :class:`PackWriter` (every later stage): adds arrays and blobs to a complete pack, then
  :meth:`PackWriter.commit_stage` records them (content hashes, resolved config) with one atomic
  manifest rewrite. Until then readers do not see them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import errno
import json
import os
import re
import shutil
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mapbuild.errors import OutputError
from runtime import __version__
from runtime.config import to_dict
from runtime.errors import PackIncompleteError, PackIntegrityError
from runtime.pack import format as fmt
from runtime.pack import hashing
from runtime.pack.reader import load_tile_table, read_manifest, table_hash

#: Scratch folder inside a pack (or its partial build) for distributed stages' staging arrays and per-block
#: markers (:mod:`mapbuild.distributed`); removed when the stage commits.
STAGING_DIR = ".staging"
# arrays larger than this also record a hash per block of rows (a 100 km^2 map's tile images are ~12 GB of
# values: a runtime that reads a few tiles checks those blocks, not the whole array first)
BLOCK_HASH_BYTES = 64 << 20
_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]+(/[A-Za-z0-9_.-]+)*$")


def now_iso() -> str:
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")


def _check_name(name: str) -> str:
    if not _NAME_RE.match(name) or any(part in (".", "..") for part in name.split("/")):
        raise ValueError(f"invalid array/blob name {name!r}: use letters, digits, _ . - and / separators")
    return name


def _json_config(config: Any) -> dict[str, Any]:
    """A resolved config (frozen dataclass or mapping) as plain JSON data."""
    data = to_dict(config) if dataclasses.is_dataclass(config) or isinstance(config, Mapping) else config
    out = json.loads(json.dumps(data, allow_nan=False))
    if not isinstance(out, dict):
        raise TypeError("a stage config must be a dataclass or a mapping")
    return out


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write JSON to ``path`` through a temp file, fsync and rename (readers see old or new, never half)."""
    tmp = path.with_name(path.name + ".tmp")
    data = json.dumps(obj, indent=2, sort_keys=False, allow_nan=False) + "\n"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def output_error_from_oserror(path: Path, exc: OSError) -> OutputError:
    if exc.errno == errno.ENOSPC:
        return OutputError(path, "no space left on device while writing the pack", hint="free space and rerun")
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return OutputError(path, "not writable", hint="choose another --out or fix permissions")
    return OutputError(path, f"write failed ({exc.strerror or exc})", hint="check the disk and rerun")


class _ArrayStore:
    """Shared zarr/blob plumbing of the builder and the writer."""

    path: Path
    manifest: dict[str, Any]

    def __init__(self) -> None:
        self._group: Any = None
        self._pending: dict[str, dict[str, Any]] = {}
        self._pending_blobs: dict[str, bool] = {}

    def _root(self) -> Any:
        if self._group is None:
            import zarr

            self._group = zarr.open_group(store=str(self.path / fmt.ARRAYS_NAME), mode="a")
        return self._group

    def _delete_node(self, name: str) -> None:
        root = self._root()
        if name in root:
            del root[name]

    def create_array(
        self,
        name: str,
        shape: Sequence[int],
        dtype: Any,
        *,
        chunks: Sequence[int] | None = None,
        per_tile: bool = False,
        attrs: Mapping[str, Any] | None = None,
        onboard: bool = True,
    ) -> Any:
        """Create (replacing any earlier one) a writable zarr array, zstd-compressed; fill it by slices.
        ``onboard=False`` marks a build-time array that ``mapbuild export --onboard`` leaves out."""
        _check_name(name)
        self._delete_node(name)
        shape_t = tuple(int(s) for s in shape)
        if chunks is None:
            row = max(1, int(np.prod(shape_t[1:], dtype=np.int64)) * np.dtype(dtype).itemsize)
            chunks = (max(1, min(max(shape_t[0], 1), (4 << 20) // row)), *shape_t[1:]) if shape_t else ()
        arr = self._root().create_array(
            name, shape=shape_t, dtype=np.dtype(dtype), chunks=tuple(int(c) for c in chunks), fill_value=0
        )
        if attrs:
            arr.attrs.update(json.loads(json.dumps(dict(attrs))))
        self._pending[name] = {"per_tile": bool(per_tile), "attrs": dict(attrs or {}), "onboard": bool(onboard)}
        return arr

    def open_or_create_array(
        self,
        name: str,
        shape: Sequence[int],
        dtype: Any,
        *,
        chunks: Sequence[int],
        per_tile: bool = False,
        attrs: Mapping[str, Any] | None = None,
        onboard: bool = True,
    ) -> tuple[Any, bool]:
        """Like :meth:`create_array`, but keep an existing uncommitted array of the same shape, dtype and
        chunks (a resumed distributed stage keeps the blocks its workers already wrote). Returns
        ``(array, reused)``."""
        _check_name(name)
        root = self._root()
        if name in root:
            arr = root[name]
            same = (
                tuple(arr.shape) == tuple(int(s) for s in shape)
                and np.dtype(arr.dtype) == np.dtype(dtype)
                and tuple(arr.chunks) == tuple(int(c) for c in chunks)
            )
            if same:
                self._pending[name] = {"per_tile": bool(per_tile), "attrs": dict(attrs or {}), "onboard": bool(onboard)}
                return arr, True
        arr = self.create_array(name, shape, dtype, chunks=chunks, per_tile=per_tile, attrs=attrs, onboard=onboard)
        return arr, False

    def array(self, name: str) -> Any:
        """The writable zarr array ``name`` (committed or not)."""
        return self._root()[_check_name(name)]

    def delete_array(self, name: str) -> None:
        """Remove an uncommitted (staging) array."""
        self._delete_node(_check_name(name))
        self._pending.pop(name, None)

    def write_array(
        self,
        name: str,
        data: np.ndarray,
        *,
        chunks: Sequence[int] | None = None,
        per_tile: bool = False,
        attrs: Mapping[str, Any] | None = None,
        onboard: bool = True,
    ) -> None:
        """Write a whole in-memory array as ``name``."""
        data = np.asarray(data)
        arr = self.create_array(
            name, data.shape, data.dtype, chunks=chunks, per_tile=per_tile, attrs=attrs, onboard=onboard
        )
        if data.size:
            arr[...] = data

    def write_blob(self, name: str, data: bytes, *, onboard: bool = True) -> None:
        """Write opaque bytes as blob ``name`` (temp file + rename); ``onboard=False``: build-time only."""
        _check_name(name)
        self._pending_blobs[name] = bool(onboard)
        f = self.path / fmt.BLOBS_DIR / name
        f.parent.mkdir(parents=True, exist_ok=True)
        tmp = f.with_name(f.name + ".tmp")
        with open(tmp, "wb") as fh:
            fh.write(bytes(data))
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, f)

    def _array_entry(self, name: str, stage: str) -> dict[str, Any]:
        root = self._root()
        if name not in root:
            raise ValueError(f"array {name!r} was never written")
        arr = root[name]
        pend = self._pending.get(name) or self.manifest["arrays"].get(name) or {}
        big = int(np.prod(arr.shape, dtype=np.int64)) * np.dtype(arr.dtype).itemsize > BLOCK_HASH_BYTES
        whole, step, blocks = hashing.array_hashes(arr, blocks=big)
        entry = {
            "shape": [int(s) for s in arr.shape],
            "dtype": str(np.dtype(arr.dtype)),
            "chunks": [int(c) for c in arr.chunks],
            "sha256": whole,
            "stage": stage,
            "per_tile": bool(pend.get("per_tile", False)),
            "attrs": dict(pend.get("attrs") or {}),
            "onboard": bool(pend.get("onboard", True)),
        }
        if big:  # a reader checks the blocks it reads instead of hashing gigabytes first
            entry.update(block_rows=step, block_sha256=blocks)
        return entry

    def _blob_entry(self, name: str, stage: str) -> dict[str, Any]:
        f = self.path / fmt.BLOBS_DIR / name
        if not f.is_file():
            raise ValueError(f"blob {name!r} was never written")
        return {
            "file": f"{fmt.BLOBS_DIR}/{name}",
            "size": f.stat().st_size,
            "sha256": hashing.sha256_file(f),
            "stage": stage,
            "onboard": self._pending_blobs.get(name, (self.manifest["blobs"].get(name) or {}).get("onboard", True)),
        }

    def _record_stage(
        self,
        name: str,
        config: Any,
        arrays: Iterable[str],
        blobs: Iterable[str],
        summary: Mapping[str, Any] | None,
    ) -> None:
        arrays, blobs = list(arrays), list(blobs)
        old = self.manifest["stages"].get(name)
        if old:  # arrays the stage wrote before but not now are no longer its output
            for a in old.get("arrays", []):
                if a not in arrays:
                    self.manifest["arrays"].pop(a, None)
            for b in old.get("blobs", []):
                if b not in blobs:
                    self.manifest["blobs"].pop(b, None)
        for a in arrays:
            entry = self._array_entry(a, name)
            if entry["per_tile"] and entry["shape"][0] != int(self.manifest["n_tiles"]):
                raise ValueError(
                    f"per-tile array {a!r} has {entry['shape'][0]} rows for {self.manifest['n_tiles']} tiles"
                )
            self.manifest["arrays"][a] = entry
        for b in blobs:
            self.manifest["blobs"][b] = self._blob_entry(b, name)
        self.manifest["stages"][name] = {
            "config": _json_config(config),
            "completed": now_iso(),
            "tool_version": __version__,
            "arrays": arrays,
            "blobs": blobs,
            "summary": json.loads(json.dumps(dict(summary or {}))),
        }
        self.manifest["updated"] = now_iso()
        self.manifest["pack_id"] = hashing.pack_id(self.manifest)

    def save_manifest(self) -> None:
        write_json_atomic(self.path / fmt.MANIFEST_NAME, self.manifest)


class PackWriter(_ArrayStore):
    """Adds a stage's arrays and blobs to a complete pack. Use as a context manager."""

    def __init__(self, path: Path, manifest: dict[str, Any]) -> None:
        super().__init__()
        self.path = path
        self.manifest = manifest

    @classmethod
    def open(cls, path: str | Path) -> PackWriter:
        p = Path(path)
        from runtime.pack.reader import MapPack

        MapPack.open(p, verify=True)  # refuses missing, unfinished, incompatible or damaged packs
        if not os.access(p, os.W_OK):
            raise OutputError(p, "pack is not writable", hint="fix permissions or copy the pack")
        return cls(p, read_manifest(p))

    @property
    def n_tiles(self) -> int:
        return int(self.manifest["n_tiles"])

    def stage_config(self, name: str) -> dict[str, Any] | None:
        st = self.manifest["stages"].get(name)
        return None if st is None else dict(st["config"])

    def stage_is_current(self, name: str, config: Any) -> bool:
        """True when stage ``name`` already ran with exactly ``config`` (so an idempotent rerun can skip)."""
        st = self.manifest["stages"].get(name)
        if st is None or st["config"] != _json_config(config):
            return False
        root = self._root()
        return all(a in root for a in st["arrays"]) and all(
            (self.path / fmt.BLOBS_DIR / b).is_file() for b in st["blobs"]
        )

    def commit_stage(
        self,
        name: str,
        config: Any,
        *,
        arrays: Iterable[str] = (),
        blobs: Iterable[str] = (),
        summary: Mapping[str, Any] | None = None,
    ) -> None:
        """Record stage ``name``: hash its arrays/blobs, store its resolved config, rewrite the manifest."""
        if name == fmt.TILE_STAGE:
            raise ValueError("the tile stage is written by PackBuilder")
        try:
            self._record_stage(name, config, arrays, blobs, summary)
            self.save_manifest()
        except OSError as exc:
            raise output_error_from_oserror(self.path, exc) from None

    def add_block_hashes(self) -> list[str]:
        """Record per-block hashes for the large arrays of a pack made before they existed, checking each
        array's whole hash on the way (one read of it); the names of the arrays updated. The pack id does not
        change: it covers the whole-array hashes."""
        done = []
        root = self._root()
        for name, entry in sorted(self.manifest["arrays"].items()):
            nbytes = int(np.prod(entry["shape"], dtype=np.int64)) * np.dtype(entry["dtype"]).itemsize
            if entry.get("block_sha256") or nbytes <= BLOCK_HASH_BYTES or name not in root:
                continue
            whole, step, blocks = hashing.array_hashes(root[name])
            if whole != entry["sha256"]:
                raise PackIntegrityError(f"{self.path}: array {name} does not match its content hash",
                                         hint="reinstall or rebuild the pack")
            entry.update(block_rows=step, block_sha256=blocks)
            done.append(name)
        if done:
            self.manifest["updated"] = now_iso()
            self.save_manifest()
        return done

    def drop_stage(self, name: str) -> None:
        """Forget stage ``name`` and delete its arrays and blobs (before rerunning it with --overwrite)."""
        st = self.manifest["stages"].pop(name, None)
        if st is None:
            return
        for a in st.get("arrays", []):
            self.manifest["arrays"].pop(a, None)
        for b in st.get("blobs", []):
            self.manifest["blobs"].pop(b, None)
        self.manifest["updated"] = now_iso()
        self.manifest["pack_id"] = hashing.pack_id(self.manifest)
        self.save_manifest()
        for a in st.get("arrays", []):
            self._delete_node(a)
        for b in st.get("blobs", []):
            (self.path / fmt.BLOBS_DIR / b).unlink(missing_ok=True)

    def close(self) -> None:
        self._group = None

    def __enter__(self) -> PackWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class PackBuilder(_ArrayStore):
    """Builds a new pack (the tile stage) in the temporary sibling, resumably, and renames it into place."""

    def __init__(self, final_path: Path, partial: Path, manifest: dict[str, Any]) -> None:
        super().__init__()
        self.final_path = final_path
        self.path = partial
        self.manifest = manifest
        import duckdb

        # The tile table is read on the board, often by an older duckdb: storage v1.0.0 is what every duckdb
        # since 0.10 reads (2.x writes its own format by default, which 1.x refuses).
        self._con = duckdb.connect(
            str(partial / fmt.TABLE_NAME), config={"threads": 1, "storage_compatibility_version": "v1.0.0"}
        )

    @classmethod
    def start(
        cls,
        final_path: Path,
        base_manifest: dict[str, Any],
        *,
        build_key: str,
        tile_px: int,
        thumb_px: int,
    ) -> tuple[PackBuilder, bool]:
        """Open the partial build of ``final_path`` if it was started with the same ``build_key``
        (returns ``resumed=True``), else start a fresh one from ``base_manifest``."""
        partial = fmt.partial_path(final_path)
        if partial.exists():
            try:
                old = read_manifest(partial)
            except Exception:
                old = {}
            if old.get("build_key") == build_key and (partial / fmt.TABLE_NAME).is_file():
                b = cls(final_path, partial, old)
                b._reconcile()
                return b, True
            shutil.rmtree(partial)
        partial.mkdir(parents=True)
        manifest = dict(base_manifest)
        manifest.update(
            {
                "schema_version": fmt.SCHEMA_VERSION,
                "complete": False,
                "build_key": build_key,
                "created": now_iso(),
                "updated": now_iso(),
                "tool": {"name": "mapbuild", "version": __version__},
                "tables": {},
                "arrays": {},
                "blobs": {},
                "stages": {},
                "n_tiles": 0,
            }
        )
        write_json_atomic(partial / fmt.MANIFEST_NAME, manifest)
        b = cls(final_path, partial, manifest)
        # No PRIMARY KEY (an index, see finish); ids are written 0..N-1 in order and the reader checks that.
        cols = ", ".join(f"{k} {v} NOT NULL" for k, v in fmt.TILE_COLUMNS.items())
        b._con.execute(f"CREATE TABLE tiles ({cols})")
        b._con.execute(
            "CREATE TABLE progress (next_candidate INTEGER, skipped_invalid INTEGER, skipped_outside INTEGER)"
        )
        b._con.execute("INSERT INTO progress VALUES (0, 0, 0)")
        b.create_array(
            fmt.TILE_IMAGES, (0, tile_px, tile_px, 3), np.uint8, chunks=(1, tile_px, tile_px, 3), per_tile=True
        )
        b.create_array(
            fmt.TILE_THUMBS, (0, thumb_px, thumb_px, 3), np.uint8, chunks=(64, thumb_px, thumb_px, 3), per_tile=True
        )
        return b, False

    def _reconcile(self) -> None:
        """Trim arrays written past the last committed row (an interruption between image and row)."""
        n = self.n_done
        root = self._root()
        for name in (fmt.TILE_IMAGES, fmt.TILE_THUMBS):
            arr = root[name]
            if arr.shape[0] != n:
                arr.resize((n, *arr.shape[1:]))
            self._pending[name] = {"per_tile": True, "attrs": {}}

    @property
    def n_done(self) -> int:
        row = self._con.execute("SELECT count(*) FROM tiles").fetchone()
        return int(row[0]) if row else 0

    def progress(self) -> tuple[int, int, int]:
        """(next grid candidate to process, tiles skipped for low valid fraction, tiles skipped outside)."""
        row = self._con.execute("SELECT next_candidate, skipped_invalid, skipped_outside FROM progress").fetchone()
        assert row is not None
        return int(row[0]), int(row[1]), int(row[2])

    def add_tiles(
        self,
        rows: Sequence[Mapping[str, Any]],
        images: np.ndarray,
        thumbs: np.ndarray,
        *,
        next_candidate: int,
        skipped_invalid: int,
        skipped_outside: int,
    ) -> None:
        """Append finished tiles; images first, then rows and progress in one transaction (the commit
        point a resume trusts)."""
        root = self._root()
        n0 = self.n_done
        k = len(rows)
        if k:
            for name, data in ((fmt.TILE_IMAGES, images), (fmt.TILE_THUMBS, thumbs)):
                arr = root[name]
                arr.resize((n0 + k, *arr.shape[1:]))
                arr[n0 : n0 + k] = data
        self.commit_rows(
            rows, next_candidate=next_candidate, skipped_invalid=skipped_invalid, skipped_outside=skipped_outside
        )

    def commit_rows(
        self,
        rows: Sequence[Mapping[str, Any]],
        *,
        next_candidate: int,
        skipped_invalid: int,
        skipped_outside: int,
    ) -> None:
        """Insert rows (ids continue the table) and the progress in one transaction: the commit point a
        resume trusts. The caller has already written their images (:meth:`add_tiles` does both)."""
        n0 = self.n_done
        k = len(rows)
        self._con.execute("BEGIN TRANSACTION")
        try:
            if k:
                cols = list(fmt.TILE_COLUMNS)
                values = [[n0 + i if c == "id" else r[c] for c in cols] for i, r in enumerate(rows)]
                self._con.executemany(f"INSERT INTO tiles VALUES ({', '.join('?' for _ in cols)})", values)
            self._con.execute(
                "UPDATE progress SET next_candidate = ?, skipped_invalid = ?, skipped_outside = ?",
                [int(next_candidate), int(skipped_invalid), int(skipped_outside)],
            )
            self._con.execute("COMMIT")
        except BaseException:
            self._con.execute("ROLLBACK")
            raise

    def has_preview(self) -> bool:
        return "preview" in self.manifest and fmt.PREVIEW_IMAGE in self._root()

    def set_preview(self, image: np.ndarray, transform: Sequence[float]) -> None:
        self.write_array(fmt.PREVIEW_IMAGE, np.asarray(image, np.uint8), chunks=(512, 512, 3))
        self.manifest["preview"] = {"array": fmt.PREVIEW_IMAGE, "transform": [float(v) for v in transform]}
        self.save_manifest()

    def finish(self, config: Any, summary: Mapping[str, Any], *, overwrite: bool) -> Path:
        """Hash everything, mark complete and rename into place; returns the pack path."""
        shutil.rmtree(self.path / STAGING_DIR, ignore_errors=True)
        self._con.execute("DROP TABLE IF EXISTS progress")
        # No DuckDB index on the table (nor a primary key, which is one): the reader loads it whole, and
        # duckdb 2.x serialises indexes in a form duckdb 1.x cannot read, even in v1.0.0 storage.
        self._con.execute("CHECKPOINT")
        self._con.close()
        table = load_tile_table(self.path / fmt.TABLE_NAME)
        self.manifest["n_tiles"] = len(table)
        self.manifest["tables"] = {
            "tiles": {
                "file": fmt.TABLE_NAME,
                "rows": len(table),
                "columns": list(fmt.TILE_COLUMNS),
                "sha256": table_hash(table),
            }
        }
        arrays = [fmt.TILE_IMAGES, fmt.TILE_THUMBS]
        self._record_stage(fmt.TILE_STAGE, config, arrays, [], summary)
        preview = self.manifest.get("preview", {}).get("array")
        if preview:
            entry = self._array_entry(preview, fmt.TILE_STAGE)
            self.manifest["arrays"][preview] = entry
            self.manifest["stages"][fmt.TILE_STAGE]["arrays"].append(preview)
        self.manifest.pop("build_key", None)
        self.manifest["complete"] = True
        self.manifest["pack_id"] = hashing.pack_id(self.manifest)
        self.save_manifest()
        self._group = None
        final = self.final_path
        trash = final.parent / f".{final.name}.old"
        if final.exists():
            if not overwrite:
                raise OutputError(final, "appeared while building", hint="rerun with --overwrite")
            if trash.exists():
                shutil.rmtree(trash)
            os.rename(final, trash)
        os.rename(self.path, final)
        _fsync_dir(final.parent)
        if trash.exists():
            shutil.rmtree(trash, ignore_errors=True)
        return final

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._con.close()
        self._group = None


def require_pack(path: Path) -> None:
    """Raise unless ``path`` is a complete pack (for commands that add to one)."""
    if not fmt.is_pack_dir(path):
        raise PackIncompleteError(f"{path}: not a map pack", hint="build it first with mapbuild tile")
