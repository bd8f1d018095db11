"""Frame conventions, written once. Every module names its quantities after these frames.

World / map frames
    ``enu``   local East-North-Up (x east, y north, z up), metres, origin given by a geodetic point.
    ``map``   the map pack's projected CRS (easting, northing), metres; locally it is ENU up to the
              grid convergence angle (< 1-2 degrees within a UTM zone) and a translation.
    ``odom``  the VIO's gravity-aligned frame: z up, arbitrary yaw and origin (see :mod:`runtime.vio`).

Body frames
    ``body`` = IMU frame, FLU (x forward, y left, z up) as in ROS REP-103. At rest and level the
              accelerometer reads about +9.81 m/s^2 on z (specific force).
    ``cam``   OpenCV camera (x right, y down, z along the optical axis). A nadir camera's z points down.

Naming
    ``R_a_b`` rotates vectors from frame b into frame a (``v_a = R_a_b @ v_b``);
    ``T_a_b`` is the 4x4 pose of frame b expressed in frame a; ``p_a`` a point in frame a.
    ``T_BS`` in a ``sensor.yaml`` is EuRoC's name for ``T_body_sensor``.

Angles
    *heading* is degrees clockwise from true north of the body x axis (compass convention);
    *yaw* is radians counter-clockwise from east about ENU z. ``yaw = pi/2 - radians(heading)``.
Quaternions are stored (w, x, y, z), Hamilton, as in EuRoC ground truth.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]

GRAVITY_MPS2 = 9.80665
g_enu: F64 = np.array([0.0, 0.0, -GRAVITY_MPS2])


def heading_deg_to_yaw_rad(heading_deg: float | NDArray[np.float64]) -> float | NDArray[np.float64]:
    """Compass heading (deg, clockwise from north) to ENU yaw (rad, counter-clockwise from east)."""
    return np.mod(math.pi / 2 - np.radians(heading_deg) + math.pi, 2 * math.pi) - math.pi


def yaw_rad_to_heading_deg(yaw_rad: float | NDArray[np.float64]) -> float | NDArray[np.float64]:
    """ENU yaw (rad) to compass heading in [0, 360) degrees."""
    return np.mod(90.0 - np.degrees(yaw_rad), 360.0)


def wrap_angle(a: float | NDArray[np.float64]) -> float | NDArray[np.float64]:
    """Wrap radians to [-pi, pi)."""
    return np.mod(np.asarray(a) + math.pi, 2 * math.pi) - math.pi


def skew(v: ArrayLike) -> F64:
    x, y, z = np.asarray(v, dtype=float)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def so3_exp(phi: ArrayLike) -> F64:
    """Rodrigues' formula: rotation matrix of the rotation vector ``phi`` (rad); for an (N, 3) array of
    rotation vectors, the (N, 3, 3) rotations of its rows (the IMU integrates hundreds per keyframe)."""
    phi = np.asarray(phi, dtype=float)
    w = phi.reshape(-1, 3)
    th2 = np.einsum("ni,ni->n", w, w)
    small = th2 < 1e-10  # the series: sin(t)/t and (1 - cos(t))/t^2 lose their digits to cancellation there
    th = np.sqrt(np.where(small, 1.0, th2))
    s = np.where(small, 1.0 - th2 / 6.0, np.sin(th) / th)
    c = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(th)) / (th * th))
    K = np.zeros((len(w), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    R = np.eye(3) + s[:, None, None] * K + c[:, None, None] * (K @ K)
    return R if phi.ndim == 2 else R[0]


def so3_log(R: ArrayLike) -> F64:
    """Rotation vector (rad) of a rotation matrix."""
    R = np.asarray(R, dtype=float)
    cos_t = float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
    theta = math.acos(cos_t)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-7:
        return 0.5 * w
    if math.pi - theta < 1e-5:
        # Near pi the antisymmetric part vanishes; recover the axis from the symmetric part.
        A = (R + np.eye(3)) / 2.0
        axis = A[:, int(np.argmax(np.diag(A)))]
        axis = axis / np.linalg.norm(axis)
        return theta * axis
    return theta / (2.0 * math.sin(theta)) * w


def rot_x(a: float) -> F64:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> F64:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def rot_z(a: float) -> F64:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def R_from_rpy(roll: float, pitch: float, yaw: float) -> F64:
    """``R_world_body`` from ZYX Euler angles (yaw about z, then pitch about y, then roll about x)."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def rpy_from_R(R: ArrayLike) -> tuple[float, float, float]:
    R = np.asarray(R, dtype=float)
    pitch = -math.asin(float(np.clip(R[2, 0], -1.0, 1.0)))
    roll = math.atan2(R[2, 1], R[2, 2])
    yaw = math.atan2(R[1, 0], R[0, 0])
    return roll, pitch, yaw


def quat_wxyz_to_R(q: ArrayLike) -> F64:
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def R_to_quat_wxyz(R: ArrayLike) -> F64:
    """Unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    tr = float(np.trace(R))
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    qa = np.array(q)
    qa /= np.linalg.norm(qa)
    return qa if qa[0] >= 0 else -qa


def make_T(R: ArrayLike, t: ArrayLike) -> F64:
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=float)
    T[:3, 3] = np.asarray(t, dtype=float)
    return T


def inv_T(T: ArrayLike) -> F64:
    T = np.asarray(T, dtype=float)
    R, t = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ t)


# The nominal nadir camera mounting: camera x = body -y (right), camera y = body -x (image "down" is
# backwards), camera z = body -z (looking down). Image top therefore points along the body's forward axis.
R_body_cam_nadir: F64 = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
