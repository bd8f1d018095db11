"""``foundloc eval OUT --flight FLIGHT``: absolute error of a run against the flight's ``gnss0`` truth.

No alignment is applied (the output is in the world frame). Prints mean/SD/RMSE/median/max, time to first
fix and fraction aligned; writes ``OUT/eval.json``, ``OUT/trajectory.png`` and ``OUT/error.png``.
``--many`` takes several run folders (each run.json names its flight) and writes a box plot.

A run that never got a fix has no ATE: its table cells read ``n/a``, a line under the table says so (with
the dead-reckoning error over all rows), ``eval.json`` has ``"fixed": false`` and nulls. That is a result,
not an error: the exit status is 0 (2 only for bad arguments or unreadable run outputs).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from runtime.cli_common import error_boundary
from runtime.errors import ConfigError, FlightFormatError
from runtime.eval.metrics import Evaluation, evaluate
from runtime.extras import require
from runtime.output import RUN_JSON, TRAJECTORY_CSV, read_trajectory


@dataclass(frozen=True)
class RunEval:
    out: Path
    flight: Path
    evaluation: Evaluation
    truth_source: str


def truth_in_pack(flight_path: Path, pack: Any) -> tuple[np.ndarray, np.ndarray, str]:
    """Truth timestamps and (easting, northing) in the pack CRS: ``gnss_cam0`` when present (the same
    truth at camera rate), else ``gnss0``."""
    from runtime.flight import Flight

    fl = Flight.open(flight_path)
    g, name = (fl.gnss_cam, "gnss_cam0") if fl.gnss_cam is not None else (fl.gnss, "gnss0")
    if g is None or len(g.t_ns) == 0:
        from runtime.flight.format import GNSS_COLUMNS

        why = "; ".join(n for n in fl.notes if "gnss" in n)
        raise FlightFormatError(flight_path, "no gnss0 ground truth to score against" + (f" ({why})" if why else ""),
                                hint=f"eval needs mav0/gnss0/data.csv with columns {list(GNSS_COLUMNS)}")
    e, n = pack.from_lonlat(g.longitude, g.latitude)
    return np.asarray(g.t_ns, np.int64), np.stack([np.asarray(e), np.asarray(n)], axis=1), name


def evaluate_run(out: Path, flight: Path | None = None, pack_path: Path | None = None, plots: bool = True) -> RunEval:
    from runtime.pack import MapPack

    doc = _run_doc(out)
    flight = flight or Path(doc.get("flight", {}).get("path", ""))
    if not flight or not Path(flight).is_dir():
        raise ConfigError("--flight", f"{out}: flight folder {flight!s} not found", hint="pass --flight FLIGHT")
    pack_path = pack_path or Path(doc.get("pack", {}).get("path", ""))
    pack = MapPack.open(pack_path, verify=False)
    traj = read_trajectory(out / TRAJECTORY_CSV)
    if len(traj.t_ns) == 0:
        raise FlightFormatError(out / TRAJECTORY_CSV, "no rows to evaluate")
    t_truth, en_truth, src = truth_in_pack(flight, pack)
    ev = evaluate(traj.t_ns, traj.en, traj.status, t_truth, en_truth, traj.std)
    res = {"run": str(out), "flight": str(flight), "truth": src, "method": doc.get("config", {}).get("baseline"),
           "fixed": ev.ate.n > 0, **ev.to_dict()}
    (out / "eval.json").write_text(json.dumps(_finite(res), indent=2) + "\n", encoding="utf-8")
    if plots:
        from runtime.eval.plots import plot_error, plot_trajectory

        img, (a, _b, c, _d, e, f) = pack.preview()
        extent = (c, c + a * img.shape[1], f + e * img.shape[0], f)
        plot_trajectory(out / "trajectory.png", traj.en, traj.status, en_truth, img, extent,
                        title=f"{flight.name}: mean ATE {_num(ev.ate.mean, '.1f', ' m')}")
        plot_error(out / "error.png", (traj.t_ns - traj.t_ns[0]) * 1e-9, ev.errors, traj.status,
                   title=f"{flight.name}: absolute error")
    return RunEval(out, flight, ev, src)


def _finite(o: Any) -> Any:
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, float) and not np.isfinite(o):
        return None
    return o


def _run_doc(out: Path) -> dict[str, Any]:
    p = out / RUN_JSON
    if not p.is_file():
        raise FlightFormatError(p, "not a foundloc run output (no run.json)", hint="pass the --out of `foundloc run`")
    try:
        return dict(json.loads(p.read_text(encoding="utf-8")))
    except json.JSONDecodeError as exc:
        raise FlightFormatError(p, f"invalid JSON: {exc}") from None


def _num(x: float, fmt: str, unit: str = "") -> str:
    """A table cell: the number, or ``n/a`` when there is none (a never-fixed run has no ATE, not NaN)."""
    return f"{x:{fmt}}{unit}" if np.isfinite(x) else "n/a"


def table(rows: list[RunEval]) -> str:
    head = "| run | mean | SD | RMSE | median | max | first fix [s] | aligned |\n|---|---|---|---|---|---|---|---|"
    lines = [head]
    for r in rows:
        a = r.evaluation.ate
        cells = [_num(v, ".2f") for v in (a.mean, a.sd, a.rmse, a.median, a.max)]
        lines.append(f"| {r.out.name} | {' | '.join(cells)} | {_num(r.evaluation.time_to_first_fix_s, '.1f')} | "
                     f"{100 * r.evaluation.fraction_aligned:.0f} % |")
    for r in rows:
        if r.evaluation.ate.n == 0:
            al = r.evaluation.ate_all
            lines.append(f"{r.out.name}: never fixed (no aligned row in {r.evaluation.duration_s:.1f} s), so no ATE; "
                         f"dead-reckoning error over all rows: mean {_num(al.mean, '.1f', ' m')}, "
                         f"max {_num(al.max, '.1f', ' m')}")
    return "\n".join(lines)


@error_boundary
def command(
    outs: Annotated[list[Path], typer.Argument(help="Run output folder(s) of `foundloc run`.")],
    flight: Annotated[Path | None, typer.Option("--flight", help="Flight with gnss0 truth (default: run.json's).")] = (
        None
    ),
    pack: Annotated[Path | None, typer.Option("--pack", help="Map pack (default: run.json's).")] = None,
    many: Annotated[bool, typer.Option("--many", help="Several runs: also write a box plot.")] = False,
    box: Annotated[Path | None, typer.Option("--box", help="Box plot path (with --many).")] = None,
    plots: Annotated[bool, typer.Option("--plots/--no-plots", help="Write the PNG plots.")] = True,
) -> None:
    """Score run(s) against ground truth: ATE stats, time to first fix, fraction aligned, plots."""
    if len(outs) > 1 and not many:
        raise ConfigError("OUT", f"{len(outs)} run folders given", hint="use --many to evaluate several runs")
    if many and flight is not None and len(outs) > 1:
        raise ConfigError("--flight", "with --many each run's flight comes from its run.json")
    if plots or many:  # before any work: the plots need the `plot` extra
        require("matplotlib", "plot", "foundloc eval's plots", hint="pass --no-plots (and no --many)")
    rows = [evaluate_run(o, flight, pack, plots) for o in outs]
    typer.echo(table(rows))
    if many:
        from runtime.eval.plots import plot_box

        path = box or outs[0].parent / "box.png"
        plot_box(path, {r.out.name: r.evaluation.errors[_fixed(r)] for r in rows}, title="absolute error per run")
        typer.echo(f"box plot: {path}")


def _fixed(r: RunEval) -> np.ndarray:
    e = r.evaluation.errors
    n = r.evaluation.ate.n
    return np.arange(len(e) - n, len(e))
