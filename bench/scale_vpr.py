"""Place recognition on mission-size maps of real imagery: recall, search time and pack size against area.

    python bench/scale_vpr.py                      # make bench: 1, 10 and 25 km^2 (builds cached in --work)
    python bench/scale_vpr.py --areas 1,10,25,100  # with the 100 km^2 map (its build: about half an hour)
    python bench/scale_vpr.py --areas 100 --queries 200 --modes known,unknown

The map. No public mission-size map of one place in several years is at hand, so a large map is laid out
from real imagery with look-alike distractors: the NAIP farmland scene (``../shared/data/naip_multitemporal``)
at 1 m/px (its geotransform scaled 5 m -> 1 m about the upper-left corner, as the independent NAIP flight was
rendered) in the map year (2014) at its own place, surrounded by 512 m squares of every other year and of
the Autzen town orthophoto (``../shared/data/autzen``, resampled to 1 m/px), each turned by a multiple of
15 degrees, mirrored or not and scaled by 1-2.4 (a transform used once per scene). Only the centre holds the
truth: a NAIP square is mirrored or scaled by at least 1.2, since a copy merely turned would be the true
place to any search over the heading (the heading search, the strip matcher's yaw search). Maps of several
sizes are nested square crops of one layout around the true place, so a larger map only adds distractors.
Each map is built with the product's own ``mapbuild build`` (default preset) and read with the runtime's own
``Retriever.query``. At 1 m/px a 60 m view holds 12 x 12 of NAIP's 5 m pixels: single views are hard here
whatever the map size; what the table shows is how the search holds up as the map grows.

The queries: views of another year (2012: real change of crops, water, sensor and sun) cut at random
positions and headings inside the true place, 60 m squares like a tile footprint. A query is right when the
returned tile centre is within ``RADIUS_M`` (30 m, the paper's radius) of the truth. Modes: ``known``
heading (the runtime's normal case after the VIO or a compass), ``unknown`` (the runtime's heading search, or
VLAD over 4 headings on maps over ``verify.heading_search_mpx``), ``priorS`` (after a fix: the region search
the runtime runs with a prior S m off the truth, falling back to the whole map when the regional best is weak).

Reported per map area: tiles, pack size, R@1 / R@5, VLAD R@30 alone, CPU time per query (the whole query:
prepare, describe, VLAD search, screen, verification; one core), the screen's wall time and its seconds per
km^2, and the share of prior queries answered from the region. ``--flights ind-naip,...`` also runs
``bench/integrity.py``'s independent NAIP flight rows on each map with ``foundloc run``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

DATA = Path(os.environ.get("FOUNDLOC_SHARED", REPO.parent / "shared")) / "data"
NAIP_GLOB = "naip_multitemporal/m_4709963_se_14_1_*.tif"
AUTZEN = "autzen/autzen_ortho_epsg2994.tif"
MAP_YEAR, QUERY_YEAR = 2014, 2012
SLOT_M = 512  # distractor squares (m, = px at 1 m/px)
NAIP_SCALES = (1.0, 1.2, 1.4, 1.7, 2.0, 2.4)
AUTZEN_SCALES = (1.0, 1.3, 1.6)
ANGLES = tuple(range(0, 360, 15))
LAYOUT = "scale2"  # map file names: a new name when the layout changes, so cached packs are not reused
RADIUS_M = 30.0  # right: the returned tile's centre within this of the truth (the paper's recall radius)
VIEW_M, VIEW_PX = 60.0, 240


# --- the map ---------------------------------------------------------------------------------------------
def naip_years() -> dict[int, Path]:
    return {int(p.stem.rsplit("_", 1)[1][:4]): p for p in sorted(DATA.glob(NAIP_GLOB))}


@dataclass(frozen=True)
class Piece:
    """A distractor square: ``scene`` (a NAIP year or ``autzen``) turned, mirrored and scaled."""

    scene: str
    angle_deg: float
    mirror: bool
    scale: float


def pieces(n: int, seed: int = 0, true_scene: str = "naip") -> list[Piece]:
    """``n`` distractor squares, no transform used twice per scene. None shows the true place as a search over
    the heading (the runtime's heading search, the strip matcher's yaw search) or a scale check of a few
    percent could find it: NAIP squares are mirrored or scaled by at least 1.2 (a turned copy at scale 1 would
    be the true place at another heading). Squares may look like turned copies of one another: look-alikes."""
    years = [str(y) for y in naip_years() if y != QUERY_YEAR]
    naip = [(a, m, s) for s in NAIP_SCALES for m in (False, True) for a in ANGLES
            if m or s != 1.0 or true_scene != "naip"]
    autzen = [(a, m, s) for s in AUTZEN_SCALES + ((1.2,) if true_scene == "autzen" else ())
              for m in (False, True) for a in ANGLES if m or s != 1.0 or true_scene != "autzen"]
    rng = np.random.default_rng(seed)
    out = [Piece(years[i % len(years)], float(a), m, s) for i, (a, m, s) in enumerate(naip)]
    out += [Piece("autzen", float(a), m, s) for a, m, s in autzen]
    if n > len(out):
        raise SystemExit(f"--areas: at most {len(out)} distractor squares can be made distinct; ask for less")
    order = rng.permutation(len(out))
    return [out[i] for i in order[:n]]


def _rgb(path: Path, m_per_px: float | None = None) -> tuple[np.ndarray, Any, Any]:
    """Bands 1-3 of ``path`` (H, W, 3), its transform and CRS; resampled to ``m_per_px`` when given."""
    import cv2
    import rasterio

    with rasterio.open(path) as ds:
        img = np.ascontiguousarray(np.moveaxis(ds.read([1, 2, 3]), 0, -1))
        tf, crs = ds.transform, ds.crs
    if m_per_px is not None:
        gsd = abs(tf.a) * (0.3048 if crs.linear_units.lower().startswith("foot") else 1.0)
        img = cv2.resize(img, None, fx=gsd / m_per_px, fy=gsd / m_per_px, interpolation=cv2.INTER_AREA)
    return img, tf, crs


def render_piece(src: np.ndarray, p: Piece, rng: np.random.Generator, slot_px: int = SLOT_M) -> np.ndarray:
    """A ``slot_px`` square of ``src`` (at the canvas resolution) seen turned by ``p.angle_deg``, mirrored,
    scaled by ``p.scale`` about a random point that keeps the square inside the source where it can."""
    import cv2

    h, w = src.shape[:2]
    th = math.radians(p.angle_deg)
    reach = slot_px / 2 * (abs(math.cos(th)) + abs(math.sin(th))) / p.scale  # the square's half-extent in src
    cx = rng.uniform(min(reach, w / 2), max(w - reach, w / 2))
    cy = rng.uniform(min(reach, h / 2), max(h - reach, h / 2))
    # output pixel u -> src: centre + R(th) diag(mirror) (u - c_out) / scale
    c, s = math.cos(th) / p.scale, math.sin(th) / p.scale
    A = np.array([[c, -s], [s, c]]) @ np.diag([-1.0 if p.mirror else 1.0, 1.0])
    o = np.array([cx, cy]) - A @ np.array([(slot_px - 1) / 2, (slot_px - 1) / 2])
    M = np.c_[A, o]
    return np.asarray(cv2.warpAffine(src, M, (slot_px, slot_px), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0)), np.uint8)


def layout_slots(area_km2: float) -> int:
    """Slots per side of a square map of about ``area_km2`` (at least the true place's 2 x 2)."""
    return max(2, round(math.sqrt(area_km2 * 1e6) / SLOT_M))


@dataclass(frozen=True)
class Site:
    """The true place a layout is built around: its scene name (the distractors of that scene are mirrored or
    scaled), image, georeference and the canvas resolution (CRS units and metres per pixel)."""

    scene: str
    image: np.ndarray
    ul: tuple[float, float]
    crs: Any
    units_per_px: float
    m_per_px: float

    @property
    def slot_px(self) -> int:
        return round(SLOT_M / self.m_per_px)

    @property
    def true_slots(self) -> tuple[int, int]:
        """Slots (rows, cols) the true place covers."""
        h, w = self.image.shape[:2]
        return math.ceil(h / self.slot_px), math.ceil(w / self.slot_px)


def site(name: str) -> Site:
    """``naip``: NAIP 2014 with its 5 m pixels used at 1 m/px about the upper-left corner (as the independent
    NAIP flight was rendered); ``autzen``: the Autzen orthophoto at its own 1 ft pixels."""
    if name == "naip":
        img, tf, crs = _rgb(naip_years()[MAP_YEAR])
        return Site("naip", img, (tf.c, tf.f), crs, 1.0, 1.0)
    img, tf, crs = _rgb(DATA / AUTZEN)
    return Site("autzen", img, (tf.c, tf.f), crs, abs(tf.a), abs(tf.a) * 0.3048)


def scene_image(scene: str, m_per_px: float) -> np.ndarray:
    """A distractor scene at ``m_per_px`` (NAIP years at their 1 m/px use, Autzen at its ground resolution)."""
    import cv2

    if scene == "autzen":
        return _rgb(DATA / AUTZEN, m_per_px)[0]
    img = _rgb(naip_years()[int(scene)])[0]
    return img if m_per_px == 1.0 else np.asarray(cv2.resize(img, None, fx=1.0 / m_per_px, fy=1.0 / m_per_px,
                                                             interpolation=cv2.INTER_LINEAR), np.uint8)


def make_map(work: Path, area_km2: float, largest_slots: int, seed: int = 0, where: str = "naip") -> Path:
    """The map GeoTIFF of ``area_km2`` around site ``where`` (a central crop of the ``largest_slots`` layout),
    cached in ``work``."""
    import rasterio
    from affine import Affine

    n = layout_slots(area_km2)
    out = work / "maps" / f"{LAYOUT}{'' if where == 'naip' else '-' + where}_{n}x{n}.tif"
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    st = site(where)
    tr, tc = st.true_slots
    big, slot = largest_slots, st.slot_px
    r0, c0 = (big - tr) // 2, (big - tc) // 2  # the true place's first slot in the largest layout
    plan = pieces(big * big - tr * tc, seed, where)
    scenes: dict[str, np.ndarray] = {}
    lo = (big - n) // 2
    canvas = np.zeros((n * slot, n * slot, 3), np.uint8)
    k = 0
    for r in range(big):
        for c in range(big):
            if r0 <= r < r0 + tr and c0 <= c < c0 + tc:
                continue
            p = plan[k]
            k += 1
            if not (lo <= r < lo + n and lo <= c < lo + n):
                continue
            if p.scene not in scenes:
                scenes[p.scene] = scene_image(p.scene, st.m_per_px)
            y, x = (r - lo) * slot, (c - lo) * slot
            canvas[y: y + slot, x: x + slot] = render_piece(scenes[p.scene], p, np.random.default_rng([seed, r, c]),
                                                            slot)
    y, x = (r0 - lo) * slot, (c0 - lo) * slot
    th, tw = st.image.shape[:2]
    canvas[y: y + tr * slot, x: x + tc * slot] = 0
    canvas[y: y + th, x: x + tw] = st.image
    alpha = np.where(canvas.any(axis=2), 255, 0).astype(np.uint8)
    u = st.units_per_px
    ul_e, ul_n = st.ul[0] - x * u, st.ul[1] + y * u  # the true place keeps its georeference
    with rasterio.open(out.with_suffix(".tmp.tif"), "w", driver="GTiff", width=canvas.shape[1],
                       height=canvas.shape[0], count=4, dtype="uint8", crs=st.crs,
                       transform=Affine(u, 0.0, ul_e, 0.0, -u, ul_n), tiled=True, blockxsize=512,
                       blockysize=512, compress="deflate") as ds:
        ds.write(np.moveaxis(canvas, -1, 0), [1, 2, 3])
        ds.write(alpha, 4)
        ds.colorinterp = [rasterio.enums.ColorInterp.red, rasterio.enums.ColorInterp.green,
                          rasterio.enums.ColorInterp.blue, rasterio.enums.ColorInterp.alpha]
    out.with_suffix(".tmp.tif").rename(out)
    return out


def build(work: Path, tif: Path, workers: int) -> tuple[Path, float]:
    """``mapbuild build`` of ``tif`` with the product's defaults (cached); its wall seconds (0 when cached)."""
    out = work / "packs" / f"{tif.stem}.fpack"
    man = out / "manifest.json"
    if man.is_file() and "index" in json.loads(man.read_text()).get("stages", {}):
        return out, 0.0
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [str(REPO / ".venv" / "bin" / "mapbuild"), "build", str(tif), "--out", str(out)]
    if workers > 1:
        cmd += ["--workers", str(workers)]
    t0 = time.perf_counter()
    with open(work / f"build-{tif.stem}.log", "w") as log:
        subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, check=True)
    return out, time.perf_counter() - t0


# --- measuring ------------------------------------------------------------------------------------------
def query_views(work: Path, n: int, seed: int, px: int) -> list[Any]:
    """``n`` views of the query year inside the true place (its pixels at 1 m/px about the upper-left corner)."""
    import vpr_real

    from mapbuild.simulate.testmaps import rescaled_copy_upper_left

    tif = work / "maps" / f"naip_x0.2_ul_{QUERY_YEAR}.tif"  # vpr_real reads the year off the name
    if not tif.exists():
        tif.parent.mkdir(parents=True, exist_ok=True)
        rescaled_copy_upper_left(naip_years()[QUERY_YEAR], tif, 0.2)
    return list(vpr_real.naip_queries(tif, n, seed, side_m=VIEW_M, px=px))


@dataclass
class ModeResult:
    r1: float
    r5: float
    ms: list[float]  # CPU ms per query (process CPU: the query runs on this thread)
    screen_ms: list[float]  # the screen's and the heading search's wall ms
    regional: float = 0.0  # share of queries answered from the prior's region
    vlad30: float = float("nan")  # share with a right tile in the VLAD top 30 alone (known heading)


def measure(pack: Path, views: list[Any], mode: str, prior_sigma_m: float = 0.0, seed: int = 0,
            region_conf: Any = None) -> ModeResult:
    """Recall and CPU per query of the runtime's keyframe search on ``pack``: ``Retriever.query`` for ``known``
    and ``unknown`` headings; with ``prior_sigma_m`` the region search the runtime runs after a fix
    (:class:`runtime.vpr.large.RegionSearch`, a prior that far off the truth) and the verification."""
    from runtime.features.tuning import tune_process
    from runtime.timing import StageClock
    from runtime.vpr.large import RegionConf, RegionSearch
    from runtime.vpr.retrieval import Retriever

    r = Retriever.from_pack(pack, threads=1)
    tune_process(1)
    region = RegionSearch(r.index, r.pack.grid, r.pack.tiles, region_conf or RegionConf())
    rng = np.random.default_rng(seed)
    hits1 = hits5 = regional = vlad30 = 0
    ms: list[float] = []
    screen: list[float] = []
    for i, q in enumerate(views):
        c0 = time.process_time()
        if prior_sigma_m > 0:
            view = r.prepare(q.image, heading_deg=q.heading_deg)
            desc = r.describe([view])
            prior = (np.array([q.e, q.n]) + rng.normal(0, prior_sigma_m, 2), prior_sigma_m**2 * np.eye(2))
            found = region.search(desc, r.shortlist(5, True), prior)
            regional += found.regional
            clock = StageClock()
            ids = r.verified(view, found.ids, found.scores.astype(float), 5, clock)[0]
            screen.append(1e3 * clock.stages.get("screen", (0.0, 0.0))[1])
            t = r.pack.tiles
            en = np.c_[t.easting[ids], t.northing[ids]]
        else:
            res = r.query(q.image, heading_deg=q.heading_deg if mode == "known" else None, k=5)
            en = res.en_map
            screen.append(1e3 * (res.seconds.get("screen", 0.0) + res.seconds.get("heading_search", 0.0)))
        if i > 0:  # the first query makes the map's screen blocks
            ms.append(1e3 * (time.process_time() - c0))
        if mode == "known":  # VLAD alone (not timed)
            ids30, _ = r.search(r.describe([res.view]), 30)
            t = r.pack.tiles
            vlad30 += bool((np.hypot(t.easting[ids30[0]] - q.e, t.northing[ids30[0]] - q.n) <= RADIUS_M).any())
        d = np.hypot(en[:, 0] - q.e, en[:, 1] - q.n)
        hits1 += bool(len(d) and d[0] <= RADIUS_M)
        hits5 += bool((d[:5] <= RADIUS_M).any())
    n = len(views)
    return ModeResult(hits1 / n, hits5 / n, ms, screen[1:], regional / n,
                      vlad30 / n if mode == "known" else float("nan"))


def flight_rows(work: Path, pack: Path, flights: str, key: str = "naip2014") -> list[dict[str, Any]]:
    """``bench/integrity.py``'s rows ``flights`` (rows whose map is its pack ``key``: ``naip2014`` for the
    independent NAIP flight, ``autzen`` for the Autzen one) run by ``foundloc run`` as shipped on ``pack``
    instead; their metrics."""
    out = work / "runs" / pack.stem
    js = out / "integrity.json"
    cmd = [sys.executable, str(REPO / "bench" / "integrity.py"), "--flights", flights, "--pack", f"{key}={pack}",
           "--work", str(out), "--json", str(js)]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return list(json.loads(js.read_text())["rows"])


def pack_bytes(pack: Path) -> int:
    return sum(f.stat().st_size for f in pack.rglob("*") if f.is_file())


def pack_km2(pack: Path) -> tuple[int, float]:
    from runtime.pack import MapPack

    p = MapPack.open(pack)
    e0, n0, e1, n1 = p.bounds
    return p.n_tiles, (e1 - e0) * (n1 - n0) / 1e6


def pct(v: list[float], q: float) -> float:
    return float(np.percentile(v, q)) if v else float("nan")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--areas", default=None, help="map areas, km^2 (comma-separated; default 1,10,25)")
    ap.add_argument("--quick", action="store_true", help="1 and 10 km^2, 20 views, known heading only")
    ap.add_argument("--work", type=Path, default=REPO / "build" / "scale-vpr")
    ap.add_argument("--workers", type=int, default=1, help="mapbuild build --workers")
    ap.add_argument("--maps-only", action="store_true", help="make and build the maps, measure nothing")
    ap.add_argument("--autzen", action="store_true",
                    help="also a map of each area around Autzen (one acquisition: its flight rows only)")
    ap.add_argument("--autzen-flights", default="ind-autzen,ind-autzen-nocompass",
                    help="bench/integrity.py rows run on the Autzen maps")
    ap.add_argument("--queries", type=int, default=60, help="views of the query year per map and mode")
    ap.add_argument("--region-min-tiles", type=int, default=None,
                    help="RegionConf.min_pack_tiles for the prior modes (default: the product's)")
    ap.add_argument("--flights", default="",
                    help="also run these bench/integrity.py rows (ind-naip...) on each map with foundloc run")
    ap.add_argument("--modes", default="known,unknown,prior10,prior30",
                    help="known / unknown heading; priorS: after a fix, a prior S m off (the region search)")
    args = ap.parse_args(argv)
    if args.quick:
        args.areas = args.areas or "1,10"
        args.queries, args.modes = min(args.queries, 20), "known"
    areas = sorted(float(a) for a in (args.areas or "1,10,25").split(","))
    print("Chosen on and measured on real imagery only: NAIP 2014 (the map) and 2012 (the views) at 1 m/px, with "
          "NAIP years and Autzen as distractors; defaults checked here: verify.heading_search_mpx, "
          "verify.whole_map_mpx, vpr.memory_mb, and with --flights the strip search of large maps "
          "(pipeline.strip.max_map_mpx, coarse_m_per_px, coarse_min_ratio).\n", flush=True)
    largest = max(layout_slots(100.0), layout_slots(max(areas)))
    for where in ("naip", "autzen") if args.autzen else ("naip",):
        for a in areas:
            tif = make_map(args.work, a, largest, where=where)
            pack, secs = build(args.work, tif, args.workers)
            print(f"{a:g} km^2: {tif.name} -> {pack.name} ({secs:.0f} s)", flush=True)
    if args.maps_only:
        return 0
    modes = [m for m in args.modes.split(",") if m]
    region_conf = None
    if args.region_min_tiles is not None:
        from runtime.vpr.large import RegionConf

        region_conf = RegionConf(min_pack_tiles=args.region_min_tiles)
    if modes:
        print("\n| map | tiles | pack | mode | R@1 | R@5 | VLAD R@30 | CPU ms/query p50 / p90 | screen ms p50 "
              "| screen s/km² | from region |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
    views = None
    for a in areas:
        pack = args.work / "packs" / f"{LAYOUT}_{layout_slots(a)}x{layout_slots(a)}.fpack"
        n_tiles, km2 = pack_km2(pack)
        if views is None:
            from runtime.pack import MapPack

            views = query_views(args.work, args.queries, 7, int(MapPack.open(pack).grid.tile_px))
        for mode in modes:
            sigma = float(mode[5:]) if mode.startswith("prior") else 0.0
            m = measure(pack, views, mode, sigma, region_conf=region_conf)
            per_km2 = pct(m.screen_ms, 50) / 1e3 / km2 if not sigma else float("nan")
            v30 = "" if math.isnan(m.vlad30) else f"{m.vlad30:.2f}"
            print(f"| {km2:.1f} km² | {n_tiles} | {pack_bytes(pack) / 1e9:.2f} GB | {mode} | {m.r1:.2f} | {m.r5:.2f} "
                  f"| {v30} | {pct(m.ms, 50):.0f} / {pct(m.ms, 90):.0f} | {pct(m.screen_ms, 50):.0f} | {per_km2:.3f} "
                  f"| {m.regional:.0%} |", flush=True)
    if args.flights or args.autzen:
        print("\n`foundloc run` as shipped on these maps, scored like `bench/integrity.py` (its rows' flights; "
              "the NAIP flight's map year is 2014):\n")
        print("| map | flight | first fix | confidently wrong | max error while aligned | σ-consistency "
              "| VPR keyframes done / skipped |")
        print("|---|---|---|---|---|---|---|")
        jobs = [(f"{LAYOUT}_{layout_slots(a)}x{layout_slots(a)}", "naip2014", args.flights) for a in areas
                if args.flights]
        if args.autzen:
            jobs += [(f"{LAYOUT}-autzen_{layout_slots(a)}x{layout_slots(a)}", "autzen", args.autzen_flights)
                     for a in areas]
        for name, key, flights in jobs:
            pack = args.work / "packs" / f"{name}.fpack"
            km2 = pack_km2(pack)[1]
            for row in flight_rows(args.work, pack, flights, key):
                m, c = row["metrics"], row["counts"]
                ff, mx, sc = m["time_to_first_fix_s"], m["max_error_aligned_m"], m["sigma_consistency"]
                print(f"| {km2:.1f} km² | {row['row']} | {'none' if ff is None else f'{ff:.1f} s'} "
                      f"| {m['confidently_wrong_s']:.1f} s | {'n/a' if ff is None or mx is None else f'{mx:.1f} m'} "
                      f"| {'n/a' if ff is None or sc is None else f'{sc:.1%}'} "
                      f"| {c.get('retrievals', 0)} / {c.get('keyframes_dropped', 0)} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
