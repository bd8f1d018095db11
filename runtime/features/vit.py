"""A compact Vision Transformer in plain torch that loads the official DINO (v1) and DINOv2 checkpoints.

Why our own: timm/torchvision do not install beside the CPU torch build the runtime pins, and the onboard
runtime needs only the encoder up to one layer (AnyLoc, Keetha et al. 2023; FoundLoc, Sec. III-B: the
key facet of layer 9 of DINO ViT-S/8). Running only the blocks up to that layer is what makes it cheap.

Key layouts (strictly matched, see :func:`load_state_dict`):

* DINO v1 (``dino_vit{s,b}{16,8}_pretrain.pth``): ``cls_token``, ``pos_embed``, ``patch_embed.proj.*``,
  ``blocks.i.{norm1,attn.qkv,attn.proj,norm2,mlp.fc1,mlp.fc2}.*``, ``norm.*``. Training checkpoints
  (``{"teacher": {"backbone.…"}}``) are unwrapped as DINO's own ``load_pretrained_weights`` does.
* DINOv2 hub (``dinov2_vit{s,b,l,g}14[_reg4]_pretrain.pth``): adds ``mask_token``, LayerScale
  ``blocks.i.ls{1,2}.gamma``, optional ``register_tokens``, and for ViT-g the SwiGLU feed-forward
  ``blocks.i.mlp.{w12,w3}.*``; ``pos_embed`` is for 518 px (37x37 patches of 14 px).

Facets follow AnyLoc's ``DinoV2ExtractFeatures`` / Amir et al.'s ``dino-vit-features``: ``query``, ``key``,
``value`` are the three thirds of block L's ``attn.qkv`` output (heads concatenated), ``token`` is block
L's output; blocks are 0-indexed; CLS (and register) tokens are dropped.
"""

from __future__ import annotations

import enum
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import torch
import torch.nn.functional as F  # noqa: N812 - the torch idiom
from torch import nn

from runtime.errors import WeightsError
from runtime.features.base import Facet


class Release(enum.Enum):
    """Which official code base a checkpoint comes from; it fixes the key layout and pos-embed convention."""

    DINO_V1 = "dino-v1"
    DINO_V2 = "dinov2"


class Ffn(enum.Enum):
    MLP = "mlp"  # fc1 -> GELU -> fc2
    SWIGLU = "swiglu"  # w12 -> SiLU(x1) * x2 -> w3 (DINOv2 ViT-g)


@dataclass(frozen=True)
class ViTArch:
    """Shape of a ViT; everything except ``num_heads`` can be read off a checkpoint."""

    release: Release
    embed_dim: int
    depth: int
    num_heads: int
    patch_size: int
    pos_grid: int  # side of the square grid the checkpoint's pos_embed was trained on
    mlp_hidden: int
    ffn: Ffn = Ffn.MLP
    layerscale: bool = False
    num_registers: int = 0

    @property
    def has_mask_token(self) -> bool:
        return self.release is Release.DINO_V2


# The official releases. Head dim is 64 in all of them, which is how heads are inferred for unknown shapes.
KNOWN_ARCHS: dict[str, ViTArch] = {
    "dino_vits16": ViTArch(Release.DINO_V1, 384, 12, 6, 16, 14, 1536),
    "dino_vits8": ViTArch(Release.DINO_V1, 384, 12, 6, 8, 28, 1536),
    "dino_vitb16": ViTArch(Release.DINO_V1, 768, 12, 12, 16, 14, 3072),
    "dino_vitb8": ViTArch(Release.DINO_V1, 768, 12, 12, 8, 28, 3072),
    "dinov2_vits14": ViTArch(Release.DINO_V2, 384, 12, 6, 14, 37, 1536, layerscale=True),
    "dinov2_vitb14": ViTArch(Release.DINO_V2, 768, 12, 12, 14, 37, 3072, layerscale=True),
    "dinov2_vitl14": ViTArch(Release.DINO_V2, 1024, 24, 16, 14, 37, 4096, layerscale=True),
    "dinov2_vitg14": ViTArch(Release.DINO_V2, 1536, 40, 24, 14, 37, 4096, Ffn.SWIGLU, layerscale=True),
}
for _name in ("dinov2_vits14", "dinov2_vitb14", "dinov2_vitl14", "dinov2_vitg14"):
    KNOWN_ARCHS[_name + "_reg"] = replace(KNOWN_ARCHS[_name], num_registers=4)


# --- model ---------------------------------------------------------------------------------------------
class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N, C = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, C // self.num_heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        # SDPA's default scale is head_dim**-0.5, the same as both DINO releases; it picks the fused
        # (flash) CPU kernel, which is what keeps 1000+ tokens cheap.
        x = F.scaled_dot_product_attention(q, k, v)
        return self.proj(x.transpose(1, 2).reshape(B, N, C))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class SwiGLU(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.w12 = nn.Linear(dim, 2 * hidden)
        self.w3 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x1, x2 = self.w12(x).chunk(2, dim=-1)
        return self.w3(F.silu(x1) * x2)


class LayerScale(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Block(nn.Module):
    def __init__(self, arch: ViTArch) -> None:
        super().__init__()
        d = arch.embed_dim
        self.norm1 = nn.LayerNorm(d, eps=1e-6)
        self.attn = Attention(d, arch.num_heads)
        self.norm2 = nn.LayerNorm(d, eps=1e-6)
        self.mlp: nn.Module = SwiGLU(d, arch.mlp_hidden) if arch.ffn is Ffn.SWIGLU else Mlp(d, arch.mlp_hidden)
        self.ls1: nn.Module = LayerScale(d) if arch.layerscale else nn.Identity()
        self.ls2: nn.Module = LayerScale(d) if arch.layerscale else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class PatchEmbed(nn.Module):
    def __init__(self, arch: ViTArch) -> None:
        super().__init__()
        p = arch.patch_size
        self.proj = nn.Conv2d(3, arch.embed_dim, kernel_size=p, stride=p)


class VisionTransformer(nn.Module):
    """Encoder of DINO / DINOv2 (no head). ``stride`` overrides the patch stride (AnyLoc uses 4 for v1/8)."""

    def __init__(self, arch: ViTArch) -> None:
        super().__init__()
        self.arch = arch
        d = arch.embed_dim
        self.patch_embed = PatchEmbed(arch)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.pos_embed = nn.Parameter(torch.zeros(1, arch.pos_grid**2 + 1, d))
        if arch.has_mask_token:
            self.mask_token = nn.Parameter(torch.zeros(1, d))  # unused at inference, kept for strict keys
        if arch.num_registers:
            self.register_tokens = nn.Parameter(torch.zeros(1, arch.num_registers, d))
        self.blocks = nn.ModuleList([Block(arch) for _ in range(arch.depth)])
        self.norm = nn.LayerNorm(d, eps=1e-6)
        self._pos_cache: dict[tuple[int, int, torch.dtype], torch.Tensor] = {}

    # --- stride -------------------------------------------------------------------------------------
    @property
    def stride(self) -> int:
        s = self.patch_embed.proj.stride
        return int(s[0] if isinstance(s, tuple) else s)

    def set_stride(self, stride: int | None) -> None:
        stride = stride or self.arch.patch_size
        if not 1 <= stride <= self.arch.patch_size:
            raise WeightsError(f"patch stride {stride} must lie in 1..{self.arch.patch_size} (the patch size)")
        self.patch_embed.proj.stride = (stride, stride)
        self._pos_cache.clear()

    def grid_hw(self, height: int, width: int) -> tuple[int, int]:
        """Patch grid (rows, cols) for an input of ``height`` x ``width`` pixels at the current stride."""
        p, s = self.arch.patch_size, self.stride
        if height < p or width < p:
            raise WeightsError(f"input {height}x{width} is smaller than one {p}x{p} patch")
        return 1 + (int(height) - p) // s, 1 + (int(width) - p) // s

    # --- position embedding ---------------------------------------------------------------------------
    def interpolated_pos_embed(self, gh: int, gw: int, dtype: torch.dtype) -> torch.Tensor:
        """(1, 1+gh*gw, D) position embedding for a gh x gw grid, bicubic, cached per size.

        Both releases pass a *scale factor* (not a size) to ``F.interpolate`` with the historical +0.1
        offset (upstream facebookresearch/dino issue #8): v1 in the parameter dtype, DINOv2 in float32 with
        ``antialias`` off for the hub models and on (offset 0) for the register models
        (``dinov2/hub/backbones.py``). The grid rows come first in both (their ``w`` is the tensor's dim 2).
        """
        key = (gh, gw, dtype)
        hit = self._pos_cache.get(key)
        if hit is not None:
            return hit
        M = self.arch.pos_grid
        pos = self.pos_embed.detach()
        if gh == M and gw == M:
            out = pos.to(dtype)
        else:
            d = pos.shape[-1]
            if self.arch.release is Release.DINO_V2:
                pos = pos.float()
            cls_pos, patch_pos = pos[:, :1], pos[:, 1:]
            grid = patch_pos.reshape(1, M, M, d).permute(0, 3, 1, 2)
            if self.arch.release is Release.DINO_V2 and self.arch.num_registers:
                grid = F.interpolate(grid, size=(gh, gw), mode="bicubic", antialias=True)
            else:
                sf = ((gh + 0.1) / M, (gw + 0.1) / M)
                grid = F.interpolate(grid, scale_factor=sf, mode="bicubic", align_corners=False)
            if grid.shape[-2:] != (gh, gw):  # pragma: no cover - the offset exists to prevent this
                raise WeightsError(f"pos_embed interpolation gave {tuple(grid.shape[-2:])}, not {(gh, gw)}")
            patch_pos = grid.permute(0, 2, 3, 1).reshape(1, gh * gw, d)
            out = torch.cat([cls_pos, patch_pos], dim=1).to(dtype)
        self._pos_cache[key] = out
        return out

    # --- forward ------------------------------------------------------------------------------------
    def tokens(self, x: torch.Tensor) -> torch.Tensor:
        """Patch embedding + CLS (+ registers) + position embedding: the input of block 0."""
        B, _, H, W = x.shape
        gh, gw = self.grid_hw(H, W)
        t = self.patch_embed.proj(x).flatten(2).transpose(1, 2)
        t = torch.cat([self.cls_token.expand(B, -1, -1).to(t.dtype), t], dim=1)
        t = t + self.interpolated_pos_embed(gh, gw, t.dtype)
        if self.arch.num_registers:
            # DINOv2 inserts registers after the position embedding, between CLS and patches.
            reg = self.register_tokens.expand(B, -1, -1).to(t.dtype)
            t = torch.cat([t[:, :1], reg, t[:, 1:]], dim=1)
        return t

    @property
    def num_prefix_tokens(self) -> int:
        return 1 + self.arch.num_registers

    def facet(self, x: torch.Tensor, layer: int, facet: Facet) -> torch.Tensor:
        """(B, patches, C) facet of block ``layer`` (0-indexed), running nothing past what it needs."""
        if not 0 <= layer < self.arch.depth:
            raise WeightsError(f"layer {layer} does not exist: the model has blocks 0..{self.arch.depth - 1}")
        t = self.tokens(x)
        for blk in self.blocks[:layer]:
            t = blk(t)
        last = self.blocks[layer]
        assert isinstance(last, Block)
        if facet is Facet.TOKEN:
            out = last(t)
        else:
            # Only the wanted third of block L's qkv projection is computed.
            d = self.arch.embed_dim
            i = {Facet.QUERY: 0, Facet.KEY: 1, Facet.VALUE: 2}[facet]
            w, bias = last.attn.qkv.weight[i * d : (i + 1) * d], last.attn.qkv.bias[i * d : (i + 1) * d]
            out = F.linear(last.norm1(t), w, bias)
        return out[:, self.num_prefix_tokens :]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The plain full forward of the encoder: all blocks and the final norm (tokens incl. CLS)."""
        t = self.tokens(x)
        for blk in self.blocks:
            t = blk(t)
        return self.norm(t)


# --- checkpoints ---------------------------------------------------------------------------------------
def read_checkpoint(path: str | Path) -> dict[str, torch.Tensor]:
    """Tensors of a ``.pth``/``.pt`` (``torch.load(weights_only=True)``) or ``.safetensors`` file.

    Nothing else is unpickled: a pickle holding code fails here with :class:`WeightsError`.
    """
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"{path}: checkpoint not found", hint="register one with `mapbuild weights add NAME PATH`")
    return _unwrap(read_tensor_file(path), path)


def read_tensor_file(path: Path) -> object:
    """The object a ``.safetensors`` file or a tensors-only pickle (``torch.load(weights_only=True)``) holds;
    a pickle that needs anything else is refused, and none of its code runs."""
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            return load_file(str(path), device="cpu")
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any failure to parse is a bad checkpoint for the user
        raise WeightsError(
            f"{path}: not a loadable checkpoint: not a tensors-only checkpoint "
            f"({type(exc).__name__}: {str(exc).splitlines()[0][:200] if str(exc) else ''})",
            hint="only plain state dicts are read (torch.load weights_only=True, or safetensors); a pickle that "
            "also holds Python objects must be re-saved as its state dict where you trust it",
        ) from None


def _unwrap(obj: object, path: Path) -> dict[str, torch.Tensor]:
    # DINO's training checkpoints nest the weights (teacher/student, DDP "module.", "backbone."); DINO's own
    # load_pretrained_weights strips exactly these, so we do too.
    if isinstance(obj, Mapping):
        for k in ("teacher", "model", "state_dict"):
            if k in obj and isinstance(obj[k], Mapping) and "cls_token" not in obj:
                obj = obj[k]
                break
    if not isinstance(obj, Mapping) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise WeightsError(f"{path}: expected a mapping of parameter names to tensors")
    out: dict[str, torch.Tensor] = {}
    for k, v in obj.items():
        k2 = re.sub(r"^(module\.)?(backbone\.)?", "", str(k))
        out[k2] = v
    return out


def infer_arch(sd: Mapping[str, torch.Tensor], *, num_heads: int | None = None) -> ViTArch:
    """Architecture from a state dict's shapes; official sizes get their official depth (so a truncated
    checkpoint is reported as missing blocks rather than silently loading a shallower model)."""
    need = ("cls_token", "pos_embed", "patch_embed.proj.weight")
    absent = [k for k in need if k not in sd]
    if absent:
        raise WeightsError(f"not a DINO ViT checkpoint: missing keys {absent}")
    release = Release.DINO_V2 if ("mask_token" in sd or any(".ls1.gamma" in k for k in sd)) else Release.DINO_V1
    d = int(sd["cls_token"].shape[-1])
    p = int(sd["patch_embed.proj.weight"].shape[-1])
    n_pos = int(sd["pos_embed"].shape[1]) - 1
    M = int(round(math.sqrt(n_pos)))
    if n_pos != M * M:
        raise WeightsError(f"pos_embed has {n_pos} patch positions, not a square grid")
    idx = [int(m.group(1)) for k in sd if (m := re.match(r"blocks\.(\d+)\.", k))]
    depth = max(idx) + 1 if idx else 0
    swiglu = "blocks.0.mlp.w12.weight" in sd
    if swiglu:
        hidden = int(sd["blocks.0.mlp.w12.weight"].shape[0]) // 2
    elif "blocks.0.mlp.fc1.weight" in sd:
        hidden = int(sd["blocks.0.mlp.fc1.weight"].shape[0])
    else:
        hidden = 4 * d
    regs = int(sd["register_tokens"].shape[1]) if "register_tokens" in sd else 0
    arch = ViTArch(
        release,
        d,
        depth,
        num_heads or max(1, d // 64),
        p,
        M,
        hidden,
        Ffn.SWIGLU if swiglu else Ffn.MLP,
        layerscale=release is Release.DINO_V2,
        num_registers=regs,
    )
    for known in KNOWN_ARCHS.values():
        if (known.release, known.embed_dim, known.patch_size, known.ffn, known.num_registers) == (
            arch.release,
            arch.embed_dim,
            arch.patch_size,
            arch.ffn,
            arch.num_registers,
        ) and num_heads is None:
            return replace(
                arch, depth=known.depth, num_heads=known.num_heads, mlp_hidden=known.mlp_hidden, pos_grid=known.pos_grid
            )
    if depth == 0:
        raise WeightsError("checkpoint has no transformer blocks (no 'blocks.N.' keys)")
    return arch


def load_state_dict(model: VisionTransformer, sd: Mapping[str, torch.Tensor], *, source: object = "checkpoint") -> None:
    """Strict load: every expected key present with its shape, nothing extra; else one error listing all."""
    expected = model.state_dict()
    missing = sorted(set(expected) - set(sd))
    unexpected = sorted(set(sd) - set(expected))
    wrong = sorted(k for k in set(expected) & set(sd) if tuple(expected[k].shape) != tuple(sd[k].shape))
    if missing or unexpected or wrong:
        parts = []
        if missing:
            parts.append(f"missing keys {_short(missing)}")
        if unexpected:
            parts.append(f"unexpected keys {_short(unexpected)}")
        if wrong:
            parts.append(
                "wrong shapes " + _short([f"{k} {tuple(sd[k].shape)}!={tuple(expected[k].shape)}" for k in wrong])
            )
        raise WeightsError(
            f"{source}: does not match a {model.arch.release.value} ViT "
            f"(D={model.arch.embed_dim}, depth={model.arch.depth}): " + "; ".join(parts)
        )
    model.load_state_dict({k: v.float() for k, v in sd.items()}, strict=True)


def _short(keys: list[str], n: int = 12) -> str:
    return "[" + ", ".join(keys[:n]) + (f", ... {len(keys) - n} more" if len(keys) > n else "") + "]"


def load_vit(path: str | Path, *, arch: ViTArch | str | None = None, num_heads: int | None = None) -> VisionTransformer:
    """Build the encoder a checkpoint describes (or ``arch``) and load it strictly, in eval mode."""
    sd = read_checkpoint(path)
    if isinstance(arch, str):
        if arch not in KNOWN_ARCHS:
            raise WeightsError(f"unknown architecture {arch!r}", hint=f"known: {sorted(KNOWN_ARCHS)}")
        arch = KNOWN_ARCHS[arch]
    model = VisionTransformer(arch or infer_arch(sd, num_heads=num_heads))
    load_state_dict(model, sd, source=path)
    return model.eval()
