"""The tile stage on generated GeoTIFFs (coordinates, scale, anti-aliasing, radiometry, mosaics) and on the
real shared orthophotos."""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import numpy as np
import pytest
from pyproj import CRS, Geod

from mapbuild import tiling
from mapbuild.testdata import coordinate_fill, texture_fill, write_geotiff
from runtime.errors import ConfigError
from runtime.geo import from_lonlat, transformer
from runtime.pack import MapPack

SMALL = tiling.TileConf(stride_m=15.0, footprint_m=30.0, tile_px=64, thumb_px=16, min_valid=1.0)

# (EPSG, lon, lat, source pixel size in CRS units)
CASES = {
    "utm_north": (32633, 15.3, 45.2, 0.5),
    "utm_south": (32750, 117.2, -8.5, 0.5),
    "wgs84": (4326, 10.0, 50.0, 5e-6),
    "web_mercator": (3857, -70.0, 40.0, 0.6),
}


def _coordinate_tif(
    tmp: Path, epsg: int, lon: float, lat: float, res: float, size: int = 240
) -> tuple[Path, float, float]:
    crs = CRS.from_epsg(epsg)
    x0, y0 = (float(v) for v in from_lonlat(crs, lon, lat))
    path = write_geotiff(
        tmp / f"coords_{epsg}.tif",
        crs=f"EPSG:{epsg}",
        transform=(res, 0, x0, 0, -res, y0),
        width=size,
        height=size,
        fill=coordinate_fill(),
    )
    return path, x0, y0


def _fit_plane(band: np.ndarray, margin: int) -> np.ndarray:
    """Least-squares value = c0 + c1*u + c2*v over the tile interior (u, v: pixel-centre coordinates)."""
    px = band.shape[0]
    v, u = np.mgrid[margin : px - margin, margin : px - margin] + 0.5
    A = np.stack([np.ones(u.size), u.ravel(), v.ravel()], axis=1)
    coef, *_ = np.linalg.lstsq(A, band[margin : px - margin, margin : px - margin].astype(float).ravel(), rcond=None)
    return coef


@pytest.mark.parametrize("case", list(CASES))
def test_tile_centre_pixel_encodes_stated_coordinates(tmp_path: Path, case: str) -> None:
    """Each source pixel stores its own column/row; the value at every tile's centre, mapped back through
    the source geotransform, must land on the tile's stated easting/northing within half a source pixel,
    and the tile must span true footprint metres on the ground."""
    epsg, lon, lat, res = CASES[case]
    tif, x0, y0 = _coordinate_tif(tmp_path, epsg, lon, lat, res)
    pack = MapPack.open(tiling.run(SMALL, [tif], tmp_path / "c.fpack").path)
    src_crs = CRS.from_epsg(epsg)
    assert pack.crs.is_projected and pack.crs.to_epsg() in (32633, 32750, 32632, 32619)
    if case.startswith("utm"):
        assert pack.crs.to_epsg() == epsg  # a metric projected source keeps its CRS
    tr = transformer(src_crs, pack.crs)
    px, centre = pack.tile_px, pack.tile_px / 2
    assert pack.n_tiles >= 4
    errors, spans = [], []
    for i in range(pack.n_tiles):
        img = pack.tile_image(i)
        cR, cG = _fit_plane(img[..., 0], 8), _fit_plane(img[..., 1], 8)

        def to_pack(u: float, v: float, cR: np.ndarray = cR, cG: np.ndarray = cG) -> np.ndarray:
            col = cR @ [1, u, v] + 0.5  # value k is pixel k, whose centre is at continuous column k + 0.5
            row = cG @ [1, u, v] + 0.5
            return np.array(tr.transform(x0 + res * col, y0 - res * row))

        e, n = to_pack(centre, centre)
        e1, n1 = tr.transform(*np.array(transformer(pack.crs, src_crs).transform(e, n)) + [res, 0])
        src_px_m = float(np.hypot(e1 - e, n1 - n))
        errors.append(np.hypot(e - pack.tiles.easting[i], n - pack.tiles.northing[i]) / src_px_m)
        spans.append(np.linalg.norm(to_pack(px, centre) - to_pack(0, centre)))
        spans.append(np.linalg.norm(to_pack(centre, px) - to_pack(centre, 0)))
    assert max(errors) < 0.5
    assert max(errors) < 0.1  # the fit is exact up to quantisation: a half-tile-pixel slip would show here
    np.testing.assert_allclose(spans, SMALL.footprint_m, rtol=0.01)


@pytest.mark.parametrize("case", ["wgs84", "web_mercator"])
def test_geographic_and_mercator_inputs_give_true_ground_stride(tmp_path: Path, case: str) -> None:
    epsg, lon, lat, res = CASES[case]
    tif, _, _ = _coordinate_tif(tmp_path, epsg, lon, lat, res)
    pack = MapPack.open(tiling.run(SMALL, [tif], tmp_path / "g.fpack").path)
    t = pack.tiles
    geod = Geod(ellps="WGS84")
    d = []
    for i in range(len(t)):
        right = np.flatnonzero((t.row == t.row[i]) & (t.col == t.col[i] + 1))
        below = np.flatnonzero((t.row == t.row[i] + 1) & (t.col == t.col[i]))
        for j in (*right, *below):
            d.append(geod.inv(t.lon[i], t.lat[i], t.lon[j], t.lat[j])[2])
    assert len(d) >= 4
    np.testing.assert_allclose(d, SMALL.stride_m, rtol=0.002)  # UTM scale error near the centre < 0.1 %


def test_grid_origin_is_round_metres_and_covers_the_map(tmp_path: Path) -> None:
    tif, x0, y0 = _coordinate_tif(tmp_path, 32633, 15.3, 45.2, 0.5, size=200)
    conf = tiling.TileConf(stride_m=20.0, footprint_m=30.0, tile_px=32, thumb_px=8, min_valid=0.0)
    pack = MapPack.open(tiling.run(conf, [tif], tmp_path / "o.fpack").path)
    g = pack.grid
    assert g.origin_e == np.floor(x0) and g.origin_n == np.ceil(y0)
    b = pack.tiles.bounds
    minx, miny, maxx, maxy = pack.bounds
    assert b[:, 0].min() <= minx and b[:, 2].max() >= maxx and b[:, 1].min() <= miny and b[:, 3].max() >= maxy
    # 100 m map, 30 m tiles every 20 m -> ceil((100.x - 30) / 20) + 1 = 5 cells per axis
    assert (g.n_rows, g.n_cols) == (5, 5)


def _checker(r0: int, c0: int, h: int, w: int) -> np.ndarray:
    rows, cols = np.mgrid[r0 : r0 + h, c0 : c0 + w]
    v = ((rows + cols) % 2 * 255).astype(np.uint8)
    return np.stack([v, v, v])


@pytest.mark.parametrize("overviews", [(), (2, 4, 8)])
def test_downsampling_is_antialiased_and_uses_overviews(tmp_path: Path, overviews: tuple[int, ...]) -> None:
    """A one-pixel checkerboard reduced 12x must come out mid-grey (nearest-neighbour would alias to 0/255)."""
    tif = write_geotiff(
        tmp_path / "checker.tif",
        crs="EPSG:32633",
        transform=(0.25, 0, 500000.0, 0, -0.25, 5000000.0),
        width=480,
        height=480,
        fill=_checker,
        overviews=overviews,
    )
    conf = tiling.TileConf(stride_m=40.0, footprint_m=48.0, tile_px=16, thumb_px=8, min_valid=1.0)
    reader = tiling.MosaicReader([tiling.inspect_source(tif)], CRS.from_epsg(32633), conf.resampling)
    try:
        rgb, valid, _ = reader.read((500010.0, 4999910.0, 500058.0, 4999958.0), 16, 16)
        levels = list(reader.sources[0].datasets)
    finally:
        reader.close()
    assert valid.all()
    assert abs(float(rgb.mean()) - 127.5) < 8 and float(rgb.std()) < 12
    assert levels == ([2] if overviews else [-1])  # 3 m tile pixels: the 8x (2 m) overview is the coarsest fine enough


def test_16bit_rgba_source_is_stretched_to_8bit(tmp_path: Path) -> None:
    fill16 = texture_fill(seed=3, bands=3, dtype="uint16")

    def fill(r0: int, c0: int, h: int, w: int) -> np.ndarray:
        rgb = fill16(r0, c0, h, w) // 4 + 1000  # a typical narrow 16-bit range
        a = np.full((1, h, w), 65535, np.uint16)
        a[:, : max(0, 60 - r0), :] = 0  # top 60 rows transparent
        return np.concatenate([rgb, a])

    tif = write_geotiff(
        tmp_path / "rgba16.tif",
        crs="EPSG:32615",
        transform=(0.5, 0, 560000.0, 0, -0.5, 5190000.0),
        width=200,
        height=200,
        count=4,
        dtype="uint16",
        alpha=True,
        fill=fill,
    )
    conf = tiling.TileConf(stride_m=20.0, footprint_m=30.0, tile_px=64, thumb_px=16, min_valid=0.8)
    res = tiling.run(conf, [tif], tmp_path / "s.fpack")
    pack = MapPack.open(res.path)
    imgs = pack.tile_images(range(pack.n_tiles))
    assert imgs.dtype == np.uint8 and int(imgs.max()) - int(imgs.min()) > 200  # stretched, not /257
    assert res.skipped_invalid >= 1  # the transparent band of rows
    assert (pack.tiles.valid_fraction >= 0.8).all()
    assert pack.manifest["stages"]["tile"]["summary"]["scaling"][0]["identity"] is False


def test_mosaic_first_source_wins_and_tiles_name_their_source(tmp_path: Path) -> None:
    def solid(value: int):
        return lambda r0, c0, h, w: np.full((3, h, w), value, np.uint8)

    a = write_geotiff(
        tmp_path / "west.tif",
        crs="EPSG:32633",
        transform=(0.5, 0, 500000.0, 0, -0.5, 5000000.0),
        width=200,
        height=160,
        fill=solid(50),
    )
    b = write_geotiff(
        tmp_path / "east.tif",
        crs="EPSG:32633",
        transform=(0.5, 0, 500080.0, 0, -0.5, 5000000.0),
        width=200,
        height=160,
        fill=solid(200),
    )
    conf = tiling.TileConf(stride_m=20.0, footprint_m=30.0, tile_px=32, thumb_px=8, min_valid=1.0)
    pack = MapPack.open(tiling.run(conf, [a, b], tmp_path / "m.fpack").path)
    t = pack.tiles
    assert set(t.source) == {"west.tif", "east.tif"}
    assert pack.bounds[2] - pack.bounds[0] == pytest.approx(180.0)
    for i in range(len(t)):
        img = pack.tile_image(i)
        if t.bounds[i, 2] <= 500100.0:  # entirely inside west.tif, which wins where both exist (80..100 m)
            assert (img == 50).all()
            assert t.source[i] == "west.tif"
        if t.bounds[i, 0] >= 500100.0:
            assert (img == 200).all()


def test_real_pix4d_utm_south_with_alpha(pix4d_ortho: Path, tmp_path: Path) -> None:
    """Real orthomosaic (EPSG:32750, alpha). Tile content is checked against an independent resampling of
    the source (OpenCV, exact affine from tile pixels to source pixels; same CRS, so no reprojection)."""
    import cv2
    import rasterio

    px = 250
    conf = tiling.TileConf(tile_px=px, thumb_px=32)
    res = tiling.run(conf, [pix4d_ortho], tmp_path / "pix4d.fpack")
    pack = MapPack.open(res.path)
    assert pack.crs.to_epsg() == 32750
    assert res.skipped_invalid > 0 and res.n_tiles == pack.n_tiles >= 15
    assert (pack.tiles.valid_fraction >= 0.8).all()
    assert (pack.tiles.lat < 0).all() and (np.abs(pack.tiles.lon - 115.16) < 0.01).all()
    with rasterio.open(pix4d_ortho) as ds:
        src = np.ascontiguousarray(np.moveaxis(ds.read([1, 2, 3]), 0, -1))
        a, _, c, _, e, f = tuple(ds.transform)[:6]
    gsd = pack.grid.gsd_m
    for i in np.flatnonzero(pack.tiles.valid_fraction == 1.0)[:3]:
        minx, _, _, maxy = pack.tiles.bounds[i]
        # tile pixel centre j+0.5 -> easting -> continuous source column; OpenCV indexes pixel centres
        M = np.array([[gsd / a, 0, (minx + 0.5 * gsd - c) / a - 0.5], [0, -gsd / e, (maxy - 0.5 * gsd - f) / e - 0.5]])
        ref = cv2.warpAffine(src, M, (px, px), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP).astype(float)
        got = pack.tile_image(int(i)).astype(float)
        assert np.corrcoef(ref.ravel(), got.ravel())[0, 1] > 0.95
        assert np.abs(ref - got).mean() < 8


def test_real_brighton_utm_north_covers_the_photos(brighton_ortho: Path, shared_data: Path, tmp_path: Path) -> None:
    conf = tiling.TileConf(tile_px=128, thumb_px=32, min_valid=0.5)
    pack = MapPack.open(tiling.run(conf, [brighton_ortho], tmp_path / "b.fpack").path)
    assert pack.crs.to_epsg() == 32615 and pack.n_tiles >= 2
    with open(shared_data / "brighton_beach" / "photos.csv") as f:
        photos = list(csv.DictReader(f))
    inside = [pack.covers_lonlat(float(p["lon"]), float(p["lat"])) for p in photos]
    assert sum(inside) >= len(photos) // 2
    # the tile nearest a photo's GPS position is within a stride of it
    e, n = pack.from_lonlat(float(photos[0]["lon"]), float(photos[0]["lat"]))
    i = pack.nearest_tile(float(e), float(n))
    assert np.hypot(pack.tiles.easting[i] - e, pack.tiles.northing[i] - n) <= pack.grid.stride_m


@pytest.mark.parametrize("epsg", [32633, 4326])
def test_nodata_value_marks_invalid_pixels(tmp_path: Path, epsg: int) -> None:
    """A no-data value (no alpha band) is honoured both by direct window reads and by the reprojecting warp."""
    crs = CRS.from_epsg(epsg)
    res = 0.5 if epsg == 32633 else 5e-6
    x0, y0 = (float(v) for v in from_lonlat(crs, 15.3, 45.2))
    tex = texture_fill(seed=5)

    def fill(r0: int, c0: int, h: int, w: int) -> np.ndarray:
        out = np.maximum(tex(r0, c0, h, w), 1)
        cols = np.arange(c0, c0 + w)
        out[:, :, cols < 100] = 0  # the western 100 columns are no-data
        return out

    tif = write_geotiff(
        tmp_path / "nd.tif",
        crs=f"EPSG:{epsg}",
        transform=(res, 0, x0, 0, -res, y0),
        width=240,
        height=240,
        fill=fill,
        nodata=0,
    )
    conf = tiling.TileConf(stride_m=20.0, footprint_m=30.0, tile_px=32, thumb_px=8, min_valid=0.9)
    result = tiling.run(conf, [tif], tmp_path / "nd.fpack")
    pack = MapPack.open(result.path)
    assert result.skipped_invalid >= 3 and pack.n_tiles >= 3
    west = MapPack.open(result.path).tiles.bounds[:, 0].min()
    e_edge = float(transformer(crs, pack.crs).transform(x0 + 100 * res, y0)[0])
    assert west >= e_edge - 0.1 * conf.footprint_m  # kept tiles lie (almost) east of the no-data edge
    assert (pack.tile_images(range(pack.n_tiles)).reshape(-1, 3).max(axis=1) > 0).mean() > 0.9


def test_mosaic_of_different_crss_is_cut_in_utm(tmp_path: Path) -> None:
    """A UTM 33N tile and an EPSG:4326 tile side by side: one pack in UTM 33N covering both."""
    a = write_geotiff(
        tmp_path / "utm.tif",
        crs="EPSG:32633",
        transform=(0.5, 0, 500000.0, 0, -0.5, 5000000.0),
        width=160,
        height=160,
        fill=texture_fill(seed=1),
    )
    lon, lat = (float(v) for v in transformer(CRS.from_epsg(32633), CRS.from_epsg(4326)).transform(500080.0, 5e6))
    b = write_geotiff(
        tmp_path / "geo.tif",
        crs="EPSG:4326",
        transform=(6e-6, 0, lon, 0, -4.5e-6, lat),
        width=160,
        height=160,
        fill=texture_fill(seed=2),
    )
    conf = tiling.TileConf(stride_m=20.0, footprint_m=30.0, tile_px=32, thumb_px=8, min_valid=0.9)
    pack = MapPack.open(tiling.run(conf, [a, b], tmp_path / "x.fpack").path)
    assert pack.crs.to_epsg() == 32633
    assert set(pack.tiles.source) == {"utm.tif", "geo.tif"}
    assert pack.bounds[2] - pack.bounds[0] > 140.0


@pytest.mark.parametrize("epsg", [32633, 4326])
def test_tile_centres_stay_exact_when_read_from_overviews(tmp_path: Path, epsg: int) -> None:
    """Coarse tiles come from an overview level (window read or warp); their centres must still match.
    Pixels store 4 x column / 4 x row so that 2x and 4x averaged overviews stay exact integers."""
    lon, lat = (15.3, 45.2) if epsg == 32633 else (10.0, 50.0)
    res = 2.0 if epsg == 32633 else 2e-5
    crs = CRS.from_epsg(epsg)
    x0, y0 = (float(v) for v in from_lonlat(crs, lon, lat))

    def fill(r0: int, c0: int, h: int, w: int) -> np.ndarray:
        rows, cols = np.mgrid[r0 : r0 + h, c0 : c0 + w]
        return np.stack([4 * cols, 4 * rows, np.full_like(cols, 100)])

    tif = write_geotiff(
        tmp_path / "ov.tif",
        crs=f"EPSG:{epsg}",
        transform=(res, 0, x0, 0, -res, y0),
        width=64,
        height=64,
        fill=fill,
        overviews=(2, 4),
    )
    conf = tiling.TileConf(stride_m=16.0, footprint_m=64.0, tile_px=16, thumb_px=8, min_valid=1.0)
    levels: list[int] = []
    orig = tiling.MosaicReader._dataset

    def spy(self, src, target_gsd):
        ds = orig(self, src, target_gsd)
        levels.append(next(k for k, v in src.datasets.items() if v is ds))
        return ds

    import unittest.mock

    with unittest.mock.patch.object(tiling.MosaicReader, "_dataset", spy):
        pack = MapPack.open(tiling.run(conf, [tif], tmp_path / "ov.fpack").path)
    assert set(levels) == {0}  # 4 m tiles from 2 m pixels: the 2x overview, not full resolution, not 4x
    tr = transformer(crs, pack.crs)
    errs = []
    for i in range(pack.n_tiles):
        img = pack.tile_image(i)
        cR, cG = _fit_plane(img[..., 0], 3), _fit_plane(img[..., 1], 3)
        col, row = (cR @ [1, 8, 8]) / 4 + 0.5, (cG @ [1, 8, 8]) / 4 + 0.5
        e, n = tr.transform(x0 + res * col, y0 - res * row)
        e1, n1 = tr.transform(x0 + res * (col + 1), y0 - res * row)
        errs.append(np.hypot(e - pack.tiles.easting[i], n - pack.tiles.northing[i]) / np.hypot(e1 - e, n1 - n))
    assert pack.n_tiles >= 2 and max(errs) < 0.5


@pytest.mark.parametrize("threads", [3])
def test_tiles_cut_on_threads_are_the_tiles_cut_on_one(shared_data: Path, tmp_path: Path, threads: int) -> None:
    """The real Autzen ortho (EPSG:2994 feet, so every tile goes through the warper) cut on several threads,
    each with its own GDAL datasets: the same tiles, rows and order as on one thread."""
    src = shared_data / "autzen" / "autzen_ortho_epsg2994.tif"
    conf = tiling.TileConf(stride_m=90.0, footprint_m=60.0, tile_px=96, thumb_px=16, batch_tiles=5)
    one = MapPack.open(tiling.run(dataclasses.replace(conf, threads=1), [src], tmp_path / "one.fpack").path)
    many = MapPack.open(tiling.run(dataclasses.replace(conf, threads=threads), [src], tmp_path / "many.fpack").path)
    assert one.n_tiles == many.n_tiles > 50
    assert np.array_equal(one.tiles.easting, many.tiles.easting)
    assert np.array_equal(one.tiles.northing, many.tiles.northing)
    assert np.array_equal(one.tiles.valid_fraction, many.tiles.valid_fraction)
    ids = list(range(one.n_tiles))
    assert np.array_equal(np.stack(list(one.tile_images(ids))), np.stack(list(many.tile_images(ids))))
    a, b = (dict(p.manifest["stages"]["tile"]["summary"]) for p in (one, many))
    assert a.pop("seconds") > 0 and b.pop("seconds") > 0 and a == b


def test_negative_tile_threads_are_refused_by_name() -> None:
    with pytest.raises(ConfigError, match="threads"):
        tiling.check_conf(tiling.TileConf(threads=-1))
