"""Integrity of a trajectory: is the product ever confidently wrong?

A row is *confidently wrong* when its status is ``aligned`` and its horizontal error exceeds
``max(k σ, floor)`` with σ = sqrt(std_e² + std_n²) (defaults k = 3, floor 15 m): the autopilot would trust
a position that is far off. Such rows are counted in seconds of flight time (each row lasts until the next
one), so a 20 Hz and a 10 Hz output of the same failure score the same. Beside that: time to first fix,
share of time aligned, error while aligned, σ-consistency (share of aligned rows within k σ) and, when the
output carries a protection radius (``hpl_m``), the share of aligned rows inside it.

Pure math: no I/O. Rows without truth (outside its time span) are not scored.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

from runtime.types import FixStatus

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class IntegrityConf:
    sigma_k: float = 3.0  # a Gaussian 2-D error is beyond 3σ (per-axis σ combined) well under 1 % of the time
    floor_m: float = 15.0  # below this an error is not "wrong" for navigation, however small σ is


@dataclass(frozen=True)
class Integrity:
    duration_s: float
    time_to_first_fix_s: float  # from the first row; NaN when never aligned
    fraction_aligned: float  # share of flight time with status aligned
    fraction_aligned_after_fix: float  # the same from the first fix on; NaN when never aligned
    confidently_wrong_s: float
    confidently_wrong_rows: int
    max_error_aligned_m: float  # NaN when no scored aligned row
    mean_error_aligned_m: float
    sigma_consistency: float  # share of scored aligned rows with error <= k σ; NaN when none
    hpl_consistency: float | None  # share of scored aligned rows with error <= hpl_m; None without hpl_m
    aligned_rows: int  # scored aligned rows

    def to_dict(self) -> dict[str, float | int | None]:
        return asdict(self)


def row_durations(t_ns: NDArray[np.int64]) -> F64:
    """Seconds each row stands for: until the next row; the last row as long as the median interval (a
    final row must count, and the median ignores a gap before it)."""
    t = np.asarray(t_ns, np.int64)
    if len(t) < 2:
        return np.zeros(len(t))
    dt = np.diff(t).astype(np.float64) * 1e-9
    return np.append(dt, float(np.median(dt)))


def confidently_wrong(err: F64, sigma: F64, aligned: NDArray[np.bool_],
                      conf: IntegrityConf = IntegrityConf()) -> NDArray[np.bool_]:
    """Rows that are aligned with an error beyond max(k σ, floor); a NaN σ gives the floor (a missing
    uncertainty is no excuse), a NaN error (no truth) is never wrong."""
    limit = np.fmax(conf.sigma_k * np.asarray(sigma, float), conf.floor_m)
    e = np.asarray(err, float)
    return np.asarray(aligned, bool) & np.isfinite(e) & (e > limit)


def integrity(t_ns: NDArray[np.int64], en_est: F64, std_e: F64, std_n: F64, status: Sequence[FixStatus | str],
              en_truth: F64, hpl_m: F64 | None = None, conf: IntegrityConf = IntegrityConf()) -> Integrity:
    """Score one run: ``en_est`` and ``en_truth`` (N, 2) at the row times ``t_ns``, in one metric CRS."""
    t = np.asarray(t_ns, np.int64)
    n = len(t)
    aligned = np.array([FixStatus(s) is FixStatus.ALIGNED for s in status], bool)
    if len(aligned) != n:
        raise ValueError(f"{len(aligned)} statuses for {n} rows")
    err = np.linalg.norm(np.asarray(en_est, float).reshape(-1, 2) - np.asarray(en_truth, float).reshape(-1, 2),
                         axis=1)
    sigma = np.hypot(np.asarray(std_e, float), np.asarray(std_n, float))
    dur = row_durations(t)
    total = float(dur.sum())
    wrong = confidently_wrong(err, sigma, aligned, conf)
    scored = aligned & np.isfinite(err)
    first = int(np.argmax(aligned)) if aligned.any() else None
    after = float(dur[first:].sum()) if first is not None else 0.0
    e_al = err[scored]
    hpl_share: float | None = None
    if hpl_m is not None:
        h = np.asarray(hpl_m, float)[scored]
        hpl_share = float(np.mean(e_al <= h)) if len(e_al) else float("nan")  # NaN hpl: not protected
    nan = float("nan")
    return Integrity(
        duration_s=float((t[-1] - t[0]) * 1e-9) if n else 0.0,
        time_to_first_fix_s=float((t[first] - t[0]) * 1e-9) if first is not None else nan,
        fraction_aligned=float(dur[aligned].sum() / total) if total > 0 else nan,
        fraction_aligned_after_fix=float(dur[aligned].sum() / after) if after > 0 else nan,
        confidently_wrong_s=float(dur[wrong].sum()),
        confidently_wrong_rows=int(wrong.sum()),
        max_error_aligned_m=float(e_al.max()) if len(e_al) else nan,
        mean_error_aligned_m=float(e_al.mean()) if len(e_al) else nan,
        sigma_consistency=float(np.mean(e_al <= conf.sigma_k * sigma[scored])) if len(e_al) else nan,
        hpl_consistency=hpl_share,
        aligned_rows=int(scored.sum()),
    )
