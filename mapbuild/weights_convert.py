"""Convert a DINO / DINOv2 ViT checkpoint from another layout to the official hub layout the runtime loads.

Accepted sources (nothing is unpickled beyond tensors, nothing is downloaded):

* the official hub checkpoints (``dinov2_vits14_pretrain.pth``, ``dino_vits8_pretrain.pth``): kept as they are;
* Hugging Face ``Dinov2Model`` / ``Dinov2WithRegistersModel`` and DINO ``ViTModel`` state dicts
  (``.safetensors``, or ``.bin``/``.pth`` read with ``torch.load(weights_only=True)``), also inside a task
  model (``dinov2.``/``vit.``/``backbone.`` prefix; the head is ignored);
* ONNX graphs that contain such a backbone (:func:`onnx_candidates`): tensors are found by initializer name
  and, where the exporter left them anonymous (``onnx::MatMul_*``), by the name of the node consuming them.

The mapping goes from each tensor the hub model expects to the source tensors it is made of (one table per
family, :func:`_sources`), so a missing or mis-shaped tensor is reported under the source's own name, all of
them in one error. The result is written as ``.safetensors`` whose metadata records where it came from.
"""

from __future__ import annotations

import enum
import hashlib
import json
import math
import re
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from runtime.errors import ConfigError, WeightsError
from runtime.features import weights as wreg
from runtime.features.vit import (
    KNOWN_ARCHS,
    VisionTransformer,
    ViTArch,
    infer_arch,
    load_state_dict,
    read_tensor_file,
)
from runtime.features.weights import WeightsEntry, sha256_file


class SourceFormat(enum.Enum):
    STATE_DICT = "state-dict"  # .pth / .pt / .bin (torch.load weights_only) or .safetensors
    ONNX = "onnx"


class Layout(enum.Enum):
    """Naming of the source tensors."""

    HUB = "hub"  # facebookresearch/dino(v2) ``blocks.N.attn.qkv``
    HF_DINOV2 = "hf-dinov2"  # transformers Dinov2Model ``encoder.layer.N.attention.attention.query``
    HF_VIT = "hf-vit"  # transformers ViTModel (DINO v1 on the HF hub) ``layernorm_before``


@dataclass(frozen=True)
class Converted:
    """A hub-layout state dict and where it came from."""

    tensors: dict[str, torch.Tensor]
    source: Path
    source_format: SourceFormat
    layout: Layout
    source_sha256: str
    arch: ViTArch
    prefix: str  # the backbone's prefix in the source ('' for a bare backbone)
    filled: tuple[str, ...] = ()  # hub tensors the source does not store, set to their initial value
    ignored: tuple[str, ...] = field(default=())  # source tensors outside the backbone (a head)

    @property
    def tensors_sha256(self) -> str:
        return tensors_sha256(self.tensors)

    def provenance(self) -> dict[str, object]:
        return {
            "source_file": self.source.name,
            "source_sha256": self.source_sha256,
            "source_format": self.source_format.value,
            "source_layout": self.layout.value,
            "source_prefix": self.prefix,
            "arch": next((k for k, a in KNOWN_ARCHS.items() if a == self.arch), None),
            "tensors_sha256": self.tensors_sha256,
            "filled": list(self.filled),
            "ignored_tensors": len(self.ignored),
        }


def tensors_sha256(sd: Mapping[str, torch.Tensor]) -> str:
    """Hash of names, dtypes, shapes and little-endian bytes, independent of the file format holding them."""
    h = hashlib.sha256()
    for k in sorted(sd):
        t = sd[k].detach().cpu().contiguous()
        h.update(f"{k}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


# --- reading -------------------------------------------------------------------------------------------
def read_source(path: Path) -> tuple[SourceFormat, dict[str, torch.Tensor]]:
    """Tensors of ``path`` under their source names (ONNX: see :func:`onnx_candidates`)."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"{path}: no such file", hint="give the checkpoint's path")
    if path.suffix == ".onnx":
        return SourceFormat.ONNX, onnx_candidates(path)
    if path.suffix not in (".safetensors", ".pth", ".pt", ".bin"):
        raise WeightsError(
            f"{path}: unknown checkpoint type {path.suffix!r}",
            hint="give a .safetensors, .pth, .pt, .bin or .onnx file",
        )
    obj = read_tensor_file(path)
    return SourceFormat.STATE_DICT, _flatten(obj, path)


def _flatten(obj: object, path: Path) -> dict[str, torch.Tensor]:
    # Training checkpoints nest the weights (DINO: {"teacher": ...}; HF trainers: {"state_dict": ...}).
    if isinstance(obj, Mapping) and not any(isinstance(v, torch.Tensor) for v in obj.values()):
        for k in ("teacher", "model", "state_dict", "module"):
            if isinstance(obj.get(k), Mapping):
                obj = obj[k]
                break
    if not isinstance(obj, Mapping):
        raise WeightsError(f"{path}: expected a mapping of tensor names to tensors, got {type(obj).__name__}")
    out = {str(k): v for k, v in obj.items() if isinstance(v, torch.Tensor)}
    if not out:
        raise WeightsError(f"{path}: holds no tensors")
    return out


def onnx_candidates(path: Path) -> dict[str, torch.Tensor]:
    """Float tensors of an ONNX graph keyed by the parameter name they had before export.

    A named initializer keeps its name. An anonymous one (``onnx::MatMul_1966``, what the TorchScript
    exporter leaves of a constant-folded ``nn.Linear`` weight) takes the name of its layer's bias (the
    named initializer added to its output: ``...query.bias`` -> ``...query.weight``), or else the scope of
    the node consuming it (``/backbone/encoder/layer.0/attention/attention/key/MatMul`` ->
    ``backbone.encoder.layer.0.attention.attention.key.weight``; scopes name only the modules whose forward
    ran, so the bias is the surer guide). A MatMul (and a Gemm without ``transB``) holds the transpose of
    the ``nn.Linear`` weight. Other anonymous tensors are kept as ``<scope>#piece<N>`` for
    :func:`_join_pos_embed` (an exporter folds the position embedding into CLS and patch parts).
    """
    try:
        import onnx
        from onnx import numpy_helper
    except ImportError:  # pragma: no cover - onnx is in the mapbuild extra
        raise WeightsError(
            "reading .onnx checkpoints needs the `onnx` package", hint="pip install 'foundloc[mapbuild]'"
        ) from None
    try:
        model = onnx.load(str(path))
    except Exception as exc:  # noqa: BLE001 - a corrupt file is the user's to fix
        raise WeightsError(f"{path}: not a readable ONNX model ({type(exc).__name__}: {str(exc)[:200]})") from None
    graph = model.graph
    inits = {i.name: i for i in graph.initializer}
    consumers: dict[str, list[object]] = {}
    for node in graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)

    def named_bias(node: object) -> str | None:
        op, ins = getattr(node, "op_type", ""), list(getattr(node, "input", []))
        cands = ins[2:3] if op in ("Gemm", "Conv") else []
        if op == "MatMul":
            for c in consumers.get(getattr(node, "output", [""])[0], []):
                if getattr(c, "op_type", "") == "Add":
                    cands += list(getattr(c, "input", []))
        hits = [n for n in cands if n in inits and not _anonymous(n) and n.endswith(".bias")]
        return hits[0][: -len(".bias")] if len(hits) == 1 else None

    out: dict[str, torch.Tensor] = {}
    for name, init in inits.items():
        if init.data_type in _ONNX_FLOATS and not _anonymous(name):
            out[name] = _tensor(numpy_helper.to_array(init))
    pieces = 0
    for node in graph.node:
        for slot, name in enumerate(node.input):
            if name not in inits or not _anonymous(name) or inits[name].data_type not in _ONNX_FLOATS:
                continue
            a = numpy_helper.to_array(inits[name])
            key = _anonymous_key(node, slot, a, named_bias(node))
            if key is not None:
                out.setdefault(key, _tensor(a))
            elif a.size > 1:
                out[f"{_scope(node.name)}#piece{pieces}"] = _tensor(a)
                pieces += 1
    return out


_ONNX_FLOATS = {1, 10, 11, 16}  # FLOAT, FLOAT16, DOUBLE, BFLOAT16


def _anonymous(name: str) -> bool:
    return name.startswith("onnx::") or re.fullmatch(r"(val|_val|const|initializer)_?\d+", name) is not None


def _tensor(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.array(a, dtype=np.float32, copy=True))


def _scope(node_name: str) -> str:
    parts = [p for p in node_name.split("/") if p]
    return ".".join(parts[:-1])


def _anonymous_key(node: object, slot: int, a: np.ndarray, layer: str | None) -> str | None:
    """Parameter name of an anonymous initializer from its consumer (``layer``: the name its bias gives)."""
    op = getattr(node, "op_type", "")
    scope = layer or _scope(getattr(node, "name", ""))
    if not scope:
        return None
    if op == "MatMul" and slot == 1 and a.ndim == 2:
        return scope + ".weight#T"
    if op == "Gemm" and slot in (1, 2):
        if slot == 2:
            return scope + ".bias"
        trans_b = any(at.name == "transB" and at.i == 1 for at in getattr(node, "attribute", []))
        return scope + (".weight" if trans_b else ".weight#T")
    if op == "Conv" and slot in (1, 2):
        return scope + (".weight" if slot == 1 else ".bias")
    last = scope.rsplit(".", 1)[-1]
    if op == "Mul" and a.ndim == 1:
        if last.startswith("layer_scale"):
            return scope + ".lambda1"
        if re.fullmatch(r"ls\d", last):
            return scope + ".gamma"
        return scope + ".weight"
    if op == "Add" and a.ndim == 1:
        return scope + ".bias"
    return None


# --- layouts -------------------------------------------------------------------------------------------
def detect(src: Mapping[str, torch.Tensor], path: Path) -> tuple[Layout, str]:
    """Naming family and backbone prefix, from where the CLS token is."""
    hits = [k for k in src if k == "cls_token" or k.endswith((".cls_token", "embeddings.cls_token"))]
    hits = [k for k in hits if "#" not in k]
    if not hits:
        hint = ", ".join(sorted(src)[:6])
        raise WeightsError(
            f"{path}: not a DINO/DINOv2 ViT (no cls_token among its {len(src)} tensors, e.g. {hint})",
            hint="give a DINO or DINOv2 ViT checkpoint (hub, Hugging Face or an ONNX graph containing one)",
        )
    if len(hits) > 1:
        raise WeightsError(f"{path}: holds several ViTs ({', '.join(sorted(hits))})", hint="save the backbone alone")
    k = hits[0]
    if k.endswith("embeddings.cls_token"):
        prefix = k[: -len("embeddings.cls_token")]
        names = [n[len(prefix) :] for n in src if n.startswith(prefix)]
        if any(".layernorm_before." in n for n in names):
            return Layout.HF_VIT, prefix
        if any(re.search(r"\.(norm1|layer_scale1)\.", n) for n in names):
            return Layout.HF_DINOV2, prefix
        raise WeightsError(
            f"{path}: has {k} but neither DINOv2 (norm1, layer_scale1) nor ViT (layernorm_before) blocks",
            hint="only DINO ViT and DINOv2 backbones are supported",
        )
    return Layout.HUB, k[: -len("cls_token")]


def _hf_block(layout: Layout, i: int, hub: str) -> list[str] | None:
    e = f"encoder.layer.{i}."
    qkv = [e + f"attention.attention.{p}." for p in ("query", "key", "value")]
    table: dict[str, list[str]] = {
        "attn.qkv.weight": [q + "weight" for q in qkv],
        "attn.qkv.bias": [q + "bias" for q in qkv],
        "attn.proj.weight": [e + "attention.output.dense.weight"],
        "attn.proj.bias": [e + "attention.output.dense.bias"],
    }
    if layout is Layout.HF_VIT:
        table |= {
            "norm1.weight": [e + "layernorm_before.weight"],
            "norm1.bias": [e + "layernorm_before.bias"],
            "norm2.weight": [e + "layernorm_after.weight"],
            "norm2.bias": [e + "layernorm_after.bias"],
            "mlp.fc1.weight": [e + "intermediate.dense.weight"],
            "mlp.fc1.bias": [e + "intermediate.dense.bias"],
            "mlp.fc2.weight": [e + "output.dense.weight"],
            "mlp.fc2.bias": [e + "output.dense.bias"],
        }
    else:
        for n in ("norm1", "norm2"):
            table |= {f"{n}.weight": [e + f"{n}.weight"], f"{n}.bias": [e + f"{n}.bias"]}
        table |= {"ls1.gamma": [e + "layer_scale1.lambda1"], "ls2.gamma": [e + "layer_scale2.lambda1"]}
        for hub_n, hf_n in (("fc1", "fc1"), ("fc2", "fc2"), ("w12", "weights_in"), ("w3", "weights_out")):
            table |= {f"mlp.{hub_n}.{p}": [e + f"mlp.{hf_n}.{p}"] for p in ("weight", "bias")}
    return table.get(hub)


_HF_TOP = {
    "cls_token": "embeddings.cls_token",
    "mask_token": "embeddings.mask_token",
    "register_tokens": "embeddings.register_tokens",
    "pos_embed": "embeddings.position_embeddings",
    "patch_embed.proj.weight": "embeddings.patch_embeddings.projection.weight",
    "patch_embed.proj.bias": "embeddings.patch_embeddings.projection.bias",
    "norm.weight": "layernorm.weight",
    "norm.bias": "layernorm.bias",
}
_HF_HEADS = ("pooler.",)  # inside a HF backbone but not part of the encoder


def _sources(layout: Layout, hub: str) -> list[str]:
    """Source names (without prefix) that make up hub tensor ``hub``; several are concatenated on dim 0."""
    if layout is Layout.HUB:
        return [hub]
    m = re.fullmatch(r"blocks\.(\d+)\.(.+)", hub)
    if m:
        got = _hf_block(layout, int(m.group(1)), m.group(2))
        if got is None:
            raise WeightsError(f"no {layout.value} name for {hub}")  # pragma: no cover - table is complete
        return got
    return [_HF_TOP[hub]]


def _hub_view(layout: Layout, src: Mapping[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    """The few tensors :func:`infer_arch` reads, under hub names (for the architecture only)."""
    view: dict[str, torch.Tensor] = {}
    for hub in ("cls_token", "pos_embed", "patch_embed.proj.weight", "register_tokens", "mask_token"):
        s = prefix + _sources(layout, hub)[0]
        if s in src:
            view[hub] = src[s]
    pat = re.compile(re.escape(prefix) + (r"blocks\.(\d+)\." if layout is Layout.HUB else r"encoder\.layer\.(\d+)\."))
    depth = 1 + max((int(m.group(1)) for k in src if (m := pat.match(k))), default=-1)
    d = int(view["cls_token"].shape[-1]) if "cls_token" in view else 0
    for i in range(depth):
        view[f"blocks.{i}.norm1.weight"] = torch.empty(d)
    if layout is not Layout.HF_VIT:
        for k in src:
            if re.search(r"(layer_scale1\.lambda1|ls1\.gamma)$", k):
                view["blocks.0.ls1.gamma"] = src[k]
                break
    for hub in ("blocks.0.mlp.w12.weight", "blocks.0.mlp.fc1.weight"):
        t = _lookup(src, prefix + _sources(layout, hub)[0])
        if t is not None:
            view[hub] = t
    return view


def _join_pos_embed(src: dict[str, torch.Tensor], layout: Layout, prefix: str, d: int) -> None:
    """Rebuild a position embedding an exporter split into CLS and patch parts (constant folding)."""
    key = prefix + _sources(layout, "pos_embed")[0]
    if key in src:
        return
    scope = prefix.rstrip(".")
    pieces = [v for k, v in src.items() if "#piece" in k and k.startswith(scope) and d in v.shape]
    cls = [v for v in pieces if v.numel() == d]
    grid = [v for v in pieces if v.numel() > d and v.numel() % d == 0 and _square(v.numel() // d)]
    if len(cls) != 1 or len(grid) != 1:
        return  # reported as missing by the caller, under the source name
    g = grid[0]
    n = g.numel() // d
    if g.ndim == 4 and g.shape[1] == d:  # (1, D, M, M): folded after the permute
        g = g.permute(0, 2, 3, 1)
    src[key] = torch.cat([cls[0].reshape(1, 1, d), g.reshape(1, n, d)], dim=1)


def _square(n: int) -> bool:
    m = int(round(math.sqrt(n)))
    return n > 1 and m * m == n


# --- converting ----------------------------------------------------------------------------------------
def convert(path: Path, *, arch: ViTArch | str | None = None) -> Converted:
    """Read ``path`` and map it strictly onto the hub layout of the ViT it holds."""
    path = Path(path)
    fmt, src = read_source(path)
    layout, prefix = detect(src, path)
    d = int(src[prefix + _sources(layout, "cls_token")[0]].shape[-1])
    if fmt is SourceFormat.ONNX:
        _join_pos_embed(src, layout, prefix, d)
    if isinstance(arch, str):
        if arch not in KNOWN_ARCHS:
            raise WeightsError(f"unknown architecture {arch!r}", hint=f"known: {sorted(KNOWN_ARCHS)}")
        arch = KNOWN_ARCHS[arch]
    model = VisionTransformer(arch or infer_arch(_hub_view(layout, src, prefix)))
    expected = model.state_dict()
    out: dict[str, torch.Tensor] = {}
    used: set[str] = set()
    missing: list[str] = []
    wrong: list[str] = []
    filled: list[str] = []
    for hub, want in expected.items():
        names = [prefix + s for s in _sources(layout, hub)]
        got = [_lookup(src, n) for n in names]
        if any(g is None for g in got):
            if hub == "mask_token" and fmt is SourceFormat.ONNX:
                # An inference graph never uses the mask token; DINOv2 initialises it to zeros.
                out[hub] = torch.zeros_like(want)
                filled.append(hub)
                continue
            missing += [n for n, g in zip(names, got, strict=True) if g is None]
            continue
        t = torch.cat([g for g in got if g is not None], dim=0) if len(got) > 1 else got[0]
        assert t is not None
        used.update(names)
        if tuple(t.shape) != tuple(want.shape):
            wrong.append(f"{' + '.join(names)} {tuple(t.shape)} (expected {tuple(want.shape)})")
            continue
        out[hub] = t.float().contiguous()
    outside = (k.removesuffix("#T") for k in src if "#piece" not in k and not k.startswith(prefix))
    ignored = sorted(set(outside)) if prefix else []
    extra = [] if fmt is SourceFormat.ONNX else _unexpected(src, used, prefix, layout)
    if missing or wrong or extra:
        _fail(path, model.arch, layout, missing, wrong, extra)
    load_state_dict(model, out, source=path)  # the same strict check the runtime does
    return Converted(out, path, fmt, layout, sha256_file(path), model.arch, prefix, tuple(filled), tuple(ignored))


def _lookup(src: Mapping[str, torch.Tensor], name: str) -> torch.Tensor | None:
    if name in src:
        return src[name]
    t = src.get(name + "#T")  # stored transposed (ONNX MatMul)
    return None if t is None else t.T.contiguous()


def _unexpected(src: Mapping[str, torch.Tensor], used: set[str], prefix: str, layout: Layout) -> list[str]:
    heads = _HF_HEADS if layout is not Layout.HUB else ("head.",)
    return sorted(
        k
        for k in src
        if k.startswith(prefix) and k not in used and not k[len(prefix) :].startswith(heads) and "#" not in k
    )


def _fail(path: Path, arch: ViTArch, layout: Layout, missing: list[str], wrong: list[str], extra: list[str]) -> None:
    def short(xs: list[str], n: int = 8) -> str:
        return ", ".join(xs[:n]) + (f", ... {len(xs) - n} more" if len(xs) > n else "")

    parts = []
    if missing:
        parts.append(f"missing {len(missing)}: {short(missing)}")
    if wrong:
        parts.append(f"wrong shape {len(wrong)}: {short(wrong)}")
    if extra:
        parts.append(f"not part of a {layout.value} ViT {len(extra)}: {short(extra)}")
    raise WeightsError(
        f"{path}: does not map onto a {arch.release.value} ViT (D={arch.embed_dim}, depth={arch.depth}, "
        f"{layout.value} names): " + "; ".join(parts),
        hint="give the complete backbone checkpoint; --arch names the architecture if it is not an official size",
    )


def write_safetensors(conv: Converted, dst: Path) -> None:
    """Write the hub-layout tensors with their provenance in the safetensors metadata."""
    from safetensors.torch import save_file

    # One metadata key (safetensors writes several in hash order) holding only what the source determines,
    # so converting the same file again gives the same bytes, hence the same sha256 in every pack.
    prov = {k: v for k, v in conv.provenance().items() if k != "arch"}
    save_file(conv.tensors, str(dst), metadata={"foundloc.source": json.dumps(prov, sort_keys=True)})
    dst.chmod(0o644)


def add_checkpoint(
    name: str,
    src: Path,
    *,
    root: Path | None = None,
    link: bool = False,
    arch: str | None = None,
    overwrite: bool = False,
) -> WeightsEntry:
    """Register ``src`` under ``name``: an official hub checkpoint as it is, anything else converted.

    The hub file is kept byte for byte (its sha256 is what packs built from it record); a converted one is
    written as ``NAME.safetensors`` in the registry, with the source's sha256 and the converted tensors'
    sha256 recorded beside it.
    """
    src = Path(src)
    if not overwrite and any(e.name == name for e in wreg.list_weights(root)):
        raise WeightsError(f"weights {name!r} are already registered", hint="pass --overwrite to replace them")
    conv = convert(src, arch=arch)
    known = next((k for k, a in KNOWN_ARCHS.items() if a == conv.arch), None)
    as_is = conv.source_format is SourceFormat.STATE_DICT and conv.layout is Layout.HUB and not conv.prefix
    if as_is:
        prov = conv.provenance()
        return wreg.add_weights(name, src, root=root, link=link, arch=arch or known, overwrite=overwrite, source=prov)
    if link:
        raise ConfigError(
            "--link",
            f"{src.name} is converted ({conv.layout.value} {conv.source_format.value}), so it cannot be linked",
            hint="drop --link; the converted copy is written to the weights directory",
        )
    root = root or wreg.weights_dir()
    root.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=root, prefix=".convert-") as tmp:
        dst = Path(tmp) / f"{name}.safetensors"
        write_safetensors(conv, dst)
        return wreg.add_weights(
            name, dst, root=root, arch=arch or known, overwrite=overwrite, source=conv.provenance(), move=True
        )
