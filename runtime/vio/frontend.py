"""Visual frontend: grid corners, gyro-predicted pyramidal KLT, RANSAC, track management, keyframes.

Corners are Shi-Tomasi (``cv2.goodFeaturesToTrack``), bucketed over a ``grid_cols x grid_rows`` grid so
that they cover the whole view. Each new frame is tracked from the previous one with pyramidal
Lucas-Kanade (``cv2.calcOpticalFlowPyrLK``) started at a prediction: the previous point rotated by the
gyro's inter-frame rotation (the infinite homography ``K R_cur_prev K^-1``) plus the previous frame's
median de-rotated flow (constant ground velocity). A good prediction lets a small pyramid track the
fast rotations of a multirotor.

Outlier model (decided by measurement, see ``tests/test_vio_frontend.py::test_ransac_model_choice``
and ``bench/vio.py --ransac``): frames are 1/24 s apart, so the baseline is a few decimetres against a
50-100 m depth. The essential matrix is then nearly degenerate (a tiny translation is unobservable
against noise and the 5-point solver returns near-arbitrary epipoles), so its epipolar test accepts
most outliers that move along any plausible epipolar line. The ground plane induces an exact
homography for flat terrain and, at this baseline, a near-exact one for relief (a 10 m building at
50 m shifts by < 0.5 px between consecutive frames). Measured on frame pairs rendered from the real
pix4d orthophoto at 60 m (200 points, 0.3 px noise, 20 % outliers displaced by 2-30 px, 20 pairs):
homography RANSAC rejects 99.9 % of the outliers and keeps 100 % of the inliers; essential-matrix
RANSAC (5-point, same 1.5 px threshold) rejects only 76 % of the outliers. Homography is the default
(:class:`RansacModel.HOMOGRAPHY`); the essential matrix remains selectable for scenes far from planar.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from runtime.camera import PinholeRadTan
from runtime.vio.conf import FrontendConf, RansacModel

F64 = NDArray[np.float64]
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-12)


@dataclass(frozen=True)
class FrameTracks:
    """The frontend's output for one frame. Pixel coordinates are undistorted (pinhole ``K``)."""

    t_ns: int
    ids: NDArray[np.int64]
    uv: F64  # (N,2) undistorted pixels
    n_tracked: int  # tracked from the previous frame (before RANSAC)
    n_inliers: int
    is_keyframe: bool
    parallax_px: float  # rotation-compensated median displacement since the last keyframe
    textureless: bool
    new_track_ratio: float
    # median distance (undistorted px) of this frame's tracked points from the previous frame's through the
    # frame-to-frame homography, over all tracked points (RANSAC's own inliers are cut at its threshold): the
    # tracker's measured noise here, independent of the backend's state (runtime.vio.health); NaN when unknown
    track_noise_px: float = math.nan


class Frontend:
    """Stateful tracker; feed grayscale frames in time order with the gyro rotation between them."""

    def __init__(self, camera: PinholeRadTan, conf: FrontendConf | None = None) -> None:
        self.camera = camera
        self.conf = conf or FrontendConf()
        self.K = camera.K
        self.K_inv = np.linalg.inv(self.K)
        self._dist = np.asarray(camera.dist, np.float64)
        self._next_id = 0
        self._H: NDArray[np.float64] | None = None  # the last frame-to-frame homography (RANSAC)
        self.reset()

    def reset(self) -> None:
        self._prev_img: NDArray[np.uint8] | None = None
        self._prev_pyr: NDArray[np.uint8] | None = None  # OpenCV 5 takes images, not pyramids
        self._ids = np.zeros(0, np.int64)
        self._px = np.zeros((0, 2), np.float32)  # distorted pixels in the previous frame
        self._flow = np.zeros(2)  # last median de-rotated flow (undistorted px)
        # tracks at the last keyframe: ids (ascending) and their undistorted pixels there
        self._kf_ids = np.zeros(0, np.int64)
        self._kf_uv = np.zeros((0, 2))
        self._R_cur_kf = np.eye(3)  # camera rotation from the last keyframe to now
        self._kf_t_ns: int | None = None

    # --- helpers --------------------------------------------------------------------------------------
    def _undistort(self, px: NDArray[np.floating]) -> F64:
        if len(px) == 0:
            return np.zeros((0, 2))
        if not self._dist.any():
            return np.asarray(px, np.float64).reshape(-1, 2).copy()
        # OpenCV's fixed-point inversion, iterated to convergence (its default 5 iterations leave ~0.1 px at
        # the corners of a wide lens): it agrees with ``camera.undistort_to_normalized`` to 1e-10 px at 640x512
        # and, run in C++, costs 0.1 ms per frame where the numpy loop cost ~5 ms (3 calls a frame).
        uv = cv2.undistortPoints(np.asarray(px, np.float64).reshape(-1, 1, 2), self.K, self._dist, None, self.K,
                                 criteria=_UNDISTORT_CRITERIA)
        return np.asarray(uv, np.float64).reshape(-1, 2)

    def _distort(self, uv: F64) -> F64:
        xy = (uv - self.K[:2, 2]) / np.diag(self.K)[:2]
        return self.camera.project(np.hstack([xy, np.ones((len(xy), 1))]))

    def _rotate(self, uv: F64, R_cur_prev: F64) -> F64:
        h = np.hstack([uv, np.ones((len(uv), 1))]) @ (self.K @ R_cur_prev @ self.K_inv).T
        return np.asarray(h[:, :2] / h[:, 2:3])

    def _at_keyframe(self) -> tuple[NDArray[np.bool_], F64]:
        """Which current tracks the last keyframe saw, and their pixels there (one lookup, in order)."""
        if len(self._kf_ids) == 0:
            return np.zeros(len(self._ids), bool), np.zeros((0, 2))
        j = np.minimum(np.searchsorted(self._kf_ids, self._ids), len(self._kf_ids) - 1)
        seen = self._kf_ids[j] == self._ids
        return seen, self._kf_uv[j[seen]]

    def _detect(self, img: NDArray[np.uint8], n_want: int) -> NDArray[np.float32]:
        c = self.conf
        if n_want <= 0:
            return np.zeros((0, 2), np.float32)
        h, w = img.shape[:2]
        cap = int(np.ceil(c.max_features / (c.grid_cols * c.grid_rows)))
        have = np.bincount(self._cells(self._px, w, h), minlength=c.grid_cols * c.grid_rows)
        short = np.flatnonzero(have < cap)
        if short.size == 0:
            return np.zeros((0, 2), np.float32)
        # Only the grid cells short of corners are searched: the corner response is most of a frame's
        # detection cost, and in cruise the short cells are the strip where new ground enters the view.
        col, row = short // c.grid_rows, short % c.grid_rows
        margin = c.block_size  # the response near the box's edge needs the pixels beyond it
        x0, x1 = (int(col.min()) * w) // c.grid_cols, -(-(int(col.max()) + 1) * w // c.grid_cols)
        y0, y1 = (int(row.min()) * h) // c.grid_rows, -(-(int(row.max()) + 1) * h // c.grid_rows)
        bx0, by0, bx1, by1 = max(x0 - margin, 0), max(y0 - margin, 0), min(x1 + margin, w), min(y1 + margin, h)
        mask = np.zeros((h, w), np.uint8)
        mask[y0:y1, x0:x1] = 255
        for x, y in self._px:
            cv2.circle(mask, (int(x), int(y)), c.min_distance_px, 0, -1)
        pts = cv2.goodFeaturesToTrack(img[by0:by1, bx0:bx1], maxCorners=4 * c.max_features,
                                      qualityLevel=c.quality_level, minDistance=c.min_distance_px,
                                      mask=mask[by0:by1, bx0:bx1], blockSize=c.block_size)
        if pts is None:
            return np.zeros((0, 2), np.float32)
        pts = pts.reshape(-1, 2) + np.array([bx0, by0], np.float32)
        # Grid bucketing: cap each cell so that corners cover the whole view (strongest first, as GFTT sorts).
        keep = []
        for i, ci in enumerate(self._cells(pts, w, h)):
            if have[ci] < cap:
                keep.append(i)
                have[ci] += 1
                if len(keep) >= n_want:
                    break
        return pts[keep].astype(np.float32)

    def _cells(self, px: NDArray[Any], w: int, h: int) -> NDArray[np.int_]:
        """Grid cell of each pixel position (column-major: ``col * grid_rows + row``)."""
        c = self.conf
        col = np.clip(px[:, 0] * c.grid_cols // w, 0, c.grid_cols - 1)
        row = np.clip(px[:, 1] * c.grid_rows // h, 0, c.grid_rows - 1)
        return (col * c.grid_rows + row).astype(int)

    def _ransac(self, uv0: F64, uv1: F64) -> NDArray[np.bool_]:
        c = self.conf
        if len(uv0) < 8:
            return np.ones(len(uv0), bool)
        if c.ransac is RansacModel.HOMOGRAPHY:
            H, inl = cv2.findHomography(uv0, uv1, cv2.RANSAC, c.ransac_thresh_px, maxIters=500, confidence=0.995)
            self._H = None if H is None else np.asarray(H, np.float64)
        else:
            _, inl = cv2.findEssentialMat(uv0, uv1, self.K, cv2.RANSAC, 0.995, c.ransac_thresh_px)
        if inl is None:
            return np.ones(len(uv0), bool)
        return inl.ravel().astype(bool)

    # --- main entry -----------------------------------------------------------------------------------
    def process(self, t_ns: int, img: NDArray[np.uint8], R_cur_prev: F64 | None = None) -> FrameTracks:
        """Track ``img`` (grayscale uint8 or RGB) from the previous frame.

        ``R_cur_prev`` is the camera rotation from the previous frame to this one (from the gyro);
        identity when unknown.
        """
        c = self.conf
        if img.ndim == 3:
            img = np.asarray(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), np.uint8)
        R = np.eye(3) if R_cur_prev is None else np.asarray(R_cur_prev, float)
        self._R_cur_kf = R @ self._R_cur_kf
        n_tracked = 0
        noise = math.nan
        if self._prev_pyr is not None and len(self._px):
            uv_prev = self._undistort(self._px)
            uv_pred = self._rotate(uv_prev, R) + self._flow
            px_pred = self._distort(uv_pred).astype(np.float32)
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
            px1, st, err = cv2.calcOpticalFlowPyrLK(
                self._prev_pyr, img, self._px.reshape(-1, 1, 2), px_pred.reshape(-1, 1, 2).copy(),
                winSize=(c.klt_win, c.klt_win), maxLevel=c.klt_levels, criteria=crit,
                flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
            px1 = px1.reshape(-1, 2)
            h, w = img.shape[:2]
            ok = (st.ravel() == 1) & (err.ravel() < c.klt_max_err) & np.isfinite(px1).all(axis=1)
            ok &= (px1[:, 0] >= 0) & (px1[:, 0] < w - 1) & (px1[:, 1] >= 0) & (px1[:, 1] < h - 1)
            n_tracked = int(ok.sum())
            ids, px1, uv_prev, uv_pred = self._ids[ok], px1[ok], uv_prev[ok], uv_pred[ok]
            uv1 = self._undistort(px1)
            self._H = None
            inl = self._ransac(uv_prev, uv1)
            noise = _transfer_median(self._H, uv_prev, uv1)
            ids, px1, uv1 = ids[inl], px1[inl], uv1[inl]
            if len(uv1) >= 5:
                derot = uv1 - self._rotate(uv_prev[inl], R)
                self._flow = np.median(derot, axis=0)
            self._ids, self._px = ids, px1.astype(np.float32)
        else:
            self._flow = np.zeros(2)
        n_inliers = len(self._ids)
        # top up with new corners
        # Detection costs more than tracking: top up only when a tenth of the budget is missing.
        n_missing = c.max_features - len(self._ids)
        new = self._detect(img, n_missing) if n_missing > max(c.max_features // 10, 1) else self._detect(img, 0)
        n_new = len(new)
        if n_new:
            self._ids = np.concatenate([self._ids, np.arange(self._next_id, self._next_id + n_new)])
            self._next_id += n_new
            self._px = np.vstack([self._px, new]).astype(np.float32)
        uv = self._undistort(self._px)
        self._prev_pyr = img
        textureless = n_inliers < c.min_tracked and len(self._ids) < c.min_tracked
        # keyframe decision
        parallax, ratio = 0.0, 0.0
        common, kf = self._at_keyframe()
        if self._kf_t_ns is not None and len(self._kf_ids):
            ratio = int(common.sum()) / max(len(self._kf_ids), 1)
            if common.any():
                disp = uv[common] - self._rotate(kf, self._R_cur_kf)
                parallax = float(np.median(np.linalg.norm(disp, axis=1)))
        dt = (t_ns - self._kf_t_ns) * 1e-9 if self._kf_t_ns is not None else np.inf
        is_kf = self._kf_t_ns is None or (dt >= c.kf_min_dt_s and (
            parallax >= c.kf_parallax_px or ratio < c.kf_min_track_ratio or dt >= c.kf_max_dt_s))
        # Slow KLT drift (sliding along an edge) passes the frame-to-frame test; the larger baseline since the
        # last keyframe exposes it.
        if is_kf and len(self._ids) >= 8 and common.sum() >= 8:
            inl = self._ransac(kf, uv[common])
            bad = np.flatnonzero(common)[~inl]
            if len(bad):
                keep = np.ones(len(self._ids), bool)
                keep[bad] = False
                self._ids, self._px, uv = self._ids[keep], self._px[keep], uv[keep]
        if is_kf:
            order = np.argsort(self._ids, kind="stable")
            self._kf_ids, self._kf_uv = self._ids[order], uv[order]
            self._kf_t_ns = t_ns
            self._R_cur_kf = np.eye(3)
        return FrameTracks(t_ns, self._ids.copy(), uv, n_tracked, n_inliers, bool(is_kf), parallax,
                           bool(textureless), n_new / max(len(self._ids), 1), noise)


def _transfer_median(H: NDArray[np.float64] | None, uv0: F64, uv1: F64) -> float:
    """Median transfer error ``|H uv0 - uv1|`` (px) over all points; NaN without a homography or points."""
    if H is None or len(uv0) < 8:
        return math.nan
    h = np.hstack([uv0, np.ones((len(uv0), 1))]) @ np.asarray(H, float).T
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.linalg.norm(h[:, :2] / h[:, 2:3] - uv1, axis=1)
    d = d[np.isfinite(d)]
    return float(np.median(d)) if len(d) else math.nan
