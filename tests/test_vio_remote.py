"""The VIO back end in its own process (``BackendConf.placement`` PROCESS, what ``foundloc run`` uses): the same
smoothed states as inline, keyframe frames that report the IMU prediction instead of waiting, and a child that
dies is started again through a reset."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest
from vio_helpers import camera, flight_events, load_texture

from runtime.types import VioStatus
from runtime.vio.conf import Placement, make_conf
from runtime.vio.metrics import drift
from runtime.vio.pipeline import VioEstimator
from runtime.vio.remote import RemoteBackend

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def texture(pix4d_ortho):
    return load_texture(pix4d_ortho)


def _fly(texture, placement: Placement, kill_at_s: float | None = None):
    tex, gsd = texture
    traj, _, events = flight_events(tex, gsd, duration_s=9.0, seed=3)
    vio = VioEstimator(camera(), make_conf("default", {"backend": {"placement": placement.value}}))
    rows, states = [], {}
    try:
        for kind, t, payload in events:
            if kill_at_s is not None and t * 1e-9 >= kill_at_s and isinstance(vio.backend, RemoteBackend):
                os.kill(vio.backend._proc.pid, signal.SIGKILL)
                vio.backend._proc.wait()
                kill_at_s = None
            e = vio.feed(kind, t, payload)
            if e is None:
                continue
            assert np.isfinite(e.T_odom_body).all() and np.isfinite(e.cov_pose).all()
            rows.append((t, e.T_odom_body[:3, 3].copy(), e.status, e.is_keyframe, traj.pose(t * 1e-9)[:3, 3]))
            kf = vio.keyframe_state
            if kf is not None:
                states[kf.t_ns] = kf.T_odom_body[:3, 3].copy()
    finally:
        vio.close()
    return vio, rows, states


@pytest.fixture(scope="module")
def inline(texture):
    return _fly(texture, Placement.INLINE)


def test_the_process_smooths_the_same_keyframes_as_inline(texture, inline) -> None:
    vio_i, rows_i, states_i = inline
    vio_p, rows_p, states_p = _fly(texture, Placement.PROCESS)
    assert isinstance(vio_p.backend, RemoteBackend) and vio_p.backend._proc.returncode == 0  # closed, not killed
    assert vio_i.stats.resets == vio_p.stats.resets == 0
    assert vio_p.stats.keyframes == vio_i.stats.keyframes  # the same keyframe decisions
    common = sorted(set(states_i) & set(states_p))
    assert len(common) >= len(states_i) - 2  # the last keyframe is still in the process at the end
    # the same back end on the same inputs: only the scale check's samples differ (taken at the prediction)
    assert max(float(np.linalg.norm(states_i[t] - states_p[t])) for t in common) < 0.05
    # a keyframe's own frame reports the IMU prediction from the keyframe before it
    gap = [float(np.linalg.norm(p - states_p[t])) for t, p, _, k, _ in rows_p if k and t in states_p]
    assert len(gap) >= len(common) - 2 and 0.0 < max(gap) < 0.1

    def track(rows):
        ok = [(p, g) for _, p, s, _, g in rows if s is VioStatus.TRACKING]
        return drift(np.array([p for p, _ in ok]), np.array([g for _, g in ok]))

    ri, rp = track(rows_i), track(rows_p)
    assert rp.distance_m > 0.8 * ri.distance_m  # tracking starts at most a keyframe later
    assert rp.rmse_m < 1.5 * ri.rmse_m + 0.05, (ri, rp)


def test_a_back_end_process_that_dies_is_started_again_through_a_reset(texture, inline) -> None:
    vio, rows, _ = _fly(texture, Placement.PROCESS, kill_at_s=5.0)
    assert isinstance(vio.backend, RemoteBackend) and vio.backend.restarts == 1
    assert vio.stats.resets >= 1 and any("back end process exited" in r for r in vio.stats.reasons)
    after = [s for t, _, s, _, _ in rows if t * 1e-9 > 5.0]
    assert VioStatus.RESET in after and after[-1] is VioStatus.TRACKING
    # the odometry frame stays continuous over the restart: no jump beyond the motion between frames
    steps = [float(np.linalg.norm(b[1] - a[1])) for a, b in zip(rows, rows[1:], strict=False) if a[0] * 1e-9 > 4.0]
    assert max(steps) < 2.0


def test_the_child_ends_with_its_owner_and_ignores_the_stop_signals() -> None:
    """``systemctl stop`` signals the whole group: the child stays for the parent to finish its outputs, and ends
    when the estimator owning it is closed or dropped (its pipe closes)."""
    import gc

    rb = RemoteBackend(camera(), make_conf("default"))
    kf = rb.start(0, np.eye(4), np.zeros(3), 1.0, 0.02, np.zeros(3), -50.0)
    assert kf.index == 0 and rb.started and rb.z_ground == -50.0
    proc = rb._proc
    for sig in (signal.SIGTERM, signal.SIGINT):
        os.kill(proc.pid, sig)
    assert rb.start(0, np.eye(4), np.zeros(3), 1.0, 0.02, np.zeros(3), -40.0).index == 0  # still serving
    del rb
    gc.collect()
    assert proc.wait(timeout=10) == 0


def test_a_busy_back_end_postpones_keyframes_instead_of_holding_frames(texture, inline) -> None:
    """Paced or live (``WhenBusy.DEFER``): while the back end's process cannot answer (stopped here for 1.5 s of
    flight, as a machine that falls behind would leave it), keyframes move to later frames, no frame waits, and the
    track stays as good as inline once it answers again."""
    import threading

    tex, gsd = texture
    traj, _, events = flight_events(tex, gsd, duration_s=9.0, seed=3)
    vio = VioEstimator(camera(), make_conf("default", {"backend": {"placement": "process", "when_busy": "defer",
                                                                   "defer_max_s": 3.0}}))
    assert isinstance(vio.backend, RemoteBackend)
    pid, stopped = vio.backend._proc.pid, False
    # should a frame wait after all, the child goes on again after a while (the count below then fails the test)
    safety = threading.Timer(60.0, lambda: os.kill(pid, signal.SIGCONT))
    rows = []
    try:
        for kind, t, payload in events:
            if not stopped and t * 1e-9 >= 5.0:
                os.kill(pid, signal.SIGSTOP)
                stopped = True
                safety.start()
                kf_before, deferred_before = vio.stats.keyframes, vio.stats.backend_deferred
            if stopped and t * 1e-9 >= 6.5 and not safety.finished.is_set():
                kf_stopped = vio.stats.keyframes - kf_before
                os.kill(pid, signal.SIGCONT)
                safety.cancel()
            e = vio.feed(kind, t, payload)
            if e is not None:
                rows.append((t, e.T_odom_body[:3, 3].copy(), e.status, traj.pose(t * 1e-9)[:3, 3]))
    finally:
        safety.cancel()
        os.kill(pid, signal.SIGCONT)
        vio.close()
    assert vio.stats.resets == 0 and vio.stats.backend_waits == 0  # no frame waited for the stopped child
    assert vio.stats.backend_deferred > deferred_before and kf_stopped <= 1  # one keyframe went in, then deferral
    assert all(s is VioStatus.TRACKING for t, _, s, _ in rows if t * 1e-9 > 5.0)
    assert vio.stats.keyframes >= inline[0].stats.keyframes - 4  # 1.5 s without new keyframes, then as before

    def rmse(rs):
        ok = [(p, g) for _, p, s, g in rs if s is VioStatus.TRACKING]
        return drift(np.array([p for p, _ in ok]), np.array([g for _, g in ok])).rmse_m

    ri = rmse([(t, p, s, g) for t, p, s, _, g in inline[1]])
    assert rmse(rows) < 1.5 * ri + 0.05, (ri, rmse(rows))


def _spiked(events, at_s: float, acc_z: float = 400.0):
    """The flight's events with one accelerometer sample beyond a consumer chip's 16 g range at ``at_s``."""
    done = False
    for kind, t, payload in events:
        if kind == "imu" and not done and t * 1e-9 >= at_s:
            payload, done = (payload[0], payload[1] + np.array([0.0, 0.0, acc_z])), True
        yield kind, t, payload


def test_a_prediction_across_clipped_imu_samples_is_not_tracking(texture) -> None:
    """A sample at the full-scale range is no measurement: the frames predicted across it are DEGRADED until a
    keyframe after it is smoothed, and a busy back end is then waited for, not deferred (its answer says whether
    the window took the sample)."""
    import threading

    # deferring for longer than the rest of the flight: only the clipped sample makes a keyframe wait

    tex, gsd = texture
    traj, _, events = flight_events(tex, gsd, duration_s=9.0, seed=3)
    vio = VioEstimator(camera(), make_conf("default", {"backend": {"placement": "process", "when_busy": "defer",
                                                                   "defer_max_s": 10.0}}))
    assert isinstance(vio.backend, RemoteBackend)
    pid = vio.backend._proc.pid
    resume = threading.Timer(2.0, lambda: os.kill(pid, signal.SIGCONT))  # the child answers again after a while
    statuses, stopped = [], False
    try:
        for kind, t, payload in _spiked(events, 5.1):
            if not stopped and t * 1e-9 >= 5.0:
                os.kill(pid, signal.SIGSTOP)
                stopped = True
                resume.start()
            e = vio.feed(kind, t, payload)
            if e is not None:
                statuses.append((t * 1e-9, e.status))
    finally:
        resume.cancel()
        os.kill(pid, signal.SIGCONT)
        vio.close()
    after = [s for t, s in statuses if t > 5.1]
    before = [s for t, s in statuses if 4.0 < t < 5.0]
    assert set(before) == {VioStatus.TRACKING}
    assert VioStatus.TRACKING not in after[:3] and vio.stats.backend_waits >= 1
    assert VioStatus.RESET not in after
