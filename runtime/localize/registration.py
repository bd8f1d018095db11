"""Sub-tile registration: from a tile-level retrieval (about stride/2) to a metre-level position fix.

A keyframe orthorectified north-up at the tiles' ground resolution (:func:`runtime.vpr.prepare.prepare_view`)
is registered against a mosaic of the best retrieved tile and its neighbours (:func:`reference_from_tiles`).
The estimated 2-D transform maps the query's nadir pixel into the map: that is a position observation,
and the transform's rotation is a heading correction (true heading = assumed heading + correction).

Methods (chosen by measurement, ``bench/registration.py``):
- ``ROOTSIFT`` (default): SIFT keypoints, RootSIFT descriptors (Arandjelovic & Zisserman 2012: L1
  normalise, square root, so Euclidean distance approximates the Hellinger kernel), ratio-test matches,
  RANSAC fit of a similarity (``cv2.estimateAffinePartial2D``) or a homography.
- ``ORB``: the same with binary ORB features (faster, less robust to appearance change).
- ``PHASE``: phase correlation of gradient-magnitude images (``cv2.phaseCorrelate``) over a small set of
  rotations; translation only, scale assumed right.

Observation model (FoundLoc EKF, the registration corrector): ``z = p_en + v``, ``v ~ N(0, R)``, with ``R``
from the least-squares covariance of the similarity fitted to the inliers, ``s^2 (J^T J)^-1`` propagated to
the nadir point, plus a floor for model errors the residuals cannot see (terrain relief, tilt, map
registration). A fix is rejected with a :class:`Reject` reason when it is not trustworthy.

Pure function of images and tile geometry: no I/O.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from runtime.vpr.mosaic import Reference, downsample_reference
from runtime.vpr.mosaic import reference_from_tiles as reference_from_tiles  # re-exported: the registration API

F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]
Mask = NDArray[np.bool_]


class Method(enum.Enum):
    ROOTSIFT = "rootsift"
    ORB = "orb"
    PHASE = "phase"


class Model(enum.Enum):
    SIMILARITY = "similarity"  # rotation + uniform scale + translation (4 dof)
    HOMOGRAPHY = "homography"  # 8 dof; the similarity checks apply to its local linearisation


class Reject(enum.Enum):
    FEW_FEATURES = "few_features"  # too little texture in the query or the reference
    FEW_INLIERS = "few_inliers"
    LOW_INLIER_RATIO = "low_inlier_ratio"
    SCALE = "scale_inconsistent"  # the fitted scale disagrees with the orthorectification's
    ROTATION = "rotation_inconsistent"  # heading correction beyond what the heading source allows
    DEGENERATE = "degenerate"  # inliers bunched in a small area: position poorly constrained
    OUTSIDE = "outside_reference"  # the fix falls outside the reference mosaic
    LOW_PEAK = "low_peak"  # phase correlation peak not distinct
    GATE = "chi2_gate"  # inconsistent with the prior position


@dataclass(frozen=True)
class RegistrationConf:
    method: Method = Method.ROOTSIFT
    model: Model = Model.SIMILARITY
    max_features: int = 3000
    ratio: float = 0.85  # Lowe ratio test
    ransac_px: float = 3.0  # RANSAC reprojection threshold (reference pixels)
    # wrong tiles gave at most 3 RANSAC inliers at ratio 0.85 in bench/registration.py; real photos
    # against an orthophoto of another day often give only 10-30 correct matches
    min_inliers: int = 8
    min_inlier_ratio: float = 0.10
    max_scale_dev: float = 0.15  # |scale - 1| allowed (altitude error of the orthorectification)
    max_rotation_deg: float = 30.0  # |heading correction| allowed
    min_spread_m: float = 6.0  # RMS distance of the inliers from their centroid
    sigma_floor_m: float = 0.5  # added in quadrature to the position standard deviation
    heading_floor_deg: float = 0.5
    clahe: bool = True  # local contrast normalisation against illumination changes
    # working resolution: finer references are downsampled first (pack tiles are often ~0.1 m/px, far
    # finer than the map's real detail; features at ~0.4 m are as accurate and an order faster)
    work_m_per_px: float | None = 0.4
    border_px: int = 6  # features this close to an invalid pixel are dropped (artificial edges)
    phase_angles_deg: tuple[float, ...] = (-8.0, -6.0, -4.0, -2.0, 0.0, 2.0, 4.0, 6.0, 8.0)
    # measured (bench/registration.py): wrong tiles peak up to ~0.16, correct ones mostly above 0.2
    phase_min_peak: float = 0.2
    gate_chi2_p: float = 0.999  # chi-square gate on the prior, when one is given


PRESETS: dict[str, dict[str, object]] = {
    "rootsift": {},
    "orb": {"method": Method.ORB, "ratio": 0.8},
    "phase": {"method": Method.PHASE},
    "homography": {"model": Model.HOMOGRAPHY},
}


@dataclass(frozen=True)
class Registration:
    """Result of :func:`register`. Positions are map-CRS easting/northing (metres)."""

    ok: bool
    reason: Reject | None
    en_map: F64  # position of the query's nadir point (the camera's ground position)
    offset_en_m: F64  # en_map - reference.anchor_en (the correction of the retrieved tile's centre)
    heading_correction_deg: float  # true heading = assumed heading + this
    scale: float  # query-to-reference scale (1 when the altitude was right)
    cov: F64  # 3x3 over (e [m], n [m], heading [rad])
    quality: float  # 0..1, higher is better
    n_matches: int = 0
    n_inliers: int = 0
    rms_px: float = float("nan")
    method: Method = Method.ROOTSIFT
    details: dict[str, float] = field(default_factory=dict)

    @property
    def cov_en(self) -> F64:
        return self.cov[:2, :2]


# ------------------------------------------------------------------------------------------------
# features
# ------------------------------------------------------------------------------------------------
def _gray(img: U8, clahe: bool) -> U8:
    g = cv2.cvtColor(np.ascontiguousarray(img[..., :3]), cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
    if clahe:
        g = cv2.createCLAHE(clipLimit=2.0, tileGridSize=(8, 8)).apply(g)
    return np.asarray(g, np.uint8)


def _feature_mask(valid: Mask, border: int) -> U8:
    m = valid.astype(np.uint8) * 255
    if border > 0:
        m = np.asarray(cv2.erode(m, np.ones((2 * border + 1, 2 * border + 1), np.uint8),
                                 borderType=cv2.BORDER_CONSTANT, borderValue=0), np.uint8)
    return m


def _detect(gray: U8, mask: U8, method: Method, n: int) -> tuple[F64, NDArray[Any] | None]:
    if method is Method.ORB:
        orb = cv2.ORB.create(nfeatures=n, scaleFactor=1.2, nlevels=6, edgeThreshold=15, patchSize=21,
                             fastThreshold=5)
        kps, desc = orb.detectAndCompute(gray, mask)
    else:
        sift = cv2.SIFT.create(nfeatures=n, contrastThreshold=0.02)
        kps, desc = sift.detectAndCompute(gray, mask)
        if desc is not None:
            desc = desc / (np.abs(desc).sum(axis=1, keepdims=True) + 1e-7)
            desc = np.sqrt(desc).astype(np.float32)
    pts = np.array([k.pt for k in kps], float).reshape(-1, 2)
    return pts, (None if desc is None else np.asarray(desc))


def _match(dq: NDArray[Any], dr: NDArray[Any], method: Method, ratio: float) -> NDArray[np.int64]:
    norm = cv2.NORM_HAMMING if method is Method.ORB else cv2.NORM_L2
    knn = cv2.BFMatcher(norm).knnMatch(dq, dr, k=2)
    pairs = [(m[0].queryIdx, m[0].trainIdx) for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    return np.array(pairs, np.int64).reshape(-1, 2)


def _similarity_cov(src: F64, dst: F64, A: F64, point: F64) -> tuple[F64, float]:
    """Covariance (px^2) of ``A @ [point, 1]`` and the variance of the rotation angle (rad^2) for a
    similarity ``x' = a x - b y + tx, y' = b x + a y + ty`` fitted by least squares to the inliers."""
    n = len(src)
    J = np.zeros((2 * n, 4))
    J[0::2] = np.c_[src[:, 0], -src[:, 1], np.ones(n), np.zeros(n)]
    J[1::2] = np.c_[src[:, 1], src[:, 0], np.zeros(n), np.ones(n)]
    pred = src @ A[:, :2].T + A[:, 2]
    res = (dst - pred).ravel()
    dof = max(1, 2 * n - 4)
    s2 = float(res @ res) / dof
    cov_p = s2 * np.linalg.pinv(J.T @ J)
    x, y = point
    Jp = np.array([[x, -y, 1, 0], [y, x, 0, 1]], float)
    cov_pt = Jp @ cov_p @ Jp.T
    a, b = A[0, 0], A[1, 0]
    r2 = a * a + b * b
    g = np.array([-b / r2, a / r2, 0, 0])  # d atan2(b, a)
    return cov_pt, float(g @ cov_p @ g)


def _fail(reason: Reject, method: Method, quality: float = 0.0, **kw: float) -> Registration:
    nan2 = np.full(2, np.nan)
    return Registration(False, reason, nan2, nan2.copy(), float("nan"), float("nan"), np.full((3, 3), np.nan),
                        quality, int(kw.pop("n_matches", 0)), int(kw.pop("n_inliers", 0)),
                        float(kw.pop("rms_px", float("nan"))), method, dict(kw))


def _register_features(q: U8, qmask: U8, r: U8, rmask: U8, conf: RegistrationConf
                       ) -> tuple[F64 | None, Reject | None, dict[str, float], F64, F64]:
    """The query->reference 2x3 (similarity) or 3x3 (homography) transform, or a rejection."""
    pq, dq = _detect(q, qmask, conf.method, conf.max_features)
    pr, dr = _detect(r, rmask, conf.method, conf.max_features * 2)
    info: dict[str, float] = {"n_query_kp": float(len(pq)), "n_ref_kp": float(len(pr))}
    empty = np.zeros((0, 2))
    if dq is None or dr is None or len(pq) < conf.min_inliers or len(pr) < conf.min_inliers:
        return None, Reject.FEW_FEATURES, info, empty, empty
    m = _match(dq, dr, conf.method, conf.ratio)
    info["n_matches"] = float(len(m))
    if len(m) < conf.min_inliers:
        return None, Reject.FEW_INLIERS, info, empty, empty
    src, dst = pq[m[:, 0]], pr[m[:, 1]]
    if conf.model is Model.HOMOGRAPHY:
        H, inl = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, conf.ransac_px, maxIters=5000, confidence=0.999)
    else:
        H, inl = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=conf.ransac_px,
                                             maxIters=5000, confidence=0.999, refineIters=10)
    if H is None or inl is None:
        return None, Reject.FEW_INLIERS, info, empty, empty
    keep = inl.ravel().astype(bool)
    return np.asarray(H, float), None, info, src[keep], dst[keep]


def _register_phase(q: U8, qvalid: Mask, r: U8, rvalid: Mask, conf: RegistrationConf
                    ) -> tuple[F64 | None, float, dict[str, float]]:
    """Best rotation/translation by phase correlation of gradient magnitudes (query -> reference)."""

    def grad(img: U8, valid: Mask) -> NDArray[np.float32]:
        # a little blur first, so the interpolation blur of the rotated queries does not favour them
        f = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 1.0)
        gm = np.hypot(cv2.Sobel(f, cv2.CV_32F, 1, 0), cv2.Sobel(f, cv2.CV_32F, 0, 1))
        gm[~valid] = 0
        return np.asarray(gm, np.float32)

    H, W = r.shape
    h, w = q.shape
    if h > H or w > W:
        return None, 0.0, {}
    # taper the query's valid area so its border does not dominate the spectrum
    qv = cv2.erode(qvalid.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(np.float32)
    taper = cv2.GaussianBlur(qv, (0, 0), 4.0) * qv
    rv = cv2.erode(rvalid.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    gr = grad(r, rv)
    gr = gr / (gr[rv].mean() + 1e-6) if rv.any() else gr
    win = cv2.createHanningWindow((W, H), cv2.CV_32F)
    cq = (float((w - 1) / 2), float((h - 1) / 2))
    oy, ox = (H - h) // 2, (W - w) // 2

    def corr(ang: float) -> tuple[float, F64]:
        R = cv2.getRotationMatrix2D(cq, -ang, 1.0)  # cv2 angles are counter-clockwise on screen
        qr = np.asarray(cv2.warpAffine(q, R, (w, h), flags=cv2.INTER_LINEAR), np.uint8)
        tr = cv2.warpAffine(taper, R, (w, h), flags=cv2.INTER_LINEAR)
        gq = grad(qr, tr > 0.5) * tr
        gq = gq / (gq[tr > 0.5].mean() + 1e-6) if (tr > 0.5).any() else gq
        canvas = np.zeros((H, W), np.float32)
        canvas[oy: oy + h, ox: ox + w] = gq
        (sx, sy), resp = cv2.phaseCorrelate(canvas, gr, win)
        # query px -> canvas (+offset) -> reference (+shift), after the rotation about the query centre
        A = np.asarray(R, float).copy()
        A[:, 2] += np.array([ox + sx, oy + sy])
        return float(resp), A

    angles = list(conf.phase_angles_deg)
    results = [corr(a) for a in angles]
    k = int(np.argmax([r_[0] for r_ in results]))
    resp, A = results[k]
    ang = angles[k]
    if 0 < k < len(angles) - 1:
        # parabolic refinement of the angle between the neighbouring samples
        y0, y1, y2 = results[k - 1][0], resp, results[k + 1][0]
        den = y0 - 2 * y1 + y2
        if den < 0:
            step = (angles[k + 1] - angles[k - 1]) / 2
            a_ref = ang + float(np.clip(0.5 * (y0 - y2) / den, -0.5, 0.5)) * step
            r2, A2 = corr(a_ref)
            if r2 >= resp:
                resp, A, ang = r2, A2, a_ref
    return A, resp, {"peak": resp, "angle_deg": ang}


def register(
    query: U8,
    ref: Reference,
    conf: RegistrationConf | None = None,
    *,
    query_valid: Mask | None = None,
    query_m_per_px: float | None = None,
    nadir_offset_en_m: Sequence[float] | F64 = (0.0, 0.0),
    prior_en: Sequence[float] | F64 | None = None,
    prior_cov: F64 | None = None,
) -> Registration:
    """Register a north-up query view against ``ref``.

    ``nadir_offset_en_m`` is where the query's centre pixel lies relative to the point below the camera
    (``PreparedView.centre_offset_en_m``), so the returned ``en_map`` is the camera's ground position.
    ``query_m_per_px`` (default: the reference's) lets a view at another resolution be resampled first.
    With ``prior_en``/``prior_cov`` the fix is also chi-square gated against the prior.
    """
    conf = conf or RegistrationConf()
    if query_m_per_px is None:
        query_m_per_px = ref.m_per_px
    if conf.work_m_per_px is not None and ref.m_per_px < conf.work_m_per_px * 0.9:
        ref = downsample_reference(ref, conf.work_m_per_px)
    if query_valid is None:
        query_valid = np.asarray(query[..., :3].any(axis=2) if query.ndim == 3 else query > 0, bool)
    query_valid = np.asarray(query_valid, bool)
    # the nadir point in query pixels (pixel centres at integers), before any resampling
    h0, w0 = query.shape[:2]
    off = np.asarray(nadir_offset_en_m, float)
    nadir_px = np.array([(w0 - 1) / 2 - off[0] / query_m_per_px, (h0 - 1) / 2 + off[1] / query_m_per_px])
    if abs(query_m_per_px / ref.m_per_px - 1) > 1e-3:
        s = query_m_per_px / ref.m_per_px
        interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
        query = np.asarray(cv2.resize(query, None, fx=s, fy=s, interpolation=interp), np.uint8)
        query_valid = cv2.resize(query_valid.astype(np.uint8), None, fx=s, fy=s, interpolation=cv2.INTER_NEAREST) > 0
        nadir_px = (nadir_px + 0.5) * s - 0.5
    mpp = ref.m_per_px
    qg, rg = _gray(query, conf.clahe), _gray(ref.image, conf.clahe)
    method = conf.method

    if method is Method.PHASE:
        A, resp, info = _register_phase(qg, query_valid, rg, ref.valid, conf)
        if A is None:
            return _fail(Reject.FEW_FEATURES, method)
        if resp < conf.phase_min_peak:
            return _fail(Reject.LOW_PEAK, method, quality=resp, **info)
        p_ref = A[:, :2] @ nadir_px + A[:, 2]
        # no inlier statistics: the peak's sharpness sets the uncertainty (1 px at a strong peak)
        sig_px = max(0.5, 0.15 / max(resp, 1e-3))
        cov_px = np.eye(2) * sig_px**2
        var_th = math.radians(1.0) ** 2
        scale, theta = 1.0, math.radians(info["angle_deg"])
        n_inl, n_m, rms = 0, 0, float("nan")
        quality = float(min(1.0, resp / (4 * max(conf.phase_min_peak, 1e-3))))
    else:
        mq = _feature_mask(query_valid, conf.border_px)
        mr = _feature_mask(ref.valid, conf.border_px)
        T, reason, info, src, dst = _register_features(qg, mq, rg, mr, conf)
        n_m = int(info.get("n_matches", 0))
        if T is None:
            return _fail(reason or Reject.FEW_INLIERS, method, **{**info, "n_matches": n_m})
        n_inl = len(src)
        if T.shape == (3, 3):
            pn = T @ np.r_[nadir_px, 1.0]
            p_ref = pn[:2] / pn[2]
            # local similarity at the nadir point: the Jacobian of the homography there
            d = T[2] @ np.r_[nadir_px, 1.0]
            Jh = (T[:2, :2] * d - np.outer(p_ref * d, T[2, :2])) / d**2
            A = np.c_[Jh, p_ref - Jh @ nadir_px]
            proj = cv2.perspectiveTransform(src.reshape(-1, 1, 2), T).reshape(-1, 2)
        else:
            A = T
            proj = src @ A[:, :2].T + A[:, 2]
            p_ref = A[:, :2] @ nadir_px + A[:, 2]
        rms = float(np.sqrt(np.mean(np.sum((proj - dst) ** 2, axis=1)))) if n_inl else float("nan")
        lin = A[:, :2]
        scale = float(math.sqrt(abs(np.linalg.det(lin))))
        theta = math.atan2(lin[1, 0] - lin[0, 1], lin[0, 0] + lin[1, 1])
        ratio = n_inl / max(1, n_m)
        info.update(inlier_ratio=ratio)
        common = {**info, "n_matches": n_m, "n_inliers": n_inl, "rms_px": rms, "scale": scale,
                  "heading_correction_deg": math.degrees(theta)}
        if n_inl < conf.min_inliers:
            return _fail(Reject.FEW_INLIERS, method, **common)
        if ratio < conf.min_inlier_ratio:
            return _fail(Reject.LOW_INLIER_RATIO, method, **common)
        if abs(scale - 1) > conf.max_scale_dev:
            return _fail(Reject.SCALE, method, **common)
        if abs(math.degrees(theta)) > conf.max_rotation_deg:
            return _fail(Reject.ROTATION, method, **common)
        spread = float(np.sqrt(np.mean(np.sum((src - src.mean(0)) ** 2, axis=1)))) * mpp
        if spread < conf.min_spread_m:
            return _fail(Reject.DEGENERATE, method, **common)
        sim = _fit_similarity(src, dst)
        cov_px, var_th = _similarity_cov(src, dst, sim, nadir_px)
        quality = float(min(1.0, n_inl / (4.0 * conf.min_inliers)) * min(1.0, ratio / 0.5) ** 0.5)

    # theta > 0: the query turns clockwise (image y points down) onto the map, i.e. the view was rendered
    # with a heading too small by theta; true heading = assumed + theta (checked with prepare_view in tests).
    heading_corr = math.degrees(theta)
    en = ref.px_to_en(p_ref)[0]
    flip = np.diag([1.0, -1.0])
    cov = np.zeros((3, 3))
    cov[:2, :2] = flip @ cov_px @ flip * mpp**2 + np.eye(2) * conf.sigma_floor_m**2
    cov[2, 2] = var_th + math.radians(conf.heading_floor_deg) ** 2
    inside = (0 <= p_ref[0] < ref.valid.shape[1]) and (0 <= p_ref[1] < ref.valid.shape[0])
    res = Registration(True, None, en, en - ref.anchor_en, heading_corr, scale, cov, quality, n_m, n_inl, rms,
                       method, {k: float(v) for k, v in info.items()})
    if not inside:
        return _replace_reject(res, Reject.OUTSIDE)
    if prior_en is not None and prior_cov is not None:
        nu = en - np.asarray(prior_en, float)
        S = np.asarray(prior_cov, float)[:2, :2] + cov[:2, :2]
        d2 = float(nu @ np.linalg.solve(S, nu))
        res.details["nis"] = d2
        from scipy.stats import chi2  # lazily: scipy.stats is most of a short command's start-up

        if d2 > chi2.ppf(conf.gate_chi2_p, 2):
            return _replace_reject(res, Reject.GATE)
    return res


def _replace_reject(res: Registration, reason: Reject) -> Registration:
    from dataclasses import replace

    return replace(res, ok=False, reason=reason)


def _fit_similarity(src: F64, dst: F64) -> F64:
    """Least-squares similarity (Umeyama without reflection) as a 2x3 matrix."""
    ms, md = src.mean(0), dst.mean(0)
    s0, d0 = src - ms, dst - md
    a = float(np.sum(s0[:, 0] * d0[:, 0] + s0[:, 1] * d0[:, 1]))
    b = float(np.sum(s0[:, 0] * d0[:, 1] - s0[:, 1] * d0[:, 0]))
    n2 = float(np.sum(s0**2)) + 1e-12
    a, b = a / n2, b / n2
    lin = np.array([[a, -b], [b, a]])
    return np.c_[lin, md - lin @ ms]

