"""Retrieval metrics of a map pack on images with known positions (``mapbuild eval-vpr``).

The queries CSV has columns ``image`` (path, relative to the CSV's folder allowed), ``lat``, ``lon`` and
optionally ``heading`` (deg) and ``agl`` (m); a camera's intrinsics are used for the rows with ``agl``.
Optional ``roll_deg`` and ``pitch_deg`` give a tilted photo's attitude (the body's aerospace roll/pitch,
:data:`runtime.vpr.query.ATTITUDE_CONVENTION`; such a row needs ``heading``, ``agl`` and the camera); rows
without them, or with both cells empty, are taken as nadir.
Metrics: R@1, R@5, R@10 within a ground-distance threshold, Top-3@5 (:mod:`runtime.vpr.metrics`) and latency.
"""

from __future__ import annotations

import contextlib
import csv
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from runtime.camera import PinholeRadTan
from runtime.errors import ConfigError
from runtime.vpr.metrics import recall_at_n, selective_ordered_recall, top1_distance_m
from runtime.vpr.query import ATTITUDE_CONVENTION, check_query, query_image, read_rgb
from runtime.vpr.retrieval import Retriever
from runtime.vpr.verify import VerifyConf


def _float(row: dict[str, str], key: str) -> float | None:
    v = (row.get(key) or "").strip()
    return float(v) if v else None


# the query's fields for a row's attitude -> the CSV's columns
ATTITUDE_COLUMNS = {"roll": "roll_deg", "pitch": "pitch_deg"}


def _angle(queries: Path, line: int, row: dict[str, str], column: str) -> float | None:
    try:
        return _float(row, column)
    except ValueError:
        raise ConfigError("queries", f"{queries}, line {line}: {column} {row[column]!r} is not a number") from None


def _row_args(queries: Path, line: int, row: dict[str, str], cam: PinholeRadTan | None, k: int) -> dict[str, Any]:
    """A row's query arguments, checked before the pack opens (a bad row fails at once, not mid-run)."""
    agl = _float(row, "agl")
    roll, pitch = (_angle(queries, line, row, c) for c in ATTITUDE_COLUMNS.values())
    tilted = roll is not None or pitch is not None
    a: dict[str, Any] = {"camera": cam if agl is not None or tilted else None, "heading_deg": _float(row, "heading"),
                         "agl_m": agl, "roll_deg": roll, "pitch_deg": pitch}
    with _row_attitude_errors(queries, line):
        check_query(k=k, heading_deg=a["heading_deg"], agl_m=agl, has_camera=a["camera"] is not None,
                    roll_deg=roll, pitch_deg=pitch)
    return a


@contextlib.contextmanager
def _row_attitude_errors(queries: Path, line: int) -> Iterator[None]:
    """A refused roll/pitch names the CSV's line and column (the other fields' errors stay as they were)."""
    try:
        yield
    except ConfigError as exc:
        column = ATTITUDE_COLUMNS.get(exc.option)
        if column is None:
            raise
        problem = exc.problem.replace("`heading`", "heading").replace("`agl`", "agl")
        raise ConfigError("queries", f"{queries}, line {line}: {column}: {problem}",
                          hint=exc.hint or f"{column}: {ATTITUDE_CONVENTION}") from None


def evaluate(
    pack: Path, queries: Path, *, camera: Path | None = None, threshold_m: float | None = None, k: int = 10,
    verify: VerifyConf | None = None,
) -> dict[str, Any]:
    """Recall@1/5/10, Top-3@5, median top-1 distance and per-query latency of ``pack`` on the images of
    the ``queries`` CSV; a retrieval is correct within ``threshold_m`` (default: half the pack's stride).
    ``verify`` configures the spatial verification of rows with a heading (default: the product's)."""
    if not queries.is_file():
        raise ConfigError("queries", f"{queries} not found")
    with queries.open(newline="") as f:
        rows = list(csv.DictReader(f))
    need = {"image", "lat", "lon"}
    if not rows or not need <= set(rows[0]):
        raise ConfigError("queries", f"{queries}: needs columns {sorted(need)} (and optionally heading, agl)")
    cam = PinholeRadTan.from_yaml(camera) if camera is not None else None
    args = [_row_args(queries, line, row, cam, k) for line, row in enumerate(rows, start=2)]  # line 1: header
    r = Retriever.from_pack(pack, verify=verify)
    thr = threshold_m if threshold_m is not None else r.pack.grid.stride_m / 2.0
    t_en = r.pack.tiles.en if hasattr(r.pack.tiles, "en") else None
    retrieved, ids_all, truth, per = [], [], [], []
    for line, row in enumerate(rows, start=2):
        img_path = Path(row["image"])
        if not img_path.is_absolute():
            img_path = queries.parent / img_path
        e, n = r.pack.from_lonlat(float(row["lon"]), float(row["lat"]))
        t0 = time.perf_counter()
        res = query_image(r, read_rgb(img_path), k=k, **args[line - 2])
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
    seconds = np.array([p["seconds"] for p in per], float)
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
            "mean": float(seconds.mean()),
            "max": float(seconds.max()),
        },
        "queries": per,
    }
