"""Tilted single photos: ``foundloc query --roll/--pitch`` and ``mapbuild eval-vpr``'s roll_deg/pitch_deg.

A real orthophoto (Autzen, ../shared/data/autzen) is the map; the photos are the simulator's exact
ground-plane renderings of it from 70 m with the body tilted as a multirotor leans into the wind. The truth
attitude is built here from the aerospace (NED, forward-right-down) Z-Y-X angles, independently of the
product's conversion. Given the attitude, the point below the camera must come back to a working pixel;
taken as nadir, it is off by about h * tan(tilt), towards where the optical axis meets the ground.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import rasterio
from affine import Affine
from numpy.typing import NDArray
from rasterio.windows import Window
from typer.testing import CliRunner, Result

from mapbuild import build
from mapbuild.cli import app as mapbuild_app
from mapbuild.simulate.appearance import AppearanceParams
from mapbuild.simulate.config import CameraConf
from mapbuild.simulate.render import GroundMap, Pose, Renderer
from mapbuild.simulate.simulator import camera_from_conf
from runtime.camera import PinholeRadTan
from runtime.cli import app as foundloc_app
from runtime.frames import rot_z
from runtime.localize.query import QueryJob, _views
from runtime.pack import MapPack
from runtime.vpr import query as vq
from runtime.vpr.retrieval import Retriever

runner = CliRunner()
AGL = 70.0
STRIDE = 20.0
# (east, north) of the drone from the map centre, heading, aerospace roll, pitch (deg)
POSES = [(7.0, -5.0, 30.0, 5.0, -15.0), (-40.0, 30.0, 200.0, -8.0, 12.0), (35.0, 40.0, 120.0, 0.0, -15.0)]
NADIR_TOL_M = 3.0  # the verification places the nadir to a few working pixels (0.47 m) on an exact view


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory, shared_data: Path) -> tuple[GroundMap, Path]:
    """A 213 m square of the Autzen orthophoto and its pack (60 m tiles every 20 m)."""
    d = tmp_path_factory.mktemp("attitude")
    crop = d / "autzen_crop.tif"
    with rasterio.open(shared_data / "autzen" / "autzen_ortho_epsg2994.tif") as ds:
        w = Window(1250, 1750, 700, 700)  # stadium, parking lots, roads, trees
        tf = ds.transform @ Affine.translation(w.col_off, w.row_off)
        with rasterio.open(crop, "w", **(ds.profile | {"width": w.width, "height": w.height, "transform": tf})) as out:
            out.write(ds.read(window=w))
    pack = d / "autzen.fpack"
    build.run([crop], pack, tile_overrides={"stride_m": STRIDE, "footprint_m": 60.0, "tile_px": 128},
              vpr_overrides={"vocab": {"n_clusters": 32}}, quiet=True)
    return GroundMap.load(crop), pack


@pytest.fixture(scope="module")
def camera() -> PinholeRadTan:
    return camera_from_conf(CameraConf(noise=False, hfov_deg=90.0))  # 640x512, the simulator's lens distortion


def _R_enu_body(heading: float, roll: float, pitch: float) -> NDArray[np.float64]:
    """Aerospace Z-Y-X attitude (NED world, FRD body) written in ENU / FLU."""
    def r(axis: int, deg: float) -> NDArray[np.float64]:
        c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
        i, j = [(1, 2), (2, 0), (0, 1)][axis]
        m = np.eye(3)
        m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
        return m

    R_ned_frd = r(2, heading) @ r(1, pitch) @ r(0, roll)
    ned_enu, frd_flu = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]]), np.diag([1.0, -1, -1])
    return np.asarray(ned_enu @ R_ned_frd @ frd_flu)


def _photo(
    site: tuple[GroundMap, Path], cam: PinholeRadTan, pose: tuple[float, ...]
) -> tuple[NDArray[np.uint8], NDArray[np.float64], NDArray[np.float64]]:
    """The rendered photo, the truth nadir (pack easting, northing) and where the optical axis meets the
    ground relative to it (east, north)."""
    gmap, pack = site
    x, y, heading, roll, pitch = pose
    R_enu_cam = _R_enu_body(heading, roll, pitch) @ cam.T_body_cam_matrix[:3, :3]
    img = Renderer(gmap, cam, CameraConf(noise=False), AppearanceParams(), np.random.default_rng(0)).render(
        Pose(R_enu_cam, np.array([x, y, AGL])), np.random.default_rng(1))
    lat, lon, _ = gmap.origin.to_geodetic(np.array([x, y, 0.0]))
    e, n = MapPack.open(pack).from_lonlat(float(np.ravel(lon)[0]), float(np.ravel(lat)[0]))
    axis = R_enu_cam[:, 2]
    return img, np.array([float(e), float(n)]), AGL / -axis[2] * axis[:2]


def test_tilted_photo_nadir_with_and_without_attitude(site: tuple[GroundMap, Path], camera: PinholeRadTan) -> None:
    r = Retriever.from_pack(site[1])
    for pose in POSES:
        img, truth, axis_en = _photo(site, camera, pose)
        _, _, heading, roll, pitch = pose
        tilted = vq.query_image(r, img, heading_deg=heading, agl_m=AGL, camera=camera, k=5,
                                roll_deg=roll, pitch_deg=pitch)
        nadir = vq.query_image(r, img, heading_deg=heading, agl_m=AGL, camera=camera, k=5)
        assert tilted.verified is not None and nadir.verified is not None
        err = tilted.verified.en_map[0] - truth
        off = nadir.verified.en_map[0] - truth
        expect = AGL * math.tan(math.acos(math.cos(math.radians(roll)) * math.cos(math.radians(pitch))))
        print(f"\npose {pose}: with attitude nadir {np.hypot(*err):.1f} m, top tile "
              f"{np.hypot(*(tilted.en_map[0] - truth)):.1f} m; as nadir {np.hypot(*off):.1f} m "
              f"(h tan(tilt) {expect:.1f} m)")
        assert np.hypot(*err) < NADIR_TOL_M
        assert np.hypot(*(tilted.en_map[0] - truth)) <= STRIDE * math.sqrt(0.5) + 1.0  # the tile holding it
        # taken as nadir, the "nadir" is where the optical axis meets the ground
        assert 0.7 * expect < np.hypot(*off) < 1.3 * expect
        assert float(off @ axis_en) / (np.hypot(*off) * np.hypot(*axis_en)) > 0.95


def test_the_photo_is_orthorectified_as_the_loop_does(site: tuple[GroundMap, Path], camera: PinholeRadTan) -> None:
    """The same view as the localization loop's keyframe with that attitude (VIO yaw arbitrary)."""
    r = Retriever.from_pack(site[1])
    pose = POSES[0]
    img, _, _ = _photo(site, camera, pose)
    _, _, heading, roll, pitch = pose
    res = vq.query_image(r, img, heading_deg=heading, agl_m=AGL, camera=camera, k=1, roll_deg=roll, pitch_deg=pitch)
    yaw_map = math.pi / 2 - math.radians(heading)
    R_odom_body = rot_z(0.7 - yaw_map) @ _R_enu_body(heading, roll, pitch)  # odom yaw 0.7 rad off the map's
    job = QueryJob(0, 0, img, R_odom_body, np.zeros(3), AGL, yaw_map, None)
    loop = _views(r, job, [yaw_map], camera)[0]
    diff = np.abs(loop.image.astype(int) - res.view.image.astype(int))
    assert (loop.valid == res.view.valid).mean() > 0.999 and diff.mean() < 0.1
    flat = vq.query_image(r, img, heading_deg=heading, agl_m=AGL, camera=camera, k=1)
    assert np.abs(loop.image.astype(int) - flat.view.image.astype(int)).mean() > 5  # the tilt matters


def _cli(args: list[str]) -> Result:
    return runner.invoke(foundloc_app, ["query", *args])


def test_foundloc_query_roll_pitch(site: tuple[GroundMap, Path], camera: PinholeRadTan, tmp_path: Path) -> None:
    img, truth, _ = _photo(site, camera, POSES[2])
    photo, cam_yaml = tmp_path / "photo.png", tmp_path / "sensor.yaml"
    cv2.imwrite(str(photo), img[..., ::-1])
    camera.write_yaml(cam_yaml)
    _, _, heading, roll, pitch = POSES[2]
    base = ["--pack", str(site[1]), str(photo), "--heading", str(heading), "--agl", str(AGL), "--camera", str(cam_yaml)]
    res = _cli([*base, "--roll", str(roll), "--pitch", str(pitch), "-k", "3"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    att = out["attitude"]
    assert (att["roll_deg"], att["pitch_deg"]) == (roll, pitch) and "nose up" in att["convention"]
    best = out["results"][0]
    assert out["verified"] and np.hypot(best["nadir_easting"] - truth[0], best["nadir_northing"] - truth[1]) < 3.0
    nadir = _cli(base)
    assert nadir.exit_code == 0 and json.loads(nadir.output)["attitude"] is None
    # refused before the pack opens, naming the option
    for extra, option, words in [
        (["--pitch", "90"], "--pitch", "(-90, 90)"),
        (["--roll", "-95.5"], "--roll", "(-90, 90)"),
        (["--roll", "nan"], "--roll", "finite"),
        (["--pitch", "abc"], "--pitch", "valid number"),
    ]:
        bad = _cli([*base, *extra])
        assert bad.exit_code == 2 and option in bad.output and words in bad.output, bad.output
    no_agl = _cli(["--pack", str(site[1]), str(photo), "--heading", "120", "--pitch", "-15"])
    assert no_agl.exit_code == 2 and "--pitch" in no_agl.output
    assert "--agl" in no_agl.output and "--camera" in no_agl.output, no_agl.output
    no_heading = _cli(["--pack", str(site[1]), str(photo), "--agl", "70", "--camera", str(cam_yaml), "--roll", "3"])
    assert no_heading.exit_code == 2 and "--roll" in no_heading.output and "--heading" in no_heading.output


def _queries_csv(path: Path, rows: list[list[object]], header: list[str]) -> Path:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)
    return path


def test_eval_vpr_roll_pitch_columns(site: tuple[GroundMap, Path], camera: PinholeRadTan, tmp_path: Path) -> None:
    gmap, pack = site
    cam_yaml = tmp_path / "sensor.yaml"
    camera.write_yaml(cam_yaml)
    rows, flat = [], []
    for i, pose in enumerate(POSES):
        img, _, _ = _photo(site, camera, pose)
        cv2.imwrite(str(tmp_path / f"p{i}.png"), img[..., ::-1])
        lat, lon, _ = gmap.origin.to_geodetic(np.array([pose[0], pose[1], 0.0]))
        row = [f"p{i}.png", float(np.ravel(lat)[0]), float(np.ravel(lon)[0]), pose[2], AGL]
        rows.append([*row, pose[3], pose[4]])
        flat.append([*row, "", ""])  # empty cells: nadir
    header = ["image", "lat", "lon", "heading", "agl", "roll_deg", "pitch_deg"]

    def run(csv_path: Path) -> dict[str, float]:
        res = runner.invoke(mapbuild_app, ["eval-vpr", str(pack), str(csv_path), "--camera", str(cam_yaml),
                                           "--threshold", "15", "--json"])
        assert res.exit_code == 0, res.output
        return dict(json.loads(res.output))

    tilted = run(_queries_csv(tmp_path / "tilted.csv", rows, header))
    as_nadir = run(_queries_csv(tmp_path / "flat.csv", flat, header))
    print(f"\neval-vpr R@1 within 15 m: with roll/pitch {tilted['R@1']:.2f}, as nadir {as_nadir['R@1']:.2f}")
    assert tilted["R@1"] == 1.0 and as_nadir["R@1"] < 1.0
    for cells, words in [(["abc", ""], "roll_deg 'abc' is not a number"), (["", "91"], "pitch_deg: must be")]:
        bad_csv = _queries_csv(tmp_path / "bad.csv", [rows[0][:5] + cells], header)
        bad = runner.invoke(mapbuild_app, ["eval-vpr", str(pack), str(bad_csv), "--camera", str(cam_yaml)])
        assert bad.exit_code == 2 and "line 2" in bad.output and words in bad.output, bad.output
    no_agl = _queries_csv(tmp_path / "no_agl.csv", [rows[0][:4] + ["", *rows[0][5:]]], header)
    bad = runner.invoke(mapbuild_app, ["eval-vpr", str(pack), str(no_agl)])
    assert bad.exit_code == 2 and "roll_deg" in bad.output, bad.output
    assert "agl" in bad.output and "--camera" in bad.output, bad.output
