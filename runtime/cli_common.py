"""Shared CLI plumbing for both command-line tools: error reporting and options defined once."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Annotated

import typer

from runtime.errors import ConfigError, FoundlocError

# Options used by several commands are declared once here so their names and help stay identical.
PackOpt = Annotated[Path, typer.Option("--pack", help="Map pack directory (NAME.fpack).")]
PacksOpt = Annotated[
    Path | None, typer.Option("--packs", help="Directory of installed packs: use those covering the flight.")
]
OutOpt = Annotated[Path, typer.Option("--out", "-o", help="Output path.")]
OverwriteOpt = Annotated[bool, typer.Option("--overwrite", help="Redo work already written instead of skipping it.")]
SeedOpt = Annotated[int, typer.Option("--seed", help="Random seed (results are deterministic per seed).")]
OnnxOpt = Annotated[
    Path | None,
    typer.Option(
        "--onnx",
        help="Describe images with this ONNX model (run by onnxruntime instead of torch) from `mapbuild export-onnx`; "
        "it must be the pack's own extractor.",
    ),
]


def one_line(exc: BaseException) -> str:
    """The message on one line: library errors quoted inside it (YAML, DuckDB...) may span several."""
    return " ".join(str(exc).split())


def run_app(app: typer.Typer, prog_name: str, argv: list[str] | None = None) -> None:
    """Run a Typer app; a :class:`FoundlocError` becomes one line on stderr and exit code 2."""
    try:
        app(args=argv, prog_name=prog_name)
    except FoundlocError as exc:
        typer.echo(f"{prog_name}: error: {one_line(exc)}", err=True)
        sys.exit(exc.exit_code)


def error_boundary(func: Callable[..., object]) -> Callable[..., object]:
    """Decorator for commands when invoked through ``CliRunner`` (which bypasses :func:`run_app`)."""
    import functools

    @functools.wraps(func)
    def wrapper(*args: object, **kwargs: object) -> object:
        try:
            return func(*args, **kwargs)
        except FoundlocError as exc:
            typer.echo(f"error: {one_line(exc)}", err=True)
            raise typer.Exit(exc.exit_code) from None

    return wrapper


@contextlib.contextmanager
def option_errors(option_of: Mapping[str, str]) -> Iterator[None]:
    """Library errors name the setting or input at fault (``pipeline.top_k``, ``retrievals``); inside this
    context a :class:`ConfigError` naming one of ``option_of`` names the command's option instead."""
    try:
        yield
    except ConfigError as exc:
        opt = option_of.get(exc.option)
        if opt is None:
            raise
        problem = exc.message[len(exc.option) + 2:] if exc.message.startswith(f"{exc.option}: ") else exc.message
        raise ConfigError(opt, problem, hint=exc.hint) from None
