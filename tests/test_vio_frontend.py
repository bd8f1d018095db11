"""Frontend: track accuracy on frames rendered from a real orthophoto with known motion; outlier rejection."""

from __future__ import annotations

import numpy as np
import pytest
from vio_helpers import camera, load_texture

from runtime.vio.conf import FrontendConf
from runtime.vio.frontend import Frontend
from runtime.vio.synthetic import GroundRenderer, Pattern, make_trajectory


@pytest.fixture(scope="module")
def texture(pix4d_ortho):
    return load_texture(pix4d_ortho)


def _project(cam, T_world_body, P):
    Tcw = np.linalg.inv(T_world_body @ cam.T_body_cam_matrix)
    pc = P @ Tcw[:3, :3].T + Tcw[:3, 3]
    return pc[:, :2] / pc[:, 2:3] @ cam.K[:2, :2].T + cam.K[:2, 2]


def _run_tracks(texture, predict: bool, traj, t_end: float = 4.0, conf: FrontendConf | None = None):
    tex, gsd = texture
    cam = camera()
    rend = GroundRenderer(tex, gsd, cam)
    fe = Frontend(cam, conf)
    Tbc = cam.T_body_cam_matrix
    first: dict[int, np.ndarray] = {}
    errs, counts, prev = [], [], None
    rng = np.random.default_rng(1)
    for t in np.arange(0.0, t_end, 1 / 24):
        T = traj.pose(t)
        R = None
        if predict and prev is not None:
            R = (T @ Tbc)[:3, :3].T @ (prev @ Tbc)[:3, :3]
        ft = fe.process(int(t * 1e9), rend.render(T, noise_sigma=1.0, rng=rng), R)
        prev = T
        for i, tid in enumerate(ft.ids.tolist()):
            if tid not in first:
                first[tid] = rend.ground_point(T, ft.uv[i:i + 1])[0]
        P = np.array([first[i] for i in ft.ids.tolist()])
        errs.append(np.linalg.norm(_project(cam, T, P) - ft.uv, axis=1))
        counts.append(ft.n_inliers)
    return np.concatenate(errs[1:]), np.array(counts[1:])


def test_track_accuracy_on_rendered_frames(texture):
    """Every track is compared with the true projection of the ground point it started on."""
    traj = make_trajectory(Pattern.FIGURE8, duration_s=6, altitude=50, hover_s=0.5, ramp_s=2)
    err, counts = _run_tracks(texture, True, traj)
    assert np.median(err) < 0.5
    assert np.percentile(err, 95) < 1.6
    assert np.percentile(err, 99.5) < 4.0  # no gross outliers survive RANSAC + the keyframe check
    assert counts.min() > 100


def test_gyro_prediction_keeps_tracks_through_fast_yaw(texture):
    """A 90 deg/s yaw moves the image corners by ~20 px per frame. With a single-level KLT (the cheap
    setting), only the gyro prediction keeps the tracks; the default 3-level pyramid copes either way."""
    spin = _Spin(np.radians(90.0))
    one_level = FrontendConf(klt_levels=0)
    err_p, cnt_p = _run_tracks(texture, True, spin, 2.0, one_level)
    _, cnt_n = _run_tracks(texture, False, spin, 2.0, one_level)
    # KLT's translational patch model drifts under 3.75 deg of roll per frame: ~1 px after 2 s
    assert np.median(err_p) < 2.0
    assert cnt_p.mean() > cnt_n.mean() + 10, (cnt_p.mean(), cnt_n.mean())


class _Spin:
    """Hover with a constant yaw rate (only ``pose`` is needed by the frontend test)."""

    def __init__(self, rate):
        self.rate = rate

    def pose(self, t):
        from runtime.frames import make_T, rot_z

        return make_T(rot_z(self.rate * t), [0.0, 0.0, 50.0])


def test_default_ransac_rejects_outliers_between_frames(texture):
    """The default RANSAC model (a ground-plane homography) on true correspondences between consecutive
    frames with 20 % planted outliers: it drops the outliers and keeps the inliers. (Which model is better is
    a measurement, not a property: it belongs to benchmarks, not to this test.)"""
    tex, gsd = texture
    cam = camera()
    rend = GroundRenderer(tex, gsd, cam)
    traj = make_trajectory(Pattern.FIGURE8, duration_s=20, altitude=60)
    rng = np.random.default_rng(0)
    fe = Frontend(cam, FrontendConf())
    caught = missed = dropped = kept = 0
    for t in np.arange(5, 15, 1.0):
        T0, T1 = traj.pose(t), traj.pose(t + 1 / 24)
        uv0 = rng.uniform([20, 20], [620, 490], (200, 2))
        uv1 = _project(cam, T1, rend.ground_point(T0, uv0)) + rng.normal(0, 0.3, (200, 2))
        out = rng.random(200) < 0.2
        ang = rng.uniform(0, 2 * np.pi, 200)
        uv1[out] += (rng.uniform(2, 30, 200)[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1))[out]
        inl = fe._ransac(uv0, uv1)
        caught += int((~inl & out).sum())
        missed += int((inl & out).sum())
        dropped += int((~inl & ~out).sum())
        kept += int((inl & ~out).sum())
    assert caught / (caught + missed) > 0.98 and kept / (kept + dropped) > 0.98, (caught, missed, dropped, kept)


def test_textureless_frame_is_reported():
    cam = camera()
    fe = Frontend(cam)
    flat = np.full((cam.height, cam.width), 128, np.uint8)
    for i in range(3):
        ft = fe.process(i * 41_666_667, flat)
    assert ft.textureless
    assert len(ft.ids) == 0


def test_top_up_searches_only_the_cells_short_of_corners(texture):
    """``_detect`` fills the grid cells under their cap and no others, with the corners a search of the
    whole frame finds there (the search box is the short cells' bounding box)."""
    tex, gsd = texture
    cam = camera()
    traj = make_trajectory(Pattern.FIGURE8, duration_s=10.0, altitude=50.0)
    img = GroundRenderer(tex, gsd, cam).render(traj.pose(1.0))
    conf = FrontendConf()
    fe = Frontend(cam, conf)
    every = fe._detect(img, conf.max_features)  # empty grid: the whole frame
    h, w = img.shape[:2]
    cells = fe._cells(every, w, h)
    emptied = [0, 1, conf.grid_rows]  # the top-left corner of the grid: rows 0-1 of column 0, row 0 of column 1
    fe._px = every[~np.isin(cells, emptied)]
    cap = -(-conf.max_features // (conf.grid_cols * conf.grid_rows))
    have = np.bincount(fe._cells(fe._px, w, h), minlength=conf.grid_cols * conf.grid_rows)
    new = fe._detect(img, conf.max_features)
    got = fe._cells(new, w, h)
    assert set(got.tolist()) <= set(np.flatnonzero(have < cap).tolist())  # only cells short of their cap
    assert set(emptied) <= set(got.tolist())
    assert (np.bincount(got, minlength=len(have)) + have).max() <= cap
    # in the emptied cells, the corners the full-frame search found there (to GFTT's sub-pixel rounding)
    mine, theirs = new[np.isin(got, emptied)], every[np.isin(cells, emptied)]
    d = np.linalg.norm(mine[:, None] - theirs[None], axis=2).min(axis=1)
    assert np.median(d) < 0.5
