"""Example simulator frames beside the map tile they show (docs/design/simulator.md): ``python examples/sim_frames.py``.

Writes ``docs/sim/<condition>.jpg``: left, the orthophoto around the camera footprint (north up, as the map
pack stores it); right, the simulated camera frame (drone heading north, nadir camera, 60 m, 640x512).
"""

from __future__ import annotations

import argparse
import math
import tempfile
from pathlib import Path

import cv2
import numpy as np

from mapbuild.simulate import AppearanceConf, CameraConf, Light, Season, Style, Weather
from mapbuild.simulate.appearance import params_for
from mapbuild.simulate.render import GroundMap, Pose, Renderer
from mapbuild.simulate.simulator import camera_from_conf
from runtime.frames import R_body_cam_nadir, rot_x, rot_y, rot_z

CONDITIONS: dict[str, AppearanceConf] = {
    "satellite-like": AppearanceConf(style=Style.SATELLITE),
    "default": AppearanceConf(),
    "dry": AppearanceConf(season=Season.DRY),
    "autumn": AppearanceConf(season=Season.AUTUMN),
    "snow": AppearanceConf(season=Season.SNOW),
    "low-sun": AppearanceConf(light=Light.LOW_SUN),
    "cloud-shadows": AppearanceConf(light=Light.CLOUD_SHADOWS),
    "dim": AppearanceConf(light=Light.DIM),
    "haze": AppearanceConf(weather=Weather.HAZE),
    "overcast": AppearanceConf(weather=Weather.OVERCAST),
    "rain": AppearanceConf(weather=Weather.RAIN),
    "autumn-dim-rain": AppearanceConf(season=Season.AUTUMN, weather=Weather.RAIN, light=Light.DIM),
}


def map_tile(gmap: GroundMap, center: np.ndarray, half_m: float, size_px: int) -> np.ndarray:
    """North-up crop of the map around ``center`` (ENU), resampled to ``size_px``."""
    xs = np.linspace(center[0] - half_m, center[0] + half_m, size_px)
    ys = np.linspace(center[1] + half_m, center[1] - half_m, size_px)
    X, Y = np.meshgrid(xs, ys)
    A = gmap.A_px_enu
    col = (A[0, 0] * X + A[0, 1] * Y + A[0, 2]).astype(np.float32)
    row = (A[1, 0] * X + A[1, 1] * Y + A[1, 2]).astype(np.float32)
    return cv2.remap(gmap.rgb, col, row, cv2.INTER_AREA if half_m * 2 / size_px > gmap.gsd_m else cv2.INTER_LINEAR)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--ortho", type=Path, default=None, help="orthophoto (default: a generated synthetic map)")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "sim")
    ap.add_argument("--altitude", type=float, default=60.0)
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    ortho = args.ortho
    tmp = tempfile.TemporaryDirectory()
    if ortho is None:
        ortho = Path(tmp.name) / "synthmap.tif"
        if not ortho.exists():
            try:
                from mapbuild.synthmap import SynthMapConf
                from mapbuild.synthmap import run as synth

                synth(SynthMapConf(size_m=600.0, gsd=0.3, seed=4), ortho)
            except ImportError:
                from mapbuild.simulate.testmaps import make_test_map

                make_test_map(ortho, size_m=600.0, gsd_m=0.3)
    gmap = GroundMap.load(ortho)
    conf = CameraConf()
    cam = camera_from_conf(conf)
    center = np.array([20.0, -35.0, args.altitude])
    # A realistic cruise attitude: heading north, pitched 8 deg forward into the motion, 2 deg roll.
    R_enu_body = rot_z(math.pi / 2) @ rot_y(math.radians(8)) @ rot_x(math.radians(2))
    pose = Pose(R_enu_body @ R_body_cam_nadir, center)
    half = args.altitude * math.tan(math.radians(50)) * 1.1
    tile = map_tile(gmap, center, half, 512)
    for name, app in CONDITIONS.items():
        r = Renderer(gmap, cam, conf, params_for(app), np.random.default_rng(1))
        frame = r.render(pose, np.random.default_rng(2), blur_px=(0.0, 0.6))
        canvas = np.full((512, 512 + 16 + 640, 3), 255, np.uint8)
        canvas[:, :512] = tile
        canvas[:, 528:] = frame
        small = cv2.resize(canvas, None, fx=0.75, fy=0.75, interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(args.out / f"{name}.jpg"), small[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 85])
        print(args.out / f"{name}.jpg")
    tmp.cleanup()


if __name__ == "__main__":
    main()
