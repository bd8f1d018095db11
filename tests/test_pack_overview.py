"""The pack's overview mosaic (stage ``overview``): made by ``mapbuild build`` from the pack's own tiles, it
is what the coarse screen and the heading search downsample; a pack without it still works (the mosaic is
made from the tiles, with a message) and ``mapbuild upgrade`` adds it. On the real Pix4D orthomosaic,
whose no-data must stay no-data."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mapbuild import build
from mapbuild.cli import app
from mapbuild.pack_writer import PackWriter
from runtime.pack import MapPack
from runtime.vpr.overview import OVERVIEW_STAGE, mosaic_from_tiles, overview_at, stored_overview
from runtime.vpr.retrieval import Retriever

TILE = {"stride_m": 40.0, "footprint_m": 60.0, "tile_px": 160}


@pytest.fixture(scope="module")
def pack(pix4d_ortho: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("overview") / "pix4d.fpack"
    build.run([pix4d_ortho], out, preset="rootsift-fast", tile_overrides=TILE, quiet=True)
    return out


def _view(pack: MapPack, tile_id: int) -> np.ndarray:
    return np.asarray(pack.tile_images([tile_id])[0])


def test_the_stored_overview_is_the_tiles_mosaic_with_its_no_data(pack: Path) -> None:
    p = MapPack.open(pack)
    assert p.has_stage(OVERVIEW_STAGE)
    stored = stored_overview(p)
    assert stored is not None
    mpp = TILE["footprint_m"] / 40  # the screen's working resolution for a view of one footprint
    a = overview_at(p, mpp, stored)
    b = mosaic_from_tiles(p, 40)
    assert a.m_per_px == pytest.approx(b.m_per_px) and np.allclose(a.nw_en, b.nw_en)
    h, w = min(a.valid.shape[0], b.valid.shape[0]), min(a.valid.shape[1], b.valid.shape[1])
    assert abs(a.valid.shape[0] - b.valid.shape[0]) <= 1 and abs(a.valid.shape[1] - b.valid.shape[1]) <= 1
    va, vb = a.valid[:h, :w], b.valid[:h, :w]
    assert 0.2 < va.mean() < 0.99  # the orthomosaic's no-data is kept ...
    assert (va == vb).mean() > 0.98  # ... where the tiles have it
    both = va & vb
    diff = np.abs(a.image[:h, :w].astype(float) - b.image[:h, :w].astype(float))[both]
    assert diff.mean() < 4.0  # the same ground, resampled in another order


def test_a_pack_without_the_overview_works_and_upgrade_adds_it(
        pack: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    old = tmp_path / "old.fpack"
    shutil.copytree(pack, old)
    with PackWriter.open(old) as w:
        w.drop_stage(OVERVIEW_STAGE)  # as a pack of an older mapbuild
    p = MapPack.open(old)
    assert stored_overview(p) is None
    view = _view(p, p.n_tiles // 2)
    tile_en = np.array([p.tiles.easting[p.n_tiles // 2], p.tiles.northing[p.n_tiles // 2]])
    with caplog.at_level(logging.WARNING):
        before = Retriever.from_pack(old).query(view, k=5)  # the heading search screens the whole map
    assert "mapbuild upgrade" in caplog.text
    res = CliRunner().invoke(app, ["upgrade", str(old)])
    assert res.exit_code == 0 and "upgraded" in res.output, res.output
    again = CliRunner().invoke(app, ["upgrade", str(old)])
    assert again.exit_code == 0 and "already current" in again.output
    assert CliRunner().invoke(app, ["validate", str(old)]).exit_code == 0
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        after = Retriever.from_pack(old).query(view, k=5)
    assert "mapbuild upgrade" not in caplog.text
    # the view is a tile of the map, north-up: both mosaics find its heading and place
    for res in (before, after):
        assert res.heading_found is not None and res.verified is not None
        assert abs(np.remainder(res.heading_deg + 180.0, 360.0) - 180.0) <= 15.0
        assert np.hypot(*(res.en_map[0] - tile_en)) <= TILE["stride_m"] * 1.5
