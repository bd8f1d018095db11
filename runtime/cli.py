"""``foundloc``: the onboard runtime's command line. Each command lives in its own module; this file only
assembles them (one line per command in :data:`COMMANDS`).

A process imports only the command it runs (``foundloc query`` never loads the localization loop, GTSAM or
the bag reader): :func:`build_app` registers just that one when it is named, every command for ``--help``
and for ``app``, the whole application as tests and ``python -m runtime.cli`` use it."""

from __future__ import annotations

import importlib
import sys
from typing import Any

import typer

from runtime.cli_common import run_app

# command name -> (module, attribute); "pack" is a group of its own
COMMANDS: dict[str, tuple[str, str]] = {
    "query": ("runtime.commands.query", "query"),
    "convert": ("runtime.commands.convert", "command"),
    "doctor": ("runtime.commands.doctor", "command"),
    "run": ("runtime.commands.run", "command"),
    "eval": ("runtime.commands.eval", "command"),
    "pack": ("runtime.commands.pack", "app"),
}


def _version() -> None:
    """Print the runtime version."""
    from runtime import __version__

    typer.echo(__version__)


def _root() -> None:
    """Keeps the command a group even while it has a single subcommand."""


def build_app(only: str | None = None) -> typer.Typer:
    """The ``foundloc`` application with every command, or with only ``only`` (and ``version``)."""
    app = typer.Typer(
        name="foundloc",
        help="GNSS-denied localization of a drone against a map pack.",
        no_args_is_help=True,
        add_completion=False,
        pretty_exceptions_enable=False,
    )
    app.callback()(_root)
    app.command("version")(_version)
    for name, (module, attr) in COMMANDS.items():
        if only is not None and name != only:
            continue
        obj = getattr(importlib.import_module(module), attr)
        if isinstance(obj, typer.Typer):
            app.add_typer(obj, name=name)
        else:
            app.command(name)(obj)
    return app


_APP: typer.Typer | None = None


def __getattr__(name: str) -> Any:
    global _APP
    if name == "app":  # the whole application, made on first use
        if _APP is None:
            _APP = build_app()
        return _APP
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def main() -> None:
    from runtime.features.tuning import tune_process

    tune_process()  # process settings (OpenMP wait policy, allocator): the entry point's, before torch loads
    named = sys.argv[1] if len(sys.argv) > 1 and sys.argv[1] in COMMANDS else None
    run_app(build_app(named), "foundloc")


if __name__ == "__main__":
    main()
