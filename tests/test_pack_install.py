"""Getting packs onto the drone: ``mapbuild export`` -> ``foundloc pack install|list|remove`` and the pack
selection used by ``foundloc run --packs``. Damaged copies are refused and installed packs stay as they were."""

from __future__ import annotations

import errno
import io
import json
import tarfile
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mapbuild import tiling
from mapbuild.cli import app as mapbuild_app
from mapbuild.pack_writer import PackWriter
from mapbuild.testdata import texture_fill, write_geotiff
from runtime.cli import app as foundloc_app
from runtime.errors import ConfigError, PackIncompleteError
from runtime.geo import from_lonlat
from runtime.pack import MapPack, store
from runtime.pack import archive as arc
from runtime.pack.validate import validate_pack

runner = CliRunner()


def _build(tmp: Path, name: str, epsg: int, lon: float, lat: float, seed: int) -> Path:
    from pyproj import CRS

    x0, y0 = (float(v) for v in from_lonlat(CRS.from_epsg(epsg), lon, lat))
    tif = write_geotiff(
        tmp / f"{name}.tif",
        crs=f"EPSG:{epsg}",
        transform=(0.5, 0, x0, 0, -0.5, y0),
        width=160,
        height=160,
        fill=texture_fill(seed=seed),
    )
    conf = tiling.TileConf(stride_m=20.0, footprint_m=30.0, tile_px=32, thumb_px=8)
    path = tiling.run(conf, [tif], tmp / f"{name}.fpack").path
    with PackWriter.open(path) as w:
        n = w.n_tiles
        w.write_array("vpr/descriptors", np.arange(n * 8, dtype=np.float32).reshape(n, 8), per_tile=True)
        w.write_array("vpr/cache", np.zeros((n, 64), np.float32), per_tile=True, onboard=False)
        w.write_blob("vpr/index.bin", b"faiss-bytes" * 10)
        w.commit_stage(
            "describe", {"extractor": "dinov2_vits14"}, arrays=["vpr/descriptors", "vpr/cache"], blobs=["vpr/index.bin"]
        )
    return path


@pytest.fixture()
def pack(tmp_path: Path) -> Path:
    return _build(tmp_path, "site", 32633, 15.3, 45.2, seed=1)


def ok(result) -> str:
    assert result.exit_code == 0, result.output
    return result.stdout


def refused(result, *needles: str) -> str:
    assert result.exit_code == 2, result.output
    msg = result.stderr.strip()
    assert msg.startswith("error: ") and "\n" not in msg, msg
    for n in needles:
        assert n in msg, msg
    return msg


def export(pack: Path, out: Path, *extra: str) -> Path:
    ok(runner.invoke(mapbuild_app, ["export", str(pack), str(out), *extra]))
    return out


def install(src: Path, packs: Path):
    return runner.invoke(foundloc_app, ["pack", "install", str(src), "--dir", str(packs)])


def untouched(packs: Path, pack_id: str) -> None:
    p = validate_pack(packs / "site.fpack")
    assert p.pack_id == pack_id
    assert not [d for d in packs.iterdir() if d.name.startswith(".")]  # no temp or trash folders left


@pytest.mark.parametrize("suffix", [".tar", ".tar.zst"])
def test_export_install_list_remove_round_trip(pack: Path, tmp_path: Path, suffix: str) -> None:
    archive = export(pack, tmp_path / f"site{suffix}")
    digest = (tmp_path / f"site{suffix}.sha256").read_text().split()[0]
    import hashlib

    assert hashlib.sha256(archive.read_bytes()).hexdigest() == digest
    tar, _, raw = arc.open_archive_stream(archive)  # plain or zstd
    with raw, tar:  # manifest first, then the index: identity before unpacking
        names = [m.name for m in tar]
    assert names[0] == "site.fpack/manifest.json" and names[1] == "site.fpack/export.json"
    head = arc.peek_archive(archive)
    assert head.pack_id == MapPack.open(pack).pack_id and head.total_bytes > 0

    packs = tmp_path / "packs"
    out = ok(install(archive, packs))
    assert "installed site" in out
    installed = validate_pack(packs / "site.fpack")
    assert installed.pack_id == MapPack.open(pack).pack_id
    np.testing.assert_array_equal(installed.load("vpr/descriptors"), MapPack.open(pack).load("vpr/descriptors"))
    assert "already installed" in ok(install(archive, packs))
    listing = ok(runner.invoke(foundloc_app, ["pack", "list", "--dir", str(packs)]))
    assert installed.short_id in listing and "dinov2_vits14" in listing and "site" in listing
    rows = json.loads(ok(runner.invoke(foundloc_app, ["pack", "list", "--dir", str(packs), "--json"])))
    assert rows[0]["id"] == installed.pack_id and rows[0]["tiles"] == installed.n_tiles
    ok(runner.invoke(foundloc_app, ["pack", "remove", installed.pack_id[:6], "--dir", str(packs)]))
    assert not (packs / "site.fpack").exists()
    refused(runner.invoke(foundloc_app, ["pack", "remove", "site", "--dir", str(packs)]), "no installed pack")


def test_install_from_a_pack_folder(pack: Path, tmp_path: Path) -> None:
    packs = tmp_path / "packs"
    ok(install(pack, packs))
    assert validate_pack(packs / "site.fpack").pack_id == MapPack.open(pack).pack_id


def test_onboard_export_drops_full_images_and_caches(pack: Path, tmp_path: Path) -> None:
    r = runner.invoke(mapbuild_app, ["export", str(pack), str(tmp_path / "slim.tar.zst"), "--onboard"])
    out = ok(r)
    assert "dropped tiles/images, vpr/cache" in out and "saving" in out
    full = export(pack, tmp_path / "full.tar")
    slim = tmp_path / "slim.tar.zst"
    assert slim.stat().st_size < full.stat().st_size
    packs = tmp_path / "packs"
    ok(install(slim, packs))
    p = validate_pack(packs / "site.fpack")
    assert p.manifest["slimmed"]["from_pack_id"] == MapPack.open(pack).pack_id
    assert p.manifest["slimmed"]["saved_bytes"] > 0
    assert p.tile_thumb(0).shape == (8, 8, 3) and p.has_array("vpr/descriptors") and p.blob("vpr/index.bin")
    with pytest.raises(PackIncompleteError, match="onboard"):
        p.tile_image(0)
    assert not p.has_array("vpr/cache")
    ok(
        runner.invoke(
            mapbuild_app, ["export", str(pack), str(tmp_path / "k.tar"), "--onboard", "--keep", "tiles/images"]
        )
    )
    assert "tiles/images" in arc.peek_archive(tmp_path / "k.tar").manifest["arrays"]


@pytest.fixture()
def installed(pack: Path, tmp_path: Path) -> tuple[Path, Path, str]:
    """An archive and a packs dir where that pack is already installed (the one that must survive)."""
    archive = export(pack, tmp_path / "site.tar")
    packs = tmp_path / "packs"
    ok(install(archive, packs))
    return archive, packs, MapPack.open(pack).pack_id


def _rebuilt_pack(tmp: Path, seed: int) -> tuple[Path, Path]:
    """A different pack of the same name (an update), exported."""
    other = tmp / "other"
    other.mkdir()
    p = _build(other, "site", 32633, 15.3, 45.2, seed=seed)
    return p, export(p, other / "site.tar")


def test_truncated_archive_is_refused(installed, tmp_path: Path) -> None:
    _, packs, pid = installed
    _, update = _rebuilt_pack(tmp_path, seed=7)
    data = update.read_bytes()
    for frac in (0.5, 0.9):
        cut = tmp_path / f"cut{frac}.tar"
        cut.write_bytes(data[: int(len(data) * frac)])
        refused(install(cut, packs), str(cut), "cut off")
        untouched(packs, pid)
    head = tmp_path / "head.tar"
    head.write_bytes(data[:300])
    refused(install(head, packs), "head.tar")
    untouched(packs, pid)


def test_flipped_byte_is_refused_naming_the_file(installed, tmp_path: Path) -> None:
    _, packs, pid = installed
    _, update = _rebuilt_pack(tmp_path, seed=7)
    with tarfile.open(update) as tar:
        member = tar.getmember("site.fpack/tiles.duckdb")
    data = bytearray(update.read_bytes())
    data[member.offset_data + member.size // 2] ^= 0x01
    bad = tmp_path / "flipped.tar"
    bad.write_bytes(bytes(data))
    refused(install(bad, packs), "tiles.duckdb", "damaged")
    untouched(packs, pid)
    # the same flip with the (now stale) sidecar checksum next to it is refused too
    (tmp_path / "flipped.tar.sha256").write_text((update.parent / "site.tar.sha256").read_text())
    refused(install(bad, packs), "flipped.tar")
    untouched(packs, pid)


def _rewrite(src: Path, dst: Path, edit_manifest, fix_index: bool) -> Path:
    with tarfile.open(src) as tin, tarfile.open(dst, "w", format=tarfile.PAX_FORMAT) as tout:
        members = tin.getmembers()
        blobs = {m.name: tin.extractfile(m).read() for m in members if m.isfile()}
        man = json.loads(blobs["site.fpack/manifest.json"])
        edit_manifest(man)
        mb = json.dumps(man).encode()
        idx = json.loads(blobs["site.fpack/export.json"])
        if fix_index:
            import hashlib

            idx["manifest_sha256"] = hashlib.sha256(mb).hexdigest()
        blobs["site.fpack/manifest.json"], blobs["site.fpack/export.json"] = mb, json.dumps(idx).encode()
        for m in members:
            ti = tarfile.TarInfo(m.name)
            ti.size = len(blobs[m.name])
            tout.addfile(ti, io.BytesIO(blobs[m.name]))
    return dst


def test_wrong_manifest_is_refused(installed, tmp_path: Path) -> None:
    archive, packs, pid = installed

    def edit(m):
        m["n_tiles"] = 3

    refused(install(_rewrite(archive, tmp_path / "w1.tar", edit, fix_index=False), packs), "manifest.json")
    untouched(packs, pid)
    # consistent but lying index: caught by the full validation of the unpacked copy
    refused(install(_rewrite(archive, tmp_path / "w2.tar", edit, fix_index=True), packs), "3")
    untouched(packs, pid)

    def future(m):
        m["schema_version"] = "9.0.0"

    refused(install(_rewrite(archive, tmp_path / "w3.tar", future, fix_index=True), packs), "upgrade foundloc")
    untouched(packs, pid)


def test_full_disk_is_refused_before_and_during_unpacking(installed, tmp_path: Path, monkeypatch) -> None:
    _, packs, pid = installed
    _, update = _rebuilt_pack(tmp_path, seed=7)
    monkeypatch.setattr(arc, "free_bytes", lambda _p: 1000)
    refused(install(update, packs), "not enough free space")
    untouched(packs, pid)
    monkeypatch.undo()

    real_open = open
    count = {"n": 0}

    def failing_open(path, mode="r", *a, **k):
        if "w" in mode:
            count["n"] += 1
            if count["n"] > 3:
                raise OSError(errno.ENOSPC, "No space left on device")
        return real_open(path, mode, *a, **k)

    monkeypatch.setattr(arc, "open", failing_open, raising=False)
    refused(install(update, packs), "install failed", "not changed")
    untouched(packs, pid)
    monkeypatch.undo()
    out = ok(install(update, packs))  # with space back, the good update replaces the old pack
    assert "replacing " + pid[:12] in out


def test_candidate_packs_by_prior_or_all_when_kidnapped(tmp_path: Path) -> None:
    packs = tmp_path / "packs"
    a = _build(tmp_path, "alps", 32633, 15.3, 45.2, seed=1)
    b = _build(tmp_path, "bali", 32750, 117.2, -8.5, seed=2)
    for p in (a, b):
        ok(install(p, packs))
    pa = MapPack.open(packs / "alps.fpack")
    lon, lat = (float(v) for v in pa.to_lonlat(pa.tiles.easting[0], pa.tiles.northing[0]))
    assert [p.name for p in store.packs_covering(packs, lat, lon)] == ["alps"]
    assert [p.name for p in store.candidate_packs(packs, (lat, lon))] == ["alps"]
    # a prior off every map: all packs, nearest first
    assert [p.name for p in store.candidate_packs(packs, (-8.0, 116.0))] == ["bali", "alps"]
    assert {p.name for p in store.candidate_packs(packs, None)} == {"alps", "bali"}
    with pytest.raises(Exception, match="no map packs installed"):
        store.candidate_packs(tmp_path / "empty")
    assert store.packs_to_try(None, packs, (lat, lon)) == [packs / "alps.fpack"]
    assert store.packs_to_try(a, None) == [a]
    with pytest.raises(ConfigError, match="pack/packs"):
        store.packs_to_try(a, packs)
    with pytest.raises(ConfigError, match="pack: no map pack given"):
        store.packs_to_try(None, None)


def test_damaged_zstd_archive_is_refused(installed, pack: Path, tmp_path: Path) -> None:
    _, packs, pid = installed
    z = export(pack, tmp_path / "z.tar.zst")
    data = z.read_bytes()
    (tmp_path / "cut.tar.zst").write_bytes(data[: len(data) * 2 // 3])
    refused(install(tmp_path / "cut.tar.zst", packs), "cut.tar.zst")
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0x10
    (tmp_path / "flip.tar.zst").write_bytes(bytes(flipped))
    refused(install(tmp_path / "flip.tar.zst", packs), "flip.tar.zst")
    untouched(packs, pid)
