"""``mapbuild``: the ground-station command line. Each command lives in its own module; this file only
assembles them (one import and one ``app.command`` / ``app.add_typer`` line per command)."""

from __future__ import annotations

import typer

from mapbuild.commands import build as build_cmd
from mapbuild.commands import describe as describe_cmd
from mapbuild.commands import eval_vpr as eval_vpr_cmd
from mapbuild.commands import export as export_cmd
from mapbuild.commands import export_onnx as export_onnx_cmd
from mapbuild.commands import inspect as inspect_cmd
from mapbuild.commands import simulate as simulate_cmd
from mapbuild.commands import synthmap as synthmap_cmd
from mapbuild.commands import tile as tile_cmd
from mapbuild.commands import upgrade as upgrade_cmd
from mapbuild.commands import validate as validate_cmd
from mapbuild.commands import vocab as vocab_cmd
from mapbuild.commands import weights as weights_cmd
from runtime.cli_common import run_app

app = typer.Typer(
    name="mapbuild",
    help="Build, check and inspect FoundLoc map packs; simulate flights for testing.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root() -> None:
    """Keeps the command a group even while it has a single subcommand."""


@app.command("version")
def version() -> None:
    """Print the tool version."""
    from mapbuild import __version__

    typer.echo(__version__)


# --- commands ---
app.command("simulate")(simulate_cmd.simulate)
app.command("vocab")(vocab_cmd.vocab)
app.command("describe")(describe_cmd.describe)
app.command("build")(build_cmd.build)
app.add_typer(weights_cmd.app, name="weights")
app.command("eval-vpr")(eval_vpr_cmd.eval_vpr)
app.command("tile")(tile_cmd.tile)
app.command("validate")(validate_cmd.validate)
app.command("inspect")(inspect_cmd.inspect)
app.command("export")(export_cmd.export)
app.command("synth-map")(synthmap_cmd.synth_map)
app.command("export-onnx")(export_onnx_cmd.export_onnx)
app.command("upgrade")(upgrade_cmd.upgrade)


def main() -> None:
    from runtime.features.tuning import tune_process

    tune_process()  # process settings (OpenMP wait policy, allocator): the entry point's, before torch loads
    run_app(app, "mapbuild")


if __name__ == "__main__":
    main()
