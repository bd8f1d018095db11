"""Output writers, trajectory/retrieval readers, metrics and plots."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from runtime.errors import FlightFormatError
from runtime.eval.metrics import error_stats, evaluate, interpolate_truth
from runtime.eval.plots import plot_box, plot_error, plot_trajectory
from runtime.output import (
    TrajectoryRow,
    TrajectoryWriter,
    read_retrievals,
    read_trajectory,
    write_retrievals,
    write_run_json,
)
from runtime.types import FixStatus


def test_error_stats_values() -> None:
    s = error_stats(np.array([3.0, 4.0, 5.0, np.nan]))
    assert (s.mean, s.median, s.max, s.n) == (4.0, 4.0, 5.0, 3)
    assert s.rmse == pytest.approx(math.sqrt(50 / 3))
    assert s.sd == pytest.approx(math.sqrt(2 / 3))


def test_evaluate_counts_from_first_fix() -> None:
    t = np.arange(10, dtype=np.int64) * 1_000_000_000
    truth = np.stack([np.arange(10.0) * 10, np.zeros(10)], 1)
    est = truth + np.array([3.0, 4.0])
    est[:3] = 1e6  # before the fix: no position yet
    st = [FixStatus.DEAD_RECKONING] * 3 + [FixStatus.ALIGNED] * 5 + [FixStatus.LOST] * 2
    ev = evaluate(t, est, st, t, truth)
    assert ev.ate.mean == pytest.approx(5.0) and ev.ate.n == 7
    assert ev.time_to_first_fix_s == pytest.approx(3.0)
    assert ev.fraction_aligned == pytest.approx(0.5)
    assert ev.ate_all.max > 1e5


def test_interpolate_truth_linear_and_nan_outside() -> None:
    tt = np.array([0, 10], np.int64)
    out = interpolate_truth(np.array([-1, 5, 11], np.int64), tt, np.array([[0.0, 0.0], [10.0, 20.0]]))
    assert np.allclose(out[1], [5.0, 10.0]) and np.isnan(out[0]).all() and np.isnan(out[2]).all()


def test_trajectory_roundtrip_and_partial_last_line(tmp_path: Path) -> None:
    with TrajectoryWriter(tmp_path) as w:
        for i in range(5):
            w.write(TrajectoryRow(i * 10, 46.0 + i * 1e-5, 7.0, 1000.0 + i, 2000.0, 3.0, 4.0,
                                  FixStatus.ALIGNED if i else FixStatus.DEAD_RECKONING, z=80.0))
    text = (tmp_path / "trajectory.csv").read_text()
    assert text.splitlines()[0] == "timestamp_ns,latitude,longitude,easting,northing,std_e,std_n,status,hpl_m"
    (tmp_path / "trajectory.csv").write_text(text + "50,46.0,7.0,100")  # a killed writer's partial line
    tr = read_trajectory(tmp_path / "trajectory.csv")
    assert len(tr.t_ns) == 5 and tr.status[0] is FixStatus.DEAD_RECKONING and tr.en[4, 0] == 1004.0
    tum = (tmp_path / "trajectory.tum").read_text().splitlines()
    assert len(tum) == 6 and tum[2].split()[:4] == ["0.000000010", "1001.0000", "2000.0000", "80.0000"]
    bad = tmp_path / "bad.csv"
    bad.write_text("timestamp_ns,latitude,longitude,easting,northing,std_e,std_n,status\n1,2,3\n4,5,6,7,8,9,1,x\n")
    with pytest.raises(FlightFormatError, match="bad.csv:2"):
        read_trajectory(bad)


def test_trajectory_with_and_without_protection_level(tmp_path: Path) -> None:
    with TrajectoryWriter(tmp_path) as w:
        for i, hpl in enumerate((None, 12.25, None, 30.5)):
            w.write(TrajectoryRow(1_700_041_000_000_000_000 + i * 10, 46.0, 7.0 + i * 1e-5, 1000.0 + i, 2000.0, 3.0,
                                  4.0, FixStatus.ALIGNED, hpl_m=hpl))
    lines = (tmp_path / "trajectory.csv").read_text().splitlines()
    assert lines[0].endswith(",status,hpl_m") and lines[1].endswith(",aligned,") and lines[2].endswith(",12.250")
    new = read_trajectory(tmp_path / "trajectory.csv")
    assert np.isnan(new.hpl_m[[0, 2]]).all() and new.hpl_m[[1, 3]].tolist() == [12.25, 30.5]
    # a file of an older run: no hpl_m column at all, the other columns unchanged
    old = tmp_path / "old.csv"
    old.write_text("\n".join(",".join(line.split(",")[:8]) for line in lines) + "\n")
    tr = read_trajectory(old)
    assert tr.t_ns.tolist() == new.t_ns.tolist() and np.array_equal(tr.en, new.en) and np.array_equal(tr.lon, new.lon)
    assert tr.status == new.status and len(tr.hpl_m) == 4 and np.isnan(tr.hpl_m).all()
    # columns after the known ones (a later optional addition) are ignored; CRLF is accepted
    ext = tmp_path / "ext.csv"
    ext.write_text("\r\n".join(line + ",x" for line in lines) + "\r\n")
    assert read_trajectory(ext).hpl_m[1] == 12.25 and len(read_trajectory(ext).t_ns) == 4


def test_trajectory_cut_inside_the_last_column_is_dropped(tmp_path: Path) -> None:
    """A killed writer's last line can end inside ``hpl_m`` and still parse (``12.250`` cut to ``12``): without
    its newline it is not a row."""
    with TrajectoryWriter(tmp_path) as w:
        for i in range(3):
            w.write(TrajectoryRow(i * 10, 46.0, 7.0, 1000.0, 2000.0, 3.0, 4.0, FixStatus.ALIGNED, hpl_m=12.25))
    path = tmp_path / "trajectory.csv"
    path.write_text(path.read_text()[: -len("250\n")])
    tr = read_trajectory(path)
    assert tr.t_ns.tolist() == [0, 10] and tr.hpl_m.tolist() == [12.25, 12.25]
    path.write_text(path.read_text() + "250\n")  # the same line complete
    assert read_trajectory(path).hpl_m.tolist() == [12.25] * 3


def test_run_json_atomic(tmp_path: Path) -> None:
    write_run_json(tmp_path, {"a": np.float64(1.5), "b": float("inf"), "c": np.arange(3)})
    assert json.loads((tmp_path / "run.json").read_text()) == {"a": 1.5, "b": None, "c": [0, 1, 2]}


def test_retrievals_both_forms(tmp_path: Path) -> None:
    p = tmp_path / "r.csv"
    write_retrievals(p, [(20, np.array([5, 3]), np.array([0.9, 0.8])), (10, np.array([1]), np.array([0.5]))])
    r = read_retrievals(p)
    assert [x.t_ns for x in r] == [10, 20] and r[1].tile_ids.tolist() == [5, 3]
    q = tmp_path / "q.csv"
    q.write_text("timestamp_ns,rank,latitude,longitude,score\r\n7,1,46.1,7.1,0.2\r\n7,0,46.0,7.0,0.3\r\n")
    r2 = read_retrievals(q)
    assert r2[0].tile_ids is None and r2[0].latlon.tolist() == [[46.0, 7.0], [46.1, 7.1]]
    bad = tmp_path / "b.csv"
    bad.write_text("timestamp_ns,rank,tile_id,score\n1,0,notanint,0.3\n")
    with pytest.raises(FlightFormatError, match="b.csv:2"):
        read_retrievals(bad)
    bad.write_text("t,r,x\n")
    with pytest.raises(FlightFormatError, match="header"):
        read_retrievals(bad)


def test_plots_write_pngs(tmp_path: Path) -> None:
    t = np.linspace(0, 10, 50)
    truth = np.stack([t * 5, np.sin(t) * 20], 1)
    st = [FixStatus.DEAD_RECKONING] * 10 + [FixStatus.ALIGNED] * 35 + [FixStatus.LOST] * 5
    img = np.zeros((20, 30, 3), np.uint8)
    for f in (
        plot_trajectory(tmp_path / "a.png", truth + 2, st, truth, img, (0, 60, -30, 30)),
        plot_error(tmp_path / "b.png", t, np.abs(np.sin(t)) * 5, st),
        plot_box(tmp_path / "c.png", {"run1": np.arange(5.0), "run2": np.arange(3.0)}),
    ):
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f.stat().st_size > 2000


def test_cli_errors_name_the_option_or_file(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from runtime.cli import app

    r = CliRunner().invoke(app, ["run", "--pack", str(tmp_path), "--flight", str(tmp_path), "--out",
                                 str(tmp_path / "o"), "--speed", "0"])
    assert r.exit_code == 2 and "--speed" in r.output
    r = CliRunner().invoke(app, ["run", "--pack", str(tmp_path / "none.fpack"), "--flight", str(tmp_path),
                                 "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "none.fpack" in r.output
    r = CliRunner().invoke(app, ["eval", str(tmp_path)])
    assert r.exit_code == 2 and "run.json" in r.output
    r = CliRunner().invoke(app, ["eval", str(tmp_path), str(tmp_path)])
    assert r.exit_code == 2 and "--many" in r.output
