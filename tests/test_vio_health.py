"""The VIO resets a window that no longer explains its images (``Backend._check_images``), and does not on
healthy flights.

The divergence is the real one found while tuning the smoother (``Backend._optimise``): with the continuation's
damped search capped at a fixed 1e-2, the first windows of this simulated 160x128 flight were marginalised
before they converged and the scale grew tenfold at ordinary speeds and biases (drift ~100 %), with no reset.
Here the cap is forced the same way (the first iteration reports no damped trials), until the first reset.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from vio_helpers import fly_flight

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from mapbuild.simulate import Pattern
    from mapbuild.simulate import run as simulate
    from mapbuild.synthmap import SynthMapConf
    from mapbuild.synthmap import run as synth

    d = tmp_path_factory.mktemp("vio_health")
    ortho = synth(SynthMapConf(size_m=400.0, seed=3, origin=(500000.0, 5300000.0)), d / "a.tif")
    return Path(simulate({"trajectory": {"pattern": Pattern.EIGHT, "altitude_m": 60.0, "speed_mps": 6.0,
                                         "duration_s": 20.0, "length_m": 200.0},
                          "camera": {"rate_hz": 10.0, "width": 160, "height": 128}, "seed": 4}, ortho, d / "flight"))


class _NoDampedTrials:
    """A smoother result whose first iteration reports no damped trials: ``_optimise`` then caps the
    continuation's search at ``lm_max_retries`` decades, the fixed cap that let the windows diverge."""

    def __init__(self, result: Any) -> None:
        self._result = result

    def getIntermediateSteps(self) -> int:  # noqa: N802 - GTSAM's name
        return 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._result, name)


def _fly(path: Path, monkeypatch: pytest.MonkeyPatch, backend: dict[str, Any], *, fault: bool = True,
         use_range: bool = True) -> tuple[Any, dict[str, float]]:
    """The flight through the VIO (barometer always fed; ``use_range``), with the capped-search ``fault`` until
    the first reset; the estimator and its drift report."""
    from runtime.flight import Flight
    from runtime.vio.backend import Backend
    from runtime.vio.conf import make_conf
    from runtime.vio.pipeline import VioEstimator, conf_for_flight

    if fault:
        bug = {"on": True}
        update, reset = Backend._update, VioEstimator._reset

        def capped(self: Backend, *args: Any, **kwargs: Any) -> Any:
            result = update(self, *args, **kwargs)
            return _NoDampedTrials(result) if bug["on"] else result

        def reset_clears_the_bug(self: VioEstimator, *args: Any, **kwargs: Any) -> Any:
            bug["on"] = False
            return reset(self, *args, **kwargs)

        monkeypatch.setattr(Backend, "_update", capped)
        monkeypatch.setattr(VioEstimator, "_reset", reset_clears_the_bug)
    fl = Flight.open(path)
    conf = conf_for_flight(make_conf("default", {"use_range": use_range, "use_baro": True, "backend": backend}), fl)
    vio = VioEstimator(fl.camera, conf)
    return vio, fly_flight(vio, fl, use_range=use_range)[0]


def test_without_the_check_the_capped_windows_diverge_silently(flight: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    vio, rep = _fly(flight, monkeypatch, {"max_window_residual_px": 0.0})
    assert vio.stats.resets == 0, vio.stats.reasons
    # The divergence's size is one seed's chaotic path (measured 106 % drift, 955 % scale error here); any
    # machine shows it far beyond a healthy track's (< 15 %).
    assert rep["drift_pct"] > 30.0 or rep["scale_pct"] > 50.0, rep


def test_a_window_that_contradicts_its_images_resets_and_the_track_recovers(
        flight: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    vio, rep = _fly(flight, monkeypatch, {})
    resets = [r for r in vio.stats.reasons if "reset" in r]
    # the check catches the diverging window (when exactly is the chaotic path's; one reset measured here)
    assert resets and "inconsistent with its images" in resets[0], resets
    # the reset re-measures the velocity; what is left is the diverged stretch before it
    assert rep["drift_pct"] < 20.0, rep  # measured 8.9 %; without the check > 100 %
    assert vio.backend.window_residual_px is not None and vio.backend.window_residual_px < 1.5


def test_the_check_does_not_fire_on_the_healthy_flight(flight: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from runtime.vio.backend import Backend

    seen: list[float] = []
    check = Backend._check_images

    def record(self: Backend, est: Any) -> None:
        check(self, est)
        if self.window_residual_px is not None:
            seen.append(self.window_residual_px)

    monkeypatch.setattr(Backend, "_check_images", record)
    for use_range in (True, False):
        vio, _ = _fly(flight, monkeypatch, {}, fault=False, use_range=use_range)
        assert vio.stats.resets == 0, vio.stats.reasons
    assert len(seen) > 40 and max(seen) < 2.0, (len(seen), max(seen))  # 4 px is the limit
