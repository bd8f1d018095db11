"""LiveSource: a video file standing in for the camera, and a pymavlink 'autopilot' on UDP loopback."""

from __future__ import annotations

import math
import socket
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from runtime.camera import PinholeRadTan
from runtime.errors import ConfigError
from runtime.sources import (
    AttitudeSample,
    BaroSample,
    CameraFrame,
    HeadingSample,
    ImuSample,
    RangeSample,
    mavlink_link,
    open_source,
)
from runtime.sources.live import ClockSync, LiveConf, LiveSource, attitude_to_R_enu_flu

W, H, FPS, N_FRAMES = 160, 96, 5.0, 8  # 1.6 s of video: the live window the streams share


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def video(tmp_path_factory: pytest.TempPathFactory, shared_data: Path) -> tuple[Path, list[np.ndarray]]:
    files = sorted((shared_data / "brighton_beach" / "images").glob("*.JPG"))[:N_FRAMES]
    frames = [cv2.resize(cv2.imread(str(f)), (W, H), interpolation=cv2.INTER_AREA) for f in files]
    path = tmp_path_factory.mktemp("video") / "cam.avi"
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (W, H))
    assert wr.isOpened()
    for f in frames:
        wr.write(f)
    wr.release()
    return path, [f[:, :, ::-1] for f in frames]


class FakeAutopilot(threading.Thread):
    """Sends HEARTBEAT (10 Hz, so the source hears one early in its short window), HIGHRES_IMU at 200 Hz,
    ATTITUDE at 50 Hz and a downward DISTANCE_SENSOR; records the commands it receives. Started before the
    source listens (what it sends until then is lost, as from a real autopilot), so no assertion depends on
    how soon a thread gets the CPU."""

    ROLL, PITCH, YAW = 0.1, 0.05, math.radians(30.0)
    ACC_FRD = (0.3, -0.2, -9.7)
    GYR_FRD = (0.01, 0.02, -0.03)

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        mu = mavlink_link.mavutil()
        self.conn = mu.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        self.stop = threading.Event()
        self.boot = time.monotonic()
        self.commands: list[Any] = []

    def run(self) -> None:
        i = 0
        mav = self.conn.mav
        while not self.stop.is_set():
            boot_us = int((time.monotonic() - self.boot) * 1e6)
            if i % 20 == 0:
                mav.heartbeat_send(2, 3, 0, 0, 4)  # quadrotor, ArduPilot
            mav.highres_imu_send(boot_us, *self.ACC_FRD, *self.GYR_FRD, 0, 0, 0, 1013.0, 0, 0, 20.0, 0x3F)
            if i % 4 == 0:
                mav.attitude_send(boot_us // 1000, self.ROLL, self.PITCH, self.YAW, 0, 0, 0)
            if i % 20 == 0:
                mav.distance_sensor_send(boot_us // 1000, 20, 8000, 4000, 0, 0, 25, 0)
            while (m := self.conn.recv_match(blocking=False)) is not None:
                if m.get_type() == "COMMAND_LONG":
                    self.commands.append(m)
            i += 1
            time.sleep(0.005)

    def close(self) -> None:
        self.stop.set()
        self.join(timeout=2)
        self.conn.close()


def test_live_camera_and_mavlink(video: tuple[Path, list[np.ndarray]]) -> None:
    path, frames = video
    port = _free_udp_port()
    cam = PinholeRadTan.from_hfov(W, H, 80.0, rate_hz=FPS)
    ap = FakeAutopilot(port)
    ap.start()
    src = open_source(camera_device=str(path), mavlink=f"udpin:127.0.0.1:{port}", camera=cam)
    try:
        assert isinstance(src, LiveSource) and src.live
        samples = list(src)  # ends when the video file does
    finally:
        src.close()
        # the rate request answers a heartbeat: wait until the autopilot has read it, not for a fixed time
        deadline = time.monotonic() + 10.0
        while not any(c.command == 511 for c in ap.commands) and time.monotonic() < deadline:
            time.sleep(0.02)
        ap.close()
    t = [s.t_ns for s in samples]
    assert t == sorted(t)
    got = [s for s in samples if isinstance(s, CameraFrame)]
    assert len(got) + src.stats["frames_dropped"] == N_FRAMES and len(got) >= N_FRAMES - 3
    for f in got:
        assert f.image.shape == (H, W, 3)
    err = np.abs(got[0].image.astype(int) - frames[0].astype(int)).mean()
    assert err < 8.0  # MJPEG of the same real photo, in RGB order
    imu = [s for s in samples if isinstance(s, ImuSample)]
    assert len(imu) > 50
    np.testing.assert_allclose(imu[0].accel, [0.3, 0.2, 9.7], atol=1e-5)  # FRD -> FLU
    np.testing.assert_allclose(imu[0].gyro, [0.01, -0.02, 0.03], atol=1e-6)
    # IMU stamps (autopilot boot time) are mapped onto the host clock the frames are stamped with.
    assert got[0].t_ns - 0.5e9 < imu[0].t_ns and imu[-1].t_ns < got[-1].t_ns + 0.5e9
    att = [s for s in samples if isinstance(s, AttitudeSample)]
    hdg = [s for s in samples if isinstance(s, HeadingSample)]
    assert att and hdg and hdg[0].heading_deg == pytest.approx(30.0, abs=1e-4)
    fwd = att[0].R_enu_body[:, 0]  # body x (forward) in ENU: heading 30 deg, nose 0.05 rad up
    p, y = FakeAutopilot.PITCH, FakeAutopilot.YAW
    np.testing.assert_allclose(fwd, [math.sin(y) * math.cos(p), math.cos(y) * math.cos(p), math.sin(p)], atol=1e-6)
    rng = [s for s in samples if isinstance(s, RangeSample)]
    assert rng and rng[0].range_m == pytest.approx(40.0)
    # The source asked the autopilot for the IMU at 200 Hz (SET_MESSAGE_INTERVAL, microseconds).
    req = {int(c.param1): c.param2 for c in ap.commands if c.command == 511}
    assert req.get(105) == pytest.approx(5000.0)


def test_clock_sync_min_filter_and_reboot() -> None:
    rng = np.random.default_rng(3)
    sync = ClockSync(window_s=5.0)
    offset = 1_700_000_000_000_000_000
    errs = []
    for i in range(2000):
        remote = i * 5_000_000
        host = remote + offset + int(rng.exponential(3e6))  # transport delay: positive, 3 ms mean
        errs.append(sync.observe(remote, host) - (remote + offset))
    assert np.abs(errs[200:]).max() < 1e6  # within 1 ms once the minimum has settled
    assert sync.resets == 0
    sync.observe(0, offset + 20_000_000_000)  # remote clock restarts (autopilot reboot)
    assert sync.resets == 1 and sync.offset_ns == offset + 20_000_000_000


def test_attitude_conversion_level_north() -> None:
    R = attitude_to_R_enu_flu(0.0, 0.0, 0.0)  # level, nose north
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)  # forward = north
    np.testing.assert_allclose(R @ [0, 0, 1], [0, 0, 1], atol=1e-12)  # FLU up = ENU up
    np.testing.assert_allclose(R @ [0, 1, 0], [-1, 0, 0], atol=1e-12)  # left = west


def test_live_errors(video: tuple[Path, list[np.ndarray]], tmp_path: Path) -> None:
    path, _ = video
    port = _free_udp_port()
    with pytest.raises(ConfigError, match="--camera-device"):
        LiveSource(str(tmp_path / "nope.avi"), f"udpin:127.0.0.1:{port}", PinholeRadTan.from_hfov(W, H))
    with pytest.raises(ConfigError, match="--camera"):
        open_source(camera_device=str(path), mavlink=f"udpin:127.0.0.1:{port}")
    with pytest.raises(ConfigError, match="--mavlink"):
        open_source(camera_device=str(path), camera=PinholeRadTan.from_hfov(W, H))
    # A calibration for another resolution is caught on the first frame.
    src = LiveSource(str(path), f"udpin:127.0.0.1:{port}", PinholeRadTan.from_hfov(640, 480),
                     conf=LiveConf(request_rates=False))
    try:
        with pytest.raises(ConfigError, match="160x96"):
            list(src)
    finally:
        src.close()


def test_record_live_source_to_flight(video: tuple[Path, list[np.ndarray]], tmp_path: Path) -> None:
    """The live source recorded with the converter's writer gives a flight the reader accepts."""
    from runtime.commands.convert import write_flight
    from runtime.flight import Flight

    path, _ = video
    port = _free_udp_port()
    ap = FakeAutopilot(port)
    ap.start()
    src = LiveSource(str(path), f"udpin:127.0.0.1:{port}", PinholeRadTan.from_hfov(W, H, 80.0, rate_hz=FPS))
    try:
        res = write_flight(src, tmp_path / "rec", source_name="live")
    finally:
        src.close()
        ap.close()
    fl = Flight.open(res.out)
    assert len(fl) == res.counts["cam0"] >= N_FRAMES - 3 and fl.camera.width == W
    assert len(fl.imu) == res.counts["imu0"] > 50
    np.testing.assert_allclose(fl.imu.accel[0], [0.3, 0.2, 9.7], atol=1e-5)
    assert fl.heading is not None and fl.range is not None
    np.testing.assert_allclose(fl.heading.values, 30.0, atol=1e-4)
    assert fl.frame_t_ns[0] >= fl.imu.t_ns[0] - 500_000_000  # one clock for all streams


def test_mavlink_decoder_units_preference_and_filters() -> None:
    from runtime.sources.live import G, MavlinkSensorDecoder

    mav = mavlink_link.mavutil().mavlink
    dec = MavlinkSensorDecoder(LiveConf())
    host = 1_765_000_000_000_000_000
    # RAW_IMU in milli-g and milli-rad/s, FRD: level at rest reads z = -1000 mG.
    raw = mav.MAVLink_raw_imu_message(1_000_000, 10, -20, -1000, 5, -6, 7, 0, 0, 0, 0, 0)
    (s,) = dec.handle(raw, host)
    assert isinstance(s, ImuSample)
    np.testing.assert_allclose(s.accel, [0.01 * G, 0.02 * G, G], rtol=1e-12)
    np.testing.assert_allclose(s.gyro, [0.005, 0.006, -0.007], rtol=1e-12)
    assert s.t_ns == host  # first message: offset = host - remote
    other_imu = mav.MAVLink_raw_imu_message(1_005_000, 0, 0, -1000, 0, 0, 0, 0, 0, 0, 1, 0)  # id 1
    assert dec.handle(other_imu, host) == []
    hi = mav.MAVLink_highres_imu_message(1_010_000, 0.1, 0.2, -9.8, 0.01, 0.02, 0.03, 0, 0, 0, 1013, 0, 0, 20, 0, 0)
    (s,) = dec.handle(hi, host + 10_000_000)
    np.testing.assert_allclose(s.accel, [0.1, -0.2, 9.8], rtol=1e-6)
    assert s.t_ns == host + 10_000_000
    # Once HIGHRES_IMU is seen, RAW_IMU duplicates of the same IMU are ignored.
    assert dec.handle(mav.MAVLink_raw_imu_message(1_015_000, 0, 0, -1000, 0, 0, 0, 0, 0, 0, 0, 0), host) == []
    # SCALED_PRESSURE (hPa) -> standard-atmosphere altitude; only a downward DISTANCE_SENSOR is a range.
    (b,) = dec.handle(mav.MAVLink_scaled_pressure_message(1020, 898.746, 0.0, 2000), host + 20_000_000)
    assert isinstance(b, BaroSample) and b.altitude_m == pytest.approx(1000.0, abs=0.5)
    fwd = mav.MAVLink_distance_sensor_message(1030, 20, 4000, 1500, 0, 0, 0, 0)  # orientation 0: forward
    assert dec.handle(fwd, host) == []
    out_of_range = mav.MAVLink_distance_sensor_message(1030, 20, 4000, 4500, 0, 0, 25, 0)
    assert dec.handle(out_of_range, host) == []
