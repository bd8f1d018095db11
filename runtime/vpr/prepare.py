"""Query preparation: turn a camera image into a north-up view at the map tiles' ground resolution.

Satellite tiles are north-up orthophotos with ``tile_px`` pixels over ``footprint_m`` metres. A drone
frame is rotated (heading), possibly tilted (attitude), distorted (lens) and at another scale (altitude).
VPR compares like with like, so the query is resampled onto the same kind of grid (FoundLoc Sec. III-B:
"we rotate the query to north-up and rescale it to the tile footprint using the altitude").

With intrinsics, altitude above ground and the camera's orientation ``R_world_cam`` (ENU world, OpenCV
camera; from a heading alone the camera is taken as mounted on a level body), each output pixel is a
point of the flat ground plane, projected into the image through the lens model (an exact inverse
perspective mapping, distortion included). Without intrinsics or altitude the scale is unknown: the
central square of the image is rotated north-up and resized to the output size.

The same function serves ``foundloc query`` (heading and AGL from the user) and the runtime pipeline's
keyframes (attitude from the VIO, heading from the current alignment).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from runtime.camera import PinholeRadTan
from runtime.errors import ConfigError
from runtime.frames import R_body_cam_nadir, R_from_rpy, heading_deg_to_yaw_rad

F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]


class ViewCentre(enum.Enum):
    """Which ground point the prepared view is centred on."""

    PRINCIPAL = "principal"  # where the optical axis meets the ground: most of the view is image content
    NADIR = "nadir"  # the point below the camera: a matching tile's centre is then the camera's position


@dataclass(frozen=True)
class PreparedView:
    image: U8  # (out_h, out_w, 3) north-up (image up = north, right = east)
    valid: NDArray[np.bool_]  # (out_h, out_w) pixels that saw the ground
    m_per_px: float | None  # ground resolution; None when the scale is unknown
    centre_offset_en_m: F64  # (east, north) of the view centre relative to the point below the camera
    heading_deg: float  # the heading that was assumed

    @property
    def valid_fraction(self) -> float:
        return float(self.valid.mean())


def R_world_cam_from_heading(
    heading_deg: float, camera: PinholeRadTan | None = None, *, roll_rad: float = 0.0, pitch_rad: float = 0.0
) -> F64:
    """``R_enu_cam`` of a camera on a body with the given compass heading (and optional roll/pitch).

    With the nominal nadir mounting (:data:`runtime.frames.R_body_cam_nadir`) image-up points along the
    heading: a DJI photo taken at gimbal pitch -90 deg has heading = gimbal yaw.
    """
    R_world_body = R_from_rpy(roll_rad, pitch_rad, float(heading_deg_to_yaw_rad(heading_deg)))
    R_body_cam = camera.T_body_cam_matrix[:3, :3] if camera is not None else R_body_cam_nadir
    return np.asarray(R_world_body @ R_body_cam, dtype=float)


def _out_hw(out_px: int | tuple[int, int]) -> tuple[int, int]:
    if isinstance(out_px, int):
        return out_px, out_px
    return int(out_px[0]), int(out_px[1])


def prepare_view(
    image: U8,
    *,
    out_px: int | tuple[int, int],
    camera: PinholeRadTan | None = None,
    R_world_cam: F64 | None = None,
    heading_deg: float | None = None,
    agl_m: float | None = None,
    m_per_px: float | None = None,
    centre: ViewCentre = ViewCentre.PRINCIPAL,
) -> PreparedView:
    """North-up view of ``image`` (HxWx3 RGB) of ``out_px`` pixels at ``m_per_px`` metres per pixel.

    Orientation: ``R_world_cam`` if given, else ``heading_deg`` on a level body, else heading 0 (the
    caller then tries several headings, as ``foundloc query`` does). Orthorectification needs
    ``camera``, ``agl_m`` and ``m_per_px``; otherwise the image's central square is rotated and resized.
    """
    if image.ndim != 3 or image.shape[2] < 3:
        raise ConfigError("image", f"expected an HxWx3 image, got shape {image.shape}")
    image = np.ascontiguousarray(image[..., :3])
    out_h, out_w = _out_hw(out_px)
    if R_world_cam is None:
        R_world_cam = R_world_cam_from_heading(heading_deg or 0.0, camera)
    R_world_cam = np.asarray(R_world_cam, dtype=float)
    fwd = R_world_cam[:, 1] * -1.0  # image-up direction in the world
    heading_used = float(np.degrees(math.atan2(fwd[0], fwd[1])) % 360.0) if heading_deg is None else float(heading_deg)
    if camera is not None and agl_m is not None and m_per_px is not None:
        if agl_m <= 0:
            raise ConfigError("--agl", f"altitude above ground must be positive, got {agl_m}")
        if (camera.width, camera.height) != (image.shape[1], image.shape[0]):
            camera = _scale_camera(camera, image.shape[1] / camera.width, image.shape[0] / camera.height)
        return _orthorectify(image, camera, R_world_cam, agl_m, m_per_px, out_h, out_w, centre, heading_used)
    return _rotate_resize(image, heading_used, out_h, out_w)


def _scale_camera(camera: PinholeRadTan, sx: float, sy: float) -> PinholeRadTan:
    """Intrinsics of the same lens on an image resized by (sx, sy) (pixel-centre convention)."""
    return replace(
        camera,
        width=int(round(camera.width * sx)),
        height=int(round(camera.height * sy)),
        fu=camera.fu * sx,
        fv=camera.fv * sy,
        cu=(camera.cu + 0.5) * sx - 0.5,
        cv=(camera.cv + 0.5) * sy - 0.5,
    )


def _orthorectify(
    image: U8,
    camera: PinholeRadTan,
    R_world_cam: F64,
    agl_m: float,
    m_per_px: float,
    out_h: int,
    out_w: int,
    centre: ViewCentre,
    heading: float,
) -> PreparedView:
    # Pre-shrink when the output is much coarser than the image, so bilinear remap does not alias.
    gsd = agl_m / max(camera.fu, camera.fv)  # metres per source pixel at the nadir
    f = m_per_px / gsd
    if f > 1.5:
        s = 1.0 / f
        new_w, new_h = max(8, int(round(image.shape[1] * s))), max(8, int(round(image.shape[0] * s)))
        sx, sy = new_w / image.shape[1], new_h / image.shape[0]
        image = np.asarray(cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_AREA), dtype=np.uint8)
        camera = _scale_camera(camera, sx, sy)
    axis = R_world_cam[:, 2]
    e0 = n0 = 0.0
    if centre is ViewCentre.PRINCIPAL and axis[2] < -0.2:  # optical axis well below the horizon
        t = agl_m / -axis[2]
        e0, n0 = float(t * axis[0]), float(t * axis[1])
    cols = (np.arange(out_w) - (out_w - 1) / 2.0) * m_per_px + e0
    rows = n0 - (np.arange(out_h) - (out_h - 1) / 2.0) * m_per_px
    # the ray to ground point (E, N, -agl) in the camera frame, R_world_cam^T d, per output pixel; held as
    # three (h, w) grids built from a row and a column, not as an (h w, 3) stack
    R = R_world_cam
    X, Y, Z = (cols[None, :] * R[0, j] + rows[:, None] * R[1, j] - agl_m * R[2, j] for j in range(3))
    front = Z > 1e-6
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = np.where(front, X / Z, 0.0), np.where(front, Y / Z, 0.0)
    # Radial distortion polynomials fold back far outside the field of view; only trust rays inside it.
    corners = camera.undistort_to_normalized(
        np.array([[0, 0], [camera.width - 1, 0], [0, camera.height - 1], [camera.width - 1, camera.height - 1]], float)
    )
    lim = np.abs(corners).max(axis=0) * 1.05
    inside = front & (np.abs(x) <= lim[0]) & (np.abs(y) <= lim[1])
    xd, yd = camera.distort_xy(np.where(inside, x, 0.0), np.where(inside, y, 0.0))
    map_x = np.where(inside, camera.fu * xd + camera.cu, -1.0).astype(np.float32)
    map_y = np.where(inside, camera.fv * yd + camera.cv, -1.0).astype(np.float32)
    out = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
    valid = (
        inside
        & (map_x >= 0)
        & (map_y >= 0)
        & (map_x <= image.shape[1] - 1)
        & (map_y <= image.shape[0] - 1)
    )
    view: U8 = np.asarray(out, dtype=np.uint8)
    view[~valid] = 0
    return PreparedView(view, valid, m_per_px, np.array([e0, n0]), heading)


def _rotate_resize(image: U8, heading: float, out_h: int, out_w: int) -> PreparedView:
    h, w = image.shape[:2]
    side = min(h, w)
    s = side / min(out_h, out_w)
    # Output pixel -> source pixel: p_src = c_src + s * R(heading) (p_out - c_out). Image-up points along the
    # heading, so north-up output needs the source rotated clockwise by the heading.
    th = math.radians(heading)
    c, si = math.cos(th), math.sin(th)
    A = s * np.array([[c, si], [-si, c]])
    c_out = np.array([(out_w - 1) / 2.0, (out_h - 1) / 2.0])
    c_src = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    M = np.hstack([A, (c_src - A @ c_out)[:, None]])
    if s > 1.5:
        image = np.asarray(
            cv2.resize(image, (max(8, int(round(w / s))), max(8, int(round(h / s)))), interpolation=cv2.INTER_AREA),
            dtype=np.uint8,
        )
        k = image.shape[1] / w
        M = M * k
        M[:, 2] += 0.5 * k - 0.5
    out = cv2.warpAffine(
        image,
        M,
        (out_w, out_h),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(0, 0, 0),
    )
    ones = np.full(image.shape[:2], 255, np.uint8)
    valid = (
        cv2.warpAffine(
            ones,
            M,
            (out_w, out_h),
            flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
        > 0
    )
    return PreparedView(np.asarray(out, dtype=np.uint8), valid, None, np.zeros(2), heading)
