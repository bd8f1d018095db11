"""``foundloc``: the onboard runtime's command line. Each command lives in its own module; this file only
assembles them (one import and one ``app.command`` / ``app.add_typer`` line per command)."""

from __future__ import annotations

import typer

from runtime.cli_common import run_app
from runtime.commands import convert as convert_cmd
from runtime.commands import doctor as doctor_cmd
from runtime.commands import eval as eval_cmd
from runtime.commands import pack as pack_cmd
from runtime.commands import query as query_cmd
from runtime.commands import run as run_cmd

app = typer.Typer(
    name="foundloc",
    help="GNSS-denied localization of a drone against a map pack.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root() -> None:
    """Keeps the command a group even while it has a single subcommand."""


@app.command("version")
def version() -> None:
    """Print the runtime version."""
    from runtime import __version__

    typer.echo(__version__)


# --- commands ---
app.command("query")(query_cmd.query)
app.command("convert")(convert_cmd.command)
app.command("doctor")(doctor_cmd.command)
app.command("run")(run_cmd.command)
app.command("eval")(eval_cmd.command)
app.add_typer(pack_cmd.app, name="pack")


def main() -> None:
    from runtime.features.tuning import tune_process

    tune_process()  # process settings (OpenMP wait policy, allocator): the entry point's, before torch loads
    run_app(app, "foundloc")


if __name__ == "__main__":
    main()
