"""``mapbuild upgrade``: add to a pack the build-time products it lacks (packs of an older mapbuild)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from runtime.cli_common import OverwriteOpt, error_boundary


@error_boundary
def upgrade(
    pack: Annotated[Path, typer.Argument(help="Map pack directory (NAME.fpack).")],
    overwrite: OverwriteOpt = False,
) -> None:
    """Store what a pack of an older mapbuild lacks: the overview mosaic that the runtime's coarse screen and
    heading search read (without it every process mosaics all tiles on its first query). Idempotent."""
    from mapbuild import overview

    wrote = overview.run(pack, overwrite=overwrite, log=typer.echo)
    typer.echo(f"{pack}: {'upgraded' if wrote else 'already current'}")
