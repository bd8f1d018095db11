"""Dense RootSIFT (runtime.features.dsift) against OpenCV's on real aerial imagery, and its properties."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from runtime.config import to_dict
from runtime.features.base import Backend, ExtractorConf, SiftImpl
from runtime.features.dsift import dense_rootsift
from runtime.features.extractor import DENSE_ARCH, RootSiftExtractor
from runtime.vpr.conf import VprConf, conf_from_dict, resolve_vpr


def _crops(shared_data: Path, n: int = 6, px: int = 400) -> list[np.ndarray]:
    """Windows of the real Autzen orthophoto (town, stadium, trees, roads)."""
    import rasterio
    from rasterio.windows import Window

    with rasterio.open(shared_data / "autzen" / "autzen_ortho_epsg2994.tif") as ds:
        rng = np.random.default_rng(0)
        out = []
        for _ in range(n):
            r, c = int(rng.integers(0, ds.height - px)), int(rng.integers(0, ds.width - px))
            out.append(np.ascontiguousarray(np.moveaxis(ds.read([1, 2, 3], window=Window(c, r, px, px)), 0, -1)))
    return out


@pytest.mark.parametrize("sizes", [(12.0,), (12.0, 21.0)])
def test_dense_descriptors_are_opencvs_to_rounding(shared_data: Path, sizes: tuple[float, ...]) -> None:
    conf = ExtractorConf(backend=Backend.ROOTSIFT, input_hw=(224, 224), sift_step=6, sift_sizes=sizes)
    ocv = RootSiftExtractor(conf)
    dense = RootSiftExtractor(ExtractorConf(**{**conf.__dict__, "sift_impl": SiftImpl.DENSE}))
    assert np.array_equal(ocv.positions, dense.positions)
    cos = []
    for im in _crops(shared_data):
        a, b = ocv(im), dense(im)
        assert a.shape == b.shape == (len(ocv.positions), 128)
        cos.append(np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) + 1e-12))
    c = np.concatenate(cos)
    assert c.mean() > 0.998 and np.percentile(c, 5) > 0.99  # measured 0.9995 and 0.998


def test_rootsift_normalisation_and_translation_equivariance(shared_data: Path) -> None:
    """Each row is a square root of an L1-normalised histogram (unit L2, non-negative); shifting the image by
    one grid step moves every interior descriptor to the next keypoint, unchanged."""
    grey = _crops(shared_data, n=1)[0].mean(axis=2).astype(np.uint8)
    step, size = 6, 12.0
    ys, xs = np.arange(60, 300, step), np.arange(60, 300, step)
    d = dense_rootsift(grey, ys, xs, size).reshape(len(ys), len(xs), 128)
    assert np.all(d >= 0) and np.allclose(np.linalg.norm(d, axis=2), 1.0, atol=1e-4)
    shifted = np.roll(grey, -step, axis=1)  # content moves one step left: keypoint j now sees old j + 1
    e = dense_rootsift(shifted, ys, xs, size).reshape(len(ys), len(xs), 128)
    assert np.allclose(e[:, :-1], d[:, 1:], atol=1e-4)
    assert not np.allclose(e, d, atol=1e-2)  # (the image does change)


def test_the_presets_use_the_dense_descriptor_and_an_older_pack_keeps_its_own() -> None:
    conf = resolve_vpr("rootsift", None)
    assert conf.extractor.sift_impl is SiftImpl.DENSE
    assert RootSiftExtractor(conf.extractor).identity["arch"] == DENSE_ARCH
    # the configuration a pack described before sift_impl existed records: no such key
    old = to_dict(conf)
    del old["extractor"]["sift_impl"]
    ec = conf_from_dict(VprConf, old).extractor
    assert ec.sift_impl is SiftImpl.OPENCV
    assert RootSiftExtractor(ec).identity["arch"].startswith("opencv-sift-")
