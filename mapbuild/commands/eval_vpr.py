"""``mapbuild eval-vpr PACK QUERIES.csv``: retrieval metrics of a pack on images with known positions
(columns and metrics: :mod:`mapbuild.evaluation`). Prints R@1, R@5, R@10 (ground-distance threshold,
default half the pack's stride), Top-3@5 and latency.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from runtime.cli_common import error_boundary
from runtime.errors import ConfigError

# fields named by library errors -> this command's arguments and options
OPTIONS = {"queries": "QUERIES", "image": "QUERIES", "agl": "QUERIES", "heading": "QUERIES", "camera": "--camera"}


@error_boundary
def eval_vpr(
    pack: Annotated[Path, typer.Argument(help="Map pack with descriptors.")],
    queries: Annotated[
        Path, typer.Argument(help="CSV: image, lat, lon[, heading, agl, roll_deg, pitch_deg (body attitude)].")
    ],
    camera: Annotated[Path | None, typer.Option("--camera", help="sensor.yaml for rows with agl.")] = None,
    threshold: Annotated[
        float | None, typer.Option("--threshold", help="Correct within this many metres [stride/2].")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the full result as JSON.")] = False,
) -> None:
    """Recall@1/5/10, Top-3@5 and per-query latency of the pack on images with known positions.

    Rows with roll_deg/pitch_deg (the body's aerospace roll and pitch, degrees, as `foundloc query --roll
    --pitch`) are orthorectified with that attitude; rows without them, as nadir."""
    from mapbuild.evaluation import evaluate

    with ConfigError.renamed(OPTIONS):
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
