"""Scalar sensors the frame path reads at a frame's time (range finder, compass): the sample nearest it."""

from __future__ import annotations

import bisect
from collections import deque

import numpy as np
from numpy.typing import NDArray

# Beyond this tilt (60 degrees) the beam's footprint is too far from the image centre for a flat-ground height.
MIN_COS_TILT = 0.5


def height_from_range(range_m: float, R_odom_body: NDArray[np.float64]) -> float:
    """The height above flat ground from the rangefinder's slant range along the body's -z axis: ``range *
    cos(tilt)``, with ``cos(tilt) = R[2, 2]`` in a gravity-aligned frame (the VIO back end's range model).
    Orthorectification needs the vertical height: the slant range is 1-4 % longer at a multirotor's usual
    5-15 degree lean, and rescales every view by as much."""
    return float(range_m) * float(np.clip(R_odom_body[2, 2], MIN_COS_TILT, 1.0))


class Nearest:
    """The latest samples of a scalar sensor (range, compass) and the value nearest a frame's time: the
    closest sample within ``max_dt_ns`` on either side, the earlier on a tie (as the index-based replay of a
    recording chose it). Without ``lookahead`` (live) only samples already received count."""

    def __init__(self, present: bool, lookahead: bool, max_dt_ns: int = 1_000_000_000, keep: int = 64) -> None:
        self.present = present
        self.lookahead = lookahead
        self.max_dt_ns = max_dt_ns
        self._t: deque[int] = deque(maxlen=keep)
        self._v: deque[float] = deque(maxlen=keep)

    def push(self, t_ns: int, value: float) -> None:
        if self._t and t_ns <= self._t[-1]:
            return  # a repeated stamp: the index-based replay found the first of equal stamps
        self._t.append(int(t_ns))
        self._v.append(float(value))

    def resolved(self, t_ns: int, now_ns: int) -> bool:
        """True once no sample still to come (timestamp >= ``now_ns``) can be nearer ``t_ns`` than those seen."""
        if not self.present or not self.lookahead:
            return True
        if self._t and self._t[-1] >= t_ns:
            return True
        if now_ns > t_ns + self.max_dt_ns:
            return True
        return bool(self._t) and t_ns - self._t[-1] <= self.max_dt_ns and now_ns >= 2 * t_ns - self._t[-1]

    def value(self, t_ns: int) -> float | None:
        if not self._t:
            return None
        ts = list(self._t)
        j = bisect.bisect_left(ts, t_ns)
        cands = [k for k in (j - 1, j) if 0 <= k < len(ts)]
        k = min(cands, key=lambda k: abs(ts[k] - t_ns))
        if abs(ts[k] - t_ns) > self.max_dt_ns:
            return None
        return self._v[k]
