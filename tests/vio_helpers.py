"""Helpers shared by the VIO tests: a real orthophoto texture and synthetic flights over it."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from runtime.camera import PinholeRadTan
from runtime.vio.synthetic import GroundRenderer, ImuNoise, Pattern, imu_samples, make_trajectory


def load_texture(path: Path) -> tuple[np.ndarray, float]:
    """Grayscale crop of the largest fully valid part of the pix4d orthophoto, and its GSD (m/px)."""
    import rasterio

    with rasterio.open(path) as ds:
        a = ds.read()
        gsd = float(ds.res[0])
    rgb = np.ascontiguousarray(np.moveaxis(a[:3], 0, -1)[80:678, 30:626])
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), gsd


def camera() -> PinholeRadTan:
    return PinholeRadTan.from_hfov(640, 512, 90.0, rate_hz=24.0)


def flight_events(texture: np.ndarray, gsd: float, *, pattern: Pattern = Pattern.FIGURE8, duration_s: float = 20.0,
                  altitude: float = 50.0, seed: int = 0, with_range: bool = True, imu_noise: bool = True,
                  hover_s: float = 1.5, with_baro: bool = False, acc_bias: tuple[float, float, float] = (0, 0, 0),
                  ramp_s: float = 3.0, t_start: float = 0.0, weave_m: float = 8.0):
    """Yield (kind, t_ns, payload) for a synthetic flight, and return (trajectory, renderer) first.

    ``t_start``: the sensors start that far into the trajectory (with ``hover_s=0`` and a tiny ``ramp_s``,
    a start in steady cruise)."""
    cam = camera()
    traj = make_trajectory(pattern, duration_s=t_start + duration_s + 1, altitude=altitude, hover_s=hover_s,
                           ramp_s=ramp_s, seed=seed, weave_m=weave_m)
    rend = GroundRenderer(texture, gsd, cam)
    t_imu, g, acc = imu_samples(traj, 200.0, ImuNoise(acc_bias=acc_bias) if imu_noise else None, seed=seed)
    rng = np.random.default_rng(seed)

    def events():
        ti = int(np.searchsorted(t_imu, int(round(t_start * 1e9))))
        for tf in np.arange(t_start, t_start + duration_s, 1 / cam.rate_hz):
            tn = int(round(tf * 1e9))
            while ti < len(t_imu) and t_imu[ti] <= tn:
                yield "imu", int(t_imu[ti]), (g[ti], acc[ti])
                ti += 1
            T = traj.pose(tf)
            if with_range:
                yield "range", tn, float(T[2, 3] / T[2, 2] + rng.normal(0, 0.05))
            if with_baro:  # altitude over the take-off ground (the plane z = 0), noisy
                yield "baro", tn, float(T[2, 3] + rng.normal(0, 0.15))
            yield "frame", tn, rend.render(T, noise_sigma=1.0, rng=rng)

    return traj, rend, events()


def fly_flight(vio: object, fl: object, *, use_range: bool) -> tuple[dict[str, float], int]:
    """Feed an opened flight's events to ``vio`` (a VioEstimator) and score its tracked poses against the
    flight's ground truth: (drift report, number of scored frames)."""
    from runtime.types import VioStatus
    from runtime.vio.metrics import drift
    from runtime.vio.pipeline import flight_events

    gt = fl.groundtruth  # type: ignore[attr-defined]
    assert gt is not None
    est, truth = [], []
    for kind, t, payload in flight_events(fl, use_range=use_range, use_baro=True):
        e = vio.feed(kind, t, payload)  # type: ignore[attr-defined]
        if e is not None and e.status in (VioStatus.TRACKING, VioStatus.DEGRADED):
            est.append(e.T_odom_body[:3, 3])
            truth.append(gt.p_enu[min(int(np.searchsorted(gt.t_ns, t)), len(gt.t_ns) - 1)])
    rep = drift(np.array(est), np.array(truth))
    return {"drift_pct": rep.drift_pct, "scale_pct": rep.scale_err_pct}, len(est)
