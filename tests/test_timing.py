"""runtime.timing.StageClock: per-stage CPU and wall time of one unit of work."""

from __future__ import annotations

import threading
import time

from runtime.timing import StageClock


def _spin(s: float) -> None:
    end = time.perf_counter() + s
    while time.perf_counter() < end:
        pass


def test_stages_sum_repeats_and_separate_waiting_from_work() -> None:
    clock = StageClock()
    with clock("work"):
        _spin(0.03)
    with clock("wait"):
        threading.Event().wait(0.03)  # no CPU: the wall time only
    with clock("work"):
        _spin(0.03)
    assert list(clock.stages) == ["work", "wait"]
    cpu_work, wall_work = clock.stages["work"]
    cpu_wait, wall_wait = clock.stages["wait"]
    assert wall_work >= 0.06 and wall_wait >= 0.03
    assert cpu_work <= wall_work + 1e-3 and cpu_wait < 0.5 * wall_wait
    clock.clear()
    assert clock.stages == {}


def test_a_stage_that_raises_is_still_timed() -> None:
    clock = StageClock()
    try:
        with clock("fails"):
            raise ValueError("boom")
    except ValueError:
        pass
    assert "fails" in clock.stages
