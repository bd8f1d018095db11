"""The pack reader (runtime) and the stage write API (mapbuild.pack_writer) on real DuckDB/Zarr files."""

from __future__ import annotations

import json
from pathlib import Path

import duckdb
import numpy as np
import pytest

from mapbuild import tiling
from mapbuild.pack_writer import PackWriter
from mapbuild.testdata import texture_fill, write_geotiff
from runtime.errors import PackIncompleteError, PackIntegrityError, PackNotFoundError, PackVersionError
from runtime.pack import SCHEMA_VERSION, MapPack
from runtime.pack import format as fmt
from runtime.pack.validate import validate_pack

CONF = tiling.TileConf(stride_m=20.0, footprint_m=30.0, tile_px=32, thumb_px=8, min_valid=0.5)


@pytest.fixture()
def pack_path(tmp_path: Path) -> Path:
    tif = write_geotiff(
        tmp_path / "o.tif",
        crs="EPSG:32615",
        transform=(0.5, 0, 560000.0, 0, -0.5, 5190000.0),
        width=200,
        height=200,
        fill=texture_fill(seed=2),
    )
    return tiling.run(CONF, [tif], tmp_path / "site.fpack").path


def _edit_manifest(path: Path, fn) -> None:
    m = json.loads((path / fmt.MANIFEST_NAME).read_text())
    fn(m)
    (path / fmt.MANIFEST_NAME).write_text(json.dumps(m))


def test_reader_exposes_grid_table_images_and_lookup(pack_path: Path) -> None:
    p = MapPack.open(pack_path)
    assert p.schema_version == SCHEMA_VERSION and len(p.pack_id) == 64
    assert p.crs.to_epsg() == 32615
    g = p.grid
    assert (g.stride_m, g.footprint_m, g.tile_px, g.origin) == (20.0, 30.0, 32, (560000.0, 5190000.0))
    t = p.tiles
    assert len(t) == p.n_tiles == 24 and t.id.tolist() == list(range(24))  # 5 x 5 cells, one corner < 50 %
    assert t.bounds.shape == (24, 4) and t.source.tolist() == ["o.tif"] * 24
    np.testing.assert_allclose(t.bounds[:, 2] - t.bounds[:, 0], 30.0)
    img = p.tile_image(7)
    assert img.shape == (32, 32, 3) and img.dtype == np.uint8
    assert p.tile_images([1, 2]).shape == (2, 32, 32, 3) and p.tile_thumb(0).shape == (8, 8, 3)
    # batched reads (a chunk decoded once) give each row in the order asked, repeats included
    ids = [9, 2, 2, 23, 0, 10]
    for name, batch in (("tiles/images", p.tile_images), ("tiles/thumbs", p.tile_thumbs)):
        arr = p.array(name)
        np.testing.assert_array_equal(batch(ids), np.stack([np.asarray(arr[i]) for i in ids]))
    assert p.tile_thumbs([]).shape == (0, 8, 8, 3)
    e, n = t.easting[12] + 3.0, t.northing[12] - 4.0
    assert p.nearest_tile(e, n) == 12
    assert p.nearest_tiles(e, n, k=3)[0] == 12 and len(p.nearest_tiles(e, n, k=3)) == 3
    assert 12 in p.tiles_within(e, n, 10.0) and 12 in p.tiles_containing(e, n)
    lon, lat = p.to_lonlat(t.easting[12], t.northing[12])
    assert lat == pytest.approx(t.lat[12]) and p.covers_lonlat(float(lon), float(lat))
    assert not p.covers_lonlat(0.0, 0.0)
    prev, (a, b, c, d, ee, f) = p.preview()
    assert prev.ndim == 3 and (b, d) == (0.0, 0.0) and c == p.bounds[0] and f == p.bounds[3]
    assert p.stages["tile"]["stride_m"] == 20.0 and p.require_stage("tile")["tile_px"] == 32
    with pytest.raises(PackIncompleteError, match="mapbuild describe"):
        p.require_stage("describe")


def test_writer_adds_arrays_and_blobs_atomically(pack_path: Path) -> None:
    before = MapPack.open(pack_path).pack_id
    desc = np.random.default_rng(0).standard_normal((24, 16)).astype(np.float32)
    with PackWriter.open(pack_path) as w:
        assert not w.stage_is_current("describe", {"k": 1})
        w.write_array("vpr/descriptors", desc, per_tile=True, attrs={"extractor": "test"})
        z = w.create_array("vpr/big", (24, 4), np.float32, chunks=(10, 4), per_tile=True)
        z[0:24] = 1.5
        w.write_blob("vpr/index.bin", b"\x00\x01index")
        assert not MapPack.open(pack_path).has_array("vpr/descriptors")  # invisible until committed
        w.commit_stage(
            "describe", {"k": 1}, arrays=["vpr/descriptors", "vpr/big"], blobs=["vpr/index.bin"], summary={"n": 24}
        )
        assert w.stage_is_current("describe", {"k": 1}) and not w.stage_is_current("describe", {"k": 2})
    assert not list(pack_path.glob("*.tmp"))
    p = validate_pack(pack_path)
    assert p.pack_id != before
    np.testing.assert_array_equal(p.load("vpr/descriptors"), desc)
    assert p.array_attrs("vpr/descriptors") == {"extractor": "test"}
    assert float(p.array("vpr/big")[3, 2]) == 1.5
    assert p.blob("vpr/index.bin") == b"\x00\x01index"
    assert p.stages["describe"] == {"k": 1}
    with pytest.raises(ValueError):  # the array is read-only
        p.array("vpr/big")[0, 0] = 2.0
    with PackWriter.open(pack_path) as w:
        with pytest.raises(ValueError, match="rows for 24 tiles"):
            w.write_array("vpr/short", desc[:3], per_tile=True)
            w.commit_stage("bad", {}, arrays=["vpr/short"])
        w.drop_stage("describe")
    p = validate_pack(pack_path)
    assert not p.has_array("vpr/descriptors") and not p.has_blob("vpr/index.bin") and p.pack_id == before


def test_damaged_blob_is_refused_on_read(pack_path: Path) -> None:
    with PackWriter.open(pack_path) as w:
        w.write_blob("idx", b"abcdef")
        w.commit_stage("index", {}, blobs=["idx"])
    (pack_path / "blobs" / "idx").write_bytes(b"abcdeF")
    p = MapPack.open(pack_path)
    with pytest.raises(PackIntegrityError, match="idx.*does not match its hash"):
        p.blob("idx")


def test_open_refuses_missing_unfinished_incompatible_and_damaged(pack_path: Path, tmp_path: Path) -> None:
    with pytest.raises(PackNotFoundError, match="no such map pack"):
        MapPack.open(tmp_path / "nope.fpack")
    (tmp_path / "empty.fpack").mkdir()
    with pytest.raises(PackNotFoundError, match="not a map pack"):
        MapPack.open(tmp_path / "empty.fpack")

    _edit_manifest(pack_path, lambda m: m.update(schema_version="2.0.0"))
    with pytest.raises(PackVersionError, match="2.0.0 is newer.*upgrade foundloc"):
        MapPack.open(pack_path)
    _edit_manifest(pack_path, lambda m: m.update(schema_version="1.7.0"))
    with pytest.raises(PackVersionError, match="upgrade"):
        MapPack.open(pack_path)
    _edit_manifest(pack_path, lambda m: m.update(schema_version="0.9.0"))
    with pytest.raises(PackVersionError, match="older.*rebuild"):
        MapPack.open(pack_path)
    _edit_manifest(pack_path, lambda m: m.update(schema_version=SCHEMA_VERSION))
    MapPack.open(pack_path)

    _edit_manifest(pack_path, lambda m: m.pop("grid"))
    with pytest.raises(PackIntegrityError, match="'grid' is a required property"):
        MapPack.open(pack_path)


def test_tampering_is_detected(pack_path: Path) -> None:
    m0 = json.loads((pack_path / fmt.MANIFEST_NAME).read_text())
    con = duckdb.connect(str(pack_path / fmt.TABLE_NAME))
    con.execute("UPDATE tiles SET easting = easting + 1 WHERE id = 3")
    con.close()
    with pytest.raises(PackIntegrityError, match="tile table content does not match"):
        MapPack.open(pack_path)
    con = duckdb.connect(str(pack_path / fmt.TABLE_NAME))
    con.execute("UPDATE tiles SET easting = easting - 1 WHERE id = 3")
    con.close()
    MapPack.open(pack_path)
    (pack_path / fmt.MANIFEST_NAME).write_text(json.dumps({**m0, "n_tiles": 23}))
    with pytest.raises(PackIntegrityError, match="23"):
        MapPack.open(pack_path)
    m1 = json.loads(json.dumps(m0))
    m1["grid"]["stride_m"] = 25.0
    (pack_path / fmt.MANIFEST_NAME).write_text(json.dumps(m1))
    with pytest.raises(PackIntegrityError, match="pack_id does not match"):
        MapPack.open(pack_path)
    (pack_path / fmt.MANIFEST_NAME).write_text("{ not json")
    with pytest.raises(PackIntegrityError, match="not valid JSON"):
        MapPack.open(pack_path)
    m2 = json.loads(json.dumps(m0))
    m2["complete"] = False
    (pack_path / fmt.MANIFEST_NAME).write_text(json.dumps(m2))
    with pytest.raises(PackIncompleteError, match="resume"):
        MapPack.open(pack_path)


def _with_block_hashes(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    """A real pack whose tile images record per-block hashes of 2 tiles each (thresholds lowered so that a
    small pack has several blocks)."""
    from mapbuild import pack_writer
    from runtime.pack import hashing

    monkeypatch.setattr(pack_writer, "BLOCK_HASH_BYTES", 1024)
    monkeypatch.setattr(hashing, "_BLOCK_BYTES", 2 * 32 * 32 * 3)
    tif = write_geotiff(tmp_path / "o.tif", crs="EPSG:32615", transform=(0.5, 0, 560000.0, 0, -0.5, 5190000.0),
                        width=200, height=200, fill=texture_fill(seed=2))
    return tiling.run(CONF, [tif], tmp_path / "blocks.fpack").path


def test_a_large_array_is_checked_block_by_block_as_it_is_read(monkeypatch: pytest.MonkeyPatch,
                                                               tmp_path: Path) -> None:
    import zarr

    path = _with_block_hashes(monkeypatch, tmp_path)
    entry = json.loads((path / fmt.MANIFEST_NAME).read_text())["arrays"][fmt.TILE_IMAGES]
    n = entry["shape"][0]
    assert entry["block_rows"] == 2 and len(entry["block_sha256"]) == (n + 1) // 2
    p = MapPack.open(path)
    p.tile_images([0])
    assert p._blocks_verified[fmt.TILE_IMAGES] == {0} and fmt.TILE_IMAGES not in p._verified
    # a changed tile in another block: the first block still reads, the changed one is refused
    arr = zarr.open_array(str(path / fmt.ARRAYS_NAME / fmt.TILE_IMAGES), mode="r+")
    arr[n - 1] = np.asarray(arr[n - 1]) ^ 1
    p = MapPack.open(path)
    assert p.tile_images([1]).shape[0] == 1
    with pytest.raises(PackIntegrityError, match=f"{fmt.TILE_IMAGES} rows"):
        p.tile_images([n - 1])
    with pytest.raises(PackIntegrityError, match="rows"):
        p.checked(fmt.TILE_IMAGES)[n - 1:]
    assert p.checked(fmt.TILE_IMAGES)[0].shape == tuple(entry["shape"][1:])
    with pytest.raises(PackIntegrityError):
        validate_pack(path)  # the whole-array hash still covers everything


def test_upgrade_adds_block_hashes_to_an_older_pack_without_changing_its_id(monkeypatch: pytest.MonkeyPatch,
                                                                         tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from mapbuild.cli import app

    path = _with_block_hashes(monkeypatch, tmp_path)
    assert CliRunner().invoke(app, ["upgrade", str(path)]).exit_code == 0  # the overview stage
    m = json.loads((path / fmt.MANIFEST_NAME).read_text())
    want = m["arrays"][fmt.TILE_IMAGES]["block_sha256"]
    for entry in m["arrays"].values():
        entry.pop("block_rows", None)
        entry.pop("block_sha256", None)
    (path / fmt.MANIFEST_NAME).write_text(json.dumps(m))
    old = MapPack.open(path)
    old.tile_images([0])
    assert fmt.TILE_IMAGES in old._verified  # no blocks: the whole array is checked first
    res = CliRunner().invoke(app, ["upgrade", str(path)])
    assert res.exit_code == 0, res.output
    assert "block hashes" in res.output and fmt.TILE_IMAGES in res.output
    m2 = json.loads((path / fmt.MANIFEST_NAME).read_text())
    assert m2["arrays"][fmt.TILE_IMAGES]["block_sha256"] == want and m2["pack_id"] == m["pack_id"]
    assert "already current" in CliRunner().invoke(app, ["upgrade", str(path)]).output
