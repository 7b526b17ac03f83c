"""Domain randomisation of the CVGL renders, and the held-out styles.

`draw(town, rng, frames)` gives one episode's appearance: a concrete style for
scene.build_scene (layout jitter around the town's style, colours, markings,
sky, sun, ambient light, fog), the left camera's height and the photometric
post-processing of each image (render.photometric). Only appearance and scene
layout change: the rig's calibration (params.txt) is drawn as without it, and
depth stays exact for whatever scene is built.

A training town (scene.TOWN_STYLES) is randomised within TRAIN_RANGES; a
held-out town (scene.HELDOUT_STYLES) is always drawn within its own ranges,
which lie outside TRAIN_RANGES for the camera height, lane width, floor height,
facade saturation, road colour, sky, sun elevation, ambient light, fog,
exposure and noise. Every value is a Python float, int, bool or list (JSON-safe),
so truth.json records it exactly and cvgl.scene_of rebuilds the same scene.
"""

from __future__ import annotations

import colorsys
import math

import numpy as np

from pipeline.synth import scene as sc

# Ranges of the training randomisation; "*_scale" multiply the town's own range.
TRAIN_RANGES = {
    "lane_width": (2.7, 3.9),               # m
    "sidewalk_scale": (0.5, 1.8),
    "setback_scale": (0.5, 1.8),
    "building_height_scale": (0.6, 1.6),
    "building_length_scale": (0.6, 1.6),
    "building_gap_scale": (0.6, 1.6),
    "window_spacing_scale": (0.7, 1.4),
    "floor_height": (2.6, 3.8),             # m
    "palette_size": (3, 6),                 # facade colours per episode
    "facade_saturation": (0.0, 0.6),        # HSV, any hue
    "facade_value": (0.35, 0.95),
    "asphalt": (60.0, 110.0),               # grey level, with a tint of +-6 per channel
    "sidewalk_color": (110.0, 190.0),
    "sky_brightness": (0.75, 1.1),
    "sun_elevation_deg": (25.0, 75.0),      # azimuth: any
    "ambient": (0.35, 0.75),                # diffuse = 1 - ambient
    "fog_visibility": (250.0, 3000.0),      # m, log-uniform; no fog with probability 0.5
    "left_height": (1.2, 2.0),              # m (cvgl.RIG_RANGES has 1.3-1.9 without randomisation)
    "exposure": (0.6, 1.5),                 # shared by the pair ...
    "sensor_gain": (0.9, 1.1),              # ... times one per image (two sensors)
    "gamma": (0.75, 1.35),
    "color_gain": (0.9, 1.1),               # per channel
    "noise_sigma": (0.0, 5.0),              # Gaussian, 0-255 scale
    "blur_sigma": (0.0, 0.8),               # px, with probability 0.5
    "vignetting": (0.0, 0.35),              # falloff at the corners
    "jpeg_quality": (35, 95),               # with probability 0.5
}
P_FOG, P_BLUR, P_JPEG = 0.5, 0.5, 0.5

# Sky families: (horizon, zenith) RGB ranges, per channel (lo, hi).
SKY_FAMILIES = {
    "clear": (((190, 205, 220), (215, 228, 245)), ((70, 120, 190), (120, 170, 235))),
    "overcast": (((170, 172, 175), (200, 202, 206)), ((140, 145, 152), (180, 184, 190))),
    "hazy": (((220, 220, 215), (245, 243, 238)), ((185, 195, 210), (215, 222, 235))),
}


def is_heldout(town: str) -> bool:
    return town in sc.HELDOUT_STYLES


def _u(rng: np.random.Generator, lo_hi) -> float:
    return float(rng.uniform(*lo_hi))


def _scaled(pair, k: float) -> list[float]:
    return [float(pair[0]) * k, float(pair[1]) * k]


def _hsv(h: float, s: float, v: float) -> list[float]:
    return [255.0 * c for c in colorsys.hsv_to_rgb(h % 1.0, s, v)]


def _grey(rng: np.random.Generator, lo_hi, tint: float = 6.0) -> list[float]:
    g = _u(rng, lo_hi)
    return [float(np.clip(g + rng.uniform(-tint, tint), 0, 255)) for _ in range(3)]


def _between(rng: np.random.Generator, lo, hi) -> list[float]:
    return [float(rng.uniform(a, b)) for a, b in zip(lo, hi)]


def _sun(azimuth_deg: float, elevation_deg: float) -> list[float]:
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    return [math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)]


def _photometric(rng: np.random.Generator, exposure, noise_sigma) -> dict:
    r = TRAIN_RANGES
    blur = _u(rng, r["blur_sigma"]) if rng.uniform() < P_BLUR else 0.0
    jpeg = int(rng.integers(r["jpeg_quality"][0], r["jpeg_quality"][1] + 1)) if rng.uniform() < P_JPEG else 0
    return {"exposure": _u(rng, exposure), "gamma": _u(rng, r["gamma"]),
            "color_gain": [_u(rng, r["color_gain"]) for _ in range(3)], "noise_sigma": _u(rng, noise_sigma),
            "blur_sigma": blur, "vignetting": _u(rng, r["vignetting"]), "jpeg_quality": jpeg}


def _draw_train(town: str, rng: np.random.Generator) -> dict:
    r = TRAIN_RANGES
    base = sc.TOWN_STYLES[town]
    jitter = {k: _u(rng, r[k]) for k in ("sidewalk_scale", "setback_scale", "building_height_scale",
                                         "building_length_scale", "building_gap_scale", "window_spacing_scale")}
    style = dict(base)
    style.update(
        lane_width=_u(rng, r["lane_width"]),
        sidewalk=_scaled(base["sidewalk"], jitter["sidewalk_scale"]),
        setback=_scaled(base["setback"], jitter["setback_scale"]),
        building_height=_scaled(base["building_height"], jitter["building_height_scale"]),
        building_length=_scaled(base["building_length"], jitter["building_length_scale"]),
        building_gap=_scaled(base["building_gap"], jitter["building_gap_scale"]),
        window_spacing=_scaled(base["window_spacing"], jitter["window_spacing_scale"]),
        floor_height=_u(rng, r["floor_height"]),
    )
    n = int(rng.integers(r["palette_size"][0], r["palette_size"][1] + 1))
    hsv = [[float(rng.uniform()), _u(rng, r["facade_saturation"]), _u(rng, r["facade_value"])] for _ in range(n)]
    style["facade_colors"] = [_hsv(*c) for c in hsv]
    style["asphalt"] = _grey(rng, r["asphalt"])
    style["sidewalk_color"] = _grey(rng, r["sidewalk_color"], tint=8.0)
    yard_kind = "green" if rng.uniform() < 0.5 else "grey"
    style["yard"] = (_hsv(_u(rng, (0.2, 0.36)), _u(rng, (0.35, 0.65)), _u(rng, (0.3, 0.55))) if yard_kind == "green"
                     else _grey(rng, (85.0, 150.0)))
    style["car_colors"] = [_hsv(float(rng.uniform()), float(rng.uniform()), _u(rng, (0.1, 0.95))) for _ in range(8)]
    white = lambda: [_u(rng, (205.0, 245.0))] * 3   # noqa: E731
    yellow = lambda: [_u(rng, (220.0, 245.0)), _u(rng, (180.0, 215.0)), _u(rng, (20.0, 70.0))]   # noqa: E731
    style["line_color"] = yellow() if rng.uniform() < 0.2 else white()
    style["center_line"] = yellow() if rng.uniform() < 0.5 else white()
    style["center_double"] = bool(rng.uniform() < 0.5)
    style["center_dashed"] = bool(rng.uniform() < 0.5)
    family = sorted(SKY_FAMILIES)[int(rng.integers(len(SKY_FAMILIES)))]
    (h_lo, h_hi), (z_lo, z_hi) = SKY_FAMILIES[family]
    brightness = _u(rng, r["sky_brightness"])
    style["sky"] = [[min(c * brightness, 255.0) for c in _between(rng, h_lo, h_hi)],
                    [min(c * brightness, 255.0) for c in _between(rng, z_lo, z_hi)]]
    azimuth, elevation = _u(rng, (0.0, 360.0)), _u(rng, r["sun_elevation_deg"])
    style["sun"] = _sun(azimuth, elevation)
    style["ambient"] = _u(rng, r["ambient"])
    style["diffuse"] = 1.0 - style["ambient"]
    fog = rng.uniform() < P_FOG
    log_vis = _u(rng, np.log(r["fog_visibility"]))
    style["fog_visibility"] = float(math.exp(log_vis)) if fog else None
    return {"style": style, "jitter": jitter, "facade_hsv": hsv, "yard_kind": yard_kind, "sky_family": family,
            "sky_brightness": brightness, "sun_azimuth_deg": azimuth, "sun_elevation_deg": elevation,
            "left_height": _u(rng, r["left_height"]),
            "photometric": _photometric(rng, r["exposure"], r["noise_sigma"])}


def _draw_heldout(town: str, rng: np.random.Generator) -> dict:
    h = sc.HELDOUT_STYLES[town]
    style = {k: h[k] for k in ("style", "lanes", "median", "sidewalk", "setback", "building_length",
                               "building_gap", "building_height", "floor_height", "window_spacing",
                               "parked_car_spacing", "lane_cars", "pole_spacing", "tree_spacing", "center_line",
                               "center_double", "center_dashed")}
    style["lane_width"] = _u(rng, h["lane_width"])
    n = int(rng.integers(h["palette_size"][0], h["palette_size"][1] + 1))
    hues = h["facade_hues"]
    families = [(hues[i], hues[i + 1]) for i in range(0, len(hues), 2)]
    hsv = [[_u(rng, families[int(rng.integers(len(families)))]), _u(rng, h["facade_saturation"]),
            _u(rng, h["facade_value"])] for _ in range(n)]
    style["facade_colors"] = [_hsv(*c) for c in hsv]
    style["asphalt"] = _grey(rng, h["road"], tint=4.0)
    style["sidewalk_color"] = _grey(rng, h["sidewalk_color"], tint=4.0)
    style["yard"] = _grey(rng, h["yard"], tint=5.0)
    style["car_colors"] = [_hsv(float(rng.uniform()), float(rng.uniform()), _u(rng, (0.1, 0.95))) for _ in range(8)]
    style["line_color"] = [_u(rng, (205.0, 245.0))] * 3
    style["sky"] = [_between(rng, *h["sky_horizon"]), _between(rng, *h["sky_zenith"])]
    azimuth, elevation = _u(rng, (0.0, 360.0)), _u(rng, h["sun_elevation_deg"])
    style["sun"] = _sun(azimuth, elevation)
    style["ambient"] = _u(rng, h["ambient"])
    style["diffuse"] = 1.0 - style["ambient"]
    style["fog_visibility"] = _u(rng, h["fog_visibility"])
    return {"style": style, "facade_hsv": hsv, "sky_family": "dusk", "sun_azimuth_deg": azimuth,
            "sun_elevation_deg": elevation, "left_height": _u(rng, h["left_height"]),
            "photometric": _photometric(rng, h["exposure"], h["noise_sigma"])}


def jsonable(x):
    """x with numpy scalars and arrays as plain Python values (json.dumps takes it)."""
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, np.ndarray)):
        return [jsonable(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x)
    return x


def draw(town: str, rng: np.random.Generator, frames: int) -> dict:
    """One episode's appearance (see the module's doc), plus a gain per image: sensor_gain[side][frame]."""
    if is_heldout(town):
        a = _draw_heldout(town, rng)
    elif town in sc.TOWN_STYLES:
        a = _draw_train(town, rng)
    else:
        raise ValueError(f"unknown town {town!r}; choose from {sorted(sc.TOWN_STYLES) + sorted(sc.HELDOUT_STYLES)}")
    a["town"] = town
    a["heldout"] = is_heldout(town)
    a["sensor_gain"] = {side: [_u(rng, TRAIN_RANGES["sensor_gain"]) for _ in range(frames)]
                        for side in ("Left", "Right")}
    return jsonable(a)


def image_rng(seed: int, episode: int, frame: int, side: str) -> np.random.Generator:
    """The noise of one image: its own stream, so that images do not depend on the order they are drawn in."""
    return np.random.default_rng([seed, episode, 7, frame, ("Left", "Right").index(side)])
