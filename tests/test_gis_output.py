"""``trajectory.geojson`` and ``trajectory.gpx`` (runtime.gis) checked against the ``trajectory.csv`` they are made
from: RFC 7946 structure, [lon, lat] order, segments cut where the status changes, GPX 1.1 element order, times."""

from __future__ import annotations

import csv
import itertools
import json
import math
import tempfile
import xml.etree.ElementTree as ET
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reliability_helpers import WORLD_CACHE, build_world
from typer.testing import CliRunner

from runtime.cli import app as foundloc_app
from runtime.gis import GPX_EXT_NS, GPX_NS, iso_utc, main, write_gis
from runtime.output import TrajectoryRow, TrajectoryWriter
from runtime.types import FixStatus

T0 = 1_700_041_000_000_000_000  # Unix ns, as the shared flights' clocks
EPOCH = datetime(1970, 1, 1, tzinfo=timezone.utc)
G = f"{{{GPX_NS}}}"
X = f"{{{GPX_EXT_NS}}}"

# GPX 1.1 (gpx.xsd): the child sequence of each type, and the children that may repeat
WPT_ORDER = ("ele", "time", "magvar", "geoidheight", "name", "cmt", "desc", "src", "link", "sym", "type", "fix",
             "sat", "hdop", "vdop", "pdop", "ageofdgpsdata", "dgpsid", "extensions")
TRK_ORDER = ("name", "cmt", "desc", "src", "link", "number", "type", "extensions", "trkseg")
GPX_ORDER = ("metadata", "wpt", "rte", "trk", "extensions")
TRKSEG_ORDER = ("trkpt", "extensions")
REPEATABLE = {"link", "wpt", "rte", "trk", "trkseg", "trkpt"}

rows_strategy = st.lists(
    st.tuples(st.sampled_from(list(FixStatus)), st.one_of(st.none(), st.floats(0.5, 500.0)),
              st.integers(1_000, 5_000_000_000), st.floats(-89.9, 89.9), st.floats(-179.9, 179.9)),
    min_size=1, max_size=40)


def _write_run(out: Path, rows: list[tuple[FixStatus, float | None, int, float, float]]) -> None:
    """A run folder's trajectory.csv written by the runtime's own writer."""
    t = T0
    with TrajectoryWriter(out) as w:
        for k, (status, hpl, dt, lat, lon) in enumerate(rows):
            t += dt
            w.write(TrajectoryRow(t, lat, lon, 1000.0 + k, 2000.0, 2.0 + k % 3, 3.0, status, hpl_m=hpl))


def _csv_rows(out: Path) -> list[dict[str, str]]:
    with open(out / "trajectory.csv", newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _opt(cell: str | None) -> float | None:
    return float(cell) if cell else None


def _strict_json(path: Path) -> Any:
    def no_constant(name: str) -> None:
        raise AssertionError(f"{path}: {name} is not JSON")

    return json.loads(path.read_text(encoding="utf-8"), parse_constant=no_constant)


def _check_order(elem: ET.Element, order: tuple[str, ...], ns: str = G) -> list[str]:
    """The children's local names, asserted to follow ``order`` (each at most once unless repeatable)."""
    names = []
    for child in elem:
        assert child.tag.startswith(ns), child.tag
        names.append(child.tag[len(ns):])
    idx = [order.index(n) for n in names]  # ValueError: an element the schema has no place for
    assert idx == sorted(idx), (elem.tag, names)
    assert all(a != b or names[k] in REPEATABLE for k, (a, b) in enumerate(itertools.pairwise(idx))), names
    return names


def _check_gpx_structure(root: ET.Element) -> None:
    assert root.tag == G + "gpx" and root.get("version") == "1.1" and root.get("creator")
    _check_order(root, GPX_ORDER)
    for trk in root.iter(G + "trk"):
        _check_order(trk, TRK_ORDER)
        for seg in trk.iter(G + "trkseg"):
            _check_order(seg, TRKSEG_ORDER)
            for pt in seg.iter(G + "trkpt"):
                _check_order(pt, WPT_ORDER)
                assert -90.0 <= float(pt.attrib["lat"]) <= 90.0 and -180.0 <= float(pt.attrib["lon"]) < 180.0
                assert pt.findtext(G + "fix") in ("none", "2d", "3d", "dgps", "pps")
                assert float(pt.findtext(G + "hdop") or "0") >= 0.0
                ext = pt.find(G + "extensions")
                assert ext is not None and all(c.tag.startswith(X) for c in ext)  # ##other: not GPX's namespace


def _parse_time(text: str | None) -> int:
    """Microseconds since the Unix epoch of a GPX ``<time>`` (UTC, ``Z``)."""
    assert text is not None and text.endswith("Z")
    t = datetime.strptime(text, "%Y-%m-%dT%H:%M:%S.%fZ").replace(tzinfo=timezone.utc)
    return (t - EPOCH) // timedelta(microseconds=1)


def _check_against_csv(out: Path) -> None:
    rows = _csv_rows(out)
    runs = [list(g) for _, g in itertools.groupby(rows, key=lambda r: r["status"])]

    doc = _strict_json(out / "trajectory.geojson")
    assert doc["type"] == "FeatureCollection" and "crs" not in doc  # RFC 7946: WGS84 only, no crs member
    feats = doc["features"]
    assert len(feats) == len(runs)
    for k, (f, run) in enumerate(zip(feats, runs, strict=True)):
        assert f["type"] == "Feature" and set(f) >= {"geometry", "properties"}
        g, p = f["geometry"], f["properties"]
        coords = g["coordinates"] if g["type"] == "LineString" else [g["coordinates"]]
        assert g["type"] == ("LineString" if len(run) > 1 else "Point")
        assert coords == [[float(r["longitude"]), float(r["latitude"])] for r in run]  # [lon, lat]
        assert p["segment"] == k and p["status"] == run[0]["status"] and p["n_points"] == len(run)
        assert p["timestamp_ns"] == [int(r["timestamp_ns"]) for r in run]
        assert (p["t_start_ns"], p["t_end_ns"]) == (int(run[0]["timestamp_ns"]), int(run[-1]["timestamp_ns"]))
        assert p["t_start"] == iso_utc(p["t_start_ns"]) and p["t_end"] == iso_utc(p["t_end_ns"])
        assert p["std_e"] == [float(r["std_e"]) for r in run] and p["std_n"] == [float(r["std_n"]) for r in run]
        assert p["hpl_m"] == [_opt(r.get("hpl_m")) for r in run]
    assert all(a["properties"]["status"] != b["properties"]["status"] for a, b in itertools.pairwise(feats))

    root = ET.parse(out / "trajectory.gpx").getroot()
    _check_gpx_structure(root)
    (trk,) = root.findall(G + "trk")
    segs = trk.findall(G + "trkseg")
    assert [s.findtext(f"{G}extensions/{X}status") for s in segs] == [run[0]["status"] for run in runs]
    pts = [pt for s in segs for pt in s.findall(G + "trkpt")]
    assert len(pts) == len(rows)
    times = [_parse_time(pt.findtext(G + "time")) for pt in pts]
    assert times == [int(r["timestamp_ns"]) // 1000 for r in rows]
    assert all(a < b for a, b in itertools.pairwise(times))
    for pt, r in zip(pts, rows, strict=True):
        assert (float(pt.attrib["lat"]), float(pt.attrib["lon"])) == (float(r["latitude"]), float(r["longitude"]))
        ext = pt.find(G + "extensions")
        assert ext is not None and ext.findtext(X + "status") == r["status"]
        assert float(ext.findtext(X + "std_e") or "nan") == float(r["std_e"])
        assert float(ext.findtext(X + "std_n") or "nan") == float(r["std_n"])
        assert _opt(ext.findtext(X + "hpl_m")) == _opt(r.get("hpl_m"))  # absent where the row has none
        assert pt.findtext(G + "fix") == ("2d" if r["status"] == "aligned" else "none")
        assert float(pt.findtext(G + "hdop") or "nan") == pytest.approx(
            math.hypot(float(r["std_e"]), float(r["std_n"])) / 5.0, abs=1e-3)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rows=rows_strategy)
def test_gis_files_match_the_csv(rows: list[tuple[FixStatus, float | None, int, float, float]]) -> None:
    with tempfile.TemporaryDirectory() as d:
        out = Path(d)
        _write_run(out, rows)
        assert write_gis(out) == (out / "trajectory.geojson", out / "trajectory.gpx")
        _check_against_csv(out)


def test_status_changes_cut_the_track() -> None:
    statuses = [FixStatus.DEAD_RECKONING] * 3 + [FixStatus.ALIGNED] * 4 + [FixStatus.LOST] + [FixStatus.ALIGNED] * 2
    with tempfile.TemporaryDirectory() as d:
        out = Path(d)
        _write_run(out, [(s, 9.0, 50_000_000, 46.0 + k * 1e-5, 7.0) for k, s in enumerate(statuses)])
        write_gis(out)
        _check_against_csv(out)
        feats = _strict_json(out / "trajectory.geojson")["features"]
        assert [(f["properties"]["status"], f["properties"]["n_points"]) for f in feats] == [
            ("dead_reckoning", 3), ("aligned", 4), ("lost", 1), ("aligned", 2)]
        assert feats[2]["geometry"] == {"type": "Point", "coordinates": [7.0, 46.0 + 7e-5]}
        assert feats[1]["geometry"]["coordinates"][0] == [7.0, 46.0 + 3e-5]  # longitude first


def test_times_are_utc_iso() -> None:
    assert iso_utc(T0) == "2023-11-15T09:36:40.000000Z"
    assert iso_utc(T0 + 123_456_789) == "2023-11-15T09:36:40.123456Z"  # to the microsecond, never rounded up
    assert iso_utc(12_000_000_000) == "1970-01-01T00:00:12.000000Z"  # a clock counting from boot


def test_old_csv_without_protection_level(tmp_path: Path) -> None:
    _write_run(tmp_path, [(FixStatus.ALIGNED, 4.0, 100_000_000, 46.0, 7.0 + k * 1e-5) for k in range(5)])
    lines = (tmp_path / "trajectory.csv").read_text().splitlines()
    (tmp_path / "trajectory.csv").write_text("".join(",".join(li.split(",")[:8]) + "\n" for li in lines))
    write_gis(tmp_path)
    _check_against_csv(tmp_path)
    assert _strict_json(tmp_path / "trajectory.geojson")["features"][0]["properties"]["hpl_m"] == [None] * 5
    assert not list(ET.parse(tmp_path / "trajectory.gpx").getroot().iter(X + "hpl_m"))


def test_empty_run_and_rows_without_position(tmp_path: Path) -> None:
    _write_run(tmp_path, [])
    write_gis(tmp_path)
    assert _strict_json(tmp_path / "trajectory.geojson") == {"type": "FeatureCollection", "features": []}
    root = ET.parse(tmp_path / "trajectory.gpx").getroot()
    _check_gpx_structure(root)
    assert len(root.findall(G + "trk")) == 1 and not list(root.iter(G + "trkpt"))
    # a row without a finite position (or std) is no vertex, and NaN never reaches the JSON
    _write_run(tmp_path, [(FixStatus.ALIGNED, None, 10**8, 46.0, 7.0), (FixStatus.ALIGNED, None, 10**8, math.nan, 7.0),
                          (FixStatus.ALIGNED, math.inf, 10**8, 46.1, 7.1)])
    write_gis(tmp_path)
    feats = _strict_json(tmp_path / "trajectory.geojson")["features"]
    assert feats[0]["geometry"]["coordinates"] == [[7.0, 46.0], [7.1, 46.1]] and feats[0]["properties"]["hpl_m"] == [
        None, None]
    assert len(list(ET.parse(tmp_path / "trajectory.gpx").getroot().iter(G + "trkpt"))) == 2


def test_command_line_makes_them_for_an_existing_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _write_run(tmp_path, [(FixStatus.LOST, None, 10**8, 46.0, 7.0), (FixStatus.LOST, 3.0, 10**8, 46.0, 7.0001)])
    main([str(tmp_path)])
    assert capsys.readouterr().out.split() == [str(tmp_path / "trajectory.geojson"), str(tmp_path / "trajectory.gpx")]
    _check_against_csv(tmp_path)
    with pytest.raises(SystemExit, match="trajectory.csv"):
        main([str(tmp_path / "nothing")])


@pytest.mark.slow
def test_foundloc_run_writes_them(tmp_path_factory: pytest.TempPathFactory) -> None:
    if "w" not in WORLD_CACHE:
        WORLD_CACHE["w"] = build_world(tmp_path_factory.mktemp("relworld"))
    world = WORLD_CACHE["w"]
    out = tmp_path_factory.mktemp("gisrun") / "run"
    res = CliRunner().invoke(foundloc_app, ["run", "--pack", str(world["pack"]), "--flight", str(world["flight"]),
                                            "--out", str(out), "--max-frames", "30", "--sync-vpr", "--quiet"])
    assert res.exit_code == 0, (res.output, res.exception)
    assert len(_csv_rows(out)) >= 30
    _check_against_csv(out)
