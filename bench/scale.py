"""Scale and speed: distributed build throughput, retrieval latency/recall/memory vs pack size,
and the onboard extractor loop. Every table gives the figure, its anchor and the ratio, measured in this run.

    python bench/scale.py            # full: packs up to 625,000 tiles (several minutes)
    python bench/scale.py --quick    # up to 100,000 tiles, smaller map
    python bench/scale.py --sizes 625000 --queries 800   # only the 1,000 km^2 pack, more queries

1. Build throughput: a generated orthophoto (``mapbuild synth-map``'s generator) is tiled and described
   (rootsift preset) in one process, then on a ``distributed.LocalCluster`` of 2 worker processes
   (cluster start-up excluded). Anchor: the 1-process rate. The descriptors are checked to be equal.
2. Retrieval vs pack size: the real-map set is that pack's tile descriptors, PCA-whitened; queries are
   perturbed crops of tiles (shifted up to a quarter stride, rotated up to 4 degrees, gain/offset and noise
   changed) described like camera views, with their true positions. Packs grow to N tiles with generated
   distractors drawn like whitened descriptors (isotropic unit vectors: after whitening the map's
   descriptors are close to isotropic; the worst case for any index that partitions space). Recall@1
   (correct: top-1 centre within half a stride) of the size-chosen index (runtime.vpr.large, built with all
   cores as on a ground station) against exact search on the same pack; one-core latency, one query at a
   time. A second table forces each approximate index type on the real-map set alone (the issue's "recall
   from the real-map set"). Anchors: exact search (recall), the 10 ms target, the 2 GB board.
   Region restriction (runtime.vpr.large.RegionSearch) on the largest pack: priors around the truth with
   10/30/100 m standard deviation, and wrong priors; share answered from the region, R@1 and latency
   against the whole-map search.
3. Runtime memory with a large pack: peak RSS of a fresh process that loads the serialized index and a
   tile table of that size, and answers queries (what ``Retriever.from_pack`` holds for an approximate
   index), against the 2 GB budget.
4. Extractor: the paper's DINO ViT-S/8, 224x298, layer 9 key facet, random weights, 2 threads; fp32,
   bf16, int8 (dynamic), through ``ViTExtractor`` and the buffered ``FrameExtractor``; fidelity = cosine
   of each patch feature to fp32 (mean/min) on a tile of the generated map. Anchor: 1.934 Hz (Xavier NX).
5. Fast loop: one model load per process (``shared_extractor`` on a saved ViT-S/8 checkpoint: first call
   vs later calls) and the per-frame allocations of the input path (tracemalloc peak over 10 frames,
   ``FrameExtractor`` vs the plain extractor), plus RSS growth over 10 frames after a warm-up frame.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

BOARD_BYTES = 2 << 30


def _row(*cells: object) -> None:
    print("| " + " | ".join(str(c) for c in cells) + " |", flush=True)


def _ratio(a: float, b: float) -> str:
    return f"{a / b:.2f}x" if b else ""


# --- 1. build throughput --------------------------------------------------------------------------------
def bench_build(work: Path, size_m: float) -> dict[str, Any]:
    from mapbuild import description as describe_cmd
    from mapbuild import distributed, synthmap, tiling
    from mapbuild import vocabulary as vocab_cmd
    from runtime.pack import MapPack
    from runtime.vpr.conf import resolve_vpr

    ortho = synthmap.run(synthmap.SynthMapConf(size_m=size_m, gsd=0.5, seed=3), work / "map.tif")
    tconf = tiling.resolve_conf(None, stride_m=20.0, footprint_m=40.0, tile_px=128)
    vconf = resolve_vpr("rootsift", {"vocab": {"n_clusters": 32}})
    out: dict[str, Any] = {"ortho": ortho}
    t = time.perf_counter()
    r1 = tiling.run(tconf, [ortho], work / "one.fpack")
    out["tile_1"] = (r1.n_tiles, time.perf_counter() - t)
    vocab_cmd.run(vconf, r1.path, quiet=True)
    t = time.perf_counter()
    describe_cmd.run(vconf, r1.path, quiet=True)
    out["desc_1"] = (r1.n_tiles, time.perf_counter() - t)
    with distributed.cluster(None, 2) as client:
        # Workers up and their imports done (torch, rasterio): start-up, not throughput.
        client.run(lambda: [__import__(m) for m in ("mapbuild.distributed", "runtime.features.extractor")])
        t = time.perf_counter()
        r2 = tiling.run(tconf, [ortho], work / "dask.fpack", cut=distributed.tile_cutter(client))
        out["tile_2"] = (r2.n_tiles, time.perf_counter() - t)
        vocab_cmd.run(vconf, r2.path, quiet=True)
        t = time.perf_counter()
        distributed.describe(vconf, r2.path, client, quiet=True)
        out["desc_2"] = (r2.n_tiles, time.perf_counter() - t)
    a, b = MapPack.open(r1.path), MapPack.open(r2.path)
    da, db = a.load("vpr/descriptors").astype(np.float32), b.load("vpr/descriptors").astype(np.float32)
    out["same_tiles"] = a.manifest["tables"]["tiles"]["sha256"] == b.manifest["tables"]["tiles"]["sha256"]
    out["max_desc_diff"] = float(np.abs(da - db).max()) if da.shape == db.shape else float("inf")
    out["pack"] = r1.path
    return out


# --- 2. retrieval vs size -------------------------------------------------------------------------------
def _perturbed_queries(pack: Any, n_q: int, seed: int = 0) -> tuple[list[np.ndarray], np.ndarray]:
    import cv2

    rng = np.random.default_rng(seed)
    ids = rng.choice(pack.n_tiles, min(n_q, pack.n_tiles), replace=False)
    px, gsd, stride = pack.grid.tile_px, pack.grid.gsd_m, pack.grid.stride_m
    t = pack.tiles
    imgs: list[Any] = []
    true_en = []
    for i in ids:
        img = pack.tile_image(int(i)).astype(np.float32)
        dx, dy = rng.uniform(-stride / 4, stride / 4, 2)  # metres east / north
        m = cv2.getRotationMatrix2D((px / 2, px / 2), float(rng.uniform(-4, 4)), 1.0)
        m[0, 2] -= dx / gsd  # view centred dx east: content moves west
        m[1, 2] += dy / gsd
        warped = cv2.warpAffine(img, m, (px, px), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        warped = warped * rng.uniform(0.75, 1.25) + rng.uniform(-20, 20) + rng.normal(0, 6, warped.shape)
        imgs.append(np.clip(warped, 0, 255).astype(np.uint8))
        true_en.append((t.easting[i] + dx, t.northing[i] + dy))
    return imgs, np.asarray(true_en)


def bench_retrieval(
    pack_path: Path, sizes: list[int], dim: int, work: Path, n_q: int
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Rows of the size table, and of the region-restriction table (on the largest pack)."""
    import faiss

    from runtime.pack import MapPack
    from runtime.vpr.large import (
        LargeIndexConf,
        RegionConf,
        RegionSearch,
        build_large_index,
        factory_string,
        fit_pca_sampled,
        index_bytes,
    )
    from runtime.vpr.retrieval import Retriever

    faiss.omp_set_num_threads(1)
    pack = MapPack.open(pack_path)
    r = Retriever.from_pack(pack)
    raw = np.asarray(pack.load("vpr/descriptors"), np.float32)
    imgs, true_en = _perturbed_queries(pack, n_q)
    q_raw = r.describe(list(imgs))
    pca = fit_pca_sampled(raw, min(dim, len(raw) - 1))
    real, q = pca.apply(raw), pca.apply(q_raw)
    d = real.shape[1]
    tile_en = np.stack([pack.tiles.easting, pack.tiles.northing], axis=1)
    thr = pack.grid.stride_m / 2
    rng = np.random.default_rng(1)
    rows = []
    # The real-map set alone, with each approximate index type forced (approximation loss on real data).
    ok_exact = np.linalg.norm(tile_en[faiss_exact_top1(real, q)] - true_en, axis=1) <= thr
    n_real = len(real)
    for name, lc in (
        ("PQ fast-scan + fp16 re-rank (forced)", LargeIndexConf(flat_max=0)),
        ("IVF + PQ fast-scan + re-rank (forced)", LargeIndexConf(flat_max=0, scan_max=0, nlist=max(1, n_real // 39))),
        ("HNSW32 (forced)", LargeIndexConf(flat_max=0, hnsw_max=n_real + 1)),
    ):
        idx = build_large_index(real, lc)
        ia = np.stack([idx.search(qi[None], 1)[1][0] for qi in q])
        ok = np.linalg.norm(tile_en[ia[:, 0]] - true_en, axis=1) <= thr
        rows.append({"n": n_real, "d": d, "kind": name, "r1": float(ok.mean()), "r1_exact": float(ok_exact.mean())})
    region_rows: list[dict[str, Any]] = []
    for n in sizes:
        n_fake = max(0, n - len(real))
        fake = rng.standard_normal((n_fake, d)).astype(np.float32)
        fake /= np.linalg.norm(fake, axis=1, keepdims=True)
        x = np.concatenate([real, fake]) if n_fake else real
        del fake
        far = np.full((n_fake, 2), 1e9)  # distractors are never within the threshold
        en = np.concatenate([tile_en, far]) if n_fake else tile_en

        def r1(ids: np.ndarray, en: np.ndarray = en) -> float:
            return float(np.mean(np.linalg.norm(en[ids[:, 0]] - true_en, axis=1) <= thr))

        exact = faiss.IndexFlatIP(d)
        exact.add(x)
        t = time.perf_counter()
        _, ie = exact.search(q, 1)
        ms_exact = (time.perf_counter() - t) / len(q) * 1e3
        del exact
        faiss.omp_set_num_threads(os.cpu_count() or 1)  # the build runs on the ground station's cores
        t = time.perf_counter()
        idx = build_large_index(x)
        build_s = time.perf_counter() - t
        faiss.omp_set_num_threads(1)
        for qi in q[:5]:
            idx.search(qi[None], 10)
        t, c = time.perf_counter(), time.process_time()
        ia = np.stack([idx.search(qi[None], 10)[1][0] for qi in q])  # one query at a time, as onboard
        ms = (time.perf_counter() - t) / len(q) * 1e3
        cpu_ms = (time.process_time() - c) / len(q) * 1e3  # what an idle core would take (load-independent)
        nbytes = index_bytes(idx)
        path = work / f"index-{n}.faiss"
        faiss.write_index(idx, str(path))
        rows.append(
            {
                "n": n,
                "d": d,
                "kind": factory_string(n, d),
                "build_s": build_s,
                "ms": ms,
                "cpu_ms": cpu_ms,
                "ms_exact": ms_exact,
                "r1": r1(ia),
                "r1_exact": r1(ie),
                "bytes": nbytes,
                "path": path,
            }
        )
        if n == sizes[-1]:
            # The real tiles keep their grid positions; distractors have none (never in a region).
            rs = RegionSearch(idx, pack.grid, pack.tiles, RegionConf(min_pack_tiles=0))
            region_rows = bench_region(rs, q, true_en, en, thr, pack.bounds, r1(ia), cpu_ms)
        del idx, x
    return rows, region_rows


def bench_region(
    rs: Any,
    q: np.ndarray,
    true_en: np.ndarray,
    en: np.ndarray,
    thr: float,
    bounds: Any,
    r1_whole: float,
    ms_whole: float,
) -> list[dict[str, Any]]:
    """Region restriction: priors drawn around the truth with the stated uncertainty (right), or on a random
    map point farther than the search radius plus a footprint from the truth (wrong)."""
    from runtime.vpr.large import RegionOutcome

    rng = np.random.default_rng(2)
    out = []
    for sigma in (10.0, 30.0, 100.0):
        cov = sigma**2 * np.eye(2)
        radius = rs.radius(cov)
        for case in ("right", "wrong"):
            outcomes: list[RegionOutcome] = []
            ok = []
            t = time.process_time()
            for qi, te in zip(q, true_en, strict=True):
                if case == "right":
                    p = te + rng.normal(0.0, sigma, 2)
                else:
                    for _ in range(1000):
                        p = np.array([rng.uniform(bounds[0], bounds[2]), rng.uniform(bounds[1], bounds[3])])
                        if np.linalg.norm(p - te) > radius + rs.footprint:
                            break
                res = rs.search(qi, 10, (p, cov))
                outcomes.append(res.outcome)
                ok.append(np.linalg.norm(en[res.ids[0]] - te) <= thr)
            ms = (time.process_time() - t) / len(q) * 1e3
            regional = np.array([o is RegionOutcome.REGION for o in outcomes])
            out.append(
                {
                    "sigma": sigma,
                    "radius": radius,
                    "case": case,
                    "regional": float(regional.mean()),
                    "r1": float(np.mean(ok)),
                    "r1_regional": float(np.mean(np.asarray(ok)[regional])) if regional.any() else float("nan"),
                    "r1_whole": r1_whole,
                    "ms": ms,
                    "ms_whole": ms_whole,
                }
            )
    return out


def faiss_exact_top1(x: np.ndarray, q: np.ndarray) -> np.ndarray:
    import faiss

    ix = faiss.IndexFlatIP(x.shape[1])
    ix.add(np.ascontiguousarray(x, np.float32))
    return np.asarray(ix.search(np.ascontiguousarray(q, np.float32), 1)[1][:, 0])


# --- 3. memory ------------------------------------------------------------------------------------------
_MEM_CHILD = r"""
import sys
import faiss, numpy as np
def hwm():  # peak RSS of this process image (ru_maxrss would include the forking parent's)
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1])
base = hwm()
index = faiss.read_index(sys.argv[1])
n, d = index.ntotal, index.d
# The runtime's tile table: 10 numeric columns per tile (runtime.pack TileTable) plus the source name.
table = {c: np.zeros(n) for c in ("id","row","col","easting","northing","lat","lon","valid_fraction","e0","n0")}
faiss.omp_set_num_threads(1)
q = np.random.default_rng(0).standard_normal((100, d)).astype(np.float32)
for qi in q:
    index.search(qi[None], 10)
peak = hwm()
print(base * 1024, peak * 1024)
"""


def bench_memory(index_path: Path) -> tuple[int, int]:
    out = subprocess.run(
        [sys.executable, "-c", _MEM_CHILD, str(index_path)], capture_output=True, text=True, check=True
    )
    base, peak = (int(v) for v in out.stdout.split())
    return base, peak


# --- 4. extractor ---------------------------------------------------------------------------------------
def bench_extractor(tile: np.ndarray, n_rep: int, threads: int) -> list[tuple[str, float, float, float]]:
    import torch

    from runtime.features import Backend, ExtractorConf, Facet, Precision, random_vit_extractor
    from runtime.features.fast import cosine_fidelity, int8_extractor
    from runtime.features.frame import FrameExtractor
    from runtime.features.tuning import tune_process

    tune_process(threads, interop_threads=1)
    conf = ExtractorConf(backend=Backend.DINO_V1, layer=9, facet=Facet.KEY, input_hw=(224, 298))
    fp32 = random_vit_extractor(conf, "dino_vits8", seed=0)
    bf16 = random_vit_extractor(dataclasses.replace(conf, precision=Precision.BF16), "dino_vits8", seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        int8 = int8_extractor(fp32)
    ref = fp32(tile)
    runs: list[tuple[str, Any]] = [
        ("fp32 ViTExtractor", fp32),
        ("fp32 FrameExtractor", FrameExtractor(fp32)),
        ("bf16 ViTExtractor", bf16),
        ("bf16 FrameExtractor", FrameExtractor(bf16)),
        ("int8 (dynamic) ViTExtractor", int8),
    ]
    out = []
    for name, fn in runs:
        fn(tile)
        ts = []
        for _ in range(n_rep):
            t = time.perf_counter()
            f = fn(tile)
            ts.append(time.perf_counter() - t)
        mean_c, min_c = cosine_fidelity(ref, f)
        out.append((name, 1.0 / float(np.median(ts)), mean_c, min_c))
    del torch
    return out


def bench_fast_loop(tile: np.ndarray, work: Path, threads: int) -> dict[str, Any]:
    """The loop's other promises, measured: one model load per process (``shared_extractor`` on a saved
    ViT-S/8 checkpoint: a real load, file hash included, then the cached model), and the per-frame
    allocations of the input path (tracemalloc: numpy/OpenCV buffers of resize + normalise) of the buffered
    ``FrameExtractor`` against the plain extractor's, plus the process RSS growth over 10 frames."""
    import tracemalloc

    import torch

    from runtime.features import Backend, ExtractorConf, Facet, VisionTransformer
    from runtime.features.extractor import KNOWN_ARCHS
    from runtime.features.fast import shared_extractor
    from runtime.features.frame import FrameExtractor
    from runtime.features.tuning import tune_process

    tune_process(threads, interop_threads=1)
    torch.manual_seed(0)
    ckpt = work / "vits8-random.pth"
    torch.save(VisionTransformer(KNOWN_ARCHS["dino_vits8"]).state_dict(), ckpt)
    conf = ExtractorConf(
        backend=Backend.DINO_V1, weights=str(ckpt), layer=9, facet=Facet.KEY, input_hw=(224, 298), threads=threads
    )
    out: dict[str, Any] = {}
    loads = []
    first = None
    for _ in range(3):
        t = time.perf_counter()
        ex = shared_extractor(conf)
        loads.append(time.perf_counter() - t)
        first = first or ex
        assert ex is first
    out["load_s"] = loads
    fe = FrameExtractor(ex)  # type: ignore[arg-type]
    frame = np.ascontiguousarray(np.resize(tile, (512, 640, 3)))  # a camera-sized frame
    for name, prep in (("FrameExtractor", lambda: fe._load(frame)), ("ViTExtractor", lambda: ex._tensor([frame]))):  # type: ignore[attr-defined]
        prep()
        tracemalloc.start()
        for _ in range(10):
            prep()
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        out[f"alloc_{name}"] = peak
    fe(frame)  # warm: the allocator's first-frame pools are not per-frame growth
    rss0 = _rss()
    for _ in range(10):
        fe(frame)
    out["rss_growth"] = _rss() - rss0
    return out


def _rss() -> int:
    for line in Path("/proc/self/status").read_text(encoding="ascii").splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


def main(argv: list[str] | None = None) -> int:
    from runtime.features.tuning import tune_process

    tune_process()  # process settings of the entry points: OpenMP wait policy, allocator
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--queries", type=int, default=500, help="real-map queries (perturbed tiles) for recall")
    ap.add_argument("--sizes", type=int, nargs="*", help="pack sizes (default: 1e3..6.25e5, --quick 1e3..1e5)")
    args = ap.parse_args(argv)
    size_m = 400.0 if args.quick else 700.0
    sizes = args.sizes or ([1_000, 10_000, 100_000] if args.quick else [1_000, 10_000, 50_000, 100_000, 625_000])
    dim = 256
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at start\n")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        b = bench_build(work, size_m)
        print(f"### Build throughput ({size_m:.0f} m generated map, 20 m stride, 128 px tiles, rootsift)\n")
        _row("stage", "tiles", "1 process tiles/s (anchor)", "Dask 2 workers tiles/s", "ratio")
        _row("---", "---:", "---:", "---:", "---:")
        for stage in ("tile", "desc"):
            (n1, s1), (n2, s2) = b[f"{stage}_1"], b[f"{stage}_2"]
            _row(
                "tiling" if stage == "tile" else "description",
                n1,
                f"{n1 / s1:.1f}",
                f"{n2 / s2:.1f}",
                _ratio(n2 / s2, n1 / s1),
            )
        print(f"\nsame tile table: {b['same_tiles']}; max |descriptor difference|: {b['max_desc_diff']:.2e}\n")

        rows, region_rows = bench_retrieval(b["pack"], sizes, dim, work, args.queries)
        n_q = min(args.queries, rows[0]["n"])
        print(
            f"### Retrieval vs pack size ({n_q} real-map queries + generated distractors, 1 core, one query at a "
            f"time; load average {os.getloadavg()[0]:.1f})\n"
        )
        _row(
            "tiles",
            "dim",
            "index",
            "build s",
            "ms/query (wall)",
            "ms/query (CPU)",
            "target ms (anchor)",
            "ratio (CPU)",
            "exact ms/query",
            "R@1",
            "exact R@1 (anchor)",
            "R@1 loss (pts, allowed 1)",
            "index MB",
            "board MB (anchor)",
            "ratio",
        )
        _row(*(["---:"] * 2 + ["---"] + ["---:"] * 12))
        forced = [r for r in rows if "forced" in r["kind"]]
        rows = [r for r in rows if "forced" not in r["kind"]]
        for r in rows:
            _row(
                r["n"],
                r["d"],
                r["kind"],
                f"{r['build_s']:.1f}",
                f"{r['ms']:.3f}",
                f"{r['cpu_ms']:.3f}",
                "10",
                _ratio(r["cpu_ms"], 10.0),
                f"{r['ms_exact']:.3f}",
                f"{r['r1']:.3f}",
                f"{r['r1_exact']:.3f}",
                f"{100 * (r['r1_exact'] - r['r1']):.1f}",
                f"{r['bytes'] / 2**20:.1f}",
                f"{BOARD_BYTES / 2**20:.0f}",
                _ratio(r["bytes"], BOARD_BYTES),
            )
        print("\nReal-map set alone, approximate index forced (the approximation loss on real descriptors):\n")
        _row("tiles", "index", "R@1", "exact R@1 (anchor)", "ratio", "R@1 loss (pts)")
        _row("---:", "---", "---:", "---:", "---:", "---:")
        for r in forced:
            _row(
                r["n"],
                r["kind"],
                f"{r['r1']:.3f}",
                f"{r['r1_exact']:.3f}",
                _ratio(r["r1"], r["r1_exact"]),
                f"{100 * (r['r1_exact'] - r['r1']):.1f}",
            )
        big = rows[-1]
        print(
            f"\nlargest pack: {big['cpu_ms']:.3f} ms/query (CPU; {big['ms']:.3f} wall) vs 10 ms target "
            f"({_ratio(big['cpu_ms'], 10.0)}), vs paper matching 1.8 ms ({_ratio(big['cpu_ms'], 1.8)}); "
            f"R@1 loss {100 * (big['r1_exact'] - big['r1']):.1f} pts vs 1 pt allowed\n"
        )
        print(
            f"### Region restriction on the {big['n']}-tile pack (runtime.vpr.large.RegionSearch, defaults; "
            "prior = truth + N(0, sigma) or a wrong place)\n"
        )
        _row(
            "prior sigma m",
            "radius m",
            "prior",
            "answered from region",
            "R@1",
            "whole-map R@1 (anchor)",
            "ratio",
            "R@1 of regional answers",
            "ms/query (CPU)",
            "whole-map ms (CPU, anchor)",
            "ratio",
        )
        _row(*(["---:"] * 2 + ["---"] + ["---:"] * 8))
        for g in region_rows:
            _row(
                f"{g['sigma']:.0f}",
                f"{g['radius']:.0f}",
                g["case"],
                f"{g['regional']:.3f}",
                f"{g['r1']:.3f}",
                f"{g['r1_whole']:.3f}",
                _ratio(g["r1"], g["r1_whole"]),
                f"{g['r1_regional']:.3f}",
                f"{g['ms']:.3f}",
                f"{g['ms_whole']:.3f}",
                _ratio(g["ms"], g["ms_whole"]),
            )
        print(
            "\n'wrong' rows: the fraction answered from the region is the weak test's false acceptance (those "
            "answers are wrong); the rest fell back to the whole map.\n"
        )

        base, peak = bench_memory(big["path"])
        print(f"### Runtime memory with a {big['n']}-tile pack\n")
        _row("what", "peak RSS MB", "budget MB (anchor)", "ratio")
        _row("---", "---:", "---:", "---:")
        _row(
            "python + faiss, before loading",
            f"{base / 2**20:.0f}",
            f"{BOARD_BYTES / 2**20:.0f}",
            _ratio(base, BOARD_BYTES),
        )
        _row(
            f"index ({big['kind']}) + tile table + 100 queries",
            f"{peak / 2**20:.0f}",
            f"{BOARD_BYTES / 2**20:.0f}",
            _ratio(peak, BOARD_BYTES),
        )
        flat = big["n"] * big["d"] * 4
        _row(
            "(for comparison: exact float32 descriptors alone)",
            f"{flat / 2**20:.0f}",
            f"{BOARD_BYTES / 2**20:.0f}",
            _ratio(flat, BOARD_BYTES),
        )
        print()

        from runtime.pack import MapPack

        tile = MapPack.open(b["pack"]).tile_image(0)
        ex_rows = bench_extractor(tile, 3 if args.quick else 8, args.threads)
        loop = bench_fast_loop(tile, work, args.threads)
    print(f"### Extractor: DINO ViT-S/8 224x298, layer 9 key, random weights, {args.threads} threads\n")
    _row(
        "precision / path",
        "Hz (median)",
        "paper Hz (anchor, Xavier NX GPU)",
        "ratio",
        "cosine to fp32 mean",
        "cosine min",
    )
    _row("---", "---:", "---:", "---:", "---:", "---:")
    for name, hz, mc, minc in ex_rows:
        _row(name, f"{hz:.2f}", "1.934", _ratio(hz, 1.934), f"{mc:.5f}", f"{minc:.5f}")
    first, *later = loop["load_s"]
    print(f"\n### Fast loop: model loads and per-frame allocations ({args.threads} threads)\n")
    _row("what", "figure", "anchor", "ratio")
    _row("---", "---:", "---:", "---:")
    _row("shared_extractor: first call (load + hash)", f"{first:.3f} s", "", "")
    _row(
        "shared_extractor: 2nd/3rd call (same model object)",
        f"{max(later):.6f} s",
        f"{first:.3f} s (1st)",
        _ratio(max(later), first),
    )
    _row(
        "input path allocations, FrameExtractor (peak tracemalloc over 10 frames)",
        f"{loop['alloc_FrameExtractor'] / 1024:.1f} KB",
        f"{loop['alloc_ViTExtractor'] / 1024:.1f} KB (plain)",
        _ratio(loop["alloc_FrameExtractor"], loop["alloc_ViTExtractor"]),
    )
    _row("RSS growth over 10 FrameExtractor frames", f"{loop['rss_growth'] / 2**20:.1f} MB", "0", "")
    print(
        "\nfidelity uses random weights (no DINO checkpoint is available offline here); re-run with real "
        "weights before relying on int8."
    )
    print(f"\npeak RSS of this bench process: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
