"""``mapbuild eval-vpr PACK QUERIES.csv``: retrieval metrics of a pack on images with known positions.

QUERIES.csv columns: ``image`` (path, relative to the CSV's folder allowed), ``lat``, ``lon`` and optionally
``heading`` (deg) and ``agl`` (m); ``--camera`` gives the intrinsics used with ``agl``.
Prints R@1, R@5, R@10 (ground-distance threshold, default half the pack's stride), Top-3@5 and latency.
"""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from runtime.camera import PinholeRadTan
from runtime.cli_common import error_boundary
from runtime.commands.query import read_rgb
from runtime.errors import ConfigError
from runtime.vpr.metrics import recall_at_n, selective_ordered_recall, top1_distance_m
from runtime.vpr.prepare import ViewCentre
from runtime.vpr.retrieval import Retriever


def _float(row: dict[str, str], key: str) -> float | None:
    v = (row.get(key) or "").strip()
    return float(v) if v else None


def evaluate(
    pack: Path, queries: Path, *, camera: Path | None = None, threshold_m: float | None = None, k: int = 10
) -> dict[str, Any]:
    if not queries.is_file():
        raise ConfigError("QUERIES", f"{queries} not found")
    with queries.open(newline="") as f:
        rows = list(csv.DictReader(f))
    need = {"image", "lat", "lon"}
    if not rows or not need <= set(rows[0]):
        raise ConfigError("QUERIES", f"{queries}: needs columns {sorted(need)} (and optionally heading, agl)")
    cam = PinholeRadTan.from_yaml(camera) if camera is not None else None
    r = Retriever.from_pack(pack)
    thr = threshold_m if threshold_m is not None else r.pack.grid.stride_m / 2.0
    t_en = r.pack.tiles.en if hasattr(r.pack.tiles, "en") else None
    retrieved, ids_all, truth, per = [], [], [], []
    for row in rows:
        img_path = Path(row["image"])
        if not img_path.is_absolute():
            img_path = queries.parent / img_path
        e, n = r.pack.from_lonlat(float(row["lon"]), float(row["lat"]))
        agl = _float(row, "agl")
        t0 = time.perf_counter()
        res = r.query(
            read_rgb(img_path),
            camera=cam if agl is not None else None,
            heading_deg=_float(row, "heading"),
            agl_m=agl,
            k=k,
            centre=ViewCentre.NADIR,
        )
        dt = time.perf_counter() - t0
        en = np.full((k, 2), np.inf)
        en[: len(res.en_map)] = res.en_map
        ids = np.full(k, -1, np.int64)
        ids[: len(res.tile_ids)] = res.tile_ids
        retrieved.append(en)
        ids_all.append(ids)
        truth.append([float(e), float(n)])
        per.append(
            {
                "image": row["image"],
                "top1_tile": int(ids[0]),
                "top1_dist_m": float(np.hypot(*(en[0] - truth[-1]))),
                "seconds": round(dt, 4),
            }
        )
    R = recall_at_n(np.array(retrieved), np.array(truth), [1, 5, 10], thr)
    tiles_en = np.asarray(t_en if t_en is not None else np.c_[r.pack.tiles.easting, r.pack.tiles.northing])
    top = selective_ordered_recall(np.array(ids_all), tiles_en, np.array(truth), k=3, n=5)
    d1 = top1_distance_m(np.array(retrieved), np.array(truth))
    return {
        "pack": str(pack),
        "n_queries": len(rows),
        "threshold_m": thr,
        "R@1": R[1],
        "R@5": R[5],
        "R@10": R[10],
        "Top-3@5": top,
        "median_top1_dist_m": float(np.median(d1)),
        "latency_s": {
            "mean": float(np.mean(np.asarray([p["seconds"] for p in per], np.float64))),
            "max": float(np.max([p["seconds"] for p in per])),
        },
        "queries": per,
    }


@error_boundary
def eval_vpr(
    pack: Annotated[Path, typer.Argument(help="Map pack with descriptors.")],
    queries: Annotated[Path, typer.Argument(help="CSV: image, lat, lon[, heading, agl].")],
    camera: Annotated[Path | None, typer.Option("--camera", help="sensor.yaml for rows with agl.")] = None,
    threshold: Annotated[
        float | None, typer.Option("--threshold", help="Correct within this many metres [stride/2].")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the full result as JSON.")] = False,
) -> None:
    """Recall@1/5/10, Top-3@5 and per-query latency of the pack on images with known positions."""
    res = evaluate(pack, queries, camera=camera, threshold_m=threshold)
    if as_json:
        typer.echo(json.dumps(res, indent=2))
        return
    typer.echo(f"{'image':<28} {'top1':>5} {'dist_m':>8} {'s':>7}")
    for q in res["queries"]:
        typer.echo(f"{q['image']:<28} {q['top1_tile']:>5} {q['top1_dist_m']:>8.1f} {q['seconds']:>7.3f}")
    typer.echo(
        f"R@1 {res['R@1']:.3f}  R@5 {res['R@5']:.3f}  R@10 {res['R@10']:.3f}  Top-3@5 {res['Top-3@5']:.3f}  "
        f"(threshold {res['threshold_m']:.1f} m, {res['n_queries']} queries, "
        f"mean {res['latency_s']['mean'] * 1e3:.0f} ms/query)"
    )
