"""ONNX export of a ViT extractor and an onnxruntime backend, for boards where torch is too heavy.

``mapbuild export-onnx`` writes ``NAME.onnx``: the model from the normalised image tensor
``image`` (B, 3, H, W) float32 to the facet ``features`` (B, patches, C), for the extractor's fixed input
size (position embeddings are interpolated once, at export), with the extractor's identity and feature
positions stored in the model's metadata. :class:`OnnxExtractor` runs it with onnxruntime and implements
the :class:`~runtime.features.extractor.Extractor` protocol with the *same identity*, so
``Retriever.from_pack(pack, extractor=OnnxExtractor(path))`` accepts it for a pack described with the
torch model and refuses it for any other pack. Preprocessing (resize, ImageNet normalisation) is the
torch extractor's, in numpy: running an export needs neither torch nor the checkpoint. onnxruntime is
imported only when a model is opened (optional dependency).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from runtime.errors import ConfigError, ExtractorMismatchError, WeightsError
from runtime.features.base import ExtractorConf, ForwardKind, check_identity, resize_rgb

if TYPE_CHECKING:
    from runtime.features.vit_extractor import ViTExtractor

F32 = NDArray[np.float32]
U8 = NDArray[np.uint8]

META_KEY = "foundloc.extractor"


def export_onnx(extractor: ViTExtractor, out: Path, *, opset: int = 17) -> Path:
    """Write ``extractor`` (fp32; a bf16 extractor is exported in fp32) as an ONNX model at ``out``."""
    import torch

    conf = extractor.conf
    model = extractor.model.float().eval()

    class _Facet(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.vit = model

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.vit.facet(x, conf.layer, conf.facet)

    h, w = conf.input_hw
    dummy = torch.zeros((1, 3, h, w), dtype=torch.float32)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with torch.inference_mode():
        torch.onnx.export(
            _Facet().eval(),
            (dummy,),
            str(out),
            dynamo=False,  # the TorchScript exporter: ~7x faster to export this graph, same result
            input_names=["image"],
            output_names=["features"],
            dynamic_axes={"image": {0: "batch"}, "features": {0: "batch"}},
            opset_version=opset,
        )
    import onnx

    m = onnx.load(str(out))
    meta = {
        "identity": extractor.identity,
        "conf": {"input_hw": list(conf.input_hw), "mean": list(conf.mean), "std": list(conf.std)},
        "positions": extractor.positions.tolist(),
        "support_px": extractor.support_px,
        "dim": extractor.dim,
    }
    entry = m.metadata_props.add()
    entry.key, entry.value = META_KEY, json.dumps(meta)
    onnx.save(m, str(out))
    return out


class OnnxExtractor:
    """The exported facet run by onnxruntime (CPU), with the torch extractor's identity."""

    def __init__(self, path: str | Path, *, threads: int | None = None) -> None:
        try:
            import onnxruntime as ort
        except ImportError:
            raise ConfigError("backend", "the ONNX backend needs onnxruntime", hint="pip install onnxruntime") from None
        path = Path(path)
        if not path.is_file():
            raise WeightsError(f"{path}: no such ONNX model", hint="write one with `mapbuild export-onnx`")
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
        try:
            self._session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types
            raise WeightsError(f"{path}: not a loadable ONNX model ({exc})") from None
        meta = self._session.get_modelmeta().custom_metadata_map.get(META_KEY)
        if not meta:
            raise WeightsError(f"{path}: not a FoundLoc extractor export", hint="write it with `mapbuild export-onnx`")
        m = json.loads(meta)
        self._identity: dict[str, Any] = m["identity"]
        c = m["conf"]
        self.conf = ExtractorConf(input_hw=(int(c["input_hw"][0]), int(c["input_hw"][1])))
        self._mean = np.asarray(c["mean"], np.float32).reshape(1, 3, 1, 1)
        self._std = np.asarray(c["std"], np.float32).reshape(1, 3, 1, 1)
        self._positions = np.asarray(m["positions"], np.float64)
        self._support = int(m["support_px"])
        self._dim = int(m["dim"])

    @property
    def dim(self) -> int:
        return self._dim

    @property
    def forward_kind(self) -> ForwardKind:
        return ForwardKind.ONNX

    @property
    def identity(self) -> dict[str, Any]:
        return dict(self._identity)

    @property
    def positions(self) -> NDArray[np.float64]:
        return self._positions

    @property
    def support_px(self) -> int:
        return self._support

    def extract_batch(self, images: Sequence[U8]) -> list[F32]:
        arr = np.stack([resize_rgb(im, self.conf.input_hw) for im in images]).astype(np.float32)
        x = (arr.transpose(0, 3, 1, 2) / 255.0 - self._mean) / self._std
        out = self._session.run(["features"], {"image": np.ascontiguousarray(x, np.float32)})[0]
        return [np.ascontiguousarray(a, np.float32) for a in out]

    def __call__(self, image: U8) -> F32:
        return self.extract_batch([image])[0]


def open_for_pack(path: str | Path, pack: Any, *, threads: int | None = None) -> OnnxExtractor:
    """:class:`OnnxExtractor` for ``path``, refused (:class:`ExtractorMismatchError`) unless it was exported
    from the extractor that described ``pack`` (a :class:`runtime.pack.MapPack`)."""
    ex = OnnxExtractor(path, threads=threads)
    dst = pack.require_stage("describe", hint="run `mapbuild describe PACK`")
    try:
        check_identity(dst["extractor"], ex.identity)
    except ExtractorMismatchError as exc:
        raise ExtractorMismatchError(
            f"ONNX model {path}: not the extractor that described {pack.path} ({exc.message})",
            hint=f"export the pack's own extractor: mapbuild export-onnx MODEL.onnx --pack {pack.path}",
        ) from None
    return ex


__all__ = ["META_KEY", "OnnxExtractor", "export_onnx", "open_for_pack"]
