"""One camera image against a map pack: open the pack's retriever (torch or an ONNX export of its extractor),
read the image, retrieve the top-k tiles and describe them as a JSON-ready answer.

Shared by ``foundloc query`` and ``mapbuild eval-vpr``. Errors name the field at fault (``k``, ``agl``,
``heading``, ``roll``, ``pitch``, ``image``, ``precision``, ``onnx_model``); the commands map them to their
options.

A photo is taken as nadir unless its attitude is given (:data:`ATTITUDE_CONVENTION`): a multirotor leans
into the wind with its camera fixed to the body, and a 15 deg lean at 70 m moves the frame's centre about
19 m from the point below the camera. With the attitude the photo is orthorectified as the localization
loop orthorectifies its keyframes (:func:`runtime.vpr.prepare.prepare_view` with ``R_world_cam``).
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
from runtime.vpr.prepare import R_world_cam_from_heading, ViewCentre
from runtime.vpr.retrieval import QueryResult, Retriever

U8 = NDArray[np.uint8]
F64 = NDArray[np.float64]

#: What ``roll``/``pitch`` mean (also in ``foundloc query``'s help and JSON answer).
ATTITUDE_CONVENTION = (
    "aerospace roll/pitch of the vehicle body in degrees, as an autopilot logs them (PX4 vehicle_attitude, "
    "DJI FlightRollDegree/FlightPitchDegree): roll > 0 right side down, pitch > 0 nose up, applied after the "
    "heading (Z-Y-X: heading, pitch, roll); the camera sits on the body as its sensor.yaml T_BS says "
    "(default: nadir, image top forward)"
)
MAX_TILT_DEG = 90.0  # at 90 deg the body is on its side and a body-fixed nadir camera sees the horizon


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


def check_query(
    *, k: int, heading_deg: float | None, agl_m: float | None, has_camera: bool,
    roll_deg: float | None = None, pitch_deg: float | None = None,
) -> None:
    """Refuse a query that cannot be answered (cheap: callers check before opening a pack)."""
    if k < 1:
        raise ConfigError("k", f"must be >= 1, got {k}")
    for name, v in (("agl", agl_m), ("heading", heading_deg), ("roll", roll_deg), ("pitch", pitch_deg)):
        if v is not None and not np.isfinite(v):
            raise ConfigError(name, f"must be a finite number, got {v}")
    if agl_m is not None and not has_camera:
        raise ConfigError(
            "agl",
            "rescaling to the tile footprint needs the camera intrinsics",
            hint="give the camera's sensor.yaml too (`camera`)",
        )
    _check_attitude(roll_deg, pitch_deg, heading_deg=heading_deg, agl_m=agl_m, has_camera=has_camera)


def _check_attitude(
    roll_deg: float | None, pitch_deg: float | None, *, heading_deg: float | None, agl_m: float | None,
    has_camera: bool,
) -> None:
    for name, v in (("roll", roll_deg), ("pitch", pitch_deg)):
        if v is not None and abs(v) >= MAX_TILT_DEG:
            raise ConfigError(name, f"must be within (-90, 90) degrees, got {v}")
    if roll_deg is None and pitch_deg is None:
        return
    name = "roll" if roll_deg is not None else "pitch"
    # The tilt's direction on the ground follows the heading; the ground geometry needs the lens and altitude.
    missing = [f"`{f}`" for f, ok in (("heading", heading_deg is not None), ("agl", agl_m is not None),
                                      ("camera", has_camera)) if not ok]
    if missing:
        raise ConfigError(
            name,
            f"orthorectifying a tilted photo needs the heading, the altitude above ground and the camera model; "
            f"missing: {', '.join(missing)}",
            hint="give them too, or leave out roll and pitch to take the photo as nadir",
        )


def attitude_R_world_cam(heading_deg: float, roll_deg: float, pitch_deg: float, camera: PinholeRadTan) -> F64:
    """``R_enu_cam`` of a camera mounted on a body with this heading and aerospace roll/pitch
    (:data:`ATTITUDE_CONVENTION`)."""
    # The body frame here is FLU (runtime.frames): aerospace roll (right side down) is +x, nose-up is -y.
    return R_world_cam_from_heading(
        heading_deg, camera, roll_rad=float(np.radians(roll_deg)), pitch_rad=-float(np.radians(pitch_deg))
    )


def query_image(
    retriever: Retriever,
    image: U8,
    *,
    heading_deg: float | None = None,
    agl_m: float | None = None,
    camera: PinholeRadTan | None = None,
    k: int = 10,
    roll_deg: float | None = None,
    pitch_deg: float | None = None,
) -> QueryResult:
    """The top-``k`` tiles for ``image``; ``agl_m`` (with ``camera``) rescales the view to the tile
    footprint, ``heading_deg`` rotates it north-up (else every heading the pack's preset tries). The image
    is nadir unless ``roll_deg``/``pitch_deg`` give the body's attitude (:data:`ATTITUDE_CONVENTION`; a
    missing one of the two is 0), which needs the heading, ``agl_m`` and ``camera``."""
    check_query(k=k, heading_deg=heading_deg, agl_m=agl_m, has_camera=camera is not None,
                roll_deg=roll_deg, pitch_deg=pitch_deg)
    R = None
    if (roll_deg is not None or pitch_deg is not None) and heading_deg is not None and camera is not None:
        R = attitude_R_world_cam(heading_deg, roll_deg or 0.0, pitch_deg or 0.0, camera)
    return retriever.query(image, camera=camera, heading_deg=heading_deg, agl_m=agl_m, R_world_cam=R, k=k,
                           centre=ViewCentre.NADIR)


def answer(
    retriever: Retriever, res: QueryResult, *, image: Path, pack: Path, heading_given: bool,
    roll_deg: float | None = None, pitch_deg: float | None = None,
) -> dict[str, Any]:
    """The JSON answer of ``foundloc query``: the query, the pack, and the ranked tiles with their positions.

    ``attitude`` is null for a photo taken as nadir, else the roll/pitch it was orthorectified with and
    their ``convention`` (:data:`ATTITUDE_CONVENTION`).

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
        "attitude": _attitude_record(roll_deg, pitch_deg),
        "rescaled": res.view.m_per_px is not None,
        "valid_fraction": round(res.view.valid_fraction, 4),
        "verified": v is not None,
        "heading_search": None if res.heading_found is None else {
            "heading_deg": res.heading_deg, "score": round(res.heading_found.score, 4),
            "runner_up": round(res.heading_found.runner_up, 4)},
        "seconds": {k2: round(val, 4) for k2, val in res.seconds.items()},
        "results": results,
    }


def _attitude_record(roll_deg: float | None, pitch_deg: float | None) -> dict[str, Any] | None:
    if roll_deg is None and pitch_deg is None:
        return None
    return {"roll_deg": float(roll_deg or 0.0), "pitch_deg": float(pitch_deg or 0.0),
            "convention": ATTITUDE_CONVENTION}


__all__ = [
    "ATTITUDE_CONVENTION",
    "answer",
    "attitude_R_world_cam",
    "check_query",
    "open_retriever",
    "query_image",
    "read_rgb",
]
