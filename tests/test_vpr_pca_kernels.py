"""The PCA stage gives the same components, descriptors and hash under every BLAS kernel and thread count.

A singular vector's sign is LAPACK's free choice and differs between OpenBLAS kernels; the pack's PCA is
fixed by a sign rule and rounded once from float64, so packs built on two machines agree. Each variant
runs in its own process because OpenBLAS reads ``OPENBLAS_CORETYPE`` / ``OPENBLAS_NUM_THREADS`` at load.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

_CHILD = """
import json, sys
import numpy as np
from runtime.pack.hashing import array_hash
from runtime.vpr.pca import Pca
out = {}
for name in ("separated", "clustered"):
    x = np.load(sys.argv[1] + "/" + name + ".npy")
    pca = Pca.fit(x, 8)
    out[name] = {"hash": pca.hash, "desc": array_hash(pca.apply(x)), "components": pca.components.tolist()}
print(json.dumps(out))
"""


def _kernels() -> list[str | None]:
    """OpenBLAS kernels this CPU can run: the default, the x86-64 baseline, and AVX / AVX2 ones if present."""
    flags = set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                break
    except OSError:
        pass
    kernels: list[str | None] = [None, "Prescott"]
    if "avx" in flags:
        kernels.append("Sandybridge")
    if "avx2" in flags:
        kernels.append("Haswell")
    return kernels


def _inputs(tmp: Path) -> None:
    rng = np.random.default_rng(11)
    n, dim = 40, 96
    basis = np.linalg.qr(rng.standard_normal((dim, dim)))[0]
    # Well separated variances: the components are well conditioned, only their signs are open.
    scores = rng.standard_normal((n, 10)) * np.array([12.0, 10, 8, 6.5, 5, 4, 3, 2.2, 1.5, 1.0])
    np.save(tmp / "separated.npy", (scores @ basis[:10] + 0.01 * rng.standard_normal((n, dim))).astype(np.float32))
    # VLAD-like: many nearly equal variances (the float rounding of the axes differs between kernels).
    np.save(tmp / "clustered.npy", (rng.standard_normal((n, dim)) * np.linspace(2.0, 0.5, dim)).astype(np.float32))


def _run(tmp: Path, kernel: str | None, threads: int) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_CORETYPE"}
    env.update({"PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": str(threads), "OMP_NUM_THREADS": str(threads)})
    if kernel is not None:
        env["OPENBLAS_CORETYPE"] = kernel
    res = subprocess.run([sys.executable, "-c", _CHILD, str(tmp)], env=env, capture_output=True, text=True,
                         timeout=120, check=True)
    return json.loads(res.stdout)


def test_pca_does_not_depend_on_blas_kernel_or_threads(tmp_path: Path) -> None:
    _inputs(tmp_path)
    variants = [(k, 1) for k in _kernels()] + [(None, 2)]
    results = {v: _run(tmp_path, *v) for v in variants}
    ref = results[(None, 1)]
    for variant, got in results.items():
        # Well-conditioned axes: bit-identical PCA and descriptors, so the pack id is the same too.
        assert got["separated"]["hash"] == ref["separated"]["hash"], variant
        assert got["separated"]["desc"] == ref["separated"]["desc"], variant
        # Nearly equal variances: the axes' last bits may differ, their orientation may not.
        a, b = np.asarray(got["clustered"]["components"]), np.asarray(ref["clustered"]["components"])
        cos = np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
        assert np.all(cos > 0.99), (variant, cos.round(3).tolist())


def test_pca_axes_do_not_depend_on_tile_order() -> None:
    """The same descriptors in another order (another arithmetic path through LAPACK, like another
    kernel) give the same axes: LAPACK alone flips about half of them."""
    from runtime.vpr.pca import Pca

    rng = np.random.default_rng(5)
    x = (rng.standard_normal((40, 96)) * np.linspace(2.0, 0.5, 96)).astype(np.float32)
    ref = Pca.fit(x, 8)
    big = ref.components[np.arange(8), np.argmax(np.abs(ref.components), axis=1)]
    assert np.all(big > 0)
    for order in (np.arange(40)[::-1], rng.permutation(40)):
        other = Pca.fit(x[order], 8)
        np.testing.assert_allclose(other.components, ref.components, rtol=0, atol=1e-6)
        np.testing.assert_allclose(other.apply(x), ref.apply(x), rtol=0, atol=1e-6)
