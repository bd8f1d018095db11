"""Take-off from hover and hard stops: the flow check of the scale (runtime.vio.flowcheck), IMU shocks
(ImuBuffer.saturated), and a simulated take-off from hover with a consumer IMU and no calibration through the VIO."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from runtime.vio.conf import GateConf
from runtime.vio.flowcheck import FlowSample, ScaleGate
from runtime.vio.imu import ImuBuffer

H_M = 70.0  # height of the synthetic gate samples
RATE_HZ = 20.0


def _gate(scale: float, att_noise_rad: float, speed_mps: float, seed: int) -> ScaleGate:
    """The gate fed with 2.5 s of flow samples of a flight at ``speed_mps`` (accelerating to it from 60 %): the flow's
    error is what it is on a vibrating airframe, an attitude error at each frame (``att_noise_rad``, independent
    per frame) times the height, and the range's 5 cm; the VIO's displacement is the true one times ``scale``."""
    rng = np.random.default_rng(seed)
    conf = GateConf()
    t = np.arange(0.0, 2.5, 1.0 / RATE_HZ)
    v = speed_mps * (0.6 + 0.4 * t / t[-1])
    p = np.column_stack([np.cumsum(v) / RATE_HZ, np.zeros_like(t)])
    theta = rng.normal(0.0, att_noise_rad, (len(t), 2))
    k = int(round(conf.baseline_s * RATE_HZ))
    gate = ScaleGate(conf)
    for j in range(k, len(t)):
        d_true = p[j] - p[j - k]
        d_flow = d_true + H_M * (theta[j] - theta[j - k])
        gate.add(FlowSample(int(t[j - k] * 1e9), int(t[j] * 1e9), d_flow, scale * d_true,
                            H_M + float(rng.normal(0.0, 0.05))))
    return gate


@pytest.mark.parametrize("att_noise_rad", [1e-3, 3e-3], ids=["measured", "3x-noisier"])
def test_gate_passes_the_right_scale_and_refuses_a_wrong_one(att_noise_rad: float) -> None:
    # 1 mrad: the de-rotation error per frame measured on the independent flights (+-0.4 px per 50 ms pair at 70 m,
    # f 270 px, shared by two frames); 3x that is a healthy but noisier sensor: it must not trip the gate either
    right = [_gate(1.0, att_noise_rad, 7.0, s).evaluate() for s in range(40)]
    wrong = [_gate(1.3, att_noise_rad, 7.0, s).evaluate() for s in range(40)]
    assert all(r is not None and r.observable for r in right + wrong)
    false_alarms = sum(not r.consistent for r in right if r is not None)
    assert false_alarms <= 2, false_alarms  # a 3-sigma gate: ~1 % expected, 2 of 40 allowed
    assert all(r is not None and not r.consistent for r in wrong)
    # its scale estimate is the VIO's over the flow's along the track
    assert abs(np.median([r.scale for r in wrong if r is not None]) - 1.3) < 0.03


def test_gate_does_not_pass_at_rest() -> None:
    # at hover the scale is not observed: the first start must wait for motion, whatever the agreement
    r = _gate(1.0, 1e-3, 0.0, 0).evaluate()
    assert r is not None and r.consistent and not r.observable


def test_gate_needs_a_full_window() -> None:
    gate = _gate(1.0, 1e-3, 7.0, 0)
    short = ScaleGate(gate.conf)
    for s in list(gate.samples)[:5]:
        short.add(s)
    assert short.evaluate() is None and gate.evaluate() is not None


def _buffer(spikes: dict[int, float]) -> ImuBuffer:
    """200 Hz hover samples with the gyro's x rate set to ``spikes[i]`` at sample ``i``."""
    buf = ImuBuffer()
    for i in range(200):
        g = np.array([spikes.get(i, 0.01), 0.0, 0.0])
        buf.add(int(i * 5e6), g, np.array([0.0, 0.0, 9.81]))
    return buf


def test_saturated_span_covers_the_ringing_around_a_clip() -> None:
    full = np.radians(2000.0)
    buf = _buffer({98: 8.0, 99: 20.0, 100: 40.0, 101: 36.0, 102: 15.0, 103: 5.0, 104: 1.0})
    span = buf.saturated(int(95 * 5e6), int(110 * 5e6), 16 * 9.81, full)
    # the clipped samples (100, 101) and the ringing beyond a tenth of the range either side (98, 99, 102, 103)
    assert span == (int(98 * 5e6), int(103 * 5e6))
    # a hard manoeuvre within the range is no shock
    assert _buffer({100: 30.0}).saturated(0, int(199 * 5e6), 16 * 9.81, full) is None


@pytest.mark.parametrize("accel,decel", [(1.5, 9.8), (4.0, 5.0)])
def test_simulated_route_hovers_takes_off_and_stops_at_the_set_accelerations(accel: float, decel: float) -> None:
    from mapbuild.simulate.config import Pattern, TrajectoryConf
    from mapbuild.simulate.trajectory import Area, build

    conf = TrajectoryConf(pattern=Pattern.RANDOM, speed_mps=10.0, duration_s=40.0, start_hover_s=3.0,
                          start_accel_mps2=accel, end_hover_s=3.0, end_decel_mps2=decel)
    traj = build(conf, Area(-600.0, 600.0, -600.0, 600.0), 100.0, np.random.default_rng(0))
    t = np.arange(0.0, traj.duration, 0.01)
    speed = np.linalg.norm(traj.derivative(t, 1)[:, :2], axis=1)
    along = np.gradient(speed, t)  # the along-track acceleration
    assert traj.duration == pytest.approx(40.0, abs=0.05)
    assert speed[t < 3.0].max() < 0.05 and speed[t > traj.duration - 3.0].max() < 0.05  # hover at both ends
    assert speed[(t > 15.0) & (t < 25.0)].min() > 9.0  # cruise between
    assert along.max() == pytest.approx(accel, rel=0.1) and -along.min() == pytest.approx(decel, rel=0.1)


# --- a simulated take-off from hover through the VIO ----------------------------------------------------------------
SPEED = 6.0


@pytest.fixture(scope="module")
def takeoff(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from mapbuild.simulate import run as simulate
    from mapbuild.synthmap import SynthMapConf
    from mapbuild.synthmap import run as synth

    d = tmp_path_factory.mktemp("vio_takeoff")
    ortho = synth(SynthMapConf(size_m=400.0, seed=3, origin=(500000.0, 5300000.0)), d / "a.tif")
    return Path(simulate({
        "trajectory": {"pattern": "eight", "altitude_m": 60.0, "speed_mps": SPEED, "length_m": 200.0,
                       "duration_s": 16.0, "start_hover_s": 2.0, "start_accel_mps2": 2.5, "end_hover_s": 3.0,
                       "end_decel_mps2": 9.8},
        # 320x256: at 160x128 the VIO of this start diverges while initialising (it then never passes the check:
        # the right outcome, but not what this test is about)
        "camera": {"rate_hz": 10.0, "width": 320, "height": 256, "image_format": "jpg"},
        "imu": {"grade": "consumer", "accel_calibration": False},
        "seed": 5}, ortho, d / "flight"))


def test_takeoff_from_hover_tracks_at_the_right_scale_and_survives_the_hard_stop(takeoff: Path) -> None:
    from runtime.flight import Flight
    from runtime.types import VioStatus
    from runtime.vio.conf import make_conf
    from runtime.vio.pipeline import VioEstimator, conf_for_flight, flight_acc_bias, flight_events

    fl = Flight.open(takeoff)
    assert flight_acc_bias(fl) is None  # no calibration: the bias must come from the data
    gt = fl.groundtruth
    assert gt is not None and gt.v_enu is not None
    vio = VioEstimator(fl.camera, conf_for_flight(make_conf("default"), fl))
    first: tuple[int, float, float] | None = None  # (t, estimated speed, true speed) at the first TRACKING
    statuses, end_speeds = [], []
    t_stop = int(gt.t_ns[0] + (16.0 - 3.0 + 0.5) * 1e9)  # half a second into the final hover
    for kind, t, payload in flight_events(fl):
        e = vio.feed(kind, t, payload)
        if e is None:
            continue
        i = min(int(np.searchsorted(gt.t_ns, t)), len(gt.t_ns) - 1)
        statuses.append(e.status)
        if first is None and e.status is VioStatus.TRACKING:
            first = (t, float(np.linalg.norm(e.v_odom[:2])), float(np.linalg.norm(gt.v_enu[i, :2])))
        if t > t_stop:
            end_speeds.append(float(np.linalg.norm(e.v_odom[:2])))
    assert first is not None, vio.stats.reasons
    _, v_est, v_true = first
    # tracking is reported only at speed (the scale is not observed at hover) and with the right scale
    assert v_true > 1.0 and abs(v_est / v_true - 1.0) < 0.1, (first, vio.stats.first_pass)
    # the 1 g stop and the hover are normal flight: no reset, no IMU shock, and the stop was tracked
    assert vio.stats.resets == 0 and vio.stats.shocks == 0, vio.stats.reasons
    assert VioStatus.RESET not in statuses
    assert end_speeds and max(end_speeds) < 0.5, end_speeds
