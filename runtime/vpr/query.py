"""One camera image against a map pack: open the pack's retriever (torch or an ONNX export of its extractor),
read the image, retrieve the top-k tiles and describe them as a JSON-ready answer.

Shared by ``foundloc query`` and ``mapbuild eval-vpr``. Errors name the field at fault (``k``, ``agl``,
``heading``, ``image``, ``precision``, ``onnx_model``); the commands map them to their options.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from runtime.camera import PinholeRadTan
from runtime.errors import ConfigError, ExtractorMismatchError
from runtime.features.base import Precision
from runtime.vpr.prepare import ViewCentre
from runtime.vpr.retrieval import QueryResult, Retriever

U8 = NDArray[np.uint8]


def read_rgb(path: Path) -> U8:
    """An image file (JPEG/PNG/TIFF) as HxWx3 uint8 RGB."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ConfigError("image", f"{path}: not a readable image", hint="give a JPEG/PNG/TIFF file")
    return np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), np.uint8)


def open_retriever(
    pack: str | Path, *, precision: Precision | None = None, onnx_model: str | Path | None = None
) -> Retriever:
    """The pack's retriever; ``precision`` tunes the pack's own torch extractor, ``onnx_model`` replaces it
    with that export (refused unless exported from the pack's extractor)."""
    if onnx_model is None:
        return Retriever.from_pack(pack, precision=precision)
    if precision is not None:
        raise ConfigError(
            "precision", "applies to the torch extractor, not to an ONNX model", hint="drop one of the two"
        )
    from runtime.features.onnx_backend import open_for_pack
    from runtime.pack import MapPack

    opened = MapPack.open(pack)
    try:
        extractor = open_for_pack(onnx_model, opened)
    except ExtractorMismatchError as exc:
        raise ConfigError("onnx_model", exc.message, hint=exc.hint) from None
    return Retriever.from_pack(opened, extractor=extractor)


def check_query(*, k: int, heading_deg: float | None, agl_m: float | None, has_camera: bool) -> None:
    """Refuse a query that cannot be answered (cheap: callers check before opening a pack)."""
    if k < 1:
        raise ConfigError("k", f"must be >= 1, got {k}")
    for name, v in (("agl", agl_m), ("heading", heading_deg)):
        if v is not None and not np.isfinite(v):
            raise ConfigError(name, f"must be a finite number, got {v}")
    if agl_m is not None and not has_camera:
        raise ConfigError(
            "agl",
            "rescaling to the tile footprint needs the camera intrinsics",
            hint="give the camera's sensor.yaml too (`camera`)",
        )


def query_image(
    retriever: Retriever,
    image: U8,
    *,
    heading_deg: float | None = None,
    agl_m: float | None = None,
    camera: PinholeRadTan | None = None,
    k: int = 10,
) -> QueryResult:
    """The top-``k`` tiles for a nadir ``image``; ``agl_m`` (with ``camera``) rescales the view to the tile
    footprint, ``heading_deg`` rotates it north-up (else every heading the pack's preset tries)."""
    check_query(k=k, heading_deg=heading_deg, agl_m=agl_m, has_camera=camera is not None)
    return retriever.query(image, camera=camera, heading_deg=heading_deg, agl_m=agl_m, k=k, centre=ViewCentre.NADIR)


def answer(retriever: Retriever, res: QueryResult, *, image: Path, pack: Path, heading_given: bool) -> dict[str, Any]:
    """The JSON answer of ``foundloc query``: the query, the pack, and the ranked tiles with their positions.

    ``score`` is the VLAD cosine; with spatial verification (``verified``: a known heading and a pack with its
    tile images) each result also has ``verify_score`` (its cell's correlation, :mod:`runtime.vpr.verify`)
    and ``nadir_easting``/``nadir_northing`` (where the correlation puts the point below the camera), and the
    ranks are those of the verified order."""
    v = res.verified
    results = []
    for i, (t, s, en, ll) in enumerate(zip(res.tile_ids, res.scores, res.en_map, res.lonlat, strict=True)):
        row: dict[str, Any] = {"rank": i + 1, "tile_id": int(t), "score": float(s), "lat": float(ll[1]),
                               "lon": float(ll[0]), "easting": float(en[0]), "northing": float(en[1])}
        if v is not None:
            row["verify_score"] = float(v.scores[i])
            finite = bool(np.isfinite(v.en_map[i]).all())
            row["nadir_easting"] = float(v.en_map[i, 0]) if finite else None
            row["nadir_northing"] = float(v.en_map[i, 1]) if finite else None
        results.append(row)
    return {
        "image": str(image),
        "pack": str(pack),
        "pack_id": retriever.pack.pack_id,
        "crs_epsg": retriever.pack.crs.to_epsg(),
        "heading_deg": res.heading_deg,
        "heading_given": heading_given,
        "rescaled": res.view.m_per_px is not None,
        "valid_fraction": round(res.view.valid_fraction, 4),
        "verified": v is not None,
        "seconds": {k2: round(val, 4) for k2, val in res.seconds.items()},
        "results": results,
    }


__all__ = ["answer", "check_query", "open_retriever", "query_image", "read_rgb"]
