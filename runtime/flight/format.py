"""Folder, file and column names of a flight recording (``../shared/docs/flight-format.md``), written once.

Column *keys* are the header names without the leading ``#``, surrounding spaces and the bracketed unit,
so ``"#timestamp [ns]"`` and ``"timestamp"`` both match the key ``timestamp``. Readers look columns up by
key, so extra columns are ignored and the order may differ from the one written here.

Optional folders this project adds to the fixed format (all optional, other readers ignore them):
``gnss_cam0/`` ground-truth positions at every camera frame (same columns as ``gnss0``, which is 1 Hz).
"""

from __future__ import annotations

import re

MAV = "mav0"
CAM = "cam0"
IMU = "imu0"
RANGE = "range0"
BARO = "baro0"
HEADING = "heading0"
GNSS = "gnss0"
GNSS_CAM = "gnss_cam0"
GROUNDTRUTH = "state_groundtruth_estimate0"
DATA_CSV = "data.csv"
SENSOR_YAML = "sensor.yaml"
FLIGHT_YAML = "flight.yaml"

CAM_COLUMNS = ("#timestamp [ns]", "filename")
IMU_COLUMNS = (
    "#timestamp [ns]",
    "w_RS_S_x [rad s^-1]", "w_RS_S_y [rad s^-1]", "w_RS_S_z [rad s^-1]",
    "a_RS_S_x [m s^-2]", "a_RS_S_y [m s^-2]", "a_RS_S_z [m s^-2]",
)
RANGE_COLUMNS = ("#timestamp [ns]", "range [m]")
BARO_COLUMNS = ("#timestamp [ns]", "altitude [m]")
HEADING_COLUMNS = ("#timestamp [ns]", "heading [deg]")
GNSS_COLUMNS = ("#timestamp [ns]", "latitude [deg]", "longitude [deg]", "altitude [m]")
GROUNDTRUTH_COLUMNS = (
    "#timestamp",
    "p_RS_R_x [m]", "p_RS_R_y [m]", "p_RS_R_z [m]",
    "q_RS_w []", "q_RS_x []", "q_RS_y []", "q_RS_z []",
    "v_RS_R_x [m s^-1]", "v_RS_R_y [m s^-1]", "v_RS_R_z [m s^-1]",
    "b_w_RS_S_x [rad s^-1]", "b_w_RS_S_y [rad s^-1]", "b_w_RS_S_z [rad s^-1]",
    "b_a_RS_S_x [m s^-2]", "b_a_RS_S_y [m s^-2]", "b_a_RS_S_z [m s^-2]",
)

# Truth columns beyond the pose (timestamp, position, quaternion), by GroundTruth field: optional, as a real
# flight's truth (a GNSS/INS or motion-capture export) often has no biases or velocity
GROUNDTRUTH_OPTIONAL = {"v_enu": GROUNDTRUTH_COLUMNS[8:11], "b_gyro": GROUNDTRUTH_COLUMNS[11:14],
                        "b_accel": GROUNDTRUTH_COLUMNS[14:17]}

_UNIT = re.compile(r"\[[^\]]*\]")


def column_key(name: str) -> str:
    """Header cell -> lookup key: ``' #timestamp [ns]'`` -> ``'timestamp'``."""
    return _UNIT.sub("", name).strip().lstrip("#").strip()


def keys(columns: tuple[str, ...]) -> tuple[str, ...]:
    return tuple(column_key(c) for c in columns)
