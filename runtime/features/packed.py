"""Inference copy of a ViT's first blocks with oneDNN pre-packed weights and fused epilogues.

Why: on a CPU the facet's cost is the linear layers (about half the frame) and the attention (the rest).
``F.linear`` hands oneDNN a plain row-major weight, which it reorders into its blocked (AMX/AVX-512) layout
on every call, and the bias add, the GELU and the residual add each make one more pass over the
activations. Here each weight is reordered ONCE (``torch.ops.mkldnn._reorder_linear_weight``) and the
bias, GELU and residual add run inside the matmul's epilogue (``torch.ops.mkldnn._linear_pointwise``: the
ops torch's own inductor emits for frozen CPU graphs). The attention stays the fused flash kernel of
``F.scaled_dot_product_attention``. DINOv2's LayerScale is folded into the weights it follows
(``diag(gamma) W``, ``gamma * b``): exact in real arithmetic, one rounding apart in bf16.

The token sequence is padded to a multiple of ``_PAD_TOKENS`` because the flash kernel is slow on an odd
tail (the paper's 224x298 ViT-S/8 input has 1037 tokens: 5.2 ms per layer, against 4.7 ms for 1040 tokens;
``bench/vpr.py``). The pad rows go through every layer but never reach a real token: their keys and values
are zeroed before each attention, so each pad key scores exactly 0 and adds ``exp(0) = 1`` to a real
query's softmax sum, ``Z + p`` instead of ``Z``, and nothing to its weighted sum of values. The kernel's
log-sum-exp gives ``Z + p``, so the output is rescaled by ``(Z + p) / Z`` (``_attention``).

Same facet as :meth:`runtime.features.vit.VisionTransformer.facet` up to rounding (tested: cosine
>= 0.9999 per patch in bf16, 1e-5 relative in fp32). :func:`packed_available` says whether this torch
build has the ops for a dtype; :func:`runtime.features.forward.select_forward` takes the plain model where
it does not. The packed weights are a second copy of the linear weights (42 MB for ViT-S/8 in bf16, 2.2 GB for
ViT-g/14): ``ExtractorConf(packed=False)`` keeps one copy on a board short of memory.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812 - the torch idiom

from runtime.features.base import Facet, ForwardKind
from runtime.features.vit import Block, LayerScale, Mlp, SwiGLU, VisionTransformer

log = logging.getLogger(__name__)

_TOKENS_HINT = 1024  # oneDNN's M hint for the packing: any M works, this only picks the blocking
_PAD_TOKENS = 16  # token count rounded up to this (see the module docstring)
# Rescaling by (Z + p) / Z loses precision as Z/(Z + p) falls (Z: a query's softmax sum over the real keys,
# about 1 or more in any trained or random ViT); below this the block runs unpadded instead.
_MIN_KEEP = 1e-3


@functools.cache
def packed_available(dtype: torch.dtype = torch.float32) -> bool:
    """Whether this torch has oneDNN's packed linear ops and they run here for weights of ``dtype``: checked
    once per process and dtype (oneDNN packs bf16 weights only on CPUs with AVX-512 BW/VL/DQ or AVX-NE-CONVERT)."""
    try:
        if not torch.backends.mkldnn.is_available():
            return False
        w = torch.ops.mkldnn._reorder_linear_weight(torch.ones(4, 8, dtype=dtype), 2)
        x, b = torch.ones(2, 8, dtype=dtype), torch.zeros(4, dtype=dtype)
        y = torch.ops.mkldnn._linear_pointwise(x, w, b, "none", [], "")
        return bool(torch.allclose(y.float(), torch.full((2, 4), 8.0)))
    except (AttributeError, RuntimeError) as exc:  # ops missing from the build, or no oneDNN kernel here
        log.info("oneDNN packed linear ops unavailable for %s (%s); the ViT runs unpacked", dtype, exc)
        return False


@functools.cache
def _flash_with_lse() -> bool:
    """Whether SDPA's CPU flash kernel, which also returns the log-sum-exp, is callable here."""
    try:
        q = torch.zeros(1, 1, 2, 4)
        out, lse = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu(q, q, q)
        return bool(torch.allclose(lse, torch.full_like(lse, math.log(2.0))))
    except (AttributeError, RuntimeError) as exc:
        log.info("SDPA's CPU flash kernel is not callable (%s); the ViT's tokens are not padded", exc)
        return False


def _attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, tokens: int) -> torch.Tensor:
    """softmax(q k^T / sqrt(d)) v over the first ``tokens`` keys, where the keys and values after them are
    zero (module docstring), as (B, n, heads, d): the layout the projection reads. The rows of the pad
    queries are left unscaled (nothing reads them)."""
    pad = q.shape[2] - tokens
    if pad == 0:
        return F.scaled_dot_product_attention(q, k, v).transpose(1, 2)
    out, lse = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu(q, k, v)
    scale = torch.expm1(math.log(pad) - lse).neg_().reciprocal_()  # (Z + p) / Z, from lse = log(Z + p)
    scale[:, :, tokens:] = 1.0
    if float(scale.max()) > 1.0 / _MIN_KEEP:  # rare: this attention on the real tokens alone
        real = F.scaled_dot_product_attention(q[:, :, :tokens], k[:, :, :tokens], v[:, :, :tokens])
        return F.pad(real, (0, 0, 0, pad)).transpose(1, 2)
    b, h, n, d = out.shape
    # one pass: the rescaling and the transpose into the projection's layout (a mixed-dtype mul would
    # make a second pass, so the scale is rounded to the output's dtype: bf16 error 2^-9, as the output's)
    rows = torch.empty(b, n, h, d, dtype=out.dtype)
    return torch.mul(out.transpose(1, 2), scale.to(out.dtype).transpose(1, 2).unsqueeze(-1), out=rows)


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

    def __call__(self, x: torch.Tensor, batch: int, tokens: int) -> torch.Tensor:
        """``batch`` sequences of ``rows / batch`` rows each, of which the first ``tokens`` are real."""
        rows, c = x.shape
        n = rows // batch
        qkv = self.qkv(self.norm1(x)).view(batch, n, 3, self.heads, c // self.heads)
        qkv[:, tokens:, 1:] = 0  # the pad keys and values (see _attention)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)
        a = _attention(q, k, v, tokens).reshape(rows, c)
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

    kind = ForwardKind.PACKED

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
        padded = -(-n // _PAD_TOKENS) * _PAD_TOKENS if _flash_with_lse() else n
        if padded != n:
            t = torch.cat([t, t.new_zeros(b, padded - n, c)], 1)
        rows = t.reshape(b * padded, c)
        for blk in self.blocks:
            rows = blk(rows, b, n)
        out = self.last_block(rows, b, n) if self.last_block is not None else self.last_qkv(self.last_norm(rows))
        return out.view(b, padded, c)[:, self.model.num_prefix_tokens : n]


__all__ = ["PackedViT", "packed_available"]
