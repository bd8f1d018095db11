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

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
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
    SiftImpl,
    check_identity,
    resize_rgb,
)
from runtime.features.dsift import dense_rootsift

F32 = NDArray[np.float32]
U8 = NDArray[np.uint8]
DENSE_ARCH = "dense-sift-1"  # runtime.features.dsift: bump when its descriptors change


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
        self._dense = conf.sift_impl is SiftImpl.DENSE
        self._grid = ys.astype(np.int64), xs.astype(np.int64)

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
            "arch": DENSE_ARCH if self._dense else f"opencv-sift-{cv2.__version__.split('.')[0]}",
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
        if self._dense:  # the keypoints' order: size-major, then row-major, as self._kps
            return np.concatenate([dense_rootsift(grey, *self._grid, s) for s in self.conf.sift_sizes])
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
    from runtime.features.vit import load_vit
    from runtime.features.vit_extractor import ViTExtractor

    path, sha = resolve_weights(conf.weights)
    model = load_vit(path, arch=conf.arch)
    want = "dinov2" if conf.backend is Backend.DINO_V2 else "dino-v1"
    if model.arch.release.value != want:
        raise ConfigError(
            "backend",
            f"checkpoint {conf.weights} is a {model.arch.release.value} model, but the backend is {conf.backend.value}",
        )
    return ViTExtractor(conf, model, weights_sha256=sha)


def __getattr__(name: str) -> Any:
    # the torch extractor loads on first use, so that a RootSIFT or ONNX process never imports torch
    if name in ("ViTExtractor", "random_vit_extractor", "resolve_precision", "KNOWN_ARCHS"):
        from runtime.features import vit_extractor

        return getattr(vit_extractor, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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
    "check_identity",
    "make_extractor",
]
