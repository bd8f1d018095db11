"""VIO regression on short synthetic flights over a real orthophoto, with drift bounds that have margin,
and robustness to textureless frames, dropped frames, IMU gaps and bad timestamps."""

from __future__ import annotations

import numpy as np
import pytest
from vio_helpers import camera, flight_events, load_texture

from runtime.types import VioStatus
from runtime.vio.conf import make_conf
from runtime.vio.metrics import drift
from runtime.vio.pipeline import VioEstimator
from runtime.vio.synthetic import Pattern


@pytest.fixture(scope="module")
def texture(pix4d_ortho):
    return load_texture(pix4d_ortho)


def _fly(texture, events, conf, traj, tamper=None):
    vio = VioEstimator(camera(), conf)
    est, gt, statuses = [], [], []
    for kind, t, payload in events:
        if tamper is not None:
            kind, t, payload = tamper(kind, t, payload)
            if kind is None:
                continue
        e = vio.feed(kind, t, payload)
        if e is not None:
            assert np.isfinite(e.T_odom_body).all() and np.isfinite(e.v_odom).all() and np.isfinite(e.cov_pose).all()
            statuses.append(e.status)
            if e.status in (VioStatus.TRACKING, VioStatus.DEGRADED):
                est.append(e.T_odom_body[:3, 3])
                gt.append(traj.pose(t * 1e-9)[:3, 3])
    return vio, np.array(est), np.array(gt), statuses


@pytest.mark.slow
@pytest.mark.parametrize(("with_range", "preset"), [(True, "realtime"), (False, "default")])
def test_drift_on_short_flight(texture, with_range, preset):
    """10 s, ~50 m of figure-eight at 50 m with a noisy IMU (hover start)."""
    tex, gsd = texture
    traj, _, events = flight_events(tex, gsd, duration_s=10.0, with_range=with_range, seed=3)
    conf = make_conf(preset, {"use_range": with_range})
    vio, est, gt, statuses = _fly(texture, events, conf, traj)
    assert vio.stats.resets == 0
    assert statuses.count(VioStatus.TRACKING) > 0.6 * len(statuses)  # the first ~3 s initialise
    window = vio.backend.smoother.getFactors()
    largest = max(window.at(i).size() for i in range(window.size()) if window.at(i) is not None)
    if preset == "realtime":
        # landmarks leave the window with their oldest keyframe: the marginal prior stays on a few poses (a
        # landmark outliving its keyframes made it a dense factor over ~160 landmarks, 300 ms per keyframe)
        assert largest < 30
    else:
        assert largest >= 30  # LAST_SEEN keeps long tracks, whose marginal is the dense factor
    rep = drift(est, gt)
    assert rep.distance_m > 40
    assert rep.drift_pct < 1.0, rep
    assert rep.scale_err_pct < 2.0, rep


@pytest.mark.slow
def test_vision_outage_blur_drops_and_bad_timestamps(texture):
    """1.5 s of blank frames, blurred frames, dropped frames, a duplicated and an out-of-order frame, a
    0.2 s IMU hole and duplicated IMU samples: the estimate degrades, says so, and recovers."""
    tex, gsd = texture
    traj, _, events = flight_events(tex, gsd, duration_s=12.0, seed=5)
    state = {"last_frame": None, "n": 0}

    def tamper(kind, t, payload):
        s = t * 1e-9
        if kind == "imu":
            if 9.0 < s < 9.2:
                return None, t, payload  # IMU hole
            if 9.5 < s < 9.6:
                return kind, t - 7_500_000, payload  # out of order (dropped by the buffer)
            return kind, t, payload
        if kind == "frame":
            state["n"] += 1
            if 5.0 < s < 6.5:
                payload = np.full_like(payload, 90)  # textureless (water, fog)
            elif 7.0 < s < 7.5:
                import cv2

                payload = cv2.blur(payload, (15, 1))  # motion blur
            elif 8.0 < s < 8.3 and state["n"] % 2:
                return None, t, payload  # dropped frames
            if 10.0 < s < 10.05 and state["last_frame"] is not None:
                return kind, state["last_frame"], payload  # duplicated timestamp
            state["last_frame"] = t
        return kind, t, payload

    vio, est, gt, statuses = _fly(texture, events, make_conf("default"), traj, tamper)
    assert VioStatus.DEGRADED in statuses
    assert statuses[-1] is VioStatus.TRACKING
    assert vio.stats.dropped_frames >= 1
    assert vio.imu.n_dropped >= 1
    rep = drift(est, gt)
    assert rep.drift_pct < 3.0, rep


def test_long_imu_gap_resets_and_continues(texture):
    tex, gsd = texture
    traj, _, events = flight_events(tex, gsd, duration_s=9.0, seed=7)

    def tamper(kind, t, payload):
        if kind == "imu" and 5.0 < t * 1e-9 < 6.0:
            return None, t, payload
        return kind, t, payload

    vio, est, gt, statuses = _fly(texture, events, make_conf("default"), traj, tamper)
    assert VioStatus.RESET in statuses
    assert vio.stats.resets >= 1
    assert statuses[-1] in (VioStatus.TRACKING, VioStatus.INITIALISING)
    assert np.all(np.linalg.norm(est - est[0], axis=1) < 500)  # bounded, no divergence


def test_keyframes_carry_images_for_vpr(texture):
    tex, gsd = texture
    traj, _, events = flight_events(tex, gsd, duration_s=4.0, seed=1)
    vio = VioEstimator(camera(), make_conf("default"))
    kfs = []
    for kind, t, payload in events:
        e = vio.feed(kind, t, payload)
        if e is not None and e.is_keyframe:
            kf = vio.last_keyframe
            assert kf is not None and kf.t_ns == t and kf.image.shape[:2] == (512, 640)
            kfs.append(kf)
    assert len(kfs) >= 5
    assert kfs[-1].agl_m is not None and abs(kfs[-1].agl_m - 50.0) < 5.0


@pytest.mark.slow
def test_starts_in_straight_cruise_with_a_barometer(texture):
    """In motion from the first frame, no rangefinder, a near-straight route (no manoeuvre to observe scale):
    the barometer's height over the take-off ground scales the flow velocity, so it initialises at once."""
    tex, gsd = texture
    traj, _, events = flight_events(tex, gsd, pattern=Pattern.STRAIGHT, duration_s=8.0, with_range=False,
                                    with_baro=True, hover_s=0.0, ramp_s=1e-3, t_start=1.0, seed=2)
    vio, est, gt, statuses = _fly(texture, events, make_conf("default", {"use_range": False}), traj)
    first = statuses.index(VioStatus.TRACKING)
    assert first / 24.0 < 3.0  # seconds to TRACKING: the alignment window, a few keyframes
    assert vio.stats.resets == 0
    rep = drift(est, gt)
    assert rep.distance_m > 40
    assert rep.drift_pct < 2.0, rep
    assert rep.scale_err_pct < 5.0, rep


@pytest.mark.slow
def test_rangefinder_holds_the_scale_in_straight_cruise(texture):
    """In motion from the first frame on an exactly straight, level, constant-velocity route with a rangefinder:
    the IMU observes no scale there, so the range must, through the ground chain that ties it to the landmarks
    (measured: scale error 0.18 %; with the range on the camera's z alone, preset ``no_ground``, 2.0 %, the
    landmarks then floating above the ground, as they settled 6 m high on a 1 km lawnmower at 80 m)."""
    import gtsam

    tex, gsd = texture
    traj, _, events = flight_events(tex, gsd, pattern=Pattern.STRAIGHT, duration_s=8.0, with_range=True,
                                    hover_s=0.0, ramp_s=1e-3, t_start=1.0, seed=2, weave_m=0.0)
    vio, est, gt, statuses = _fly(texture, events, make_conf("default"), traj)
    assert vio.stats.resets == 0 and vio.backend.ground_chain
    rep = drift(est, gt)
    assert rep.distance_m > 50
    assert rep.scale_err_pct < 1.0, rep
    assert rep.drift_pct < 0.5, rep
    # the landmarks lie on the true ground: the camera's height over them is the true 50 m, within 1 %
    window = vio.backend.smoother.calculateEstimate()
    keys = window.keys()  # a gtsam KeyVector (Values is not iterable)
    z_lm = [window.atPoint3(k)[2] for k in keys if chr(gtsam.Symbol(k).chr()) == "l"]
    assert len(z_lm) > 30
    height = vio._last.T_odom_body[2, 3] - float(np.median(z_lm))
    assert height == pytest.approx(50.0, rel=0.01)


@pytest.mark.slow
def test_straight_cruise_without_altitude_waits_for_excitation(texture):
    """In motion from the first frame, exactly straight, level and at constant velocity, no rangefinder or
    barometer: the IMU reads gravity only, so the scale is unobservable and the estimator must say so (stay
    INITIALISING, no pose with a made-up scale) rather than track."""
    tex, gsd = texture
    traj, _, events = flight_events(tex, gsd, pattern=Pattern.STRAIGHT, duration_s=7.0, with_range=False,
                                    hover_s=0.0, ramp_s=1e-3, t_start=1.0, seed=2, weave_m=0.0)
    conf = make_conf("default", {"use_range": False, "use_baro": False})
    vio, est, gt, statuses = _fly(texture, events, conf, traj)
    assert len(statuses) == 7 * 24 and set(statuses) == {VioStatus.INITIALISING}
    assert vio.stats.resets == 0 and len(est) == 0
    assert vio._align is not None and len(vio._align.samples) > 24  # the flow alignment did run, and refused


@pytest.mark.slow
def test_accelerating_start_without_altitude_initialises_with_the_right_scale(texture):
    """In motion and accelerating along a straight line (1.7 m/s^2), no rangefinder or barometer: the
    flow-inertial alignment observes the height, hence the scale, and the estimator starts with it."""
    tex, gsd = texture
    traj, _, events = flight_events(tex, gsd, pattern=Pattern.STRAIGHT, duration_s=8.0, with_range=False,
                                    hover_s=0.0, ramp_s=6.0, t_start=0.0, seed=2, weave_m=0.0)
    conf = make_conf("default", {"use_range": False, "use_baro": False})
    vio, est, gt, statuses = _fly(texture, events, conf, traj)
    first = statuses.index(VioStatus.TRACKING)
    assert first / 24.0 < 6.0  # measured 4.6 s: the alignment needs its excitation and 1.5 s of stability
    assert vio.stats.resets == 0
    rep = drift(est, gt)
    assert rep.distance_m > 15
    assert rep.drift_pct < 2.0, rep  # measured 0.31 %
    assert rep.scale_err_pct < 1.5, rep  # measured 0.42 % (2.6 % before the alignment was solved in 1 / h0)


@pytest.mark.slow
def test_weakly_excited_start_without_altitude_never_tracks_a_wrong_scale(texture):
    """In motion in a steady turn (0.8 m/s^2 centripetal), no rangefinder or barometer: over a few seconds the
    turn barely tells the height from a tilt of gravity. Whatever the estimator does, a TRACKING estimate
    must have the right scale (before the stability check it tracked from 9 s with a 70 % scale error)."""
    tex, gsd = texture
    traj, _, events = flight_events(tex, gsd, pattern=Pattern.CIRCLE, duration_s=10.0, with_range=False,
                                    hover_s=0.0, ramp_s=1e-3, t_start=1.0, seed=2, weave_m=0.0)
    conf = make_conf("default", {"use_range": False, "use_baro": False})
    vio, est, gt, statuses = _fly(texture, events, conf, traj)
    assert vio.stats.resets == 0
    if VioStatus.TRACKING in statuses:
        rep = drift(est, gt)
        assert rep.scale_err_pct < 5.0, rep
    else:
        assert set(statuses) == {VioStatus.INITIALISING}
