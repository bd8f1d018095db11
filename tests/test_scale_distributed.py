"""Distributed map build (mapbuild.distributed) on a real distributed.LocalCluster: same pack as in-process,
and a worker killed mid-build does not stop or change the build."""

from __future__ import annotations

import os
from dataclasses import replace as dataclasses_replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

dask = pytest.importorskip("dask")
distributed = pytest.importorskip("distributed")

from mapbuild import build  # noqa: E402
from runtime.pack import MapPack  # noqa: E402

TILE: dict[str, object] = {"stride_m": 15.0, "footprint_m": 30.0, "tile_px": 48}
VPR = {"extractor": {"input_hw": (48, 48)}, "vocab": {"n_clusters": 8}}
VPR_PCA = {**VPR, "pca": {"dim": 16}}


def _build(ortho: Path, out: Path, vpr: dict[str, Any] = VPR, **kw: Any) -> MapPack:
    build.run([ortho], out, tile_overrides=TILE, vpr_overrides=vpr, quiet=True, **kw)
    return MapPack.open(out)


@pytest.fixture(scope="module")
def reference(pix4d_ortho: Path, tmp_path_factory: pytest.TempPathFactory) -> MapPack:
    return _build(pix4d_ortho, tmp_path_factory.mktemp("dist") / "ref.fpack")


@pytest.fixture(scope="module")
def reference_pca(pix4d_ortho: Path, tmp_path_factory: pytest.TempPathFactory) -> MapPack:
    return _build(pix4d_ortho, tmp_path_factory.mktemp("dist") / "ref-pca.fpack", VPR_PCA)


def _assert_same_pack(a: MapPack, b: MapPack) -> None:
    ta, tb = a.tiles, b.tiles
    assert a.n_tiles == b.n_tiles > 20
    for col in ("id", "row", "col", "easting", "northing", "lat", "lon", "valid_fraction", "source"):
        assert np.array_equal(getattr(ta, col), getattr(tb, col)), col
    ma, mb = a.manifest["arrays"], b.manifest["arrays"]
    for name in ("tiles/images", "tiles/thumbs", "vpr/vocab"):
        assert ma[name]["sha256"] == mb[name]["sha256"], name
    da, db = a.load("vpr/descriptors"), b.load("vpr/descriptors")
    assert da.shape == db.shape and da.dtype == db.dtype
    np.testing.assert_allclose(da.astype(np.float32), db.astype(np.float32), atol=1e-3)
    assert a.stages["describe"]["request"] == b.stages["describe"]["request"]
    assert not (b.path / ".staging").exists()


def test_local_cluster_build_equals_in_process(reference: MapPack, pix4d_ortho: Path, tmp_path: Path) -> None:
    with dask.config.set({"foundloc.block-tiles": 16}):
        pack = _build(pix4d_ortho, tmp_path / "dist.fpack", workers=2)
    assert pack.stages["describe"] and pack.manifest["stages"]["describe"]["summary"]["dask_workers"] == 2
    _assert_same_pack(reference, pack)
    # the staged images encode as the pack's, so placement links their chunk files instead of re-encoding them
    import zarr

    from mapbuild import distributed as dist

    stage = zarr.open_group(store=str(tmp_path / "stage.zarr"), mode="a")
    dist._create_stage_array(stage, "images", (4, pack.grid.tile_px, pack.grid.tile_px, 3))
    assert dist._same_encoding(stage["images"], zarr.open_array(store=str(pack.path / "arrays.zarr"),
                                                                path="tiles/images", mode="r"))


class KillOnce(distributed.WorkerPlugin):  # type: ignore[name-defined,misc]
    """Kills the worker process (like a crash: no clean shutdown) when it starts a task whose key begins
    with one of ``prefixes``, once per prefix (flag files outlive the worker)."""

    def __init__(self, prefixes: list[str], flag_dir: str) -> None:
        self.prefixes, self.flag_dir = prefixes, flag_dir

    def transition(self, key: Any, start: str, finish: str, **kwargs: Any) -> None:
        if finish != "executing":
            return
        for i, p in enumerate(self.prefixes):
            flag = Path(self.flag_dir) / f"killed-{i}"
            if str(key).startswith(p) and not flag.exists():
                flag.write_text(str(key))
                os._exit(1)


def test_worker_killed_mid_build_loses_nothing(reference_pca: MapPack, pix4d_ortho: Path, tmp_path: Path) -> None:
    # one death while tiling, one while placing the staged tiles (linked again on retry), one while describing
    prefixes = ["tile-block-64-", "place_block-", "describe-48-"]
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
    try:
        with distributed.Client(cluster) as client:
            client.register_plugin(KillOnce(prefixes, str(tmp_path)))
            with dask.config.set({"foundloc.block-tiles": 16}):
                pack = _build(pix4d_ortho, tmp_path / "k.fpack", VPR_PCA, scheduler=cluster.scheduler_address)
    finally:
        cluster.close()
    for i, p in enumerate(prefixes):  # the workers really died during those blocks
        assert (tmp_path / f"killed-{i}").read_text().startswith(p)
    _assert_same_pack(reference_pca, pack)
    assert pack.has_array("vpr/pca_mean") and not pack.has_array("vpr/raw_vlad")
    np.testing.assert_allclose(pack.load("vpr/pca_components"), reference_pca.load("vpr/pca_components"), atol=1e-4)


def test_cluster_options_are_checked() -> None:
    from mapbuild.distributed import cluster
    from runtime.errors import ConfigError

    # the library names its fields; `mapbuild build` maps them to its options (below)
    with pytest.raises(ConfigError, match="^workers: give either"), cluster("tcp://127.0.0.1:1", 2):
        pass
    with pytest.raises(ConfigError, match="^workers: must be >= 1"), cluster(None, 0):
        pass
    with pytest.raises(ConfigError, match="^scheduler: cannot reach"), cluster("tcp://127.0.0.1:9", None,
                                                                            connect_timeout_s=1):
        pass
    with cluster(None, None) as c:
        assert c is None
    from typer.testing import CliRunner

    from mapbuild.cli import app

    res = CliRunner().invoke(app, ["build", "x.tif", "--out", "x.fpack", "--workers", "0"])
    assert res.exit_code == 2 and "--workers: must be >= 1" in res.output


def test_finished_block_is_not_redone(pix4d_ortho: Path, tmp_path: Path) -> None:
    """A block's marker is its durable record: a retried or resumed task returns it without touching the
    source again (here: a path that no longer exists), and a marker of another block size does not count."""
    import zarr
    from pyproj import CRS

    from mapbuild import distributed as dist
    from mapbuild import tiling

    info = tiling.inspect_source(pix4d_ortho)
    crs = tiling.choose_crs([info])
    conf = tiling.resolve_conf(None, **TILE)  # type: ignore[arg-type]
    grid = tiling.plan_grid(tiling.bounds_in(crs, info), conf)
    n = grid.n_rows * grid.n_cols
    group = zarr.open_group(store=str(tmp_path / "stage.zarr"), mode="a")
    for name, px in (("images", conf.tile_px), ("thumbs", min(conf.thumb_px, conf.tile_px))):
        group.create_array(name, shape=(n, px, px, 3), dtype=np.uint8, chunks=(1, px, px, 3), fill_value=0)
    (tmp_path / "m").mkdir()
    job = dist._TileJob(
        (str(pix4d_ortho),), crs.to_wkt(), conf, grid, str(tmp_path / "stage.zarr"), str(tmp_path / "m")
    )
    first = dist.tile_block(job, 0, 8)
    assert len(first["rows"]) + first["skipped_invalid"] + first["skipped_outside"] == 8
    gone = dataclasses_replace(job, sources=(str(tmp_path / "moved-away.tif"),))
    assert dist.tile_block(gone, 0, 8) == first
    with pytest.raises(Exception, match="moved-away"):
        dist.tile_block(gone, 0, 4)  # a different block: really recomputed
    assert CRS.from_wkt(job.crs_wkt) == crs
