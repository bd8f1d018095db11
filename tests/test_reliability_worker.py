"""The VPR worker's supervision (``runtime/localize/worker.py``): failing queries are reported, a worker
thread that dies or stalls is replaced and later keyframes are served again; ``drain`` never hangs."""

from __future__ import annotations

import threading
import time

import pytest

from runtime.localize.worker import QueryWorker


def wait_results(w: QueryWorker, n: int, timeout: float = 20.0) -> list:
    out: list = []
    t_end = time.perf_counter() + timeout
    while len(out) < n and time.perf_counter() < t_end:
        out += w.poll()
        time.sleep(0.01)
    return out


def test_failing_queries_are_reported_and_the_next_ones_served() -> None:
    def fn(x: int) -> int:
        if x % 2:
            raise RuntimeError(f"bad {x}")
        return x * 10

    w: QueryWorker[int, int] = QueryWorker(fn, 8, blocking=True)
    for i in range(6):
        w.submit(i)
    res = w.drain()
    assert sorted(d.item for d in res) == list(range(6))
    assert {d.item: d.result for d in res if d.error is None} == {0: 0, 2: 20, 4: 40}
    assert all("bad" in (d.error or "") for d in res if d.item % 2)
    assert w.stats.failed == 3 and w.stats.restarts == 0


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
class _ThreadDeath(BaseException):
    """Escapes every query handler (like a fatal error inside a native extension's callback)."""


def test_dead_worker_thread_is_restarted() -> None:
    def fn(x: int) -> int:
        if x == 1 and threading.current_thread().name == "vpr-worker":
            raise _ThreadDeath("thread dies")
        return x

    w: QueryWorker[int, int] = QueryWorker(fn, 4, blocking=False)
    first = w._cur
    assert first is not None
    w.submit(0)
    w.submit(1)
    first.thread.join(timeout=20.0)  # the thread has died in query 1 (however slow this machine is)
    assert not first.thread.is_alive()
    for i in range(2, 5):
        w.submit(i)
    got = wait_results(w, 4)
    assert {d.item for d in got} >= {0, 2, 3, 4}
    assert w.stats.restarts >= 1
    w.drain()


def test_stalled_worker_is_replaced_and_drain_does_not_hang() -> None:
    release, started = threading.Event(), threading.Event()

    def fn(x: int) -> int:
        if x == 0:
            started.set()
            release.wait(30.0)  # stalls far beyond stall_s
        return x

    w: QueryWorker[int, int] = QueryWorker(fn, 2, blocking=True, stall_s=0.3)
    w.submit(0)
    assert started.wait(20.0)
    time.sleep(0.5)  # query 0 has now run for longer than stall_s, whatever the load
    for i in range(1, 4):
        w.submit(i)  # blocking mode must not wait forever on the stalled thread
    t = time.perf_counter()
    res = w.drain()
    assert time.perf_counter() - t < 10.0
    release.set()
    assert w.stats.restarts >= 1
    assert {1, 2, 3} <= {d.item for d in res}
    assert 0 not in {d.item for d in res}  # the stalled query's late result is discarded


def test_worker_timing_memory_does_not_grow_with_the_flight() -> None:
    """The per-query timings are streaming summaries: 2 000 keyframes take the same memory as 20, and the
    summary still counts every query (a list of samples grew by one float per keyframe, for hours)."""
    w: QueryWorker[int, int] = QueryWorker(lambda x: x, synchronous=True)
    for i in range(20):
        w.submit(i)
    size = (w.stats.busy_s.counts.nbytes, w.stats.latency_s.counts.nbytes)
    for i in range(1980):
        w.submit(i)
    w.drain()
    assert (w.stats.busy_s.counts.nbytes, w.stats.latency_s.counts.nbytes) == size
    s = w.stats.latency_s.summary()
    assert s["n"] == 2000 == len(w.stats.busy_s) and 0.0 <= s["p50_ms"] <= s["p99_ms"] <= s["max_ms"]
    assert QueryWorker(lambda x: x, synchronous=True).stats.busy_s.summary() == {"n": 0}
