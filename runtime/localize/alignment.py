"""Map alignment of the VIO track: the gravity-constrained rigid transform ``T_map_odom``.

FoundLoc (He et al. 2023, arXiv:2310.16299, Sec. III) anchors the VIO trajectory in the world by aligning
the VIO positions of the N latest keyframes to their (filtered) VPR positions. VIO estimates gravity, so
its frame is already levelled: the unknowns are the yaw about gravity and a translation, and the
least-squares problem

    min_{psi, t}  sum_i  w_i || q_i - R_z(psi) p_i - t ||^2          (p_i: odom xy, q_i: map EN)

with ``w_i`` the information of keyframe i's observation (2 / trace of its covariance: a registration or
strip fix weighs about a hundred tile-level ones, as the fit's covariance assumes) times its Huber weight,
has the closed form (weighted 2-D Procrustes on centred points p~, q~)

    psi = atan2( sum w_i (p~_i x q~_i),  sum w_i (p~_i . q~_i) ),    t = q_bar - R_z(psi) p_bar.

Unlike the unconstrained 3-D rigid alignment (Kabsch/Umeyama, :func:`align_rigid_3d`), it stays well posed
for a straight (collinear) flight, where a full rotation about the flight line is unobservable.

Robustness beyond the least squares: hypotheses from every (or a sample of) two-keyframe minimal set
(RANSAC), inliers within ``inlier_strides`` tile strides, then Huber-weighted re-fit (IRLS) on the inliers.
The quality measure (:class:`Alignment` ``trusted``) requires enough inliers and inlier ratio, a track
extent that makes the yaw observable, a small propagated yaw standard deviation and a clear margin over
the best competing hypothesis (ambiguous alignments, e.g. from a consistent false-positive cluster that
ties with the truth, are not trusted).

Pure math: no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from itertools import combinations

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
_J = np.array([[0.0, -1.0], [1.0, 0.0]])  # d/dpsi R_z(psi) = R_z(psi) @ _J


@dataclass(frozen=True)
class AlignConf:
    """Sliding-window alignment settings; distances are in tile strides so they scale with the pack."""

    window: int = 24  # N latest keyframes with a VPR observation
    min_keyframes: int = 5
    inlier_strides: float = 1.0  # RANSAC inlier residual threshold
    huber_strides: float = 0.5  # Huber scale of the IRLS refit
    max_hypotheses: int = 300  # all pairs below this count, else a random sample
    min_pair_m: float = 10.0  # two keyframes closer than this give no yaw
    min_inliers: int = 5
    min_inlier_ratio: float = 0.4
    min_extent_m: float = 40.0  # inlier track extent below which yaw is not trusted
    max_yaw_std_deg: float = 8.0
    min_margin: int = 2  # inliers the best hypothesis must have over a competing distinct one
    seed: int = 0


@dataclass(frozen=True)
class Alignment:
    """``p_map = R_z(yaw) p_odom_xy + t`` with covariance of (yaw, t_e, t_n)."""

    yaw: float
    t: F64  # (2,)
    cov: F64  # (3, 3)
    inliers: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))
    rms_m: float = 0.0
    extent_m: float = 0.0
    margin: int = 0
    trusted: bool = False

    @property
    def R(self) -> F64:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, -s], [s, c]])

    @property
    def yaw_std_rad(self) -> float:
        return float(math.sqrt(max(self.cov[0, 0], 0.0)))

    def apply(self, p_odom: F64) -> F64:
        """Map positions (…, 2) of odom positions (…, 2 or 3)."""
        p = np.asarray(p_odom, dtype=float)[..., :2]
        return p @ self.R.T + self.t

    def rotate(self, d_odom: F64) -> F64:
        """Map-frame vector of an odom-frame displacement (…, 2 or 3)."""
        return np.asarray(d_odom, dtype=float)[..., :2] @ self.R.T

    def cov_at(self, p_odom: F64) -> F64:
        """2x2 covariance of ``apply(p_odom)`` from the alignment uncertainty (first order)."""
        p = np.asarray(p_odom, dtype=float)[:2]
        Jp = np.hstack([(self.R @ _J @ p)[:, None], np.eye(2)])
        return Jp @ self.cov @ Jp.T


def procrustes_yaw(p_odom: F64, q_map: F64, w: F64 | None = None) -> tuple[float, F64]:
    """Closed-form weighted least squares yaw and translation (the equation in the module docstring)."""
    p = np.asarray(p_odom, float)[:, :2]
    q = np.asarray(q_map, float)[:, :2]
    ww = np.ones(len(p)) if w is None else np.asarray(w, float)
    ww = ww / ww.sum()
    pb, qb = ww @ p, ww @ q
    pc, qc = p - pb, q - qb
    cross = float(np.sum(ww * (pc[:, 0] * qc[:, 1] - pc[:, 1] * qc[:, 0])))
    dot = float(np.sum(ww * (pc[:, 0] * qc[:, 0] + pc[:, 1] * qc[:, 1])))
    yaw = math.atan2(cross, dot)
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s], [s, c]])
    return yaw, qb - R @ pb


def align_rigid_3d(p_odom: F64, q_map: F64) -> tuple[F64, F64, F64]:
    """Unconstrained rigid alignment (Kabsch/Umeyama without scale) for comparison: ``q = R p + t``.

    Returns ``(R (3,3), t (3,), singular_values (3,))``. For a collinear track the second singular value
    of the cross-covariance vanishes and the rotation about the track line is arbitrary (noise decides
    it), which tilts the aligned track away from gravity: the degeneracy the gravity constraint removes.
    """
    p = np.asarray(p_odom, float)
    q = np.asarray(q_map, float)
    pb, qb = p.mean(0), q.mean(0)
    H = (p - pb).T @ (q - qb)
    U, S, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0)])
    R = Vt.T @ D @ U.T
    return R, qb - R @ pb, S


def align_window(
    p_odom: F64, q_map: F64, cov_map: F64, stride_m: float, conf: AlignConf = AlignConf()
) -> Alignment | None:
    """Robust gravity-constrained alignment of odom positions (N, 2|3) to VPR positions (N, 2).

    ``cov_map`` (N, 2, 2) are the VPR observation covariances (from filtering); they weight the fit and
    give the alignment covariance. Returns ``None`` when there are too few keyframes or no hypothesis.
    """
    p = np.asarray(p_odom, float)[:, :2]
    q = np.asarray(q_map, float)[:, :2]
    C = np.asarray(cov_map, float).reshape(-1, 2, 2)
    n = len(p)
    if n < max(conf.min_keyframes, 2):
        return None
    thr = conf.inlier_strides * stride_m
    pairs = _pairs(p, conf)
    if not pairs:
        return None
    best: tuple[int, float, float, F64, NDArray[np.bool_]] | None = None
    hyps: list[tuple[int, float, F64]] = []
    for i, j in pairs:
        yaw = math.atan2(q[j, 1] - q[i, 1], q[j, 0] - q[i, 0]) - math.atan2(p[j, 1] - p[i, 1], p[j, 0] - p[i, 0])
        c, s = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, -s], [s, c]])
        t = 0.5 * (q[i] + q[j] - R @ (p[i] + p[j]))
        res = np.linalg.norm(q - (p @ R.T + t), axis=1)
        inl = res < thr
        cnt = int(inl.sum())
        cost = float(np.sum(np.minimum(res, thr) ** 2))  # MSAC tie-break
        hyps.append((cnt, yaw, t))
        if best is None or (cnt, -cost) > (best[0], -best[1]):
            best = (cnt, cost, yaw, t, inl)
    assert best is not None
    inl = best[4]
    if inl.sum() < 2:
        return None
    # Weighted by the observations' information, as fit_covariance assumes: a tile-level fix (tens of metres)
    # must not pull the fit as hard as a registration or strip fix (a few metres) while the covariance says
    # the fit rests on the latter.
    info = 2.0 / np.maximum(np.trace(C, axis1=1, axis2=2), 1e-9)
    yaw, t = procrustes_yaw(p[inl], q[inl], info[inl])
    yaw, t, inl, w = _irls(p, q, yaw, t, thr, conf.huber_strides * stride_m, info)
    if inl.sum() < 2:
        return None
    R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    res = q - (p @ R.T + t)
    rms = float(np.sqrt(np.mean(np.sum(res[inl] ** 2, axis=1))))
    cov = fit_covariance(p[inl], C[inl], yaw, res[inl], w[inl])
    extent = track_extent(p[inl])
    margin = _margin(hyps, int(inl.sum()), yaw, t, thr, p)
    cnt = int(inl.sum())
    trusted = bool(
        cnt >= conf.min_inliers
        and cnt / n >= conf.min_inlier_ratio
        and extent >= conf.min_extent_m
        and math.degrees(math.sqrt(max(cov[0, 0], 0.0))) <= conf.max_yaw_std_deg
        and margin >= conf.min_margin
    )
    return Alignment(yaw=float(yaw), t=t, cov=cov, inliers=inl, rms_m=rms, extent_m=extent, margin=margin,
                     trusted=trusted)


def _pairs(p: F64, conf: AlignConf) -> list[tuple[int, int]]:
    n = len(p)
    allp = [(i, j) for i, j in combinations(range(n), 2) if np.linalg.norm(p[j] - p[i]) >= conf.min_pair_m]
    if len(allp) <= conf.max_hypotheses:
        return allp
    rng = np.random.default_rng(conf.seed)
    idx = rng.choice(len(allp), size=conf.max_hypotheses, replace=False)
    return [allp[k] for k in sorted(idx)]


def _irls(
    p: F64, q: F64, yaw: float, t: F64, thr: float, huber: float, info: F64, iters: int = 5
) -> tuple[float, F64, NDArray[np.bool_], F64]:
    """Huber-weighted re-fit (on top of the observations' ``info`` weights); inliers re-decided from the refined
    transform each iteration. Returns the Huber weights alone (``fit_covariance`` has the covariances)."""
    w = np.ones(len(p))
    inl = np.ones(len(p), bool)
    for _ in range(iters):
        R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        r = np.linalg.norm(q - (p @ R.T + t), axis=1)
        inl = r < thr
        if inl.sum() < 2:
            break
        w = np.where(r <= huber, 1.0, huber / np.maximum(r, 1e-12))
        yaw, t = procrustes_yaw(p[inl], q[inl], (w * info)[inl])
    return yaw, t, inl, w


def fit_covariance(p: F64, C: F64, yaw: float, res: F64, w: F64) -> F64:
    """Gauss-Newton covariance of (yaw, t) from per-keyframe VPR covariances, inflated by the residuals.

    Inflation by the reduced chi-square (when above 1) keeps the covariance honest when the VPR
    covariances are optimistic: the data, not the assumption, sets the scale.
    """
    R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    H = np.zeros((3, 3))
    chi2 = 0.0
    for pi, Ci, ri, wi in zip(p, C, res, w, strict=True):
        Jr = np.hstack([(R @ _J @ pi)[:, None], np.eye(2)])
        Wi = wi * np.linalg.inv(Ci + 1e-9 * np.eye(2))
        H += Jr.T @ Wi @ Jr
        chi2 += float(ri @ Wi @ ri)
    dof = max(2 * len(p) - 3, 1)
    scale = max(chi2 / dof, 1.0)
    try:
        cov: F64 = np.asarray(np.linalg.inv(H) * scale, dtype=np.float64)
    except np.linalg.LinAlgError:
        cov = np.diag([math.pi**2, 1e6, 1e6])
    return cov


def track_extent(p: F64) -> float:
    """Largest distance between two positions (sets the lever arm that makes yaw observable)."""
    if len(p) < 2:
        return 0.0
    d = p[:, None, :] - p[None, :, :]
    return float(np.sqrt(np.max(np.sum(d * d, axis=-1))))


def _margin(hyps: list[tuple[int, float, F64]], best_cnt: int, yaw: float, t: F64, thr: float, p: F64) -> int:
    """Support of the best minus that of the strongest hypothesis placing the track elsewhere."""
    centre = p.mean(0)
    R0 = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    c0 = R0 @ centre + t
    rival = 0
    for cnt, y, tt in hyps:
        R = np.array([[math.cos(y), -math.sin(y)], [math.sin(y), math.cos(y)]])
        # "Elsewhere": the track's centre lands more than two thresholds away, or its heading differs a lot.
        far = np.linalg.norm(R @ centre + tt - c0) > 2 * thr
        turned = abs(math.remainder(y - yaw, 2 * math.pi)) > math.radians(30)
        if (far or turned) and cnt > rival:
            rival = cnt
    return best_cnt - rival
