"""Progress reporting for long ground-station stages: a bar with an ETA on stderr, or nothing when quiet.

Where stderr is not a terminal (a log file, CI, a Dask job's output) click draws no bar, so a line with the
count, the rate and the ETA is written every tenth of the work or every ``LINE_EVERY_S`` seconds."""

from __future__ import annotations

import sys
import time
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
    if not sys.stderr.isatty():
        yield _LogLines(total, label).update
        return
    with click.progressbar(
        length=total, label=label, show_eta=True, show_percent=True, show_pos=True, file=sys.stderr
    ) as bar:
        yield bar.update


LINE_EVERY_S = 30.0


class _LogLines:
    """Progress as log lines: ``label: done/total (pct), rate/s, ETA m:ss``."""

    def __init__(self, total: int, label: str) -> None:
        self.total, self.label = total, label
        self.done = 0
        self.t0 = self.last_t = time.monotonic()
        self.next_at = max(1, total // 10)

    def update(self, n: int) -> None:
        self.done += int(n)
        now = time.monotonic()
        if self.done < self.next_at and now - self.last_t < LINE_EVERY_S and self.done < self.total:
            return
        while self.next_at <= self.done:
            self.next_at += max(1, self.total // 10)
        self.last_t = now
        rate = self.done / max(now - self.t0, 1e-9)
        eta = (self.total - self.done) / rate if rate > 0 else float("inf")
        eta_s = f"{int(eta // 60)}:{int(eta % 60):02d}" if eta != float("inf") else "?"
        print(f"{self.label}: {self.done}/{self.total} ({100 * self.done / self.total:.0f} %), {rate:.1f}/s, "
              f"ETA {eta_s}", file=sys.stderr, flush=True)


__all__ = ["Progress", "progress_bar"]
