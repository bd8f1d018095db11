"""Dense local feature extractors: image (HxWx3 uint8 RGB) -> (patches x channels) float32.

Two backends behind one interface (:class:`Extractor`):

* :class:`ViTExtractor` - one facet of one layer of a DINO / DINOv2 ViT (AnyLoc; FoundLoc Sec. III-B).
* :class:`RootSiftExtractor` - dense RootSIFT (Arandjelovic & Zisserman 2012) on a regular grid with OpenCV,
  the weights-free default so the product works with nothing downloaded. It is much weaker across
  season/style changes than DINO features (it is a gradient histogram, not a learned descriptor), see README.

Every extractor has an :attr:`identity`: the settings that change what the features mean. A map pack
records it; descriptors of a query are only comparable with the pack's when the identities agree
(:func:`check_identity` raises :class:`~runtime.errors.ExtractorMismatchError` otherwise).
"""

from __future__ import annotations

import enum
import logging
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numpy as np
import torch
from numpy.typing import NDArray

from runtime.errors import ConfigError, ExtractorMismatchError
from runtime.features.vit import KNOWN_ARCHS, Facet, VisionTransformer, load_vit

F32 = NDArray[np.float32]
U8 = NDArray[np.uint8]

log = logging.getLogger(__name__)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class Backend(enum.Enum):
    ROOTSIFT = "rootsift"
    DINO_V1 = "dino-v1"
    DINO_V2 = "dinov2"


class Precision(enum.Enum):
    FP32 = "fp32"
    BF16 = "bf16"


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
    threads: int | None = None  # torch intra-op threads; None leaves torch's setting
    # oneDNN pre-packed weights with fused bias/GELU/residual epilogues (runtime.features.packed); off only
    # to save the second copy of the linear weights on a board short of memory. Same features up to rounding.
    packed: bool = True
    # torch.compile (inductor, frozen weights) of the one-image path instead of the packed model: on this
    # project's 2-core CPU it measures within a few percent of the packed path (bench/vpr.py), compiles on the
    # first frame (tens of seconds; cached on disk by torch) and falls back, with a warning, where it cannot
    # (no C++ compiler on the board).
    compile: bool = False
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    sift_step: int = 8  # grid step of dense RootSIFT, pixels of the resized image
    sift_sizes: tuple[float, ...] = (
        12.0,
    )  # OpenCV keypoint sizes; the descriptor window is 6x this (one descriptor per size and grid point)


# Keys of the identity that must agree between a pack and a query (precision and threads may differ:
# bf16 features are the fp32 ones up to rounding).
IDENTITY_KEYS = ("backend", "weights_sha256", "arch", "layer", "facet", "input_hw", "normalisation", "stride")


class Extractor(Protocol):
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


def _resize(image: U8, hw: tuple[int, int]) -> U8:
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise ConfigError("image", f"expected an HxWx3 RGB array, got shape {image.shape}")
    image = image[..., :3]
    h, w = hw
    if image.shape[:2] == (h, w):
        return np.ascontiguousarray(image)
    shrink = image.shape[0] > h or image.shape[1] > w
    return np.asarray(cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR), np.uint8)


class ViTExtractor:
    """Facet ``conf.facet`` of block ``conf.layer`` of a DINO ViT, CLS dropped, as (patches, C) float32."""

    def __init__(self, conf: ExtractorConf, model: VisionTransformer, *, weights_sha256: str | None) -> None:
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
        if conf.threads:
            torch.set_num_threads(conf.threads)
        from runtime.features.fast import retain_freed_memory

        retain_freed_memory()  # no fresh zeroed pages for every activation of every frame (see there)
        self._dtype = torch.bfloat16 if conf.precision is Precision.BF16 else torch.float32
        # Cast once; blocks past the layer are never run, so drop them to save memory and load time.
        self.model.blocks = self.model.blocks[: conf.layer + 1]
        self.model.to(self._dtype)
        self._mean = torch.tensor(conf.mean, dtype=torch.float32).view(1, 3, 1, 1)
        self._std = torch.tensor(conf.std, dtype=torch.float32).view(1, 3, 1, 1)
        self._compiled: Callable[[torch.Tensor], torch.Tensor] | None = None
        self._compile_failed = False
        self._frame: Any = None  # runtime.features.fast.FrameExtractor, made on the first one-image call
        self._frame_lock = threading.Lock()
        self._packed: Callable[[torch.Tensor], torch.Tensor] | None = None
        self._packed_tried = False
        self._packed_lock = threading.Lock()

    @property
    def dim(self) -> int:
        return self.model.arch.embed_dim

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
            "precision": self.conf.precision.value,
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

    def _tensor(self, images: Sequence[U8]) -> torch.Tensor:
        arr = np.stack([_resize(im, self.conf.input_hw) for im in images])
        x = torch.from_numpy(arr).permute(0, 3, 1, 2).float().div_(255.0)
        return ((x - self._mean) / self._std).to(self._dtype)

    def _facet(self, x: torch.Tensor) -> torch.Tensor:
        return self.model.facet(x, self.conf.layer, self.conf.facet)

    def _packed_model(self) -> Callable[[torch.Tensor], torch.Tensor] | None:
        """The packed inference copy (built on first use), or None where it does not apply."""
        if not self._packed_tried:
            with self._packed_lock:
                if not self._packed_tried:
                    from runtime.features.packed import PackedViT, packed_available

                    # A quantised copy (int8_extractor) has no plain Linear weights to pack.
                    linears = [m for m in self.model.modules() if "Linear" in type(m).__name__]
                    plain = all(type(m) is torch.nn.Linear for m in linears)
                    if self.conf.packed and plain and packed_available(self._dtype):
                        self._packed = PackedViT(self.model, self.conf.layer, self.conf.facet)
                    self._packed_tried = True
        return self._packed

    @property
    def packed(self) -> bool:
        """Whether the extractor runs the packed model (False before the first image or where unavailable)."""
        return self._packed is not None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The facet of a normalised input batch (call under ``torch.inference_mode``). One-image batches
        take the compiled path when ``conf.compile`` (batches of other sizes would each recompile); otherwise
        the packed model (``conf.packed``, where this torch has the oneDNN ops), else the plain one."""
        if self.conf.compile and x.shape[0] == 1 and not self._compile_failed:
            if self._compiled is None:
                self._compiled = torch.compile(self._facet, dynamic=False, options={"freezing": True})
            try:
                return self._compiled(x)
            except Exception as exc:  # noqa: BLE001 - any compiler failure leaves the eager model, which works
                self._compile_failed = True
                log.warning("torch.compile of the extractor failed (%s: %s); running it eagerly",
                            type(exc).__name__, str(exc).splitlines()[0] if str(exc) else "")
        packed = self._packed_model()
        if packed is not None:
            return packed(x)
        return self._facet(x)

    @property
    def compiled(self) -> bool:
        """Whether the one-image path runs compiled (False before the first frame or after a fallback)."""
        return self._compiled is not None and not self._compile_failed

    def extract_batch(self, images: Sequence[U8]) -> list[F32]:
        if len(images) == 1 and self._frame_lock.acquire(blocking=False):
            # The onboard per-keyframe query: preallocated input buffers (runtime.features.fast), no per-frame
            # input allocation; a second thread meanwhile takes the allocating path below.
            try:
                if self._frame is None:
                    from runtime.features.fast import FrameExtractor

                    self._frame = FrameExtractor(self)
                return [self._frame(images[0])]
            finally:
                self._frame_lock.release()
        with torch.inference_mode():
            out = self.forward(self._tensor(images))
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
        grey = cv2.cvtColor(_resize(image, self.conf.input_hw), cv2.COLOR_RGB2GRAY)
        kps, desc = self._sift.compute(grey, self._kps)
        if desc is None or len(kps) != len(self._kps):  # positions must stay aligned with rows
            raise ConfigError("sift_sizes", f"OpenCV kept {len(kps)} of {len(self._kps)} grid keypoints")
        d = np.asarray(desc, dtype=np.float32)
        d /= np.maximum(d.sum(axis=1, keepdims=True), 1e-12)  # L1 then sqrt = Hellinger kernel
        return np.sqrt(d, out=d)

    def extract_batch(self, images: Sequence[U8]) -> list[F32]:
        return [self(im) for im in images]


def make_extractor(conf: ExtractorConf) -> Extractor:
    """Build the extractor ``conf`` describes, loading (strictly) and hashing its checkpoint."""
    if conf.backend is Backend.ROOTSIFT:
        return RootSiftExtractor(conf)
    from runtime.features.weights import resolve_weights

    if not conf.weights:
        raise ConfigError(
            "weights",
            f"backend {conf.backend.value} needs a checkpoint",
            hint="`mapbuild weights add NAME PATH` then pass --weights NAME",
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
