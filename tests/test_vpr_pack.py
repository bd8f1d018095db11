"""VPR against real map packs of the shared orthomosaics: build, retrieval of exact / shifted / rotated /
photometrically changed crops, vocabulary reuse, extractor identity, and `foundloc query` on real photos."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from mapbuild import build
from mapbuild.cli import app as mapbuild_app
from runtime.camera import PinholeRadTan
from runtime.cli import app as foundloc_app
from runtime.errors import ExtractorMismatchError
from runtime.features import ExtractorConf, RootSiftExtractor
from runtime.pack import MapPack
from runtime.vpr.conf import resolve_vpr
from runtime.vpr.retrieval import Retriever

runner = CliRunner()

# DJI FC300S (Phantom 3): 3.61 mm lens on a 6.17 mm wide sensor; 1600 px wide after the README's downscale.
FC300S_FU = 3.61 / 6.17 * 1600


@pytest.fixture(scope="module")
def brighton_pack(tmp_path_factory: pytest.TempPathFactory, brighton_ortho: Path) -> Path:
    out = tmp_path_factory.mktemp("vpr") / "brighton.fpack"
    args = [
        "build",
        str(brighton_ortho),
        "--out",
        str(out),
        "--stride",
        "20",
        "--footprint",
        "40",
        "--tile-px",
        "128",
        "--clusters",
        "32",
        "--map-accuracy-m",
        "1.5",
    ]
    res = runner.invoke(mapbuild_app, args)
    assert res.exit_code == 0, res.output
    again = runner.invoke(mapbuild_app, args)  # idempotent: every stage skips
    assert again.exit_code == 0 and "vocab: up to date" in again.output and "describe: up to date" in again.output
    return out


@pytest.fixture(scope="module")
def pix4d(tmp_path_factory: pytest.TempPathFactory, pix4d_ortho: Path) -> tuple[Path, Retriever]:
    out = tmp_path_factory.mktemp("vpr") / "pix4d.fpack"
    build.run(
        [pix4d_ortho],
        out,
        tile_overrides={"stride_m": 30.0, "footprint_m": 40.0, "tile_px": 96},
        vpr_overrides={"extractor": {"input_hw": (96, 96)}, "vocab": {"n_clusters": 32}},
        quiet=True,
    )
    return out, Retriever.from_pack(out)


def test_manifest_records_extractor_identity(brighton_pack: Path) -> None:
    pack = MapPack.open(brighton_pack)
    d = pack.stages["describe"]
    default = resolve_vpr(None).extractor  # built with the default preset
    assert d["extractor"]["backend"] == "rootsift" and d["extractor"]["input_hw"] == list(default.input_hw)
    assert d["extractor"]["stride"] == default.sift_step and d["extractor"]["sizes"] == list(default.sift_sizes)
    assert d["vocab_sha256"] == pack.stages["vocab"]["vocab_sha256"]
    assert pack.load("vpr/descriptors").shape == (pack.n_tiles, 32 * 128)
    assert pack.load("vpr/descriptors").dtype == np.float16


def test_map_accuracy_declared_at_build(brighton_pack: Path, brighton_ortho: Path, tmp_path: Path) -> None:
    """``--map-accuracy-m`` goes into the manifest, which still validates; a value no map can have is refused
    by its option's name before anything is built."""
    pack = MapPack.open(brighton_pack, verify=True)
    assert pack.manifest["map_accuracy_m"] == 1.5
    assert runner.invoke(mapbuild_app, ["validate", str(brighton_pack)]).exit_code == 0
    shown = runner.invoke(mapbuild_app, ["inspect", str(brighton_pack)])
    assert shown.exit_code == 0 and "1.5 m, 1-sigma per axis" in shown.output
    out = tmp_path / "bad.fpack"
    res = runner.invoke(mapbuild_app, ["build", str(brighton_ortho), "--out", str(out), "--map-accuracy-m", "-1"])
    assert res.exit_code == 2 and "--map-accuracy-m" in res.output and not out.exists()


def test_exact_tiles_retrieve_themselves(brighton_pack: Path) -> None:
    r = Retriever.from_pack(brighton_pack)
    for i in range(r.pack.n_tiles):
        ids, scores = r.retrieve(r.pack.tile_image(i), k=3)
        assert ids[0] == i and scores[0] > 0.99


def _crop(ds: object, e: float, n: float, side_m: float, out_px: int) -> np.ndarray:
    """North-up crop of the source GeoTIFF centred at (e, n), resampled to out_px."""
    from rasterio.windows import from_bounds

    h = side_m / 2
    win = from_bounds(e - h, n - h, e + h, n + h, ds.transform)  # type: ignore[attr-defined]
    arr = ds.read([1, 2, 3], window=win, boundless=True, fill_value=0)  # type: ignore[attr-defined]
    return cv2.resize(np.ascontiguousarray(arr.transpose(1, 2, 0)), (out_px, out_px), interpolation=cv2.INTER_AREA)


def _hit_rate(r: Retriever, queries: list[tuple[np.ndarray, float, float, float | None]]) -> float:
    hits = []
    for img, e, n, heading in queries:
        res = r.query(img, heading_deg=heading, k=1)
        hits.append(res.tile_ids[0] == r.pack.nearest_tile(e, n))
    return float(np.mean(hits))


def test_shifted_rotated_and_photometric_crops(pix4d: tuple[Path, Retriever], pix4d_ortho: Path) -> None:
    import rasterio

    _, r = pix4d
    t = r.pack.tiles
    fp, px = r.pack.grid.footprint_m, r.pack.grid.tile_px
    rng = np.random.default_rng(0)
    ids = np.arange(r.pack.n_tiles)
    shifted, rotated, photo = [], [], []
    with rasterio.open(pix4d_ortho) as ds:
        for i in ids:
            e0, n0 = float(t.easting[i]), float(t.northing[i])
            de, dn = rng.uniform(-0.12, 0.12, 2) * fp
            shifted.append((_crop(ds, e0 + de, n0 + dn, fp, px), e0 + de, n0 + dn, 0.0))
            # Rotate the ground by theta counter-clockwise: image-up then points theta clockwise from north.
            theta = float(rng.uniform(-180, 180))
            big = _crop(ds, e0, n0, fp * 1.5, int(px * 1.5))
            rot = cv2.warpAffine(
                big,
                cv2.getRotationMatrix2D(((big.shape[1] - 1) / 2, (big.shape[0] - 1) / 2), theta, 1.0),
                big.shape[1::-1],
                flags=cv2.INTER_LINEAR,
            )
            c0 = (big.shape[0] - px) // 2
            rotated.append((np.ascontiguousarray(rot[c0 : c0 + px, c0 : c0 + px]), e0, n0, theta))
            base = _crop(ds, e0, n0, fp, px).astype(float) / 255
            changed = np.clip(0.85 * base**0.7 + 0.06 + rng.normal(0, 0.02, base.shape), 0, 1)
            photo.append(((changed * 255).astype(np.uint8), e0, n0, 0.0))
    assert len(ids) >= 20
    assert _hit_rate(r, shifted) >= 0.85
    assert _hit_rate(r, rotated) >= 0.85
    assert _hit_rate(r, photo) >= 0.85
    # Without a heading, the tried rotations (every 90 deg) find a tile turned by 90 deg.
    img = np.ascontiguousarray(np.rot90(r.pack.tile_image(int(ids[3])), 1))
    res = r.query(img, k=1)
    assert res.tile_ids[0] == ids[3] and res.heading_deg == 90.0


def test_vocab_export_and_reuse(
    brighton_pack: Path, brighton_ortho: Path, tmp_path: Path, pix4d: tuple[Path, Retriever]
) -> None:
    voc = tmp_path / "aerial.npz"
    res = runner.invoke(mapbuild_app, ["vocab", "export", str(brighton_pack), str(voc)])
    assert res.exit_code == 0, res.output
    other = tmp_path / "other.fpack"
    res = runner.invoke(
        mapbuild_app,
        [
            "build",
            str(brighton_ortho),
            "--out",
            str(other),
            "--stride",
            "30",
            "--footprint",
            "40",
            "--tile-px",
            "96",
            "--from",
            str(voc),
        ],
    )
    assert res.exit_code == 0, res.output
    a, b = MapPack.open(brighton_pack), MapPack.open(other)
    assert a.stages["vocab"]["vocab_sha256"] == b.stages["vocab"]["vocab_sha256"]
    np.testing.assert_array_equal(a.load("vpr/vocab"), b.load("vpr/vocab"))
    # A vocabulary of other features (pix4d pack: 96 px RootSIFT) is refused, naming the difference.
    res = runner.invoke(mapbuild_app, ["vocab", str(pix4d[0]), "--from", str(voc), "--overwrite"])
    assert res.exit_code == 2 and "input_hw" in res.output


def test_runtime_refuses_other_extractor(brighton_pack: Path) -> None:
    other = RootSiftExtractor(ExtractorConf(sift_step=4))
    with pytest.raises(ExtractorMismatchError, match="stride"):
        Retriever.from_pack(brighton_pack, extractor=other)


def test_foundloc_query_on_real_brighton_photos(brighton_pack: Path, shared_data: Path, tmp_path: Path) -> None:
    root = shared_data / "brighton_beach"
    cam_yaml = tmp_path / "sensor.yaml"
    PinholeRadTan(1600, 900, FC300S_FU, FC300S_FU, 799.5, 449.5).write_yaml(cam_yaml)
    pack = MapPack.open(brighton_pack)
    t = pack.tiles
    rows = list(csv.DictReader((root / "photos.csv").open()))
    top1, chance = [], []
    lines = []
    for row in rows:
        res = runner.invoke(
            foundloc_app,
            [
                "query",
                "--pack",
                str(brighton_pack),
                str(root / "images" / row["filename"]),
                "--heading",
                row["gimbal_yaw"],
                "--agl",
                row["dji_rel_alt_m"],
                "--camera",
                str(cam_yaml),
                "-k",
                "5",
            ],
        )
        assert res.exit_code == 0, res.output
        out = json.loads(res.output)
        assert len(out["results"]) == 5 and out["rescaled"] and out["heading_given"]
        e, n = pack.from_lonlat(float(row["lon"]), float(row["lat"]))
        best = out["results"][0]
        top1.append(float(np.hypot(best["easting"] - e, best["northing"] - n)))
        chance.append(float(np.mean(np.hypot(t.easting - e, t.northing - n))))
        lines.append(
            f"{row['filename']} top1 tile {best['tile_id']:>2} {top1[-1]:5.1f} m (random tile {chance[-1]:5.1f} m)"
        )
    print("\nbrighton foundloc query, top-1 tile centre to photo GPS:\n" + "\n".join(lines))
    print(f"median top-1 {np.median(top1):.1f} m, median random {np.median(chance):.1f} m")
    # Retrieval must beat chance clearly on real photos of another date than the orthophoto.
    assert np.median(top1) < 0.6 * np.median(chance)
    # no heading: the command tries rotations and still answers
    res = runner.invoke(
        foundloc_app, ["query", "--pack", str(brighton_pack), str(root / "images" / rows[0]["filename"])]
    )
    assert res.exit_code == 0 and not json.loads(res.output)["heading_given"]
    bad = runner.invoke(
        foundloc_app, ["query", "--pack", str(brighton_pack), str(root / "images" / rows[0]["filename"]), "--agl", "40"]
    )
    assert bad.exit_code == 2 and "--camera" in bad.output


def test_eval_vpr_cli(brighton_pack: Path, shared_data: Path, tmp_path: Path) -> None:
    root = shared_data / "brighton_beach"
    cam_yaml = tmp_path / "sensor.yaml"
    PinholeRadTan(1600, 900, FC300S_FU, FC300S_FU, 799.5, 449.5).write_yaml(cam_yaml)
    q = tmp_path / "queries.csv"
    with q.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["image", "lat", "lon", "heading", "agl"])
        for row in list(csv.DictReader((root / "photos.csv").open()))[::3]:
            w.writerow(
                [root / "images" / row["filename"], row["lat"], row["lon"], row["gimbal_yaw"], row["dji_rel_alt_m"]]
            )
    res = runner.invoke(mapbuild_app, ["eval-vpr", str(brighton_pack), str(q), "--camera", str(cam_yaml), "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert out["n_queries"] == 6 and out["threshold_m"] == 10.0
    assert 0.0 <= out["R@1"] <= out["R@5"] <= out["R@10"] <= 1.0 and out["R@10"] > 0


def test_stage_commands_with_pca_and_hnsw(brighton_ortho: Path, tmp_path: Path) -> None:
    import faiss

    out = tmp_path / "staged.fpack"
    steps = [
        ["tile", str(brighton_ortho), "--out", str(out), "--stride", "30", "--footprint", "40", "--tile-px", "64"],
        ["vocab", str(out), "--clusters", "16", "--extra", str(brighton_ortho.parent / "images" / "DJI_0018.JPG")],
        ["describe", str(out), "--index", "hnsw", "--pca", "6"],
    ]
    for args in steps:
        res = runner.invoke(mapbuild_app, args)
        assert res.exit_code == 0, res.output
    pack = MapPack.open(out)
    assert "+extra:" in pack.stages["vocab"]["request"]["source"]
    assert pack.has_blob("vpr/index.faiss") and pack.load("vpr/descriptors").shape[1] <= 6
    r = Retriever.from_pack(out)
    assert isinstance(r.index, faiss.IndexHNSW) and r.pca is not None
    hits = [r.retrieve(pack.tile_image(i), k=1)[0][0] == i for i in range(pack.n_tiles)]
    assert all(hits)
    res = runner.invoke(mapbuild_app, ["describe", str(out)])  # the pack's own settings: nothing to redo
    assert res.exit_code == 0 and "describe: up to date" in res.output and "index: up to date" in res.output
    res = runner.invoke(mapbuild_app, ["describe", str(tmp_path / "absent.fpack")])
    assert res.exit_code == 2


def test_a_large_exact_index_holds_float16_and_finds_the_same(brighton_pack: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """Over the float32 limit the exact index holds the (float16-stored) descriptors in float16: half the memory,
    the same ranking and the same cosines to float32 rounding."""
    import faiss

    from runtime.vpr import index as vindex

    small = Retriever.from_pack(brighton_pack)
    monkeypatch.setattr(vindex, "EXACT_F32_BYTES", 0)
    half = Retriever.from_pack(brighton_pack)
    assert isinstance(half.index, faiss.IndexScalarQuantizer) and isinstance(small.index, faiss.IndexFlatIP)
    n, d = small.index.ntotal, small.index.d
    assert vindex.exact_index_bytes(n, d) == n * d * 2
    q = np.asarray(MapPack.open(brighton_pack).load("vpr/descriptors")[:3], np.float32)
    q += np.random.default_rng(0).normal(0, 0.01, q.shape).astype(np.float32)
    (ia, sa), (ib, sb) = small.search(q, n), half.search(q, n)
    for row in range(len(q)):  # every tile's cosine alike (order-free: near-ties may swap between kernels)
        a = dict(zip(ia[row].tolist(), sa[row].tolist(), strict=True))
        b = dict(zip(ib[row].tolist(), sb[row].tolist(), strict=True))
        assert a.keys() == b.keys() and all(abs(a[i] - b[i]) < 1e-5 for i in a)
        assert ia[row, 0] == ib[row, 0] == row  # the tile itself, far ahead of the rest


def test_a_pack_over_the_memory_budget_is_refused_naming_the_option(brighton_pack: Path) -> None:
    from runtime.errors import ConfigError

    with pytest.raises(ConfigError) as err:
        Retriever.from_pack(brighton_pack, memory_mb=1.0)
    assert err.value.option == "vpr.memory_mb" and "MB" in str(err.value)
    assert Retriever.from_pack(brighton_pack, memory_mb=2048.0).index.ntotal > 0
