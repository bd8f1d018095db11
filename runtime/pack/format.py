"""On-disk layout of a map pack and the rules for reading packs of other format versions."""

from __future__ import annotations

from pathlib import Path

from runtime.errors import PackVersionError

#: Directory suffix of a map pack (``brighton.fpack/``).
PACK_SUFFIX = ".fpack"
#: Version of the on-disk *format* (not of the content). Semver: a reader accepts the same major version
#: and any minor/patch up to its own minor (older minors add nothing it needs; newer minors may add
#: required fields it does not know, so they are refused with a clear message).
SCHEMA_VERSION = "1.0.0"

MANIFEST_NAME = "manifest.json"
# Optional manifest field: the map's horizontal accuracy against the Earth, 1-sigma per axis, metres.
MAP_ACCURACY_KEY = "map_accuracy_m"
TABLE_NAME = "tiles.duckdb"
ARRAYS_NAME = "arrays.zarr"
BLOBS_DIR = "blobs"

#: Name of the temporary sibling the tile stage builds in (``.NAME.fpack.partial``); a rerun resumes it.
PARTIAL_PREFIX = "."
PARTIAL_SUFFIX = ".partial"

# Arrays written by the tile stage (row i of every per-tile array belongs to tile id i).
TILE_IMAGES = "tiles/images"
TILE_THUMBS = "tiles/thumbs"
PREVIEW_IMAGE = "preview/image"

TILE_STAGE = "tile"

#: Tile table columns, in order: name -> DuckDB type.
TILE_COLUMNS: dict[str, str] = {
    "id": "INTEGER",
    "row": "INTEGER",
    "col": "INTEGER",
    "easting": "DOUBLE",
    "northing": "DOUBLE",
    "lat": "DOUBLE",
    "lon": "DOUBLE",
    "min_e": "DOUBLE",
    "min_n": "DOUBLE",
    "max_e": "DOUBLE",
    "max_n": "DOUBLE",
    "valid_fraction": "DOUBLE",
    "source": "VARCHAR",
}


def parse_semver(text: str) -> tuple[int, int, int]:
    parts = str(text).split(".")
    if len(parts) != 3 or not all(p.isdigit() for p in parts):
        raise PackVersionError(f"schema_version {text!r} is not semver MAJOR.MINOR.PATCH")
    return int(parts[0]), int(parts[1]), int(parts[2])


def check_compatible(version: str, *, where: object = "pack") -> None:
    """Raise :class:`PackVersionError` unless this code can read format ``version``."""
    major, minor, _ = parse_semver(version)
    my_major, my_minor, _ = parse_semver(SCHEMA_VERSION)
    if major != my_major:
        what = "older" if major < my_major else "newer"
        raise PackVersionError(
            f"{where}: pack format {version} is {what} than this software reads ({SCHEMA_VERSION})",
            hint="rebuild the pack with this version's mapbuild"
            if major < my_major
            else "upgrade foundloc on this machine, or rebuild the pack with a matching mapbuild",
        )
    if minor > my_minor:
        raise PackVersionError(
            f"{where}: pack format {version} has features this software ({SCHEMA_VERSION}) does not know",
            hint="upgrade foundloc on this machine",
        )


def is_pack_dir(path: Path) -> bool:
    """A directory with a manifest (complete or not). Used to refuse overwriting things that are not packs."""
    return path.is_dir() and (path / MANIFEST_NAME).is_file()


def partial_path(pack_path: Path) -> Path:
    """The temporary sibling a build of ``pack_path`` writes into before its final rename."""
    return pack_path.parent / f"{PARTIAL_PREFIX}{pack_path.name}{PARTIAL_SUFFIX}"


def schema_path() -> Path:
    """The manifest's JSON Schema. The canonical file is ``schemas/mappack.schema.json`` (shared with
    non-Python tools); ``runtime/pack/mappack.schema.json`` links to it so installed wheels carry a copy."""
    here = Path(__file__).parent / "mappack.schema.json"
    return here if here.is_file() else Path(__file__).resolve().parents[2] / "schemas" / "mappack.schema.json"
