"""Non-finite scalar sensor samples (a rangefinder's ``inf`` out of range, a baro's ``nan`` dropout): the real
reader on a real small flight folder leaves them out and says how many in the notes; IMU values stay strict."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from reliability_helpers import WORLD_CACHE, build_world, copy
from typer.testing import CliRunner

from runtime.camera import PinholeRadTan
from runtime.cli import app as foundloc_app
from runtime.errors import FlightFormatError
from runtime.flight import Flight, FlightWriter, ImuNoise
from runtime.output import read_trajectory
from runtime.sources.base import Stream
from runtime.sources.flight import FlightSource

T0 = 1_403_636_579_758_555_392


def _write_flight(root: Path, n_imu: int = 60) -> np.ndarray:
    """Camera (4 frames), IMU, range, baro and heading, all finite; returns the IMU timestamps."""
    rng = np.random.default_rng(0)
    t_imu = np.arange(n_imu, dtype=np.int64) * 5_000_000 + T0
    with FlightWriter(root) as w:
        w.write_camera(PinholeRadTan.from_hfov(40, 30, 100.0))
        for t in t_imu[::15][:4]:
            w.add_frame(int(t), rng.integers(0, 256, (30, 40, 3), dtype=np.uint8))
        w.write_imu(t_imu, rng.normal(0, 0.1, (n_imu, 3)), rng.normal(0, 1, (n_imu, 3)) + [0, 0, 9.81],
                    rate_hz=200.0, noise=ImuNoise(2.3e-5, 1e-6, 4.2e-4, 2e-5))
        w.write_range(t_imu[::5], rng.uniform(40, 60, len(t_imu[::5])))
        w.write_baro(t_imu[::4], rng.uniform(40, 60, len(t_imu[::4])))
        w.write_heading(t_imu[::10], rng.uniform(0, 360, len(t_imu[::10])))
    return t_imu


def _set_cells(path: Path, rows: dict[int, str], col: int = 1) -> None:
    """Replace column ``col`` of the given file lines (1-based, line 1 is the header)."""
    lines = path.read_text().splitlines()
    for ln, value in rows.items():
        cells = lines[ln - 1].split(",")
        cells[col] = value
        lines[ln - 1] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")


@pytest.fixture
def flight(tmp_path: Path) -> Path:
    root = tmp_path / "flight"
    _write_flight(root)
    return root


def test_range_inf_and_nan_rows_are_dropped_and_counted(flight: Path) -> None:
    p = flight / "mav0/range0/data.csv"
    before = Flight.open(flight).range
    assert before is not None and len(before) == 12
    _set_cells(p, {3: "inf", 6: "nan", 7: "-inf", 10: "NaN"})  # data rows 2, 5, 6, 9
    fl = Flight.open(flight)
    assert fl.range is not None and len(fl.range) == 8
    keep = np.ones(12, bool)
    keep[[1, 4, 5, 8]] = False
    np.testing.assert_array_equal(fl.range.t_ns, before.t_ns[keep])
    np.testing.assert_allclose(fl.range.values, before.values[keep])
    assert fl.range.t_ns.dtype == np.int64 and np.isfinite(fl.range.values).all()
    [note] = [n for n in fl.notes if "range0" in n]
    assert "4 of 12" in note and "not finite" in note
    assert fl.baro is not None and fl.heading is not None  # the other sensors are untouched
    assert not [n for n in fl.notes if "baro0" in n or "heading0" in n]


def test_all_inf_baro_is_the_sensor_absent(flight: Path) -> None:
    p = flight / "mav0/baro0/data.csv"
    n = len(p.read_text().splitlines()) - 1
    _set_cells(p, {ln: "inf" for ln in range(2, n + 2)})
    fl = Flight.open(flight)
    assert fl.baro is None
    [note] = [x for x in fl.notes if "baro0" in x]
    assert f"all {n} samples" in note and "no baro" in note
    assert fl.range is not None and len(fl.range) == 12
    src = FlightSource(fl, decode_images=False)
    assert Stream.BARO not in src.streams and Stream.RANGE in src.streams


def test_heading_nan_is_dropped(flight: Path) -> None:
    _set_cells(flight / "mav0/heading0/data.csv", {2: "nan"})
    fl = Flight.open(flight)
    assert fl.heading is not None and len(fl.heading) == 5
    assert any("heading0" in n and "1 of 6" in n for n in fl.notes)


def test_text_cell_is_still_a_format_error_naming_the_line(flight: Path) -> None:
    p = flight / "mav0/range0/data.csv"
    _set_cells(p, {3: "inf", 5: "far"})
    with pytest.raises(FlightFormatError, match="not a number") as ei:
        Flight.open(flight)
    assert ei.value.line == 5 and "range0" in ei.value.path


def test_timestamps_of_dropped_rows_are_still_checked(flight: Path) -> None:
    p = flight / "mav0/baro0/data.csv"
    lines = p.read_text().splitlines()
    lines[3] = lines[2].split(",")[0] + ",nan"  # the same timestamp as the row before, on a dropped row
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(FlightFormatError, match="does not increase") as ei:
        Flight.open(flight)
    assert ei.value.line == 4
    _set_cells(p, {4: "1.5e3"}, col=0)
    with pytest.raises(FlightFormatError, match="not an integer"):
        Flight.open(flight)


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_imu_non_finite_still_refused(flight: Path, value: str) -> None:
    _set_cells(flight / "mav0/imu0/data.csv", {6: value}, col=4)
    with pytest.raises(FlightFormatError, match="not finite") as ei:
        Flight.open(flight)
    assert ei.value.line == 6 and "imu0" in ei.value.path


# --- end to end: foundloc run on a small simulated flight ----------------------------------------------
@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    if "w" not in WORLD_CACHE:
        WORLD_CACHE["w"] = build_world(tmp_path_factory.mktemp("relworld"))
    return WORLD_CACHE["w"]


def test_run_with_inf_range_samples_notes_them(world: dict[str, Path], tmp_path: Path) -> None:
    fl = copy(world["flight"], tmp_path / "flight")
    p = fl / "mav0/range0/data.csv"
    n = len(p.read_text().splitlines()) - 1
    # 20 Hz range: a 20-sample out-of-range stretch over most of the 12 frames run (0.15 s to 1.1 s)
    _set_cells(p, {ln: "inf" for ln in range(5, 25)})
    out = tmp_path / "out"
    r = CliRunner().invoke(foundloc_app, ["run", "--pack", str(world["pack"]), "--flight", str(fl), "--out",
                                          str(out), "--max-frames", "12", "--sync-vpr", "--quiet"])
    assert r.exit_code == 0, r.output
    doc = json.loads((out / "run.json").read_text())
    assert any("range0" in x and f"20 of {n}" in x for x in doc["notes"]), doc["notes"]
    traj = read_trajectory(out / "trajectory.csv")
    assert len(traj.t_ns) == 12 and np.isfinite(traj.en).all()
