"""MavlinkOutput against a pymavlink endpoint on UDP loopback that decodes and checks every message."""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import pytest

from runtime.errors import ConfigError
from runtime.geo import LocalENU
from runtime.mavlink_out import (
    GPS_FIX_TYPE_3D_FIX,
    GPS_FIX_TYPE_NO_FIX,
    IGNORE_ALT,
    IGNORE_SPEED_ACCURACY,
    IGNORE_VEL_HORIZ,
    IGNORE_VEL_VERT,
    MavlinkOutput,
    MavlinkOutputConf,
    OutputMode,
    gps_week_ms,
)
from runtime.output import TrajectoryRow
from runtime.sources import mavlink_link
from runtime.types import FixStatus

T0 = 1_765_000_000_000_000_000  # Unix ns (December 2025)
ROW_DT = 1_000_000_000 // 24  # camera-rate rows
LAT0, LON0 = 46.8, -92.1


class Endpoint:
    """The autopilot's side: a pymavlink UDP listener on 127.0.0.1 that keeps every decoded message."""

    def __init__(self) -> None:
        mu = mavlink_link.mavutil()
        self.conn = mu.mavlink_connection("udpin:127.0.0.1:0")
        self.url = f"udpout:127.0.0.1:{self.conn.port.getsockname()[1]}"
        self.msgs: list[Any] = []

    def drain(self, expect: int, timeout_s: float = 3.0) -> list[Any]:
        """Read until ``expect`` non-heartbeat messages arrived (or the timeout), then a short quiet period."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = self.conn.recv_match(blocking=True, timeout=0.1)
            if m is None:
                if sum(x.get_type() != "HEARTBEAT" for x in self.msgs) >= expect:
                    break
                continue
            assert m.get_type() != "BAD_DATA", m
            self.msgs.append(m)
        return self.msgs

    def of(self, name: str) -> list[Any]:
        return [m for m in self.msgs if m.get_type() == name]

    def close(self) -> None:
        self.conn.close()


@pytest.fixture()
def endpoint() -> Any:
    ep = Endpoint()
    yield ep
    ep.close()


def _flight_rows() -> list[dict[str, Any]]:
    """25 s at 24 Hz: aligned until 8 s, lost 8-20 s (std growing), aligned again from 20 s."""
    rows = []
    enu = LocalENU(LAT0, LON0, 250.0)
    for i in range(25 * 24):
        s = i * ROW_DT / 1e9
        status = "lost" if 8.0 <= s < 20.0 else "aligned"
        std = 4.0 + (s - 8.0) * 1.5 if status == "lost" else 4.0
        e, n = 5.0 * s, 2.0 * s
        lat, lon, alt = (float(np.ravel(v)[0]) for v in enu.to_geodetic(np.array([[e, n, 10.0]])))
        rows.append({"t_ns": T0 + i * ROW_DT, "lat": lat, "lon": lon, "alt": alt, "std_e": std, "std_n": 0.8 * std,
                     "status": status, "velocity": (5.0, 2.0, 0.1)})
    return rows


def test_gps_input_fields_rate_and_no_fix(endpoint: Endpoint) -> None:
    rows = _flight_rows()
    out = MavlinkOutput(endpoint.url, OutputMode.GPS_INPUT, rate_hz=5.0)
    sent = [out.send(r["t_ns"], r["lat"], r["lon"], r["alt"], r["std_e"], r["std_n"], r["status"], r["velocity"])
            for r in rows]
    out.close()
    endpoint.drain(sum(sent))
    gps = endpoint.of("GPS_INPUT")
    assert len(gps) == sum(sent) == out.counts["sent"]  # loopback loses nothing: every message is checked
    assert out.counts["rate_limited"] == len(rows) - sum(sent)
    hb = endpoint.of("HEARTBEAT")
    assert hb and all(m.get_srcComponent() == mavlink_link.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY for m in hb)

    by_t = {r["t_ns"] // 1000: r for r in rows}
    expected_valid = {}
    for r in rows:  # the policy, restated: a fix exactly while aligned, never while lost
        expected_valid[r["t_ns"] // 1000] = r["status"] == "aligned"
    prev = None
    for m in gps:
        r = by_t[m.time_usec]
        week, week_ms = gps_week_ms(r["t_ns"])
        assert (m.time_week, m.time_week_ms) == (week, week_ms)
        if expected_valid[m.time_usec]:
            h_acc = math.hypot(r["std_e"], r["std_n"])
            assert m.fix_type == GPS_FIX_TYPE_3D_FIX
            assert m.lat == round(r["lat"] * 1e7) and m.lon == round(r["lon"] * 1e7)
            assert m.alt == pytest.approx(r["alt"], abs=1e-3)
            assert m.horiz_accuracy == pytest.approx(h_acc, rel=1e-6)
            assert m.hdop == pytest.approx(h_acc / 5.0, rel=1e-6)
            assert (m.ve, m.vn, m.vd) == pytest.approx((5.0, 2.0, -0.1), abs=1e-6)  # ENU -> NED
            assert m.ignore_flags == IGNORE_SPEED_ACCURACY
            assert m.satellites_visible >= 6
        else:
            assert m.fix_type == GPS_FIX_TYPE_NO_FIX and m.satellites_visible == 0 and m.lat == 0
        valid = m.fix_type == GPS_FIX_TYPE_3D_FIX
        if prev is not None:
            prev_t, prev_valid = prev
            if valid == prev_valid:
                assert m.time_usec - prev_t >= 200_000 - 1  # at most 5 Hz of measurement time
            else:
                # A change of validity goes out on the very row where it happens.
                changed = [t for t in sorted(by_t) if prev_t < t <= m.time_usec and expected_valid[t] == valid]
                assert changed[0] == m.time_usec
        prev = (m.time_usec, valid)
    fixes = [m for m in gps if m.fix_type == GPS_FIX_TYPE_3D_FIX]
    no_fix = [m for m in gps if m.fix_type == GPS_FIX_TYPE_NO_FIX]
    assert no_fix and fixes
    # Loss of fix on the first lost row (8 s), whatever the rate limit, and no fix until aligned again at 20 s.
    first_lost = next(r["t_ns"] for r in rows if r["status"] == "lost")
    assert no_fix[0].time_usec == first_lost // 1000 and 8.0 <= (first_lost - T0) / 1e9 < 8.0 + ROW_DT / 1e9
    assert all(by_t[m.time_usec]["status"] == "lost" for m in no_fix)
    regained = [m for m in fixes if m.time_usec > no_fix[-1].time_usec][0]
    assert (regained.time_usec * 1000 - T0) / 1e9 == pytest.approx(20.0, abs=ROW_DT / 1e9)
    before = [m for m in fixes if m.time_usec < no_fix[0].time_usec]
    after = [m for m in fixes if m.time_usec >= regained.time_usec]
    for period in (before, after):
        span_s = (period[-1].time_usec - period[0].time_usec) / 1e6
        assert 4.0 < (len(period) - 1) / span_s <= 5.0  # rate limit honoured and not starved


def test_gps_input_no_fix_before_alignment_and_when_inaccurate(endpoint: Endpoint) -> None:
    out = MavlinkOutput(endpoint.url, "gps_input", 10.0, conf=MavlinkOutputConf(max_horizontal_std_m=30.0))
    t = T0
    assert out.send(t, math.nan, math.nan, None, math.inf, math.inf, "dead_reckoning")
    assert out.send(t + 200_000_000, LAT0, LON0, None, 3.0, 3.0, "aligned")  # altitude unknown
    assert out.send(t + 400_000_000, LAT0, LON0, None, 40.0, 30.0, "aligned")  # 50 m: too inaccurate
    out.close()
    endpoint.drain(3)
    g = endpoint.of("GPS_INPUT")
    assert [m.fix_type for m in g] == [GPS_FIX_TYPE_NO_FIX, GPS_FIX_TYPE_3D_FIX, GPS_FIX_TYPE_NO_FIX]
    assert g[0].ignore_flags == 255
    assert g[1].ignore_flags == IGNORE_ALT | 4 | 128 | IGNORE_VEL_HORIZ | IGNORE_VEL_VERT | IGNORE_SPEED_ACCURACY
    assert g[1].horiz_accuracy == pytest.approx(math.hypot(3.0, 3.0), rel=1e-6)


def test_lost_is_no_fix_at_once_and_protection_level_is_the_accuracy(endpoint: Endpoint) -> None:
    out = MavlinkOutput(endpoint.url, OutputMode.GPS_INPUT, rate_hz=5.0)
    ms = 1_000_000
    sent = [
        out.send(T0, LAT0, LON0, 250.0, 3.0, 4.0, "aligned", hpl_m=12.5),
        out.send(T0 + 10 * ms, LAT0, LON0, 250.0, 3.0, 4.0, "lost", hpl_m=12.5),  # 10 ms later, same accuracy
        out.send(T0 + 20 * ms, LAT0, LON0, 250.0, 3.0, 4.0, "dead_reckoning"),
        out.send(T0 + 30 * ms, LAT0, LON0, 250.0, 3.0, 4.0, "aligned"),  # no protection level computed
        out.send(T0 + 40 * ms, LAT0, LON0, 250.0, 3.0, 4.0, "aligned", hpl_m=math.inf),  # unbounded
    ]
    out.close()
    assert sent == [True, True, False, True, True]  # validity changes go out at once; same validity is rate limited
    endpoint.drain(4)
    g = endpoint.of("GPS_INPUT")
    assert [m.fix_type for m in g] == [GPS_FIX_TYPE_3D_FIX, GPS_FIX_TYPE_NO_FIX, GPS_FIX_TYPE_3D_FIX,
                                       GPS_FIX_TYPE_NO_FIX]
    assert [m.time_usec for m in g] == [T0 // 1000, (T0 + 10 * ms) // 1000, (T0 + 30 * ms) // 1000,
                                        (T0 + 40 * ms) // 1000]
    assert g[0].horiz_accuracy == pytest.approx(12.5, rel=1e-6)  # the protection level, not the 5 m radial std
    assert g[0].hdop == pytest.approx(5.0 / 5.0, rel=1e-6)  # hdop stays the 1-sigma radial std / UERE
    assert g[1].lat == 0 and g[1].satellites_visible == 0 and g[1].ignore_flags == 255
    assert g[2].horiz_accuracy == pytest.approx(5.0, rel=1e-6) and g[2].hdop == pytest.approx(1.0, rel=1e-6)
    assert out.counts == {"sent": 4, "rate_limited": 1, "no_fix": 2}


def test_output_rows_carry_their_protection_level(endpoint: Endpoint) -> None:
    """The ``foundloc run --mavlink`` sink: a trajectory row's ``hpl_m`` is the accuracy the autopilot gets."""
    out = MavlinkOutput(endpoint.url, OutputMode.GPS_INPUT, rate_hz=5.0)
    rows = [TrajectoryRow(T0 + k * 300_000_000, LAT0, LON0, 0.0, 0.0, 6.0, 8.0, st, hpl_m=hpl)
            for k, (st, hpl) in enumerate([(FixStatus.ALIGNED, 42.0), (FixStatus.ALIGNED, None),
                                           (FixStatus.LOST, 42.0)])]
    assert [out.send_row(r) for r in rows] == [True, True, True]
    out.close()
    endpoint.drain(3)
    g = endpoint.of("GPS_INPUT")
    assert [m.fix_type for m in g] == [GPS_FIX_TYPE_3D_FIX, GPS_FIX_TYPE_3D_FIX, GPS_FIX_TYPE_NO_FIX]
    assert [m.horiz_accuracy for m in g[:2]] == pytest.approx([42.0, 10.0], rel=1e-6)
    assert [m.hdop for m in g[:2]] == pytest.approx([2.0, 2.0], rel=1e-6)
    assert all(m.ignore_flags & IGNORE_ALT for m in g[:2])  # the runtime's rows carry no altitude


def test_vision_sends_nothing_for_lost_rows(endpoint: Endpoint) -> None:
    out = MavlinkOutput(endpoint.url, OutputMode.VISION_POSITION_ESTIMATE, rate_hz=5.0)
    ms = 1_000_000
    sent = [out.send(T0 + k * 300 * ms, LAT0, LON0, 250.0, 3.0, 4.0, status)
            for k, status in enumerate(("aligned", "lost", "lost", "aligned"))]
    out.close()
    assert sent == [True, False, False, True]
    endpoint.drain(3)  # the origin and two estimates
    assert [m.usec for m in endpoint.of("VISION_POSITION_ESTIMATE")] == [T0 // 1000, (T0 + 900 * ms) // 1000]


def test_vision_position_estimate(endpoint: Endpoint) -> None:
    rows = _flight_rows()
    out = MavlinkOutput(endpoint.url, OutputMode.VISION_POSITION_ESTIMATE, rate_hz=4.0)
    sent = [out.send(r["t_ns"], r["lat"], r["lon"], r["alt"], r["std_e"], r["std_n"], r["status"]) for r in rows]
    out.close()
    endpoint.drain(sum(sent) + 1)
    origin = endpoint.of("SET_GPS_GLOBAL_ORIGIN")
    vis = endpoint.of("VISION_POSITION_ESTIMATE")
    assert len(vis) == sum(sent) == out.counts["sent"]
    assert origin and origin[0].latitude == round(rows[0]["lat"] * 1e7) and origin[0].target_system == 1
    enu = LocalENU(rows[0]["lat"], rows[0]["lon"], rows[0]["alt"])
    by_t = {r["t_ns"] // 1000: r for r in rows}
    prev_t = None
    for m in vis:
        r = by_t[m.usec]
        e, n, u = enu.to_enu(r["lat"], r["lon"], r["alt"])[0]
        assert (m.x, m.y, m.z) == pytest.approx((n, e, -u), abs=1e-3)  # local NED
        assert m.covariance[0] == pytest.approx(r["std_n"] ** 2, rel=1e-5)
        assert m.covariance[6] == pytest.approx(r["std_e"] ** 2, rel=1e-5)
        s = (m.usec * 1000 - T0) / 1e9
        assert r["status"] == "aligned"  # nothing for lost rows
        assert m.reset_counter == (1 if s >= 20.0 - 1e-6 else 0)  # the re-alignment jump resets the EKF
        if prev_t is not None:
            after_gap = m.usec - prev_t > 1_000_000  # the first fix after the no-fix period goes out at once
            assert after_gap or m.usec - prev_t >= 250_000 - 1  # at most 4 Hz otherwise
        prev_t = m.usec


def test_url_and_mode_errors() -> None:
    with pytest.raises(ConfigError, match="--mavlink"):
        mavlink_link.parse_url("udp://localhost")
    assert mavlink_link.parse_url("/dev/ttyAMA0:57600") == ("/dev/ttyAMA0", 57600)
    assert mavlink_link.parse_url("/dev/ttyACM0") == ("/dev/ttyACM0", mavlink_link.DEFAULT_BAUD)
    assert mavlink_link.parse_url("udpout:10.0.0.2:14550") == ("udpout:10.0.0.2:14550", None)
    with pytest.raises(ConfigError, match="--mavlink-mode"):
        MavlinkOutput("udpout:127.0.0.1:9", "nmea")
    with pytest.raises(ConfigError, match="--mavlink-rate"):
        MavlinkOutput("udpout:127.0.0.1:9", "gps_input", 0.0)


def test_gps_week() -> None:
    # GPS week 2396 starts on Sunday 2025-12-07 00:00:00 GPS time = 2025-12-06T23:59:42 UTC.
    assert gps_week_ms((1_765_065_600 - 18) * 1_000_000_000) == (2396, 0)
    assert gps_week_ms((1_765_065_600 - 18) * 1_000_000_000 - 1_000_000) == (2395, 604_800_000 - 1)
