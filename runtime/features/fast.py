"""The onboard extractor loop: thread settings for a small board, one model load per process, and a
per-frame path that reuses its input buffers.

* :func:`configure_threads` sets torch's intra-op threads to the cores this process may use (2 on the
  target boards; ``sched_getaffinity`` honours a cgroup/taskset limit) and one inter-op thread (the loop
  runs one frame at a time; inter-op parallelism only adds contention with the VIO thread).
* :func:`shared_extractor` loads a model once per process and hands the same extractor to every caller
  (the retriever, the registration stage, a bench), keyed by the extractor's configuration.
* :class:`FrameExtractor` wraps a :class:`~runtime.features.extractor.ViTExtractor` for one frame at a
  time: resize into a preallocated uint8 buffer (``cv2.resize(dst=...)``), convert and normalise in place
  into a preallocated input tensor of the model's dtype, run the facet. Same features as the wrapped
  extractor's ``__call__`` (tested).
* :func:`retain_freed_memory` keeps the activations' freed memory in the process (glibc), so a frame does not
  fault in and zero fresh pages for every activation (torch's CPU tensors are plain ``malloc`` blocks).
* :func:`int8_extractor`: dynamic int8 quantisation of the ViT's linear layers (``torch.ao``), for boards
  without bf16 units. bench/scale.py measures its fidelity; use it only where that measures >= 0.99.
"""

from __future__ import annotations

import contextlib
import copy
import ctypes
import ctypes.util
import json
import os
import threading
from typing import Any

import cv2
import numpy as np
import torch
from numpy.typing import NDArray

from runtime.config import to_dict
from runtime.errors import ConfigError
from runtime.features.extractor import Extractor, ExtractorConf, Precision, ViTExtractor, make_extractor

F32 = NDArray[np.float32]
U8 = NDArray[np.uint8]


def available_cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def configure_threads(n_threads: int | None = None) -> int:
    """Set torch to ``n_threads`` intra-op threads (default: the cores available) and one inter-op thread;
    returns the intra-op count. Safe to call more than once."""
    n = int(n_threads or available_cores())
    if n < 1:
        raise ConfigError("threads", f"must be >= 1, got {n}")
    torch.set_num_threads(n)
    with contextlib.suppress(RuntimeError):  # already set, or parallel work already ran: keep what is there
        torch.set_num_interop_threads(1)
    return n


# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_retained: bool | None = None


def retain_freed_memory(max_block_bytes: int = 32 << 20) -> bool:
    """Serve blocks up to ``max_block_bytes`` from the heap and never trim it (glibc ``mallopt``), once per
    process; returns whether that is in force (False where the C library is not glibc).

    Why: torch allocates every CPU activation with ``malloc`` and frees it after the next op. glibc maps
    blocks over its mmap threshold (128 kB at start, then the largest block freed so far) straight from the
    kernel and trims the heap's top when 128 kB or more of it is free, so one frame of the ViT-S/8 extractor
    (224x298, bf16) took 1839 minor page faults on 2 threads (4255-5091 on one), each a fresh page the kernel
    zero-fills: 7-20 MB per frame. With both thresholds raised the pages stay mapped and are reused: 0-78
    faults per frame, +3.8 +- 1.3 % frame rate (10 alternating runs). The cost is memory the process keeps at
    its peak instead of returning it, which is what a real-time loop wants."""
    global _retained
    if _retained is None:
        _retained = False
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            mallopt = libc.mallopt
        except (OSError, AttributeError):  # not glibc (macOS, musl without mallopt): leave the allocator alone
            return False
        mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
        _retained = bool(mallopt(_M_MMAP_THRESHOLD, max_block_bytes)
                         and mallopt(_M_TRIM_THRESHOLD, 2 * max_block_bytes))
    return _retained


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


class FrameExtractor:
    """One-frame-at-a-time ViT features with preallocated input buffers (see the module docstring)."""

    def __init__(self, extractor: ViTExtractor) -> None:
        self.extractor = extractor
        h, w = extractor.conf.input_hw
        self._hw = (h, w)
        self._u8 = np.empty((h, w, 3), np.uint8)
        self._x = torch.empty((1, 3, h, w), dtype=torch.float32)
        dtype = next(extractor.model.parameters()).dtype
        self._in = self._x if dtype == torch.float32 else torch.empty((1, 3, h, w), dtype=dtype)
        std = torch.tensor(extractor.conf.std, dtype=torch.float32).view(1, 3, 1, 1)
        mean = torch.tensor(extractor.conf.mean, dtype=torch.float32).view(1, 3, 1, 1)
        self._scale = 1.0 / (255.0 * std)  # (x/255 - mean)/std == x*scale + bias
        self._bias = -mean / std
        self._u8_t = torch.from_numpy(self._u8).permute(2, 0, 1).unsqueeze(0)  # a view: no copy per frame

    @property
    def identity(self) -> dict[str, Any]:
        return self.extractor.identity

    def _load(self, image: U8) -> None:
        if image.ndim != 3 or image.shape[2] not in (3, 4):
            raise ConfigError("image", f"expected an HxWx3 RGB array, got shape {image.shape}")
        rgb = image[..., :3]
        h, w = self._hw
        if rgb.shape[:2] == (h, w):
            np.copyto(self._u8, rgb)
        else:
            shrink = rgb.shape[0] > h or rgb.shape[1] > w
            cv2.resize(
                np.ascontiguousarray(rgb),
                (w, h),
                dst=self._u8,
                interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR,
            )
        self._x.copy_(self._u8_t)
        self._x.mul_(self._scale).add_(self._bias)
        if self._in is not self._x:
            self._in.copy_(self._x)

    def __call__(self, image: U8) -> F32:
        self._load(image)
        ex = self.extractor
        with torch.inference_mode():
            out = ex.forward(self._in)
        return np.ascontiguousarray(out[0].float().numpy())


def int8_extractor(extractor: ViTExtractor) -> ViTExtractor:
    """A copy of an fp32 ViT extractor with its linear layers dynamically quantised to int8."""
    if extractor.conf.precision is not Precision.FP32:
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


__all__ = [
    "FrameExtractor",
    "available_cores",
    "configure_threads",
    "cosine_fidelity",
    "int8_extractor",
    "retain_freed_memory",
    "shared_extractor",
]
