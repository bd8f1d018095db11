"""The compact ViT: strict loading of both checkpoint layouts, facets, position embeddings, precision."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from runtime.errors import WeightsError
from runtime.features import Backend, ExtractorConf, Facet, Precision, Release, VisionTransformer, ViTArch, load_vit
from runtime.features.extractor import ViTExtractor
from runtime.features.vit import KNOWN_ARCHS, Ffn, infer_arch, load_state_dict, read_checkpoint

V1 = ViTArch(Release.DINO_V1, embed_dim=32, depth=3, num_heads=2, patch_size=4, pos_grid=4, mlp_hidden=64)
V2 = ViTArch(
    Release.DINO_V2,
    embed_dim=32,
    depth=3,
    num_heads=2,
    patch_size=4,
    pos_grid=5,
    mlp_hidden=48,
    ffn=Ffn.SWIGLU,
    layerscale=True,
)
V2_REG = dataclasses.replace(V2, ffn=Ffn.MLP, mlp_hidden=64, num_registers=2)


def random_vit(arch: ViTArch, seed: int = 0) -> VisionTransformer:
    torch.manual_seed(seed)
    m = VisionTransformer(arch)
    with torch.no_grad():
        for p in m.parameters():
            p.normal_(std=0.3)
    return m.eval()


def save(model: VisionTransformer, path: Path) -> Path:
    sd = {k: v.contiguous() for k, v in model.state_dict().items()}
    if path.suffix == ".safetensors":
        save_file(sd, str(path))
    else:
        torch.save(sd, path)
    return path


@pytest.mark.parametrize("arch", [V1, V2, V2_REG], ids=["dino-v1", "dinov2-swiglu", "dinov2-registers"])
@pytest.mark.parametrize("suffix", [".pth", ".safetensors"])
def test_checkpoint_loads_strictly_and_reproduces_outputs(tmp_path: Path, arch: ViTArch, suffix: str) -> None:
    model = random_vit(arch)
    path = save(model, tmp_path / f"ckpt{suffix}")
    loaded = load_vit(path, num_heads=arch.num_heads)
    assert loaded.arch == arch  # release, SwiGLU, LayerScale, registers all read off the keys
    x = torch.randn(1, 3, 24, 28)
    with torch.inference_mode():
        torch.testing.assert_close(loaded(x), model(x))


def test_dino_training_checkpoint_layout_is_unwrapped(tmp_path: Path) -> None:
    model = random_vit(V1)
    wrapped = {"teacher": {f"backbone.{k}": v for k, v in model.state_dict().items()}, "epoch": torch.tensor(3)}
    torch.save(wrapped, tmp_path / "checkpoint.pth")
    loaded = load_vit(tmp_path / "checkpoint.pth", num_heads=2)
    x = torch.randn(1, 3, 16, 16)
    with torch.inference_mode():
        torch.testing.assert_close(loaded(x), model(x))


def test_wrong_and_missing_keys_are_listed(tmp_path: Path) -> None:
    sd = dict(random_vit(V1).state_dict())
    del sd["norm.bias"], sd["blocks.1.mlp.fc2.weight"]
    sd["head.weight"] = torch.zeros(10, 32)
    sd["blocks.0.attn.qkv.weight"] = torch.zeros(90, 32)
    torch.save(sd, tmp_path / "bad.pth")
    with pytest.raises(WeightsError) as exc:
        load_vit(tmp_path / "bad.pth", num_heads=2)
    msg = str(exc.value)
    for key in ("norm.bias", "blocks.1.mlp.fc2.weight", "head.weight", "blocks.0.attn.qkv.weight"):
        assert key in msg
    assert "missing" in msg and "unexpected" in msg and "wrong shapes" in msg


def test_truncated_official_checkpoint_reports_missing_blocks() -> None:
    sd = VisionTransformer(KNOWN_ARCHS["dino_vits8"]).state_dict()
    sd = {k: v for k, v in sd.items() if not k.startswith("blocks.11.")}
    arch = infer_arch(sd)
    assert (arch.depth, arch.num_heads, arch.patch_size, arch.pos_grid) == (12, 6, 8, 28)
    with pytest.raises(WeightsError, match=r"blocks\.11\.attn\.qkv\.weight"):
        load_state_dict(VisionTransformer(arch), sd)


def test_pickled_code_is_refused(tmp_path: Path) -> None:
    torch.save({"cls_token": torch.zeros(1, 1, 4), "extra": Path("/etc/passwd")}, tmp_path / "evil.pth")
    with pytest.raises(WeightsError, match="not a loadable checkpoint"):
        read_checkpoint(tmp_path / "evil.pth")
    with pytest.raises(WeightsError, match="not found"):
        read_checkpoint(tmp_path / "absent.pth")


@pytest.mark.parametrize("arch", [V1, V2_REG], ids=["dino-v1", "dinov2-registers"])
@pytest.mark.parametrize("facet", list(Facet))
@pytest.mark.parametrize("layer", [0, 2])
def test_facet_equals_full_forward_with_hook(arch: ViTArch, facet: Facet, layer: int) -> None:
    model = random_vit(arch, seed=1)
    x = torch.randn(2, 3, 20, 28)
    got: list[torch.Tensor] = []
    target = model.blocks[layer] if facet is Facet.TOKEN else model.blocks[layer].attn.qkv
    h = target.register_forward_hook(lambda _m, _i, out: got.append(out))
    with torch.inference_mode():
        model(x)
        truncated = model.facet(x, layer, facet)
    h.remove()
    out = got[0]
    if facet is not Facet.TOKEN:  # AnyLoc's slicing of the qkv output (B, N, 3*D)
        d = out.shape[-1] // 3
        i = {Facet.QUERY: 0, Facet.KEY: 1, Facet.VALUE: 2}[facet]
        out = out[..., i * d : (i + 1) * d]
    expected = out[:, 1 + arch.num_registers :]
    assert truncated.shape == (2, 5 * 7, arch.embed_dim)
    torch.testing.assert_close(truncated, expected)


def test_pos_embed_interpolation_follows_release_convention() -> None:
    model = random_vit(V1)
    M = V1.pos_grid
    # At the training grid the embedding is used as is.
    torch.testing.assert_close(model.interpolated_pos_embed(M, M, torch.float32), model.pos_embed.detach())
    # DINO v1: bicubic with a *scale factor* of (g + 0.1) / M (dino/vision_transformer.py).
    out = model.interpolated_pos_embed(6, 9, torch.float32)
    grid = model.pos_embed.detach()[:, 1:].reshape(1, M, M, -1).permute(0, 3, 1, 2)
    ref = torch.nn.functional.interpolate(grid, scale_factor=(6.1 / M, 9.1 / M), mode="bicubic")
    torch.testing.assert_close(out[:, 1:], ref.permute(0, 2, 3, 1).reshape(1, 54, -1))
    torch.testing.assert_close(out[:, :1], model.pos_embed.detach()[:, :1])
    # DINOv2 register models: size-based with antialias (offset 0).
    reg = random_vit(V2_REG)
    g = reg.pos_embed.detach()[:, 1:].reshape(1, 5, 5, -1).permute(0, 3, 1, 2)
    ref2 = torch.nn.functional.interpolate(g, size=(3, 8), mode="bicubic", antialias=True)
    torch.testing.assert_close(
        reg.interpolated_pos_embed(3, 8, torch.float32)[:, 1:], ref2.permute(0, 2, 3, 1).reshape(1, 24, -1)
    )


def test_stride_override_gives_denser_grid() -> None:
    model = random_vit(V1)
    model.set_stride(2)
    assert model.grid_hw(16, 20) == (1 + (16 - 4) // 2, 1 + (20 - 4) // 2)
    with torch.inference_mode():
        f = model.facet(torch.randn(1, 3, 16, 20), 1, Facet.KEY)
    assert f.shape == (1, 7 * 9, 32)
    with pytest.raises(WeightsError):
        model.set_stride(5)


def test_extractor_bf16_matches_fp32_and_drops_later_blocks() -> None:
    img = (np.random.default_rng(0).random((40, 52, 3)) * 255).astype(np.uint8)
    confs = [
        ExtractorConf(backend=Backend.DINO_V1, layer=1, facet=Facet.KEY, input_hw=(32, 40), precision=p)
        for p in (Precision.FP32, Precision.BF16)
    ]
    f32, b16 = (ViTExtractor(c, random_vit(V1, seed=3), weights_sha256="x") for c in confs)
    a, b = f32(img), b16(img)
    assert a.shape == (8 * 10, 32) and a.dtype == np.float32 and b.dtype == np.float32
    cos = (a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    assert cos.min() > 0.98
    assert len(f32.model.blocks) == 2
    assert f32.positions.shape == (80, 2)


def test_auto_precision_is_bf16_only_where_this_cpu_packs_bf16() -> None:
    """``auto`` follows what oneDNN can do here, probed on this machine: bf16 where it packs bf16 weights,
    fp32 where bf16 would be emulated; the identity records what actually ran."""
    from runtime.features.extractor import resolve_precision
    from runtime.features.packed import packed_available
    from runtime.vpr.conf import PRESETS

    native = packed_available(torch.bfloat16)
    assert resolve_precision(Precision.AUTO) is (Precision.BF16 if native else Precision.FP32)
    assert resolve_precision(Precision.FP32) is Precision.FP32 and resolve_precision(Precision.BF16) is Precision.BF16
    conf = ExtractorConf(backend=Backend.DINO_V1, layer=1, facet=Facet.KEY, input_hw=(32, 40), precision=Precision.AUTO)
    ex = ViTExtractor(conf, random_vit(V1, seed=3), weights_sha256="x")
    assert ex.dtype == (torch.bfloat16 if native else torch.float32)
    assert ex.identity["precision"] == ex.precision.value != "auto"
    dino = [n for n, p in PRESETS.items() if p["extractor"].get("backend") is not Backend.ROOTSIFT]
    assert dino and all(PRESETS[n]["extractor"]["precision"] is Precision.AUTO for n in dino)


def test_compiled_extractor_matches_eager_and_falls_back_on_failure(monkeypatch: pytest.MonkeyPatch) -> None:
    img = (np.random.default_rng(1).random((40, 52, 3)) * 255).astype(np.uint8)
    base = ExtractorConf(backend=Backend.DINO_V1, layer=1, facet=Facet.KEY, input_hw=(32, 40))
    eager = ViTExtractor(base, random_vit(V1, seed=4), weights_sha256="x")
    comp = ViTExtractor(dataclasses.replace(base, compile=True), random_vit(V1, seed=4), weights_sha256="x")
    assert not comp.compiled  # compiles on the first frame, not at construction
    a, b = eager(img), comp(img)
    assert comp.compiled
    np.testing.assert_allclose(b, a, rtol=1e-3, atol=1e-4)
    # a batch of two images takes the eager path (a compiled graph is specialised to one image)
    two = comp.extract_batch([img, img[::-1].copy()])
    np.testing.assert_allclose(two[0], a, rtol=1e-3, atol=1e-4)

    # A board without a working compiler: the failure is caught once and the eager model answers.
    def broken(*_a: object, **_k: object) -> object:
        def fail(_x: object) -> object:
            raise RuntimeError("no C++ compiler found")

        return fail

    monkeypatch.setattr(torch, "compile", broken)
    fallback = ViTExtractor(dataclasses.replace(base, compile=True), random_vit(V1, seed=4), weights_sha256="x")
    np.testing.assert_allclose(fallback(img), a, rtol=1e-6, atol=1e-6)
    assert not fallback.compiled
