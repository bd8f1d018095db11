"""VIO benchmark: drift per flight and overall, with and without a rangefinder, and frames per second.

Drift is the RMS position error after the 4-DoF (position + yaw) alignment, in % of the distance
travelled (also the final error); the scale error comes from the same alignment plus a scale, fitted
only for that number (never Sim(3) for the drift). That fitted scale also absorbs drift (a bent track on a
route of small extent reads as a scale error), so ``local_scale_pct`` gives the median over 10 s windows of
the estimated path length over the true one, the scale the VIO holds locally. Frames before the first
estimate and RESET frames are left out; a run "diverged" when it reset or its drift exceeds 5 %.

Two sources of flights:
- synthetic (default): exact analytic trajectories (``runtime.vio.synthetic``) rendered over the
  km-scale generated orthophoto of ``mapbuild.synthmap`` (in memory), noisy IMU, patterns x
  conditions (clear / degraded: sensor noise + motion blur) x seeds;
- ``--flights DIR ...``: flights recorded by ``mapbuild simulate`` (or any flight in the recording
  format with ground truth), which add the simulator's appearance conditions and dynamics.

- ``--sim-matrix``: generates (once, cached under ``--sim-dir``, /tmp by default, never the repo) flights
  with ``mapbuild.simulate`` over a generated map (``mapbuild.synthmap``): the four routes x appearance
  conditions x seeds at 50-100 m and 10 m/s, then scores them like ``--flights``.

Altitude modes (``--modes``): ``range`` (rangefinder and barometer), ``baro`` (no rangefinder: the
barometer gives the initial height), ``none`` (camera and IMU only: the flow-inertial alignment needs a
manoeuvre). Synthetic flights have no barometer, so ``baro`` equals ``none`` there. ``init_s`` is the
time from the first frame to the first TRACKING estimate.

Frames per second: the estimator alone (around ``feed_frame``; image decoding and rendering excluded) on one
core: OpenCV, BLAS and OpenMP are held to one thread (GTSAM's wheel has no TBB). ``fps`` is from the process's
CPU time (``time.process_time``: what a loaded or hyper-threaded machine distorts least), ``fps_wall`` from the
wall clock (the real-time budget, faithful only on an idle machine).

    python bench/vio.py --quick
    python bench/vio.py --flights /path/flight1 /path/flight2
    python bench/vio.py --no-synthetic --sim-matrix --duration 45 --seeds 1
    # the issue's matrix (4 routes x 12 conditions over 3 seeds, 1 km, 50-100 m; with / without rangefinder);
    # 12 Hz keeps rendering and scoring to about 12 flights x 2 modes x 90 s of CPU (see _sim_matrix)
    nice -n 5 python bench/vio.py --no-synthetic --sim-matrix --sim-rate-hz 12 --modes range baro \
        --save-rows /tmp/vio-rows.jsonl
    python bench/vio.py --no-synthetic --load-rows /tmp/vio-rows.jsonl   # the table again, from saved rows
    # sensor grades: a consumer MEMS IMU without an accelerometer calibration (the usual real flight), 20 Hz
    nice -n 5 python bench/vio.py --no-synthetic --sim-matrix --grades consumer --calib no --sim-rate-hz 20 \
        --duration 60 --seeds 1 --modes range baro
    python bench/vio.py --imu-consistency FLIGHT ...   # IMU error vs its sensor.yaml model (needs truth)
    python bench/vio.py --scale-sigma FLIGHT --modes baro range   # the estimator's own scale sigma (needs truth)
    python bench/vio.py --scale-sigma FLIGHT --modes baro --duration 15 --conf '{"backend": {"lag_s": 100}}'  # batch
    python bench/vio.py --no-synthetic --flights FLIGHT --preset no_ground   # A/B: altitude on the camera's z only
    # take-offs from hover and hard stops: simulated (consumer IMU, no calibration, 20 Hz 640x512 at 70 m, hover then
    # --takeoff-accels, a 1 g stop and hover at the end) over seeds, and the --flights (the independent ones)
    nice -n 5 python bench/vio.py --takeoff --takeoff-accels 1.5 2.5 4 --seeds 2 \
        --flights ../shared/data/independent_flights/autzen_dusk ../shared/data/independent_flights/naip2012_dusk

A cache made before a change of the simulator's configuration fields is refused ("holds a different flight"):
delete ``--sim-dir`` and let it simulate again.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

cv2.setNumThreads(1)  # one core: OpenCV's worker threads would add CPU time to the estimator's (KLT, RANSAC)

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from runtime.camera import PinholeRadTan  # noqa: E402
from runtime.types import VioStatus  # noqa: E402
from runtime.vio.conf import make_conf  # noqa: E402
from runtime.vio.metrics import drift  # noqa: E402
from runtime.vio.pipeline import VioEstimator, conf_for_flight, flight_events  # noqa: E402
from runtime.vio.synthetic import GroundRenderer, ImuNoise, Pattern, imu_samples, make_trajectory  # noqa: E402

SYNTH_ACC_BIAS = (0.02, -0.03, 0.02)  # constant accelerometer bias of the synthetic IMU (its "calibration")
MODES = {"range": (True, True), "baro": (False, True), "none": (False, False)}  # (rangefinder, barometer)


def _texture(size_m: float, gsd: float, seed: int) -> np.ndarray:
    import cv2

    from mapbuild.synthmap import make_layout, render_window

    lay = make_layout(size_m, seed)
    n = int(round(size_m / gsd))
    return cv2.cvtColor(render_window(lay, gsd, 0, 0, n, n), cv2.COLOR_RGB2GRAY)


def _synthetic_events(tex: np.ndarray, gsd: float, cam: PinholeRadTan, pattern: Pattern, duration: float,
                      seed: int, degraded: bool, with_range: bool) -> tuple[Any, Iterator[tuple[str, int, Any]]]:
    traj = make_trajectory(pattern, duration_s=duration + 1, altitude=60.0, hover_s=1.5, ramp_s=4.0, seed=seed)
    rend = GroundRenderer(tex, gsd, cam)
    t_imu, g, acc = imu_samples(traj, 200.0, ImuNoise(acc_bias=SYNTH_ACC_BIAS), seed=seed)
    rng = np.random.default_rng(seed)

    def events() -> Iterator[tuple[str, int, Any]]:
        ti = 0
        for tf in np.arange(0.0, duration, 1.0 / cam.rate_hz):
            tn = int(round(tf * 1e9))
            while ti < len(t_imu) and t_imu[ti] <= tn:
                yield "imu", int(t_imu[ti]), (g[ti], acc[ti])
                ti += 1
            T = traj.pose(tf)
            if with_range:
                yield "range", tn, float(T[2, 3] / T[2, 2] + rng.normal(0, 0.05))
            yield "frame", tn, rend.render(T, blur_px=2.0 if degraded else 0.0,
                                           noise_sigma=4.0 if degraded else 1.0, rng=rng)

    return (lambda t_ns: traj.pose(t_ns * 1e-9)[:3, 3]), events()


def _local_scale_pct(t_ns: np.ndarray, est: np.ndarray, gt: np.ndarray, window_s: float = 10.0) -> float:
    """Median over back-to-back ``window_s`` windows of the estimated path length over the true one, as a % error:
    the scale the VIO holds locally. The fitted ``scale_pct`` also absorbs drift (a bent track on a route of
    small extent, like a lawnmower's, reads as a scale error); this one does not."""
    ratios = []
    edges = np.arange(t_ns[0], t_ns[-1], window_s * 1e9)
    for a in edges:
        m = (t_ns >= a) & (t_ns < a + window_s * 1e9)
        if m.sum() < 3:
            continue
        d_gt = float(np.sum(np.linalg.norm(np.diff(gt[m], axis=0), axis=1)))
        if d_gt > 1.0:
            ratios.append(float(np.sum(np.linalg.norm(np.diff(est[m], axis=0), axis=1))) / d_gt)
    return 100.0 * abs(float(np.median(ratios)) - 1.0) if ratios else math.inf


def _evaluate(cam: PinholeRadTan, conf: Any, events: Iterator[tuple[str, int, Any]], truth: Any) -> dict[str, Any]:
    vio = VioEstimator(cam, conf)
    est, gt, t_est = [], [], []
    cpu = wall = 0.0
    n_frames = 0
    t_first: int | None = None
    t_track: int | None = None
    residuals: list[float] = []  # the window's typical reprojection residual at each keyframe (health check)
    for kind, t, payload in events:
        if kind != "frame":
            vio.feed(kind, t, payload)
        else:
            c0, w0 = time.process_time(), time.perf_counter()
            e = vio.feed_frame(t, payload)
            cpu += time.process_time() - c0
            wall += time.perf_counter() - w0
            n_frames += 1
            t_first = t if t_first is None else t_first
            if t_track is None and e.status is VioStatus.TRACKING:
                t_track = t
            if e.is_keyframe and vio.backend.window_residual_px is not None:
                residuals.append(vio.backend.window_residual_px)
            if e.status in (VioStatus.TRACKING, VioStatus.DEGRADED):
                est.append(e.T_odom_body[:3, 3])
                gt.append(truth(t))
                t_est.append(t)
    row: dict[str, Any] = {"frames": n_frames, "fps": n_frames / max(cpu, 1e-9), "fps_wall": n_frames / max(wall, 1e-9),
                           "resets": vio.stats.resets,
                           "tracked_pct": 100.0 * len(est) / max(n_frames, 1),
                           "init_s": (t_track - t_first) * 1e-9 if t_track is not None and t_first is not None
                           else math.inf,
                           "reasons": [_reason_at(r, t_first) for r in vio.stats.reasons if "reset" in r],
                           "res_med_px": float(np.median(residuals)) if residuals else math.nan,
                           "res_max_px": float(np.max(residuals)) if residuals else math.nan,
                           "res_thr_px": float(vio.backend.residual_level.threshold_px)}
    if len(est) > 10:
        rep = drift(np.array(est), np.array(gt))
        row.update(dist_m=rep.distance_m, drift_pct=rep.drift_pct, final_pct=rep.final_drift_pct,
                   scale_pct=rep.scale_err_pct, local_scale_pct=_local_scale_pct(np.array(t_est), np.array(est),
                                                                                  np.array(gt)))
    else:
        row.update(dist_m=0.0, drift_pct=math.inf, final_pct=math.inf, scale_pct=math.inf,
                   local_scale_pct=math.inf)
    row["diverged"] = bool(row["resets"] > 0 or row["drift_pct"] > 5.0)
    return row


def _reason_at(reason: str, t_first: int | None) -> str:
    """``"T_NS: reset: WHY"`` as ``"t=12.3 s: WHY"`` (seconds since the first frame)."""
    head, _, why = reason.partition(": ")
    try:
        t = (int(head) - (t_first or 0)) * 1e-9
    except ValueError:
        return reason
    return f"t={t:.1f} s: {why.removeprefix('reset: ')}"


def flight_cell(fl: Any) -> dict[str, Any]:
    """What a flight is in the matrix, from the flight itself: route, condition and altitude from ``flight.yaml``
    (``mapbuild simulate`` writes them), the IMU grade from ``flight.yaml`` or else from its ``sensor.yaml``
    gyro noise density (tactical < 1e-5 <= industrial < 1e-4 <= consumer, rad/s/sqrt(Hz)), and whether an
    accelerometer calibration is there for the VIO (``pipeline.flight_acc_bias``: what the estimator sees)."""
    from runtime.vio.pipeline import flight_acc_bias

    meta = fl.metadata or {}
    cond = meta.get("conditions") or {}
    traj = (meta.get("config") or {}).get("trajectory") or {}
    g = float(fl.imu.noise.gyroscope_noise_density)
    grade = cond.get("imu_grade") or ("tactical" if g < 1e-5 else "industrial" if g < 1e-4 else "consumer")
    look = [f"{k}={cond[k]}" for k, neutral in (("season", "as-mapped"), ("light", "noon"), ("weather", "clear"))
            if cond.get(k) not in (None, neutral)]
    alt = cond.get("altitude_m", traj.get("altitude_m"))
    return {"route": cond.get("pattern", traj.get("pattern", "?")), "condition": ",".join(look) or "clear",
            "grade": grade, "calib": flight_acc_bias(fl) is not None,
            "alt_m": float(alt) if alt is not None else math.nan, "rate_hz": float(fl.camera.rate_hz)}


# Targets per matrix cell (drift in % of the distance flown): with a rangefinder also no reset and no divergence
TARGET_DRIFT_PCT = {"range": 1.0, "baro": 2.0, "none": math.inf}


def meets_target(row: dict[str, Any]) -> bool:
    ok = row["drift_pct"] <= TARGET_DRIFT_PCT.get(row["mode"], math.inf)
    if row["mode"] == "range":
        ok = ok and row["resets"] == 0 and not row["diverged"]
    return bool(ok)


# route x (condition, altitude): each seed takes the next condition, so that 3 seeds cover 12 conditions
SIM_CONDITIONS = [
    ({"weather": "clear"}, 50.0), ({"weather": "haze"}, 60.0), ({"light": "low-sun"}, 80.0),
    ({"season": "autumn"}, 100.0), ({"weather": "overcast"}, 70.0), ({"light": "cloud-shadows"}, 90.0),
    ({"season": "snow"}, 50.0), ({"light": "dim"}, 60.0), ({"weather": "rain"}, 80.0),
    ({"season": "dry"}, 100.0), ({"light": "bright"}, 70.0), ({"season": "green"}, 90.0),
]


# IMU grades of the sim-matrix as overrides of the simulator's ImuConf (used when the simulator has no named grades):
# consumer MEMS (MPU-6000 / ICM-20602 / BMI088 class), industrial (the simulator's defaults, Epson M-G365 class)
SIM_GRADES: dict[str, dict[str, Any]] = {
    "consumer": {"gyroscope_noise_density": 1.7e-4, "gyroscope_random_walk": 2.0e-5, "gyro_bias_init_std": 2.0e-3,
                 "accelerometer_noise_density": 1.5e-3, "accelerometer_random_walk": 2.0e-4},
    "industrial": {},
}


def _grade_conf(grade: str, calib: bool, seed: int) -> dict[str, Any]:
    """The ``imu`` layer of a simulated flight of ``grade``: the simulator's named grade when it has them, else
    :data:`SIM_GRADES`; a consumer chip's constant accelerometer bias 0.03-0.06 m/s^2 per axis with random signs."""
    import mapbuild.simulate as sim

    if hasattr(sim, "ImuGrade"):
        return {"grade": grade, "accel_calibration": calib}
    imu = dict(SIM_GRADES[grade])
    if grade == "consumer":
        rng = np.random.default_rng(1000 + seed)
        imu["accel_bias_const"] = tuple(float(x) for x in rng.uniform(0.03, 0.06, 3) * rng.choice([-1.0, 1.0], 3))
    return imu


def _drop_calibration(flight: Path) -> None:
    """Remove the accelerometer calibration a simulator without that option always writes (imu0/sensor.yaml)."""
    import yaml

    f = flight / "mav0" / "imu0" / "sensor.yaml"
    d = yaml.safe_load(f.read_text())
    if d.pop("accelerometer_bias", None) is not None:
        f.write_text(yaml.safe_dump(d, sort_keys=False))


def _sim_map(root: Path) -> Path:
    """The generated 1.2 km map the simulated flights of this bench fly over (made once under ``root``)."""
    from mapbuild.synthmap import SynthMapConf
    from mapbuild.synthmap import run as synth_map

    root.mkdir(parents=True, exist_ok=True)
    ortho = root / "map1200.tif"
    if not ortho.exists():
        synth_map(SynthMapConf(size_m=1200, gsd=0.5, seed=1), ortho)
    return ortho


def _sim_matrix(root: Path, patterns: list[str] | None, seeds: int, duration: float,
                rate_hz: float = 24.0, grades: tuple[str, ...] = ("industrial",),
                calibs: tuple[bool, ...] = (True,)) -> list[Path]:
    """Simulated flights of the matrix, generated once into ``root`` (the simulator is idempotent).

    ``rate_hz`` is the camera rate (640x512 either way). A lower rate than the product's 24 Hz makes the
    matrix cheaper without flattering it: keyframes are chosen by parallax (so the backend sees the same
    keyframes), the IMU stays at 200 Hz, and the frontend tracks twice the image motion per frame.
    ``grades`` x ``calibs``: the IMU grades and whether the flight carries an accelerometer calibration."""
    from mapbuild.simulate import run as simulate

    ortho = _sim_map(root)
    out = []
    # seed-major: an interrupted run has every route at least once
    for seed in range(seeds):
        for i, pattern in enumerate(patterns or ["eight", "rectangle", "lawnmower", "random"]):
            cond, alt = SIM_CONDITIONS[(i + 4 * seed) % len(SIM_CONDITIONS)]
            for grade in grades:
                for calib in calibs:
                    name = f"{pattern}_{'_'.join(cond.values())}_{int(alt)}m_s{seed}_{int(duration)}s"
                    if rate_hz != 24.0:
                        name += f"_{rate_hz:g}hz"
                    if (grade, calib) != ("industrial", True):
                        name += f"_{grade}{'' if calib else '_nocal'}"
                    conf = {"trajectory": {"pattern": pattern, "altitude_m": alt, "speed_mps": 10.0,
                                           "duration_s": duration},
                            "appearance": cond, "camera": {"image_format": "jpg", "rate_hz": rate_hz}, "seed": seed}
                    if (grade, calib) != ("industrial", True):
                        conf["imu"] = _grade_conf(grade, calib, seed)
                    print(f"  simulating {name} (cached)", flush=True)
                    path = Path(simulate(conf, ortho, root / name))
                    if not calib:
                        _drop_calibration(path)
                    out.append(path)
    return out


def imu_consistency(path: Path, intervals: tuple[float, ...] = (0.1, 0.3, 1.0)) -> list[dict[str, Any]]:
    """How far the flight's IMU error exceeds its ``sensor.yaml`` noise model, measured against the ground
    truth: over back-to-back intervals, the IMU is preintegrated as the estimator does it
    (``ImuBuffer.integrate``, truth biases removed) from the true state and compared with the true state at
    the end; the
    RMS rotation and velocity errors are divided by the model's predicted sigmas (1 = consistent).

    This is the measurement behind ``ImuConf.noise_inflation`` and the ``min_*`` floors
    (``conf_for_flight``): run it on flights with truth from the target airframe."""
    import gtsam

    from runtime.flight import Flight
    from runtime.vio.conf import ImuConf
    from runtime.vio.imu import ImuBuffer, preintegration_params

    fl = Flight.open(path)
    gt, imu, n = fl.groundtruth, fl.imu, fl.imu.noise
    if gt is None:
        raise SystemExit(f"{path}: no state_groundtruth_estimate0, cannot measure the IMU error")
    gt.require("--imu-consistency", "v_enu", "b_gyro", "b_accel")
    v_enu, b_gyro, b_accel = gt.v_enu, gt.b_gyro, gt.b_accel
    assert v_enu is not None and b_gyro is not None and b_accel is not None
    R_bi = np.asarray(imu.T_body_imu, float)[:3, :3]
    gyro, acc = imu.gyro @ R_bi.T, imu.accel @ R_bi.T
    t_gt = np.asarray(gt.t_ns)
    p = preintegration_params(ImuConf(gyro_noise=n.gyroscope_noise_density, acc_noise=n.accelerometer_noise_density,
                                      gyro_walk=n.gyroscope_random_walk, acc_walk=n.accelerometer_random_walk,
                                      integration_sigma=1e-8))

    def nav(i: int) -> Any:
        w, x, y, z = gt.q_wxyz[i]
        return gtsam.NavState(gtsam.Pose3(gtsam.Rot3.Quaternion(w, x, y, z), gt.p_enu[i]), v_enu[i])

    buf = ImuBuffer(max_age_s=1e9)
    for k in range(len(imu.t_ns)):
        buf.add(int(imu.t_ns[k]), gyro[k], acc[k])
    out = []
    for dt in intervals:
        step = max(int(round(dt * imu.rate_hz)), 1)
        er, ev, cr, cv = [], [], [], []
        for s in range(int(imu.rate_hz), len(imu.t_ns) - step - 1, step):
            i0, i1 = (int(np.clip(np.searchsorted(t_gt, imu.t_ns[k]), 0, len(t_gt) - 1)) for k in (s, s + step))
            if t_gt[i0] != imu.t_ns[s] or t_gt[i1] != imu.t_ns[s + step]:
                continue  # the truth is not sampled at the IMU times: no exact comparison
            b = gtsam.imuBias.ConstantBias(R_bi @ b_accel[i0], R_bi @ b_gyro[i0])
            pim = gtsam.PreintegratedImuMeasurements(p, b)
            buf.integrate(pim, int(imu.t_ns[s]), int(imu.t_ns[s + step]))
            e = nav(i1).localCoordinates(pim.predict(nav(i0), b))
            C = np.diag(np.asarray(pim.preintMeasCov()))
            er.append(e[:3])
            ev.append(e[6:])
            cr.append(C[:3].mean())
            cv.append(C[6:].mean())
        if not er:
            continue
        rr, rv = float(np.sqrt(np.mean(np.square(er)))), float(np.sqrt(np.mean(np.square(ev))))
        out.append({"flight": path.name, "interval_s": dt, "rot_err_rad": rr, "rot_ratio": rr / math.sqrt(np.mean(cr)),
                    "vel_err_mps": rv, "vel_ratio": rv / math.sqrt(np.mean(cv)), "n": len(er)})
    return out


def scale_observability(path: Path, mode: str, every_s: float = 5.0, preset: str = "default",
                        overrides: dict[str, Any] | None = None,
                        duration_s: float | None = None) -> list[dict[str, Any]]:
    """How well the estimator believes it knows its scale along the flight: every ``every_s`` at a keyframe, the
    window's marginal sigma of the newest velocity along itself (``gtsam.Marginals`` over the smoother's
    factors, in % of the speed), beside the speed's true error. Compare with a window long enough to hold the
    whole flight (``--conf`` of ``lag_s``, a full batch) to tell information from what the fixed-lag
    marginalisation invents: in a straight barometer-only cruise the full batch keeps the prior's sigma (8 %
    at 80 m), the default 3 s window falls to 2 % (see ``runtime/vio/backend.py``)."""
    import gtsam
    from gtsam.symbol_shorthand import V

    from runtime.flight import Flight

    fl = Flight.open(path)
    gt = fl.groundtruth
    if gt is None:
        raise SystemExit(f"{path}: no state_groundtruth_estimate0, cannot score")
    gt.require("--scale-sigma", "v_enu")
    assert gt.v_enu is not None
    with_range, with_baro = MODES[mode]
    conf = conf_for_flight(make_conf(preset, {**(overrides or {}), "use_range": with_range, "use_baro": with_baro}), fl)
    vio = VioEstimator(fl.camera, conf)
    out: list[dict[str, Any]] = []
    t_next: int | None = None
    stop = None if duration_s is None else int(duration_s * fl.camera.rate_hz)
    for kind, t, payload in flight_events(fl, use_range=with_range, use_baro=with_baro, stop=stop):
        e = vio.feed(kind, t, payload)
        if e is None or not e.is_keyframe or e.status is not VioStatus.TRACKING:
            continue
        t_next = t if t_next is None else t_next
        if t < t_next:
            continue
        t_next = t + int(every_s * 1e9)
        be = vio.backend
        est = be.smoother.calculateEstimate()
        v = est.atVector(V(be.k))
        speed = float(np.linalg.norm(v))
        d = v / speed
        cov = gtsam.Marginals(be.smoother.getFactors(), est).marginalCovariance(V(be.k))
        i = int(np.clip(np.searchsorted(gt.t_ns, t), 0, len(gt.t_ns) - 1))
        true_speed = float(np.linalg.norm(gt.v_enu[i]))
        out.append({"flight": path.name, "mode": mode, "t_s": (t - gt.t_ns[0]) * 1e-9,
                    "speed_err_pct": 100.0 * (speed / true_speed - 1.0),
                    "sigma_pct": 100.0 * math.sqrt(float(d @ cov @ d)) / speed})
    return out


def _flight_truth(fl: Any) -> Any:
    gt = fl.groundtruth
    if gt is None:
        raise SystemExit(f"{fl.path}: no state_groundtruth_estimate0, cannot score")

    def truth(t_ns: int) -> np.ndarray:
        i = int(np.clip(np.searchsorted(gt.t_ns, t_ns), 0, len(gt.t_ns) - 1))
        return np.asarray(gt.p_enu[i])

    return truth


def takeoff_row(fl: Any, conf: Any) -> dict[str, Any]:
    """One flight's start and end through the VIO (rangefinder and barometer): when it first reports tracking, its
    scale then against the truth (the estimated over the true path length over the next ``_INIT_SPAN_S``, and the
    flow check's own estimate), re-initialisations, IMU shocks, resets, and the drift of the tracked part."""
    vio = VioEstimator(fl.camera, conf)
    truth = _flight_truth(fl)
    t_first: int | None = None
    t_track: int | None = None
    est, gt, t_est, n_reset_frames = [], [], [], 0
    for kind, t, payload in flight_events(fl, use_range=True, use_baro=True):
        e = vio.feed(kind, t, payload)
        if e is None:
            continue
        t_first = t if t_first is None else t_first
        n_reset_frames += e.status is VioStatus.RESET
        if t_track is None and e.status is VioStatus.TRACKING:
            t_track = t
        if e.status in (VioStatus.TRACKING, VioStatus.DEGRADED) and t_track is not None:
            est.append(e.T_odom_body[:3, 3])
            gt.append(truth(t))
            t_est.append(t)
    row: dict[str, Any] = {"resets": vio.stats.resets, "reinits": vio.stats.reinits, "shocks": vio.stats.shocks,
                           "init_s": (t_track - t_first) * 1e-9 if t_track is not None and t_first is not None
                           else math.inf, "init_scale_err_pct": math.inf, "gate_scale_err_pct": math.inf,
                           "drift_pct": math.inf, "reasons": [_reason_at(r, t_first) for r in vio.stats.reasons]}
    if vio.stats.first_pass is not None:
        row["gate_scale_err_pct"] = 100.0 * (vio.stats.first_pass.scale - 1.0)
    if len(est) > 10 and t_track is not None:
        E, G, T = np.array(est), np.array(gt), np.array(t_est)
        # from the first tracked frame that moves (a start reported at hover is scored on its first motion)
        speed = np.linalg.norm(np.diff(G[:, :2], axis=0), axis=1) / np.maximum(np.diff(T) * 1e-9, 1e-9)
        moving = np.flatnonzero(speed > _INIT_MIN_SPEED)
        t0 = T[moving[0]] if len(moving) else T[0]
        m = ((T - t0) * 1e-9 >= 0.0) & ((T - t0) * 1e-9 <= _INIT_SPAN_S)
        d_gt = float(np.sum(np.linalg.norm(np.diff(G[m], axis=0), axis=1)))
        if d_gt > 1.0:
            row["init_scale_err_pct"] = 100.0 * (float(np.sum(np.linalg.norm(np.diff(E[m], axis=0), axis=1))) / d_gt
                                                 - 1.0)
        row["drift_pct"] = drift(E, G).drift_pct
    return row


_INIT_SPAN_S = 2.0  # the span after the first TRACKING over which the initial scale is measured against the truth
_INIT_MIN_SPEED = 1.0  # m/s: that span starts at the first tracked frame moving this fast (truth)


def _takeoff_flights(root: Path, accels: list[float], seeds: int, duration: float) -> list[Path]:
    """Simulated take-offs (cached under ``root``): 3 s hover, then ``accel`` to 10 m/s, a 1 g stop and 3 s of hover
    at the end; a consumer IMU without an accelerometer calibration, 640x512 at 20 Hz, 70 m (the independent
    flights' sensors and altitude)."""
    from mapbuild.simulate import run as simulate

    ortho = _sim_map(root)
    out = []
    for seed in range(seeds):
        for accel in accels:
            name = f"takeoff_a{accel:g}_s{seed}_{int(duration)}s"
            conf = {"trajectory": {"pattern": "random", "altitude_m": 70.0, "speed_mps": 10.0, "duration_s": duration,
                                   "start_hover_s": 3.0, "start_accel_mps2": accel, "end_hover_s": 3.0,
                                   "end_decel_mps2": 9.8},
                    "dynamics": {"heading": "track"},
                    "camera": {"image_format": "jpg", "rate_hz": 20.0},
                    "imu": {"grade": "consumer", "accel_calibration": False}, "seed": seed}
            print(f"  simulating {name} (cached)", flush=True)
            out.append(Path(simulate(conf, ortho, root / name)))
    return out


def _print_takeoff(rows: list[dict[str, Any]]) -> None:
    cols = ["flight", "accel", "seed", "init_s", "init_scale_err_pct", "gate_scale_err_pct", "reinits", "shocks",
            "resets", "drift_pct"]
    print(" | ".join(f"{c:>20}" if c == "flight" else f"{c:>10}" for c in cols))
    for r in rows:
        cells = [f"{r.get(c, ''):>20}" if c == "flight" else
                 (f"{r.get(c):>10.2f}" if isinstance(r.get(c), float) else f"{r.get(c, '')!s:>10}") for c in cols]
        print(" | ".join(cells))
    print(f"init_scale_err_pct: the estimated over the true path length over the {_INIT_SPAN_S:g} s from the first "
          f"tracked frame moving faster than {_INIT_MIN_SPEED:g} m/s; gate_scale_err_pct: the flow check's own "
          "estimate then (runtime/vio/flowcheck.py). Its thresholds come from measured noise (GateConf) and were "
          "checked on the independent flights (dusk, consumer IMU, no calibration) as well as on these simulated "
          "ones, not chosen on the simulated ones.")
    for r in rows:
        for why in r.get("reasons", []):
            print(f"  {r['flight']}: {why}")


def _print(rows: list[dict[str, Any]]) -> None:
    cols = ["flight", "route", "condition", "grade", "calib", "alt_m", "mode", "dist_m", "drift_pct", "final_pct",
            "scale_pct", "local_scale_pct", "resets", "diverged", "target", "res_med_px", "res_max_px", "res_thr_px",
            "init_s", "tracked_pct", "fps", "fps_wall"]
    for r in rows:
        r.setdefault("route", r.get("flight", "?"))
        r["target"] = meets_target(r)
    w = {c: max(len(c), *(len(f"{r.get(c, '')!s}") if not isinstance(r.get(c), float) else 7 for r in rows))
         for c in cols}
    print(" | ".join(f"{c:>{w[c]}}" for c in cols))
    for r in rows:
        cells = []
        for c in cols:
            v = r.get(c, "")
            cells.append(f"{v:>{w[c]}.2f}" if isinstance(v, float) else f"{v!s:>{w[c]}}")
        print(" | ".join(cells))
    print("res_*_px: the window's typical reprojection residual over the keyframes (median, max) and the health "
          "check's threshold at the end (runtime/vio/health.py)")
    print(f"target per cell: drift <= {TARGET_DRIFT_PCT['range']:g} % with a rangefinder and no reset or divergence; "
          f"<= {TARGET_DRIFT_PCT['baro']:g} % with the barometer only. A straight leg at constant speed does not "
          "observe the scale without a rangefinder (see runtime/vio/backend.py): baro rows of such routes measure "
          "what the initial height held")
    ok = [r for r in rows if math.isfinite(r["drift_pct"])]
    for mode in MODES:
        sub = [r for r in ok if r["mode"] == mode]
        if not sub:
            continue
        d = np.array([r["drift_pct"] for r in sub])
        s = np.array([r["scale_pct"] for r in sub])
        n_all = sum(r["mode"] == mode for r in rows)
        print(f"overall mode={mode}: runs {n_all} ({n_all - len(sub)} never tracked), drift mean {d.mean():.2f} % "
              f"median {np.median(d):.2f} % max {d.max():.2f} %, scale error mean {s.mean():.2f} % "
              f"max {s.max():.2f} %, resets {sum(r['resets'] for r in rows if r['mode'] == mode)}, "
              f"diverged {sum(r['diverged'] for r in rows if r['mode'] == mode)}, "
              f"cells on target {sum(r['target'] for r in rows if r['mode'] == mode)}/{n_all}")
        for grade in sorted({r.get("grade", "?") for r in sub}):
            g = np.array([r["drift_pct"] for r in sub if r.get("grade", "?") == grade])
            print(f"    grade {grade}: runs {len(g)}, drift mean {g.mean():.2f} % max {g.max():.2f} %")
    if ok:
        d = np.array([r["drift_pct"] for r in ok])
        print(f"overall: runs {len(rows)}, drift mean {d.mean():.2f} % max {d.max():.2f} %, "
              f"resets {sum(r['resets'] for r in rows)}")
    print("every reset (a failure, with the estimator's reason):" if any(r.get("reasons") for r in rows)
          else "no resets")
    for r in rows:
        for why in r.get("reasons", []):
            print(f"  {r['flight']} {r['mode']}: reset at {why}")
    fps = np.array([r["fps"] for r in rows])
    # rows saved before the wall clock was recorded (--load-rows) have none
    wall = np.array([r.get("fps_wall", math.nan) for r in rows], float)
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"frames/s (estimator on one core, each flight's resolution): CPU time median {np.median(fps):.1f}, "
          f"min {fps.min():.1f}; "
          f"wall clock median {np.nanmedian(wall) if np.isfinite(wall).any() else math.nan:.1f} "
          f"(load average now {load}: CPU time, but a loaded machine still slows it)")


def _json_object(text: str) -> dict[str, Any]:
    """``--conf``'s type: a JSON object (argparse names the option and this message on anything else)."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not JSON ({exc.msg} at character {exc.pos}): {text!r}") from exc
    if not isinstance(value, dict):
        example = '{"backend": {"lag_s": 100}}'
        raise argparse.ArgumentTypeError(f"expected a JSON object like '{example}', got {text!r}")
    return value


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="2 patterns x clear x 1 seed, 40 s flights")
    ap.add_argument("--flights", nargs="*", type=Path, default=[], help="recorded flights to score")
    ap.add_argument("--no-synthetic", action="store_true", help="score only --flights")
    ap.add_argument("--duration", type=float, default=None, help="synthetic flight length (s); 100 s ~ 1 km")
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--conf", type=_json_object, default={},
                    help='VIO settings over the preset, as JSON: \'{"backend": {"lag_s": 100}}\'')
    ap.add_argument("--modes", nargs="+", choices=list(MODES), default=["range", "baro"],
                    help="altitude sensors used (see above)")
    ap.add_argument("--sim-matrix", action="store_true",
                    help="simulate (cached) and score the route x condition matrix")
    ap.add_argument("--sim-dir", type=Path, default=Path("/tmp/foundloc-bench-vio"), help="cache of simulated flights")
    ap.add_argument("--patterns", nargs="+", default=None, help="sim-matrix routes (eight rectangle lawnmower random)")
    ap.add_argument("--sim-rate-hz", type=float, default=24.0,
                    help="sim-matrix camera rate (640x512 either way; see _sim_matrix for why 12 Hz does not flatter)")
    ap.add_argument("--grades", nargs="+", choices=sorted(SIM_GRADES), default=["industrial"],
                    help="sim-matrix IMU grades")
    ap.add_argument("--calib", nargs="+", choices=["yes", "no"], default=["yes"],
                    help="sim-matrix: flights with (yes) / without (no) an offline accelerometer calibration")
    ap.add_argument("--save-rows", type=Path, default=None, help="append each scored run to this JSON-lines file")
    ap.add_argument("--load-rows", nargs="*", type=Path, default=[],
                    help="JSON-lines files of earlier runs (--save-rows) to print in the same table")
    ap.add_argument("--imu-consistency", nargs="+", type=Path, default=[],
                    help="measure how far each flight's IMU error exceeds its sensor.yaml model (needs truth)")
    ap.add_argument("--scale-sigma", nargs="+", type=Path, default=[],
                    help="the estimator's own scale sigma along each flight beside its true speed error (--modes)")
    ap.add_argument("--takeoff", action="store_true",
                    help="take-off from hover and hard stop: simulated (--takeoff-accels x --seeds) and --flights")
    ap.add_argument("--takeoff-accels", nargs="+", type=float, default=[1.5, 2.5, 4.0],
                    help="--takeoff: peak accelerations (m/s^2) from hover of the simulated flights")
    args = ap.parse_args(argv)
    if args.takeoff:
        from runtime.flight import Flight

        sims = _takeoff_flights(args.sim_dir, args.takeoff_accels, args.seeds or 2, args.duration or 40.0)
        rows = []
        for path in sims + list(args.flights):
            fl = Flight.open(path)
            traj = ((fl.metadata or {}).get("config") or {}).get("trajectory") or {}
            row = takeoff_row(fl, conf_for_flight(make_conf(args.preset, args.conf), fl))
            meta = fl.metadata or {}
            row.update(flight=path.name, accel=traj.get("start_accel_mps2", "-"),
                       seed=meta.get("seed", (meta.get("config") or {}).get("seed", "-")))
            rows.append(row)
            print(f"  {path.name}: init {row['init_s']:.1f} s, scale {row['init_scale_err_pct']:+.1f} %, "
                  f"resets {row['resets']}", flush=True)
        _print_takeoff(rows)
        return 0
    if args.scale_sigma:
        print("speed error and the window's marginal sigma of the speed, at keyframes (see scale_observability)")
        print(f"{'flight':>40} | {'mode':>5} | {'t_s':>6} | {'speed_err_%':>11} | {'sigma_%':>7}")
        for path in args.scale_sigma:
            for mode in args.modes:
                for r in scale_observability(path, mode, preset=args.preset, overrides=args.conf,
                                             duration_s=args.duration):
                    print(f"{r['flight']:>40} | {r['mode']:>5} | {r['t_s']:>6.1f} | {r['speed_err_pct']:>+11.2f} | "
                          f"{r['sigma_pct']:>7.2f}", flush=True)
        return 0
    if args.imu_consistency:
        print("IMU error / sensor.yaml model sigma (1 = consistent), preintegrated from the true state")
        print(f"{'flight':>40} | {'dt_s':>5} | {'rot_err':>9} | {'x model':>7} | {'vel_err':>9} | {'x model':>7}")
        for path in args.imu_consistency:
            for r in imu_consistency(path):
                print(f"{r['flight']:>40} | {r['interval_s']:>5.2f} | {r['rot_err_rad']:>9.2e} | "
                      f"{r['rot_ratio']:>7.1f} | {r['vel_err_mps']:>9.2e} | {r['vel_ratio']:>7.1f}")
        return 0
    rows: list[dict[str, Any]] = []
    for f in args.load_rows:
        rows += [{k: (math.inf if v is None else v) for k, v in json.loads(line).items()}  # inf was saved as null
                 for line in f.read_text().splitlines() if line.strip()]
    if not args.no_synthetic:
        quick = args.quick
        duration = args.duration or (40.0 if quick else 100.0)
        patterns = [Pattern.FIGURE8, Pattern.LAWNMOWER] if quick else list(Pattern)
        conditions = [False] if quick else [False, True]
        seeds = range(args.seeds or (1 if quick else 3))
        gsd = 0.5
        tex = _texture(1000.0, gsd, seed=11)
        cam = PinholeRadTan.from_hfov(640, 512, 100.0, rate_hz=24.0)
        for pattern in patterns:
            for degraded in conditions:
                for seed in seeds:
                    for mode in [m for m in args.modes if m != "baro"] or ["none"]:
                        with_range = MODES[mode][0]
                        conf = make_conf(args.preset, {**args.conf, "use_range": with_range,
                                                       "imu": {"acc_bias_calib": SYNTH_ACC_BIAS}})
                        truth, ev = _synthetic_events(tex, gsd, cam, pattern, duration, seed, degraded, with_range)
                        row = _evaluate(cam, conf, ev, truth)
                        row.update(flight=f"{pattern.value}/{'degraded' if degraded else 'clear'}/s{seed}", mode=mode)
                        rows.append(row)
                        print(f"  {row['flight']} {mode}: drift {row['drift_pct']:.2f} %", flush=True)
    flights = list(args.flights)
    if args.sim_matrix:
        flights += _sim_matrix(args.sim_dir, args.patterns, args.seeds or 3, args.duration or 100.0,
                               args.sim_rate_hz, tuple(args.grades), tuple(c == "yes" for c in args.calib))
    for path in flights:
        from runtime.flight import Flight

        fl = Flight.open(path)
        for mode in args.modes:
            with_range, with_baro = MODES[mode]
            conf = conf_for_flight(make_conf(args.preset, {**args.conf, "use_range": with_range,
                                                           "use_baro": with_baro}), fl)
            row = _evaluate(fl.camera, conf, flight_events(fl, use_range=with_range, use_baro=with_baro),
                            _flight_truth(fl))
            row.update(flight=path.name, mode=mode, **flight_cell(fl))
            rows.append(row)
            if args.save_rows is not None:
                with args.save_rows.open("a") as f:
                    f.write(json.dumps({k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                                        for k, v in row.items()}) + "\n")
            print(f"  {path.name} {mode}: drift {row['drift_pct']:.2f} %, resets {row['resets']}, "
                  f"init {row['init_s']:.1f} s", flush=True)
            for why in row["reasons"]:
                print(f"    reset at {why}", flush=True)
    if rows:
        _print(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
