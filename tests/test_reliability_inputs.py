"""Bad input across every command, driven through the CLIs on real small files: each gets one line naming
the file/line/option and exit 2 (no traceback), or a documented degraded mode with finite outputs."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from reliability_helpers import WORLD_CACHE, assert_clean_error, build_world, copy
from typer.testing import CliRunner

from mapbuild.cli import app as mapbuild_app
from runtime.cli import app as foundloc_app
from runtime.flight import Flight
from runtime.output import read_trajectory

runner = CliRunner()


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    if "w" not in WORLD_CACHE:
        WORLD_CACHE["w"] = build_world(tmp_path_factory.mktemp("relworld"))
    return WORLD_CACHE["w"]


def foundloc(*args: object):
    return runner.invoke(foundloc_app, [str(a) for a in args])


def mapbuild(*args: object):
    return runner.invoke(mapbuild_app, [str(a) for a in args])


def run(world: dict[str, Path], flight: Path, out: Path, *extra: str, frames: int = 12):
    return foundloc("run", "--pack", world["pack"], "--flight", flight, "--out", out, "--max-frames", frames,
                    "--sync-vpr", "--quiet", *extra)


def assert_finite_outputs(out: Path) -> None:
    traj = read_trajectory(out / "trajectory.csv")
    assert len(traj.t_ns) > 0
    with open(out / "trajectory.csv", encoding="utf-8") as fh:
        for row in csv.DictReader(fh):
            for k, v in row.items():
                assert v.lower() not in ("nan", "inf", "-inf", ""), (k, row)
    assert "NaN" not in (out / "run.json").read_text() and "Infinity" not in (out / "run.json").read_text()


def corrupt_csv(path: Path, line: int, col: int, value: str) -> None:
    lines = path.read_text().splitlines()
    cells = lines[line - 1].split(",")
    cells[col] = value
    lines[line - 1] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")


# --- GeoTIFFs ------------------------------------------------------------------------------------------------
def test_corrupt_or_truncated_geotiff_every_mapbuild_command(world: dict[str, Path], tmp_path: Path) -> None:
    data = world["ortho"].read_bytes()
    trunc = tmp_path / "trunc.tif"
    trunc.write_bytes(data[: len(data) // 3])
    header_only = tmp_path / "header.tif"
    header_only.write_bytes(data[:200])
    noise = tmp_path / "noise.tif"
    noise.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    empty = tmp_path / "empty.tif"
    empty.write_bytes(b"")
    for bad in (trunc, header_only, noise, empty):
        out = tmp_path / f"{bad.stem}.fpack"
        assert_clean_error(mapbuild("tile", bad, "--out", out, "--stride", "40", "--tile-px", "32"), bad.name)
        assert not out.exists()
        assert_clean_error(mapbuild("build", bad, "--out", out, "--tile-preset", "quick"), bad.name)
        assert_clean_error(mapbuild("simulate", "--ortho", bad, "--out", tmp_path / "fl", "--duration", "2",
                                    "--no-images"), bad.name)


def test_bad_packs_for_validate_inspect_export(world: dict[str, Path], tmp_path: Path) -> None:
    not_pack = tmp_path / "x.fpack"
    not_pack.mkdir()
    pack = copy(world["pack"], tmp_path / "p.fpack")
    (pack / "manifest.json").write_text("{")
    for p, needle in ((tmp_path / "missing.fpack", "missing.fpack"), (not_pack, "x.fpack"), (pack, "not valid JSON")):
        assert_clean_error(mapbuild("validate", p), needle)
        assert_clean_error(mapbuild("inspect", p), needle)
        assert_clean_error(mapbuild("export", p, tmp_path / "a.tar"), needle)
    # a damaged chunk: validate names it, export refuses to ship it
    pack = copy(world["pack"], tmp_path / "q.fpack")
    chunk = sorted((pack / "arrays.zarr" / "vpr" / "descriptors").rglob("c/*/*"))[0]
    chunk.write_bytes(chunk.read_bytes()[:10])
    assert_clean_error(mapbuild("validate", pack), "vpr/descriptors")
    r = mapbuild("export", pack, tmp_path / "b.tar")
    assert_clean_error(r, "vpr/descriptors")


def test_pack_install_refuses_a_truncated_archive(world: dict[str, Path], tmp_path: Path) -> None:
    arc = tmp_path / "p.fpack.tar"
    r = mapbuild("export", world["pack"], arc)
    assert r.exit_code == 0, r.output
    arc_path = next(tmp_path.glob("p.fpack.tar*"))
    bad = tmp_path / ("bad" + "".join(arc_path.suffixes))
    bad.write_bytes(arc_path.read_bytes()[: arc_path.stat().st_size // 2])
    assert_clean_error(foundloc("pack", "install", bad, "--dir", tmp_path / "packs"), bad.name)
    assert not any((tmp_path / "packs").glob("*.fpack")) if (tmp_path / "packs").exists() else True


# --- images ------------------------------------------------------------------------------------------------------
def test_query_with_bad_image_or_camera(world: dict[str, Path], tmp_path: Path) -> None:
    good = sorted((world["flight"] / "mav0" / "cam0" / "data").iterdir())[0]
    trunc = tmp_path / "trunc.png"
    trunc.write_bytes(good.read_bytes()[:60])
    junk = tmp_path / "junk.jpg"
    junk.write_bytes(b"\xff\xd8\xff" + bytes(100))
    for img in (trunc, junk, tmp_path / "missing.png"):
        assert_clean_error(foundloc("query", "--pack", world["pack"], img), img.name)
    cam = tmp_path / "cam.yaml"
    cam.write_text("resolution: [160, 128]\nintrinsics: [.nan, 100, 80, 64]\n")
    assert_clean_error(foundloc("query", "--pack", world["pack"], good, "--camera", cam, "--agl", "60"), "cam.yaml")
    cam.write_text("resolution: [160, 128]\nintrinsics: [100, 100, 80, 64]\nT_BS: [1, 2, 3]\n")
    assert_clean_error(foundloc("query", "--pack", world["pack"], good, "--camera", cam, "--agl", "60"), "T_BS")
    for opt, val in (("-k", "0"), ("--agl", "nan"), ("--agl", "-5"), ("--heading", "inf")):
        args = ["query", "--pack", world["pack"], good, opt, val]
        if opt == "--agl":
            args += ["--camera", world["flight"] / "mav0" / "cam0" / "sensor.yaml"]
        assert_clean_error(foundloc(*args), opt)


# --- flight recordings ------------------------------------------------------------------------------------
FLIGHT_CASES = [
    # (name, file under mav0, mutation, needles)
    ("imu-nan", "imu0/data.csv", ("cell", 5, 2, "nan"), ["imu0/data.csv:5", "not finite"]),
    ("imu-inf", "imu0/data.csv", ("cell", 9, 6, "inf"), ["imu0/data.csv:9", "not finite"]),
    ("imu-text", "imu0/data.csv", ("cell", 7, 1, "abc"), ["imu0/data.csv:7", "not a number"]),
    ("imu-repeat", "imu0/data.csv", ("cell", 6, 0, "5000000"), ["imu0/data.csv:6", "does not increase"]),
    ("cam-backwards", "cam0/data.csv", ("cell", 4, 0, "1"), ["cam0/data.csv:4", "does not increase"]),
    ("cam-escape", "cam0/data.csv", ("cell", 2, 1, "../../../../etc/hostname"), ["cam0/data.csv:2", "inside data/"]),
    ("cam-absolute", "cam0/data.csv", ("cell", 3, 1, "/etc/hostname"), ["cam0/data.csv:3", "inside data/"]),
    ("cam-huge-ts", "cam0/data.csv", ("cell", 3, 0, "9" * 30), ["cam0/data.csv:3", "int64"]),
    ("range-text", "range0/data.csv", ("cell", 3, 1, "far"), ["range0/data.csv:3", "not a number"]),
    ("imu-wrong-columns", "imu0/data.csv", ("header", "#timestamp [ns],gx,gy,gz,ax,ay,az"),
     ["imu0/data.csv:1", "missing column"]),
    ("imu-short-row", "imu0/data.csv", ("truncate_line", 8), ["imu0/data.csv:8", "fewer than"]),
    ("imu-truncated", "imu0/data.csv", ("truncate_bytes", 0.5), ["imu0/data.csv"]),
    ("imu-empty", "imu0/data.csv", ("bytes", b""), ["imu0/data.csv", "empty"]),
    ("imu-binary", "imu0/data.csv", ("bytes", b"#timestamp\n\xff\xfe\x00\x01"), ["imu0/data.csv", "UTF-8"]),
    ("imu-nul", "imu0/data.csv", ("bytes", b"#timestamp [ns],a\n1,\x002\n"), ["imu0/data.csv"]),
    ("imu-missing", "imu0/data.csv", ("delete",), ["imu0/data.csv", "missing"]),
    ("cam-yaml", "cam0/sensor.yaml", ("bytes", b"resolution: [160, 128\n"), ["cam0/sensor.yaml", "YAML"]),
    ("cam-yaml-fields", "cam0/sensor.yaml", ("bytes", b"resolution: [0, 128]\nintrinsics: [1, 1, 1, 1]\n"),
     ["cam0/sensor.yaml"]),
    ("imu-yaml", "imu0/sensor.yaml", ("bytes", b"rate_hz: 200\n"), ["imu0/sensor.yaml", "noise"]),
    ("imu-T_BS", "imu0/sensor.yaml", ("yaml_set", "T_BS", [2, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]),
     ["imu0/sensor.yaml", "rigid"]),
]  # ground truth is never a refusal (tests/test_run_without_truth.py), nor inf/nan range, baro or heading
#   samples (tests/test_flight_nonfinite.py)


def mutate(flight: Path, rel: str, how: tuple) -> None:
    f = flight / "mav0" / rel
    kind = how[0]
    if kind == "cell":
        corrupt_csv(f, how[1], how[2], how[3])
    elif kind == "header":
        lines = f.read_text().splitlines()
        f.write_text("\n".join([how[1], *lines[1:]]) + "\n")
    elif kind == "truncate_line":
        lines = f.read_text().splitlines()
        lines[how[1] - 1] = lines[how[1] - 1][: len(lines[how[1] - 1]) // 3]
        f.write_text("\n".join(lines) + "\n")
    elif kind == "truncate_bytes":
        data = f.read_bytes()
        f.write_bytes(data[: int(len(data) * how[1])])
    elif kind == "bytes":
        f.write_bytes(how[1])
    elif kind == "delete":
        f.unlink()
    elif kind == "yaml_set":
        import yaml

        d = yaml.safe_load(f.read_text())
        d[how[1]] = how[2]
        f.write_text(yaml.safe_dump(d))


@pytest.mark.parametrize("name,rel,how,needles", FLIGHT_CASES, ids=[c[0] for c in FLIGHT_CASES])
def test_bad_flight_files_give_one_line(world: dict[str, Path], tmp_path: Path, name: str, rel: str, how: tuple,
                                        needles: list[str]) -> None:
    flight = copy(world["flight"], tmp_path / "flight")
    mutate(flight, rel, how)
    out = tmp_path / "out"
    if name == "imu-truncated":
        # cut mid-row: either the last row is short (named) or the file simply ends earlier (still readable)
        r = run(world, flight, out)
        if r.exit_code == 0:
            assert_finite_outputs(out)
            return
        assert_clean_error(r, *needles)
        return
    assert_clean_error(run(world, flight, out), *needles)


def test_frame_image_missing_or_corrupt_is_a_camera_dropout(world: dict[str, Path], tmp_path: Path) -> None:
    flight = copy(world["flight"], tmp_path / "flight")
    frames = sorted((flight / "mav0" / "cam0" / "data").iterdir(), key=lambda p: int(p.stem))
    frames[4].write_bytes(frames[4].read_bytes()[:50])
    frames[7].unlink()
    out = tmp_path / "out"
    r = run(world, flight, out)
    assert r.exit_code == 0, r.output
    assert_finite_outputs(out)
    assert len(read_trajectory(out / "trajectory.csv").t_ns) == 12  # one row per frame, the bad ones too
    doc = json.loads((out / "run.json").read_text())
    assert doc["counts"]["bad_frames"] == 2
    assert "cam0/data.csv:6" in doc["frame_errors"][0] and frames[4].name in doc["frame_errors"][0]


def test_groundtruth_without_origin_reads_like_stock_euroc(world: dict[str, Path], tmp_path: Path) -> None:
    import yaml

    flight = copy(world["flight"], tmp_path / "flight")
    sy = flight / "mav0" / "state_groundtruth_estimate0" / "sensor.yaml"
    d = yaml.safe_load(sy.read_text())
    del d["origin"]
    sy.write_text(yaml.safe_dump(d))
    fl = Flight.open(flight)
    assert fl.groundtruth is not None and fl.groundtruth.origin is None and len(fl.groundtruth) > 0
    out = tmp_path / "out"
    r = run(world, flight, out)
    assert r.exit_code == 0, r.output
    r = foundloc("eval", out, "--flight", flight, "--no-plots")  # scores against gnss0: needs no origin
    assert r.exit_code == 0, r.output
    # the one consumer that needs geodetic truth says so
    assert_clean_error(run(world, flight, tmp_path / "o2", "--baseline", "vio-ip", frames=40), "sensor.yaml", "origin")
    # no sensor.yaml at all, as in some EuRoC copies: still readable
    sy.unlink()
    gt = Flight.open(flight).groundtruth
    assert gt is not None and gt.origin is None


def test_timestamp_jump_is_dead_reckoned_with_finite_output(world: dict[str, Path], tmp_path: Path) -> None:
    """A 30 s jump in the camera clock (a recorder pause): a documented degraded mode, not NaN."""
    flight = copy(world["flight"], tmp_path / "flight")
    cam = flight / "mav0" / "cam0" / "data.csv"
    rows = cam.read_text().splitlines()
    out_rows = [rows[0]]
    for i, line in enumerate(rows[1:]):
        t, fname = line.split(",")
        out_rows.append(f"{int(t) + (30_000_000_000 if i >= 6 else 0)},{fname}")
    cam.write_text("\n".join(out_rows) + "\n")
    out = tmp_path / "out"
    r = run(world, flight, out)
    assert r.exit_code == 0, r.output
    assert_finite_outputs(out)


def test_flight_outside_the_map_never_claims_a_fix_with_nan(world: dict[str, Path], tmp_path: Path) -> None:
    """A flight over another place: the run completes, stays finite; eval reports the (large) error."""
    from mapbuild.simulate import Pattern
    from mapbuild.simulate import run as simulate
    from mapbuild.synthmap import SynthMapConf
    from mapbuild.synthmap import run as synth

    other = synth(SynthMapConf(size_m=400.0, seed=11, origin=(600000.0, 5400000.0)), tmp_path / "other.tif")
    flight = simulate({"trajectory": {"pattern": Pattern.EIGHT, "altitude_m": 60.0, "speed_mps": 6.0,
                                      "duration_s": 4.0, "length_m": 200.0},
                       "camera": {"rate_hz": 10.0, "width": 160, "height": 128}, "seed": 5}, other,
                      tmp_path / "flight")
    out = tmp_path / "out"
    r = run(world, Path(flight), out, frames=40)
    assert r.exit_code == 0, r.output
    assert_finite_outputs(out)
    r = foundloc("eval", out, "--flight", flight, "--no-plots")
    assert r.exit_code == 0, r.output
    ev = json.loads((out / "eval.json").read_text())
    assert "NaN" not in json.dumps(ev)


def test_eval_with_bad_run_outputs(world: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "out"
    r = run(world, world["flight"], out)
    assert r.exit_code == 0, r.output
    bad = copy(out, tmp_path / "bad")
    (bad / "run.json").write_text("{ nope")
    assert_clean_error(foundloc("eval", bad, "--flight", world["flight"], "--no-plots"), "run.json")
    bad = copy(out, tmp_path / "bad2")
    tr = bad / "trajectory.csv"
    lines = tr.read_text().splitlines()
    tr.write_text("\n".join(lines[:3] + [lines[3].replace(",", ";")] + lines[4:]) + "\n")
    assert_clean_error(foundloc("eval", bad, "--flight", world["flight"], "--no-plots"), "trajectory.csv")
    bad = copy(out, tmp_path / "bad3")
    (bad / "trajectory.csv").write_text("timestamp_ns,latitude\n")
    assert_clean_error(foundloc("eval", bad, "--flight", world["flight"], "--no-plots"), "trajectory.csv")
    nognss = copy(world["flight"], tmp_path / "nognss")
    shutil.rmtree(nognss / "mav0" / "gnss0")
    shutil.rmtree(nognss / "mav0" / "gnss_cam0")
    assert_clean_error(foundloc("eval", out, "--flight", nognss, "--no-plots"), "gnss0")
    assert_clean_error(foundloc("eval", tmp_path / "nowhere", "--flight", world["flight"]), "run.json")


def test_bad_retrievals_and_odometry_files(world: dict[str, Path], tmp_path: Path) -> None:
    ret = tmp_path / "ret.csv"
    for text, needle in [("timestamp_ns,rank,tile_id,score\n1,0,99999,0.5\n", "tile id 99999"),
                         ("timestamp_ns,rank,tile_id,score\n1,0,x,0.5\n", "ret.csv"),
                         ("a,b\n1,2\n", "ret.csv"),
                         ("timestamp_ns,rank,tile_id,score\n1,0,3,nan\n", "ret.csv:2"),
                         ("timestamp_ns,rank,latitude,longitude,score\n1,0,95.0,7.0,0.5\n", "out-of-range"),
                         ("timestamp_ns,rank,latitude,longitude,score\n1,0,inf,7.0,0.5\n", "ret.csv:2")]:
        ret.write_text(text)
        assert_clean_error(run(world, world["flight"], tmp_path / "o", "--retrievals", str(ret)), needle)
    odo = tmp_path / "odometry.npz"
    np.savez(odo, t_ns=np.arange(3), T_odom_body=np.zeros((3, 4, 4)), status=np.array([{"x": 1}] * 3, dtype=object))
    assert_clean_error(run(world, world["flight"], tmp_path / "o2", "--odometry", str(odo)), "odometry.npz")
    odo.write_bytes(b"PK\x03\x04garbage")
    assert_clean_error(run(world, world["flight"], tmp_path / "o3", "--odometry", str(odo)), "odometry.npz")


def test_convert_refuses_a_corrupt_bag(tmp_path: Path) -> None:
    bag = tmp_path / "flight.bag"
    bag.write_bytes(b"#ROSBAG V2.0\n" + bytes(200))
    r = foundloc("convert", bag, "--out", tmp_path / "fl", "--image-topic", "/cam", "--imu-topic", "/imu")
    assert_clean_error(r, "flight.bag")
    bag.write_bytes(b"")
    assert_clean_error(foundloc("convert", bag, "--out", tmp_path / "fl", "--image-topic", "/c", "--imu-topic", "/i"),
                       "flight.bag")


def test_eval_of_a_never_fixed_run_says_so_without_nan(world: dict[str, Path], tmp_path: Path) -> None:
    """12 frames are too few for a fix: the table reads n/a (not nan), a line says the run never fixed, the
    exit status is 0 (a result, not an error) and eval.json has nulls; --many with it still plots."""
    outs = []
    for name in ("a", "b"):
        out = tmp_path / name
        r = run(world, world["flight"], out)
        assert r.exit_code == 0, r.output
        outs.append(out)
    r = foundloc("eval", outs[0], "--flight", world["flight"])
    assert r.exit_code == 0, r.output
    assert "nan" not in r.output.lower() and "| n/a | n/a | n/a | n/a | n/a | n/a |" in r.output
    assert "a: never fixed" in r.output and "dead-reckoning error over all rows: mean" in r.output
    ev = json.loads((outs[0] / "eval.json").read_text())
    assert ev["fixed"] is False and ev["ate"]["mean"] is None and ev["ate"]["n"] == 0
    assert ev["time_to_first_fix_s"] is None and ev["ate_all"]["n"] > 0
    assert (outs[0] / "trajectory.png").stat().st_size > 0
    r = foundloc("eval", *outs, "--many", "--no-plots", "--box", tmp_path / "box.png")
    assert r.exit_code == 0, r.output
    assert "nan" not in r.output.lower() and r.output.count("never fixed") == 2 and (tmp_path / "box.png").is_file()
