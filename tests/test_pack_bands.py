"""Which source bands the tiler takes as colour and which as validity: decided from the GeoTIFF's colour
interpretation and GDAL's mask flags, checked on the real 4-band NAIP file (band 4 near-infrared, not alpha)
and the real RGBA orthophotos (band 4 alpha), and on written files that differ only in those tags."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import rasterio
from rasterio.enums import ColorInterp
from typer.testing import CliRunner

from mapbuild import tiling
from mapbuild.cli import app
from runtime.pack import MapPack

runner = CliRunner()
NAIP_2020 = "naip_multitemporal/m_4709963_se_14_1_20200831.tif"
# NAIP at ten times the paper's scale keeps the test small: 600 m tiles of 5 m pixels.
NAIP_CONF = tiling.TileConf(stride_m=400.0, footprint_m=600.0, tile_px=60, thumb_px=16, min_valid=0.8)


@pytest.fixture(scope="module")
def naip(shared_data: Path) -> Path:
    return shared_data / NAIP_2020


def test_real_naip_is_rgb_plus_ignored_nir(naip: Path) -> None:
    info = tiling.inspect_source(naip)
    assert info.count == 4
    assert info.rgb == (1, 2, 3) and info.alpha is None
    assert info.mask is tiling.MaskSource.NODATA and info.nodata == 0.0
    assert info.ignored == (4,)


@pytest.mark.parametrize("name", ["pix4d_ortho/pix4d_alpha_nodata.tif", "brighton_beach/orthophoto_0.5m.tif"])
def test_real_rgba_orthophotos_keep_their_alpha(shared_data: Path, name: str) -> None:
    info = tiling.inspect_source(shared_data / name)
    assert info.rgb == (1, 2, 3) and info.alpha == 4
    assert info.mask is tiling.MaskSource.ALPHA and info.ignored == ()


def test_naip_tiles_are_bands_1_to_3_and_dark_nir_stays_valid(naip: Path, tmp_path: Path) -> None:
    """A third of this scene has NIR below half scale (water, bare soil): read as alpha it would drop those
    pixels. Every tile must be fully valid, and a tile must be the source's bands 1-3 resampled."""
    with rasterio.open(naip) as ds:
        nir = ds.read(4)
        src = np.moveaxis(ds.read([1, 2, 3]), 0, -1).astype(float)
        t = ds.transform
    assert (nir < 128).mean() > 0.2  # the premise: alpha-by-band-4 would have hidden much of the map
    res = tiling.run(NAIP_CONF, [naip], tmp_path / "naip.fpack")
    pack = MapPack.open(res.path)
    assert pack.n_tiles >= 60
    interior = pack.tiles.valid_fraction[pack.tiles.bounds[:, 2] <= t.c + t.a * src.shape[1] - 1]
    assert (interior == 1.0).all()
    # tile 0 spans a whole number of 10 m output pixels = 2 x 2 source pixels: compare against block means
    minx, _, _, maxy = pack.tiles.bounds[0]
    c0, r0 = int(round((minx - t.c) / t.a)), int(round((t.f - maxy) / -t.e))
    block = src[r0 : r0 + 120, c0 : c0 + 120].reshape(60, 2, 60, 2, 3).mean(axis=(1, 3))
    got = pack.tile_image(0).astype(float)
    assert np.corrcoef(block.ravel(), got.ravel())[0, 1] > 0.97
    used = pack.manifest["sources"][0]["bands_used"]
    assert used == {"rgb": [1, 2, 3], "alpha": None, "mask": "nodata", "nodata": 0.0, "ignored": [4]}


def test_inspect_names_the_bands_used(naip: Path, pix4d_ortho: Path, tmp_path: Path) -> None:
    a = tiling.run(NAIP_CONF, [naip], tmp_path / "n.fpack").path
    conf = tiling.TileConf(tile_px=32, thumb_px=8)
    b = tiling.run(conf, [pix4d_ortho], tmp_path / "p.fpack").path
    out_a = runner.invoke(app, ["inspect", str(a)])
    out_b = runner.invoke(app, ["inspect", str(b)])
    assert out_a.exit_code == 0 and out_b.exit_code == 0, out_a.output + out_b.output
    assert "RGB from bands 1,2,3 of 4; validity from no-data value 0; band 4 ignored" in out_a.output
    assert "RGB from bands 1,2,3 of 4; validity from alpha band 4" in out_b.output


def _retag(src: Path, dst: Path, interps: list[ColorInterp], *, photometric: str | None, extra_alpha: bool) -> Path:
    """``src``'s 4 bands rewritten with other colour tags; ``extra_alpha`` writes the TIFF alpha flag."""
    with rasterio.open(src) as ds:
        data = ds.read()
        profile = ds.profile.copy()
    profile.update(driver="GTiff", nodata=None, tiled=False, compress="deflate")
    profile.pop("blockxsize", None)
    profile.pop("blockysize", None)
    if photometric:
        profile["photometric"] = photometric
    if extra_alpha:
        profile["alpha"] = "YES"
    with rasterio.open(dst, "w", **profile) as out:
        out.write(data)
        out.colorinterp = interps
    return dst


def test_rgb_with_undefined_fourth_band_is_not_alpha_but_tagged_alpha_is(naip: Path, tmp_path: Path) -> None:
    """The same pixels written twice: red/green/blue/undefined (an extra sample, e.g. NIR) and red/green/
    blue/alpha. Only the second has an alpha band; the first is cut fully valid although band 4 is dark."""
    U, R, G, B, A = ColorInterp.undefined, ColorInterp.red, ColorInterp.green, ColorInterp.blue, ColorInterp.alpha
    plain = _retag(naip, tmp_path / "rgbn.tif", [R, G, B, U], photometric="RGB", extra_alpha=False)
    alpha = _retag(naip, tmp_path / "rgba.tif", [R, G, B, A], photometric="RGB", extra_alpha=True)
    ip, ia = tiling.inspect_source(plain), tiling.inspect_source(alpha)
    assert (ip.rgb, ip.alpha, ip.mask, ip.ignored) == ((1, 2, 3), None, tiling.MaskSource.NONE, (4,))
    assert (ia.rgb, ia.alpha, ia.mask, ia.ignored) == ((1, 2, 3), 4, tiling.MaskSource.ALPHA, ())
    conf = tiling.TileConf(stride_m=400.0, footprint_m=600.0, tile_px=60, thumb_px=16, min_valid=0.0)
    vp = MapPack.open(tiling.run(conf, [plain], tmp_path / "p.fpack").path).tiles.valid_fraction
    va = MapPack.open(tiling.run(conf, [alpha], tmp_path / "a.fpack").path).tiles.valid_fraction
    assert vp.mean() > 0.9  # only the map's edges are partial
    assert va.mean() < vp.mean() - 0.1  # the dark near-infrared, read as alpha, hides much of the map


def test_band_roles_follow_the_tags_not_the_band_count() -> None:
    from rasterio.enums import MaskFlags

    U, Gy, A = ColorInterp.undefined, ColorInterp.gray, ColorInterp.alpha
    nd = [[MaskFlags.nodata]] * 4
    r = tiling.band_roles([Gy, U, U, U], nd, 0.0)
    assert r is not None and (r.rgb, r.alpha, r.mask, r.ignored) == ((1, 2, 3), None, tiling.MaskSource.NODATA, (4,))
    # GDAL's mask flags name an alpha band the interpretation does not
    dataset_alpha = [[MaskFlags.per_dataset, MaskFlags.alpha]] * 3 + [[MaskFlags.all_valid]]
    r = tiling.band_roles([U, U, U, U], dataset_alpha, None)
    assert r is not None and (r.rgb, r.alpha, r.mask) == ((1, 2, 3), 4, tiling.MaskSource.ALPHA)
    r = tiling.band_roles([Gy, A], [[MaskFlags.per_dataset, MaskFlags.alpha], [MaskFlags.all_valid]], None)
    assert r is not None and (r.rgb, r.alpha) == ((1, 1, 1), 2)
    r = tiling.band_roles([U, U, U, U, U], [[MaskFlags.per_dataset]] * 5, None)
    assert r is not None and r.mask is tiling.MaskSource.INTERNAL and r.ignored == (4, 5)
    assert tiling.band_roles([A], [[MaskFlags.all_valid]], None) is None
