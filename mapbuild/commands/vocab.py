"""``mapbuild vocab PACK``: fit the VLAD vocabulary on the pack's tiles (or reuse one with ``--from``);
``mapbuild vocab export PACK OUT.npz`` writes the pack's vocabulary for reuse on other maps
(the stage itself: :mod:`mapbuild.vocabulary`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from runtime.cli_common import OverwriteOpt, error_boundary
from runtime.errors import ConfigError
from runtime.vpr.conf import PRESETS

# configuration fields named by library errors -> this command's options
OPTIONS = {"from_vocab": "--from", "extra": "--extra", "weights": "--weights", "n_clusters": "--clusters"}

PresetOpt = Annotated[
    str | None, typer.Option("--preset", help=f"VPR preset: {', '.join(PRESETS)} [rootsift, or the pack's].")
]
WeightsOpt = Annotated[str | None, typer.Option("--weights", help="Checkpoint: a registered name or a path.")]
ClustersOpt = Annotated[int | None, typer.Option("--clusters", help="Vocabulary size (k-means k).")]


@error_boundary
def vocab(
    args: Annotated[list[str], typer.Argument(help="PACK, or: export PACK OUT.npz", metavar="PACK | export PACK OUT")],
    from_vocab: Annotated[
        Path | None, typer.Option("--from", help="Reuse this vocabulary (.npz) instead of fitting.")
    ] = None,
    preset: PresetOpt = None,
    weights: WeightsOpt = None,
    clusters: ClustersOpt = None,
    extra: Annotated[
        list[Path] | None, typer.Option("--extra", help="More images (files or folders) to fit the vocabulary on.")
    ] = None,
    overwrite: OverwriteOpt = False,
) -> None:
    """Fit the VLAD vocabulary on the pack's tiles (spherical k-means), import one (--from), or
    `export PACK OUT.npz` the pack's vocabulary to reuse it on other maps."""
    from mapbuild import vocabulary  # lazily: the entry point tunes the process before torch loads

    if args and args[0] == "export":
        if len(args) != 3:
            raise ConfigError("export", "usage: mapbuild vocab export PACK OUT.npz")
        typer.echo(str(vocabulary.export(Path(args[1]), Path(args[2]))))
        return
    if len(args) != 1:
        raise ConfigError("PACK", "give exactly one map pack (or: export PACK OUT.npz)")
    pack = Path(args[0])
    with ConfigError.renamed(OPTIONS):
        conf = vocabulary.conf_for(pack, preset, {"extractor": {"weights": weights}, "vocab": {"n_clusters": clusters}})
        vocabulary.run(conf, pack, from_vocab=from_vocab, overwrite=overwrite, log=typer.echo, extra=extra)
