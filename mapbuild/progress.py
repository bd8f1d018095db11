"""Progress reporting for long ground-station stages: a bar with an ETA on stderr, or nothing when quiet."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import click

Progress = Callable[[int], None]


@contextmanager
def progress_bar(total: int, label: str, *, quiet: bool = False) -> Iterator[Progress]:
    """A progress bar with an ETA on stderr; ``update(n)`` advances it by n."""
    if quiet or total <= 0:
        yield lambda _n: None
        return
    with click.progressbar(
        length=total, label=label, show_eta=True, show_percent=True, show_pos=True, file=sys.stderr
    ) as bar:
        yield bar.update


__all__ = ["Progress", "progress_bar"]
