"""The one-frame-at-a-time input path of a ViT extractor: resize into a preallocated uint8 buffer
(``cv2.resize(dst=...)``), convert and normalise in place into a preallocated input tensor of the model's
dtype, run the extractor's forward. No per-frame input allocation; same features as a batch of one image
through the allocating path (tested)."""

from __future__ import annotations

from typing import Any, Protocol

import cv2
import numpy as np
import torch
from numpy.typing import NDArray

from runtime.errors import ConfigError
from runtime.features.base import ExtractorConf

F32 = NDArray[np.float32]
U8 = NDArray[np.uint8]


class _Runs(Protocol):
    """What the frame path needs of a ViT extractor."""

    conf: ExtractorConf

    @property
    def dtype(self) -> torch.dtype: ...

    @property
    def identity(self) -> dict[str, Any]: ...

    def forward(self, x: torch.Tensor) -> torch.Tensor: ...


class FrameExtractor:
    """One-frame-at-a-time ViT features with preallocated input buffers (see the module docstring)."""

    def __init__(self, extractor: _Runs) -> None:
        self.extractor = extractor
        h, w = extractor.conf.input_hw
        self._hw = (h, w)
        self._u8 = np.empty((h, w, 3), np.uint8)
        self._x = torch.empty((1, 3, h, w), dtype=torch.float32)
        dtype = extractor.dtype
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
        with torch.inference_mode():
            out = self.extractor.forward(self._in)
        return np.ascontiguousarray(out[0].float().numpy())


__all__ = ["FrameExtractor"]
