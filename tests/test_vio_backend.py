"""The backend's pose marginal read off the Bayes tree's root (``Backend._window_marginal``) is the one
``gtsam.Marginals`` computes."""

from __future__ import annotations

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

