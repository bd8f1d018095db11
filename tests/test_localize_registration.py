"""Sub-tile registration on real orthophotos, a generated map and real pack tiles."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import rasterio

from runtime.localize.registration import (
    Method,
    Model,
    Reference,
    RegistrationConf,
    Reject,
    reference_from_tiles,
    register,
)


class Ortho:
    """A real orthophoto with its georeferencing (north-up, square pixels)."""

    def __init__(self, path: Path) -> None:
        with rasterio.open(path) as ds:
            a = np.moveaxis(ds.read(), 0, 2)
            self.e0, self.n0, self.mpp = float(ds.transform.c), float(ds.transform.f), float(ds.transform.a)
        self.image = np.ascontiguousarray(a[..., :3])
        self.valid = a[..., 3] > 0

    def en(self, col: float, row: float) -> np.ndarray:
        """Map coordinates of a pixel centre."""
        return np.array([self.e0 + (col + 0.5) * self.mpp, self.n0 - (row + 0.5) * self.mpp])

    def px(self, en: np.ndarray) -> np.ndarray:
        return np.array([(en[0] - self.e0) / self.mpp - 0.5, (self.n0 - en[1]) / self.mpp - 0.5])

    def view(self, centre_en: np.ndarray, side_m: float, rot_deg: float = 0.0, scale: float = 1.0
             ) -> tuple[np.ndarray, np.ndarray]:
        """A north-up view of ``side_m`` centred on ``centre_en`` (sub-pixel), optionally turned clockwise
        by ``rot_deg`` and at a ground resolution off by ``scale``."""
        n = int(round(side_m / self.mpp))
        th = math.radians(rot_deg)
        A = scale * np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
        c = (n - 1) / 2
        M = np.c_[A, self.px(centre_en) - A @ np.array([c, c])]
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        img = cv2.warpAffine(self.image, M, (n, n), flags=flags)
        val = cv2.warpAffine(self.valid.astype(np.uint8), M, (n, n), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP) > 0
        img[~val] = 0
        return img, val

    def reference(self, centre_en: np.ndarray, side_m: float) -> Reference:
        c = np.round(self.px(centre_en)).astype(int)
        h = int(round(side_m / self.mpp / 2))
        r0, c0 = max(0, c[1] - h), max(0, c[0] - h)
        img, val = self.image[r0: c[1] + h, c0: c[0] + h], self.valid[r0: c[1] + h, c0: c[0] + h]
        centre = self.en(c0 + (img.shape[1] - 1) / 2, r0 + (img.shape[0] - 1) / 2)
        return reference_from_tiles([img], [centre], self.mpp, [val])


@pytest.fixture(scope="module")
def brighton(brighton_ortho: Path) -> Ortho:
    return Ortho(brighton_ortho)


@pytest.fixture(scope="module")
def pix4d(pix4d_ortho: Path) -> Ortho:
    return Ortho(pix4d_ortho)


@pytest.fixture(scope="module")
def synth() -> Ortho:
    """A generated map (300 m at 0.5 m) wrapped like an orthophoto."""
    from mapbuild.synthmap import make_layout, render_window

    o = Ortho.__new__(Ortho)
    o.image = render_window(make_layout(300.0, 21), 0.5, 0, 0, 600, 600)
    o.valid = np.ones(o.image.shape[:2], bool)
    o.e0, o.n0, o.mpp = 500000.0, 5300000.0, 0.5
    return o


def _centre(o: Ortho) -> np.ndarray:
    return o.en((o.image.shape[1] - 1) / 2, (o.image.shape[0] - 1) / 2)


SHIFTS_M = [(0.0, 0.0), (7.3, -4.1), (-12.6, 9.25), (15.0, 14.0), (-3.3, -17.7)]


@pytest.mark.parametrize("which", ["brighton", "pix4d", "synth"])
@pytest.mark.parametrize("method", [Method.ROOTSIFT, Method.ORB, Method.PHASE])
def test_shifted_crop_recovers_the_shift(which: str, method: Method, request: pytest.FixtureRequest) -> None:
    o: Ortho = request.getfixturevalue(which)
    tile_c = _centre(o)
    ref = o.reference(tile_c, 100.0)
    conf = RegistrationConf(method=method)
    for de, dn in SHIFTS_M:
        truth = tile_c + (de, dn)
        q, v = o.view(truth, 50.0)
        res = register(q, ref, conf, query_valid=v)
        assert res.ok, (which, de, dn, res.reason)
        err = np.linalg.norm(res.en_map - truth)
        assert err < 0.5, (which, de, dn, err)
        np.testing.assert_allclose(res.offset_en_m, res.en_map - ref.anchor_en)
        # ORB's binary keypoints give a looser rotation; phase correlation only samples a few angles
        tol = {Method.ORB: 2.0, Method.PHASE: 2.5}.get(method, 1.0)
        assert abs(res.heading_correction_deg) < tol


def test_rotation_scale_and_homography(brighton: Ortho) -> None:
    tile_c = _centre(brighton)
    ref = brighton.reference(tile_c, 100.0)
    for model in Model:
        for rot, sc, (de, dn) in [(12.0, 1.04, (5.0, -6.0)), (-20.0, 0.96, (-9.0, 3.0))]:
            truth = tile_c + (de, dn)
            q, v = brighton.view(truth, 50.0, rot, sc)
            res = register(q, ref, RegistrationConf(model=model), query_valid=v)
            assert res.ok, res.reason
            assert np.linalg.norm(res.en_map - truth) < 0.5
            assert res.heading_correction_deg == pytest.approx(rot, abs=0.5)
            assert res.scale == pytest.approx(sc, abs=0.01)


def test_heading_correction_sign_matches_prepare_view(brighton: Ortho) -> None:
    """A camera image rendered with heading h, prepared north-up with an assumed heading h + d, needs a
    correction of -d: true heading = assumed + correction."""
    from runtime.vpr.prepare import prepare_view

    tile_c = _centre(brighton)
    truth = tile_c + (4.0, -3.0)
    north_up, _ = brighton.view(truth, 60.0)
    n = north_up.shape[0]
    h = 40.0
    # the camera's image-up points along the heading: its image is the north-up view turned by -h
    cam = np.asarray(cv2.warpAffine(north_up, cv2.getRotationMatrix2D(((n - 1) / 2, (n - 1) / 2), h, 1.0), (n, n)),
                     np.uint8)
    ref = brighton.reference(tile_c, 100.0)
    for d in (6.0, -9.0):
        view = prepare_view(cam, out_px=n, heading_deg=h + d)
        res = register(view.image, ref, query_valid=view.valid)
        assert res.ok, res.reason
        assert res.heading_correction_deg == pytest.approx(-d, abs=0.7)
        assert np.linalg.norm(res.en_map - truth) < 0.5


def test_nadir_offset_gives_the_camera_position(synth: Ortho) -> None:
    tile_c = _centre(synth)
    ref = synth.reference(tile_c, 120.0)
    camera_en = tile_c + (-6.0, 8.0)
    offset = np.array([10.0, -7.5])  # the view is centred 10 m east, 7.5 m south of the nadir point
    q, v = synth.view(camera_en + offset, 50.0)
    res = register(q, ref, query_valid=v, nadir_offset_en_m=offset)
    assert res.ok and np.linalg.norm(res.en_map - camera_en) < 0.5


def test_query_at_another_resolution(brighton: Ortho) -> None:
    tile_c = _centre(brighton)
    ref = brighton.reference(tile_c, 100.0)
    truth = tile_c + (3.0, 6.0)
    q, v = brighton.view(truth, 50.0, scale=0.8)  # 0.4 m per query pixel
    res = register(q, ref, query_valid=v, query_m_per_px=0.8 * brighton.mpp)
    assert res.ok and np.linalg.norm(res.en_map - truth) < 0.5 and res.scale == pytest.approx(1, abs=0.02)


@pytest.mark.parametrize("method", [Method.ROOTSIFT, Method.ORB, Method.PHASE])
def test_wrong_tile_is_rejected(method: Method, brighton: Ortho, pix4d: Ortho, synth: Ortho) -> None:
    conf = RegistrationConf(method=method)
    cases = [
        (brighton.view(_centre(brighton), 50.0)[0], pix4d.reference(_centre(pix4d), 100.0)),
        (pix4d.view(_centre(pix4d), 50.0)[0], synth.reference(_centre(synth), 100.0)),
        (synth.view(_centre(synth), 50.0)[0], brighton.reference(_centre(brighton), 100.0)),
        # the same generated landscape, 100 m away: similar fields and trees, different place
        (synth.view(synth.en(100, 100), 50.0)[0], synth.reference(synth.en(400, 420), 100.0)),
    ]
    for q, ref in cases:
        res = register(q, ref, conf)
        assert not res.ok and res.reason is not None, res


def test_implausible_scale_is_rejected(brighton: Ortho) -> None:
    tile_c = _centre(brighton)
    q, v = brighton.view(tile_c, 50.0, scale=1.3)
    res = register(q, brighton.reference(tile_c, 100.0), query_valid=v)
    assert not res.ok and res.reason is Reject.SCALE and res.details["scale"] == pytest.approx(1.3, abs=0.03)


def test_chi2_gate_and_covariance(pix4d: Ortho) -> None:
    tile_c = _centre(pix4d)
    ref = pix4d.reference(tile_c, 100.0)
    truth = tile_c + (5.0, 5.0)
    q, v = pix4d.view(truth, 50.0)
    near = register(q, ref, query_valid=v, prior_en=truth + 1.0, prior_cov=np.eye(2) * 4.0)
    assert near.ok and near.details["nis"] < 5
    far = register(q, ref, query_valid=v, prior_en=truth + 30.0, prior_cov=np.eye(2) * 4.0)
    assert not far.ok and far.reason is Reject.GATE
    cov = near.cov
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    sd = math.sqrt(np.trace(cov[:2, :2]) / 2)
    conf = RegistrationConf()
    assert conf.sigma_floor_m <= sd < 2.0
    # noisier input, fewer and looser inliers: the covariance grows
    noisy = np.clip(q.astype(float) + np.random.default_rng(0).normal(0, 25, q.shape), 0, 255).astype(np.uint8)
    noisy = np.asarray(cv2.GaussianBlur(noisy, (0, 0), 1.2), np.uint8)
    res = register(noisy, ref, replace(conf, sigma_floor_m=0.0), query_valid=v)
    base = register(q, ref, replace(conf, sigma_floor_m=0.0), query_valid=v)
    assert res.ok and base.ok
    assert np.trace(res.cov_en) > np.trace(base.cov_en)


def test_mosaic_of_overlapping_tiles_is_the_map(brighton: Ortho) -> None:
    o = brighton
    tiles, centres = [], []
    n = 80  # 40 m tiles at 0.5 m, 20 m stride
    for r0 in (20, 60, 100):
        for c0 in (20, 60, 100):
            tiles.append(o.image[r0: r0 + n, c0: c0 + n])
            centres.append(o.en(c0 + (n - 1) / 2, r0 + (n - 1) / 2))
    ref = reference_from_tiles(tiles, centres, o.mpp)
    assert ref.image.shape == (160, 160, 3)
    np.testing.assert_allclose(ref.nw_en, o.en(20, 20) + (-0.25, 0.25))
    np.testing.assert_array_equal(ref.image[ref.valid], o.image[20:180, 20:180][ref.valid])
    np.testing.assert_allclose(ref.px_to_en(ref.en_to_px(np.array([o.e0 + 50, o.n0 - 40]))), [[o.e0 + 50, o.n0 - 40]])
    np.testing.assert_allclose(ref.anchor_en, centres[0])


def test_registration_against_pack_tiles(brighton_ortho: Path, brighton: Ortho, tmp_path: Path) -> None:
    """Tiles from a real map pack (finer than the query), the best tile and its neighbours."""
    from mapbuild import tiling
    from runtime.pack import MapPack

    conf = tiling.TileConf(stride_m=20.0, footprint_m=40.0, tile_px=160, thumb_px=16, min_valid=0.5)
    pack = MapPack.open(tiling.run(conf, [brighton_ortho], tmp_path / "b.fpack").path)
    truth = _centre(brighton) + (6.5, -4.0)
    best = pack.nearest_tile(truth[0] + 9.0, truth[1] - 7.0)  # a retrieval that is one tile off
    ids = pack.tiles_within(pack.tiles.easting[best], pack.tiles.northing[best], 30.0)
    assert ids[0] == best and len(ids) >= 3
    centres = np.c_[pack.tiles.easting[ids], pack.tiles.northing[ids]]
    ref = reference_from_tiles(list(pack.tile_images(ids)), centres, pack.grid.gsd_m)
    q, v = brighton.view(truth, 40.0)
    res = register(q, ref, query_valid=v, query_m_per_px=brighton.mpp)
    assert res.ok, res.reason
    assert np.linalg.norm(res.en_map - truth) < 0.5
    np.testing.assert_allclose(res.offset_en_m, truth - [pack.tiles.easting[best], pack.tiles.northing[best]], atol=0.5)
