"""``foundloc query --pack PACK IMAGE``: the top-k map tiles for one camera image, as JSON on stdout."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import cv2
import numpy as np
import typer

from runtime.camera import PinholeRadTan
from runtime.cli_common import OnnxOpt, PackOpt, error_boundary
from runtime.errors import ConfigError
from runtime.features.extractor import Precision
from runtime.vpr.prepare import ViewCentre
from runtime.vpr.retrieval import Retriever


def read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ConfigError("IMAGE", f"{path}: not a readable image", hint="give a JPEG/PNG/TIFF file")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def run_query(
    pack: Path,
    image: Path,
    *,
    heading: float | None,
    agl: float | None,
    camera: Path | None,
    k: int,
    precision: Precision | None = None,
    retriever: Retriever | None = None,
    onnx: Path | None = None,
) -> dict[str, object]:
    if k < 1:
        raise ConfigError("-k", f"must be >= 1, got {k}")
    for opt, v in (("--agl", agl), ("--heading", heading)):
        if v is not None and not np.isfinite(v):
            raise ConfigError(opt, f"must be a finite number, got {v}")
    if agl is not None and camera is None:
        raise ConfigError(
            "--agl", "rescaling to the tile footprint needs the camera intrinsics", hint="pass --camera sensor.yaml too"
        )
    cam = PinholeRadTan.from_yaml(camera) if camera is not None else None
    if onnx is not None and precision is not None:
        raise ConfigError("--precision", "applies to the torch extractor, not to --onnx", hint="drop one of the two")
    if retriever is None and onnx is not None:
        from runtime.features.onnx_backend import open_for_pack
        from runtime.pack import MapPack

        opened = MapPack.open(pack)
        retriever = Retriever.from_pack(opened, extractor=open_for_pack(onnx, opened))
    r = retriever or Retriever.from_pack(pack, precision=precision)
    res = r.query(read_rgb(image), camera=cam, heading_deg=heading, agl_m=agl, k=k, centre=ViewCentre.NADIR)
    return {
        "image": str(image),
        "pack": str(pack),
        "pack_id": r.pack.pack_id,
        "crs_epsg": r.pack.crs.to_epsg(),
        "heading_deg": res.heading_deg,
        "heading_given": heading is not None,
        "rescaled": res.view.m_per_px is not None,
        "valid_fraction": round(res.view.valid_fraction, 4),
        "seconds": {k2: round(v, 4) for k2, v in res.seconds.items()},
        "results": [
            {
                "rank": i + 1,
                "tile_id": int(t),
                "score": float(s),
                "lat": float(ll[1]),
                "lon": float(ll[0]),
                "easting": float(en[0]),
                "northing": float(en[1]),
            }
            for i, (t, s, en, ll) in enumerate(zip(res.tile_ids, res.scores, res.en_map, res.lonlat, strict=True))
        ],
    }


@error_boundary
def query(
    image: Annotated[Path, typer.Argument(help="Camera image (nadir-looking).")],
    pack: PackOpt,
    heading: Annotated[
        float | None, typer.Option("--heading", help="Image-up direction, deg clockwise from north.")
    ] = None,
    agl: Annotated[float | None, typer.Option("--agl", help="Altitude above ground, metres (needs --camera).")] = None,
    camera: Annotated[
        Path | None, typer.Option("--camera", help="Camera sensor.yaml (intrinsics, distortion).")
    ] = None,
    k: Annotated[int, typer.Option("-k", help="Number of tiles to return.")] = 10,
    precision: Annotated[Precision | None, typer.Option("--precision", help="ViT arithmetic: fp32 or bf16.")] = None,
    onnx: OnnxOpt = None,
) -> None:
    """Retrieve the map tiles that look most like IMAGE (top-k, best first) and print them as JSON."""
    res = run_query(pack, image, heading=heading, agl=agl, camera=camera, k=k, precision=precision, onnx=onnx)
    typer.echo(json.dumps(res, indent=2))
