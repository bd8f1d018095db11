"""Position output to the autopilot over MAVLink: ``GPS_INPUT`` (a GPS substitute) or ``VISION_POSITION_ESTIMATE``.

``foundloc run --mavlink URL`` calls :meth:`MavlinkOutput.send` once per output row; this module decides
what the autopilot sees:

- Fix validity. A row is a fix only when its status is ``aligned``, its position and standard deviations
  are finite, its radial std is within ``max_horizontal_std_m``, and its protection level, when it has one,
  is finite. ``lost`` is never a fix, from its first row: the fusion or its integrity monitor says so when
  the position is in doubt, and a doubted position fused even briefly can pull the autopilot's EKF off
  with no sign of it. ``dead_reckoning`` (not yet anchored to the map) is never a fix either. Otherwise
  GPS_INPUT reports ``fix_type`` NO_FIX (the autopilot stops fusing it and can fail over) and vision
  output sends nothing (a vision message cannot say "no fix").
- Accuracy: ``horiz_accuracy`` is the row's horizontal protection level ``hpl_m`` (a radius the error is
  not expected to exceed) when it has one, else the EKF's 1-sigma radial error ``sqrt(std_e^2 + std_n^2)``
  (never optimistic for either axis). ``hdop = sqrt(std_e^2 + std_n^2) / uere_m`` in both cases, so HDOP
  keeps one meaning whether or not rows carry a protection level; vision messages carry the variances in
  their covariance field.
- Rate: at most ``rate_hz`` messages per second of *measurement* time (so a replay faster than real
  time is limited like the flight); a change of fix validity is sent at once.
- A ``HEARTBEAT`` per second of wall time, so routers (mavlink-router, MAVProxy) forward to us.
"""

from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass
from typing import Any

from runtime.errors import ConfigError
from runtime.geo import LocalENU
from runtime.output import TrajectoryRow
from runtime.sources import mavlink_link
from runtime.types import FixStatus

# GPS_INPUT_IGNORE_FLAGS (common.xml)
IGNORE_ALT = 1
IGNORE_HDOP = 2
IGNORE_VDOP = 4
IGNORE_VEL_HORIZ = 8
IGNORE_VEL_VERT = 16
IGNORE_SPEED_ACCURACY = 32
IGNORE_HORIZONTAL_ACCURACY = 64
IGNORE_VERTICAL_ACCURACY = 128

# GPS_FIX_TYPE (common.xml)
GPS_FIX_TYPE_NO_FIX = 1
GPS_FIX_TYPE_3D_FIX = 3

GPS_EPOCH_UNIX_S = 315_964_800  # 1980-01-06T00:00:00Z
GPS_LEAP_SECONDS = 18  # GPS - UTC since 2017-01-01 (no leap second announced since)
SECONDS_PER_WEEK = 604_800


class OutputMode(enum.Enum):
    GPS_INPUT = "gps_input"
    VISION_POSITION_ESTIMATE = "vision_position_estimate"


@dataclass(frozen=True)
class MavlinkOutputConf:
    rate_hz: float = 5.0
    max_horizontal_std_m: float = 100.0  # a worse fix is not a fix
    uere_m: float = 5.0  # user equivalent range error that turns accuracy into an HDOP the autopilot gates on
    satellites_visible: int = 10  # reported with a fix: autopilots' arming checks want >= 6
    vertical_std_m: float = 10.0  # reported when the caller gives no vertical std
    gps_id: int = 0
    target_system: int = 1  # for SET_GPS_GLOBAL_ORIGIN (vision mode)
    source_system: int = 1  # the vehicle's system id: a companion computer is a component of the vehicle
    source_component: int = mavlink_link.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY
    heartbeat_period_s: float = 1.0
    origin_repeats: int = 3  # SET_GPS_GLOBAL_ORIGIN is repeated with this many heartbeats (UDP may drop one)


def gps_week_ms(unix_ns: int) -> tuple[int, int]:
    """(GPS week, ms of week) of a Unix time."""
    gps_ms = (unix_ns // 1_000_000) - GPS_EPOCH_UNIX_S * 1000 + GPS_LEAP_SECONDS * 1000
    return int(gps_ms // (SECONDS_PER_WEEK * 1000)), int(gps_ms % (SECONDS_PER_WEEK * 1000))


def _looks_like_unix_ns(t_ns: int) -> bool:
    return t_ns > 1_000_000_000 * 1_000_000_000  # after 2001-09-09: a wall-clock stamp, not time since boot


class MavlinkOutput:
    """Rate-limited position output. ``send`` returns True when a message went out for this row."""

    def __init__(self, url: str, mode: OutputMode | str = OutputMode.GPS_INPUT, rate_hz: float | None = None, *,
                 conf: MavlinkOutputConf | None = None, connection: Any = None) -> None:
        try:
            self.mode = OutputMode(mode) if not isinstance(mode, OutputMode) else mode
        except ValueError:
            raise ConfigError("--mavlink-mode", f"{mode!r} is not one of {[m.value for m in OutputMode]}") from None
        c = conf or MavlinkOutputConf()
        if rate_hz is not None:
            c = MavlinkOutputConf(**{**c.__dict__, "rate_hz": float(rate_hz)})
        if not c.rate_hz > 0:
            raise ConfigError("--mavlink-rate", f"must be positive, got {c.rate_hz}")
        self.conf = c
        self.url = url
        self.conn = connection if connection is not None else mavlink_link.connect(
            url, source_system=c.source_system, source_component=c.source_component)
        self._min_dt_ns = int(round(1e9 / c.rate_hz))
        self._last_sent_ns: int | None = None
        self._last_valid: bool | None = None
        self._prev_status: FixStatus | None = None
        self._ever_aligned = False
        self._last_heartbeat = -math.inf
        self._origin: LocalENU | None = None
        self._origin_sent = 0
        self.reset_counter = 0
        self.counts = {"sent": 0, "rate_limited": 0, "no_fix": 0}

    # --- policy ---------------------------------------------------------------------------------------
    def _is_fix(self, lat: float, lon: float, std_e: float, std_n: float, status: FixStatus,
                hpl_m: float | None) -> bool:
        if status is not FixStatus.ALIGNED:
            return False
        if not all(math.isfinite(v) for v in (lat, lon, std_e, std_n)):
            return False
        if hpl_m is not None and not math.isfinite(hpl_m):
            return False  # an unbounded protection level: the error could be anything
        return math.hypot(std_e, std_n) <= self.conf.max_horizontal_std_m

    def _limited(self, t_ns: int, valid: bool) -> bool:
        if self._last_sent_ns is None or valid != self._last_valid or t_ns < self._last_sent_ns:
            return False
        return t_ns - self._last_sent_ns < self._min_dt_ns

    # --- output ---------------------------------------------------------------------------------------
    def heartbeat(self, *, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last_heartbeat < self.conf.heartbeat_period_s:
            return
        self._last_heartbeat = now
        self.conn.mav.heartbeat_send(mavlink_link.MAV_TYPE_ONBOARD_CONTROLLER, mavlink_link.MAV_AUTOPILOT_INVALID,
                                     0, 0, mavlink_link.MAV_STATE_ACTIVE)
        if self._origin is not None and self._origin_sent < self.conf.origin_repeats:
            self._send_origin()

    def _send_origin(self) -> None:
        o = self._origin
        assert o is not None
        self.conn.mav.set_gps_global_origin_send(self.conf.target_system, int(round(o.lat0 * 1e7)),
                                                 int(round(o.lon0 * 1e7)), int(round(o.alt0 * 1000)),
                                                 int(time.time() * 1e6))
        self._origin_sent += 1

    def send(self, t_ns: int, lat: float, lon: float, alt: float | None, std_e: float, std_n: float,
             status: FixStatus | str, velocity: tuple[float, float, float] | None = None, *,
             std_u: float | None = None, velocity_std: float | None = None, heading_deg: float | None = None,
             hpl_m: float | None = None) -> bool:
        """Report one output row. ``alt`` metres above MSL (None: unknown), ``velocity`` ENU m/s, ``hpl_m`` the
        row's horizontal protection level (None: not computed).

        Returns True when a message was sent, False when the rate limit (or, in vision mode, the lack of a
        fix) held it back.
        """
        st = FixStatus(status) if not isinstance(status, FixStatus) else status
        t_ns = int(t_ns)
        realigned = st is FixStatus.ALIGNED and self._ever_aligned and self._prev_status is not FixStatus.ALIGNED
        self._prev_status = st
        valid = self._is_fix(lat, lon, std_e, std_n, st, hpl_m)
        if realigned and valid:
            self.reset_counter = (self.reset_counter + 1) % 256  # the position jumps: let the EKF reset, not reject
        self._ever_aligned |= st is FixStatus.ALIGNED
        self.heartbeat()
        if self._limited(t_ns, valid):
            self.counts["rate_limited"] += 1
            return False
        if not valid:
            self.counts["no_fix"] += 1
        if self.mode is OutputMode.GPS_INPUT:
            self._gps_input(t_ns, lat, lon, alt, std_e, std_n, valid, velocity, std_u, velocity_std, heading_deg,
                            hpl_m)
        else:
            if not valid:
                self._last_valid = valid
                return False
            self._vision(t_ns, lat, lon, alt, std_e, std_n, std_u)
        self._last_sent_ns = t_ns
        self._last_valid = valid
        self.counts["sent"] += 1
        return True

    def send_row(self, r: TrajectoryRow) -> bool:
        """:meth:`send` of one output row, altitude unknown (the ``foundloc run --mavlink`` sink)."""
        return self.send(r.t_ns, r.lat, r.lon, None, r.std_e, r.std_n, r.status, hpl_m=r.hpl_m)

    def _gps_input(self, t_ns: int, lat: float, lon: float, alt: float | None, std_e: float, std_n: float,
                   valid: bool, velocity: tuple[float, float, float] | None, std_u: float | None,
                   velocity_std: float | None, heading_deg: float | None, hpl_m: float | None) -> None:
        c = self.conf
        week, week_ms = gps_week_ms(t_ns if _looks_like_unix_ns(t_ns) else time.time_ns())
        if not valid:
            flags = 255  # nothing in this message is usable
            self.conn.mav.gps_input_send(t_ns // 1000, c.gps_id, flags, week_ms, week, GPS_FIX_TYPE_NO_FIX,
                                         0, 0, 0.0, 99.99, 99.99, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 0)
            return
        h_std = math.hypot(std_e, std_n)
        h_acc = h_std if hpl_m is None else float(hpl_m)
        v_acc = c.vertical_std_m if std_u is None else float(std_u)
        flags = 0
        if alt is None or not math.isfinite(alt):
            flags |= IGNORE_ALT | IGNORE_VDOP | IGNORE_VERTICAL_ACCURACY
            alt = 0.0
        vn = ve = vd = 0.0
        if velocity is None:
            flags |= IGNORE_VEL_HORIZ | IGNORE_VEL_VERT | IGNORE_SPEED_ACCURACY
        else:
            ve, vn, vu = (float(v) for v in velocity)
            vd = -vu
            if velocity_std is None:
                flags |= IGNORE_SPEED_ACCURACY
        yaw_cdeg = 0  # 0 = not available; north is sent as 36000
        if heading_deg is not None and math.isfinite(heading_deg):
            yaw_cdeg = int(round(heading_deg % 360.0 * 100)) or 36000
        self.conn.mav.gps_input_send(
            t_ns // 1000, c.gps_id, flags, week_ms, week, GPS_FIX_TYPE_3D_FIX,
            int(round(lat * 1e7)), int(round(lon * 1e7)), float(alt),
            h_std / c.uere_m, v_acc / c.uere_m, vn, ve, vd,
            0.0 if velocity_std is None else float(velocity_std), h_acc, v_acc, c.satellites_visible, yaw_cdeg)

    def _vision(self, t_ns: int, lat: float, lon: float, alt: float | None, std_e: float, std_n: float,
                std_u: float | None) -> None:
        if self._origin is None:
            # The autopilot's EKF origin: its local NED frame is where vision positions live.
            self._origin = LocalENU(lat, lon, float(alt) if alt is not None and math.isfinite(alt) else 0.0)
            self._send_origin()
        o = self._origin
        has_alt = alt is not None and math.isfinite(alt)
        e, n, u = o.to_enu(lat, lon, alt if alt is not None and has_alt else o.alt0)[0]
        var_u = (self.conf.vertical_std_m if std_u is None else float(std_u)) ** 2 if has_alt else 1e6
        unknown_angle_var = math.pi**2  # attitude is not estimated here: the autopilot keeps its own
        cov = [0.0] * 21
        cov[0], cov[6], cov[11] = std_n**2, std_e**2, var_u  # x north, y east, z down
        cov[15], cov[18], cov[20] = unknown_angle_var, unknown_angle_var, unknown_angle_var
        self.conn.mav.vision_position_estimate_send(t_ns // 1000, float(n), float(e), float(-u), 0.0, 0.0, 0.0,
                                                    cov, self.reset_counter)

    def close(self) -> None:
        close = getattr(self.conn, "close", None)
        if close is not None:
            close()

    def __enter__(self) -> MavlinkOutput:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
