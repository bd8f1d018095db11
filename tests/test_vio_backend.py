"""The backend's pose marginal read off the Bayes tree's root (``Backend._window_marginal``) is the one
``gtsam.Marginals`` computes."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X
from vio_helpers import camera, flight_events, load_texture

from runtime.vio.conf import make_conf
from runtime.vio.pipeline import VioEstimator


@pytest.fixture(scope="module")
def tracking(pix4d_ortho):
    """An estimator a few seconds into a synthetic flight (a window with a marginal prior in it)."""
    tex, gsd = load_texture(pix4d_ortho)
    _, _, events = flight_events(tex, gsd, duration_s=5.0, seed=3)
    vio = VioEstimator(camera(), make_conf("default"))
    for kind, t, payload in events:
        vio.feed(kind, t, payload)
    assert vio.backend.started and vio.stats.resets == 0 and vio.backend.k >= 6
    return vio


def test_pose_marginal_is_gtsams(tracking):
    be = tracking.backend
    est = be.smoother.calculateEstimate()
    ours = be._window_marginal(est, X(be.k))
    ref = gtsam.Marginals(be.smoother.getFactors(), est).marginalCovariance(X(be.k))
    assert np.abs(ours - ref).max() <= 1e-6 * np.abs(ref).max()
    assert np.allclose(ours, ours.T) and np.linalg.eigvalsh(ours).min() > 0



def test_continuation_caps_the_damped_search(pix4d_ortho, monkeypatch):
    """A keyframe's first iteration may climb the damping to ``lambdaUpperBound``; the continuation gives up
    after ``lm_max_retries`` x10 steps; the last update only marginalises (``errorTol`` = inf ends its
    optimisation before it starts); the smoother's parameters are restored after every keyframe."""
    calls: list[tuple[int, float, float]] = []

    class Recording(gtsam.BatchFixedLagSmoother):  # type: ignore[misc]
        def update(self, *args):  # noqa: ANN002, ANN202 - pass-through
            p = self.params()
            calls.append((p.getMaxIterations(), p.getlambdaUpperBound(), p.getErrorTol()))
            return super().update(*args)

    monkeypatch.setattr(gtsam, "BatchFixedLagSmoother", Recording)
    tex, gsd = load_texture(pix4d_ortho)
    _, _, events = flight_events(tex, gsd, duration_s=4.0, seed=3)
    conf = make_conf("default", {"backend": {"lm_max_retries": 2}})
    vio = VioEstimator(camera(), conf)
    for kind, t, payload in events:
        vio.feed(kind, t, payload)
    assert isinstance(vio.backend.smoother, Recording) and vio.stats.resets == 0
    p = vio.backend.smoother.params()
    n_max, ub, lam0 = conf.backend.max_iterations, p.getlambdaUpperBound(), p.getlambdaInitial()
    # restored to what the backend set up (GTSAM's defaults for these two, whatever the GTSAM version)
    lm = gtsam.LevenbergMarquardtParams()
    assert p.getMaxIterations() == n_max and ub == lm.getlambdaUpperBound() and p.getErrorTol() == lm.getErrorTol()
    optimising = [(n, u) for n, u, tol in calls if tol == lm.getErrorTol()]
    continuations = [u for n, u in optimising if n == n_max - 1]
    assert continuations, "no keyframe needed a continuation: the test shows nothing"
    assert all(u == pytest.approx(lam0 * 100.0) for u in continuations)
    firsts = [u for n, u in optimising if n == 1 and u == ub]
    assert len(firsts) >= vio.backend.k  # each keyframe's first iteration kept the full search
    assert sum(tol == math.inf for _, _, tol in calls) == len(firsts)  # one marginalisation per keyframe
