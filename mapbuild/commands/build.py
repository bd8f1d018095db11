"""``mapbuild build ORTHO... --out PACK --preset NAME``: tile + vocabulary + descriptors + index in one go
(the pipeline itself: :mod:`mapbuild.build`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from mapbuild import tiling
from mapbuild.commands.describe import IndexOpt, PcaOpt
from mapbuild.commands.vocab import ClustersOpt, WeightsOpt
from runtime.cli_common import OutOpt, OverwriteOpt, error_boundary
from runtime.errors import ConfigError
from runtime.vpr.conf import PRESETS

# configuration fields named by library errors -> this command's options
OPTIONS = {
    "from_vocab": "--from",
    "weights": "--weights",
    "n_clusters": "--clusters",
    "kind": "--index",
    "dim": "--pca",
    "stride_m": "--stride",
    "footprint_m": "--footprint",
    "tile_px": "--tile-px",
    "scheduler": "--scheduler",
    "workers": "--workers",
    "map_accuracy_m": "--map-accuracy-m",
}


@error_boundary
def build(
    orthos: Annotated[list[Path], typer.Argument(help="Orthophoto GeoTIFF(s), mosaicked in the order given.")],
    out: OutOpt,
    preset: Annotated[
        str | None, typer.Option("--preset", help=f"VPR preset: {', '.join(PRESETS)} [rootsift].")
    ] = None,
    tile_preset: Annotated[
        str | None, typer.Option("--tile-preset", help=f"Tiling preset: {', '.join(tiling.PRESETS)}.")
    ] = None,
    stride: Annotated[float | None, typer.Option("--stride", help="Tile centre spacing, metres [40].")] = None,
    footprint: Annotated[float | None, typer.Option("--footprint", help="Tile side, metres [60].")] = None,
    tile_px: Annotated[int | None, typer.Option("--tile-px", help="Tile image side, pixels [500].")] = None,
    weights: WeightsOpt = None,
    clusters: ClustersOpt = None,
    from_vocab: Annotated[Path | None, typer.Option("--from", help="Reuse this vocabulary (.npz).")] = None,
    index: IndexOpt = None,
    pca: PcaOpt = None,
    overwrite: OverwriteOpt = False,
    scheduler: Annotated[
        str | None,
        typer.Option("--scheduler", help="Run tiling and description on this Dask cluster (tcp://HOST:PORT)."),
    ] = None,
    workers: Annotated[
        int | None, typer.Option("--workers", help="Start a local Dask cluster of N worker processes.")
    ] = None,
    map_accuracy_m: Annotated[
        float | None,
        typer.Option("--map-accuracy-m", help="The orthophotos' horizontal accuracy, 1-sigma per axis (m): added "
                     "to the std the runtime reports [not declared: 0]."),
    ] = None,
) -> None:
    """Build a complete map pack: tiles, VLAD vocabulary, tile descriptors and search index."""
    from mapbuild import build as build_lib  # lazily: the entry point tunes the process before torch loads

    with ConfigError.renamed(OPTIONS):
        build_lib.run(
            orthos,
            out,
            preset=preset,
            tile_preset=tile_preset,
            tile_overrides={"stride_m": stride, "footprint_m": footprint, "tile_px": tile_px},
            vpr_overrides={
                "extractor": {"weights": weights},
                "vocab": {"n_clusters": clusters},
                "index": {"kind": index},
                "pca": {"dim": pca},
            },
            from_vocab=from_vocab,
            overwrite=overwrite,
            log=typer.echo,
            scheduler=scheduler,
            workers=workers,
            map_accuracy_m=map_accuracy_m,
        )
