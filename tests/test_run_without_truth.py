"""``foundloc run`` never depends on ground truth: a flight whose ``state_groundtruth_estimate0`` (or ``gnss0``) is
missing, lacks columns or is malformed runs with a note in ``run.json``; only ``--baseline vio-ip`` (the truth's
initial pose) and ``foundloc eval`` (``gnss0``) need truth, and they name what they lack. Driven through the real
CLI on a small simulated flight (``reliability_helpers.build_world``)."""

from __future__ import annotations

import csv
import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml
from reliability_helpers import WORLD_CACHE, assert_clean_error, build_world, copy
from typer.testing import CliRunner

from runtime.cli import app as foundloc_app
from runtime.flight import Flight

runner = CliRunner()
GT = "mav0/state_groundtruth_estimate0"


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    if "w" not in WORLD_CACHE:
        WORLD_CACHE["w"] = build_world(tmp_path_factory.mktemp("relworld"))
    return WORLD_CACHE["w"]


def foundloc(*args: object) -> Any:
    return runner.invoke(foundloc_app, [str(a) for a in args])


def run(world: dict[str, Path], flight: Path, out: Path, *extra: str, frames: int = 12) -> Any:
    return foundloc("run", "--pack", world["pack"], "--flight", flight, "--out", out, "--max-frames", frames,
                    "--sync-vpr", "--quiet", *extra)


def keep_columns(csv_path: Path, keep: Callable[[str], bool]) -> list[str]:
    """Rewrite ``csv_path`` with only the columns whose header cell passes ``keep``; the dropped headers."""
    with open(csv_path, newline="") as fh:
        rows = list(csv.reader(fh))
    idx = [i for i, h in enumerate(rows[0]) if keep(h)]
    with open(csv_path, "w", newline="") as fh:
        csv.writer(fh).writerows([[r[i] for i in idx] for r in rows])
    return [h for i, h in enumerate(rows[0]) if i not in idx]


def notes(out: Path) -> list[str]:
    doc = json.loads((out / "run.json").read_text())
    assert doc["complete"] is True
    return list(doc["notes"])


def test_truth_without_bias_columns_is_a_note_and_vio_ip_still_runs(world: dict[str, Path], tmp_path: Path) -> None:
    flight = copy(world["flight"], tmp_path / "flight")
    dropped = keep_columns(flight / GT / "data.csv", lambda h: not h.startswith("b_"))
    assert len(dropped) == 6
    fl = Flight.open(flight)
    gt = fl.groundtruth
    assert gt is not None and gt.b_gyro is None and gt.b_accel is None and gt.v_enu is not None and len(gt) > 0
    out = tmp_path / "out"
    r = run(world, flight, out)
    assert r.exit_code == 0, r.output
    got = notes(out)
    assert any("b_w_RS_S_x" in n and "b_gyro" in n for n in got) and any("b_a_RS_S_x" in n for n in got), got
    # the VIO+IP baseline needs only the pose columns and the origin: it runs
    r = run(world, flight, tmp_path / "ip", "--baseline", "vio-ip", frames=40)
    assert r.exit_code == 0, r.output
    # a consumer that does need a bias says which columns
    with pytest.raises(Exception, match="b_a_RS_S_x"):
        gt.require("a bias check", "b_accel")


def test_truth_without_pose_columns_or_csv_runs_and_vio_ip_names_the_columns(world: dict[str, Path],
                                                                             tmp_path: Path) -> None:
    flight = copy(world["flight"], tmp_path / "flight")
    keep_columns(flight / GT / "data.csv", lambda h: not h.startswith(("p_", "b_")))
    assert Flight.open(flight).groundtruth is None
    out = tmp_path / "out"
    r = run(world, flight, out)
    assert r.exit_code == 0, r.output
    assert any("state_groundtruth_estimate0" in n and "p_RS_R_x" in n for n in notes(out))
    assert_clean_error(run(world, flight, tmp_path / "ip", "--baseline", "vio-ip"), "--baseline", "vio-ip",
                       "p_RS_R_x", "q_RS_w", "origin")
    # no data.csv at all, then no folder at all (a real flight): the run completes either way
    (flight / GT / "data.csv").unlink()
    r = run(world, flight, tmp_path / "out2")
    assert r.exit_code == 0, r.output
    assert any("data.csv" in n and "missing" in n for n in notes(tmp_path / "out2"))
    shutil.rmtree(flight / GT)
    r = run(world, flight, tmp_path / "out3")
    assert r.exit_code == 0, r.output
    assert_clean_error(run(world, flight, tmp_path / "ip2", "--baseline", "vio-ip"), "--baseline", "vio-ip",
                       "p_RS_R_x")


def test_truth_with_a_bad_origin_or_gnss_runs_and_the_consumers_say_what_they_lack(world: dict[str, Path],
                                                                                  tmp_path: Path) -> None:
    flight = copy(world["flight"], tmp_path / "flight")
    sy = flight / GT / "sensor.yaml"
    d = yaml.safe_load(sy.read_text())
    d["origin"] = {"latitude": 123.0, "longitude": 7.0}
    sy.write_text(yaml.safe_dump(d))
    gnss = flight / "mav0/gnss0/data.csv"
    gnss.write_text(gnss.read_text().replace("latitude", "lat", 1))
    shutil.rmtree(flight / "mav0/gnss_cam0")
    out = tmp_path / "out"
    r = run(world, flight, out)
    assert r.exit_code == 0, r.output
    got = notes(out)
    assert any("origin" in n for n in got) and any("gnss0" in n and "latitude" in n for n in got), got
    assert_clean_error(run(world, flight, tmp_path / "ip", "--baseline", "vio-ip", frames=40), "sensor.yaml", "origin")
    # eval scores against gnss0: it names what is wrong with it
    assert_clean_error(foundloc("eval", out, "--flight", flight, "--no-plots"), "gnss0", "latitude")


def test_no_calibration_and_no_optional_sensors_never_stop_a_run(world: dict[str, Path], tmp_path: Path) -> None:
    flight = copy(world["flight"], tmp_path / "flight")
    imu = flight / "mav0/imu0/sensor.yaml"
    d = yaml.safe_load(imu.read_text())
    d.pop("accelerometer_bias", None)
    imu.write_text(yaml.safe_dump(d))
    for folder in ("range0", "baro0", "heading0", "gnss0", "gnss_cam0", "state_groundtruth_estimate0"):
        shutil.rmtree(flight / "mav0" / folder)
    fl = Flight.open(flight)
    assert fl.range is None and fl.baro is None and fl.heading is None and fl.groundtruth is None
    out = tmp_path / "out"
    r = run(world, flight, out)
    assert r.exit_code == 0, r.output
    assert notes(out) == []  # nothing malformed: a flight with less is the normal case
