"""The VIO+IP baseline's known initial pose (the paper's Table II): the only part of the localizer that reads
ground truth."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from runtime.errors import ConfigError
from runtime.frames import quat_wxyz_to_R
from runtime.localize.query import grid_yaw_offset
from runtime.types import F64


def initial_pose_from_truth(flight: Any, pack: Any, t: int) -> tuple[F64, float]:
    """Map position and map yaw of the body at time ``t``, from the flight's ground truth."""
    gt = flight.groundtruth
    if gt is None:
        from runtime.flight.format import GROUNDTRUTH_COLUMNS

        # the flight's notes also count left-out sensor samples: only the truth's ones say why it is missing
        truth_notes = [n for n in getattr(flight, "notes", None) or [] if n.startswith("ground truth")]
        why = "; ".join(truth_notes) or "there is none"
        raise ConfigError("pipeline.baseline", f"vio-ip: {flight.path}: needs the known initial pose from "
                          f"state_groundtruth_estimate0/data.csv, columns {list(GROUNDTRUTH_COLUMNS[:8])}, and "
                          f"the geodetic origin of its sensor.yaml ({why})", hint="use another baseline")
    k = int(np.clip(np.searchsorted(gt.t_ns, t), 0, len(gt.t_ns) - 1))
    lat, lon, _ = gt.require_origin("the vio-ip baseline").to_geodetic(gt.p_enu[k][None])
    e, n = pack.from_lonlat(float(lon[0]), float(lat[0]))
    R = quat_wxyz_to_R(gt.q_wxyz[k])
    yaw_enu = math.atan2(R[1, 0], R[0, 0])
    return np.array([float(e), float(n)]), yaw_enu + grid_yaw_offset(pack, float(lat[0]), float(lon[0]))


def ip_alignment(initial: tuple[F64, float] | None, T_odom_body: F64) -> tuple[F64, float] | None:
    """The fusion's ``initial_pose`` (map position of the body, yaw of ``R_map_odom``) from the true pose."""
    if initial is None:
        return None
    en0, yaw_map_body = initial
    yaw_odom_body = math.atan2(T_odom_body[1, 0], T_odom_body[0, 0])
    return en0, yaw_map_body - yaw_odom_body


def truth_flight(source: Any, spec: Any) -> Any:
    """The flight whose ground truth VIO+IP reads its initial pose from (only a flight folder has one)."""
    fl = getattr(source, "flight", None)
    if fl is not None:
        return fl

    class _NoTruth:
        groundtruth = None
        path = spec.path

    return _NoTruth()
