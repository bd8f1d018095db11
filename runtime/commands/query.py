"""``foundloc query --pack PACK IMAGE...``: the top-k map tiles for camera images, as JSON on stdout
(the query itself: :mod:`runtime.vpr.query`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from runtime.cli_common import OnnxOpt, PackOpt, error_boundary
from runtime.errors import ConfigError
from runtime.features.base import Precision

if TYPE_CHECKING:
    from runtime.vpr.retrieval import Retriever

# fields named by library errors -> this command's options
OPTIONS = {
    "k": "-k",
    "agl": "--agl",
    "heading": "--heading",
    "image": "IMAGE",
    "precision": "--precision",
    "onnx_model": "--onnx",
    "camera": "--camera",
    "roll": "--roll",
    "pitch": "--pitch",
}

# the convention is the library's (runtime.vpr.query.ATTITUDE_CONVENTION); the help says it in short
_TILT = "the camera is then taken as fixed to the body (sensor.yaml T_BS); needs --heading, --agl, --camera"
RollOpt = Annotated[
    float | None,
    typer.Option("--roll", help=f"Body roll, deg, aerospace: > 0 right side down (autopilot log); {_TILT}."),
]
PitchOpt = Annotated[
    float | None,
    typer.Option("--pitch", help=f"Body pitch, deg, aerospace: > 0 nose up (autopilot log); {_TILT}."),
]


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
    roll: float | None = None,
    pitch: float | None = None,
) -> dict[str, Any]:
    """The command's JSON answer (library errors renamed to its options)."""
    from runtime.camera import PinholeRadTan
    from runtime.vpr import query as vq

    with ConfigError.renamed(OPTIONS):
        vq.check_query(k=k, heading_deg=heading, agl_m=agl, has_camera=camera is not None,
                       roll_deg=roll, pitch_deg=pitch)  # before the pack opens
        cam = PinholeRadTan.from_yaml(camera) if camera is not None else None
        r = retriever or vq.open_retriever(pack, precision=precision, onnx_model=onnx)
        res = vq.query_image(r, vq.read_rgb(image), heading_deg=heading, agl_m=agl, camera=cam, k=k,
                             roll_deg=roll, pitch_deg=pitch)
        return vq.answer(r, res, image=image, pack=pack, heading_given=heading is not None,
                         roll_deg=roll, pitch_deg=pitch)


@error_boundary
def query(
    image: Annotated[list[Path], typer.Argument(
        help="Camera image (nadir-looking, or tilted by --roll/--pitch); several share the options and one "
             "loaded pack.")],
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
    roll: RollOpt = None,
    pitch: PitchOpt = None,
) -> None:
    """Retrieve the map tiles that look most like IMAGE (top-k, best first) and print them as JSON.

    Several images: a JSON list of their answers, in order, from one loaded pack.

    With --heading, the VLAD shortlist is re-ranked by spatial verification against the pack's tile images
    (JSON: verified, verify_score, nadir_easting/northing). Without it, the heading is searched: on a map
    small enough to screen at once, the heading whose view best matches anywhere on the map is verified
    (JSON: heading_search).

    IMAGE is taken as nadir unless --roll/--pitch give the attitude it was taken at: the vehicle body's
    aerospace roll and pitch in degrees, as an autopilot logs them (PX4 vehicle_attitude, DJI
    FlightRollDegree/FlightPitchDegree; roll > 0 right side down, pitch > 0 nose up, after the heading:
    Z-Y-X), with the camera fixed to the body as its sensor.yaml T_BS says (default: nadir, image top
    forward). For a gimbal camera at gimbal pitch G (-90 = nadir) with the default mount, give the gimbal
    yaw as --heading, roll 0 and pitch 90 + G (a body-fixed nadir camera looks back when the nose goes
    down). The view is then centred on the point below the camera (JSON: attitude)."""
    retriever = None
    if len(image) > 1:  # one pack and model for all of them
        from runtime.vpr import query as vq

        with ConfigError.renamed(OPTIONS):
            retriever = vq.open_retriever(pack, precision=precision, onnx_model=onnx)
    answers = [run_query(pack, path, heading=heading, agl=agl, camera=camera, k=k, precision=precision, onnx=onnx,
                         roll=roll, pitch=pitch, retriever=retriever) for path in image]
    typer.echo(json.dumps(answers[0] if len(answers) == 1 else answers, indent=2))
