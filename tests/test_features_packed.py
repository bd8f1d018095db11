"""The oneDNN-packed ViT (runtime.features.packed) gives the plain model's facets, and extractors use it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F  # noqa: N812 - the torch idiom

from runtime.features import Backend, ExtractorConf, Facet, ForwardKind, Precision
from runtime.features.extractor import ViTExtractor
from runtime.features.fast import int8_extractor
from runtime.features.frame import FrameExtractor
from runtime.features.packed import PackedViT, packed_available
from tests.test_features_vit import V1, V2, V2_REG, random_vit

pytestmark = pytest.mark.skipif(not packed_available(), reason="this torch build has no oneDNN packed linear ops")


def _min_cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    a2, b2 = a.reshape(-1, a.shape[-1]).double(), b.reshape(-1, b.shape[-1]).double()
    return float(F.cosine_similarity(a2, b2).min())


@pytest.mark.parametrize("arch", [V1, V2, V2_REG], ids=["dino-v1", "dinov2-swiglu-layerscale", "dinov2-registers"])
@pytest.mark.parametrize("facet", list(Facet))
def test_packed_facet_equals_the_plain_model(arch: object, facet: Facet) -> None:
    model = random_vit(arch, seed=2)  # type: ignore[arg-type]
    layer = 2
    for batch, stride in ((1, None), (3, None), (2, 2)):
        model.set_stride(stride)
        x = torch.randn(batch, 3, 20, 28)
        with torch.inference_mode():
            want = model.facet(x, layer, facet)
            got = PackedViT(model, layer, facet)(x)
        assert got.shape == want.shape
        # fp32: the same sums in another order (and LayerScale folded into the weights)
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)
    model.set_stride(None)
    if not packed_available(torch.bfloat16):  # oneDNN packs bf16 only with AVX-512 BW/VL/DQ or AVX-NE-CONVERT
        return
    m16 = model.to(torch.bfloat16)
    x16 = torch.randn(2, 3, 20, 28).to(torch.bfloat16)
    with torch.inference_mode():
        cos = _min_cosine(PackedViT(m16, layer, facet)(x16), m16.facet(x16, layer, facet))
    assert cos > 0.999


def test_packing_really_changes_the_weights_layout() -> None:
    """The packed weights are oneDNN's, not the module's: editing the module afterwards does not reach them
    (so the comparison above is not the plain model compared with itself)."""
    model = random_vit(V1, seed=5)
    packed = PackedViT(model, 1, Facet.KEY)
    x = torch.randn(1, 3, 20, 28)
    with torch.inference_mode():
        before = packed(x).clone()
        fc1 = model.blocks[0].mlp.fc1  # type: ignore[union-attr]
        fc1.weight.mul_(3.0)  # type: ignore[union-attr,operator]
        assert torch.equal(packed(x), before)
        assert not torch.allclose(model.facet(x, 1, Facet.KEY), before, atol=1e-3)


def test_extractor_runs_packed_by_default_and_plain_on_request() -> None:
    img = (np.random.default_rng(0).random((40, 52, 3)) * 255).astype(np.uint8)
    base = ExtractorConf(backend=Backend.DINO_V1, layer=1, facet=Facet.KEY, input_hw=(32, 40))
    for precision, tol in ((Precision.FP32, 1e-4), (Precision.BF16, 3e-2)):
        conf = dataclasses.replace(base, precision=precision)
        packed = ViTExtractor(conf, random_vit(V1, seed=3), weights_sha256="x")
        plain = ViTExtractor(dataclasses.replace(conf, packed=False), random_vit(V1, seed=3), weights_sha256="x")
        dtype = torch.bfloat16 if precision is Precision.BF16 else torch.float32
        # the forward is chosen when the extractor is made, before any image
        assert packed.forward_kind is (ForwardKind.PACKED if packed_available(dtype) else ForwardKind.EAGER)
        assert plain.forward_kind is ForwardKind.EAGER
        a, b = packed(img), plain(img)  # one image: the FrameExtractor path
        # bf16 weights pack only on CPUs with AVX-512 BW/VL/DQ or AVX-NE-CONVERT: elsewhere the plain model runs
        assert packed.packed == packed_available(dtype) and not plain.packed
        np.testing.assert_allclose(a, b, rtol=tol, atol=tol)
        two = packed.extract_batch([img, img[::-1].copy()])  # a batch: the allocating path, also packed
        np.testing.assert_allclose(two[0], a, rtol=tol, atol=tol)
        np.testing.assert_allclose(FrameExtractor(packed)(img), a, rtol=1e-6, atol=1e-6)
        assert packed.identity == plain.identity  # packing is not part of what the features mean


def test_int8_copy_is_not_packed() -> None:
    conf = ExtractorConf(backend=Backend.DINO_V1, layer=1, facet=Facet.KEY, input_hw=(32, 40))
    fp32 = ViTExtractor(conf, random_vit(V1, seed=3), weights_sha256="x")
    img = (np.random.default_rng(1).random((40, 52, 3)) * 255).astype(np.uint8)
    q = int8_extractor(fp32)
    out = q(img)
    assert not q.packed and np.isfinite(out).all()


@pytest.mark.parametrize("scale", [1.0, 30.0], ids=["ordinary-scores", "all-scores-very-negative"])
def test_padded_attention_equals_attention_over_the_real_tokens(scale: float) -> None:
    """Zero pad keys/values plus the log-sum-exp rescaling give exactly the attention over the real tokens,
    also where every score is so negative that the rescaling would lose precision (the unpadded fallback)."""
    from runtime.features.packed import _attention, _flash_with_lse

    assert _flash_with_lse()  # this torch has the kernel, so the padded path is what runs here
    torch.manual_seed(0)
    tokens, pad = 37, 11
    q = torch.randn(2, 3, tokens + pad, 8) * scale
    k = torch.randn(2, 3, tokens + pad, 8)
    v = torch.randn(2, 3, tokens + pad, 8)
    if scale > 1:  # every real key points away from every query: exp(score) underflows against the pads' 1
        q = q.abs()
        k = -k.abs()
    k[:, :, tokens:] = 0
    v[:, :, tokens:] = 0
    want = F.scaled_dot_product_attention(q[:, :, :tokens], k[:, :, :tokens], v[:, :, :tokens])
    got = _attention(q, k, v, tokens)[:, :tokens].transpose(1, 2)  # (B, n, heads, d) -> SDPA's layout
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    # the plain softmax sum without the correction would be off by Z / (Z + p): the test can fail
    raw = F.scaled_dot_product_attention(q, k, v)[:, :, :tokens]
    assert not torch.allclose(raw, want, atol=1e-3)
