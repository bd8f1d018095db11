"""``mapbuild export-onnx OUT.onnx (--pack PACK | --preset NAME --weights W)``: the ViT extractor as an
ONNX model for the onnxruntime backend (:mod:`runtime.features.onnx_backend`)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated

import typer

from runtime.cli_common import OverwriteOpt, error_boundary
from runtime.errors import ConfigError


@error_boundary
def export_onnx(
    out: Annotated[Path, typer.Argument(help="ONNX file to write.")],
    pack: Annotated[Path | None, typer.Option("--pack", help="Export the extractor that described this pack.")] = None,
    preset: Annotated[str | None, typer.Option("--preset", help="Or a VPR preset (anyloc-dinov1, ...).")] = None,
    weights: Annotated[str | None, typer.Option("--weights", help="Checkpoint name or path for --preset.")] = None,
    overwrite: OverwriteOpt = False,
) -> None:
    """Export the DINO ViT extractor (fp32) with its identity, so the runtime can run it without torch."""
    from mapbuild.errors import OutputError
    from runtime.features.extractor import ViTExtractor, make_extractor
    from runtime.features.onnx_backend import OnnxExtractor
    from runtime.features.onnx_backend import export_onnx as export
    from runtime.vpr.conf import VprConf, conf_from_dict, resolve_vpr

    if (pack is None) == (preset is None):
        raise ConfigError("--pack", "give either --pack PACK or --preset NAME")
    if out.exists() and not overwrite:
        raise OutputError(out, "exists", hint="pass --overwrite to replace it")
    if pack is not None:
        from runtime.pack import MapPack

        st = MapPack.open(pack).require_stage("describe", hint="run `mapbuild describe PACK` first")
        econf = conf_from_dict(VprConf, st["vpr"]).extractor
    else:
        econf = resolve_vpr(preset, {"extractor": {"weights": weights}}).extractor
    # the export traces the plain model: no packed copy of the weights, nothing to compile
    ex = make_extractor(replace(econf, packed=False, compile=False))
    if not isinstance(ex, ViTExtractor):
        raise ConfigError("--preset", f"the {econf.backend.value} extractor has no model to export (it is OpenCV)")
    export(ex, out)
    onnx_ex = OnnxExtractor(out)
    typer.echo(f"wrote {out} ({out.stat().st_size / 2**20:.1f} MB, {onnx_ex.dim}-D {econf.facet.value} features)")
