"""How a ViT extractor runs its network: one :class:`Forward` per extractor, chosen once by
:func:`select_forward` when the extractor is made.

A forward maps a normalised input batch (B, 3, H, W) of the model's dtype to the facet (B, patches, C);
call it under ``torch.inference_mode``. The choice, in order:

* :attr:`ForwardKind.COMPILED` when ``conf.compile``: ``torch.compile`` (inductor, frozen weights) of the
  one-image batch, the onboard per-keyframe query. Batches of other sizes would each recompile, so they
  take the fallback below; so does every batch once compiling failed (no C++ compiler on the board), with
  one warning.
* :attr:`ForwardKind.PACKED` when ``conf.packed``, the weights are plain ``nn.Linear`` (a dynamically
  quantised copy has none) and this torch can pack weights of the model's dtype on this CPU
  (:func:`runtime.features.packed.packed_available`).
* :attr:`ForwardKind.EAGER` otherwise: :meth:`runtime.features.vit.VisionTransformer.facet`.

The ONNX backend (:class:`~runtime.features.onnx_backend.OnnxExtractor`) has no torch model and is its own
extractor; :func:`runtime.features.extractor.make_extractor` makes it when given an exported model.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Protocol

import torch

from runtime.features.base import ExtractorConf, Facet, ForwardKind
from runtime.features.vit import VisionTransformer

log = logging.getLogger(__name__)


class Forward(Protocol):
    """A normalised input batch -> the facet; see the module docstring."""

    kind: ForwardKind

    def __call__(self, x: torch.Tensor) -> torch.Tensor: ...


class EagerForward:
    """The plain torch model."""

    kind = ForwardKind.EAGER

    def __init__(self, model: VisionTransformer, layer: int, facet: Facet) -> None:
        self.model, self.layer, self.facet = model, layer, facet

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return self.model.facet(x, self.layer, self.facet)


class CompiledForward:
    """``torch.compile`` of ``eager`` for one-image batches (compiled on the first one); ``fallback`` runs
    every other batch, and every batch after a compiler failure."""

    kind = ForwardKind.COMPILED

    def __init__(self, eager: EagerForward, fallback: Forward) -> None:
        self._eager = eager
        self.fallback = fallback
        self._fn: Callable[[torch.Tensor], torch.Tensor] | None = None
        self.failed = False

    @property
    def compiled(self) -> bool:
        """Whether the one-image path runs compiled (False before the first frame or after a failure)."""
        return self._fn is not None and not self.failed

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[0] != 1 or self.failed:
            return self.fallback(x)
        if self._fn is None:
            self._fn = torch.compile(self._eager.__call__, dynamic=False, options={"freezing": True})
        try:
            return self._fn(x)
        except Exception as exc:  # noqa: BLE001 - any compiler failure leaves the fallback, which works
            self.failed = True
            log.warning("torch.compile of the extractor failed (%s: %s); running it eagerly",
                        type(exc).__name__, str(exc).splitlines()[0] if str(exc) else "")
            return self.fallback(x)


def select_forward(model: VisionTransformer, conf: ExtractorConf) -> Forward:
    """The forward ``conf`` asks for and this machine runs (module docstring); ``model`` already holds its
    final dtype and blocks."""
    from runtime.features.packed import PackedViT, packed_available

    eager = EagerForward(model, conf.layer, conf.facet)
    linears = [m for m in model.modules() if "Linear" in type(m).__name__]
    plain = all(type(m) is torch.nn.Linear for m in linears)
    dtype = next(model.parameters()).dtype
    base: Forward = eager
    if conf.packed and plain and packed_available(dtype):
        base = PackedViT(model, conf.layer, conf.facet)
    if conf.compile:
        return CompiledForward(eager, base)
    return base


__all__ = ["CompiledForward", "EagerForward", "Forward", "select_forward"]
