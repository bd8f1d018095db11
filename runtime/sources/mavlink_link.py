"""Opening MAVLink links (pymavlink) from one URL syntax, and the autopilot clock.

URLs: ``udpout:HOST:PORT`` (send to the autopilot or a router), ``udpin:HOST:PORT`` (listen),
``tcp:HOST:PORT``, ``tcpin:HOST:PORT``, or a serial device ``/dev/ttyAMA0[:BAUD]`` (default 921600).
MAVLink 2 is used (``GPS_INPUT.yaw`` and the IMU ``id`` fields need it).
"""

from __future__ import annotations

import os
import re
from typing import Any

from runtime.errors import ConfigError

DEFAULT_BAUD = 921600
NETWORK_PREFIXES = ("udpout:", "udpin:", "udp:", "udpbcast:", "tcp:", "tcpin:")

# MAVLink ids this runtime uses (common.xml), written out so they read as what they are.
MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY = 197
MAV_COMP_ID_ONBOARD_COMPUTER = 191
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4


def mavutil() -> Any:
    """pymavlink's ``mavutil`` speaking MAVLink 2. pymavlink picks the wire protocol from the environment when
    its dialect module is loaded, so the variable is set here, just before, rather than at import time."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil as mu

    if getattr(mu, "mavlink", None) is None or mu.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
        mu.set_dialect("ardupilotmega")  # includes common.xml; re-reads MAVLINK20
    return mu


def parse_url(url: str) -> tuple[str, int | None]:
    """(pymavlink device string, baud or None for network links). Raises ConfigError for nonsense."""
    u = url.strip()
    if u.startswith(NETWORK_PREFIXES):
        if not re.fullmatch(r"[a-z]+:[^:\s]*:\d{1,5}", u):
            raise ConfigError("--mavlink", f"{url!r} is not PREFIX:HOST:PORT", hint="e.g. udpout:127.0.0.1:14550")
        return u, None
    m = re.fullmatch(r"(/dev/[^\s:,]+|COM\d+)(?:[:,](\d+))?", u)
    if m:
        return m.group(1), int(m.group(2) or DEFAULT_BAUD)
    raise ConfigError("--mavlink", f"{url!r} is not a MAVLink URL",
                      hint="udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT or /dev/ttyXXX:BAUD")


def connect(url: str, *, source_system: int = 1, source_component: int = MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY) -> Any:
    """An open pymavlink connection (``mavfile``)."""
    device, baud = parse_url(url)
    mu = mavutil()
    try:
        if baud is None:
            return mu.mavlink_connection(device, source_system=source_system, source_component=source_component,
                                         autoreconnect=True)
        return mu.mavlink_connection(device, baud=baud, source_system=source_system,
                                     source_component=source_component)
    except OSError as exc:
        raise ConfigError("--mavlink", f"cannot open {url!r}: {exc}",
                          hint="check the device/port and that no other process holds it") from None
