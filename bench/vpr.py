"""VPR speed: extractor rate, VLAD time, search time exact vs approximate (and the recall it loses).

    python bench/vpr.py            # full: 1e3, 1e4, 1e5 tiles
    python bench/vpr.py --quick    # fewer repeats, 1e3 and 1e4 tiles
    python bench/vpr.py --profile  # where a bf16 frame's time goes
    python bench/vpr.py --ceiling 8 --gap 30   # the extractor beside this host's own kernel rates, 8 times

Extractor: the FoundLoc paper's setting, DINO ViT-S/8 at 224x298, up to layer 9 (0-indexed block), key
facet, with random weights (speed does not depend on the weight values), fp32 and bf16, on ``--threads``
torch threads (2 = this machine's cores). What makes it fast: only blocks 0..8 and block 9's key
projection run (blocks 9's attention/MLP and 10-11 are skipped), attention is SDPA's fused CPU kernel, bf16
matmuls use the CPU's AMX/AVX512-BF16 units through oneDNN with weights packed once for them and the
bias/GELU/residual adds fused into the matmuls (runtime.features.packed), position embeddings are interpolated once
per input size and cached, and inference runs under ``torch.inference_mode``.

Search: synthetic unit descriptors (a random low-rank mixture, so neighbours are not trivially far apart)
with queries = noisy copies of database rows. "recall kept" is the fraction of queries whose exact top-1
is the approximate top-1 (and the mean overlap of top-10). float16 storage: the same for an exact search
over float16-rounded descriptors.

Paper anchors (FoundLoc, Jetson Xavier NX GPU): extractor 1.934 Hz, VLAD 0.107 s, matching 0.0018 s/query.
"""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _timeit(fn, n: int, warm: int = 2) -> list[float]:  # type: ignore[no-untyped-def]
    for _ in range(warm):
        fn()
    out = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def bench_extractor(threads: int, n: int) -> list[tuple[str, str, float, float, float]]:
    """(name, setting, rate Hz (median), best s, mean cosine of the features to fp32) per extractor.

    The variants are timed interleaved, one frame each per round, so a change of machine load or clock
    during the run moves every variant alike and the ratios between them stay fair."""
    import torch

    from runtime.features import Backend, ExtractorConf, Facet, Precision, RootSiftExtractor, random_vit_extractor

    torch.set_num_threads(threads)
    rng = np.random.default_rng(0)
    img = (rng.random((224, 298, 3)) * 255).astype(np.uint8)
    variants = (
        (Precision.FP32, False, False, "plain"),
        (Precision.FP32, True, False, "packed"),
        (Precision.BF16, False, False, "plain"),
        (Precision.BF16, True, False, "packed (default)"),
        (Precision.BF16, False, True, "torch.compile"),
    )
    built = []
    ref = None
    for prec, packed, compiled, label in variants:
        conf = ExtractorConf(
            backend=Backend.DINO_V1, layer=9, facet=Facet.KEY, input_hw=(224, 298), precision=prec, threads=threads,
            packed=packed, compile=compiled,
        )
        ex = random_vit_extractor(conf, "dino_vits8")
        t0 = time.perf_counter()
        feats = ex(img)  # the compiled variant compiles here, the packed one packs its weights
        if ref is None:
            ref = feats
        cos = float(np.mean(np.sum(feats * ref, 1) / np.linalg.norm(feats, axis=1) / np.linalg.norm(ref, axis=1)))
        setup = f", compile {time.perf_counter() - t0:.0f} s" if compiled else ""
        for _ in range(2):
            ex(img)
        built.append((f"ViT-S/8 224x298 L9 key {prec.value} {label}", f"{threads} threads{setup}", ex, cos))
    times: list[list[float]] = [[] for _ in built]
    for _ in range(n):
        for i, (_name, _setting, ex, _cos) in enumerate(built):
            t = time.perf_counter()
            ex(img)
            times[i].append(time.perf_counter() - t)
    rows = [(name, setting, 1 / statistics.median(ts), min(ts), cos)
            for (name, setting, _ex, cos), ts in zip(built, times, strict=True)]
    ex2 = RootSiftExtractor(ExtractorConf())
    tile = (rng.random((500, 500, 3)) * 255).astype(np.uint8)
    ts = _timeit(lambda: ex2(tile), n)
    rows.append(("RootSIFT 128x128 (default preset)", "OpenCV", 1 / statistics.median(ts), min(ts), float("nan")))
    return rows


def _paper_extractor(threads: int) -> tuple[Callable[[np.ndarray], np.ndarray], np.ndarray]:
    """The default (packed bf16) extractor at the paper's setting on ``threads`` threads, random weights,
    warmed up (weights packed), and a random 224x298 frame for it."""
    import torch

    from runtime.features import Backend, ExtractorConf, Facet, Precision, random_vit_extractor

    torch.set_num_threads(threads)
    conf = ExtractorConf(backend=Backend.DINO_V1, layer=9, facet=Facet.KEY, input_hw=(224, 298),
                         precision=Precision.BF16, threads=threads)
    ex = random_vit_extractor(conf, "dino_vits8")
    img = (np.random.default_rng(0).random((224, 298, 3)) * 255).astype(np.uint8)
    for _ in range(3):
        ex(img)
    return ex, img


def profile_extractor(threads: int, n: int) -> list[tuple[str, float, float]]:
    """Where a packed bf16 frame's time goes: (op class, ms per frame, share) from torch.profiler."""
    from torch.profiler import ProfilerActivity, profile

    ex, img = _paper_extractor(threads)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(n):
            ex(img)
    classes = {"linear (oneDNN matmul + fused epilogue)": ("linear", "addmm", "mm"),
               "attention (SDPA flash kernel)": ("scaled_dot_product", "flash_attention"),
               "layer norm": ("layer_norm",), "patch embedding": ("convolution",)}
    total = sum(e.self_cpu_time_total for e in prof.key_averages()) / 1e3 / n
    rows = []
    for label, keys in classes.items():
        ms = sum(e.self_cpu_time_total for e in prof.key_averages()
                 if any(k in e.key for k in keys)) / 1e3 / n
        rows.append((label, ms, ms / total))
    rows.append(("everything else", total - sum(r[1] for r in rows), 1 - sum(r[2] for r in rows)))
    rows.append(("total (profiled, per frame)", total, 1.0))
    return rows


def _work(tokens: int, dim: int, hidden: int, heads: int, blocks: int) -> tuple[float, float, float]:
    """(matmul flops, exponentials, GELUs) of one frame through ``blocks`` ViT blocks and the next block's
    one-facet projection: the work no implementation can skip."""
    per_block = 2 * tokens * dim * (3 * dim + dim + 2 * hidden) + 4 * tokens * tokens * dim  # linears + QK^T, PV
    return blocks * per_block + 2 * tokens * dim * dim, blocks * heads * tokens * tokens, blocks * tokens * hidden


def bench_ceiling(threads: int, rounds: int, gap_s: float) -> Iterator[dict[str, float]]:
    """The extractor against what this host can do at the same moment, ``rounds`` times ``gap_s`` apart.

    Each round times, 15 times interleaved, one frame of the default (packed bf16) extractor on ``threads``
    threads, the host's bf16 matmuls (the model's own four linear shapes and a 2048^3 product, pre-packed,
    no epilogue, 3 calls each) and its exp and GELU on cache-resident buffers (20 calls back to back). From
    the medians (the best matmul shape's) it builds the "ideal" frame: every matmul at that rate, every
    softmax exponential and GELU at theirs, and nothing else (no layer norm,
    no softmax sums, no data movement, no thread synchronisation). An implementation built from kernels no
    faster than these would not beat it, so ``ideal Hz`` bounds what better code could reach at that moment,
    and ``achieved / ideal`` says how close the code is. Medians of interleaved samples, because this host's
    speed moves within seconds (a 2048^3 matmul's median has been 0.8 and 2.6 TF/s ten seconds apart)."""
    import torch
    import torch.nn.functional as F  # noqa: N812 - the torch idiom

    ex, img = _paper_extractor(threads)
    tokens, dim, hidden, heads = 1 + 28 * 37, 384, 1536, 6  # ViT-S/8 at 224x298: CLS + 28 x 37 patches
    flops, exps, gelus = _work(tokens, dim, hidden, heads, blocks=9)
    linear = torch.ops.mkldnn._linear_pointwise
    shapes = [(1040, 384, 1152), (1040, 384, 384), (1040, 384, 1536), (1040, 1536, 384), (2048, 2048, 2048)]
    mats = []
    for m, k, n in shapes:
        w = torch.randn(n, k).bfloat16()
        mats.append((torch.randn(m, k).bfloat16(), torch.ops.mkldnn._reorder_linear_weight(w, m),
                     torch.zeros(n).bfloat16(), 2.0 * m * k * n))
    scores = -torch.rand(256, 1088) * 20  # a softmax block's shifted scores: 1.1 MB, stays in cache
    expd = torch.empty_like(scores)
    pre = torch.randn(256, 1536).bfloat16()
    # (job, calls): the small kernels back to back, so that the per-call time is theirs and not a cold start's
    jobs: list[tuple[Callable[[], object], int]] = [
        (lambda: ex(img), 1), (lambda: torch.exp(scores, out=expd), 20), (lambda: F.gelu(pre), 20)]
    jobs += [(functools.partial(linear, a, w, b, "none", [], ""), 3) for a, w, b, _f in mats]
    with torch.inference_mode():
        for r in range(rounds):
            if r:
                time.sleep(gap_s)
            samples: list[list[float]] = [[] for _ in jobs]
            for _ in range(15):
                for (job, calls), out in zip(jobs, samples, strict=True):
                    t = time.perf_counter()
                    for _ in range(calls):
                        job()
                    out.append((time.perf_counter() - t) / calls)
            frame, t_exp, t_gelu, *t_mats = (statistics.median(x) for x in samples)
            rate = max(f / t for (_a, _w, _b, f), t in zip(mats, t_mats, strict=True))
            exp_rate, gelu_rate = scores.numel() / t_exp, pre.numel() / t_gelu
            ideal = flops / rate + exps / exp_rate + gelus / gelu_rate
            yield {"hz": 1 / frame, "gflops": rate / 1e9, "gexp": exp_rate / 1e9,
                   "ggelu": gelu_rate / 1e9, "ideal_hz": 1 / ideal, "ratio": ideal / frame}


def bench_vlad(n: int) -> tuple[float, float]:
    from runtime.vpr.vlad import l2n, vlad

    rng = np.random.default_rng(0)
    feats = rng.standard_normal((1036, 384)).astype(np.float32)  # 28 x 37 patches of ViT-S/8 at 224x298
    centres = l2n(rng.standard_normal((128, 384)))
    ts = _timeit(lambda: vlad(feats, centres), n)
    return statistics.median(ts), min(ts)


def _data(n: int, d: int, nq: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from runtime.vpr.vlad import l2n

    rng = np.random.default_rng(seed)
    rank = 64
    basis = rng.standard_normal((rank, d)).astype(np.float32)
    db = np.empty((n, d), np.float32)
    for i in range(0, n, 10_000):
        m = min(10_000, n - i)
        db[i : i + m] = l2n(
            rng.standard_normal((m, rank)).astype(np.float32) @ basis
            + 0.5 * rng.standard_normal((m, d)).astype(np.float32)
        )
    qi = rng.choice(n, nq, replace=False)
    q = l2n(db[qi] + 0.03 * rng.standard_normal((nq, d)).astype(np.float32))
    return db, q, qi


def bench_search(sizes: list[int], d: int, nq: int) -> Iterator[tuple[int, int, str, float, float, float, float]]:
    import faiss

    from runtime.vpr.index import IndexConf, IndexKind, build_index, search

    # One query at a time onboard: faiss' OpenMP fan-out per query only costs synchronisation there.
    search_threads = int(os.environ.get("BENCH_FAISS_THREADS", "1"))
    build_threads = os.cpu_count() or 1
    faiss.omp_set_num_threads(search_threads)
    for n in sizes:
        db, q, _ = _data(n, d, nq)
        exact = build_index(db, IndexConf(kind=IndexKind.FLAT))
        ids_e, _ = search(exact, q, 10)

        def per_query(idx: object, q: np.ndarray = q) -> float:
            """Seconds per single-query search (one query at a time, as onboard)."""
            return statistics.median(
                _timeit(lambda: [search(idx, q[i : i + 1], 10) for i in range(len(q))], 3, 1)
            ) / len(q)

        yield (n, d, "flat (exact)", 0.0, per_query(exact) * 1e3, 1.0, 1.0)
        db16 = db.astype(np.float16).astype(np.float32)
        ids_h, _ = search(build_index(db16, IndexConf(kind=IndexKind.FLAT)), q, 10)
        yield (
            (
                n,
                d,
                "flat, float16 storage",
                0.0,
                float("nan"),
                float((ids_h[:, 0] == ids_e[:, 0]).mean()),
                _overlap(ids_h, ids_e),
            )
        )
        for kind, refine in ((IndexKind.HNSW, 0), (IndexKind.IVFPQ, 0), (IndexKind.IVFPQ, 4)):
            nlist = max(16, int(np.sqrt(n)))
            conf = IndexConf(kind=kind, pq_m=min(64, d // 4), ivf_nlist=nlist, ivf_nprobe=16, pq_refine=refine)
            if kind is IndexKind.IVFPQ and n < 39 * nlist:
                continue
            t = time.perf_counter()
            faiss.omp_set_num_threads(build_threads)  # building is offline (mapbuild): use every core
            idx = build_index(db, conf)
            faiss.omp_set_num_threads(search_threads)
            build_s = time.perf_counter() - t
            ids_a, _ = search(idx, q, 10)
            yield (
                (
                    n,
                    d,
                    kind.value + (f" + exact re-rank of {refine}k" if refine else ""),
                    build_s,
                    per_query(idx) * 1e3,
                    float((ids_a[:, 0] == ids_e[:, 0]).mean()),
                    _overlap(ids_a, ids_e),
                )
            )
        del db


def _overlap(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.mean([len(set(x) & set(y)) / len(y) for x, y in zip(a.tolist(), b.tolist(), strict=True)]))


def main(argv: list[str] | None = None) -> int:
    from runtime.features.tuning import tune_process

    tune_process(omp_passive=False)  # the allocator; this bench sets OMP_WAIT_POLICY per child process itself
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--dim", type=int, default=1024, help="descriptor dimension for search (PCA-reduced VLAD)")
    ap.add_argument("--extractor-only", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--ceiling", type=int, metavar="ROUNDS", default=0,
                    help="ROUNDS times, --gap seconds apart: the default extractor's rate beside the host's matmul, "
                         "exp and GELU rates at the same moment and the ideal frame rate they allow, then exit")
    ap.add_argument("--gap", type=float, default=60.0, help="seconds between --ceiling rounds")
    ap.add_argument("--profile", action="store_true",
                    help="print where a packed bf16 frame's time goes (op classes) and exit")
    args = ap.parse_args(argv)
    if args.profile:
        print("| op class | ms per frame | share |\n|---|---:|---:|")
        for label, ms, share in profile_extractor(args.threads, 10):
            print(f"| {label} | {ms:.1f} | {share:.0%} |")
        return 0
    if args.ceiling:
        if "OMP_WAIT_POLICY" not in os.environ:  # must be set before torch starts OpenMP
            child = [sys.executable, __file__, "--ceiling", str(args.ceiling), "--gap", str(args.gap),
                     "--threads", str(args.threads)]
            return subprocess.run(child, env={**os.environ, "OMP_WAIT_POLICY": "ACTIVE"}, check=False).returncode
        print(f"packed bf16 ViT-S/8 224x298 L9 key, {args.threads} threads, "
              f"OMP_WAIT_POLICY={os.environ['OMP_WAIT_POLICY']}\n")
        print("| UTC | extractor Hz | bf16 matmul GF/s | exp G/s | GELU G/s | ideal Hz | achieved / ideal |\n"
              "|---|---:|---:|---:|---:|---:|---:|", flush=True)
        for row in bench_ceiling(args.threads, args.ceiling, args.gap):
            print(f"| {time.strftime('%H:%M:%S', time.gmtime())} | {row['hz']:.2f} | {row['gflops']:.0f} | "
                  f"{row['gexp']:.2f} | {row['ggelu']:.2f} | {row['ideal_hz']:.2f} | {row['ratio']:.0%} |", flush=True)
        return 0
    n_rep = 5 if args.quick else 25
    if args.extractor_only:  # child process: OMP_WAIT_POLICY must be set before torch starts OpenMP
        policy = os.environ.get("OMP_WAIT_POLICY", "default")
        for threads in sorted({1, args.threads}):
            for name, setting, hz, best, cos in bench_extractor(threads, n_rep):
                if threads == 1 and name.startswith("RootSIFT"):
                    continue
                fid = "" if cos != cos else f"{cos:.4f}"
                target = f"{hz / 10.0:.2f}" if "bf16" in name and threads >= 2 else ""
                print(f"| {name} | {setting}, OMP_WAIT_POLICY={policy} | {hz:.2f} | {best:.3f} | {fid} | {target} |",
                      flush=True)
        return 0
    sizes = [1_000, 10_000] if args.quick else [1_000, 10_000, 100_000]
    load = os.getloadavg()[0]
    print(f"machine: {os.cpu_count()} cores, load average {load:.1f} at start (other processes slow every number)\n")

    print("| extractor | setting | rate Hz (median) | best s | cosine to fp32 | ratio to 10 Hz target |\n"
          "|---|---|---:|---:|---:|---:|", flush=True)
    # ACTIVE (spinning) OpenMP workers are fastest on idle cores; PASSIVE ones yield the core, which is
    # what a companion computer running VIO beside VPR (or a shared build machine) needs.
    for policy in ("ACTIVE", "PASSIVE"):
        child = [sys.executable, __file__, "--extractor-only", "--threads", str(args.threads)]
        subprocess.run(
            child + (["--quick"] if args.quick else []), env={**os.environ, "OMP_WAIT_POLICY": policy}, check=True
        )
    print("| paper: DINO ViT-S/8 | Jetson Xavier NX GPU | 1.934 | | | |")

    med, best = bench_vlad(n_rep * 3)
    print("\n| VLAD | ms (median) | best ms |\n|---|---:|---:|")
    print(f"| 1036 x 384 features, 128 clusters, hard | {med * 1e3:.2f} | {best * 1e3:.2f} |")
    print("| paper (Xavier NX) | 107 | |")

    print(
        "\n| tiles | dim | index | build s | search ms/query | top-1 kept | top-10 overlap |\n"
        "|---:|---:|---|---:|---:|---:|---:|"
    )
    for n, d, kind, build_s, ms, r1, r10 in bench_search(sizes, args.dim, 50 if args.quick else 100):
        ms_s = "" if np.isnan(ms) else f"{ms:.3f}"
        print(f"| {n} | {d} | {kind} | {build_s:.2f} | {ms_s} | {r1:.3f} | {r10:.3f} |", flush=True)
    for n, d, kind, build_s, ms, r1, r10 in bench_search([1_000], 49_152, 20):  # raw VLAD, 128 x 384
        ms_s = "" if np.isnan(ms) else f"{ms:.3f}"
        print(f"| {n} | {d} | {kind} | {build_s:.2f} | {ms_s} | {r1:.3f} | {r10:.3f} |", flush=True)
    print("| paper | | matching | | 1.8 | | |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
