"""Inference copy of a ViT's first blocks with oneDNN pre-packed weights and fused epilogues.

Why: on a CPU the facet's cost is the linear layers (about half the frame) and the attention (the rest).
``F.linear`` hands oneDNN a plain row-major weight, which it reorders into its blocked (AMX/AVX-512) layout
on every call, and the bias add, the GELU and the residual add each make one more pass over the
activations. Here each weight is reordered ONCE (``torch.ops.mkldnn._reorder_linear_weight``) and the
bias, GELU and residual add run inside the matmul's epilogue (``torch.ops.mkldnn._linear_pointwise``: the
ops torch's own inductor emits for frozen CPU graphs). The attention stays the fused flash kernel of
``F.scaled_dot_product_attention``. DINOv2's LayerScale is folded into the weights it follows
(``diag(gamma) W``, ``gamma * b``): exact in real arithmetic, one rounding apart in bf16.

Same facet as :meth:`runtime.features.vit.VisionTransformer.facet` up to rounding (tested: cosine
>= 0.9999 per patch in bf16, 1e-5 relative in fp32). :func:`packed_available` says whether this torch
build has the ops; :class:`~runtime.features.extractor.ViTExtractor` falls back to the plain model where it
does not. The packed weights are a second copy of the linear weights (42 MB for ViT-S/8 in bf16, 2.2 GB for
ViT-g/14): ``ExtractorConf(packed=False)`` keeps one copy on a board short of memory.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812 - the torch idiom

from runtime.features.vit import Block, Facet, LayerScale, Mlp, SwiGLU, VisionTransformer

log = logging.getLogger(__name__)

_TOKENS_HINT = 1024  # oneDNN's M hint for the packing: any M works, this only picks the blocking


@functools.cache
def packed_available() -> bool:
    """Whether this torch has oneDNN's packed linear ops (and they run here): checked once per process."""
    try:
        if not torch.backends.mkldnn.is_available():
            return False
        w = torch.ops.mkldnn._reorder_linear_weight(torch.ones(4, 8), 2)
        y = torch.ops.mkldnn._linear_pointwise(torch.ones(2, 8), w, torch.zeros(4), "none", [], "")
        return bool(torch.allclose(y, torch.full((2, 4), 8.0)))
    except (AttributeError, RuntimeError) as exc:  # ops missing from the build, or no oneDNN kernel here
        log.info("oneDNN packed linear ops unavailable (%s); the ViT runs unpacked", exc)
        return False


@dataclass(frozen=True)
class _Linear:
    """A packed weight and its bias."""

    w: torch.Tensor
    b: torch.Tensor

    @staticmethod
    def pack(weight: torch.Tensor, bias: torch.Tensor, scale: torch.Tensor | None = None) -> _Linear:
        weight, bias = weight.detach(), bias.detach()
        if scale is not None:  # LayerScale after this layer: gamma * (W x + b) == (diag(gamma) W) x + gamma * b
            s = scale.detach().float()
            weight = (weight.float() * s[:, None]).to(weight.dtype)
            bias = (bias.float() * s).to(bias.dtype)
        w = torch.ops.mkldnn._reorder_linear_weight(weight.contiguous(), _TOKENS_HINT)
        return _Linear(w, bias.contiguous())

    def __call__(self, x: torch.Tensor, post: str = "none") -> torch.Tensor:
        return torch.ops.mkldnn._linear_pointwise(x, self.w, self.b, post, [], "none" if post == "gelu" else "")

    def add(self, x: torch.Tensor, residual: torch.Tensor) -> torch.Tensor:
        """``residual + (W x + b)`` in one pass (``residual`` must not be needed afterwards)."""
        return torch.ops.mkldnn._linear_pointwise.binary(x, residual, self.w, self.b, "add")


class _PackedBlock:
    """One pre-norm transformer block (Eq. 1-2 of Dosovitskiy et al.) on (tokens, C) rows."""

    def __init__(self, blk: Block) -> None:
        attn, mlp = blk.attn, blk.mlp
        self.norm1, self.norm2 = blk.norm1, blk.norm2
        self.heads = attn.num_heads
        g1 = blk.ls1.gamma if isinstance(blk.ls1, LayerScale) else None
        g2 = blk.ls2.gamma if isinstance(blk.ls2, LayerScale) else None
        self.qkv = _Linear.pack(attn.qkv.weight, attn.qkv.bias)
        self.proj = _Linear.pack(attn.proj.weight, attn.proj.bias, g1)
        self.swiglu = isinstance(mlp, SwiGLU)
        if isinstance(mlp, SwiGLU):
            self.fc1 = _Linear.pack(mlp.w12.weight, mlp.w12.bias)
            self.fc2 = _Linear.pack(mlp.w3.weight, mlp.w3.bias, g2)
        else:
            assert isinstance(mlp, Mlp)
            self.fc1 = _Linear.pack(mlp.fc1.weight, mlp.fc1.bias)
            self.fc2 = _Linear.pack(mlp.fc2.weight, mlp.fc2.bias, g2)

    def __call__(self, x: torch.Tensor, batch: int) -> torch.Tensor:
        rows, c = x.shape
        n = rows // batch
        qkv = self.qkv(self.norm1(x)).view(batch, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2]).transpose(1, 2).reshape(rows, c)
        x = self.proj.add(a, x)
        h = self.norm2(x)
        if self.swiglu:
            h1, h2 = self.fc1(h).chunk(2, dim=-1)
            h = F.silu(h1) * h2
        else:
            h = self.fc1(h, "gelu")  # exact (erf) GELU, as nn.GELU() / F.gelu default
        return self.fc2.add(h, x)


class PackedViT:
    """The facet of block ``layer`` of ``model`` (see the module docstring); ``model`` stays usable."""

    def __init__(self, model: VisionTransformer, layer: int, facet: Facet) -> None:
        self.model = model  # patch embedding, position embeddings and norms are shared, not copied
        self.layer = layer
        self.facet_kind = facet
        blocks = list(model.blocks)
        self.blocks = [_PackedBlock(b) for b in blocks[:layer]]  # type: ignore[arg-type]
        last = blocks[layer]
        assert isinstance(last, Block)
        self.last_norm = last.norm1
        self.last_block = _PackedBlock(last) if facet is Facet.TOKEN else None
        if facet is not Facet.TOKEN:
            # Only the wanted third of block L's qkv projection runs (as VisionTransformer.facet).
            d = model.arch.embed_dim
            i = {Facet.QUERY: 0, Facet.KEY: 1, Facet.VALUE: 2}[facet]
            qkv = last.attn.qkv
            self.last_qkv = _Linear.pack(qkv.weight[i * d : (i + 1) * d], qkv.bias[i * d : (i + 1) * d])

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """(B, patches, C) facet of a normalised (B, 3, H, W) batch; call under ``torch.inference_mode``."""
        t = self.model.tokens(x)
        b, n, c = t.shape
        rows = t.reshape(b * n, c)
        for blk in self.blocks:
            rows = blk(rows, b)
        out = self.last_block(rows, b) if self.last_block is not None else self.last_qkv(self.last_norm(rows))
        return out.view(b, n, c)[:, self.model.num_prefix_tokens :]


__all__ = ["PackedViT", "packed_available"]
