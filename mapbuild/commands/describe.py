"""``mapbuild describe PACK``: VLAD descriptors of every tile and the search index, written into the pack
(the stages themselves: :mod:`mapbuild.description`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from mapbuild.commands.vocab import ClustersOpt, PresetOpt, WeightsOpt
from runtime.cli_common import OverwriteOpt, error_boundary
from runtime.errors import ConfigError
from runtime.vpr.index import IndexKind

# configuration fields named by library errors -> this command's options
OPTIONS = {"weights": "--weights", "n_clusters": "--clusters", "kind": "--index", "dim": "--pca"}

IndexOpt = Annotated[IndexKind | None, typer.Option("--index", help="Index: flat, hnsw, ivfpq, auto (by size) [flat].")]
PcaOpt = Annotated[int | None, typer.Option("--pca", help="PCA-whiten descriptors to this dimension [off].")]


@error_boundary
def describe(
    pack: Annotated[Path, typer.Argument(help="Map pack with a vocabulary.")],
    preset: PresetOpt = None,
    weights: WeightsOpt = None,
    clusters: ClustersOpt = None,
    index: IndexOpt = None,
    pca: PcaOpt = None,
    overwrite: OverwriteOpt = False,
) -> None:
    """Describe every tile (VLAD over dense features) and build the search index."""
    from mapbuild import description, vocabulary  # lazily: the entry point tunes the process before torch loads

    overrides = {
        "extractor": {"weights": weights},
        "vocab": {"n_clusters": clusters},
        "index": {"kind": index},
        "pca": {"dim": pca},
    }
    with ConfigError.renamed(OPTIONS):
        conf = vocabulary.conf_for(pack, preset, overrides)
        description.run(conf, pack, overwrite=overwrite, log=typer.echo)
