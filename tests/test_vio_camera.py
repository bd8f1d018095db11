"""The camera model the VIO undistorts its tracks with comes from the flight's EuRoC ``sensor.yaml``
(``distortion_model`` / ``distortion_coefficients``), and the frontend's undistorted tracks agree with it."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.camera import PinholeRadTan
from runtime.errors import FlightFormatError
from runtime.vio.frontend import Frontend

BASE = {"resolution": [640, 512], "intrinsics": [268.5, 268.5, 319.5, 255.5]}


def test_distortion_model_and_coefficients_are_read() -> None:
    cam = PinholeRadTan.from_dict({**BASE, "distortion_model": "radial-tangential",
                                   "distortion_coefficients": [-0.06, 0.008, 0.0, 0.0]})
    assert (cam.k1, cam.k2) == (-0.06, 0.008)
    # plumb_bob's five coefficients with k3 = 0 are the same model
    assert PinholeRadTan.from_dict({**BASE, "distortion_model": "plumb_bob",
                                    "distortion_coefficients": [-0.06, 0.008, 0, 0, 0]}).k1 == -0.06
    # "none": the pixels are undistorted, whatever coefficients are listed
    assert not PinholeRadTan.from_dict({**BASE, "distortion_model": "none",
                                        "distortion_coefficients": [-0.06, 0.008, 0, 0]}).dist.any()
    with pytest.raises(FlightFormatError, match="k3"):
        PinholeRadTan.from_dict({**BASE, "distortion_coefficients": [-0.06, 0.008, 0, 0, 0.01]})
    with pytest.raises(FlightFormatError, match="distortion_model"):
        PinholeRadTan.from_dict({**BASE, "distortion_model": "equidistant", "distortion_coefficients": [0, 0, 0, 0]})


def test_frontend_undistorts_tracks_with_the_flight_camera() -> None:
    """Pixels of known rays through the lens (``project``) come back from the frontend's undistortion as the
    pinhole pixels of those rays, to well under the tracker's noise, out to the corners of a 100-degree view."""
    cam = PinholeRadTan.from_hfov(640, 512, 100.0, distortion=(-0.06, 0.008, 0.0, 0.0))
    rng = np.random.default_rng(0)
    xy = rng.uniform([-1.1, -0.85], [1.1, 0.85], (400, 2))
    px = cam.project(np.hstack([xy, np.ones((len(xy), 1))]))
    inside = (px[:, 0] >= 0) & (px[:, 0] < 640) & (px[:, 1] >= 0) & (px[:, 1] < 512)
    uv = Frontend(cam)._undistort(px[inside].astype(np.float32))
    pinhole = xy[inside] * [cam.fu, cam.fv] + [cam.cu, cam.cv]
    assert inside.sum() > 200
    assert np.abs(uv - pinhole).max() < 1e-3  # float32 pixels: ~1e-4 px
    # and the distortion matters there: ignoring it would be pixels off at the edges
    assert np.abs(px[inside] - pinhole).max() > 5.0
