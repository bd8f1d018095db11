"""The health check's threshold follows the flight's own measured noise (``runtime.vio.health.ResidualLevel``):
a healthy but noisier window never fires, a growing residual does, at any noise level. Pure math on residual
sequences shaped like the measured ones (``runtime/vio/health.py``); the real divergence and the real flights are in
``tests/test_vio_health.py`` and ``tests/test_vio_consumer.py``."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.vio.conf import BackendConf
from runtime.vio.health import ResidualLevel


def _first_reset(level: ResidualLevel, residuals: list[float], tracking: float, in_a_row: int = 3) -> int | None:
    """Index of the keyframe at which ``in_a_row`` residuals in a row exceeded the threshold (as the backend)."""
    run = 0
    for i, r in enumerate(residuals):
        level.add_tracking(tracking)
        run = run + 1 if level.exceeds(r) else 0
        if run >= in_a_row:
            return i
    return None


@pytest.mark.parametrize("scale", [1.0, 4.0, 12.0])
def test_a_healthy_window_of_any_noise_level_never_fires(scale: float) -> None:
    """The measured healthy shape (0.2 -> 0.7 px over a flight, keyframe-to-keyframe jitter), scaled by a noisier
    sensor's factor: 12x puts it at 2.4-8.4 px, over the former 4 px constant, and it must not fire."""
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 1.0, 200)
    healthy = scale * (0.25 + 0.45 * np.sin(np.pi * t) ** 2) * rng.lognormal(0.0, 0.15, len(t))
    level = ResidualLevel(BackendConf())
    assert _first_reset(level, healthy.tolist(), tracking=0.065 * scale) is None
    if scale == 12.0:
        assert healthy.max() > 4.0  # the constant this replaces would have reset this healthy flight


@pytest.mark.parametrize("scale", [1.0, 4.0])
def test_a_growing_residual_fires_at_any_noise_level(scale: float) -> None:
    """The divergence of tests/test_vio_health.py (x1.6 per keyframe from its start), from a flight's first
    keyframes and after a healthy stretch, at the clean and a 4x noisier level: it resets once it is a few times
    over the flight's own level, and within a few keyframes of the growth starting."""
    grow = [scale * 0.18 * 1.6**k for k in range(14)]
    r0 = _first_reset(ResidualLevel(BackendConf()), grow, tracking=0.065 * scale)
    # three keyframes after it crosses the threshold (x1.6 each: 4 px x 1.6^3 = 16 px at the clean level)
    assert r0 is not None and grow[r0] < 16.0 * scale, (r0, grow)
    healthy = [scale * 0.5] * 30
    level = ResidualLevel(BackendConf())
    r1 = _first_reset(level, healthy + grow[3:], tracking=0.065 * scale)
    assert r1 is not None and r1 - 30 <= 8, r1  # x1.6 per keyframe: from 0.74 px to 3 in a row over the floor


def test_the_ceiling_bounds_a_flight_that_starts_wrong_and_zero_turns_the_check_off() -> None:
    level = ResidualLevel(BackendConf())
    assert _first_reset(level, [25.0] * 5, tracking=0.1) == 2  # before any history: the ceiling
    assert level.median_px is None  # nothing over the threshold enters the history
    off = ResidualLevel(BackendConf(max_window_residual_px=0.0))
    assert off.threshold_px == 0.0  # the backend skips the check when the ceiling is 0 (BackendConf)
