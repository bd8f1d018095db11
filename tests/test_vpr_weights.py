"""The DINO path end to end with a tiny random ViT: weights registry, a pack described by a ViT facet,
and the runtime's refusal when the registered checkpoint is no longer the one the pack was built with."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from mapbuild import build
from mapbuild.cli import app as mapbuild_app
from runtime.errors import ExtractorMismatchError
from runtime.features import Release, VisionTransformer, ViTArch
from runtime.pack import MapPack
from runtime.vpr.retrieval import Retriever

runner = CliRunner()
TINY = ViTArch(Release.DINO_V1, embed_dim=32, depth=3, num_heads=2, patch_size=8, pos_grid=4, mlp_hidden=64)


def tiny_checkpoint(path: Path, seed: int) -> Path:
    torch.manual_seed(seed)
    m = VisionTransformer(TINY)
    with torch.no_grad():
        for p in m.parameters():
            p.normal_(std=0.2)
    torch.save(m.state_dict(), path)
    return path


def test_weights_registry_and_vit_pack(tmp_path: Path, brighton_ortho: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    wdir = tmp_path / "weights"
    monkeypatch.setenv("FOUNDLOC_WEIGHTS", str(wdir))
    res = runner.invoke(mapbuild_app, ["weights", "add", "tiny", str(tiny_checkpoint(tmp_path / "a.pth", 0))])
    assert res.exit_code == 0, res.output
    sha = res.output.split("\t")[1]
    listed = runner.invoke(mapbuild_app, ["weights", "list"])
    assert listed.exit_code == 0 and "tiny" in listed.output and sha in listed.output
    again = runner.invoke(mapbuild_app, ["weights", "add", "tiny", str(tmp_path / "a.pth")])
    assert again.exit_code == 2 and "--overwrite" in again.output
    broken = tmp_path / "broken.pth"
    torch.save({"cls_token": torch.zeros(1, 1, 32)}, broken)
    bad = runner.invoke(mapbuild_app, ["weights", "add", "broken", str(broken)])
    assert bad.exit_code == 2 and "pos_embed" in bad.output

    out = tmp_path / "vit.fpack"
    build.run(
        [brighton_ortho],
        out,
        tile_overrides={"stride_m": 30.0, "footprint_m": 40.0, "tile_px": 64},
        vpr_overrides={
            "extractor": {"backend": "dino-v1", "weights": "tiny", "layer": 2, "facet": "key", "input_hw": (64, 64)},
            "vocab": {"n_clusters": 8},
        },
        quiet=True,
    )
    pack = MapPack.open(out)
    ident = pack.stages["describe"]["extractor"]
    assert ident["weights_sha256"] == sha and ident["layer"] == 2 and ident["facet"] == "key"
    r = Retriever.from_pack(out)
    for i in range(pack.n_tiles):
        ids, _ = r.retrieve(pack.tile_image(i), k=1)
        assert ids[0] == i
    # Another checkpoint under the same name: the pack's descriptors no longer match the query extractor.
    res = runner.invoke(
        mapbuild_app, ["weights", "add", "tiny", str(tiny_checkpoint(tmp_path / "b.pth", 1)), "--overwrite"]
    )
    assert res.exit_code == 0
    with pytest.raises(ExtractorMismatchError, match="weights_sha256"):
        Retriever.from_pack(out)
