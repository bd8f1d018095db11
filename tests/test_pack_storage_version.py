"""The map pack's DuckDB tile table is a contract between the ground station's duckdb and the board's.

Packs are written in DuckDB's v1.0.0 storage (format 64), which duckdb 1.x and 2.x read; a tile table in a
format the installed duckdb cannot read is refused with a :class:`PackVersionError` naming the file.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from mapbuild import tiling
from mapbuild.testdata import texture_fill, write_geotiff
from runtime.errors import PackVersionError
from runtime.pack import MapPack
from runtime.pack import format as fmt
from runtime.pack.reader import DUCKDB_STORAGE_V1, duckdb_storage_version

ROOT = Path(__file__).resolve().parents[1]
CONF = tiling.TileConf(stride_m=20.0, footprint_m=30.0, tile_px=32, thumb_px=8, min_valid=0.5)
_HEADER = 4096  # DuckDB's main header block: an 8-byte checksum, then magic "DUCK" and the storage number


def _checksum(block: bytes) -> int:
    """DuckDB's block checksum: seed 5381 XOR each little-endian 64-bit word times a mixing constant."""
    out = 5381
    for (word,) in struct.iter_unpack("<Q", block):
        out ^= (word * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
    return out


def _set_storage_version(db: Path, version: int) -> None:
    """Write the header a newer DuckDB would: its storage number, with a valid header checksum."""
    with open(db, "r+b") as fh:
        head = bytearray(fh.read(_HEADER))
        assert struct.unpack("<Q", head[:8])[0] == _checksum(bytes(head[8:])), "not DuckDB's header layout"
        head[12:20] = struct.pack("<Q", version)
        head[:8] = struct.pack("<Q", _checksum(bytes(head[8:])))
        fh.seek(0)
        fh.write(head)


@pytest.fixture()
def pack_path(tmp_path: Path) -> Path:
    tif = write_geotiff(tmp_path / "o.tif", crs="EPSG:32615", transform=(0.5, 0, 560000.0, 0, -0.5, 5190000.0),
                        width=160, height=160, fill=texture_fill(seed=3))
    return tiling.run(CONF, [tif], tmp_path / "site.fpack").path


def test_pack_tile_table_is_written_in_duckdb_v1_storage(pack_path: Path) -> None:
    assert duckdb_storage_version(pack_path / fmt.TABLE_NAME) == DUCKDB_STORAGE_V1
    assert len(MapPack.open(pack_path).tiles) > 0


def test_tile_table_in_a_newer_storage_format_is_refused_clearly(pack_path: Path) -> None:
    db = pack_path / fmt.TABLE_NAME
    _set_storage_version(db, 100_000)  # a format no duckdb reads yet
    with pytest.raises(PackVersionError, match=r"tiles\.duckdb.*storage format 100000.*installed duckdb") as err:
        MapPack.open(pack_path)
    assert "upgrade duckdb" in str(err.value) and str(db) in str(err.value)
    # The same file with its real storage number opens again: the refusal came from the format alone.
    _set_storage_version(db, DUCKDB_STORAGE_V1)
    assert len(MapPack.open(pack_path).tiles) > 0


_READ_WITH_OLD_DUCKDB = """
import json, sys
import duckdb
from runtime.pack import MapPack
p = MapPack.open(sys.argv[1])
print(json.dumps({"duckdb": duckdb.__version__, "n_tiles": len(p.tiles), "pack_id": p.pack_id}))
"""


def _old_duckdb() -> Path | None:
    where = os.environ.get("FOUNDLOC_DUCKDB1", str(ROOT / ".venv" / "compat" / "duckdb1"))
    return Path(where) if (Path(where) / "duckdb").is_dir() else None


@pytest.mark.skipif(_old_duckdb() is None, reason="duckdb 1.0 is installed apart by make setup (locks/compat.txt)")
def test_pack_built_here_is_read_by_duckdb_1(pack_path: Path) -> None:
    old = _old_duckdb()
    assert old is not None
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(old), str(ROOT)])}
    res = subprocess.run([sys.executable, "-c", _READ_WITH_OLD_DUCKDB, str(pack_path)], env=env,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    got = json.loads(res.stdout)
    here = MapPack.open(pack_path)
    assert got["duckdb"].startswith("1.")
    assert got["n_tiles"] == len(here.tiles) and got["pack_id"] == here.pack_id
