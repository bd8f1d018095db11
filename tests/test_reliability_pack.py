"""Pack integrity and trust, driven through ``foundloc run`` / ``foundloc query`` on a real small pack:
tampered, truncated or swapped parts are refused with one line naming the part; manifest paths cannot
leave the pack; a faiss index is deserialized only after its hash checks out; nothing is unpickled."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import duckdb
import numpy as np
import pytest
from reliability_helpers import WORLD_CACHE, assert_clean_error, build_world, copy
from typer.testing import CliRunner

from runtime.cli import app
from runtime.errors import PackIntegrityError, PackVersionError
from runtime.pack import MapPack, hashing
from runtime.pack import format as fmt

runner = CliRunner()
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    if "w" not in WORLD_CACHE:
        WORLD_CACHE["w"] = build_world(tmp_path_factory.mktemp("relworld"))
    return WORLD_CACHE["w"]


def run(pack: Path, flight: Path, out: Path, *extra: str):
    return runner.invoke(app, ["run", "--pack", str(pack), "--flight", str(flight), "--out", str(out),
                               "--max-frames", "3", "--sync-vpr", "--quiet", *extra])


def chunk_files(pack: Path, array: str) -> list[Path]:
    return sorted(f for f in (pack / fmt.ARRAYS_NAME / array).rglob("*") if f.is_file() and f.name != "zarr.json")


def edit_manifest(pack: Path, fn, *, rehash: bool = False) -> None:
    m = json.loads((pack / fmt.MANIFEST_NAME).read_text())
    fn(m)
    if rehash:  # a careful forger recomputes the pack id: the content hashes must still catch it
        m["pack_id"] = hashing.pack_id(m)
    (pack / fmt.MANIFEST_NAME).write_text(json.dumps(m))


def test_untouched_pack_runs(world: dict[str, Path], tmp_path: Path) -> None:
    r = run(world["pack"], world["flight"], tmp_path / "out")
    assert r.exit_code == 0, r.output


@pytest.mark.parametrize("damage", ["flip", "truncate", "empty"])
def test_damaged_descriptor_chunk_is_refused(world: dict[str, Path], tmp_path: Path, damage: str) -> None:
    pack = copy(world["pack"], tmp_path / "p.fpack")
    f = chunk_files(pack, "vpr/descriptors")[0]
    data = bytearray(f.read_bytes())
    if damage == "flip":
        data[len(data) // 2] ^= 0x5A
    elif damage == "truncate":
        data = data[: len(data) // 2]
    else:
        data = bytearray()
    f.write_bytes(bytes(data))
    assert_clean_error(run(pack, world["flight"], tmp_path / "out"), str(pack), "vpr/descriptors")


def test_tampered_tile_image_is_refused_before_use(world: dict[str, Path], tmp_path: Path) -> None:
    """Tile images are read lazily (registration): the first read hashes the whole array once."""
    pack = copy(world["pack"], tmp_path / "p.fpack")
    # Re-encode one tile's chunk with different pixels but a valid codec stream: only the hash can tell.
    import zarr

    z = zarr.open_array(str(pack / fmt.ARRAYS_NAME / fmt.TILE_IMAGES), mode="r+")
    tile = np.asarray(z[5])
    z[5] = 255 - tile
    p = MapPack.open(pack)  # shapes are fine: the cheap open passes
    with pytest.raises(PackIntegrityError, match="tiles/images does not match its content hash"):
        p.tile_image(0)
    with pytest.raises(PackIntegrityError, match="tiles/images"):
        p.tile_images([1, 2])
    # foundloc run (full, with registration) refuses it before the flight starts
    assert_clean_error(run(pack, world["flight"], tmp_path / "out"), "tiles/images does not match its content hash")


def test_modified_manifest_is_refused(world: dict[str, Path], tmp_path: Path) -> None:
    cases = [
        ("stride", lambda m: m["grid"].__setitem__("stride_m", 41.0), False, "pack_id does not match"),
        ("hash", lambda m: m["arrays"]["vpr/descriptors"].__setitem__("sha256", "0" * 64), True,
         "vpr/descriptors does not match its content hash"),
        ("epsg", lambda m: m["crs"].__setitem__("epsg", 32634), False, "crs.epsg 32634 does not match"),
        ("bounds", lambda m: m["bounds"].__setitem__("pack_crs", [0.0, 0.0, 10.0, 10.0]), False,
         "do not contain the tile table"),
        ("shape", lambda m: m["arrays"]["vpr/descriptors"].__setitem__("shape", [3, 3]), True, "manifest says"),
        ("rows", lambda m: m.__setitem__("n_tiles", 7), True, "tile table has"),
    ]
    for name, fn, rehash, needle in cases:
        pack = copy(world["pack"], tmp_path / f"{name}.fpack")
        edit_manifest(pack, fn, rehash=rehash)
        assert_clean_error(run(pack, world["flight"], tmp_path / f"out-{name}"), needle)


def test_damaged_manifest_text_is_refused(world: dict[str, Path], tmp_path: Path) -> None:
    pack = copy(world["pack"], tmp_path / "p.fpack")
    mf = pack / fmt.MANIFEST_NAME
    text = mf.read_bytes()
    for data, needle in [(text[: len(text) // 2], "not valid JSON"), (b"\xff\xfe" + text, "not UTF-8"),
                         (b"[" * 100000, "manifest"), (b"[1, 2]", "not a JSON object")]:
        mf.write_bytes(data)
        assert_clean_error(run(pack, world["flight"], tmp_path / "out"), str(mf.parent), needle)


@pytest.mark.parametrize("version,word", [("2.0.0", "newer"), ("1.9.0", "does not know"), ("0.9.0", "older"),
                                          ("banana", "not semver")])
def test_pack_from_another_schema_version(world: dict[str, Path], tmp_path: Path, version: str, word: str) -> None:
    pack = copy(world["pack"], tmp_path / "p.fpack")
    edit_manifest(pack, lambda m: m.__setitem__("schema_version", version))
    msg = assert_clean_error(run(pack, world["flight"], tmp_path / "out"), word)
    assert "upgrade" in msg or "rebuild" in msg or "semver" in msg
    with pytest.raises(PackVersionError):
        MapPack.open(pack)


def test_swapped_or_edited_duckdb_is_refused(world: dict[str, Path], tmp_path: Path) -> None:
    # another pack's (valid) table, from a tiling of the same map at another stride
    other = tmp_path / "other.fpack"
    from mapbuild.cli import app as mapbuild_app

    r = runner.invoke(mapbuild_app, ["tile", str(world["ortho"]), "--out", str(other), "--stride", "50",
                                     "--footprint", "60", "--tile-px", "32"])
    assert r.exit_code == 0, r.output
    pack = copy(world["pack"], tmp_path / "swap.fpack")
    shutil.copy(other / fmt.TABLE_NAME, pack / fmt.TABLE_NAME)
    assert_clean_error(run(pack, world["flight"], tmp_path / "o1"), "tile table")
    # the same table with one tile moved by 1 m
    pack = copy(world["pack"], tmp_path / "edit.fpack")
    con = duckdb.connect(str(pack / fmt.TABLE_NAME))
    con.execute("UPDATE tiles SET easting = easting + 1 WHERE id = 3")
    con.close()
    assert_clean_error(run(pack, world["flight"], tmp_path / "o2"), "tile table content does not match its hash")
    # not a DuckDB file at all
    (pack / fmt.TABLE_NAME).write_bytes(b"SQLite format 3\x00" + bytes(4096))
    assert_clean_error(run(pack, world["flight"], tmp_path / "o3"), "tile table")


@pytest.fixture(scope="module")
def indexed_pack(world: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The world's pack with an approximate (HNSW) faiss index blob, built by mapbuild's own index stage."""
    from dataclasses import replace

    from mapbuild.description import build_index
    from runtime.vpr.conf import VprConf, conf_from_dict
    from runtime.vpr.index import IndexConf, IndexKind

    pack = copy(world["pack"], tmp_path_factory.mktemp("idx") / "idx.fpack")
    p = MapPack.open(pack)
    conf = conf_from_dict(VprConf, p.stages["describe"]["vpr"])
    build_index(replace(conf, index=IndexConf(kind=IndexKind.HNSW)), pack, p.load("vpr/descriptors"), overwrite=True)
    assert MapPack.open(pack).has_blob("vpr/index.faiss")
    return pack


def _query(pack: Path, world: dict[str, Path]):
    img = sorted((world["flight"] / "mav0" / "cam0" / "data").iterdir())[0]
    return runner.invoke(app, ["query", "--pack", str(pack), str(img), "-k", "3"])


def test_faiss_index_is_deserialized_only_after_its_hash(world: dict[str, Path], indexed_pack: Path,
                                                          tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import runtime.vpr.index as vindex

    calls: list[int] = []
    real = vindex.faiss.deserialize_index
    monkeypatch.setattr(vindex.faiss, "deserialize_index", lambda b: calls.append(len(b)) or real(b))
    r = _query(indexed_pack, world)
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)
    assert calls, "the good index was not used"
    calls.clear()
    pack = copy(indexed_pack, tmp_path / "bad.fpack")
    info = MapPack.open(pack).manifest["blobs"]["vpr/index.faiss"]
    f = pack / info["file"]
    data = bytearray(f.read_bytes())
    data[100] ^= 0xFF  # same size: only the hash can tell
    f.write_bytes(bytes(data))
    assert_clean_error(_query(pack, world), "vpr/index.faiss", "does not match its hash")
    assert_clean_error(run(pack, world["flight"], tmp_path / "out"), "vpr/index.faiss")
    assert calls == [], "faiss parsed bytes that failed their hash check"


def test_manifest_paths_cannot_leave_the_pack(world: dict[str, Path], indexed_pack: Path, tmp_path: Path) -> None:
    outside = tmp_path / "outside.bin"
    src = MapPack.open(indexed_pack)
    info = src.manifest["blobs"]["vpr/index.faiss"]
    outside.write_bytes((indexed_pack / info["file"]).read_bytes())  # identical bytes: the hash alone passes
    depth = len(Path(info["file"]).parts)
    for bad in [str(outside), "../" * (depth + 3) + str(outside).lstrip("/"), "blobs/../../outside.bin"]:
        pack = copy(indexed_pack, tmp_path / "p.fpack")
        edit_manifest(pack, lambda m, b=bad: m["blobs"]["vpr/index.faiss"].__setitem__("file", b))
        assert_clean_error(run(pack, world["flight"], tmp_path / "out"), "leaves the pack directory")
    # a blob replaced by a symlink to a file outside (same content) is refused too
    pack = copy(indexed_pack, tmp_path / "link.fpack")
    (pack / info["file"]).unlink()
    (pack / info["file"]).symlink_to(outside)
    assert_clean_error(run(pack, world["flight"], tmp_path / "out"), "outside the pack")
    # ... and so is a zarr chunk, or the tile table, linked outside
    pack = copy(world["pack"], tmp_path / "chunk.fpack")
    f = chunk_files(pack, "vpr/descriptors")[0]
    ext = tmp_path / "chunk.bin"
    ext.write_bytes(f.read_bytes())
    f.unlink()
    f.symlink_to(ext)
    assert_clean_error(run(pack, world["flight"], tmp_path / "out"), "outside the pack")
    pack = copy(world["pack"], tmp_path / "table.fpack")
    ext = tmp_path / "tiles.duckdb"
    shutil.move(pack / fmt.TABLE_NAME, ext)
    (pack / fmt.TABLE_NAME).symlink_to(ext)
    assert_clean_error(run(pack, world["flight"], tmp_path / "out"), "outside the pack")
    # array names in the manifest are plain relative names
    pack = copy(world["pack"], tmp_path / "name.fpack")
    edit_manifest(pack, lambda m: m["arrays"].__setitem__("../../evil", m["arrays"]["vpr/vocab"]), rehash=True)
    assert_clean_error(run(pack, world["flight"], tmp_path / "out"), "not a plain relative path")


def test_nothing_is_unpickled() -> None:
    """No pickle anywhere in the shipped code; torch checkpoints only with weights_only=True."""
    bad = []
    for f in sorted((REPO / "runtime").rglob("*.py")) + sorted((REPO / "mapbuild").rglob("*.py")):
        text = f.read_text(encoding="utf-8")
        for m in re.finditer(r"^(?!\s*#).*$", text, flags=re.M):
            line = m.group(0)
            if re.search(r"\bimport pickle\b|\bpickle\.loads?\(|allow_pickle\s*=\s*True|joblib\.load|"
                         r"cloudpickle|dill\.load|faiss\.read_index\(", line):
                bad.append(f"{f.relative_to(REPO)}: {line.strip()}")
            if "torch.load(" in line and "weights_only=True" not in line:
                bad.append(f"{f.relative_to(REPO)}: {line.strip()}")
    assert bad == []


def test_checkpoint_with_code_is_refused(tmp_path: Path) -> None:
    """A pickled checkpoint that would run code on load is refused without running it."""
    import pickle

    import torch

    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):  # runs at unpickling time in an unsafe loader
            return (marker.write_text, ("x",))

    ckpt = tmp_path / "model.pth"
    with open(ckpt, "wb") as fh:
        pickle.dump({"state_dict": Evil()}, fh)
    from mapbuild.cli import app as mapbuild_app

    r = runner.invoke(mapbuild_app, ["weights", "add", "evil", str(ckpt), "--dir", str(tmp_path / "w")])
    assert_clean_error(r, "model.pth")
    assert not marker.exists()
    del torch
