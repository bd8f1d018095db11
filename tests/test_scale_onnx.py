"""ONNX export of the ViT extractor and the onnxruntime backend: same features and identity as torch."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

from mapbuild.cli import app as mapbuild_app  # noqa: E402
from runtime.errors import ExtractorMismatchError, WeightsError  # noqa: E402
from runtime.features import Backend, ExtractorConf, Facet, check_identity, random_vit_extractor  # noqa: E402
from runtime.features.onnx_backend import OnnxExtractor, export_onnx  # noqa: E402


def test_onnx_backend_matches_torch(tmp_path: Path) -> None:
    conf = ExtractorConf(backend=Backend.DINO_V1, layer=2, facet=Facet.VALUE, input_hw=(48, 64))
    ex = random_vit_extractor(conf, "dino_vits16", seed=2)
    path = export_onnx(ex, tmp_path / "vit.onnx")
    onnx_ex = OnnxExtractor(path, threads=1)
    check_identity(ex.identity, onnx_ex.identity)  # the runtime accepts it for this extractor's packs
    assert onnx_ex.dim == ex.dim and np.array_equal(onnx_ex.positions, ex.positions)
    rng = np.random.default_rng(0)
    imgs = [(rng.random((60, 90, 3)) * 255).astype(np.uint8) for _ in range(3)]
    for a, b in zip(onnx_ex.extract_batch(imgs), ex.extract_batch(imgs), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-4)
    other = random_vit_extractor(ExtractorConf(backend=Backend.DINO_V1, layer=1, input_hw=(48, 64)), "dino_vits16")
    with pytest.raises(ExtractorMismatchError, match="layer"):
        check_identity(other.identity, onnx_ex.identity)


def test_onnx_errors(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match="no such"):
        OnnxExtractor(tmp_path / "absent.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(WeightsError, match="not a loadable"):
        OnnxExtractor(bad)
    runner = CliRunner()
    res = runner.invoke(mapbuild_app, ["export-onnx", str(tmp_path / "x.onnx")])
    assert res.exit_code == 2 and "--pack" in res.output
    res = runner.invoke(mapbuild_app, ["export-onnx", str(tmp_path / "x.onnx"), "--preset", "rootsift"])
    assert res.exit_code == 2 and "no model to export" in res.output


# --- the runtime's ONNX backend: foundloc query/run --onnx ----------------------------------------------------
@pytest.fixture(scope="module")
def vit_world(tmp_path_factory: pytest.TempPathFactory, brighton_ortho: Path) -> Iterator[dict[str, Path]]:
    """A pack described by a tiny random DINO ViT (registered weights), and that extractor exported to ONNX."""
    from test_vpr_weights import tiny_checkpoint

    from mapbuild import build

    d = tmp_path_factory.mktemp("onnxworld")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("FOUNDLOC_WEIGHTS", str(d / "weights"))
        res = CliRunner().invoke(mapbuild_app, ["weights", "add", "tiny", str(tiny_checkpoint(d / "a.pth", 0))])
        assert res.exit_code == 0, res.output
        pack = build.run(
            [brighton_ortho],
            d / "vit.fpack",
            tile_overrides={"stride_m": 30.0, "footprint_m": 40.0, "tile_px": 64},
            vpr_overrides={
                "extractor": {"backend": "dino-v1", "weights": "tiny", "layer": 2, "facet": "key"}
                | {"input_hw": (64, 64)},
                "vocab": {"n_clusters": 8},
            },
            quiet=True,
        )
        res = CliRunner().invoke(mapbuild_app, ["export-onnx", str(d / "vit.onnx"), "--pack", str(pack)])
        assert res.exit_code == 0, res.output
        other = random_vit_extractor(ExtractorConf(backend=Backend.DINO_V1, layer=1, input_hw=(64, 64)), "dino_vits16")
        export_onnx(other, d / "other.onnx")
        yield {"dir": d, "pack": Path(pack), "onnx": d / "vit.onnx", "other": d / "other.onnx"}


def test_query_with_the_onnx_backend(vit_world: dict[str, Path]) -> None:
    import json

    import cv2

    from runtime.cli import app as foundloc_app
    from runtime.pack import MapPack

    pack = MapPack.open(vit_world["pack"])
    img = vit_world["dir"] / "tile.png"
    cv2.imwrite(str(img), cv2.cvtColor(pack.tile_image(1), cv2.COLOR_RGB2BGR))
    base = ["query", str(img), "--pack", str(vit_world["pack"]), "--heading", "0", "-k", "3"]
    runner = CliRunner()
    torch_res = runner.invoke(foundloc_app, base)
    onnx_res = runner.invoke(foundloc_app, [*base, "--onnx", str(vit_world["onnx"])])
    assert torch_res.exit_code == 0 and onnx_res.exit_code == 0, (torch_res.output, onnx_res.output)
    a, b = json.loads(torch_res.stdout)["results"], json.loads(onnx_res.stdout)["results"]
    assert a[0]["tile_id"] == 1 and [r["tile_id"] for r in a] == [r["tile_id"] for r in b]
    np.testing.assert_allclose([r["score"] for r in a], [r["score"] for r in b], atol=1e-3)
    bad = runner.invoke(foundloc_app, [*base, "--onnx", str(vit_world["other"])])
    assert bad.exit_code == 2 and "--onnx" in bad.stderr and "layer" in bad.stderr and "export-onnx" in bad.stderr
    both = runner.invoke(foundloc_app, [*base, "--onnx", str(vit_world["onnx"]), "--precision", "bf16"])
    assert both.exit_code == 2 and "--precision" in both.stderr


def test_pipeline_query_uses_the_onnx_model(vit_world: dict[str, Path]) -> None:
    """The runtime's keyframe query (make_query) with PipelineConf.onnx_model: same tiles as torch; a model of
    another extractor is refused before the flight starts."""
    from types import SimpleNamespace

    from runtime.camera import PinholeRadTan
    from runtime.localize.pipeline import PipelineConf, QueryJob, make_query
    from runtime.pack import MapPack

    pack = MapPack.open(vit_world["pack"])
    flight = SimpleNamespace(camera=PinholeRadTan.from_hfov(64, 64))
    torch_q = make_query(pack, flight, PipelineConf(registration=False, top_k=3))
    onnx_q = make_query(pack, flight, PipelineConf(registration=False, top_k=3, onnx_model=str(vit_world["onnx"])))
    for i in range(pack.n_tiles):
        job = QueryJob(0, 0, pack.tile_image(i), np.eye(3), np.zeros(3), None, None, 0.0)
        a, b = torch_q(job), onnx_q(job)
        assert a.tile_ids[0] == i and list(a.tile_ids) == list(b.tile_ids)
        np.testing.assert_allclose(a.scores, b.scores, atol=1e-3)
    with pytest.raises(ExtractorMismatchError, match="not the extractor that described"):
        make_query(pack, flight, PipelineConf(onnx_model=str(vit_world["other"])))


def test_run_refuses_a_model_of_another_extractor(vit_world: dict[str, Path],
                                                   tmp_path_factory: pytest.TempPathFactory) -> None:
    from reliability_helpers import WORLD_CACHE, assert_clean_error, build_world

    from runtime.cli import app as foundloc_app

    if "w" not in WORLD_CACHE:  # the reliability tests' small world (rootsift pack, 8 s flight), built once
        WORLD_CACHE["w"] = build_world(tmp_path_factory.mktemp("relworld"))
    w = WORLD_CACHE["w"]
    runner = CliRunner()
    args = ["run", "--pack", str(w["pack"]), "--flight", str(w["flight"]), "--quiet"]
    res = runner.invoke(foundloc_app, [*args, "--out", str(vit_world["dir"] / "r1"), "--onnx", str(vit_world["onnx"])])
    assert_clean_error(res, "--onnx", "backend", "export-onnx")
    assert not (vit_world["dir"] / "r1" / "trajectory.csv").exists()
    res = runner.invoke(foundloc_app, [*args, "--out", str(vit_world["dir"] / "r2"), "--onnx", "absent.onnx"])
    assert_clean_error(res, "--onnx", "absent.onnx")
