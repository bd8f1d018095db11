"""Scalar sensors the frame path reads at a frame's time (range finder, compass): the sample nearest it."""

from __future__ import annotations

import bisect
from collections import deque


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
