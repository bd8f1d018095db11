"""Appearance: the drone sees a changed world, the map stays as it is.

The paper's "in-the-wild" axes are parameterised, composable transforms (:class:`AppearanceParams`). The
named conditions (season, light, weather, style) are presets of those parameters; presets compose by adding
their deviations from neutral, scaled by ``AppearanceConf.strength``. Transforms that belong to the world
(vegetation colour, snow, cloud shadows, wet ground) are applied once to the map raster with noise fields in
map coordinates, so they stay put from frame to frame; the others (exposure, white balance, haze, rain,
camera response) are applied per frame in camera space.

Documented ranges (neutral value first):
    veg_hue_shift_deg 0 [-40, 40]      hue rotation of vegetation (negative: towards yellow/brown)
    veg_saturation 1 [0.4, 1.6]        saturation factor of vegetation
    veg_brightness 1 [0.7, 1.3]        brightness factor of vegetation
    autumn_patches 0 [0, 1]            share of vegetation turned orange/red, in 30-80 m patches
    snow_cover 0 [0, 0.6]              share of the ground under snow, in patches ("sparse snow")
    wet_darkening 0 [0, 0.3]           darkening of wet ground (rain)
    exposure_ev 0 [-2, 1.5]            exposure error after auto exposure (stops)
    gamma 1 [0.7, 1.4]                 extra tone gamma (> 1 darker mid-tones)
    wb_mired_shift 0 [-120, 150]       illuminant vs white balance (positive: warmer, low sun)
    cloud_shadow_cover 0 [0, 0.6]      share of the ground in cloud shadow
    cloud_shadow_depth 0 [0, 0.7]      light lost inside a cloud shadow
    cloud_shadow_scale_m 150 [50, 500] size of cloud shadows
    sun_gradient 0 [0, 0.5]            brightness fall-off across the frame (low sun, sky glare side)
    haze_beta_per_m 0 [0, 2.6e-3]      extinction (3.912 / visibility): 2.6e-3 is 1.5 km visibility
    contrast 1 [0.5, 1.2]              contrast around the mean (overcast flattening)
    saturation 1 [0.5, 1.3]            global saturation
    rain_streaks 0 [0, 1]              density of rain streaks
    sharpen 0 [0, 1.5]                 unsharp-mask amount (a drone camera is sharper than a satellite)
    blur_sigma_px 0 [0, 1.5]           optical blur
    color_response 0 [0, 1]            blend towards a typical drone camera colour matrix and tone curve
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from mapbuild.simulate.config import AppearanceConf, Light, Season, Style, Weather

F32 = NDArray[Any]  # float32 images by convention


@dataclass(frozen=True)
class AppearanceParams:
    veg_hue_shift_deg: float = 0.0
    veg_saturation: float = 1.0
    veg_brightness: float = 1.0
    autumn_patches: float = 0.0
    snow_cover: float = 0.0
    wet_darkening: float = 0.0
    exposure_ev: float = 0.0
    gamma: float = 1.0
    wb_mired_shift: float = 0.0
    cloud_shadow_cover: float = 0.0
    cloud_shadow_depth: float = 0.0
    cloud_shadow_scale_m: float = 150.0
    sun_gradient: float = 0.0
    haze_beta_per_m: float = 0.0
    contrast: float = 1.0
    saturation: float = 1.0
    rain_streaks: float = 0.0
    sharpen: float = 0.0
    blur_sigma_px: float = 0.0
    color_response: float = 0.0


NEUTRAL = AppearanceParams()

SEASON: dict[Season, dict[str, float]] = {
    Season.AS_MAPPED: {},
    Season.GREEN: {"veg_hue_shift_deg": 6.0, "veg_saturation": 1.35, "veg_brightness": 1.05},
    Season.DRY: {"veg_hue_shift_deg": -28.0, "veg_saturation": 0.6, "veg_brightness": 1.15},
    Season.AUTUMN: {"veg_hue_shift_deg": -12.0, "veg_saturation": 1.1, "autumn_patches": 0.55},
    Season.SNOW: {"snow_cover": 0.35, "veg_saturation": 0.55, "veg_brightness": 0.85, "wb_mired_shift": -30.0},
}
LIGHT: dict[Light, dict[str, float]] = {
    Light.NOON: {},
    Light.BRIGHT: {"exposure_ev": 0.8, "gamma": 0.9, "contrast": 1.08},
    Light.DIM: {"exposure_ev": -1.5, "gamma": 1.1, "wb_mired_shift": -20.0},
    Light.LOW_SUN: {"exposure_ev": -0.7, "wb_mired_shift": 110.0, "sun_gradient": 0.35, "gamma": 1.1,
                    "contrast": 1.1},
    Light.CLOUD_SHADOWS: {"cloud_shadow_cover": 0.4, "cloud_shadow_depth": 0.55, "cloud_shadow_scale_m": 90.0},
    # Civil twilight: only blue skylight, no shadows; auto exposure runs out of range (under-exposed, high
    # gain: the shot noise of few photo-electrons), flat and desaturated.
    Light.DUSK: {"exposure_ev": -0.9, "gamma": 1.1, "wb_mired_shift": -70.0, "contrast": 0.8,
                 "saturation": 0.6},
}
WEATHER: dict[Weather, dict[str, float]] = {
    Weather.CLEAR: {},
    Weather.HAZE: {"haze_beta_per_m": 1.6e-3, "saturation": 0.85},
    Weather.OVERCAST: {"contrast": 0.7, "saturation": 0.75, "exposure_ev": -0.4, "wb_mired_shift": -40.0},
    Weather.RAIN: {"contrast": 0.8, "saturation": 0.8, "exposure_ev": -0.3, "wet_darkening": 0.15,
                   "haze_beta_per_m": 1.0e-3, "rain_streaks": 0.6, "wb_mired_shift": -30.0},
}
STYLE: dict[Style, dict[str, float]] = {
    Style.SATELLITE: {},
    Style.CAMERA: {"sharpen": 0.6, "color_response": 0.7},
}


def params_for(conf: AppearanceConf) -> AppearanceParams:
    """Compose the condition presets: each adds its deviation from neutral, scaled by ``conf.strength``."""
    values = dataclasses.asdict(NEUTRAL)
    for table, key in ((SEASON, conf.season), (LIGHT, conf.light), (WEATHER, conf.weather), (STYLE, conf.style)):
        for name, v in table[key].items():  # type: ignore[index]
            if name == "cloud_shadow_scale_m":
                values[name] = v
            else:
                values[name] += conf.strength * (v - getattr(NEUTRAL, name))
    return AppearanceParams(**values)


# --- noise fields in world (map pixel) coordinates ----------------------------------------------------------
def noise_field(shape: tuple[int, int], scale_px: float, rng: np.random.Generator, octaves: int = 3) -> F32:
    """Smooth zero-mean, unit-std random field with features about ``scale_px`` across (fractal sum)."""
    h, w = shape
    out = np.zeros(shape, np.float32)
    amp, s = 1.0, max(scale_px, 2.0)
    for _ in range(octaves):
        gh, gw = max(2, int(math.ceil(h / s)) + 2), max(2, int(math.ceil(w / s)) + 2)
        g = rng.standard_normal((gh, gw)).astype(np.float32)
        up = cv2.resize(g, (int(gw * s), int(gh * s)), interpolation=cv2.INTER_CUBIC)[:h, :w]
        if up.shape != shape:
            up = cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
        out += amp * up
        amp *= 0.5
        s /= 2.0
    out -= out.mean()
    return out / (out.std() + 1e-6)


def _soft_threshold(field: F32, cover: float, softness: float = 0.35) -> F32:
    """Mask (0..1) covering about ``cover`` of the area, with soft edges."""
    if cover <= 0:
        return np.zeros_like(field)
    thr = float(np.quantile(field, 1.0 - min(cover, 0.999)))
    return np.clip((field - thr) / softness + 0.5, 0.0, 1.0).astype(np.float32)


def vegetation_mask(rgb: F32) -> F32:
    """Soft vegetation mask from the excess-green index (2G - R - B) / (R + G + B)."""
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    exg = (2 * g - r - b) / (r + g + b + 1e-3)
    return np.clip((exg - 0.02) / 0.12, 0.0, 1.0).astype(np.float32)


def apply_world(rgb8: NDArray[np.uint8], p: AppearanceParams, gsd_m: float,
                rng: np.random.Generator) -> NDArray[np.uint8]:
    """World-space transforms on the map raster (RGB uint8 -> RGB uint8)."""
    if (p.veg_hue_shift_deg == 0 and p.veg_saturation == 1 and p.veg_brightness == 1 and p.autumn_patches == 0
            and p.snow_cover == 0 and p.wet_darkening == 0 and p.cloud_shadow_cover == 0):
        return rgb8
    img: F32 = rgb8.astype(np.float32) / 255.0
    shape = img.shape[:2]
    veg = vegetation_mask(img)
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)  # float: H in degrees [0, 360)
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    # Plants are yellow-green to green (hue 45-160 deg); dark cyan-blue water with a little excess green is not.
    veg = veg * np.clip((h - 40.0) / 10.0, 0.0, 1.0) * np.clip((165.0 - h) / 10.0, 0.0, 1.0)
    h = h + veg * p.veg_hue_shift_deg
    if p.autumn_patches > 0:
        # Foliage turns (trees: dark vegetation), grass only yellows (the hue shift above).
        crowns = veg * np.clip((0.42 - v) / 0.15, 0.0, 1.0)
        patches = _soft_threshold(noise_field(shape, 30.0 / gsd_m, rng), p.autumn_patches, 0.6) * crowns
        target = 32.0 + 10.0 * noise_field(shape, 6.0 / gsd_m, rng)  # yellow-orange to red-brown
        h = h * (1 - patches) + target * patches
        s = s * (1 + 0.25 * patches)
        v = v * (1 + 0.25 * patches)
    s = s * (1 + veg * (p.veg_saturation - 1))
    v = v * (1 + veg * (p.veg_brightness - 1))
    hsv = np.stack([np.mod(h, 360.0), np.clip(s, 0, 1), np.clip(v, 0, 1)], axis=-1).astype(np.float32)
    img = np.asarray(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB), dtype=np.float32)
    s = hsv[..., 1]
    if p.wet_darkening > 0:
        img = img * (1 - p.wet_darkening) ** (1.0 + 0.5 * (1 - img))
    if p.snow_cover > 0:
        # Sparse snow: many small soft-edged patches, more on bright open ground, none on water or in dark
        # crowns; it is thin, so the ground's texture shows through.
        lum = img.mean(axis=-1)
        f = noise_field(shape, 20.0 / gsd_m, rng) + 0.35 * noise_field(shape, 4.0 / gsd_m, rng, octaves=2)
        m = _soft_threshold(f.astype(np.float32), p.snow_cover, 0.5)
        grey = np.clip((0.15 - s) / 0.1, 0.0, 1.0)  # roads, roofs: cleared or melted first
        m *= np.clip((lum - 0.22) / 0.15, 0.0, 1.0) * (1.0 - 0.7 * grey)
        snow = np.array([0.90, 0.92, 0.96], np.float32) * (0.78 + 0.45 * lum[..., None])
        img = img * (1 - 0.92 * m[..., None]) + snow * (0.92 * m[..., None])
    if p.cloud_shadow_cover > 0 and p.cloud_shadow_depth > 0:
        sh = _soft_threshold(noise_field(shape, p.cloud_shadow_scale_m / gsd_m, rng, octaves=2),
                             p.cloud_shadow_cover, 0.8)
        sh = cv2.GaussianBlur(sh, (0, 0), max(1.0, 8.0 / gsd_m))
        tint = np.array([0.92, 0.97, 1.08], np.float32)  # skylight-lit shadows are bluish
        img = img * (1 - p.cloud_shadow_depth * sh[..., None] * tint)
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


# --- camera space ----------------------------------------------------------------------------------------------
def mired_gains(shift: float) -> NDArray[np.float32]:
    """Approximate RGB gains of an illuminant ``shift`` mired warmer than the white balance."""
    k = shift / 100.0
    g = np.array([1.0 + 0.20 * k, 1.0, 1.0 - 0.28 * k], np.float32)
    return np.clip(g, 0.3, 2.0) / float(np.clip(g, 0.3, 2.0).mean())


# A typical small-sensor camera's colour response relative to satellite imagery (more saturated, warm greens).
_CAMERA_MATRIX = np.array([[1.12, -0.08, -0.04], [-0.05, 1.10, -0.05], [-0.03, -0.12, 1.15]], np.float32)


def color_matrix(p: AppearanceParams) -> F32:
    """3x3 linear-light colour response (identity for the satellite style)."""
    return np.asarray((1 - p.color_response) * np.eye(3) + p.color_response * _CAMERA_MATRIX, np.float32)


def contrast_saturation(srgb: F32, p: AppearanceParams) -> F32:
    out = srgb
    if p.saturation != 1:
        s = p.saturation
        out = cv2.transform(out, np.asarray(s * np.eye(3) + (1 - s) / 3.0, np.float32))
    if p.contrast != 1:
        mean = float(out.mean())
        out = mean + (out - mean) * p.contrast
    if p.color_response > 0:
        # Gentle S-shaped tone curve of a camera's picture profile.
        x = np.clip(out, 0, 1)
        s = x * x * (3 - 2 * x)
        out = out + 0.25 * p.color_response * (s - x)
    return out.astype(np.float32)


def sharpen(img: F32, p: AppearanceParams) -> F32:
    out = img
    if p.blur_sigma_px > 0:
        out = cv2.GaussianBlur(out, (0, 0), p.blur_sigma_px)
    if p.sharpen > 0:
        blur = cv2.GaussianBlur(out, (0, 0), 1.2)
        out = out + p.sharpen * (out - blur)
    return out


def rain_layer(shape: tuple[int, int], p: AppearanceParams, rng: np.random.Generator) -> F32:
    """Bright, blurred, slanted streaks (rain drops crossing the exposure), per frame."""
    h, w = shape
    layer = np.zeros((h, w), np.float32)
    n = int(p.rain_streaks * 2.0e-3 * h * w / 10)
    if n == 0:
        return layer
    ang = math.radians(rng.normal(10.0, 3.0))
    x = rng.uniform(0, w, n)
    y = rng.uniform(0, h, n)
    length = rng.uniform(0.02, 0.06, n) * h
    inten = rng.uniform(0.15, 0.45, n)
    for xi, yi, li, ii in zip(x, y, length, inten, strict=True):
        p0 = (int(xi), int(yi))
        p1 = (int(xi + li * math.sin(ang)), int(yi + li * math.cos(ang)))
        cv2.line(layer, p0, p1, float(ii), 1, cv2.LINE_AA)
    return cv2.GaussianBlur(layer, (0, 0), 0.8)
