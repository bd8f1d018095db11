"""VPR presets: listed by ``mapbuild build --help``, resolve to valid configs, and build real packs (real NAIP
imagery; the real DINOv2 ViT-S/14 where a converted checkpoint is installed, a random one otherwise)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from mapbuild import build
from mapbuild.cli import app
from runtime.features import Backend, ExtractorConf, Facet, RootSiftExtractor
from runtime.features.vit import KNOWN_ARCHS, VisionTransformer
from runtime.pack import MapPack
from runtime.vpr.conf import DEFAULT_PRESET, PRESETS, resolve_vpr
from runtime.vpr.retrieval import Retriever

runner = CliRunner()
NAIP = "naip_multitemporal/m_4709963_se_14_1_{}.tif"


def test_build_help_lists_every_preset() -> None:
    res = runner.invoke(app, ["build", "--help"], env={"COLUMNS": "400", "TERMINAL_WIDTH": "400"})
    assert res.exit_code == 0
    flat = " ".join(res.output.split())
    for name in PRESETS:
        assert name in flat
    assert "anyloc-dinov2-vits14" in flat and "rootsift-fast" in flat


def test_dinov2_vits14_preset_is_the_small_model() -> None:
    c = resolve_vpr("anyloc-dinov2-vits14").extractor
    assert c.backend is Backend.DINO_V2 and c.arch == "dinov2_vits14"
    arch = KNOWN_ARCHS["dinov2_vits14"]
    assert 0 <= c.layer < arch.depth and c.facet in (Facet.KEY, Facet.VALUE, Facet.TOKEN)
    assert all(s % arch.patch_size == 0 for s in c.input_hw)  # no pixels dropped at the patch grid's edge
    g = resolve_vpr("anyloc-dinov2").extractor
    assert (g.arch, g.layer, g.facet, g.input_hw) == ("dinov2_vitg14", 31, Facet.VALUE, (322, 322))


def test_default_rootsift_is_denser_than_the_fast_preset() -> None:
    """The default was chosen on real imagery over the fast preset because it describes the view more
    densely (more and/or finer descriptors), at a cost in time that the fast preset avoids."""
    assert DEFAULT_PRESET == "rootsift"
    d, f = resolve_vpr("rootsift").extractor, resolve_vpr("rootsift-fast").extractor
    assert d.backend is f.backend is Backend.ROOTSIFT
    nd = len(RootSiftExtractor(d).positions)
    nf = len(RootSiftExtractor(f).positions)
    assert nd > nf
    img = np.random.default_rng(0).integers(0, 255, (120, 120, 3), dtype=np.uint8)
    assert RootSiftExtractor(d)(img).shape == (nd, 128)


@pytest.mark.parametrize("preset", ["rootsift", "rootsift-fast"])
def test_rootsift_presets_retrieve_across_years_on_real_naip(shared_data: Path, tmp_path: Path, preset: str) -> None:
    """A 2018 map, 2018 tiles retrieve themselves; views of the same places in 2020, rotated by a known
    heading, retrieve a tile within 300 m (600 m tiles every 400 m) well above chance (8 of 88 tiles)."""
    import cv2

    out = tmp_path / "naip.fpack"
    tile = {"stride_m": 400.0, "footprint_m": 600.0, "tile_px": 120}
    build.run([shared_data / NAIP.format("20180716")], out, preset=preset, tile_overrides=tile, quiet=True)
    r = Retriever.from_pack(out)
    pack = r.pack
    for i in range(0, pack.n_tiles, 11):
        assert r.retrieve(pack.tile_image(i), k=1)[0][0] == i
    later = MapPack.open(_tiles(shared_data / NAIP.format("20200831"), tmp_path / "later.fpack"))
    hits = 0
    ids = range(0, later.n_tiles, 4)
    for i in ids:
        img = later.tile_image(i)
        h = 30.0 * (i % 12)
        M = cv2.getRotationMatrix2D((59.5, 59.5), h, 1.0)  # image-up turned to heading h (view of a camera)
        rot = cv2.warpAffine(img, M, (120, 120), flags=cv2.INTER_LINEAR)
        res = r.query(rot, heading_deg=h, k=5)
        d = np.hypot(res.en_map[:, 0] - later.tiles.easting[i], res.en_map[:, 1] - later.tiles.northing[i])
        hits += bool(d[0] <= 300.0)
    assert hits / len(ids) >= 0.5


def _tiles(tif: Path, out: Path) -> Path:
    from mapbuild import tiling

    conf = tiling.resolve_conf(None, stride_m=400.0, footprint_m=600.0, tile_px=120)
    return tiling.run(conf, [tif], out).path


def _checkpoint(tmp_path: Path) -> tuple[Path, bool]:
    """The real converted DINOv2 ViT-S/14 when ``FOUNDLOC_DINOV2_VITS14`` names one, else a random one."""
    real = os.environ.get("FOUNDLOC_DINOV2_VITS14")
    if real and Path(real).is_file():
        return Path(real), True
    torch.manual_seed(0)
    m = VisionTransformer(KNOWN_ARCHS["dinov2_vits14"])
    for p in m.parameters():
        torch.nn.init.normal_(p, std=0.02)
    path = tmp_path / "vits14.pth"
    torch.save(m.state_dict(), path)
    return path, False


def test_dinov2_vits14_preset_builds_and_queries_a_real_pack(pix4d_ortho: Path, tmp_path: Path) -> None:
    weights, real = _checkpoint(tmp_path)
    out = tmp_path / "dino.fpack"
    tile = {"stride_m": 80.0, "footprint_m": 100.0, "tile_px": 96}
    build.run(
        [pix4d_ortho],
        out,
        preset="anyloc-dinov2-vits14",
        tile_overrides=tile,
        # fp32: oneDNN's bf16 weight packing needs AVX512-BW/VL/DQ or AVX-NE-CONVERT, which CI's CPU may lack
        vpr_overrides={"extractor": {"weights": str(weights), "precision": "fp32"}, "vocab": {"n_clusters": 16}},
        quiet=True,
    )
    pack = MapPack.open(out)
    ident = pack.stages["describe"]["extractor"]
    conf = resolve_vpr("anyloc-dinov2-vits14").extractor
    assert ident["backend"] == "dinov2" and ident["layer"] == conf.layer and ident["facet"] == conf.facet.value
    assert ident["input_hw"] == list(conf.input_hw) and ident["dim"] == 384
    r = Retriever.from_pack(out)
    for i in range(pack.n_tiles):
        ids, scores = r.retrieve(pack.tile_image(i), k=1)
        assert ids[0] == i and scores[0] > 0.99
    if real:  # the real model also finds a tile from a shifted crop of the map
        img = pack.tile_image(0)
        assert r.retrieve(np.roll(img, 8, axis=1), k=3)[0][0] == 0


def test_vit_extractor_conf_of_the_preset_matches_its_docs() -> None:
    conf = resolve_vpr("anyloc-dinov2-vits14")
    assert isinstance(conf.extractor, ExtractorConf)
    doc = __import__("runtime.vpr.conf", fromlist=["x"]).__doc__ or ""
    c = conf.extractor
    assert f"layer {c.layer}" in doc and f"{c.input_hw[0]}x{c.input_hw[1]}" in doc
    assert f"{conf.vocab.n_clusters} clusters" in doc
