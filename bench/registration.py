"""Sub-tile registration accuracy: synthetic warps of real and generated maps, and the real
Brighton Beach photos against their orthophoto and GPS.

Part 1 (controlled): a query view (60 m, the tile footprint) is cut from a map around a known centre with a
known heading error, scale error (altitude error) and photometric change, and registered against a 140 m
reference (a tile and its neighbours at the 40 m / 60 m grid). Maps: the two real orthophotos in
``../shared/data`` and a generated one (:mod:`mapbuild.synthmap`). "wrong" queries come from another map and
must be rejected. Reported per method: acceptance, median / 90th percentile position error of accepted fixes,
heading error, false accepts (accepted with error > 3 m), time per registration.

Part 2 (real): each Brighton photo is orthorectified north-up at 0.5 m/px with its gimbal yaw as heading and
the DJI relative altitude as height above ground (flat beach site), then registered against the whole
orthophoto. Camera assumption (DJI FC300S, Phantom 3): 20 mm-equivalent lens (94 deg diagonal over the
4:3 sensor); the 16:9 photos are a full-width crop, so the horizontal FOV is 2 atan(17.3 / 20) = 81.7 deg,
fx = 800 / tan(40.9 deg) = 925 px at 1600x900, principal point at the centre, no distortion (the
photos are the camera's distortion-corrected JPEGs). This agrees with the data README's footprint of about
68 m at 40 m. The error is measured against the photo's GPS, which is itself only good to a few metres
(consumer GNSS, and the orthophoto's own georeferencing): a constant part of the difference is GPS/ortho
bias, so the table also gives the spread after removing the mean difference.

Run: ``python bench/registration.py [--quick]``.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from runtime.localize.registration import (  # noqa: E402
    Method,
    Reference,
    RegistrationConf,
    reference_from_tiles,
    register,
)

DATA = REPO.parent / "shared" / "data"
U8 = NDArray[np.uint8]


@dataclass
class MapImage:
    name: str
    image: U8
    valid: NDArray[np.bool_]
    m_per_px: float


def load_maps(seed: int = 0) -> list[MapImage]:
    import rasterio

    from mapbuild.synthmap import make_layout, render_window

    maps = []
    sources = (("brighton", "brighton_beach/orthophoto_0.5m.tif"), ("pix4d", "pix4d_ortho/pix4d_alpha_nodata.tif"))
    for name, rel in sources:
        with rasterio.open(DATA / rel) as ds:
            a = np.moveaxis(ds.read(), 0, 2)
            maps.append(MapImage(name, np.ascontiguousarray(a[..., :3]), a[..., 3] > 0, float(ds.transform.a)))
    lay = make_layout(500.0, seed)
    img = render_window(lay, 0.5, 0, 0, 1000, 1000)
    maps.append(MapImage("synthmap", img, np.ones(img.shape[:2], bool), 0.5))
    return maps


def photometric(img: U8, rng: np.random.Generator) -> U8:
    """Another day and another camera: gamma, gain, colour cast, blur, noise, JPEG."""
    f = img.astype(np.float32) / 255
    f = np.power(f, rng.uniform(0.6, 1.6)) * rng.uniform(0.7, 1.3) * rng.uniform(0.88, 1.12, 3)
    f = f + rng.uniform(-0.06, 0.06)
    out: U8 = np.clip(f * 255, 0, 255).astype(np.uint8)
    s = rng.uniform(0, 1.0)
    if s > 0.2:
        out = np.asarray(cv2.GaussianBlur(out, (0, 0), s), np.uint8)
    out = np.clip(out + rng.normal(0, 4, out.shape), 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(40, 90))])
    return np.asarray(cv2.imdecode(buf, cv2.IMREAD_UNCHANGED), np.uint8) if ok else out


def cut_query(m: MapImage, centre_px: NDArray[np.float64], rot_deg: float, scale: float, size_px: int
              ) -> tuple[U8, NDArray[np.bool_]]:
    """Query pixel p -> map pixel c + scale R(rot) (p - centre): a view rotated by ``rot`` (clockwise on
    screen) whose ground resolution is off by ``scale`` (as from an altitude error)."""
    th = math.radians(rot_deg)
    A = scale * np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    cq = np.array([(size_px - 1) / 2, (size_px - 1) / 2])
    M = np.c_[A, centre_px - A @ cq]
    q = cv2.warpAffine(m.image, M, (size_px, size_px), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    v = cv2.warpAffine(m.valid.astype(np.uint8), M, (size_px, size_px),
                       flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderValue=0) > 0
    q[~v] = 0
    return np.asarray(q, np.uint8), v


def ref_window(m: MapImage, centre_px: NDArray[np.float64], side_m: float) -> Reference:
    """A square reference around ``centre_px`` (clipped to the map), georeferenced in map pixel metres."""
    half = int(round(side_m / m.m_per_px / 2))
    c = np.round(centre_px).astype(int)
    r0, r1 = max(0, c[1] - half), min(m.image.shape[0], c[1] + half)
    c0, c1 = max(0, c[0] - half), min(m.image.shape[1], c[0] + half)
    img, val = m.image[r0:r1, c0:c1], m.valid[r0:r1, c0:c1]
    # map frame for the bench: E = x * mpp, N = -y * mpp (pixel corners), so pixel centre (x, y) is at
    # ((x + 0.5) mpp, -(y + 0.5) mpp)
    ce = ((c0 + c1) / 2 * m.m_per_px, -(r0 + r1) / 2 * m.m_per_px)
    return reference_from_tiles([img], [ce], m.m_per_px, [val])


def px_to_en(m: MapImage, p: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.array([(p[0] + 0.5) * m.m_per_px, -(p[1] + 0.5) * m.m_per_px])


CONDITIONS = {
    "shift": dict(rot=0.0, scale=0.0, photo=False),
    "rot+scale": dict(rot=15.0, scale=0.05, photo=False),
    "photometric": dict(rot=5.0, scale=0.03, photo=True),
}


def part1(maps: list[MapImage], confs: dict[str, RegistrationConf], n: int, seed: int) -> list[dict[str, object]]:
    rows: list[dict[str, object]] = []
    rng = np.random.default_rng(seed)
    query_m, ref_m, max_shift_m = 60.0, 140.0, 20.0
    for m in maps:
        ref_side = min(ref_m, 0.98 * min(m.image.shape[:2]) * m.m_per_px)
        for cond, cp in [*CONDITIONS.items(), ("wrong", dict(rot=5.0, scale=0.03, photo=True))]:
            cases = []
            for _ in range(n):
                for _try in range(50):
                    rc = np.array([rng.uniform(0, m.image.shape[1]), rng.uniform(0, m.image.shape[0])])
                    half = ref_side / m.m_per_px / 2
                    rc = np.clip(rc, half, np.array(m.image.shape[1::-1]) - half)
                    shift = rng.uniform(-max_shift_m, max_shift_m, 2) / m.m_per_px
                    qc = rc + shift
                    if m.valid[int(qc[1]), int(qc[0])] and m.valid[int(rc[1]), int(rc[0])]:
                        break
                rot = float(rng.uniform(-1, 1) * float(cp["rot"]))  # type: ignore[arg-type]
                sc = float(1 + rng.uniform(-1, 1) * float(cp["scale"]))  # type: ignore[arg-type]
                src = m
                if cond == "wrong":
                    src = maps[(maps.index(m) + 1 + int(rng.integers(len(maps) - 1))) % len(maps)]
                    sq = np.array(src.image.shape[1::-1], float) * rng.uniform(0.3, 0.7, 2)
                else:
                    sq = qc
                q, v = cut_query(src, sq, rot, sc * m.m_per_px / src.m_per_px, int(round(query_m / m.m_per_px)))
                if cp["photo"]:
                    q = photometric(q, rng)
                    q[~v] = 0
                cases.append((rc, qc, rot, q, v))
            for name, conf in confs.items():
                errs, herrs, acc, false_acc, times, reasons = [], [], 0, 0, [], []
                for rc, qc, rot, q, v in cases:
                    ref = ref_window(m, rc, ref_side)
                    t0 = time.perf_counter()
                    res = register(q, ref, conf, query_valid=v)
                    times.append(time.perf_counter() - t0)
                    if res.reason is not None:
                        reasons.append(res.reason.value)
                    if not res.ok:
                        continue
                    acc += 1
                    if cond == "wrong":
                        false_acc += 1
                        continue
                    e = float(np.linalg.norm(res.en_map - px_to_en(m, qc)))
                    errs.append(e)
                    # the view was turned clockwise by rot relative to the map: heading assumed too small
                    herrs.append(abs(res.heading_correction_deg - rot))
                    false_acc += e > 3.0
                rows.append(dict(
                    map=m.name, condition=cond, method=name, n=n, accepted=acc / n,
                    med_m=float(np.median(errs)) if errs else float("nan"),
                    p90_m=float(np.percentile(errs, 90)) if errs else float("nan"),
                    med_head_deg=float(np.median(herrs)) if herrs else float("nan"),
                    false_acc=false_acc / n, ms=1000 * float(np.mean(times)), rejects=_reasons(reasons),
                ))
    return rows


def brighton_camera(hfov_deg: float = 81.7) -> object:
    from runtime.camera import PinholeRadTan

    return PinholeRadTan.from_hfov(1600, 900, hfov_deg)


def part2(confs: dict[str, RegistrationConf], hfov_deg: float = 81.7
          ) -> tuple[list[dict[str, object]], dict[str, dict[str, object]]]:
    import rasterio
    from pyproj import CRS

    from runtime.geo import from_lonlat
    from runtime.vpr.prepare import ViewCentre, prepare_view

    site = DATA / "brighton_beach"
    with rasterio.open(site / "orthophoto_0.5m.tif") as ds:
        a = np.moveaxis(ds.read(), 0, 2)
        tr, crs = ds.transform, CRS.from_user_input(ds.crs)
    mpp = float(tr.a)
    h, w = a.shape[:2]
    ref = reference_from_tiles([np.ascontiguousarray(a[..., :3])], [(tr.c + w * mpp / 2, tr.f - h * mpp / 2)],
                               mpp, [a[..., 3] > 0])
    cam = brighton_camera(hfov_deg)
    with open(site / "photos.csv") as fh:
        photos = list(csv.DictReader(fh))
    out_rows: list[dict[str, object]] = []
    summary: dict[str, dict[str, object]] = {}
    views = []
    for ph in photos:
        bgr = cv2.imread(str(site / "images" / ph["filename"]))
        if bgr is None:
            raise FileNotFoundError(site / "images" / ph["filename"])
        img = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        view = prepare_view(img, out_px=160, camera=cam, heading_deg=float(ph["gimbal_yaw"]),  # type: ignore[arg-type]
                            agl_m=float(ph["dji_rel_alt_m"]), m_per_px=mpp, centre=ViewCentre.NADIR)
        gx, gy = from_lonlat(crs, float(ph["lon"]), float(ph["lat"]))
        views.append((ph["filename"], view, np.array([float(gx), float(gy)])))
    # "exif": the EXIF gimbal yaw as heading, corrections beyond 20 deg rejected; "free": no heading
    # prior (any rotation accepted, as before the track is anchored without a compass)
    for mode, max_rot in (("exif", 20.0), ("free", 180.0)):
        for name, conf in confs.items():
            if mode == "free" and conf.method is Method.PHASE:
                continue  # phase correlation searches only a few degrees
            key = f"{name}/{mode}"
            diffs, ok_n, herr, scales = [], 0, [], []
            t0 = time.perf_counter()
            for fname, view, gps in views:
                res = register(view.image, ref, replace(conf, max_rotation_deg=max_rot), query_valid=view.valid,
                               nadir_offset_en_m=view.centre_offset_en_m)
                row: dict[str, object] = dict(method=key, photo=fname, ok=res.ok,
                                              reason=res.reason.value if res.reason else "",
                                              inliers=res.n_inliers, scale=res.scale,
                                              dhead_deg=res.heading_correction_deg)
                if res.ok:
                    ok_n += 1
                    d = res.en_map - gps
                    diffs.append(d)
                    herr.append(res.heading_correction_deg)
                    scales.append(res.scale)
                    row.update(de=float(d[0]), dn=float(d[1]), err=float(np.linalg.norm(d)),
                               sd_m=float(math.sqrt(np.trace(res.cov_en))))
                out_rows.append(row)
            D = np.array(diffs).reshape(-1, 2)
            err = np.linalg.norm(D, axis=1)
            centred = np.linalg.norm(D - D.mean(0), axis=1) if len(D) else err
            nan = float("nan")
            summary[key] = dict(
                accepted=f"{ok_n}/{len(views)}",
                median_err_m=float(np.median(err)) if len(err) else nan,
                max_err_m=float(err.max()) if len(err) else nan,
                mean_diff_en=D.mean(0).round(2).tolist() if len(D) else None,
                median_err_bias_removed_m=float(np.median(centred)) if len(err) else nan,
                median_heading_corr_deg=float(np.median(np.abs(herr))) if herr else nan,
                median_scale=float(np.median(scales)) if scales else nan,
                ms=1000 * (time.perf_counter() - t0) / len(views),
            )
    return out_rows, summary


SIM_CONDITIONS: dict[str, dict[str, str]] = {
    "as-mapped": {},
    "season (autumn)": {"season": "autumn"},
    "light (low sun)": {"light": "low-sun"},
    "weather (haze)": {"weather": "haze"},
    "all (dry, dim, overcast)": {"season": "dry", "light": "dim", "weather": "overcast"},
}


def part3(confs: dict[str, RegistrationConf], n_frames: int, seed: int) -> list[dict[str, object]]:
    """Frames rendered by the flight simulator over a generated map, orthorectified with the true attitude
    but a wrong heading (+-3 deg) and altitude (+-3 %), as keyframes are before the EKF converges, and
    registered against a 140 m reference around a retrieval up to 20 m off."""
    import tempfile

    import rasterio

    from mapbuild.simulate import HeadingMode, Light, Pattern, Season, SimConf, Simulation, Weather
    from mapbuild.simulate.appearance import params_for
    from mapbuild.simulate.render import Renderer
    from mapbuild.synthmap import SynthMapConf
    from mapbuild.synthmap import run as synth_run
    from runtime.config import resolve
    from runtime.vpr.prepare import ViewCentre, prepare_view

    rng = np.random.default_rng(seed + 7)
    rows: list[dict[str, object]] = []
    with tempfile.TemporaryDirectory() as tmp:
        path = synth_run(SynthMapConf(size_m=800.0, gsd=0.5, seed=seed + 1), Path(tmp) / "map.tif")
        with rasterio.open(path) as ds:
            mimg = np.moveaxis(ds.read(), 0, 2)
        m = MapImage("synthmap", np.ascontiguousarray(mimg), np.ones(mimg.shape[:2], bool), 0.5)
        for ci, (cond, app) in enumerate(SIM_CONDITIONS.items()):
            alt = (50.0, 75.0, 100.0)[ci % 3]
            enums = {"season": Season, "light": Light, "weather": Weather}
            appearance = {k: enums[k](v) for k, v in app.items()}
            conf_s = resolve(SimConf, {"seed": seed + ci, "appearance": appearance,
                                       "trajectory": {"altitude_m": alt, "pattern": Pattern.RANDOM, "margin_m": 120.0},
                                       "dynamics": {"heading": HeadingMode.RANDOM}})
            sim = Simulation.create(conf_s, path)
            renderer = Renderer(sim.gmap, sim.camera, conf_s.camera, params_for(conf_s.appearance),
                                np.random.default_rng(seed + ci))
            cases = []
            for t in np.linspace(0.05, 0.95, n_frames) * sim.traj.duration:
                pose = sim.camera_pose(float(t))
                img = renderer.render(pose, np.random.default_rng(int(t * 1000)))
                cam_px = sim.gmap.enu_to_px(pose.c_enu[:2])[0]  # the camera's nadir, map pixel centre coords
                dpsi = math.radians(float(rng.uniform(-3, 3)))
                Rz = np.array([[math.cos(dpsi), -math.sin(dpsi), 0], [math.sin(dpsi), math.cos(dpsi), 0], [0, 0, 1]])
                agl = float(pose.c_enu[2]) * float(rng.uniform(0.97, 1.03))
                view = prepare_view(img, out_px=int(round(60.0 / m.m_per_px)), camera=sim.camera,
                                    R_world_cam=Rz @ pose.R_enu_cam, agl_m=agl, m_per_px=m.m_per_px,
                                    centre=ViewCentre.NADIR)
                rc = cam_px + rng.uniform(-20, 20, 2) / m.m_per_px
                cases.append((view, cam_px, rc))
            for name, conf in confs.items():
                errs, acc, false_acc, times, reasons = [], 0, 0, [], []
                for view, cam_px, rc in cases:
                    ref = ref_window(m, rc, 140.0)
                    t0 = time.perf_counter()
                    res = register(view.image, ref, conf, query_valid=view.valid,
                                   nadir_offset_en_m=view.centre_offset_en_m)
                    times.append(time.perf_counter() - t0)
                    if res.reason is not None:
                        reasons.append(res.reason.value)
                    if res.ok:
                        acc += 1
                        e = float(np.linalg.norm(res.en_map - px_to_en(m, cam_px)))
                        errs.append(e)
                        false_acc += e > 3.0
                nan = float("nan")
                rows.append(dict(condition=cond, alt_m=alt, method=name, n=len(cases), accepted=acc / len(cases),
                                 med_m=float(np.median(errs)) if errs else nan,
                                 p90_m=float(np.percentile(errs, 90)) if errs else nan,
                                 false_acc=false_acc / len(cases), ms=1000 * float(np.mean(times)),
                                 rejects=_reasons(reasons)))
    return rows


def part4(n: int, seed: int) -> dict[str, object]:
    """End to end with the weights-free VPR: a RootSIFT pack of a generated 600 m map (40 m / 60 m grid),
    query views with photometric change, top-1 retrieval, then registration against the retrieved tile and
    its neighbours. Compares the tile-centre error (what VPR alone gives) with the registered error."""
    import subprocess
    import tempfile

    import rasterio

    from mapbuild.synthmap import SynthMapConf
    from mapbuild.synthmap import run as synth_run
    from runtime.pack import MapPack
    from runtime.vpr.retrieval import Retriever

    rng = np.random.default_rng(seed + 11)
    with tempfile.TemporaryDirectory() as tmp:
        tif = synth_run(SynthMapConf(size_m=600.0, gsd=0.5, seed=seed + 4), Path(tmp) / "m.tif")
        fpack = Path(tmp) / "m.fpack"
        subprocess.run([sys.executable, "-m", "mapbuild.cli", "build", str(tif), "--out", str(fpack),
                        "--tile-px", "160"], check=True, capture_output=True, cwd=REPO)
        pack = MapPack.open(fpack)
        ret = Retriever.from_pack(pack)
        with rasterio.open(tif) as ds:
            img = np.moveaxis(ds.read(), 0, 2)
            tr = ds.transform
        m = MapImage("synthmap", np.ascontiguousarray(img), np.ones(img.shape[:2], bool), float(tr.a))
        e_tile, e_reg, e_rej_tile, times = [], [], [], []
        for _ in range(n):
            qc = rng.uniform(80, img.shape[1] - 80, 2)
            q, v = cut_query(m, qc, float(rng.uniform(-3, 3)), float(rng.uniform(0.97, 1.03)), 120)
            q = photometric(q, rng)
            q[~v] = 0
            truth = np.array([tr.c + (qc[0] + 0.5) * tr.a, tr.f - (qc[1] + 0.5) * tr.a])
            qv = np.asarray(cv2.resize(q, (ret.tile_px, ret.tile_px), interpolation=cv2.INTER_AREA), np.uint8)
            ids, _ = ret.retrieve(qv, k=1)
            best = int(ids[0])
            c = np.array([pack.tiles.easting[best], pack.tiles.northing[best]])
            e_tile.append(float(np.linalg.norm(c - truth)))
            nb = pack.tiles_within(c[0], c[1], 1.5 * pack.grid.stride_m)
            t0 = time.perf_counter()
            ref = reference_from_tiles(list(pack.tile_images(nb)),
                                       np.c_[pack.tiles.easting[nb], pack.tiles.northing[nb]], pack.grid.gsd_m)
            res = register(q, ref, query_valid=v, query_m_per_px=m.m_per_px)
            times.append(time.perf_counter() - t0)
            if res.ok:
                e_reg.append(float(np.linalg.norm(res.en_map - truth)))
            else:
                e_rej_tile.append(e_tile[-1])
    et = np.array(e_tile)
    return dict(
        queries=n, vpr_top1_median_m=float(np.median(et)), vpr_top1_mean_m=float(et.mean()),
        vpr_within_20m=float((et <= 20).mean()), registered=f"{len(e_reg)}/{n}",
        reg_median_m=float(np.median(e_reg)) if e_reg else float("nan"),
        reg_p90_m=float(np.percentile(e_reg, 90)) if e_reg else float("nan"),
        reg_max_m=float(np.max(e_reg)) if e_reg else float("nan"),
        rejected_tile_err_median_m=float(np.median(e_rej_tile)) if e_rej_tile else float("nan"),
        ms=1000 * float(np.mean(times)),
    )


def _reasons(reasons: list[str]) -> str:
    from collections import Counter

    return " ".join(f"{k}:{v}" for k, v in Counter(reasons).most_common(3))


def _table(rows: list[dict[str, object]], cols: list[str]) -> str:
    def fmt(v: object) -> str:
        if isinstance(v, float):
            return "nan" if math.isnan(v) else f"{v:.2f}"
        return str(v)

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in cols) + " |" for r in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from runtime.features.tuning import tune_process

    tune_process()  # process settings of the entry points: OpenMP wait policy, allocator
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer trials")
    ap.add_argument("--trials", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--hfov", type=float, default=81.7, help="Brighton camera horizontal FOV (deg)")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    n = args.trials or (8 if args.quick else 30)
    confs = {
        "rootsift": RegistrationConf(method=Method.ROOTSIFT),
        "orb": RegistrationConf(method=Method.ORB, ratio=0.8),
        "phase": RegistrationConf(method=Method.PHASE),
    }
    if not args.quick:
        from runtime.localize.registration import Model

        confs["rootsift-homog"] = RegistrationConf(model=Model.HOMOGRAPHY)
    maps = load_maps(args.seed)
    t0 = time.perf_counter()
    rows = part1(maps, confs, n, args.seed)
    print(f"### Controlled warps ({n} trials per cell; query 60 m, reference 140 m, shift up to 20 m)\n")
    print(_table(rows, ["map", "condition", "method", "accepted", "med_m", "p90_m", "med_head_deg", "false_acc", "ms",
                        "rejects"]))
    print(f"\n(part 1: {time.perf_counter() - t0:.0f} s)\n")
    t0 = time.perf_counter()
    srows3 = part3(confs, 6 if args.quick else 16, args.seed)
    print("### Simulator frames over a generated map (true attitude, heading +-3 deg, altitude +-3 %)\n")
    print(_table(srows3, ["condition", "alt_m", "method", "n", "accepted", "med_m", "p90_m", "false_acc", "ms",
                          "rejects"]))
    print(f"\n(part 3: {time.perf_counter() - t0:.0f} s)\n")
    t0 = time.perf_counter()
    r4 = part4(15 if args.quick else 60, args.seed)
    print("### End to end: weights-free VPR top-1 (RootSIFT pack, 40/60 m grid) + registration, generated map\n")
    print(_table([r4], list(r4)))
    print(f"\n(part 4: {time.perf_counter() - t0:.0f} s)\n")
    prow, summ = part2(confs, args.hfov)
    print(f"### Brighton Beach real photos vs GPS (hfov {args.hfov} deg; GPS itself is good to a few metres)\n")
    srows: list[dict[str, object]] = [{"method": k, **v} for k, v in summ.items()]
    print(_table(srows, ["method", "accepted", "median_err_m", "max_err_m", "mean_diff_en",
                         "median_err_bias_removed_m", "median_heading_corr_deg", "median_scale", "ms"]))
    print("\n(|heading correction| near 180 deg: the photo's image-up is opposite to its EXIF gimbal yaw)\n")
    print(_table([r for r in prow if r["method"] == "rootsift/free"],
                 ["photo", "ok", "reason", "inliers", "err", "de", "dn", "sd_m", "scale", "dhead_deg"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
