"""Spatial verification of the VLAD shortlist (runtime.vpr.verify) on real imagery: NAIP aerial photographs
of one place in 2018 (the map) and 2020 (the views), 600 m tiles every 400 m at 5 m/px."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from mapbuild import build
from runtime.cli import app
from runtime.vpr.mosaic import reference_from_tiles
from runtime.vpr.prepare import PreparedView
from runtime.vpr.retrieval import Retriever
from runtime.vpr.verify import (
    Verification,
    VerifyConf,
    cell_correlation,
    cell_placements,
    orientation_field,
    rerank,
)

NAIP = "naip_multitemporal/m_4709963_se_14_1_{}.tif"
TILE = {"stride_m": 400.0, "footprint_m": 600.0, "tile_px": 120}
GSD = 5.0


@pytest.fixture(scope="module")
def pack_2018(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("verify") / "naip2018.fpack"
    build.run([shared_data / NAIP.format("20180716")], out, preset="rootsift-fast", tile_overrides=TILE, quiet=True)
    return out


@pytest.fixture(scope="module")
def raster_2020(shared_data: Path) -> tuple[np.ndarray, tuple[float, ...]]:
    import rasterio

    with rasterio.open(shared_data / NAIP.format("20200831")) as ds:
        return np.ascontiguousarray(np.moveaxis(ds.read([1, 2, 3]), 0, -1)), tuple(ds.transform)[:6]


def _view(raster: tuple[np.ndarray, tuple[float, ...]], e: float, n: float, heading_deg: float) -> np.ndarray:
    """A 600 m square of the raster centred on (e, n) whose image-up is ``heading_deg`` (a camera's view)."""
    src, (a, _, c, _, e_, f) = raster
    px, th = int(TILE["tile_px"]), math.radians(heading_deg)
    right, up = np.array([math.cos(th), -math.sin(th)]), np.array([math.sin(th), math.cos(th)])
    M = np.zeros((2, 3))
    for k, (col, row) in enumerate(((1, 0), (0, 1))):
        d = GSD * (col * right - row * up)
        M[0, k], M[1, k] = d[0] / a, d[1] / e_
    o = np.array([e, n]) + GSD * (-(px - 1) / 2 * right + (px - 1) / 2 * up)
    M[0, 2], M[1, 2] = (o[0] - c) / a - 0.5, (o[1] - f) / e_ - 0.5
    return np.asarray(cv2.warpAffine(src, M, (px, px), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP), np.uint8)


def _places(pack: Retriever, n: int) -> list[tuple[float, float, float]]:
    """``n`` (easting, northing, heading) spread over the map, off the tile grid, inside its interior."""
    e0, n0, e1, n1 = pack.pack.bounds
    rng = np.random.default_rng(7)
    return [(float(rng.uniform(e0 + 450, e1 - 450)), float(rng.uniform(n0 + 450, n1 - 450)),
             float(rng.uniform(0, 360))) for _ in range(n)]


def test_orientation_field_is_blind_to_contrast_reversal_but_not_to_orientation(raster_2020: tuple) -> None:
    """The doubled angle: an edge and its reversed-contrast self give the same field, a quarter turn of the
    image turns the field's vector by a half turn (the sign flips)."""
    img = raster_2020[0][200:320, 300:420]
    valid = np.ones(img.shape[:2], bool)
    f, m = orientation_field(img, valid, 1.0)
    fr, _ = orientation_field(255 - img, valid, 1.0)
    # equal up to the grey level's rounding of 255 - img
    assert np.corrcoef(f.ravel(), fr.ravel())[0, 1] > 0.999
    f90, _ = orientation_field(np.ascontiguousarray(np.rot90(img)), valid, 1.0)
    inner = np.rot90(m)[3:-3, 3:-3]
    a, b = f90[3:-3, 3:-3][inner], -np.rot90(f)[3:-3, 3:-3][inner]
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.95
    hole = valid.copy()
    hole[40:60, 40:60] = False
    _, mh = orientation_field(img, hole, 1.0)
    assert not mh[38:62, 38:62].any()  # the edge of the data is not an edge of the ground


def test_the_right_cell_wins_and_gives_the_position_across_years(pack_2018: Path, raster_2020: tuple) -> None:
    """A 2020 view against the 2018 map around it: the cell holding the view's centre correlates best of
    it and its neighbours, and the peak puts the centre within a few pixels of where it is."""
    r = Retriever.from_pack(pack_2018)
    pack, t = r.pack, r.pack.tiles
    wins = close = 0
    places = _places(r, 10)
    for e, n, _ in places:
        img = _view(raster_2020, e, n, 0.0)
        vf, vm = orientation_field(img, np.ones(img.shape[:2], bool), 1.0)
        home = int(pack.nearest_tiles(e, n, 1)[0])
        scores = {}
        for tid in pack.nearest_tiles(float(t.easting[home]), float(t.northing[home]), 9):
            ids = [int(tid)] + [int(i) for i in pack.tiles_within(t.easting[tid], t.northing[tid], 800.0) if i != tid]
            ref = reference_from_tiles(list(pack.tile_images(ids)), np.c_[t.easting[ids], t.northing[ids]], GSD)
            rf, _ = orientation_field(ref.image, ref.valid, 1.0)
            s, px = cell_correlation(vf, vm, rf, np.array([59.5, 59.5]), ref.en_to_px(ref.anchor_en)[0], 40.0)
            scores[int(tid)] = (s, ref.px_to_en(px)[0])
        best = max(scores, key=lambda k: scores[k][0])
        wins += best == home
        close += bool(np.hypot(*(scores[home][1] - [e, n])) <= 3 * GSD)
    assert wins >= 0.7 * len(places) and close >= 0.7 * len(places)


def test_verification_lifts_recall_across_years(pack_2018: Path, raster_2020: tuple) -> None:
    """2020 views, rotated by a known heading, against the 2018 map: the verified ranking finds a tile within
    300 m at rank 1 more often than VLAD alone, and on most views."""
    plain = Retriever.from_pack(pack_2018, verify=VerifyConf(method=Verification.NONE))
    checked = Retriever.from_pack(pack_2018)
    places = _places(checked, 24)
    hits = {"vlad": 0, "verified": 0}
    for e, n, h in places:
        img = _view(raster_2020, e, n, h)
        for name, r in (("vlad", plain), ("verified", checked)):
            res = r.query(img, heading_deg=h, k=5)
            assert len(res.tile_ids) == 5
            assert (res.verified is None) == (name == "vlad")
            hits[name] += bool(np.hypot(*(res.en_map[0] - [e, n])) <= 300.0)
    assert hits["verified"] > hits["vlad"]
    assert hits["verified"] >= 0.75 * len(places)


def test_the_reference_cache_changes_nothing_but_the_work(pack_2018: Path, raster_2020: tuple) -> None:
    """Candidates' reference fields kept between queries: the same ranking and scores as with none kept."""
    warm = Retriever.from_pack(pack_2018)
    cold = Retriever.from_pack(pack_2018, verify=VerifyConf(cache_references=0))
    for e, n, h in _places(warm, 3):
        img = _view(raster_2020, e, n, h)
        a, b, again = (r.query(img, heading_deg=h, k=5) for r in (warm, cold, warm))
        for x in (b, again):
            assert np.array_equal(a.tile_ids, x.tile_ids)
            assert a.verified is not None and x.verified is not None
            assert np.array_equal(a.verified.scores, x.verified.scores)
    assert warm.verifier.field_hits >= warm.verifier.conf.top_k and cold.verifier.field_hits == 0


def test_no_heading_and_no_screen_search_keeps_the_vlad_order(pack_2018: Path, raster_2020: tuple) -> None:
    r = Retriever.from_pack(pack_2018, verify=VerifyConf(heading_search_deg=0.0))
    assert not r.verifier.searches_heading
    e, n, _ = _places(r, 1)[0]
    img = _view(raster_2020, e, n, 0.0)
    res = r.query(img, k=5)  # heading unknown: VLAD over n_rotations headings, nothing is verified
    assert res.verified is None and res.heading_found is None
    assert np.all(np.diff(res.scores) <= 1e-6)


def test_the_heading_search_finds_the_heading_and_the_place_across_years(
        pack_2018: Path, raster_2020: tuple) -> None:
    """2020 views at unknown headings against the 2018 map: the whole-map screen's best heading is within one
    search step of the true one for most views, and the query verified at it puts a tile within 300 m
    first for most views, more often than the VLAD search over ``n_rotations`` headings."""
    searched = Retriever.from_pack(pack_2018)
    plain = Retriever.from_pack(pack_2018, verify=VerifyConf(heading_search_deg=0.0))
    step = searched.verifier.conf.heading_search_deg
    places = _places(searched, 16)
    right_heading = hits = vlad_hits = 0
    for e, n, h in places:
        img = _view(raster_2020, e, n, h)
        res = searched.query(img, k=5)
        assert res.heading_found is not None and res.verified is not None
        assert res.heading_found.score >= res.heading_found.runner_up
        right_heading += abs(math.remainder(res.heading_deg - h, 360.0)) <= step
        hits += bool(np.hypot(*(res.en_map[0] - [e, n])) <= 300.0)
        vlad_hits += bool(np.hypot(*(plain.query(img, k=5).en_map[0] - [e, n])) <= 300.0)
    # (24 such views: 16 headings right, 17 places within 300 m first, against 7 for the VLAD search)
    assert right_heading >= 0.6 * len(places)
    assert hits > vlad_hits and hits >= 0.6 * len(places)


def test_rerank_orders_by_correlation_and_breaks_ties_by_vlad() -> None:
    vlad = np.array([0.9, 0.8, 0.7, 0.6])
    corr = np.array([0.1, 0.5, 0.5, -1.0])
    order = rerank(vlad, corr, 1.0)
    assert list(order) == [1, 2, 0, 3]
    assert list(rerank(vlad, np.zeros(4), VerifyConf().vlad_weight)) == [0, 1, 2, 3]
    # a heavy VLAD weight gives the VLAD order back
    assert list(rerank(vlad, corr, 100.0)) == [0, 1, 2, 3]


@pytest.mark.parametrize("whole_map_mpx", [1.0, 0.0], ids=["whole-map", "one-by-one"])
def test_the_coarse_screen_keeps_the_right_tile_more_often_than_the_vlad_order(
        pack_2018: Path, raster_2020: tuple, whole_map_mpx: float) -> None:
    """Keeping 5 of the map's 88 tiles: the coarse correlation (of the whole map at once, or of each
    candidate) keeps a tile within 300 m more often than the VLAD top 5, and for most views; with the
    screen off it is the VLAD top 5."""
    from runtime.vpr.verify import Verifier

    r = Retriever.from_pack(pack_2018)
    conf = VerifyConf(top_k=5, coarse_k=88, whole_map_mpx=whole_map_mpx)
    v = Verifier(r.pack, conf)
    assert v.screens_whole_map == (whole_map_mpx > 0)
    t = r.pack.tiles
    kept = {"vlad": 0, "screen": 0}
    places = _places(r, 16)
    for e, n, h in places:
        view = r.prepare(_view(raster_2020, e, n, h), heading_deg=h)
        ids, sc = r.retrieve(view, k=88)
        near = np.hypot(t.easting[ids] - e, t.northing[ids] - n) <= 300.0
        keep = v.screen(view, ids, sc.astype(float))
        assert len(keep) == 5 and len(set(keep.tolist())) == 5
        kept["screen"] += bool(near[keep].any())
        kept["vlad"] += bool(near[:5].any())
    assert kept["screen"] > kept["vlad"] and kept["screen"] >= 0.75 * len(places)
    off = Verifier(r.pack, VerifyConf(top_k=5, coarse_k=5))
    assert not off.conf.screens and list(off.screen(view, ids, sc.astype(float))) == [0, 1, 2, 3, 4]


def test_the_whole_map_screen_scores_like_each_candidates_own_correlation(
        pack_2018: Path, raster_2020: tuple) -> None:
    """One correlation over the whole map's mosaic gives each tile about the score its own cell's
    correlation gives (the mosaics differ only where tiles overlap), and the shortlist then spans the map."""
    r = Retriever.from_pack(pack_2018)
    v = r.verifier
    ids = np.arange(r.pack.n_tiles)
    assert v.screens_whole_map and r.shortlist(5, heading_known=True) == r.pack.n_tiles
    assert r.shortlist(5, heading_known=False) == 5
    for e, n, h in _places(r, 4):
        view = r.prepare(_view(raster_2020, e, n, h), heading_deg=h)
        work = v._work(view, coarse=True)
        assert work is not None
        whole = v._whole_map_scores(work, ids)
        each = v.verify(view, ids, coarse=True)
        assert whole is not None and each is not None
        assert np.corrcoef(whole, each.scores)[0, 1] > 0.85
        assert len(set(np.argsort(-whole)[:10]) & set(np.argsort(-each.scores)[:10])) >= 6
    small = Retriever.from_pack(pack_2018, verify=VerifyConf(whole_map_mpx=0.0))
    assert small.shortlist(5, heading_known=True) == VerifyConf().coarse_k


def test_a_view_with_little_ground_is_not_verified(pack_2018: Path) -> None:
    from runtime.vpr.verify import Verifier

    v = Verifier(Retriever.from_pack(pack_2018).pack, VerifyConf())
    img = np.zeros((120, 120, 3), np.uint8)
    valid = np.zeros((120, 120), bool)
    valid[:10] = True
    view = PreparedView(img, valid, GSD, np.zeros(2), 0.0)
    assert v.verify(view, np.array([0, 1])) is None


def test_foundloc_query_reports_the_verified_ranking(pack_2018: Path, raster_2020: tuple, tmp_path: Path) -> None:
    r = Retriever.from_pack(pack_2018)
    e, n, h = _places(r, 2)[1]
    path = tmp_path / "view.png"
    cv2.imwrite(str(path), cv2.cvtColor(_view(raster_2020, e, n, h), cv2.COLOR_RGB2BGR))
    res = CliRunner().invoke(app, ["query", "--pack", str(pack_2018), str(path), "--heading", str(h), "-k", "3"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["verified"] is True and len(out["results"]) == 3
    assert all("verify_score" in row and "nadir_easting" in row for row in out["results"])
    assert [row["rank"] for row in out["results"]] == [1, 2, 3]
    assert out["heading_search"] is None  # the heading was given
    res = CliRunner().invoke(app, ["query", "--pack", str(pack_2018), str(path), "-k", "3"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["heading_given"] is False and out["verified"] is True
    found = out["heading_search"]
    assert found["heading_deg"] == out["heading_deg"] and found["score"] >= found["runner_up"]
    # several images: one answer each, in order, from one loaded pack
    res = CliRunner().invoke(app, ["query", "--pack", str(pack_2018), str(path), str(path), "--heading", str(h),
                                   "-k", "2"])
    assert res.exit_code == 0, res.output
    many = json.loads(res.stdout)
    assert isinstance(many, list) and len(many) == 2
    assert [r["tile_id"] for r in many[0]["results"]] == [r["tile_id"] for r in many[1]["results"]]


@pytest.mark.parametrize(("setting", "value"), [("top_k", 0), ("angles_deg", []), ("vlad_weight", -1.0),
                                                ("max_view_px", 4), ("coarse_k", -1), ("coarse_view_px", 4),
                                                ("coarse_vlad_weight", float("nan")), ("coarse_blur_px", -1.0),
                                                ("whole_map_mpx", -1.0), ("heading_search_deg", 120.0),
                                                ("cache_references", -1),
                                                ("heading_search_deg", float("nan"))])
def test_unusable_verification_settings_are_refused_by_name(setting: str, value: object) -> None:
    from runtime.errors import ConfigError
    from runtime.localize.conf import resolve_run_conf

    with pytest.raises(ConfigError) as err:
        resolve_run_conf({"vpr": {"verify": {setting: value}}})
    assert f"vpr.verify.{setting}" in str(err.value)


# --- the block screen (runtime.vpr.screen) --------------------------------------------------------------
def test_map_windows_are_the_whole_map_downsample_pixel_for_pixel(pack_2018: Path) -> None:
    """A window of the working raster, anywhere (also past the map's edge), holds exactly what one INTER_AREA
    downsample of the whole stored overview holds there: blocks of a large map line up without seams."""
    from runtime.pack import MapPack
    from runtime.vpr.mosaic import downsample_reference
    from runtime.vpr.overview import overview_image, stored_overview
    from runtime.vpr.screen import MapRaster

    pack = MapPack.open(pack_2018)
    stored = stored_overview(pack)
    assert stored is not None
    rng = np.random.default_rng(3)
    for tile_px in (40, 33, 24):
        m = float(pack.grid.footprint_m) / tile_px
        whole = downsample_reference(stored, m)
        raster = MapRaster(overview_image(pack, m), m)
        assert raster.shape == whole.image.shape[:2]
        H, W = raster.shape
        for _ in range(6):
            x0, y0 = int(rng.integers(-20, W - 10)), int(rng.integers(-20, H - 10))
            w, h = int(rng.integers(5, 90)), int(rng.integers(5, 90))
            img, valid = raster.window(x0, y0, w, h)
            ys, xs = np.arange(y0, y0 + h), np.arange(x0, x0 + w)
            inside = ((ys >= 0) & (ys < H))[:, None] & ((xs >= 0) & (xs < W))[None, :]
            sub = np.s_[max(0, y0): y0 + h, max(0, x0): x0 + w]
            assert np.array_equal(img[inside].reshape(-1, 3), whole.image[sub].reshape(-1, 3))
            assert np.array_equal(valid[inside], whole.valid[sub].ravel())
            assert not valid[~inside].any() and not img[~inside].any()


@pytest.mark.parametrize("block_px", [128, 200])
def test_the_screen_in_blocks_scores_like_one_block_of_the_whole_map(
        pack_2018: Path, raster_2020: tuple, block_px: int) -> None:
    """Many small blocks (each with its own spectra) give every tile the score one block of the whole map gives,
    and the same best peak anywhere; a request for a region's tiles scores them alike from fewer pixels."""
    from runtime.vpr.screen import MapScreen

    r = Retriever.from_pack(pack_2018)
    v = r.verifier
    t = r.pack.tiles
    for e, n, h in _places(r, 3):
        view = r.prepare(_view(raster_2020, e, n, h), heading_deg=h)
        work = v._work(view, coarse=True)
        assert work is not None
        one = v._map_screen(work)
        many = MapScreen(one.raster, one.blur_px, one.pad, orientation_field, block_px=block_px)
        cells = one.raster.en_to_px(np.c_[t.easting, t.northing]) + one.pad
        lo, hi = cell_placements(cells, work.nadir, work.half_px)
        whole = one.cell_scores(work.fields, lo, hi)
        blocks = many.cell_scores(work.fields, lo, hi)
        assert len(many.blocks((0, 0, *one.placement_shape(*work.shape)[::-1]), work.shape)) > 1
        assert np.allclose(whole, blocks, atol=2e-4)
        assert np.allclose(one.peaks(work.fields), many.peaks(work.fields), atol=2e-4)
        near = np.flatnonzero(np.hypot(t.easting - e, t.northing - n) <= 900.0)
        before = many.blocks_made
        regional = MapScreen(one.raster, one.blur_px, one.pad, orientation_field, block_px=256)
        part = regional.cell_scores(work.fields, lo[near], hi[near])
        assert np.allclose(part, whole[near], atol=2e-4)
        (blk,) = regional.blocks((int(lo[near, 0].min()), int(lo[near, 1].min()), int(hi[near, 0].max()) + 1,
                                  int(hi[near, 1].max()) + 1), work.shape)
        assert blk.shape[0] * blk.shape[1] < one.mpx * 1e6 / 2
        assert many.blocks_made == before  # the blocks' spectra were kept, not made again


def test_the_block_cache_is_bounded_and_the_heading_search_by_the_map_size(pack_2018: Path,
                                                                          raster_2020: tuple) -> None:
    from runtime.vpr.screen import MapScreen
    from runtime.vpr.verify import Verifier

    r = Retriever.from_pack(pack_2018)
    e, n, h = _places(r, 1)[0]
    view = r.prepare(_view(raster_2020, e, n, h), heading_deg=h)
    work = r.verifier._work(view, coarse=True)
    assert work is not None
    one = r.verifier._map_screen(work)
    small = MapScreen(one.raster, one.blur_px, one.pad, orientation_field, block_px=128, cache_mb=0.2)
    small.peaks(work.fields)
    made = small.blocks_made
    small.peaks(work.fields)
    assert small.blocks_made == 2 * made and len(small._cache) < made  # nothing kept beyond the budget
    mpx = r.verifier._map_mpx(VerifyConf().coarse_view_px)
    assert Verifier(r.pack, VerifyConf(heading_search_mpx=mpx * 1.01)).searches_heading
    assert not Verifier(r.pack, VerifyConf(heading_search_mpx=mpx * 0.99)).searches_heading
