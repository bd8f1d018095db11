"""What every extractor shares, without torch: the configuration, the :class:`Extractor` protocol, the
identity check, and the image resize every backend applies first.

An extractor maps an image (HxWx3 uint8 RGB) to (patches x channels) float32. Its :attr:`Extractor.identity`
holds the settings that change what the features mean. A map pack records it; descriptors of a query are
only comparable with the pack's when the identities agree (:func:`check_identity` raises
:class:`~runtime.errors.ExtractorMismatchError` otherwise).
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from runtime.errors import ConfigError, ExtractorMismatchError

F32 = NDArray[np.float32]
U8 = NDArray[np.uint8]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class Backend(enum.Enum):
    """Which features: a DINO generation, or the weights-free RootSIFT."""

    ROOTSIFT = "rootsift"
    DINO_V1 = "dino-v1"
    DINO_V2 = "dinov2"


class SiftImpl(enum.Enum):
    """Which implementation computes dense RootSIFT: close, but not the same descriptors (a pack records its
    own in the extractor identity's ``arch``)."""

    OPENCV = "opencv"  # cv2.SIFT.compute on grid keypoints
    DENSE = "dense"  # the whole grid at once (runtime.features.dsift): a sixth of the CPU


class Precision(enum.Enum):
    FP32 = "fp32"
    BF16 = "bf16"
    # bf16 where this CPU runs oneDNN's bf16 kernels, else fp32 (runtime.features.extractor.resolve_precision):
    # emulated bf16 ran 3-5x slower than fp32 on an AVX2-only CPU
    AUTO = "auto"


class Facet(enum.Enum):
    """Which output of block L of the ViT (AnyLoc's facets; :mod:`runtime.features.vit`)."""

    QUERY = "query"
    KEY = "key"
    VALUE = "value"
    TOKEN = "token"


class ForwardKind(enum.Enum):
    """How a ViT extractor runs its network; chosen once, when the extractor is made (same features up to
    rounding, so not part of the identity)."""

    EAGER = "eager"  # the plain torch model (runtime.features.vit)
    PACKED = "packed"  # oneDNN pre-packed weights with fused epilogues (runtime.features.packed)
    COMPILED = "compiled"  # torch.compile of the one-image path (runtime.features.forward)
    ONNX = "onnx"  # an exported model run by onnxruntime (runtime.features.onnx_backend)


@dataclass(frozen=True)
class ExtractorConf:
    """What to extract. ``input_hw`` is the (height, width) every image is resized to before extraction."""

    backend: Backend = Backend.ROOTSIFT
    weights: str | None = None  # registered name (``mapbuild weights add``) or a checkpoint path
    arch: str | None = None  # a name in KNOWN_ARCHS; None reads the architecture off the checkpoint
    layer: int = 9  # 0-indexed block
    facet: Facet = Facet.KEY
    input_hw: tuple[int, int] = (128, 128)
    stride: int | None = None  # patch stride override; None = patch size
    precision: Precision = Precision.FP32
    # torch intra-op threads, applied by the entry point (runtime.features.tuning.tune_process), never by the
    # extractor: thread counts belong to the process. None leaves torch's setting.
    threads: int | None = None
    # oneDNN pre-packed weights with fused bias/GELU/residual epilogues (runtime.features.packed); off only
    # to save the second copy of the linear weights on a board short of memory. Same features up to rounding.
    packed: bool = True
    # torch.compile (inductor, frozen weights) of the one-image path instead of the packed model: on a
    # 2-core CPU it measures within a few percent of the packed path (bench/vpr.py), compiles on the first
    # frame (tens of seconds; cached on disk by torch) and falls back, with a warning, where it cannot (no
    # C++ compiler on the board).
    compile: bool = False
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    sift_step: int = 8  # grid step of dense RootSIFT, pixels of the resized image
    sift_sizes: tuple[float, ...] = (
        12.0,
    )  # OpenCV keypoint sizes; the descriptor window is 6x this (one descriptor per size and grid point)
    # OpenCV here, so that a pack described before this setting existed resolves to its own extractor; the
    # presets (runtime.vpr.conf.PRESETS) choose DENSE
    sift_impl: SiftImpl = SiftImpl.OPENCV


# Keys of the identity that must agree between a pack and a query (precision and threads may differ:
# bf16 features are the fp32 ones up to rounding).
IDENTITY_KEYS = ("backend", "weights_sha256", "arch", "layer", "facet", "input_hw", "normalisation", "stride")


class Extractor(Protocol):
    """The one interface every extractor implements (RootSIFT, the torch ViT, its ONNX export)."""

    conf: ExtractorConf

    @property
    def dim(self) -> int: ...

    @property
    def identity(self) -> dict[str, Any]: ...

    @property
    def positions(self) -> NDArray[np.float64]:
        """(N, 2) pixel (x, y) centres of the features in the ``input_hw`` image, in output order."""
        ...

    @property
    def support_px(self) -> int:
        """Side of the square of input pixels a feature describes (for masking invalid areas)."""
        ...

    def __call__(self, image: U8) -> F32: ...

    def extract_batch(self, images: Sequence[U8]) -> list[F32]: ...


def resize_rgb(image: U8, hw: tuple[int, int]) -> U8:
    """``image`` (HxWx3 or HxWx4) as a contiguous HxWx3 array of size ``hw``: area averaging when it
    shrinks, bilinear when it grows."""
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise ConfigError("image", f"expected an HxWx3 RGB array, got shape {image.shape}")
    image = image[..., :3]
    h, w = hw
    if image.shape[:2] == (h, w):
        return np.ascontiguousarray(image)
    shrink = image.shape[0] > h or image.shape[1] > w
    return np.asarray(cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR), np.uint8)


def check_identity(pack_identity: dict[str, Any], query_identity: dict[str, Any], *, where: str = "pack") -> None:
    """Raise :class:`ExtractorMismatchError` naming every setting that differs."""
    diffs = [
        f"{k}: {where} {pack_identity.get(k)!r} vs query {query_identity.get(k)!r}"
        for k in IDENTITY_KEYS + ("sizes",)
        if _norm(pack_identity.get(k)) != _norm(query_identity.get(k))
    ]
    if diffs:
        raise ExtractorMismatchError(
            "query extractor differs from the one that described the map: " + "; ".join(diffs),
            hint="describe queries with the pack's own extractor (Retriever.from_pack) or rebuild the pack",
        )


def _norm(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return [_norm(x) for x in v]
    if isinstance(v, dict):
        return {k: _norm(x) for k, x in v.items()}
    return v


__all__ = [
    "SiftImpl",
    "IDENTITY_KEYS",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "Backend",
    "Extractor",
    "ExtractorConf",
    "Facet",
    "ForwardKind",
    "Precision",
    "check_identity",
    "resize_rgb",
]
