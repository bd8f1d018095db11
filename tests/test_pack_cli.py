"""``mapbuild tile|validate|inspect`` through Typer's CliRunner: bad input gets one clear line and leaves no
pack behind; builds are atomic, resumable and idempotent."""

from __future__ import annotations

import errno
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from mapbuild import tiling
from mapbuild.cli import app
from mapbuild.testdata import texture_fill, write_geotiff
from runtime.errors import PackIncompleteError
from runtime.pack import MapPack
from runtime.pack import format as fmt

runner = CliRunner()
FAST = ["--stride", "20", "--footprint", "30", "--tile-px", "32"]


@pytest.fixture()
def tif(tmp_path: Path) -> Path:
    """A 100 m x 80 m RGB GeoTIFF in UTM 33N: 4 x 5 grid cells, 12 of them fully inside, at FAST settings."""
    return write_geotiff(
        tmp_path / "ortho.tif",
        crs="EPSG:32633",
        transform=(0.5, 0, 500000.0, 0, -0.5, 5000000.0),
        width=200,
        height=160,
        fill=texture_fill(seed=1),
    )


def tile(*args: object):
    return runner.invoke(app, ["tile", *map(str, args)])


def assert_clean_error(result, *needles: str) -> str:
    assert result.exit_code == 2, result.output
    msg = result.stderr.strip()
    assert msg.count("\n") == 0 and msg.startswith("error: "), msg
    for n in needles:
        assert n in msg, msg
    assert "Traceback" not in result.output
    return msg


def no_pack_left(out: Path) -> None:
    assert not out.exists() or not (out / fmt.MANIFEST_NAME).exists()
    assert not fmt.partial_path(out).exists()


def test_tile_validate_inspect_round_trip(tif: Path, tmp_path: Path) -> None:
    out = tmp_path / "site.fpack"
    r = tile(tif, "--out", out, *FAST)
    assert r.exit_code == 0, r.output
    assert "12 tiles of 20 grid cells (8 skipped below --min-valid 0.8" in r.stdout
    r = runner.invoke(app, ["validate", str(out)])
    assert r.exit_code == 0 and "OK" in r.stdout, r.output
    png = tmp_path / "preview.png"
    r = runner.invoke(app, ["inspect", str(out), "--preview", str(png)])
    assert r.exit_code == 0, r.output
    assert "EPSG:32633" in r.stdout and "tiles     12" in r.stdout and "tiles/images" in r.stdout
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 200 and img.shape[1] > 200
    r = runner.invoke(app, ["inspect", str(out), "--json"])
    s = json.loads(r.stdout)
    assert s["n_tiles"] == 12 and s["map_area_km2"] == pytest.approx(0.008, rel=1e-6)
    assert s["grid"]["gsd_m"] == pytest.approx(30 / 32)


def test_rerun_skips_and_other_settings_need_overwrite(tif: Path, tmp_path: Path) -> None:
    out = tmp_path / "site.fpack"
    assert tile(tif, "--out", out, *FAST).exit_code == 0
    first = MapPack.open(out).pack_id
    r = tile(tif, "--out", out, *FAST)
    assert r.exit_code == 0 and "skipping" in r.stdout
    assert_clean_error(tile(tif, "--out", out, *FAST, "--min-valid", "0.9"), str(out), "--overwrite")
    r = tile(tif, "--out", out, *FAST, "--min-valid", "0.9", "--overwrite")
    assert r.exit_code == 0, r.output
    pack = MapPack.open(out)
    assert pack.pack_id != first and pack.stages["tile"]["min_valid"] == 0.9
    assert not list(tmp_path.glob(".site.fpack*"))  # no temporary siblings left


def test_interrupted_build_resumes_and_matches_a_fresh_build(tif: Path, tmp_path: Path, monkeypatch) -> None:
    # one thread: several read ahead, and what was read ahead of the interrupt is read again (not committed)
    conf = tiling.TileConf(stride_m=20, footprint_m=30, tile_px=32, thumb_px=8, batch_tiles=4, threads=1)
    out = tmp_path / "r.fpack"

    def interrupt(n_done: int) -> None:
        if n_done >= 4:
            raise KeyboardInterrupt

    reads: list[object] = []
    orig = tiling.MosaicReader.read
    monkeypatch.setattr(tiling.MosaicReader, "read", lambda self, *a: reads.append(a) or orig(self, *a))
    with pytest.raises(KeyboardInterrupt):
        tiling.run(conf, [tif], out, on_batch=interrupt)
    assert not out.exists()
    partial = fmt.partial_path(out)
    assert partial.is_dir()
    with pytest.raises(PackIncompleteError, match="not finished"):
        MapPack.open(partial)
    first = len(reads)
    res = tiling.run(conf, [tif], out)
    assert res.resumed and res.n_tiles == 12
    # preview + 20 grid cells were read exactly once over both runs: nothing committed was redone
    assert first + (len(reads) - first) == 1 + 20 and len(reads) - first < 20
    fresh = tiling.run(conf, [tif], tmp_path / "fresh.fpack")
    assert MapPack.open(out).pack_id == MapPack.open(fresh.path).pack_id


def test_a_build_interrupted_on_several_threads_resumes_to_the_same_pack(tif: Path, tmp_path: Path) -> None:
    conf = tiling.TileConf(stride_m=20, footprint_m=30, tile_px=32, thumb_px=8, batch_tiles=4, threads=3)
    out = tmp_path / "r.fpack"

    def interrupt(n_done: int) -> None:
        if n_done >= 4:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        tiling.run(conf, [tif], out, on_batch=interrupt)
    assert tiling.run(conf, [tif], out).resumed
    fresh = tiling.run(conf, [tif], tmp_path / "fresh.fpack")
    assert MapPack.open(out).pack_id == MapPack.open(fresh.path).pack_id


def test_disk_full_leaves_no_pack_and_rerun_completes(tif: Path, tmp_path: Path, monkeypatch) -> None:
    """The storage layer's writes start failing with ENOSPC part-way through the tile images."""
    import zarr.storage

    out = tmp_path / "full.fpack"
    calls = {"n": 0}
    orig = zarr.storage.LocalStore.set

    async def failing(self, key, value):
        if "tiles/images/c" in key:
            calls["n"] += 1
            if calls["n"] > 5:
                raise OSError(errno.ENOSPC, "No space left on device")
        return await orig(self, key, value)

    monkeypatch.setattr(zarr.storage.LocalStore, "set", failing)
    r = runner.invoke(app, ["tile", str(tif), "--out", str(out), *FAST])
    assert_clean_error(r, str(out), "no space left")
    assert not out.exists()
    monkeypatch.setattr(zarr.storage.LocalStore, "set", orig)
    r = tile(tif, "--out", out, *FAST)
    assert r.exit_code == 0 and "resuming" in r.stdout, r.output
    assert MapPack.open(out).n_tiles == 12
    assert runner.invoke(app, ["validate", str(out)]).exit_code == 0


def _tif_no_crs(path: Path) -> Path:
    import warnings

    import rasterio
    from rasterio.errors import NotGeoreferencedWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NotGeoreferencedWarning)
        with rasterio.open(path, "w", driver="GTiff", width=64, height=64, count=3, dtype="uint8") as ds:
            ds.write(np.zeros((3, 64, 64), np.uint8))
    return path


def _tif_rotated(path: Path) -> Path:
    return write_geotiff(
        path,
        crs="EPSG:32633",
        transform=(0.5, 0.1, 500000.0, 0.1, -0.5, 5000000.0),
        width=200,
        height=200,
        fill=texture_fill(),
    )


def test_bad_inputs_fail_with_one_line_and_leave_nothing(tif: Path, tmp_path: Path) -> None:
    out = tmp_path / "bad.fpack"
    text = tmp_path / "notes.tif"
    text.write_text("not an image")
    png = tmp_path / "photo.png"
    cv2.imwrite(str(png), np.zeros((64, 64, 3), np.uint8))
    small = write_geotiff(
        tmp_path / "small.tif",
        crs="EPSG:32633",
        transform=(0.5, 0, 500000.0, 0, -0.5, 5e6),
        width=40,
        height=40,
        fill=texture_fill(),
    )
    cases = [
        ([text], [], [str(text), "not a GeoTIFF"]),
        ([png], [], [str(png), "not a GeoTIFF"]),
        ([tmp_path / "missing.tif"], [], ["missing.tif", "no such file"]),
        ([_tif_no_crs(tmp_path / "nocrs.tif")], [], ["nocrs.tif", "no CRS"]),
        ([_tif_rotated(tmp_path / "rot.tif")], [], ["rot.tif", "rotated"]),
        ([small], [], ["small.tif", "smaller than one 60 m tile"]),
        ([tif], ["--stride", "0"], ["--stride"]),
        ([tif], ["--footprint", "-5"], ["--footprint"]),
        ([tif], ["--tile-px", "4"], ["--tile-px"]),
        ([tif], ["--tile-px", "100000"], ["--tile-px"]),
        ([tif], ["--min-valid", "1.5"], ["--min-valid"]),
    ]
    for srcs, opts, needles in cases:
        r = runner.invoke(app, ["tile", *map(str, srcs), "--out", str(out), *opts])
        assert_clean_error(r, *needles)
        no_pack_left(out)


def test_bad_outputs_fail_with_one_line(tif: Path, tmp_path: Path) -> None:
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    assert_clean_error(tile(tif, "--out", a_file / "p.fpack", *FAST), "not writable")
    assert_clean_error(tile(tif, "--out", tmp_path / "nosuffix", *FAST), "--out", ".fpack")
    not_pack = tmp_path / "docs.fpack"
    not_pack.mkdir()
    (not_pack / "thesis.txt").write_text("precious")
    for extra in ([], ["--overwrite"]):
        assert_clean_error(tile(tif, "--out", not_pack, *FAST, *extra), str(not_pack), "not a map pack")
    assert (not_pack / "thesis.txt").read_text() == "precious"
    plain = tmp_path / "plain.fpack"
    plain.write_text("x")
    assert_clean_error(tile(tif, "--out", plain, *FAST), "not a map pack")


def test_min_valid_that_no_tile_meets_is_refused(tmp_path: Path) -> None:
    def sparse(r0: int, c0: int, h: int, w: int) -> np.ndarray:
        rgb = texture_fill()(r0, c0, h, w)
        rows, cols = np.mgrid[r0 : r0 + h, c0 : c0 + w]
        a = np.where((rows // 20 + cols // 20) % 2 == 0, 255, 0)[None]
        return np.concatenate([rgb, a])

    t = write_geotiff(
        tmp_path / "sparse.tif",
        crs="EPSG:32633",
        transform=(0.5, 0, 500000.0, 0, -0.5, 5e6),
        width=200,
        height=200,
        count=4,
        alpha=True,
        fill=sparse,
    )
    out = tmp_path / "s.fpack"
    assert_clean_error(tile(t, "--out", out, *FAST), "--min-valid")
    no_pack_left(out)


def test_validate_names_the_first_problem(tif: Path, tmp_path: Path) -> None:
    out = tmp_path / "v.fpack"
    assert tile(tif, "--out", out, *FAST).exit_code == 0
    chunk = next(
        p
        for p in sorted((out / fmt.ARRAYS_NAME / "tiles" / "images").rglob("*"))
        if p.is_file() and p.name != "zarr.json"
    )
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    assert_clean_error(runner.invoke(app, ["validate", str(out)]), "tiles/images")
    assert_clean_error(runner.invoke(app, ["validate", str(tmp_path / "nope.fpack")]), "no such map pack")
