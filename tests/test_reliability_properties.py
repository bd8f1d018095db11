"""Property-based tests (hypothesis) of the localization maths from outside (alignment, EKF) and of the
flight and pack readers (round trips; any byte damage gives a FoundlocError, never another exception)."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from runtime.errors import FoundlocError
from runtime.localize.alignment import AlignConf, align_window, procrustes_yaw
from runtime.localize.ekf import EkfConf, PositionEkf, blind_std

FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                       HealthCheck.function_scoped_fixture])
finite = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)
yaws = st.floats(-math.pi, math.pi, allow_nan=False)


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def track(seed: int, n: int, extent: float) -> np.ndarray:
    """A random curvy 3-D odometry track (a random walk with momentum), metres."""
    rng = np.random.default_rng(seed)
    heading = np.cumsum(rng.normal(0, 0.3, n))
    steps = extent / n * np.stack([np.cos(heading), np.sin(heading)], 1)
    xy = np.cumsum(steps, 0)
    z = 50 + np.cumsum(rng.normal(0, 0.2, n))
    return np.column_stack([xy, z])


# --- alignment -------------------------------------------------------------------------------------------
@FAST
@given(seed=st.integers(0, 10_000), yaw=yaws, te=finite, tn=finite, n=st.integers(6, 30))
def test_procrustes_recovers_a_rigid_transform(seed: int, yaw: float, te: float, tn: float, n: int) -> None:
    p = track(seed, n, 400.0)
    c, s = math.cos(yaw), math.sin(yaw)
    q = p[:, :2] @ np.array([[c, -s], [s, c]]).T + [te, tn]
    y, t = procrustes_yaw(p, q)
    assert abs(wrap(y - yaw)) < 1e-6
    assert np.allclose(t, [te, tn], atol=1e-5)


@FAST
@given(seed=st.integers(0, 10_000), yaw=yaws, te=finite, tn=finite, noise=st.floats(0.0, 3.0),
       n_out=st.integers(0, 4))
def test_window_alignment_recovers_transform_despite_outliers(seed: int, yaw: float, te: float, tn: float,
                                                              noise: float, n_out: int) -> None:
    """A rigidly moved track plus noise and a few gross outliers: the transform comes back, outliers are
    not inliers, and a trusted alignment is a correct one."""
    n, stride = 20, 40.0
    rng = np.random.default_rng(seed)
    p = track(seed, n, 500.0)
    c, s = math.cos(yaw), math.sin(yaw)
    q = p[:, :2] @ np.array([[c, -s], [s, c]]).T + [te, tn] + rng.normal(0, noise, (n, 2))
    out = rng.choice(n, n_out, replace=False)
    q[out] += rng.uniform(300, 900, (n_out, 2)) * rng.choice([-1, 1], (n_out, 2))
    C = np.repeat((stride / 2) ** 2 * np.eye(2)[None], n, 0)
    a = align_window(p, q, C, stride, AlignConf())
    assert a is not None
    assert abs(wrap(a.yaw - yaw)) < math.radians(2.0)
    assert np.linalg.norm(a.apply(p) - (p[:, :2] @ np.array([[c, -s], [s, c]]).T + [te, tn]), axis=1).max() < 10.0
    assert not a.inliers[out].any()
    assert np.all(np.isfinite(a.cov)) and np.all(np.linalg.eigvalsh(0.5 * (a.cov + a.cov.T)) >= -1e-9)


@FAST
@given(seed=st.integers(0, 10_000), yaw=yaws)
def test_alignment_of_pure_noise_is_never_trusted_wrongly(seed: int, yaw: float) -> None:
    """VPR positions unrelated to the track: either not trusted, or (by chance) consistent, never NaN."""
    rng = np.random.default_rng(seed)
    p = track(seed, 20, 500.0)
    q = rng.uniform(0, 2000, (20, 2))
    a = align_window(p, q, np.repeat(400.0 * np.eye(2)[None], 20, 0), 40.0, AlignConf())
    if a is not None:
        assert np.isfinite(a.yaw) and np.all(np.isfinite(a.t)) and np.all(np.isfinite(a.cov))
        if a.trusted:  # then its inliers really fit
            assert np.linalg.norm(a.apply(p[a.inliers]) - q[a.inliers], axis=1).max() < 40.0 * 1.5


# --- EKF ---------------------------------------------------------------------------------------------------
def is_psd_symmetric(P: np.ndarray) -> bool:
    return bool(np.allclose(P, P.T, atol=1e-9) and np.linalg.eigvalsh(P).min() >= -1e-9 and np.isfinite(P).all())


steps = st.lists(st.tuples(st.floats(-20, 20), st.floats(-20, 20), yaws, st.floats(0, 0.05),
                           st.booleans(), finite, finite, st.floats(0.5, 1e4)), min_size=1, max_size=40)


@FAST
@given(seq=steps, p0=st.floats(1.0, 1e6))
def test_ekf_covariance_stays_symmetric_psd_and_finite(seq: list, p0: float) -> None:
    ekf = PositionEkf(np.zeros(2), p0 * np.eye(2), EkfConf())
    for dx, dy, yaw, yaw_var, upd, ze, zn, r in seq:
        trace_before = np.trace(ekf.P)
        ekf.propagate(np.array([dx, dy, 0.0]), yaw, yaw_var)
        assert is_psd_symmetric(ekf.P)
        assert np.trace(ekf.P) >= trace_before  # dead reckoning never shrinks the uncertainty
        if upd:
            before = ekf.P.copy()
            res = ekf.update(np.array([ze, zn]), r * np.eye(2))
            assert is_psd_symmetric(ekf.P) and np.all(np.isfinite(ekf.x))
            if res.accepted:  # an accepted update never increases the uncertainty in any direction
                assert np.linalg.eigvalsh(before - ekf.P).min() >= -1e-6 * max(1.0, np.abs(before).max())
            else:
                assert np.array_equal(before, ekf.P)


@FAST
@given(x=finite, y=finite, sigma=st.floats(1.0, 50.0), k=st.floats(6.0, 100.0), ang=yaws)
def test_ekf_gate_rejects_outliers_and_accepts_consistent_fixes(x: float, y: float, sigma: float, k: float,
                                                                ang: float) -> None:
    """An observation k standard deviations away (k >= 6 > sqrt(chi2_2(0.997)) = 3.4) is rejected and
    leaves the state alone; one at 1 sigma is accepted."""
    P = sigma**2 * np.eye(2)
    ekf = PositionEkf(np.array([x, y]), P)
    s_tot = math.sqrt(2) * sigma  # innovation std with R = P
    far = np.array([x, y]) + k * s_tot * np.array([math.cos(ang), math.sin(ang)])
    r = ekf.update(far, P.copy())
    assert not r.accepted and r.nis > r.gate
    assert np.array_equal(ekf.x, [x, y])
    near = np.array([x, y]) + 1.0 * s_tot * np.array([math.cos(ang), math.sin(ang)])
    r = ekf.update(near, P.copy())
    assert r.accepted


@FAST
@given(p_own=st.floats(0.01, 1e4), common=st.floats(0.0, 1e4), r=st.floats(0.01, 1e4), ze=finite, zn=finite)
def test_ekf_update_keeps_the_shared_drift(p_own: float, common: float, r: float, ze: float, zn: float) -> None:
    """Drift shared by the state and the observation (``common_var``) is not reduced by the update: the
    posterior is the update of the rest plus that variance; with none it is the plain Kalman update."""
    a = PositionEkf(np.zeros(2), (p_own + common) * np.eye(2))
    b = PositionEkf(np.zeros(2), p_own * np.eye(2))
    z = np.array([ze, zn]) * 1e-3
    ra = a.update(z, r * np.eye(2), gated=False, common_var=common)
    rb = b.update(z, r * np.eye(2), gated=False)
    assert ra.accepted and rb.accepted and is_psd_symmetric(a.P)
    assert np.allclose(a.x, b.x, rtol=1e-6, atol=1e-9)
    assert np.allclose(a.P, b.P + common * np.eye(2), rtol=1e-6, atol=1e-6 * (1 + common))
    assert np.linalg.eigvalsh(a.P).min() >= 0.999 * common  # the shared part stays
    c = PositionEkf(np.zeros(2), p_own * np.eye(2))
    c.update(z, r * np.eye(2), gated=False, common_var=10 * p_own + 1.0)  # more than P holds: clipped, finite
    assert is_psd_symmetric(c.P) and np.all(np.isfinite(c.x))


@FAST
@given(t1=st.floats(0.0, 600.0), dt=st.floats(0.0, 600.0), h1=st.floats(0.0, 1e3), dh=st.floats(0.0, 1e3),
       sv=st.floats(0.0, 5.0), sa=st.floats(0.0, 5.0))
def test_blind_std_never_decreases(t1: float, dt: float, h1: float, dh: float, sv: float, sa: float) -> None:
    a, b = blind_std(t1, sv, sa, h1), blind_std(t1 + dt, sv, sa, h1 + dh)
    assert math.isfinite(a) and 0.0 <= a <= b


def test_ekf_is_consistent_on_simulated_data() -> None:
    """NEES of the filter on a simulated walk with noisy fixes averages about the state dimension (2)."""
    rng = np.random.default_rng(7)
    nees = []
    for _run in range(30):
        truth = np.zeros(2)
        ekf = PositionEkf(truth + rng.normal(0, 10, 2), 100.0 * np.eye(2), EkfConf(drift_frac=0.05))
        for _k in range(60):
            d = rng.normal(0, 5, 2)
            truth = truth + d
            ekf.propagate(d + rng.normal(0, 0.05 * np.linalg.norm(d), 2) + 0 * d, 0.0)
            R = 9.0 * np.eye(2)
            ekf.update(truth + rng.normal(0, 3, 2), R, gated=False)
        e = ekf.x - truth
        nees.append(float(e @ np.linalg.solve(ekf.P, e)))
    assert 1.0 < np.mean(nees) < 3.5


# --- readers: round trips and damage -------------------------------------------------------------------------
@FAST
@given(ts=st.lists(st.integers(0, 2**62), min_size=1, max_size=30, unique=True),
       vals=st.lists(st.floats(-1e9, 1e9, allow_nan=False), min_size=30, max_size=30),
       crlf=st.booleans(), extra=st.booleans())
def test_csv_round_trip(tmp_path_factory: pytest.TempPathFactory, ts: list[int], vals: list[float], crlf: bool,
                        extra: bool) -> None:
    from runtime.flight import read_csv

    ts = sorted(ts)
    nl = "\r\n" if crlf else "\n"
    header = "#timestamp [ns],range [m]" + (",junk" if extra else "")
    lines = [header] + [f"{t},{v!r}" + (",x" if extra else "") for t, v in zip(ts, vals, strict=False)]
    f = tmp_path_factory.mktemp("csv") / "data.csv"
    f.write_bytes((nl.join(lines) + nl).encode())
    c = read_csv(f, ("timestamp", "range"))
    assert c["timestamp"].tolist() == ts
    assert c["range"].tolist() == vals[: len(ts)]


@FAST
@given(data=st.binary(max_size=400), header=st.sampled_from([b"", b"#timestamp [ns],range [m]\n"]))
def test_csv_reader_arbitrary_bytes(tmp_path_factory: pytest.TempPathFactory, data: bytes, header: bytes) -> None:
    """Whatever the bytes, the reader returns finite increasing data or raises FlightFormatError."""
    from runtime.flight import read_csv

    f = tmp_path_factory.mktemp("csv") / "data.csv"
    f.write_bytes(header + data)
    try:
        c = read_csv(f, ("timestamp", "range"))
    except FoundlocError:
        return
    assert np.all(np.diff(c["timestamp"]) > 0) and np.all(np.isfinite(c["range"]))


@pytest.fixture(scope="module")
def small_pack(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from typer.testing import CliRunner

    from mapbuild.cli import app
    from mapbuild.testdata import texture_fill, write_geotiff

    d = tmp_path_factory.mktemp("pp")
    tif = write_geotiff(d / "o.tif", crs="EPSG:32633", transform=(0.5, 0, 500000.0, 0, -0.5, 5000000.0),
                        width=120, height=120, fill=texture_fill(seed=2))
    r = CliRunner().invoke(app, ["tile", str(tif), "--out", str(d / "s.fpack"), "--stride", "20", "--footprint",
                                 "30", "--tile-px", "16"])
    assert r.exit_code == 0, r.output
    return d / "s.fpack"


def pack_files(pack: Path) -> list[Path]:
    return sorted(f for f in pack.rglob("*") if f.is_file())


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_any_damage_to_a_pack_is_caught(small_pack: Path, tmp_path_factory: pytest.TempPathFactory,
                                         data: st.DataObject) -> None:
    """Damage one file (flip, truncate, append, zero): opening and hash-checking either refuses with a
    PackError, or (only where the damage does not change the decoded content) reads the same values."""
    from runtime.pack import MapPack

    files = pack_files(small_pack)
    i = data.draw(st.integers(0, len(files) - 1))
    rel = files[i].relative_to(small_pack)
    pack = tmp_path_factory.mktemp("dmg") / "s.fpack"
    shutil.copytree(small_pack, pack)
    f = pack / rel
    raw = bytearray(f.read_bytes())
    how = data.draw(st.sampled_from(["flip", "truncate", "append", "zero"]))
    if how == "flip" and raw:
        k = data.draw(st.integers(0, len(raw) - 1))
        raw[k] ^= data.draw(st.integers(1, 255))
    elif how == "truncate":
        raw = raw[: data.draw(st.integers(0, max(0, len(raw) - 1)))]
    elif how == "append":
        raw += data.draw(st.binary(min_size=1, max_size=64))
    else:
        raw = bytearray(len(raw))
    assume(bytes(raw) != f.read_bytes())
    f.write_bytes(bytes(raw))
    good = MapPack.open(small_pack)
    try:
        p = MapPack.open(pack)
        p.verify_contents()
    except FoundlocError:
        return
    # accepted: every hashed part decodes to the original content (damage in ignorable bytes, e.g. JSON
    # whitespace or DuckDB free pages)
    for name in good.manifest["arrays"]:
        assert np.array_equal(p.load(name), good.load(name))
    assert p.pack_id == good.pack_id
    assert np.array_equal(p.tiles.en, good.tiles.en)


@FAST
@given(n=st.integers(1, 40), seed=st.integers(0, 1000), t0=st.integers(0, 2**60),
       dt=st.integers(1, 10**9), scale=st.floats(1e-6, 1e6))
def test_flight_round_trip_any_values(tmp_path_factory: pytest.TempPathFactory, n: int, seed: int, t0: int,
                                      dt: int, scale: float) -> None:
    """Whatever finite IMU values and increasing timestamps the writer gets, the reader returns them."""
    from runtime.camera import PinholeRadTan
    from runtime.flight import Flight, FlightWriter, ImuNoise

    rng = np.random.default_rng(seed)
    t = t0 + dt * np.arange(n, dtype=np.int64)
    gyro, accel = rng.normal(0, scale, (n, 3)), rng.normal(0, scale, (n, 3))
    root = tmp_path_factory.mktemp("fl")
    with FlightWriter(root) as w:
        w.write_camera(PinholeRadTan.from_hfov(8, 6, 90.0))
        w.add_frame(int(t[0]), np.zeros((6, 8, 3), np.uint8))
        w.write_imu(t, gyro, accel, rate_hz=200.0, noise=ImuNoise(1e-3, 1e-4, 1e-2, 1e-3))
    fl = Flight.open(root)
    assert np.array_equal(fl.imu.t_ns, t)
    assert np.allclose(fl.imu.gyro, gyro, rtol=1e-9, atol=0) and np.allclose(fl.imu.accel, accel, rtol=1e-9, atol=0)
    assert fl.groundtruth is None and len(fl) == 1
