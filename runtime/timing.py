"""Per-stage time of one unit of work (a frame, a keyframe query), as the thread doing it spent it.

Two clocks per stage: the thread's CPU time (what the stage costs the machine) and the wall time (what it
costs the latency: CPU plus waiting for the GIL, the cores or the disk). On 2 busy cores the two differ, and
the difference is the contention a profile must show. No I/O; the loop sums these into ``run.json``.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager


class StageClock:
    """``with clock("describe"): ...`` adds that block's thread CPU and wall seconds to stage ``describe``;
    ``stages`` maps each stage to ``(cpu_s, wall_s)`` in the order first seen."""

    def __init__(self) -> None:
        self.stages: dict[str, tuple[float, float]] = {}

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        c0, w0 = time.thread_time(), time.perf_counter()
        try:
            yield
        finally:
            self.add(name, time.thread_time() - c0, time.perf_counter() - w0)

    def add(self, name: str, cpu_s: float, wall_s: float) -> None:
        c, w = self.stages.get(name, (0.0, 0.0))
        self.stages[name] = (c + cpu_s, w + wall_s)

    def clear(self) -> None:
        self.stages = {}
