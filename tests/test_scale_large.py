"""Large packs (runtime.vpr.large): index chosen by size, approximate recall vs exact, region restriction."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import faiss
import numpy as np
import pytest

from runtime.vpr.large import (
    LargeIndexConf,
    RegionConf,
    RegionOutcome,
    RegionSearch,
    build_large_index,
    factory_string,
    fit_pca_sampled,
    peak_margin_z,
    reconstruct,
)


def _clustered(n: int, d: int, seed: int = 0) -> np.ndarray:
    """Unit vectors with structure (mixture of directions), like VLAD after PCA, not isotropic noise."""
    rng = np.random.default_rng(seed)
    centres = rng.standard_normal((64, d))
    x = centres[rng.integers(0, 64, n)] + 0.8 * rng.standard_normal((n, d))
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def test_index_choice_by_size() -> None:
    assert factory_string(5_000, 256) == "Flat"
    assert factory_string(50_000, 256) == "PQ64x4fs,Refine(SQfp16)"
    assert factory_string(625_000, 256) == "PQ64x4fs,Refine(SQfp16)"  # 1,000 km^2 at 40 m: scanned, not pruned
    assert factory_string(625_000, 100) == "PQ20x4fs,Refine(SQfp16)"  # sub-quantisers divide d, and pair up
    assert factory_string(5_000_000, 256) == "IVF4472,PQ64x4fs,Refine(SQfp16)"
    assert factory_string(50_000, 256, LargeIndexConf(hnsw_max=100_000)) == "HNSW32,Flat"


def _queries(x: np.ndarray, n: int, noise: float, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    truth = rng.choice(len(x), n, replace=False)
    q = x[truth] + noise * np.asarray(rng.standard_normal((n, x.shape[1])), np.float32)
    return q / np.linalg.norm(q, axis=1, keepdims=True), truth


@pytest.mark.parametrize("scan_max", [10**9, 0])  # PQ fast-scan of every vector; the same behind an IVF
def test_approximate_index_keeps_recall_of_exact_search(scan_max: int) -> None:
    x = _clustered(6_000, 64)
    q, truth = _queries(x, 300, 0.03)
    conf = LargeIndexConf(flat_max=1000, scan_max=scan_max, nlist=32)
    approx = build_large_index(x, conf)
    assert isinstance(faiss.downcast_index(approx), faiss.IndexRefine)
    exact = faiss.IndexFlatIP(64)
    exact.add(x)
    _, ia = approx.search(q, 1)
    _, ie = exact.search(q, 1)
    r_exact, r_approx = float(np.mean(ie[:, 0] == truth)), float(np.mean(ia[:, 0] == truth))
    assert r_exact > 0.9
    assert r_approx >= r_exact - 0.01
    back = faiss.deserialize_index(faiss.serialize_index(approx))  # search settings survive the pack
    assert faiss.downcast_index(back).k_factor == conf.k_factor  # type: ignore[attr-defined]
    if scan_max == 0:
        assert faiss.extract_index_ivf(back).nprobe == 10  # 30% of the 32 lists, rounded up
    else:
        assert faiss.try_extract_index_ivf(back) is None
    np.testing.assert_allclose(reconstruct(approx, truth[:5]), x[truth[:5]], atol=2e-3)  # fp16 copies
    # the re-ranking is what keeps the recall: 4-bit codes alone lose some of it
    bare = faiss.downcast_index(approx).base_index  # type: ignore[attr-defined]
    _, ib = bare.search(q, 1)
    assert float(np.mean(ib[:, 0] == truth)) < r_approx


def test_hnsw_branch_and_pca_sample() -> None:
    x = _clustered(3_000, 96)
    idx = build_large_index(x, LargeIndexConf(flat_max=100, hnsw_max=10_000))  # forced
    assert isinstance(faiss.downcast_index(idx), faiss.IndexHNSW)
    _, i = idx.search(x[:50], 1)
    assert np.mean(i[:, 0] == np.arange(50)) >= 0.98
    pca = fit_pca_sampled(x, 32, max_rows=1_000)
    y = pca.apply(x)
    assert y.shape == (3_000, 32) and np.allclose(np.linalg.norm(y, axis=1), 1.0, atol=1e-4)


@dataclass(frozen=True)
class _Grid:
    stride_m: float
    footprint_m: float
    origin_e: float
    origin_n: float
    n_rows: int
    n_cols: int


@dataclass(frozen=True)
class _Tiles:
    row: np.ndarray
    col: np.ndarray
    easting: np.ndarray
    northing: np.ndarray


def _grid_world(rows: int = 30, cols: int = 30, d: int = 128, seed: int = 3) -> tuple[_Grid, _Tiles, np.ndarray]:
    """Tiles on a grid (some cells skipped, as the tiler skips no-data) whose descriptors share part of their
    overlapping neighbours' content, like VLAD of overlapping tiles."""
    g = _Grid(20.0, 40.0, 500_000.0, 5_300_000.0, rows, cols)
    rng = np.random.default_rng(seed)
    rr, cc = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    keep = rng.random(rows * cols) > 0.05
    r, c = rr.ravel()[keep], cc.ravel()[keep]
    base = rng.standard_normal((rows + 2, cols + 2, d))
    x = base[r + 1, c + 1] + 0.4 * (base[r, c + 1] + base[r + 2, c + 1] + base[r + 1, c] + base[r + 1, c + 2])
    x = (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)
    e = g.origin_e + g.footprint_m / 2 + c * g.stride_m
    n = g.origin_n - g.footprint_m / 2 - r * g.stride_m
    return g, _Tiles(r, c, e, n), x


def test_region_search_matches_whole_map_with_a_right_prior_and_falls_back_otherwise() -> None:
    grid, tiles, x = _grid_world()
    index = build_large_index(x)  # exact at this size
    conf = RegionConf(min_pack_tiles=0)
    rs = RegionSearch(index, grid, tiles, conf)
    rng = np.random.default_rng(5)
    cov = 25.0**2 * np.eye(2)
    for target in rng.choice(len(x), 20, replace=False):
        q = x[target] + 0.02 * np.asarray(rng.standard_normal(x.shape[1]), np.float32)
        _, whole = index.search(q[None], 5)
        en = np.array([tiles.easting[target], tiles.northing[target]])
        r = rs.search(q, 5, (en + 10.0, cov))  # a prior 14 m off, within its uncertainty
        assert r.outcome is RegionOutcome.REGION and r.regional and r.radius_m == pytest.approx(3 * 25.0 + 20.0)
        assert r.ids[0] == whole[0, 0] == target and r.margin_z is not None and r.margin_z >= conf.min_margin_z
        _, ranked = index.search(q[None], len(x))
        assert r.radius_m is not None
        inside = set(rs.tiles_within(en[0] + 10.0, en[1] + 10.0, r.radius_m))
        assert list(r.ids) == [i for i in ranked[0] if i in inside][:5]  # the whole map's ranking, in the region
        # a prior on the farthest tile: the region does not hold the place, its best tile is no distinct peak
        j = int(np.argmax((tiles.easting - en[0]) ** 2 + (tiles.northing - en[1]) ** 2))
        far = np.array([tiles.easting[j], tiles.northing[j]])
        w = rs.search(q, 5, (far, cov))
        assert w.outcome is RegionOutcome.WEAK and not w.regional and w.margin_z is not None
        assert w.margin_z < conf.min_margin_z and list(w.ids) == list(whole[0])
    q = x[0]
    assert rs.search(q, 3, None).outcome is RegionOutcome.NO_PRIOR
    assert rs.search(q, 3, (np.zeros(2), 1e6 * np.eye(2))).outcome is RegionOutcome.VAGUE
    assert rs.search(q, 3, (np.array([0.0, 0.0]), cov)).outcome is RegionOutcome.FEW_TILES  # off the map
    off = RegionSearch(index, grid, tiles)  # default: small packs always search the whole map
    assert off.search(q, 3, (np.array([tiles.easting[0], tiles.northing[0]]), cov)).outcome is RegionOutcome.OFF
    # the grid lookup finds exactly the tiles a brute-force distance test finds
    for _ in range(30):
        e0 = rng.uniform(grid.origin_e - 100, grid.origin_e + 700)
        n0 = rng.uniform(grid.origin_n - 700, grid.origin_n + 100)
        rad = float(rng.uniform(10, 300))
        brute = np.flatnonzero((tiles.easting - e0) ** 2 + (tiles.northing - n0) ** 2 <= rad**2)
        assert sorted(rs.tiles_within(e0, n0, rad)) == list(brute)


def test_peak_margin_statistic() -> None:
    en = np.stack(np.meshgrid(np.arange(10) * 20.0, np.arange(10) * 20.0), axis=-1).reshape(-1, 2)
    s = np.random.default_rng(0).normal(0.1, 0.02, 100)
    flat = peak_margin_z(s, en, 40.0)
    s2 = s.copy()
    s2[55] = 0.6  # a distinct peak
    peak = peak_margin_z(s2, en, 40.0)
    assert flat is not None and peak is not None and flat < 3.0 < peak
    assert peak_margin_z(s[:1], en[:1], 40.0) is None  # nothing far from the best: cannot judge


@pytest.fixture(scope="module")
def auto_pack(tmp_path_factory: pytest.TempPathFactory, brighton_ortho: Path) -> Path:
    from mapbuild import build

    out = tmp_path_factory.mktemp("auto") / "auto.fpack"
    build.run(
        [brighton_ortho],
        out,
        tile_overrides={"stride_m": 20.0, "footprint_m": 40.0, "tile_px": 64},
        vpr_overrides={
            "extractor": {"input_hw": (64, 64)},
            "vocab": {"n_clusters": 8},
            "index": {"kind": "auto"},
            "pca": {"dim": 8},
        },
        quiet=True,
    )
    return out


def test_pack_with_auto_index_and_pca(auto_pack: Path) -> None:
    from runtime.pack import MapPack
    from runtime.vpr.large import retrieve_near
    from runtime.vpr.retrieval import Retriever

    pack = MapPack.open(auto_pack)
    assert pack.has_blob("vpr/index.faiss")
    r = Retriever.from_pack(auto_pack)
    assert r.pca is not None and r.index.d == pack.load("vpr/descriptors").shape[1]
    t = pack.tiles
    conf = RegionConf(min_pack_tiles=0, min_tiles=4, min_margin_z=0.0)
    for i in range(pack.n_tiles):
        prior = (np.array([t.easting[i], t.northing[i]]), 5.0**2 * np.eye(2))
        res = retrieve_near(r, pack.tile_image(i), prior, k=1, conf=conf)
        assert res.regional and res.ids[0] == i
        assert r.retrieve(pack.tile_image(i), k=1)[0][0] == i  # the whole map agrees


def test_pipeline_query_searches_the_prior_region(auto_pack: Path) -> None:
    """make_query (the runtime's keyframe -> tiles function) uses the job's fused prior for a region search
    when one is given, answers like the whole map when the prior is right, and searches the whole map
    without one or when the prior points elsewhere."""
    from runtime.camera import PinholeRadTan
    from runtime.localize.fusion import Baseline, Fusion, FusionConf
    from runtime.localize.pipeline import PipelineConf, QueryJob, make_query, search_prior
    from runtime.pack import MapPack

    pack = MapPack.open(auto_pack)
    region = RegionConf(min_pack_tiles=0, min_tiles=4, min_margin_z=0.0)  # the weak test: above
    conf = PipelineConf(registration=False, top_k=3, region=region)
    query = make_query(pack, SimpleNamespace(camera=PinholeRadTan.from_hfov(64, 64)), conf)
    t = pack.tiles
    for i in range(pack.n_tiles):
        en = np.array([t.easting[i], t.northing[i]])

        def job(prior: object, i: int = i) -> QueryJob:
            return QueryJob(0, 0, pack.tile_image(i), np.eye(3), np.zeros(3), None, None, 0.0, prior=prior)  # type: ignore[arg-type]

        whole = query(job(None))
        assert whole.extra["region"]["outcome"] == "no-prior" and whole.tile_ids[0] == i
        near = query(job((en, 4.0 * np.eye(2))))
        assert near.extra["region"]["outcome"] == "region" and near.tile_ids[0] == i
        wrong = query(job((en + 500.0, 4.0 * np.eye(2))))  # off the map: nothing near the prior
        assert wrong.extra["region"]["outcome"] == "few-tiles" and list(wrong.tile_ids) == list(whole.tile_ids)
    # The prior comes from the fusion only once a trusted alignment anchors it.
    fusion = Fusion(FusionConf(), 40.0, np.zeros(2), 1000.0)
    assert search_prior(None) is None and search_prior(fusion) is None
    ip = Fusion(FusionConf(), 40.0, np.zeros(2), 1000.0, Baseline.VIO_IP, (np.array([5.0, 6.0]), 0.0))
    ip.on_vio(0, np.zeros(3))
    prior = search_prior(ip)
    assert prior is not None and np.allclose(prior[0], [5.0, 6.0]) and prior[1].shape == (2, 2)
