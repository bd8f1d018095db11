"""Evaluation plots (matplotlib, Agg backend: no display needed onboard or in CI)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from runtime.extras import require
from runtime.types import FixStatus

# matplotlib comes with the `plot` extra; a board without it runs `foundloc eval --no-plots`.
require("matplotlib", "plot", "evaluation plots", hint="pass --no-plots").use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

F64 = NDArray[np.float64]
_STATUS_COLOURS = {FixStatus.DEAD_RECKONING: "tab:grey", FixStatus.ALIGNED: "tab:blue", FixStatus.LOST: "tab:red"}


def plot_trajectory(path: Path, en_est: F64, status: Sequence[FixStatus], en_truth: F64,
                    map_image: NDArray[np.uint8] | None = None,
                    map_extent: tuple[float, float, float, float] | None = None, title: str = "") -> Path:
    """Estimated track (coloured by status, dead reckoning omitted) and truth over the map image.

    ``map_extent`` is (left, right, bottom, top) in the pack CRS.
    """
    fig, ax = plt.subplots(figsize=(8, 8), dpi=100)
    if map_image is not None and map_extent is not None:
        ax.imshow(map_image, extent=map_extent, origin="upper", interpolation="bilinear")
    ax.plot(en_truth[:, 0], en_truth[:, 1], "-", color="lime", lw=2, label="truth (gnss0)")
    st = np.array([s.value for s in status])
    for s, c in _STATUS_COLOURS.items():
        if s is FixStatus.DEAD_RECKONING:
            continue
        m = st == s.value
        if m.any():
            ax.plot(en_est[m, 0], en_est[m, 1], ".", ms=2, color=c, label=f"estimate ({s.value})")
    ax.set_xlabel("easting [m]")
    ax.set_ylabel("northing [m]")
    ax.set_aspect("equal")
    lo = np.nanmin(en_truth, axis=0) - 100
    hi = np.nanmax(en_truth, axis=0) + 100
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or "trajectory")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_error(path: Path, t_s: F64, err: F64, status: Sequence[FixStatus], title: str = "") -> Path:
    """Absolute error over time, coloured by status."""
    fig, ax = plt.subplots(figsize=(9, 3.5), dpi=100)
    st = np.array([s.value for s in status])
    for s, c in _STATUS_COLOURS.items():
        m = st == s.value
        if m.any():
            ax.plot(t_s[m], err[m], ".", ms=2, color=c, label=s.value)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("absolute error [m]")
    fin = err[np.isfinite(err) & (st != FixStatus.DEAD_RECKONING.value)]
    if len(fin):
        ax.set_ylim(0, max(float(np.percentile(fin, 99)) * 1.2, 1.0))
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title or "absolute error")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_box(path: Path, groups: Mapping[str, F64], title: str = "") -> Path:
    """Box plot of absolute errors per run or method (the paper's Figure 1, right)."""
    fig, ax = plt.subplots(figsize=(max(4, 1.2 * len(groups) + 2), 4), dpi=100)
    names = list(groups)
    data = [np.asarray(groups[n], float)[np.isfinite(groups[n])] for n in names]
    ax.boxplot(data, showfliers=False)
    ax.set_xticks(range(1, len(names) + 1), names, rotation=30, ha="right")
    ax.set_ylabel("absolute error [m]")
    ax.grid(alpha=0.3, axis="y")
    ax.set_title(title or "absolute error per run")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
