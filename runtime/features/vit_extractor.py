"""The DINO / DINOv2 ViT extractor (AnyLoc; FoundLoc Sec. III-B): one facet of one layer, as (patches, C)
float32. Made by :func:`runtime.features.extractor.make_extractor`; apart from it so that a process that
describes with RootSIFT or ONNX never imports torch."""

from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from runtime.errors import ConfigError
from runtime.features.base import ExtractorConf, ForwardKind, Precision, resize_rgb
from runtime.features.forward import CompiledForward, Forward, select_forward
from runtime.features.frame import FrameExtractor
from runtime.features.vit import KNOWN_ARCHS, VisionTransformer

F32 = NDArray[np.float32]
U8 = NDArray[np.uint8]


def resolve_precision(precision: Precision) -> Precision:
    """The arithmetic a ViT runs in: ``AUTO`` is bf16 where oneDNN packs bf16 weights on this CPU (AVX-512
    BW/VL/DQ, AVX-NE-CONVERT, AMX: :func:`runtime.features.packed.packed_available`), else fp32. Measured on
    a 2-core AVX2-only EPYC, emulated bf16 ran 3-5x slower than fp32 (``bench/vpr.py --quick``)."""
    if precision is not Precision.AUTO:
        return precision
    from runtime.features.packed import packed_available

    return Precision.BF16 if packed_available(torch.bfloat16) else Precision.FP32


class ViTExtractor:
    """Facet ``conf.facet`` of block ``conf.layer`` of a DINO ViT, CLS dropped, as (patches, C) float32.

    ``forward`` is the network's runner; None picks it from ``conf`` (:func:`select_forward`). A one-image
    call takes the buffered frame path (:mod:`runtime.features.frame`) unless another thread holds it."""

    def __init__(
        self,
        conf: ExtractorConf,
        model: VisionTransformer,
        *,
        weights_sha256: str | None,
        forward: Forward | None = None,
    ) -> None:
        self.conf = conf
        self.model = model.eval()
        if not 0 <= conf.layer < model.arch.depth:
            raise ConfigError(
                "layer",
                f"{conf.layer} is not a block of this {model.arch.depth}-block ViT",
                hint=f"use 0..{model.arch.depth - 1} (0-indexed)",
            )
        self.model.set_stride(conf.stride)
        self.weights_sha256 = weights_sha256
        self.precision = resolve_precision(conf.precision)
        self._dtype = torch.bfloat16 if self.precision is Precision.BF16 else torch.float32
        # Cast once; blocks past the layer are never run, so drop them to save memory and load time.
        self.model.blocks = self.model.blocks[: conf.layer + 1]
        self.model.to(self._dtype)
        self._mean = torch.tensor(conf.mean, dtype=torch.float32).view(1, 3, 1, 1)
        self._std = torch.tensor(conf.std, dtype=torch.float32).view(1, 3, 1, 1)
        self._forward = forward if forward is not None else select_forward(self.model, conf)
        self._frame = FrameExtractor(self)
        self._frame_lock = threading.Lock()

    @property
    def dim(self) -> int:
        return self.model.arch.embed_dim

    @property
    def dtype(self) -> torch.dtype:
        """The model's (and its input's) dtype."""
        return self._dtype

    @property
    def grid_hw(self) -> tuple[int, int]:
        return self.model.grid_hw(*self.conf.input_hw)

    @property
    def identity(self) -> dict[str, Any]:
        a = self.model.arch
        return {
            "backend": self.conf.backend.value,
            "weights_sha256": self.weights_sha256,
            "arch": f"{a.release.value}:D{a.embed_dim}:p{a.patch_size}:H{a.num_heads}:{a.ffn.value}:r{a.num_registers}",
            "layer": self.conf.layer,
            "facet": self.conf.facet.value,
            "input_hw": list(self.conf.input_hw),
            "normalisation": {"mean": list(self.conf.mean), "std": list(self.conf.std)},
            "stride": self.model.stride,
            "precision": self.precision.value,
            "dim": self.dim,
        }

    @property
    def positions(self) -> NDArray[np.float64]:
        gh, gw = self.grid_hw
        p, st = self.model.arch.patch_size, self.model.stride
        ys, xs = np.meshgrid(np.arange(gh) * st + p / 2 - 0.5, np.arange(gw) * st + p / 2 - 0.5, indexing="ij")
        return np.stack([xs.ravel(), ys.ravel()], axis=1)

    @property
    def support_px(self) -> int:
        return self.model.arch.patch_size

    @property
    def forward_kind(self) -> ForwardKind:
        """Which forward runs the network (chosen when the extractor was made)."""
        return self._forward.kind

    @property
    def packed(self) -> bool:
        """Whether the network runs with packed weights (directly, or as the compiled path's fallback)."""
        f = self._forward
        return f.kind is ForwardKind.PACKED or (
            isinstance(f, CompiledForward) and f.fallback.kind is ForwardKind.PACKED
        )

    @property
    def compiled(self) -> bool:
        """Whether the one-image path runs compiled (False before the first frame or after a fallback)."""
        return isinstance(self._forward, CompiledForward) and self._forward.compiled

    def _tensor(self, images: Sequence[U8]) -> torch.Tensor:
        arr = np.stack([resize_rgb(im, self.conf.input_hw) for im in images])
        x = torch.from_numpy(arr).permute(0, 3, 1, 2).float().div_(255.0)
        return ((x - self._mean) / self._std).to(self._dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The facet of a normalised input batch (call under ``torch.inference_mode``)."""
        return self._forward(x)

    def extract_batch(self, images: Sequence[U8]) -> list[F32]:
        if len(images) == 1 and self._frame_lock.acquire(blocking=False):
            # The onboard per-keyframe query: preallocated input buffers, no per-frame input allocation;
            # a second thread meanwhile takes the allocating path below.
            try:
                return [self._frame(images[0])]
            finally:
                self._frame_lock.release()
        with torch.inference_mode():
            out = self._forward(self._tensor(images))
        arr = out.float().numpy()
        return [np.ascontiguousarray(a) for a in arr]

    def __call__(self, image: U8) -> F32:
        return self.extract_batch([image])[0]


def random_vit_extractor(conf: ExtractorConf, arch: str = "dino_vits8", seed: int = 0) -> ViTExtractor:
    """A ViT extractor with random weights (speed benchmarks and tests: speed does not depend on values)."""
    torch.manual_seed(seed)
    model = VisionTransformer(KNOWN_ARCHS[arch])
    for p in model.parameters():
        torch.nn.init.normal_(p, std=0.02)
    return ViTExtractor(conf, model, weights_sha256=f"random-seed{seed}")


__all__ = ["KNOWN_ARCHS", "ViTExtractor", "random_vit_extractor", "resolve_precision"]
