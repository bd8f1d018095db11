"""Extractors for a small board: one model load per process, an int8 copy, and the fidelity measure.

* :func:`shared_extractor` loads a model once per process and hands the same extractor to every caller
  (the retriever, the registration stage, a bench), keyed by the extractor's configuration.
* :func:`int8_extractor`: dynamic int8 quantisation of the ViT's linear layers (``torch.ao``), for boards
  without bf16 units. bench/scale.py measures its fidelity; use it only where that measures >= 0.99.
* :func:`cosine_fidelity`: how close two extractors' features are, row by row.

The per-frame buffered input path is :mod:`runtime.features.frame`; process settings (threads, allocator)
are :mod:`runtime.features.tuning`.
"""

from __future__ import annotations

import copy
import json
import threading

import numpy as np
import torch
from numpy.typing import NDArray

from runtime.config import to_dict
from runtime.errors import ConfigError
from runtime.features.base import Extractor, ExtractorConf, Precision
from runtime.features.extractor import ViTExtractor, make_extractor

F32 = NDArray[np.float32]
U8 = NDArray[np.uint8]


_lock = threading.Lock()
_shared: dict[str, Extractor] = {}


def shared_extractor(conf: ExtractorConf) -> Extractor:
    """The process's extractor for ``conf`` (loaded, and its checkpoint hashed, on first use only)."""
    key = json.dumps(to_dict(conf), sort_keys=True)
    with _lock:
        ex = _shared.get(key)
        if ex is None:
            ex = make_extractor(conf)
            _shared[key] = ex
    return ex


def int8_extractor(extractor: ViTExtractor) -> ViTExtractor:
    """A copy of an fp32 ViT extractor with its linear layers dynamically quantised to int8."""
    if extractor.precision is not Precision.FP32:
        raise ConfigError("precision", "int8 quantisation starts from the fp32 model")
    from torch.ao.quantization import default_dynamic_qconfig, quantize_dynamic

    # The facet reads the last block's qkv weights directly (only its key/query/value slice runs), so that
    # layer stays fp32; every other linear layer is quantised.
    keep = f"blocks.{extractor.conf.layer}.attn.qkv"
    spec = {
        name: default_dynamic_qconfig
        for name, m in extractor.model.named_modules()
        if isinstance(m, torch.nn.Linear) and name != keep
    }
    model = quantize_dynamic(copy.deepcopy(extractor.model), spec, dtype=torch.qint8)
    return ViTExtractor(extractor.conf, model, weights_sha256=extractor.weights_sha256)


def cosine_fidelity(a: NDArray[np.floating], b: NDArray[np.floating]) -> tuple[float, float]:
    """(mean, min) cosine similarity between matching rows of two feature arrays."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    c = (a * b).sum(axis=-1) / np.maximum(np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1), 1e-12)
    return float(c.mean()), float(c.min())


__all__ = ["cosine_fidelity", "int8_extractor", "shared_extractor"]
