"""The onboard reader of a map pack (no rasterio/dask: this runs on the drone)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pyproj import CRS

from runtime.errors import PackError, PackIncompleteError, PackIntegrityError, PackNotFoundError, PackVersionError
from runtime.geo import from_lonlat, to_lonlat
from runtime.pack import format as fmt
from runtime.pack import hashing


@dataclass(frozen=True)
class GridParams:
    """Tile grid in the pack CRS. Tile (row, col) is centred at
    ``(origin_e + footprint_m/2 + col*stride_m, origin_n - footprint_m/2 - row*stride_m)``;
    row 0 is the northernmost row. ``origin`` is the grid's north-west corner, in whole metres."""

    stride_m: float
    footprint_m: float
    tile_px: int
    origin_e: float
    origin_n: float
    n_rows: int
    n_cols: int

    @property
    def gsd_m(self) -> float:
        """Ground sample distance of the tile images (metres per tile pixel)."""
        return self.footprint_m / self.tile_px

    @property
    def origin(self) -> tuple[float, float]:
        return (self.origin_e, self.origin_n)

    def centre(self, row: Any, col: Any) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        e = self.origin_e + self.footprint_m / 2 + np.asarray(col, float) * self.stride_m
        n = self.origin_n - self.footprint_m / 2 - np.asarray(row, float) * self.stride_m
        return e, n

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GridParams:
        return cls(
            stride_m=float(d["stride_m"]),
            footprint_m=float(d["footprint_m"]),
            tile_px=int(d["tile_px"]),
            origin_e=float(d["origin_e"]),
            origin_n=float(d["origin_n"]),
            n_rows=int(d["n_rows"]),
            n_cols=int(d["n_cols"]),
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "stride_m": self.stride_m,
            "footprint_m": self.footprint_m,
            "tile_px": self.tile_px,
            "gsd_m": self.gsd_m,
            "origin_e": self.origin_e,
            "origin_n": self.origin_n,
            "n_rows": self.n_rows,
            "n_cols": self.n_cols,
        }


@dataclass(frozen=True)
class TileTable:
    """The tile table as numpy columns, indexed by tile id (``id[i] == i``)."""

    id: NDArray[np.int64]
    row: NDArray[np.int64]
    col: NDArray[np.int64]
    easting: NDArray[np.float64]
    northing: NDArray[np.float64]
    lat: NDArray[np.float64]
    lon: NDArray[np.float64]
    bounds: NDArray[np.float64]  # (N, 4): min_e, min_n, max_e, max_n in the pack CRS
    valid_fraction: NDArray[np.float64]
    source: NDArray[np.str_]

    def __len__(self) -> int:
        return int(self.id.shape[0])

    @property
    def en(self) -> NDArray[np.float64]:
        """(N, 2) tile centres (easting, northing) in the pack CRS."""
        return np.stack([self.easting, self.northing], axis=1)

    def columns(self) -> dict[str, np.ndarray]:
        b = self.bounds
        return {
            "id": self.id,
            "row": self.row,
            "col": self.col,
            "easting": self.easting,
            "northing": self.northing,
            "lat": self.lat,
            "lon": self.lon,
            "min_e": b[:, 0],
            "min_n": b[:, 1],
            "max_e": b[:, 2],
            "max_n": b[:, 3],
            "valid_fraction": self.valid_fraction,
            "source": self.source,
        }


DUCKDB_STORAGE_V1 = 64  # storage format number of DuckDB's v1.0.0 storage, which packs are written in


def duckdb_storage_version(db_path: Path) -> int:
    """The storage format number in a DuckDB file's main header (64: v1.0.0 storage; later formats are larger)."""
    with open(db_path, "rb") as fh:
        head = fh.read(20)
    return int.from_bytes(head[12:20], "little")


def load_tile_table(db_path: Path) -> TileTable:
    import duckdb

    if not db_path.is_file():
        raise PackIncompleteError(f"{db_path}: tile table is missing", hint="rebuild the pack with mapbuild tile")
    with open(db_path, "rb") as fh:
        head = fh.read(12)
    if head[8:12] != b"DUCK":
        # DuckDB would otherwise sniff other formats (SQLite...) and try to download a reader extension.
        raise PackIntegrityError(f"{db_path}: tile table is not a DuckDB database",
                                 hint="reinstall or rebuild the pack")
    try:
        con = duckdb.connect(str(db_path), read_only=True, config={
            "threads": 1, "autoinstall_known_extensions": False, "autoload_known_extensions": False})
    except duckdb.Error as exc:
        one_line = " ".join(str(exc).split())
        storage = duckdb_storage_version(db_path)
        if storage > DUCKDB_STORAGE_V1 and "version" in one_line.lower():
            raise PackVersionError(
                f"{db_path}: tile table is in DuckDB storage format {storage}, which the installed duckdb "
                f"{duckdb.__version__} cannot read ({one_line[:160]})",
                hint="upgrade duckdb on this machine (pip install -U duckdb), or rebuild the pack with a mapbuild "
                f"that writes storage v1.0.0 (format {DUCKDB_STORAGE_V1}, read by duckdb 1.x and 2.x)",
            ) from None
        raise PackIntegrityError(f"{db_path}: cannot open tile table ({one_line})", hint="rebuild the pack") from None
    try:
        cols = ", ".join(fmt.TILE_COLUMNS)
        data = con.execute(f"SELECT {cols} FROM tiles ORDER BY id").fetchnumpy()
    except duckdb.Error as exc:
        one_line = " ".join(str(exc).split())
        raise PackIntegrityError(f"{db_path}: unreadable tile table ({one_line})", hint="rebuild the pack") from None
    finally:
        con.close()

    def col(name: str, dtype: Any) -> np.ndarray:
        return np.asarray(np.ma.filled(data[name]) if np.ma.isMaskedArray(data[name]) else data[name], dtype=dtype)

    table = TileTable(
        id=col("id", np.int64),
        row=col("row", np.int64),
        col=col("col", np.int64),
        easting=col("easting", np.float64),
        northing=col("northing", np.float64),
        lat=col("lat", np.float64),
        lon=col("lon", np.float64),
        bounds=np.stack([col(c, np.float64) for c in ("min_e", "min_n", "max_e", "max_n")], axis=1)
        if len(data["id"])
        else np.zeros((0, 4)),
        valid_fraction=col("valid_fraction", np.float64),
        source=np.asarray([str(s) for s in data["source"]], dtype=np.str_),
    )
    if not np.array_equal(table.id, np.arange(len(table))):
        raise PackIntegrityError(f"{db_path}: tile ids are not 0..N-1", hint="rebuild the pack")
    return table


def table_hash(table: TileTable) -> str:
    return hashing.columns_hash(table.columns(), fmt.TILE_COLUMNS)


def read_manifest(path: Path) -> dict[str, Any]:
    mpath = path / fmt.MANIFEST_NAME
    try:
        text = mpath.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise PackNotFoundError(
            f"{path}: not a map pack (no {fmt.MANIFEST_NAME})", hint="build one with mapbuild tile"
        ) from None
    except UnicodeDecodeError:
        raise PackIntegrityError(f"{mpath}: not UTF-8 text", hint="the copy is damaged; reinstall it") from None
    except OSError as exc:
        raise PackError(f"{mpath}: cannot read ({exc.strerror})") from None
    try:
        manifest = json.loads(text)
    except RecursionError:
        raise PackIntegrityError(f"{mpath}: JSON nested too deeply", hint="the copy is damaged; reinstall it") from None
    except json.JSONDecodeError as exc:
        raise PackIntegrityError(
            f"{mpath}: not valid JSON (line {exc.lineno}: {exc.msg})", hint="the copy is damaged; reinstall it"
        ) from None
    if not isinstance(manifest, dict):
        raise PackIntegrityError(f"{mpath}: manifest is not a JSON object", hint="reinstall or rebuild the pack")
    return manifest


def safe_member(root: Path, rel: str, what: str) -> Path:
    """``root / rel`` for a path taken from a manifest, refusing anything that leaves the pack directory:
    absolute paths, ``..`` components, and symlinks (anywhere on the way) that resolve outside ``root``."""
    pure = Path(rel)
    if not rel or pure.is_absolute() or rel.startswith(("/", "\\")) or ".." in pure.parts or "\\" in rel \
            or ":" in pure.parts[0]:
        raise PackIntegrityError(f"{root / fmt.MANIFEST_NAME}: {what} path {rel!r} leaves the pack directory",
                                 hint="the manifest is not trustworthy; reinstall or rebuild the pack")
    target = root / pure
    real_root = root.resolve()
    if not target.resolve().is_relative_to(real_root):
        raise PackIntegrityError(f"{target}: {what} is a link to {target.resolve()}, outside the pack",
                                 hint="packs must be self-contained; reinstall or rebuild the pack")
    return target


def check_no_escaping_links(root: Path) -> None:
    """Refuse symlinks inside the pack that point outside it (a chunk or table swapped for a link).

    ``os.scandir`` reads each entry's type from the directory itself: no ``stat`` per chunk file, which made this
    walk a tenth of a single-photo query's time on a pack of a few thousand chunks. Links are not followed."""
    import os

    real_root = root.resolve()
    stack = [os.fspath(root)]
    while stack:
        with os.scandir(stack.pop()) as entries:
            for e in entries:
                if e.is_symlink():
                    f = Path(e.path)
                    if not f.resolve().is_relative_to(real_root):
                        raise PackIntegrityError(f"{f}: is a link to {f.resolve()}, outside the pack",
                                                 hint="packs must be self-contained; reinstall or rebuild the pack")
                elif e.is_dir(follow_symlinks=False):
                    stack.append(e.path)


def _valid_array_name(name: str) -> bool:
    parts = name.split("/")
    return bool(name) and all(p and p not in (".", "..") and "\\" not in p for p in parts)


def validate_manifest(manifest: dict[str, Any], *, where: object) -> None:
    """Schema-version check, then JSON Schema validation; raises the matching :class:`PackError`."""
    version = manifest.get("schema_version")
    if not isinstance(version, str):
        raise PackIntegrityError(f"{where}: manifest has no schema_version", hint="reinstall or rebuild the pack")
    fmt.check_compatible(version, where=where)
    import jsonschema

    schema = json.loads(fmt.schema_path().read_text(encoding="utf-8"))
    validator = jsonschema.Draft202012Validator(schema)
    errors = sorted(validator.iter_errors(manifest), key=lambda e: list(e.absolute_path))
    if errors:
        err = errors[0]
        loc = "/".join(str(p) for p in err.absolute_path) or "(root)"
        raise PackIntegrityError(f"{where}: manifest field {loc}: {err.message}", hint="reinstall or rebuild the pack")


class CheckedArray:
    """A pack array whose slices are checked against the pack's hashes before they are returned
    (:meth:`MapPack.verify_rows`); sliceable like the zarr array, along axis 0 by a slice or an index."""

    def __init__(self, pack: MapPack, name: str) -> None:
        self.pack, self.name = pack, name
        arr = pack.array(name)
        self.shape, self.dtype = tuple(int(v) for v in arr.shape), arr.dtype

    def __getitem__(self, key: Any) -> np.ndarray:
        first = key[0] if isinstance(key, tuple) else key
        if isinstance(first, slice):
            lo, hi, _ = first.indices(self.shape[0])
        elif isinstance(first, (int, np.integer)):
            lo = int(first) % self.shape[0]
            hi = lo + 1
        else:
            lo, hi = 0, self.shape[0]
        self.pack.verify_rows(self.name, lo, hi)
        return np.asarray(self.pack.array(self.name)[key])


class MapPack:
    """A map pack opened for reading. See :mod:`runtime.pack` for the layout and API."""

    def __init__(self, path: Path, manifest: dict[str, Any], table: TileTable) -> None:
        self.path = path
        self.manifest = manifest
        self.tiles = table
        self._group: Any = None
        self._arrays: dict[str, Any] = {}
        self._verified: set[str] = set()  # arrays whose content hash was checked (once per open)
        self._blocks_verified: dict[str, set[int]] = {}  # blocks of large arrays checked (verify_rows)

    # --- opening and checking ----------------------------------------------------------------------
    @classmethod
    def open(cls, path: str | Path, *, verify: bool = True) -> MapPack:
        """Open a complete pack. ``verify`` checks the schema, the tile table hash and every array's
        recorded shape (cheap); :meth:`verify_contents` additionally hashes every array's values."""
        p = Path(path)
        if not p.exists():
            raise PackNotFoundError(f"{p}: no such map pack", hint="check --pack, or build it with mapbuild tile")
        if not p.is_dir():
            raise PackNotFoundError(f"{p}: not a map pack (expected a {fmt.PACK_SUFFIX} directory)")
        manifest = read_manifest(p)
        if manifest.get("complete") is not True:
            raise PackIncompleteError(f"{p}: the pack build was not finished", hint="rerun mapbuild tile to resume it")
        if verify:
            validate_manifest(manifest, where=p)
        else:
            fmt.check_compatible(str(manifest.get("schema_version", "0.0.0")), where=p)
        check_no_escaping_links(p)
        for part in (fmt.TABLE_NAME, fmt.ARRAYS_NAME):
            safe_member(p, part, part)
        table = load_tile_table(p / fmt.TABLE_NAME)
        pack = cls(p, manifest, table)
        if verify:
            pack._verify_structure()
        return pack

    def _verify_structure(self) -> None:
        tinfo = self.manifest["tables"]["tiles"]
        if int(tinfo["rows"]) != len(self.tiles) or int(self.manifest["n_tiles"]) != len(self.tiles):
            raise PackIntegrityError(
                f"{self.path}: tile table has {len(self.tiles)} rows but the manifest says "
                f"{tinfo['rows']} rows and {self.manifest['n_tiles']} tiles",
                hint="reinstall or rebuild the pack",
            )
        if table_hash(self.tiles) != tinfo["sha256"]:
            raise PackIntegrityError(
                f"{self.path / fmt.TABLE_NAME}: tile table content does not match its hash",
                hint="reinstall or rebuild the pack",
            )
        self._check_crs_and_bounds()
        for name, info in self.manifest["arrays"].items():
            if not _valid_array_name(name):
                raise PackIntegrityError(f"{self.path / fmt.MANIFEST_NAME}: array name {name!r} is not a plain "
                                         "relative path", hint="reinstall or rebuild the pack")
            arr = self.array(name)
            if list(arr.shape) != list(info["shape"]) or str(np.dtype(arr.dtype)) != info["dtype"]:
                raise PackIntegrityError(
                    f"{self.path}: array {name} is {arr.dtype}{list(arr.shape)}, manifest says "
                    f"{info['dtype']}{info['shape']}",
                    hint="reinstall or rebuild the pack",
                )
            if info.get("per_tile") and arr.shape[0] != len(self.tiles):
                raise PackIntegrityError(
                    f"{self.path}: array {name} has {arr.shape[0]} rows for {len(self.tiles)} tiles",
                    hint="rerun the stage that wrote it with --overwrite",
                )
        for name, info in self.manifest["blobs"].items():
            f = safe_member(self.path, str(info["file"]), f"blob {name}")
            if not f.is_file() or f.stat().st_size != int(info["size"]):
                raise PackIntegrityError(
                    f"{f}: blob {name} is missing or has the wrong size", hint="reinstall or rebuild the pack"
                )
        if hashing.pack_id(self.manifest) != self.manifest["pack_id"]:
            raise PackIntegrityError(
                f"{self.path / fmt.MANIFEST_NAME}: pack_id does not match the manifest's content",
                hint="the manifest was edited or damaged; reinstall or rebuild the pack",
            )

    def _check_crs_and_bounds(self) -> None:
        """Manifest fields outside ``pack_id`` that change positions must agree with what is hashed: the
        EPSG code with the CRS WKT, the coverage with the tile table."""
        c = self.manifest["crs"]
        where = self.path / fmt.MANIFEST_NAME
        if c.get("epsg") and c.get("wkt"):
            try:
                same = CRS.from_epsg(int(c["epsg"])) == CRS.from_wkt(c["wkt"])
            except Exception:  # pyproj raises CRSError for unknown codes or bad WKT
                same = False
            if not same:
                raise PackIntegrityError(f"{where}: crs.epsg {c['epsg']} does not match crs.wkt",
                                         hint="the manifest was edited or damaged; reinstall or rebuild the pack")
        if len(self.tiles):
            b = self.bounds
            tb = self.tiles.bounds
            tol = float(self.manifest["grid"]["footprint_m"])
            if not (np.isfinite(b).all() and tb[:, 0].min() >= b[0] - tol and tb[:, 1].min() >= b[1] - tol
                    and tb[:, 2].max() <= b[2] + tol and tb[:, 3].max() <= b[3] + tol):
                raise PackIntegrityError(f"{where}: bounds {list(b)} do not contain the tile table's tiles",
                                         hint="the manifest was edited or damaged; reinstall or rebuild the pack")

    def verify_array(self, name: str) -> None:
        """Hash array ``name``'s values against the manifest (done once per open; streams, bounded memory)."""
        if name in self._verified:
            return
        self._check_hash(name, self.array(name))

    def verify_rows(self, name: str, lo: int, hi: int) -> None:
        """Check rows ``lo .. hi`` of array ``name`` before they are used: the blocks they fall in, against the
        per-block hashes a large array records (each block once per open), else the whole array once."""
        entry = self.manifest["arrays"][name]
        blocks, step = entry.get("block_sha256"), int(entry.get("block_rows") or 0)
        if not blocks or step <= 0 or name in self._verified:
            self.verify_array(name)
            return
        arr = self.array(name)
        done = self._blocks_verified.setdefault(name, set())
        for b in range(max(0, lo) // step, (max(lo + 1, hi) - 1) // step + 1):
            if b in done or b >= len(blocks):
                continue
            try:
                digest = hashing.block_hash(arr, b * step, step)
            except Exception as exc:  # a damaged chunk fails inside the codec with library-specific errors
                raise PackIntegrityError(
                    f"{self.path}: array {name} cannot be decoded ({type(exc).__name__}: {exc})",
                    hint="reinstall or rebuild the pack",
                ) from None
            if digest != blocks[b]:
                raise PackIntegrityError(
                    f"{self.path}: array {name} rows {b * step}..{(b + 1) * step - 1} do not match their hash",
                    hint="reinstall or rebuild the pack",
                )
            done.add(b)

    def checked(self, name: str) -> CheckedArray:
        """Array ``name`` read by slices, each slice's rows checked first (:meth:`verify_rows`): for large
        arrays read in parts (the overview of a large map)."""
        return CheckedArray(self, name)

    def _check_hash(self, name: str, values: Any) -> None:
        try:
            digest = hashing.array_hash(values)
        except PackError:
            raise
        except Exception as exc:  # a damaged chunk fails inside the codec with library-specific errors
            raise PackIntegrityError(
                f"{self.path}: array {name} cannot be decoded ({type(exc).__name__}: {exc})",
                hint="reinstall or rebuild the pack",
            ) from None
        if digest != self.manifest["arrays"][name]["sha256"]:
            raise PackIntegrityError(
                f"{self.path}: array {name} does not match its content hash",
                hint="reinstall or rebuild the pack",
            )
        self._verified.add(name)

    def verify_contents(self) -> None:
        """Hash every array and blob and compare with the manifest (reads the whole pack)."""
        for name, info in self.manifest["arrays"].items():
            try:
                digest = hashing.array_hash(self.array(name))
            except PackError:
                raise
            except Exception as exc:  # a damaged chunk fails inside the codec with library-specific errors
                raise PackIntegrityError(
                    f"{self.path}: array {name} cannot be decoded ({type(exc).__name__}: {exc})",
                    hint="reinstall or rebuild the pack",
                ) from None
            if digest != info["sha256"]:
                raise PackIntegrityError(
                    f"{self.path}: array {name} does not match its content hash",
                    hint="reinstall or rebuild the pack",
                )
        for name in self.manifest["blobs"]:
            self.blob(name)

    # --- metadata ------------------------------------------------------------------------------------
    @property
    def schema_version(self) -> str:
        return str(self.manifest["schema_version"])

    @property
    def pack_id(self) -> str:
        return str(self.manifest["pack_id"])

    @property
    def short_id(self) -> str:
        return self.pack_id[:12]

    @property
    def name(self) -> str:
        return self.path.name.removesuffix(fmt.PACK_SUFFIX)

    @cached_property
    def crs(self) -> CRS:
        c = self.manifest["crs"]
        return CRS.from_epsg(c["epsg"]) if c.get("epsg") else CRS.from_wkt(c["wkt"])

    @cached_property
    def grid(self) -> GridParams:
        return GridParams.from_dict(self.manifest["grid"])

    @property
    def stride_m(self) -> float:
        return self.grid.stride_m

    @property
    def footprint_m(self) -> float:
        return self.grid.footprint_m

    @property
    def tile_px(self) -> int:
        return self.grid.tile_px

    @property
    def origin(self) -> tuple[float, float]:
        return self.grid.origin

    @property
    def n_tiles(self) -> int:
        return len(self.tiles)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """Map coverage (min_e, min_n, max_e, max_n) in the pack CRS."""
        b = self.manifest["bounds"]["pack_crs"]
        return (float(b[0]), float(b[1]), float(b[2]), float(b[3]))

    @property
    def bounds_wgs84(self) -> tuple[float, float, float, float]:
        """Map coverage (lon_min, lat_min, lon_max, lat_max)."""
        b = self.manifest["bounds"]["wgs84"]
        return (float(b[0]), float(b[1]), float(b[2]), float(b[3]))

    @property
    def stages(self) -> dict[str, dict[str, Any]]:
        """Stage name -> the resolved configuration it ran with."""
        return {k: v["config"] for k, v in self.manifest["stages"].items()}

    def has_stage(self, name: str) -> bool:
        return name in self.manifest["stages"]

    def require_stage(self, name: str, *, hint: str | None = None) -> dict[str, Any]:
        if name not in self.manifest["stages"]:
            raise PackIncompleteError(
                f"{self.path}: the pack has no '{name}' stage (stages: {', '.join(self.manifest['stages'])})",
                hint=hint or f"run mapbuild {name} on it (or mapbuild build)",
            )
        return dict(self.manifest["stages"][name]["config"])

    # --- arrays and blobs ------------------------------------------------------------------------------
    def _root(self) -> Any:
        if self._group is None:
            import zarr

            try:
                self._group = zarr.open_group(store=str(self.path / fmt.ARRAYS_NAME), mode="r")
            except Exception as exc:
                raise PackIntegrityError(
                    f"{self.path / fmt.ARRAYS_NAME}: cannot open the array store ({exc})",
                    hint="reinstall or rebuild the pack",
                ) from None
        return self._group

    def has_array(self, name: str) -> bool:
        """True when a stage recorded array ``name`` (arrays not in the manifest are unfinished work)."""
        return name in self.manifest["arrays"]

    def array(self, name: str) -> Any:
        """The read-only zarr array ``name`` (slicing it gives numpy)."""
        if name not in self.manifest["arrays"]:
            if name in (self.manifest.get("slimmed") or {}).get("dropped", []):
                raise PackIncompleteError(
                    f"{self.path}: array '{name}' was dropped from this onboard copy (mapbuild export --onboard)",
                    hint=f"use the full pack, or export with --keep {name}",
                )
            raise PackIncompleteError(
                f"{self.path}: the pack has no array '{name}'",
                hint=f"arrays: {', '.join(sorted(self.manifest['arrays'])) or 'none'}",
            )
        if name in self._arrays:
            return self._arrays[name]
        try:
            arr = self._root()[name]
            self._arrays[name] = arr
            return arr
        except KeyError:
            raise PackIntegrityError(
                f"{self.path / fmt.ARRAYS_NAME}: array '{name}' is recorded but missing",
                hint="reinstall or rebuild the pack",
            ) from None
        except PackError:
            raise
        except Exception as exc:  # damaged zarr metadata fails inside zarr with library-specific errors
            raise PackIntegrityError(
                f"{self.path / fmt.ARRAYS_NAME}: array '{name}' metadata is unreadable ({type(exc).__name__})",
                hint="reinstall or rebuild the pack",
            ) from None

    def load(self, name: str) -> np.ndarray:
        """Array ``name`` as an in-memory numpy array, checked against its content hash (the first time)."""
        arr = self.array(name)
        try:
            values = np.asarray(arr[...])
        except Exception as exc:  # a damaged chunk fails inside the codec with library-specific errors
            raise PackIntegrityError(
                f"{self.path}: array {name} cannot be decoded ({type(exc).__name__}: {exc})",
                hint="reinstall or rebuild the pack",
            ) from None
        if name not in self._verified:
            self._check_hash(name, values)
        return values

    def array_attrs(self, name: str) -> dict[str, Any]:
        self.array(name)
        return dict(self.manifest["arrays"][name].get("attrs") or {})

    def has_blob(self, name: str) -> bool:
        return name in self.manifest["blobs"]

    def blob(self, name: str) -> bytes:
        """The bytes of blob ``name``, checked against the manifest's sha256."""
        info = self.manifest["blobs"].get(name)
        if info is None:
            raise PackIncompleteError(
                f"{self.path}: the pack has no blob '{name}'",
                hint=f"blobs: {', '.join(sorted(self.manifest['blobs'])) or 'none'}",
            )
        f = safe_member(self.path, str(info["file"]), f"blob {name}")
        try:
            data = f.read_bytes()
        except OSError:
            raise PackIntegrityError(f"{f}: blob '{name}' is missing", hint="reinstall or rebuild the pack") from None
        if hashing.sha256_bytes(data) != info["sha256"]:
            raise PackIntegrityError(
                f"{f}: blob '{name}' does not match its hash", hint="reinstall or rebuild the pack"
            )
        return data

    # --- tiles ---------------------------------------------------------------------------------------
    def tile_image(self, tile_id: int) -> NDArray[np.uint8]:
        """(tile_px, tile_px, 3) uint8 north-up RGB image of tile ``tile_id`` (row 0 = north edge)."""
        tid = int(tile_id)
        if not 0 <= tid < len(self.tiles):
            raise IndexError(f"tile id {tid} out of range 0..{len(self.tiles) - 1}")
        self.verify_array(fmt.TILE_IMAGES)
        return np.asarray(self.array(fmt.TILE_IMAGES)[tid])

    def tile_images(self, tile_ids: Any) -> NDArray[np.uint8]:
        """The full-size images of ``tile_ids`` (N, px, px, 3), in that order."""
        return self._rows(fmt.TILE_IMAGES, tile_ids)

    def tile_thumbs(self, tile_ids: Any) -> NDArray[np.uint8]:
        """The thumbnails of ``tile_ids`` (N, t, t, 3), in that order (area-averaged from the tile; a few
        times cheaper to read than the images, for work at or below their size)."""
        return self._rows(fmt.TILE_THUMBS, tile_ids)

    def tile_thumb(self, tile_id: int) -> NDArray[np.uint8]:
        return self.tile_thumbs([tile_id])[0]

    def _rows(self, name: str, rows: Any) -> NDArray[np.uint8]:
        """Rows of a per-tile array in the order given, each chunk decoded once: consecutive chunks are read
        as one slice (zarr decodes a slice's chunks concurrently; one row at a time would decode a chunk of
        many thumbnails once per row)."""
        ids = np.asarray(rows, dtype=np.int64).reshape(-1)
        arr = self.array(name)
        out = np.zeros((len(ids), *arr.shape[1:]), np.dtype(arr.dtype))
        if not len(ids):
            return out
        c = max(1, int(arr.chunks[0]))
        ks = np.unique(ids // c)
        for run in np.split(ks, np.flatnonzero(np.diff(ks) > 1) + 1):
            lo, hi = int(run[0]) * c, min((int(run[-1]) + 1) * c, int(arr.shape[0]))
            inside = (ids >= lo) & (ids < hi)
            self.verify_rows(name, lo, hi)
            out[inside] = np.asarray(arr[lo:hi])[ids[inside] - lo]
        return out

    def nearest_tiles(self, easting: float, northing: float, k: int = 1) -> NDArray[np.int64]:
        """Ids of the ``k`` tiles whose centres are nearest (easting, northing), nearest first."""
        d2 = (self.tiles.easting - easting) ** 2 + (self.tiles.northing - northing) ** 2
        k = min(int(k), len(d2))
        idx = np.argpartition(d2, k - 1)[:k] if k < len(d2) else np.arange(len(d2))
        return np.asarray(idx[np.argsort(d2[idx], kind="stable")], dtype=np.int64)

    def nearest_tile(self, easting: float, northing: float) -> int:
        return int(self.nearest_tiles(easting, northing, 1)[0])

    def tiles_within(self, easting: float, northing: float, radius_m: float) -> NDArray[np.int64]:
        """Ids of tiles whose centres lie within ``radius_m`` of (easting, northing), nearest first."""
        d2 = (self.tiles.easting - easting) ** 2 + (self.tiles.northing - northing) ** 2
        idx = np.flatnonzero(d2 <= radius_m**2)
        return np.asarray(idx[np.argsort(d2[idx], kind="stable")], dtype=np.int64)

    def tiles_containing(self, easting: float, northing: float) -> NDArray[np.int64]:
        b = self.tiles.bounds
        inside = (b[:, 0] <= easting) & (easting <= b[:, 2]) & (b[:, 1] <= northing) & (northing <= b[:, 3])
        return np.flatnonzero(inside).astype(np.int64)

    # --- coordinates -----------------------------------------------------------------------------------
    def from_lonlat(self, lon: Any, lat: Any) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """WGS84 (lon, lat) -> (easting, northing) in the pack CRS."""
        return from_lonlat(self.crs, lon, lat)

    def to_lonlat(self, easting: Any, northing: Any) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(easting, northing) in the pack CRS -> WGS84 (lon, lat)."""
        return to_lonlat(self.crs, easting, northing)

    def covers(self, easting: float, northing: float, margin_m: float = 0.0) -> bool:
        b = self.bounds
        return b[0] - margin_m <= easting <= b[2] + margin_m and b[1] - margin_m <= northing <= b[3] + margin_m

    def covers_lonlat(self, lon: float, lat: float, margin_m: float = 0.0) -> bool:
        e, n = self.from_lonlat(lon, lat)
        return self.covers(float(e), float(n), margin_m)

    # --- preview -----------------------------------------------------------------------------------
    def preview(self) -> tuple[NDArray[np.uint8], tuple[float, float, float, float, float, float]]:
        """Downsampled north-up image of the whole map and its affine transform in the pack CRS, as
        ``(a, b, c, d, e, f)`` with ``easting = a*col + b*row + c``, ``northing = d*col + e*row + f``
        (pixel-corner convention, as rasterio's ``Affine``)."""
        info = self.manifest["preview"]
        t = info["transform"]
        return self.load(info["array"]), (float(t[0]), float(t[1]), float(t[2]), float(t[3]), float(t[4]), float(t[5]))

    def close(self) -> None:
        self._group = None
        self._arrays.clear()

    def __enter__(self) -> MapPack:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"MapPack({str(self.path)!r}, id={self.short_id}, tiles={self.n_tiles}, crs={self.crs.to_string()})"
