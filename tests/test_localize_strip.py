"""Strip matching (runtime.localize.strip) on real imagery across years: NAIP 2018 is the map, views of the
same place photographed in 2020 are mosaicked along a track in an odometry frame turned by an unknown yaw."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from mapbuild import build
from runtime.localize.fusion import Fusion, FusionConf
from runtime.localize.strip import (
    LocalMosaic,
    Search,
    StripConf,
    StripEvidence,
    StripFixConf,
    StripMatch,
    StripMatcher,
    StripTracker,
    check_conf,
)
from runtime.pack import MapPack
from runtime.types import FixStatus
from tests.test_vpr_verify import NAIP, TILE, _view

MPP = 10.0  # the strip's resolution over 5 m/px imagery (the product's 2 m/px over 1 m/px, scaled)
CONF = StripConf(m_per_px=MPP, window_m=2100.0, min_track_m=0.0, step_deg=4.0, exclusion_m=150.0)
# the same map searched coarse to fine (as maps over max_map_mpx are), the coarse stage at twice the pixel
COARSE = replace(CONF, max_map_mpx=1e-3, coarse_m_per_px=2 * MPP, coarse_step_deg=8.0, coarse_candidates=32)


def _mirrored(src: Path, dst: Path) -> Path:
    import rasterio

    with rasterio.open(src) as s:
        data, profile = s.read(), s.profile
    with rasterio.open(dst, "w", **profile) as d:
        d.write(data[:, :, ::-1])
    return dst


@pytest.fixture(scope="module")
def packs(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, MapPack]:
    d = tmp_path_factory.mktemp("strip")
    src = shared_data / NAIP.format("20180716")
    out = {}
    for name, tif in (("true", src), ("mirror", _mirrored(src, d / "mirror.tif"))):
        build.run([tif], d / f"{name}.fpack", preset="rootsift-fast", tile_overrides=TILE, quiet=True)
        out[name] = MapPack.open(d / f"{name}.fpack", verify=False)
    return out


@pytest.fixture(scope="module")
def raster_2020(shared_data: Path) -> tuple[np.ndarray, tuple[float, ...]]:
    import rasterio

    with rasterio.open(shared_data / NAIP.format("20200831")) as ds:
        return np.ascontiguousarray(np.moveaxis(ds.read([1, 2, 3]), 0, -1)), tuple(ds.transform)[:6]


def _track(pack: MapPack) -> np.ndarray:
    """An L-shaped track (map positions) well inside the map: 1.2 km east, then 0.8 km north."""
    e0, n0, e1, n1 = pack.bounds
    start = np.array([e0 + 0.25 * (e1 - e0), n0 + 0.3 * (n1 - n0)])
    legs = [start + [s, 0.0] for s in np.arange(0, 1200, 100.0)] + [
        start + [1200.0, s] for s in np.arange(0, 900, 100.0)
    ]
    return np.array(legs)


def _strip(raster: tuple, track: np.ndarray, yaw_deg: float, odom_scale: float = 1.0) -> LocalMosaic:
    """The 2020 views along ``track`` in an odometry frame whose map yaw is ``yaw_deg`` (q = R(yaw) p + q0),
    its distances ``odom_scale`` times the true ones (a VIO scale error)."""
    th = math.radians(yaw_deg)
    R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    mosaic = LocalMosaic(CONF)
    for k, q in enumerate(track):
        p = odom_scale * (R.T @ (q - track[0])) + [500.0, -300.0]
        img = _view(raster, float(q[0]), float(q[1]), -yaw_deg)  # image-up along the odometry's +y
        small = cv2.resize(img, (60, 60), interpolation=cv2.INTER_AREA)
        mosaic.add(k, np.r_[p, 70.0], small, np.ones((60, 60), bool))
    return mosaic


@pytest.mark.parametrize("yaw_deg", [37.0, 212.0])
def test_a_strip_of_another_year_finds_its_place_and_yaw_over_every_yaw(
    packs: dict, raster_2020: tuple, yaw_deg: float
) -> None:
    track = _track(packs["true"])
    strip = _strip(raster_2020, track, yaw_deg).render()
    assert strip is not None and strip.n_keyframes == len(track)
    m = StripMatcher(packs["true"], CONF).match(strip)
    assert m is not None and m.full_search and m.n_yaws == 90
    assert abs((math.degrees(m.yaw_map_odom) - yaw_deg + 180) % 360 - 180) <= 1.5 * CONF.step_deg
    assert float(np.linalg.norm(m.en_map - track[-1])) < 3 * MPP
    assert m.accepted and m.ratio >= CONF.min_ratio


@pytest.mark.parametrize("yaw_deg", [37.0, 212.0])
def test_the_coarse_to_fine_search_finds_what_the_exact_search_finds(
    packs: dict, raster_2020: tuple, yaw_deg: float
) -> None:
    track = _track(packs["true"])
    strip = _strip(raster_2020, track, yaw_deg).render()
    assert strip is not None
    exact = StripMatcher(packs["true"], CONF).match(strip)
    matcher = StripMatcher(packs["true"], COARSE)
    m = matcher.match(strip)
    assert exact is not None and m is not None and matcher.search is Search.COARSE_TO_FINE
    assert m.search is Search.COARSE_TO_FINE and m.record()["search"] == "coarse-to-fine"
    assert m.full_search and m.n_yaws == 45  # every coarse yaw
    assert abs((math.degrees(m.yaw_map_odom) - yaw_deg + 180) % 360 - 180) <= 1.5 * CONF.step_deg
    assert float(np.linalg.norm(m.en_map - track[-1])) < 3 * MPP
    assert m.accepted and m.ratio >= COARSE.coarse_min_ratio
    # the exact search's pose and peak, to the sub-pixel phase of the turned strip (another canvas)
    assert math.degrees(m.yaw_map_odom) == pytest.approx(math.degrees(exact.yaw_map_odom), abs=CONF.step_deg)
    assert float(np.linalg.norm(m.en_map - exact.en_map)) <= 1.5 * MPP
    assert m.peak == pytest.approx(exact.peak, abs=0.05)


def test_the_coarse_to_fine_search_in_many_blocks_and_yaw_groups_is_the_one_block_search(
    packs: dict, raster_2020: tuple, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Blocks far smaller than the map, one yaw per group, a cache that holds one block: the same hypotheses
    as one block holding the whole map (the order of blocks and yaws changes nothing but the cost)."""
    import runtime.localize.strip as strip_mod

    strip = _strip(raster_2020, _track(packs["true"]), 212.0).render()
    assert strip is not None
    one = StripMatcher(packs["true"], COARSE).match(strip, 212.0, 16.0)  # 5 coarse yaws: a short test
    monkeypatch.setattr(strip_mod, "_COARSE_VIEWS_MB", 1e-6)
    small = replace(COARSE, screen_block_px=64, screen_cache_mb=1e-3)
    matcher = StripMatcher(packs["true"], small)
    many = matcher.match(strip, 212.0, 16.0)
    assert one is not None and many is not None
    coarse = matcher._screens[max(matcher._screens)]  # the coarse stage's screen (the larger pixel)
    ph, pw = coarse.placement_shape(1, 1)
    assert len(coarse.blocks((0, 0, pw, ph), (1, 1))) > 4  # many blocks
    assert coarse.blocks_made >= 5 * 4  # each made again for each of the 5 coarse yaws
    assert many.yaw_map_odom == pytest.approx(one.yaw_map_odom)
    assert np.allclose(many.en_map, one.en_map) and many.peak == pytest.approx(one.peak, abs=1e-4)
    assert many.runner_up == pytest.approx(one.runner_up, abs=1e-4)


def test_the_coarse_to_fine_search_over_a_map_of_somewhere_else_is_not_accepted(
    packs: dict, raster_2020: tuple
) -> None:
    strip = _strip(raster_2020, _track(packs["true"]), 37.0).render()
    assert strip is not None
    m = StripMatcher(packs["mirror"], COARSE).match(strip)
    assert m is not None and m.search is Search.COARSE_TO_FINE
    assert not m.accepted and m.ratio < COARSE.coarse_min_ratio


def test_a_narrow_coarse_to_fine_search_stays_near_the_yaw_it_is_given(packs: dict, raster_2020: tuple) -> None:
    strip = _strip(raster_2020, _track(packs["true"]), 37.0).render()
    assert strip is not None
    m = StripMatcher(packs["true"], COARSE).match(strip, 40.0, 8.0)
    assert m is not None and not m.full_search and m.n_yaws == 3  # 40 +- 8 at 8-degree coarse steps
    assert abs(math.degrees(m.yaw_map_odom) - 37.0) <= CONF.step_deg


def test_a_map_too_large_for_the_coarse_stage_turns_strip_matching_off_by_name(
    packs: dict, raster_2020: tuple
) -> None:
    from runtime.camera import PinholeRadTan

    strip = _strip(raster_2020, _track(packs["true"]), 37.0).render()
    assert strip is not None
    conf = replace(COARSE, max_coarse_mpx=1e-3)
    tracker = StripTracker(packs["true"], PinholeRadTan(640, 512, 400.0, 400.0, 320.0, 256.0), conf)
    assert tracker.search is None  # not known before the first match
    assert tracker.matcher.match(strip) is None
    assert tracker.matcher.refused is not None and "pipeline.strip.max_coarse_mpx" in tracker.matcher.refused
    assert tracker.search is not None and tracker.search.startswith("off: ")


@pytest.mark.parametrize("odom_scale", [1.0, 1 / 1.03])
def test_the_scale_check_measures_the_odometry_scale(packs: dict, raster_2020: tuple, odom_scale: float) -> None:
    """Odometry distances 3 % short stretch the mosaic's layout: the scale check finds the scale that undoes
    it (map metres per odometry metre), and the place stays right."""
    track = _track(packs["true"])
    strip = _strip(raster_2020, track, 37.0, odom_scale).render()
    m = StripMatcher(packs["true"], CONF).match(strip)
    assert m is not None and m.accepted
    assert m.scale == pytest.approx(1.0 / odom_scale, abs=0.005)
    assert float(np.linalg.norm(m.en_map - track[-1])) < 3 * MPP


def test_a_strip_over_a_map_of_somewhere_else_is_not_accepted(packs: dict, raster_2020: tuple) -> None:
    """The mirrored map has the same fields, roads and statistics but not this place: no margin."""
    strip = _strip(raster_2020, _track(packs["true"]), 37.0).render()
    assert strip is not None
    m = StripMatcher(packs["mirror"], CONF).match(strip)
    assert m is not None and not m.accepted and m.ratio < CONF.min_ratio


def test_a_narrow_search_stays_near_the_yaw_it_is_given(packs: dict, raster_2020: tuple) -> None:
    strip = _strip(raster_2020, _track(packs["true"]), 37.0).render()
    assert strip is not None
    m = StripMatcher(packs["true"], CONF).match(strip, 40.0, 8.0)
    assert m is not None and not m.full_search and m.n_yaws == 5
    assert abs(math.degrees(m.yaw_map_odom) - 37.0) <= CONF.step_deg


def test_the_mosaic_keeps_only_its_window_and_places_views_on_their_odometry() -> None:
    conf = StripConf(m_per_px=2.0, window_m=100.0, max_keyframes=8)
    mosaic = LocalMosaic(conf)
    view = np.zeros((11, 11, 3), np.uint8)
    view[5, 5] = 255  # the nadir pixel
    for k in range(30):  # 30 m apart: the 22 m views do not overlap
        mosaic.add(k, np.array([30.0 * k, 3.0, 50.0]), view, np.ones((11, 11), bool))
    # the window: the newest keyframes whose track without the oldest is shorter than window_m
    assert conf.window_m <= mosaic.track_m() < conf.window_m + 30 and len(mosaic) == 5
    strip = mosaic.render()
    assert strip is not None and strip.t_ns == 29 and int(strip.valid.sum()) == 5 * 121
    for p in (strip.p_odom, np.array([30.0 * 27, 3.0])):
        c, r = np.rint(strip.odom_to_px(p)).astype(int)
        assert strip.image[r, c, 0] == 255 and strip.image[r, c + 1, 0] == 0
    for k in range(20):  # hovering: the track does not grow, the keyframe bound holds
        mosaic.add(100 + k, np.array([900.0, 3.0, 50.0]), view, np.ones((11, 11), bool))
    assert len(mosaic) == conf.max_keyframes


def _match_pose(yaw: float, q0: np.ndarray, p: np.ndarray) -> np.ndarray:
    R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    return R @ p[:2] + q0


def test_strip_evidence_needs_agreement_on_other_ground() -> None:
    ev = StripEvidence(StripFixConf(separation_m=200.0))
    yaw, q0, cov = 0.7, np.array([1000.0, 2000.0]), 9.0 * np.eye(2)
    p = [np.array([x, 0.0]) for x in (0.0, 60.0, 120.0, 250.0)]
    assert ev.add(0, p[0], yaw, _match_pose(yaw, q0, p[0]), cov, 0.0) is None
    assert ev.add(1, p[1], yaw, _match_pose(yaw, q0, p[1]), cov, 60.0) is None  # the same ground
    assert ev.add(2, p[2], yaw, _match_pose(yaw, q0, p[2]) + [80.0, 0.0], cov, 120.0) is None  # disagrees
    # 250 m from the first, but the wrong match between broke the chain
    assert ev.add(3, p[3], yaw, _match_pose(yaw, q0, p[3]), cov, 250.0) is None
    p4 = np.array([470.0, 0.0])
    al = ev.add(4, p4, yaw + 0.01, _match_pose(yaw, q0, p4), cov, 470.0)
    assert al is not None and al.trusted and np.linalg.norm(al.apply(p4) - _match_pose(yaw, q0, p4)) < 1e-6


def test_strip_evidence_refuses_a_loop_back_over_the_same_ground() -> None:
    ev = StripEvidence(StripFixConf(separation_m=200.0))
    yaw, q0, cov = -1.2, np.array([0.0, 0.0]), 9.0 * np.eye(2)
    ev.add(0, np.zeros(2), yaw, _match_pose(yaw, q0, np.zeros(2)), cov, 0.0)
    back = np.array([30.0, 20.0])  # 300 m of track, a loop that ends 36 m from where it began
    assert ev.add(1, back, yaw, _match_pose(yaw, q0, back), cov, 300.0) is None


def test_two_strips_on_other_ground_anchor_the_fusion_at_the_match() -> None:
    fusion = Fusion(FusionConf(), 40.0, np.zeros(2), 1000.0)
    yaw, q0, cov = 0.3, np.array([500.0, -200.0]), 9.0 * np.eye(2)
    for k, x in enumerate(np.arange(0.0, 260.0, 10.0)):
        fusion.on_vio(int(k * 1e9), np.array([x, 0.0, 70.0]))
    assert fusion.status is FixStatus.DEAD_RECKONING
    a, b = np.array([20.0, 0.0, 70.0]), np.array([250.0, 0.0, 70.0])
    assert not fusion.on_strip(int(2e9), a, _match_pose(yaw, q0, a), cov, yaw, 20.0)
    assert fusion.on_strip(int(25e9), b, _match_pose(yaw, q0, b), cov, yaw, 250.0)
    assert fusion.status is FixStatus.ALIGNED and fusion.counts.strip_anchors == 1
    st = fusion.on_vio(int(26e9), np.array([260.0, 0.0, 70.0]))
    truth = _match_pose(yaw, q0, np.array([260.0, 0.0]))
    err = float(np.linalg.norm(st.en_map - truth))
    assert err < 1.0 and 3 * math.sqrt(np.trace(st.cov)) > err


@pytest.mark.parametrize(
    "field,value", [("m_per_px", 0.0), ("yaw_range_deg", 270.0), ("max_keyframes", 1), ("min_ratio", float("nan"))]
)
def test_unusable_strip_settings_are_refused_by_name(field: str, value: float) -> None:
    from dataclasses import replace

    from runtime.errors import ConfigError

    with pytest.raises(ConfigError, match=f"pipeline.strip.{field}"):
        check_conf(replace(StripConf(), **{field: value}))


def test_strips_csv_holds_every_match_and_nothing_without_an_output(tmp_path: Path) -> None:
    from runtime.localize.recorders import STRIPS_CSV, StripLog

    def match(k: int, accepted: bool) -> StripMatch:
        return StripMatch(t_ns=10**9 * k, p_odom=np.array([3.0 * k, -1.0]), en_map=np.array([5e5 + k, 5.2e6]),
                          cov=np.diag([4.0, 9.0]), yaw_map_odom=math.radians(-30.0), peak=0.3, runner_up=0.2,
                          accepted=accepted, n_yaws=120, full_search=True, track_m=200.0, cpu_s=1.5,
                          travel_m=40.0 * k)

    log = StripLog(tmp_path)
    assert not (tmp_path / STRIPS_CSV).exists()  # no match, no file
    for k, acc in ((1, False), (2, True)):
        log.add(match(k, acc))
    log.close()
    rows = np.atleast_1d(np.genfromtxt(tmp_path / STRIPS_CSV, delimiter=",", names=True))
    assert len(rows) == 2
    assert rows["accepted"].tolist() == [0, 1]
    assert rows["std_n"][1] == pytest.approx(3.0)
    assert rows["yaw_map_odom_deg"][0] == pytest.approx(-30.0)
    assert rows["travel_m"].tolist() == [40.0, 80.0]
    nowhere = StripLog(None)
    nowhere.add(match(3, True))
    nowhere.close()
    assert nowhere.errors == 0 and sorted(p.name for p in tmp_path.iterdir()) == [STRIPS_CSV]
