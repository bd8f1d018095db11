"""The oneDNN-packed ViT (runtime.features.packed) gives the plain model's facets, and extractors use it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F  # noqa: N812 - the torch idiom

from runtime.features import Backend, ExtractorConf, Facet, Precision
from runtime.features.extractor import ViTExtractor
from runtime.features.fast import FrameExtractor, int8_extractor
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
        a, b = packed(img), plain(img)  # one image: the FrameExtractor path
        assert packed.packed and not plain.packed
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
