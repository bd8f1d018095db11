"""The VPR worker: keyframe queries on their own thread, like the payload's separate VPR process.

The frame path must never wait for VPR. Keyframes go into a bounded queue; when the worker is busy and the
queue is full, the *oldest* waiting keyframe is dropped (a stale place is worth less than a fresh one).
Results come back with their capture timestamp, so fusion can treat them as late measurements.
With ``blocking=True`` (replay as fast as possible) the producer waits instead of dropping, so every
keyframe is queried; with ``synchronous=True`` queries run inline (deterministic, for benchmarks).

Supervision: a query that raises is counted and reported (``Done.error``); a worker thread that dies (an
exception no query handler catches) or stalls (one query running longer than ``stall_s``) is replaced by a
fresh thread with a fresh queue (``stats.restarts``); the stalled query's late result, if it ever comes, is
discarded, and the keyframes waiting behind it are dropped (counted in ``stats.dropped``).
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import numpy as np

K = TypeVar("K")
R = TypeVar("R")


class Durations:
    """Streaming summary of durations (seconds) in bounded memory: exact count, mean and maximum; percentiles
    from a histogram of 1 % wide bins from 1 us to about 20 minutes (so within 1 %, rounded up). A flight of
    any length keeps the same 17 kB per summary (a list of samples grew by one float per keyframe)."""

    _LO = 1e-6
    _STEP = math.log(1.01)
    _BINS = 2100

    def __init__(self) -> None:
        self.n = 0
        self.total = 0.0
        self.max = 0.0
        self.counts = np.zeros(self._BINS, np.int64)

    def add(self, v: float) -> None:
        v = float(v)
        if not math.isfinite(v):
            return
        self.n += 1
        self.total += v
        self.max = max(self.max, v)
        k = 0 if v <= self._LO else min(self._BINS - 1, int(math.log(v / self._LO) / self._STEP) + 1)
        self.counts[k] += 1

    def __len__(self) -> int:
        return self.n

    def percentile(self, q: float) -> float:
        if self.n == 0:
            return math.nan
        k = int(np.searchsorted(np.cumsum(self.counts), max(1.0, q / 100.0 * self.n)))
        return min(self._LO * math.exp(k * self._STEP), self.max)

    def summary(self) -> dict[str, float]:
        if self.n == 0:
            return {"n": 0}
        return {"n": self.n, "mean_ms": self.total / self.n * 1e3, "p50_ms": self.percentile(50) * 1e3,
                "p90_ms": self.percentile(90) * 1e3, "p99_ms": self.percentile(99) * 1e3, "max_ms": self.max * 1e3}


@dataclass
class WorkerStats:
    submitted: int = 0
    dropped: int = 0
    done: int = 0
    failed: int = 0
    restarts: int = 0  # worker threads replaced after dying or stalling
    latency_s: Durations = field(default_factory=Durations)  # submit -> result ready (wall clock)
    busy_s: Durations = field(default_factory=Durations)  # query compute time
    busy_cpu_s: Durations = field(default_factory=Durations)  # ... in CPU time of the thread that ran it


@dataclass(frozen=True)
class Done(Generic[K, R]):
    item: K
    result: R | None
    error: str | None
    latency_s: float


class _Thread:
    """One worker thread generation: its input queue and the start time of the query it is running."""

    def __init__(self, owner: Any, gen: int, maxsize: int) -> None:
        self.gen = gen
        self.inq: queue.Queue[tuple[Any, float] | None] = queue.Queue(maxsize=max(1, maxsize))
        self.busy_since: float | None = None
        self.thread = threading.Thread(target=owner._loop, args=(self,), name="vpr-worker", daemon=True)
        self.thread.start()


class QueryWorker(Generic[K, R]):
    def __init__(self, fn: Callable[[K], R], maxsize: int = 2, *, blocking: bool = False,
                 synchronous: bool = False, stall_s: float = 30.0) -> None:
        self._fn = fn
        self._blocking = blocking
        self._sync = synchronous
        self._maxsize = maxsize
        self._stall_s = stall_s
        self._out: queue.Queue[Done[K, R]] = queue.Queue()
        self.stats = WorkerStats()
        self._lock = threading.Lock()
        self._gen = 0
        self._cur: _Thread | None = None
        if not synchronous:
            self._cur = _Thread(self, self._gen, maxsize)

    # --- supervision ------------------------------------------------------------------------------------------
    def _healthy(self) -> _Thread:
        """The current worker thread, replaced first when it died or stalled."""
        cur = self._cur
        assert cur is not None
        busy = cur.busy_since
        stalled = busy is not None and time.perf_counter() - busy > self._stall_s
        if cur.thread.is_alive() and not stalled:
            return cur
        with self._lock:
            self.stats.restarts += 1
            if not cur.thread.is_alive() and busy is not None:
                self.stats.failed += 1  # the query the thread died in
            while True:  # keyframes queued behind a dead or stalled thread are lost
                try:
                    if cur.inq.get_nowait() is not None:
                        self.stats.dropped += 1
                except queue.Empty:
                    break
            self._gen += 1
            self._cur = _Thread(self, self._gen, self._maxsize)
            return self._cur

    @property
    def blocking(self) -> bool:
        """``submit`` may wait: for room in the queue (a replay as fast as possible) or, synchronous, for the
        query itself; otherwise it drops the stalest keyframe and returns at once."""
        return self._blocking or self._sync

    @property
    def restarts(self) -> int:
        return self.stats.restarts

    def submit(self, item: K) -> None:
        self.stats.submitted += 1
        t0 = time.perf_counter()
        if self._sync:
            self._out.put(self._call(item, t0))
            return
        if self._blocking:
            while True:  # wait for room, but never on a dead or stalled thread
                cur = self._healthy()
                try:
                    cur.inq.put((item, t0), timeout=0.5)
                    return
                except queue.Full:
                    continue
        while True:
            cur = self._healthy()
            try:
                cur.inq.put_nowait((item, t0))
                return
            except queue.Full:
                try:
                    cur.inq.get_nowait()  # drop the stalest waiting keyframe
                    with self._lock:
                        self.stats.dropped += 1
                except queue.Empty:
                    pass

    def poll(self) -> list[Done[K, R]]:
        """Results finished so far (non-blocking); replaces a dead or stalled worker thread."""
        if self._cur is not None:
            self._healthy()
        out = []
        while True:
            try:
                out.append(self._out.get_nowait())
            except queue.Empty:
                return out

    def drain(self) -> list[Done[K, R]]:
        """Wait for every submitted keyframe (a stalled query is abandoned), stop the worker, return the rest."""
        while self._cur is not None:
            cur = self._healthy()
            if cur.inq.empty() and cur.busy_since is None:
                cur.inq.put(None)
                cur.thread.join(timeout=self._stall_s)
                if cur is self._cur:
                    self._cur = None
            else:
                time.sleep(0.01)
        return self.poll()

    # --- the thread ------------------------------------------------------------------------------------------
    def _call(self, item: K, t0: float) -> Done[K, R]:
        t1, c1 = time.perf_counter(), time.thread_time()
        try:
            res: R | None = self._fn(item)
            err = None
        except (Exception, SystemExit) as exc:  # a failing query (even SystemExit) must not kill the worker
            res, err = None, f"{type(exc).__name__}: {exc}"
        t2, c2 = time.perf_counter(), time.thread_time()
        with self._lock:
            self.stats.busy_s.add(t2 - t1)
            self.stats.busy_cpu_s.add(c2 - c1)
            self.stats.latency_s.add(t2 - t0)
            if err is None:
                self.stats.done += 1
            else:
                self.stats.failed += 1
        return Done(item, res, err, t2 - t0)

    def _loop(self, me: _Thread) -> None:
        while True:
            job = me.inq.get()
            if job is None:
                return
            me.busy_since = time.perf_counter()
            try:
                done = self._call(*job)
            finally:
                me.busy_since = None
            if me.gen == self._gen:  # a replaced (stalled) generation's late result is stale: dropped
                self._out.put(done)
