"""Flight routes: the paper's Pattern Eight and Pattern Rectangle, a lawnmower survey and random smooth
routes, placed inside the map and turned into a C4 time-parametrised spline with analytic derivatives.

A route is built as a dense planar polyline, resampled at constant speed, smoothed with a Gaussian in time
(so corners become smooth turns and acceleration is continuous), given an altitude profile and interpolated
by a quintic B-spline: position, velocity, acceleration and jerk are the spline and its derivatives.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import BSpline, make_interp_spline
from scipy.ndimage import gaussian_filter1d

from mapbuild.errors import InputError
from mapbuild.simulate.config import Pattern, TrajectoryConf
from runtime.errors import ConfigError
from runtime.frames import GRAVITY_MPS2

F64 = NDArray[Any]  # numpy dtype algebra defeats mypy here; float64 by convention

EIGHT_LENGTH_M = 880.0
RECTANGLE_LENGTH_M = 1000.0
_DT = 0.05  # route sampling before the spline fit (s)


@dataclass(frozen=True)
class Area:
    """An axis-aligned rectangle in ENU metres (the map's extent shrunk by the margin)."""

    xmin: float
    xmax: float
    ymin: float
    ymax: float

    @property
    def size(self) -> tuple[float, float]:
        return self.xmax - self.xmin, self.ymax - self.ymin

    def contains(self, xy: F64, tol: float = 1e-6) -> NDArray[np.bool_]:
        return ((xy[:, 0] >= self.xmin - tol) & (xy[:, 0] <= self.xmax + tol)
                & (xy[:, 1] >= self.ymin - tol) & (xy[:, 1] <= self.ymax + tol))


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Position of the body in ENU as a quintic spline of time (s, from 0 to ``duration``)."""

    spline: BSpline
    duration: float
    info: dict[str, Any] = field(default_factory=dict)

    def position(self, t: F64) -> F64:
        return np.asarray(self.spline(t), dtype=float)

    def derivative(self, t: F64, order: int) -> F64:
        return np.asarray(self.spline(t, nu=order), dtype=float)


# --- shapes (centred at 0, one loop) ----------------------------------------------------------------------
def _arc(cx: float, cy: float, r: float, a0: float, a1: float, ds: float) -> F64:
    n = max(2, int(abs(a1 - a0) * r / ds) + 1)
    a = np.linspace(a0, a1, n)
    return np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], axis=1)


def _line(p0: F64, p1: F64, ds: float) -> F64:
    n = max(2, int(np.linalg.norm(p1 - p0) / ds) + 1)
    return np.linspace(p0, p1, n)


def _polyline_length(P: F64) -> float:
    return float(np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1)))


def eight_shape(length_m: float) -> tuple[F64, float]:
    """Lemniscate of Gerono x = A sin u, y = A sin u cos u (lobes left and right), scaled to ``length_m``.
    Returns the closed polyline and its smallest turn radius."""
    u = np.linspace(0.0, 2 * math.pi, 4000, endpoint=False)
    P = np.stack([np.sin(u), np.sin(u) * np.cos(u)], axis=1)
    L1 = _polyline_length(np.vstack([P, P[:1]]))
    A = length_m / L1
    # Curvature of the unit curve, to report the tightest turn.
    dx, dy = np.cos(u), np.cos(2 * u)
    ddx, ddy = -np.sin(u), -2 * np.sin(2 * u)
    kappa = np.abs(dx * ddy - dy * ddx) / (dx * dx + dy * dy) ** 1.5
    return A * P, float(A / kappa.max())


def rectangle_shape(length_m: float, aspect: float = 1.5) -> tuple[F64, float]:
    """Rounded rectangle with side ratio ``aspect`` and corner radius 4 % of the perimeter."""
    r = 0.04 * length_m
    # Perimeter = 2 (a + b) - (8 - 2 pi) r with a = aspect * b.
    b = (length_m + (8 - 2 * math.pi) * r) / (2 * (1 + aspect))
    a = aspect * b
    hx, hy = a / 2 - r, b / 2 - r
    ds = 1.0
    parts = [
        _line(np.array([-hx, -b / 2]), np.array([hx, -b / 2]), ds), _arc(hx, -hy, r, -math.pi / 2, 0, ds),
        _line(np.array([a / 2, -hy]), np.array([a / 2, hy]), ds), _arc(hx, hy, r, 0, math.pi / 2, ds),
        _line(np.array([hx, b / 2]), np.array([-hx, b / 2]), ds), _arc(-hx, hy, r, math.pi / 2, math.pi, ds),
        _line(np.array([-a / 2, hy]), np.array([-a / 2, -hy]), ds), _arc(-hx, -hy, r, math.pi, 1.5 * math.pi, ds),
    ]
    return np.vstack([p[:-1] for p in parts]), r


def lawnmower_shape(w: float, h: float, spacing: float, loops: int) -> tuple[F64, float]:
    """Serpentine survey of a w x h box (centred at 0) with lines along x and U-turns of radius
    ``spacing / 2``. Each further pass flies lines half-way between the previous pass's lines, reached by a
    ferry leg outside the box back to the first line."""
    r = spacing / 2
    x0, x1 = -w / 2 + r, w / 2 - r
    if x1 - x0 < 2 * r:
        raise ConfigError("--pattern lawnmower", f"the survey area ({w:.0f} m wide) is too small for "
                                                 f"{spacing:.0f} m line spacing")
    n = max(2, int((h - spacing) // spacing) + 1)
    ys0 = -((n - 1) * spacing) / 2 + np.arange(n) * spacing
    pts: list[F64] = []
    direction = 1
    for k in range(loops):
        ys = ys0 if k % 2 == 0 else (ys0 + spacing / 2)[: n - 1]
        if k > 0:
            # Ferry outside the box from the previous pass's end down to this pass's first line.
            end = pts[-1][-1]
            side = x1 + r if direction > 0 else x0 - r
            pts.append(np.vstack([_line(end, np.array([side, end[1]]), 1.0)[:-1],
                                  _line(np.array([side, end[1]]), np.array([side, ys[0]]), 1.0)[:-1]]))
            direction = -1 if side > 0 else 1
        for i, y in enumerate(ys):
            xa, xb = (x0, x1) if direction > 0 else (x1, x0)
            pts.append(_line(np.array([xa, y]), np.array([xb, y]), 1.0)[:-1])
            if i + 1 < len(ys):
                cy = (y + ys[i + 1]) / 2
                a0, a1 = (-math.pi / 2, math.pi / 2) if direction > 0 else (-math.pi / 2, -1.5 * math.pi)
                pts.append(_arc(xb, cy, r, a0, a1, 1.0)[:-1])
                direction = -direction
        pts.append(np.array([[xb, ys[-1]]]))
    return np.vstack(pts), r


def random_route(area: Area, length_m: float, rng: np.random.Generator) -> F64:
    """Random walk of straight legs (80-250 m) with turns of at most 110 degrees, kept inside ``area``."""
    w, h = area.size
    p = np.array([rng.uniform(area.xmin + 0.2 * w, area.xmax - 0.2 * w),
                  rng.uniform(area.ymin + 0.2 * h, area.ymax - 0.2 * h)])
    heading = rng.uniform(-math.pi, math.pi)
    way = [p.copy()]
    total = 0.0
    scale = min(1.0, min(w, h) / 300.0)
    while total < length_m:
        for _ in range(100):
            dh = rng.uniform(-math.radians(110), math.radians(110))
            leg = rng.uniform(80.0, 250.0) * scale
            q = p + leg * np.array([math.cos(heading + dh), math.sin(heading + dh)])
            if area.xmin <= q[0] <= area.xmax and area.ymin <= q[1] <= area.ymax:
                break
        else:
            # Cornered: head back towards the centre.
            c = np.array([(area.xmin + area.xmax) / 2, (area.ymin + area.ymax) / 2])
            q = p + 0.5 * (c - p)
            dh = math.atan2(q[1] - p[1], q[0] - p[0]) - heading
        heading += dh
        total += float(np.linalg.norm(q - p))
        way.append(q)
        p = q
    return np.vstack([_line(a, b, 1.0)[:-1] for a, b in zip(way[:-1], way[1:], strict=True)] + [way[-1][None]])


# --- placement -------------------------------------------------------------------------------------------
def _rot(P: F64, ang: float) -> F64:
    c, s = math.cos(ang), math.sin(ang)
    return P @ np.array([[c, s], [-s, c]])


def place(P: F64, area: Area, conf: TrajectoryConf, rng: np.random.Generator) -> tuple[F64, float, float]:
    """Rotate and translate the shape into ``area`` (random by seed unless given); shrink it if it does not
    fit and ``scale_to_fit``. Returns the placed polyline, the scale applied and the rotation (rad)."""
    aw, ah = area.size
    angles = [math.radians(conf.rotation_deg)] if conf.rotation_deg is not None else \
        [rng.uniform(0, 2 * math.pi)] + list(np.linspace(0, math.pi, 12, endpoint=False))

    def fit_scale(ang: float) -> float:
        Q = _rot(P, ang)
        ext = Q.max(0) - Q.min(0)
        return float(min(aw / max(ext[0], 1e-9), ah / max(ext[1], 1e-9)))

    scales = [fit_scale(a) for a in angles]
    if scales[0] >= 1.0:
        ang, scale = angles[0], 1.0
    else:
        i = int(np.argmax(scales))
        ang, scale = angles[i], min(1.0, scales[i])
    Q = _rot(P, ang) * scale
    lo, hi = Q.min(0), Q.max(0)
    if conf.center_enu is not None:
        c = np.asarray(conf.center_enu, float) - (lo + hi) / 2
        Q = Q + c
    else:
        Q = Q + np.array([rng.uniform(area.xmin - lo[0], max(area.xmin - lo[0], area.xmax - hi[0])),
                          rng.uniform(area.ymin - lo[1], max(area.ymin - lo[1], area.ymax - hi[1]))])
    return Q, scale, ang


# --- route to spline -----------------------------------------------------------------------------------------
def _resample(P: F64, ds: float) -> F64:
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    keep = np.concatenate([[True], seg > 1e-9])
    s, P = s[keep], P[keep]
    si = np.arange(0.0, s[-1], ds)
    return np.stack([np.interp(si, s, P[:, 0]), np.interp(si, s, P[:, 1])], axis=1)


def _hover_start(xy: F64, hover_s: float, accel: float, v: float) -> F64:
    """Re-time a constant-speed route so that it starts with ``hover_s`` of hover and a smooth (quintic)
    acceleration to cruise speed with peak ``accel``."""
    ramp_s = max(1.875 * v / accel, 1.0)
    n_extra = int((hover_s + ramp_s) / _DT) + 1
    tt = np.arange(len(xy) + n_extra) * _DT
    speed = v * _smoothstep5((tt - hover_s) / ramp_s)
    tau = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * _DT)]) / v  # route time reached
    tau = tau[tau <= (len(xy) - 1) * _DT]
    grid = np.arange(len(xy)) * _DT
    return np.stack([np.interp(tau, grid, xy[:, 0]), np.interp(tau, grid, xy[:, 1])], axis=1)


def _hover_end(xy: F64, hover_s: float, decel: float, v: float) -> F64:
    """Re-time a constant-speed route of the same duration so that it ends with a smooth (quintic) stop of peak
    deceleration ``decel`` and ``hover_s`` of hover where the stop brought it."""
    ramp_s = max(1.875 * v / decel, 0.2)
    tt = np.arange(len(xy)) * _DT
    t_stop = tt[-1] - hover_s - ramp_s
    if t_stop <= 0:
        raise ConfigError("--end-hover", f"the flight ({tt[-1]:.1f} s) is too short for a {ramp_s:.1f} s stop and "
                                         f"{hover_s:g} s of hover")
    speed = v * (1.0 - _smoothstep5((tt - t_stop) / ramp_s))
    tau = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * _DT)]) / v  # route time reached
    grid = tt
    return np.stack([np.interp(tau, grid, xy[:, 0]), np.interp(tau, grid, xy[:, 1])], axis=1)


def _smoothstep5(x: F64) -> F64:
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (10 - 15 * x + 6 * x * x)


def build(conf: TrajectoryConf, area: Area, footprint_m: float, rng: np.random.Generator) -> Trajectory:
    """The route for ``conf`` inside ``area`` (ENU). ``footprint_m``: the frame's ground width at the start
    altitude (sets the lawnmower spacing)."""
    v = float(conf.speed_mps)
    if not (0.5 <= v <= 40.0):
        raise ConfigError("--speed", f"{v} m/s is outside 0.5..40 m/s")
    if conf.altitude_m <= 2.0:
        raise ConfigError("--altitude", f"{conf.altitude_m} m is too low (needs > 2 m above ground)")
    if conf.loops < 1:
        raise ConfigError("--loops", "must be at least 1")
    aw, ah = area.size
    if aw <= 0 or ah <= 0:
        raise InputError("--ortho", f"the map is smaller than twice the {conf.margin_m} m margin",
                         hint="use a bigger map or a smaller margin")
    r_min = v * v / (GRAVITY_MPS2 * math.tan(math.radians(conf.max_tilt_deg)))
    closed = conf.pattern in (Pattern.EIGHT, Pattern.RECTANGLE)
    info: dict[str, Any] = {"pattern": conf.pattern.value}
    if conf.pattern in (Pattern.EIGHT, Pattern.RECTANGLE):
        nominal = conf.length_m or (EIGHT_LENGTH_M if conf.pattern is Pattern.EIGHT else RECTANGLE_LENGTH_M)
        shape, radius = eight_shape(nominal) if conf.pattern is Pattern.EIGHT else rectangle_shape(nominal)
    elif conf.pattern is Pattern.LAWNMOWER:
        spacing = conf.lawnmower_spacing_m or 0.6 * footprint_m
        if conf.lawnmower_area_m is not None:
            w, h = conf.lawnmower_area_m
        else:
            w, h = min(max(aw, ah), 600.0), min(min(aw, ah), 400.0)
        shape, radius = lawnmower_shape(w, h, spacing, conf.loops)
        info["spacing_m"] = spacing
        nominal = _polyline_length(shape)
    else:
        dur = conf.duration_s or 120.0
        shape = random_route(area, v * dur + 4 * v * conf.smoothing_s, rng)
        radius, nominal = math.inf, _polyline_length(shape)
    if conf.pattern is Pattern.RANDOM:
        placed, scale, ang = shape, 1.0, 0.0
    else:
        placed, scale, ang = place(shape, area, conf, rng)
        if scale < 1.0 and not conf.scale_to_fit:
            raise InputError("--ortho", f"the {conf.pattern.value} pattern ({nominal:.0f} m) does not fit the "
                                        f"map ({aw:.0f} x {ah:.0f} m inside the margin)",
                             hint="use a bigger map or allow scaling")
        if radius * scale < r_min:
            raise InputError("--ortho", f"the map ({aw:.0f} x {ah:.0f} m) is too small for the "
                                        f"{conf.pattern.value} pattern at {v:g} m/s: its turns would need a radius "
                                        f"of {r_min:.0f} m but only {radius * scale:.0f} m fit",
                             hint="lower --speed or use a bigger map")
    info.update(scale=float(scale), rotation_deg=float(math.degrees(ang)),
                loop_length_m=float(_polyline_length(placed)
                                    + (np.linalg.norm(placed[-1] - placed[0]) if closed else 0)))
    ds = v * _DT
    if closed:
        loop = _resample(np.vstack([placed, placed[:1]]), ds)
        n = len(loop)
        phase = conf.start_phase if conf.start_phase is not None else float(rng.uniform(0, 1))
        k0 = int(phase * n) % n
        loop = np.roll(loop, -k0, axis=0)
        pad = int(4 * conf.smoothing_s / _DT) + 2
        reps = conf.loops + 2 * (pad // n + 1)
        tiled = np.tile(loop, (reps, 1))
        off = (pad // n + 1) * n
        xy_all = gaussian_filter1d(tiled, conf.smoothing_s / _DT, axis=0, mode="nearest")
        xy = xy_all[off: off + conf.loops * n + 1]
        info["start_phase"] = phase
    else:
        path = _resample(placed, ds)
        pad = int(4 * conf.smoothing_s / _DT) + 2
        d0 = path[1] - path[0]
        d1 = path[-1] - path[-2]
        pre = path[0] - d0 * np.arange(pad, 0, -1)[:, None]
        post = path[-1] + d1 * np.arange(1, pad + 1)[:, None]
        full = np.vstack([pre, path, post])
        xy = gaussian_filter1d(full, conf.smoothing_s / _DT, axis=0, mode="nearest")[pad: pad + len(path)]
    if conf.start_hover_s > 0:
        if conf.start_accel_mps2 <= 0:
            raise ConfigError("--takeoff-accel", f"{conf.start_accel_mps2} m/s^2 must be positive")
        xy = _hover_start(xy, conf.start_hover_s, conf.start_accel_mps2, v)
        info.update(start_hover_s=conf.start_hover_s, start_accel_mps2=conf.start_accel_mps2)
    t = np.arange(len(xy)) * _DT
    if conf.duration_s is not None:
        keep = t <= conf.duration_s + 1e-9
        t, xy = t[keep], xy[keep]
    if len(t) < 12:
        raise ConfigError("--duration", "the flight would be shorter than 0.6 s")
    if conf.end_hover_s > 0:
        if conf.end_decel_mps2 <= 0:
            raise ConfigError("--stop-decel", f"{conf.end_decel_mps2} m/s^2 must be positive")
        xy = _hover_end(xy, conf.end_hover_s, conf.end_decel_mps2, v)
        info.update(end_hover_s=conf.end_hover_s, end_decel_mps2=conf.end_decel_mps2)
    T = float(t[-1])
    z = np.full(len(t), float(conf.altitude_m))
    if conf.climb_to_m is not None and conf.climb_to_m != conf.altitude_m:
        dz = conf.climb_to_m - conf.altitude_m
        t_climb = max(abs(dz) / conf.climb_rate_mps * 1.875, 2.0)  # 1.875: peak rate of the quintic step
        t1 = 0.2 * T
        if t1 + t_climb > 0.95 * T:
            t_climb = max(0.75 * T, 1.0)
            t1 = 0.1 * T
        z = z + dz * _smoothstep5((t - t1) / t_climb)
        info["climb"] = {"from_m": conf.altitude_m, "to_m": conf.climb_to_m, "start_s": t1, "duration_s": t_climb}
    P3 = np.column_stack([xy, z])
    inside = area.contains(P3[:, :2], tol=1.0)
    if not inside.all():
        raise InputError("--ortho", "the route leaves the map; use a bigger map or a smaller pattern")
    spline = make_interp_spline(t, P3, k=5)
    info["duration_s"] = T
    info["path_length_m"] = float(np.sum(np.linalg.norm(np.diff(P3, axis=0), axis=1)))
    return Trajectory(spline, T, info)
