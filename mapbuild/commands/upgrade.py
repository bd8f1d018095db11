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
    heading search read (without it every process mosaics all tiles on its first query), and per-block hashes
    of its large arrays (without them the runtime hashes a whole array, gigabytes on a large map, before it
    uses any tile of it). Idempotent."""
    from mapbuild import overview
    from mapbuild.pack_writer import PackWriter

    wrote = overview.run(pack, overwrite=overwrite, log=typer.echo)
    with PackWriter.open(pack) as w:
        hashed = w.add_block_hashes()
    if hashed:
        typer.echo(f"block hashes: {', '.join(hashed)}")
    typer.echo(f"{pack}: {'upgraded' if wrote or hashed else 'already current'}")
