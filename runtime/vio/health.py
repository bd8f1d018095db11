"""The flight's own noise level of the VIO window's reprojection residual, and the reset threshold derived from it.

Pure math, no GTSAM: :class:`ResidualLevel` is fed the window's *typical* reprojection residual once per keyframe
(``Backend._check_images``: the residual whose Huber loss is the window's mean) and says whether it is out of
line with what this flight's healthy windows showed so far.

Why not a pixel constant: a window explains its images to within the tracker's noise, and that noise belongs to
the sensor and the scene (lens, resolution, blur, texture), not to the estimator. On our renderer healthy
windows sit at 0.57 px median (99th percentile 1.34 px, at most 1.74 px over the 24 runs of the VIO matrix), so a
4 px constant looked safe there; an independent flight's healthy window at 6.6 px crossed it 5 s in and reset.
A diverging window is told apart by its *growth* against its own flight: in the divergence of
``tests/test_vio_health.py`` the typical residual went from ~0.5 px to 5 px within 1.6 s and to 50 px later, while
every healthy window stays within a small factor of the flight's median.

The threshold (``BackendConf``):

    threshold = min(ceiling, max(floor, ratio * median, track_ratio * tracking))

``median`` over the last ``window_residual_history`` window residuals that passed (a residual over the threshold
never enters the history), ``tracking`` the median of the frontend's frame-to-frame tracking noise at the last ten
keyframes (``FrameTracks.track_noise_px``: measured on the images alone, so a divergence cannot raise it; a scene
where the tracker is noisier raises the threshold at once; ``track_ratio`` 15 is 1.5x the largest ratio of a healthy
window to it measured, 0.63 px over 0.065 px). Until ``window_residual_min_history`` windows have
passed the threshold is the ceiling (``max_window_residual_px``: a window that far off explains nothing, whatever
the sensor), so a flight's first windows set its level instead of a constant tuned on our renderer.

Measured (``tests/test_vio_health.py``, 160x128): healthy windows 0.2-0.65 px, the divergence 0.18, 0.46, 0.98,
1.6, 2.6, 4.0, 6.2, 9.6 px at 0.8 s keyframes and resets 8.0 s in. The floor is the landmark gate
(``max_reproj_px``, 4 px): a typical residual under what a single observation may have is never called inconsistent,
so on a clean flight the check is as strict as the former 4 px constant, and it rises with a noisier flight's level
(a floor of 2 px reset that divergence 6.4 s in, but left a healthy window of our matrix, at most 1.74 px, only a
1.15x margin: a renderer-tuned number again). A spread
term (median + k MAD) was tried and dropped: on that divergence it learned the growth itself (MAD 1 px after five
keyframes) and let the window run to 30 px. The history outlives the estimator's resets: it measures the sensor and
the scene, not a window.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from runtime.vio.conf import BackendConf


class ResidualLevel:
    """Running robust level (median, MAD) of the window residual and the threshold of ``BackendConf``."""

    def __init__(self, conf: BackendConf) -> None:
        self.conf = conf
        self._history: deque[float] = deque(maxlen=max(int(conf.window_residual_history), 1))
        self._tracking: deque[float] = deque(maxlen=10)
        self.threshold_px = self._threshold()

    def add_tracking(self, noise_px: float) -> None:
        """The frontend's measured tracking noise at a keyframe (``FrameTracks.track_noise_px``)."""
        if np.isfinite(noise_px):
            self._tracking.append(float(noise_px))

    @property
    def tracking_px(self) -> float | None:
        return float(np.median(self._tracking)) if self._tracking else None

    @property
    def median_px(self) -> float | None:
        """The median of the passed residuals so far (None before the first)."""
        return float(np.median(self._history)) if self._history else None

    def _threshold(self) -> float:
        c = self.conf
        if len(self._history) < c.window_residual_min_history:
            return float(c.max_window_residual_px)
        track = c.window_residual_track_ratio * float(np.median(self._tracking)) if self._tracking else 0.0
        level = c.window_residual_ratio * float(np.median(self._history))
        return float(min(c.max_window_residual_px, max(c.window_residual_floor_px, level, track)))

    def exceeds(self, residual_px: float) -> bool:
        """Whether ``residual_px`` is over the threshold of the history so far; a residual within it joins it."""
        self.threshold_px = self._threshold()
        over = residual_px > self.threshold_px
        if not over:
            self._history.append(float(residual_px))
        return over

    def describe(self) -> str:
        """How the threshold came about, for a reset's reason."""
        med = self.median_px
        if med is None or len(self._history) < self.conf.window_residual_min_history:
            return f"{self.threshold_px:.1f} px (the ceiling, before the flight's own level is known)"
        track = f", tracker noise {self.tracking_px:.3f} px" if self._tracking else ""
        return f"{self.threshold_px:.1f} px (this flight's healthy windows: median {med:.2f} px over " \
               f"{len(self._history)} keyframes{track})"
