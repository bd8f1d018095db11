"""Process-wide tuning for the feature extractor: OpenMP wait policy, torch threads, the C allocator.

These settings belong to the process, not to an extractor, so no extractor applies them: the entry points
(``foundloc``, ``mapbuild``, the benchmarks) call :func:`tune_process` once, before the first frame. A
library user who embeds the runtime calls it (or not) from their own ``main``.

* OpenMP wait policy ``PASSIVE`` (unless the environment already sets one): torch's OpenMP workers otherwise
  spin between parallel regions, and onboard the VPR worker shares its cores with the VIO; on a busy 2-core
  machine spinning cut the 2-thread ViT-S/8 rate five-fold (``bench/vpr.py`` prints both policies). OpenMP
  reads the variable when torch loads it, so it only takes effect when torch is not imported yet.
* torch intra-op threads (``threads``), and optionally inter-op threads: the loop runs one frame at a time;
  inter-op parallelism only adds contention with the VIO thread.
* :func:`retain_freed_memory`: the activations' freed memory stays in the process (glibc), so a frame does not
  fault in and zero fresh pages for every activation (torch's CPU tensors are plain ``malloc`` blocks).

This module imports torch only when it sets thread counts.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import logging
import os
import sys
from dataclasses import dataclass

from runtime.errors import ConfigError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ProcessTuning:
    """What :func:`tune_process` found in force afterwards."""

    omp_wait_policy: str | None  # the environment's value (None: OpenMP's own default)
    threads: int | None  # torch intra-op threads set (None: left as they were)
    retained_memory: bool  # whether the allocator keeps freed memory (False where the C library is not glibc)


def available_cores() -> int:
    """Cores this process may run on (``sched_getaffinity`` honours a cgroup/taskset limit)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def tune_process(
    threads: int | None = None,
    *,
    interop_threads: int | None = None,
    retain_memory: bool = True,
    omp_passive: bool = True,
) -> ProcessTuning:
    """Apply the process settings described in the module docstring; safe to call more than once.

    ``threads``: torch intra-op threads (None leaves torch's setting; 0 or less is refused);
    ``interop_threads``: torch inter-op threads, settable only before any parallel work ran (a later call
    keeps what is there); ``retain_memory``: :func:`retain_freed_memory`; ``omp_passive``: OpenMP wait policy
    ``PASSIVE`` where the environment sets none and torch is not loaded yet."""
    if omp_passive and "torch" not in sys.modules:
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    elif omp_passive and "OMP_WAIT_POLICY" not in os.environ:
        log.debug("torch is already loaded: OpenMP keeps its default wait policy")
    if threads is not None:
        if threads < 1:
            raise ConfigError("threads", f"must be >= 1, got {threads}")
        import torch

        torch.set_num_threads(int(threads))
    if interop_threads is not None:
        import torch

        with contextlib.suppress(RuntimeError):  # already set, or parallel work already ran: keep what is there
            torch.set_num_interop_threads(int(interop_threads))
    retained = retain_freed_memory() if retain_memory else bool(_retained)
    return ProcessTuning(os.environ.get("OMP_WAIT_POLICY"), threads, retained)


# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_retained: bool | None = None


def retain_freed_memory(max_block_bytes: int = 32 << 20) -> bool:
    """Serve blocks up to ``max_block_bytes`` from the heap and never trim it (glibc ``mallopt``), once per
    process; returns whether that is in force (False where the C library is not glibc).

    Why: torch allocates every CPU activation with ``malloc`` and frees it after the next op. glibc maps
    blocks over its mmap threshold (128 kB at start, then the largest block freed so far) straight from the
    kernel and trims the heap's top when 128 kB or more of it is free, so one frame of the ViT-S/8 extractor
    (224x298, bf16) took 1839 minor page faults on 2 threads (4255-5091 on one), each a fresh page the kernel
    zero-fills: 7-20 MB per frame. With both thresholds raised the pages stay mapped and are reused: 0-78
    faults per frame, +3.8 +- 1.3 % frame rate (10 alternating runs). The cost is memory the process keeps at
    its peak instead of returning it, which is what a real-time loop wants."""
    global _retained
    if _retained is None:
        _retained = False
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            mallopt = libc.mallopt
        except (OSError, AttributeError):  # not glibc (macOS, musl without mallopt): leave the allocator alone
            return False
        mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
        _retained = bool(mallopt(_M_MMAP_THRESHOLD, max_block_bytes)
                         and mallopt(_M_TRIM_THRESHOLD, 2 * max_block_bytes))
    return _retained


__all__ = ["ProcessTuning", "available_cores", "retain_freed_memory", "tune_process"]
