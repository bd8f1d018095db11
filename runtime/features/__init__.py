"""Dense local features for visual place recognition: DINO / DINOv2 ViT facets and weights-free RootSIFT.

Use :func:`make_extractor` with an :class:`ExtractorConf` (presets live in :mod:`runtime.vpr.conf`).
Modules, bottom up: ``base`` (configuration, protocol, identity; no torch), ``vit`` (the network),
``packed`` and ``forward`` (how it runs), ``frame`` (the buffered one-image input), ``extractor`` (the
extractors and :func:`make_extractor`), ``onnx_backend``, ``fast`` (one model per process, int8),
``weights`` (the checkpoint registry), ``tuning`` (process settings, for entry points only).

Names are loaded on first use, so importing a torch-free submodule (``weights``, ``tuning``, ``base``)
does not load torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from runtime.features.base import Backend, Extractor, ExtractorConf, Facet, ForwardKind, Precision, check_identity
    from runtime.features.extractor import RootSiftExtractor, ViTExtractor, make_extractor, random_vit_extractor
    from runtime.features.vit import KNOWN_ARCHS, Release, VisionTransformer, ViTArch, load_vit

_WHERE = {
    "Backend": "base",
    "Extractor": "base",
    "ExtractorConf": "base",
    "Facet": "base",
    "ForwardKind": "base",
    "Precision": "base",
    "check_identity": "base",
    "RootSiftExtractor": "extractor",
    "ViTExtractor": "extractor",
    "make_extractor": "extractor",
    "random_vit_extractor": "extractor",
    "KNOWN_ARCHS": "vit",
    "Release": "vit",
    "VisionTransformer": "vit",
    "ViTArch": "vit",
    "load_vit": "vit",
}


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)


__all__ = [
    "Backend",
    "Extractor",
    "ExtractorConf",
    "Facet",
    "ForwardKind",
    "KNOWN_ARCHS",
    "Precision",
    "Release",
    "RootSiftExtractor",
    "ViTArch",
    "ViTExtractor",
    "VisionTransformer",
    "check_identity",
    "load_vit",
    "make_extractor",
    "random_vit_extractor",
]
