"""Dense local feature extractors: image (HxWx3 uint8 RGB) -> (patches x channels) float32.

Three implementations of one interface (:class:`~runtime.features.base.Extractor`), made by
:func:`make_extractor`:

* :class:`ViTExtractor` - one facet of one layer of a DINO / DINOv2 ViT (AnyLoc; FoundLoc Sec. III-B),
  run by the forward :func:`~runtime.features.forward.select_forward` picks once (eager, packed, compiled).
* :class:`~runtime.features.onnx_backend.OnnxExtractor` - the same ViT exported to ONNX and run by
  onnxruntime, for boards where torch is too heavy (``make_extractor(conf, onnx_model=PATH)``).
* :class:`RootSiftExtractor` - dense RootSIFT (Arandjelovic & Zisserman 2012) on a regular grid with OpenCV,
  the weights-free default so the product works with nothing downloaded. It is much weaker across
  season/style changes than DINO features (it is a gradient histogram, not a learned descriptor; see
  docs/design/vpr.md).

Making an extractor changes nothing outside it: thread counts and the allocator are process settings,
applied by the entry points (:func:`runtime.features.tuning.tune_process`).
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from numpy.typing import NDArray

from runtime.errors import ConfigError
from runtime.features.base import (
    IDENTITY_KEYS,
    IMAGENET_MEAN,
    IMAGENET_STD,
    Backend,
    Extractor,
    ExtractorConf,
    Facet,
    ForwardKind,
    Precision,
    check_identity,
    resize_rgb,
)
from runtime.features.forward import CompiledForward, Forward, select_forward
from runtime.features.frame import FrameExtractor
from runtime.features.vit import KNOWN_ARCHS, VisionTransformer, load_vit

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


class RootSiftExtractor:
    """Dense RootSIFT on a regular grid of the grey image resized to ``input_hw``; (points, 128) float32.

    Keypoints carry angle 0 (upright SIFT): queries are rotated north-up before description, and an
    upright descriptor keeps the orientation information that rotation invariance would throw away.
    """

    def __init__(self, conf: ExtractorConf) -> None:
        self.conf = conf
        h, w = conf.input_hw
        margin = int(np.ceil(max(conf.sift_sizes) / 2))
        ys = np.arange(margin, h - margin + 1, conf.sift_step, dtype=float)
        xs = np.arange(margin, w - margin + 1, conf.sift_step, dtype=float)
        if len(ys) == 0 or len(xs) == 0:
            raise ConfigError("sift_step", f"no grid point fits a {h}x{w} image with sizes {conf.sift_sizes}")
        self._kps = [cv2.KeyPoint(float(x), float(y), float(s), 0.0) for s in conf.sift_sizes for y in ys for x in xs]
        self._sift = cv2.SIFT_create()  # type: ignore[attr-defined]

    @property
    def dim(self) -> int:
        return 128

    @property
    def positions(self) -> NDArray[np.float64]:
        return np.array([k.pt for k in self._kps], dtype=float)

    @property
    def support_px(self) -> int:
        return int(round(3 * max(self.conf.sift_sizes)))  # the central half of the 6 x size window

    @property
    def identity(self) -> dict[str, Any]:
        return {
            "backend": self.conf.backend.value,
            "weights_sha256": None,
            "arch": f"opencv-sift-{cv2.__version__.split('.')[0]}",
            "layer": None,
            "facet": None,
            "input_hw": list(self.conf.input_hw),
            "normalisation": "rootsift-l1-sqrt",
            "stride": self.conf.sift_step,
            "sizes": list(self.conf.sift_sizes),
            "precision": "fp32",
            "dim": 128,
        }

    def __call__(self, image: U8) -> F32:
        grey = cv2.cvtColor(resize_rgb(image, self.conf.input_hw), cv2.COLOR_RGB2GRAY)
        kps, desc = self._sift.compute(grey, self._kps)
        if desc is None or len(kps) != len(self._kps):  # positions must stay aligned with rows
            raise ConfigError("sift_sizes", f"OpenCV kept {len(kps)} of {len(self._kps)} grid keypoints")
        d = np.asarray(desc, dtype=np.float32)
        d /= np.maximum(d.sum(axis=1, keepdims=True), 1e-12)  # L1 then sqrt = Hellinger kernel
        return np.sqrt(d, out=d)

    def extract_batch(self, images: Sequence[U8]) -> list[F32]:
        return [self(im) for im in images]


def make_extractor(conf: ExtractorConf, *, onnx_model: str | Path | None = None) -> Extractor:
    """Build the extractor ``conf`` describes, loading (strictly) and hashing its checkpoint; with
    ``onnx_model``, that ``mapbuild export-onnx`` model run by onnxruntime instead of the torch one."""
    if onnx_model is not None:
        from runtime.features.onnx_backend import OnnxExtractor

        return OnnxExtractor(onnx_model, threads=conf.threads)
    if conf.backend is Backend.ROOTSIFT:
        return RootSiftExtractor(conf)
    from runtime.features.weights import resolve_weights

    if not conf.weights:
        raise ConfigError(
            "weights",
            f"backend {conf.backend.value} needs a checkpoint",
            hint="register one with `mapbuild weights add NAME PATH` and name it in the configuration",
        )
    path, sha = resolve_weights(conf.weights)
    model = load_vit(path, arch=conf.arch)
    want = "dinov2" if conf.backend is Backend.DINO_V2 else "dino-v1"
    if model.arch.release.value != want:
        raise ConfigError(
            "backend",
            f"checkpoint {conf.weights} is a {model.arch.release.value} model, but the backend is {conf.backend.value}",
        )
    return ViTExtractor(conf, model, weights_sha256=sha)


def random_vit_extractor(conf: ExtractorConf, arch: str = "dino_vits8", seed: int = 0) -> ViTExtractor:
    """A ViT extractor with random weights (speed benchmarks and tests: speed does not depend on values)."""
    torch.manual_seed(seed)
    model = VisionTransformer(KNOWN_ARCHS[arch])
    for p in model.parameters():
        torch.nn.init.normal_(p, std=0.02)
    return ViTExtractor(conf, model, weights_sha256=f"random-seed{seed}")


__all__ = [
    "IDENTITY_KEYS",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "Backend",
    "Extractor",
    "ExtractorConf",
    "Facet",
    "ForwardKind",
    "Precision",
    "RootSiftExtractor",
    "ViTExtractor",
    "check_identity",
    "make_extractor",
    "random_vit_extractor",
]
