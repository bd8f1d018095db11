"""``mapbuild weights add NAME PATH`` / ``mapbuild weights list``: the local checkpoint directory
(``$FOUNDLOC_WEIGHTS``, default ``~/.cache/foundloc/weights``; see :mod:`runtime.features.weights`).

``add`` takes the official hub checkpoints as they are and converts Hugging Face checkpoints and ONNX
graphs holding a DINO / DINOv2 backbone to the hub layout (:mod:`mapbuild.weights_convert`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from runtime.cli_common import OverwriteOpt, error_boundary
from runtime.features import weights as wreg

app = typer.Typer(
    help="Register and list model checkpoints (nothing is downloaded).", no_args_is_help=True, add_completion=False
)
DirOpt = Annotated[
    Path | None, typer.Option("--dir", help="Weights directory [$FOUNDLOC_WEIGHTS or ~/.cache/foundloc/weights].")
]


@app.command("add")
@error_boundary
def add(
    name: Annotated[str, typer.Argument(help="Name to register, e.g. dinov2_vits14 (what presets refer to).")],
    path: Annotated[
        Path,
        typer.Argument(
            help="Checkpoint: official hub .pth, Hugging Face .safetensors/.bin/.pth (DINOv2 or DINO ViT), "
            "or an .onnx graph containing such a backbone. Read without unpickling code."
        ),
    ],
    arch: Annotated[str | None, typer.Option("--arch", help="Expected architecture, e.g. dinov2_vits14.")] = None,
    link: Annotated[bool, typer.Option("--link", help="Symlink instead of copying (hub checkpoints only).")] = False,
    root: DirOpt = None,
    overwrite: OverwriteOpt = False,
) -> None:
    """Check that PATH holds a complete DINO/DINOv2 ViT, register it (converted to the hub layout when it is
    not in it) and record the sha256 of the source and of the registered file."""
    from mapbuild.weights_convert import add_checkpoint

    e = add_checkpoint(name, path, root=root, link=link, arch=arch, overwrite=overwrite)
    typer.echo(f"{e.name}\t{e.sha256}\t{e.bytes}\t{e.path}")
    if e.source.get("source_sha256") != e.sha256:
        filled = ", ".join(map(str, e.source.get("filled") or [])) or "none"  # type: ignore[call-overload]
        typer.echo(
            f"converted from {path.name} ({e.source.get('source_layout')} {e.source.get('source_format')}, "
            f"sha256 {e.source.get('source_sha256')}); filled: {filled}",
            err=True,
        )


@app.command("list")
@error_boundary
def list_(root: DirOpt = None) -> None:
    """List registered checkpoints: name, sha256, bytes, file."""
    entries = wreg.list_weights(root)
    if not entries:
        typer.echo(f"no weights registered in {root or wreg.weights_dir()}", err=True)
    for e in entries:
        typer.echo(f"{e.name}\t{e.sha256}\t{e.bytes}\t{e.path}")
