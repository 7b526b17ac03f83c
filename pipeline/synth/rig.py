"""Stereo rigs with many frames each and exact ground truth, for testing rig calibration (`pipeline synth rig`).

<out>/rig_<n>/truth.json                         the rig (K and D of both cameras, OpenCV's R and T, the relative
                                                 rig in the project's convention), each frame's camera poses in
                                                 the scene and what moved (docs/raw-layouts.md)
<out>/rig_<n>/frame_<k>/left.png, right.png      the pair as the rig records it (lens distortion applied)
<out>/rig_<n>/frame_<k>/left_depth.npy, right_depth.npy
                                                 float32 depth along the optical axis of each pixel of the image
                                                 as written, m (inf: sky)

One rig per folder, drawn from a preset's ranges (PRESETS) and fixed across its frames: its intrinsics, lens and
relative pose never change. What changes per frame is the rig's place in a street (set down at independent places,
or, with `motion`, driving and turning along a path) or, in a room, the board and the boxes in front of a rig that
stands still. `pipeline calibrate --rig <out>/rig_<n>` reads a rig folder as a folder of pairs.

A distorted camera (k1, k2: OpenCV's radial model, relative to the camera's own K) is rendered as a pinhole image
over a wider field and resampled: each output pixel's undistorted position (cv2.undistortPoints with K, D, P = K)
is looked up in the pinhole image (cv2.remap), and its depth is that of the ray through that position, cut with the
plane of the face the pinhole render shows there.
"""

from __future__ import annotations

import colorsys
import json
import math
from pathlib import Path

import cv2
import numpy as np

from model import camera
from pipeline.shards.writer import write_image_atomic, write_npy_atomic, write_text_atomic
from pipeline.synth import appearance as ap
from pipeline.synth import render
from pipeline.synth import scene as sc

# Every key a preset can set, with its default. A pair (lo, hi) is drawn uniformly per rig (per frame for the
# per-frame keys, marked so); a number is that value. Keys named "max |.|" are bounds of a symmetric draw.
COMMON = {
    "base": None,                  # a tuple of presets: one is drawn per rig and its ranges are used under these
    "scene": "street",             # "street" (scene.build_scene) or "room" (a wall, a floor, a board and boxes)
    "fov_deg": (40.0, 90.0),       # horizontal FoV of the left camera's K (pinhole: W / (2 tan(fov / 2)) = fx)
    "aspect": 1.0,                 # fy / fx, both cameras
    "focal_ratio": 1.0,            # fx_right / fx_left
    "principal_offset": 0.0,       # max |.| of px and py of each camera off the image centre, share of the width
    "k1": 0.0,                     # radial distortion of the left camera (OpenCV: x_d = x (1 + k1 r^2 + k2 r^4))
    "k2": 0.0,
    "k1_right": None,              # the right camera's own k1 (None: the left camera's lens)
    "k2_right": None,
    "rotation_deg": 8.0,           # max |.| of each of roll, pitch and yaw of the right camera relative to the left
    "total_rotation_deg": None,    # max angle of that whole rotation (None: only the per-angle bound)
    "baseline": (0.1, 0.6),        # m, |t| (t: the right camera's centre in the left camera's FLU frame)
    "ahead": (-0.2, 0.2),          # tx / |ty| of t (ty < 0: the right camera is to the left camera's right)
    "up": (-0.1, 0.1),             # tz / |ty| of t
    "camera_height": (1.2, 1.8),   # m, the left camera above the road or floor
    "camera_pitch_deg": (-1.0, 5.0),  # the left camera's pitch in the scene (positive looks down)
    "camera_roll_deg": 1.0,        # max |.| of the left camera's roll in the scene
    "motion": False,               # frames along a continuous path, the scene static (else a street rig is set
                                   # down at independent places, and a room's rig stands still)
    "step": (0.5, 2.0),            # m forward per frame on a street drive (per frame)
    "room_step": (0.05, 0.2),      # m sideways per frame when a room's rig moves (per frame)
    "turn_deg": (1.0, 5.0),        # |heading change| per frame when moving (per frame)
    "hop": (8.0, 20.0),            # m along the street between places of a rig that does not drive (per frame)
    "lateral": 0.4,                # max |.| of the rig's offset from its lane centre at each place, m (per frame)
    "heading_deg": 3.0,            # max |.| of the heading at each place of a rig that does not drive (per frame)
    "wall_distance": (2.0, 6.0),   # m from the rig to the room's back wall
    "board_distance": (1.0, 3.0),  # m from the rig to the board's centre (per frame)
    "board_width": (0.6, 1.0),     # m
    "board_tilt_deg": 40.0,        # max |.| of the board's pitch and yaw relative to facing the rig (per frame)
    "board_texture": ("checker", "noise"),   # drawn per rig: checker squares or random grey cells
    "objects": (2, 4),             # boxes on the floor, moved every frame (integers, both ends included)
    "randomise": False,            # appearance.draw's street style and each image's photometric rendition
}

# The presets: what each changes from COMMON (or from its drawn base).
PRESETS = {
    "general": {},                                  # a street, the rig from COMMON
    "parallel": {
        "scene": "room",                            # one plane dominates the view; the board moves every frame
        "rotation_deg": 2.0,                        # each relative angle |.| <= 2 deg ...
        "total_rotation_deg": 2.0,                  # ... and the whole rotation 0-2 deg
        "baseline": (0.05, 0.3),                    # m
        "ahead": (-0.05, 0.05),                     # nearly pure sideways baseline
        "up": (-0.05, 0.05),
    },
    "narrow": {
        "base": ("parallel", "general"),            # a room or a street rig ...
        "fov_deg": (20.0, 35.0),                    # ... with a long lens
        "wall_distance": (5.0, 12.0),               # m: further away so that the room fills the narrow view
        "board_distance": (2.5, 7.0),               # m, so that the board fits in it
    },
    "distorted": {
        "base": ("general", "parallel"),            # a street or a room rig ...
        "k1": (-0.35, 0.15),                        # ... with radial distortion, the same lens on both cameras
        "k2": (-0.05, 0.05),
    },
    "moving": {
        "base": ("general", "parallel"),            # general's rig, or parallel's small rotation ...
        "scene": "street",                          # ... driving and turning through a static street
        "motion": True,
    },
}

CHOICE_KEYS = ("base", "scene", "board_texture")          # strings (a tuple: one drawn per rig)
FLAG_KEYS = ("motion", "randomise")
SCENES = ("street", "room")
TEXTURES = ("checker", "noise")
MIN_SLOPE = 0.3        # the lens's d r_d / d r_u over the image: above this it is one-to-one with margin
MAX_TRIES = 1000       # rejection draws (lens against FoV, board poses) before the ranges are called impossible
STEER_DEG_PER_M = 10.0  # a drive steers its heading towards -10 deg per m off the lane centre ...
MAX_HEADING_DEG = 8.0   # ... at most 8 deg, so that it weaves along its lane and never leaves it
UNDISTORT = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10)   # cv2.undistortPoints' default
                                                                          # 5 iterations miss at the corners
ROOM_STYLE = {"style": "room", "sky": ((200, 215, 230), (110, 150, 210)), "ambient": 0.85, "diffuse": 0.2}


def ranges(preset: str, base: str | None = None, overrides: dict | None = None) -> dict:
    """COMMON, under it the base preset's keys (when the preset has a base), the preset's own, then overrides.

    An override of rotation_deg alone also bounds the whole rotation by it where the preset has such a bound.
    ValueError names an unknown preset, base or key, or a malformed value.
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    r = dict(COMMON)
    if base is not None:
        if base not in PRESETS or PRESETS[base].get("base"):
            raise ValueError(f"unknown base preset {base!r}; choose from general, parallel")
        r.update(PRESETS[base])
    r.update(PRESETS[preset])
    overrides = dict(overrides or {})
    unknown = sorted(set(overrides) - set(COMMON))
    if unknown:
        raise ValueError(f"unknown rig option(s) {unknown}; known: {', '.join(sorted(COMMON))}")
    if "rotation_deg" in overrides and "total_rotation_deg" not in overrides and r["total_rotation_deg"] is not None:
        overrides["total_rotation_deg"] = overrides["rotation_deg"]
    r.update(overrides)
    for key, value in r.items():
        _check_value(key, value)
    return r


def _check_value(key: str, value) -> None:
    if key in FLAG_KEYS:
        ok = isinstance(value, (bool, np.bool_))
    elif key in CHOICE_KEYS:
        ok = value is None or isinstance(value, str) or (isinstance(value, (list, tuple)) and len(value) > 0
                                                         and all(isinstance(v, str) for v in value))
        allowed = {"scene": SCENES, "board_texture": TEXTURES}.get(key)
        ok = ok and (allowed is None or all(v in allowed for v in ([value] if isinstance(value, str) else value)))
    elif isinstance(value, (list, tuple)):
        ok = len(value) == 2 and all(_finite(v) for v in value) and value[0] <= value[1]
    else:
        ok = (value is None and key in ("k1_right", "k2_right", "total_rotation_deg")) or _finite(value)
    if not ok:
        raise ValueError(f"rig option {key}: {value!r} is not a valid value (a number, a (lo, hi) pair"
                         + (f" or of {SCENES}" if key == "scene" else f" or of {TEXTURES}" if key == "board_texture"
                            else "") + ")")


def _finite(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and math.isfinite(v)


def _draw(rng: np.random.Generator, spec) -> float:
    """A number is itself; a (lo, hi) pair is drawn uniformly."""
    if isinstance(spec, (list, tuple)):
        return float(rng.uniform(spec[0], spec[1]))
    return float(spec)


def _choose(rng: np.random.Generator, spec):
    return spec if spec is None or isinstance(spec, str) else spec[int(rng.integers(len(spec)))]


def _low(spec) -> float:
    """The lower end of a range (a number: itself)."""
    return float(spec[0] if isinstance(spec, (list, tuple)) else spec)


def _tensor(*values) -> list:
    return [camera.as_float64([v]) for v in values]


def intrinsics(cam: dict) -> np.ndarray:
    """K (3,3) of a camera dict (fx, fy, px, py)."""
    return camera.intrinsics_matrix(*_tensor(cam["fx"], cam["fy"], cam["px"], cam["py"]))[0].numpy()


def lens(cam: dict) -> np.ndarray:
    """OpenCV's 5 distortion coefficients (k1, k2, p1, p2, k3) of a camera dict."""
    return np.array([cam["k1"], cam["k2"], 0.0, 0.0, 0.0])


def lens_is_valid(cam: dict, width: int, height: int) -> bool:
    """Whether the radial model is one-to-one over the image with slope >= MIN_SLOPE: r_d = r (1 + k1 r^2 + k2 r^4)
    must reach the farthest corner's distorted radius while still rising (a strong barrel lens folds back, and
    its outer pixels would have no undistorted position)."""
    corners = [math.hypot((u - cam["px"]) / cam["fx"], (v - cam["py"]) / cam["fy"])
               for u in (0, width - 1) for v in (0, height - 1)]
    r = np.linspace(0.0, 4.0, 8001)
    r_d = r * (1 + cam["k1"] * r ** 2 + cam["k2"] * r ** 4)
    slope = 1 + 3 * cam["k1"] * r ** 2 + 5 * cam["k2"] * r ** 4
    reach = np.flatnonzero(r_d >= max(corners))
    return len(reach) > 0 and slope[:reach[0] + 1].min() >= MIN_SLOPE


def _cameras(rng: np.random.Generator, r: dict, width: int, height: int) -> tuple[float, dict, dict]:
    """(FoV, left, right): intrinsics and lens of both cameras, redrawn until both lenses are valid."""
    for _ in range(MAX_TRIES):
        fov = _draw(rng, r["fov_deg"])
        fx = camera.horizontal_fov_to_focal(*_tensor(math.radians(fov), float(width)))[0].item()
        aspect, ratio = _draw(rng, r["aspect"]), _draw(rng, r["focal_ratio"])
        k1, k2 = _draw(rng, r["k1"]), _draw(rng, r["k2"])
        k1_right = k1 if r["k1_right"] is None else _draw(rng, r["k1_right"])
        k2_right = k2 if r["k2_right"] is None else _draw(rng, r["k2_right"])
        offset = abs(r["principal_offset"]) * width
        cams = []
        for f, c1, c2 in ((fx, k1, k2), (fx * ratio, k1_right, k2_right)):
            cams.append({"fx": f, "fy": f * aspect, "px": (width - 1) / 2 + float(rng.uniform(-offset, offset)),
                         "py": (height - 1) / 2 + float(rng.uniform(-offset, offset)), "k1": c1, "k2": c2})
        if all(lens_is_valid(c, width, height) for c in cams):
            return fov, cams[0], cams[1]
    raise ValueError(f"no lens in k1 {r['k1']}, k2 {r['k2']} is one-to-one over a {width}x{height} image with FoV "
                     f"{r['fov_deg']} deg (the barrel folds back before the corners): narrow the FoV or k1")


def _rotation(rng: np.random.Generator, r: dict) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of the right camera relative to the left, rad: each uniform in +-rotation_deg, or, with a
    total bound, a uniform axis and an angle uniform in 0-total_rotation_deg (each angle still within its bound)."""
    bound = math.radians(abs(r["rotation_deg"]))
    if r["total_rotation_deg"] is None:
        return tuple(float(rng.uniform(-bound, bound)) for _ in range(3))
    for _ in range(MAX_TRIES):
        axis = rng.standard_normal(3)
        w = axis / np.linalg.norm(axis) * rng.uniform(0.0, math.radians(abs(r["total_rotation_deg"])))
        angles = camera.rotation_to_euler(camera.axis_angle_to_rotation(camera.as_float64([w])))
        roll, pitch, yaw = (float(a[0]) for a in angles)
        if max(abs(roll), abs(pitch), abs(yaw)) <= bound + 1e-12:
            return roll, pitch, yaw
    raise ValueError(f"no rotation within {r['total_rotation_deg']} deg has each angle within {r['rotation_deg']}")


def _room(wall: float, fov: float, rotation_deg: float, camera_height: float) -> dict:
    """The room's size: side walls beyond the widest ray of either camera (a distorted camera's pinhole render sees
    about 1.5 times further out), so that the back wall fills the view; the ceiling above the camera."""
    half = min(math.atan(1.5 * math.tan(math.radians(fov) / 2)) + math.radians(rotation_deg + 5), math.radians(70))
    return {"wall": wall, "half_width": wall * math.tan(half) + 0.5, "ceiling": max(2.6, camera_height + 1.2)}


def sample_rig(rng: np.random.Generator, preset: str, width: int, overrides: dict | None = None,
               height: int | None = None) -> dict:
    """One rig of a preset: everything that stays fixed across its frames, JSON-safe.

    height: the image height (None: 3/4 of the width), for the principal point and the lens's validity.
    Returns a dict: preset, base, scene, town (street), motion, randomise, fov_deg, left and right (fx, fy, px,
    py, k1, k2), roll, pitch, yaw (rad; the right camera's world_from_flu relative to the left =
    camera.euler_to_rotation(roll, pitch, yaw)), t (m, the right camera's centre in the left's FLU frame),
    camera_height, camera_pitch_deg, camera_roll_deg, board (room), room (its size), ranges (what was drawn from).
    """
    height = round(width * 3 / 4) if height is None else height
    base = _choose(rng, ranges(preset, None, overrides)["base"])
    r = ranges(preset, base, overrides)
    fov, left, right = _cameras(rng, r, width, height)
    roll, pitch, yaw = _rotation(rng, r)
    direction = np.array([_draw(rng, r["ahead"]), -1.0, _draw(rng, r["up"])])
    t = _draw(rng, r["baseline"]) * direction / np.linalg.norm(direction)
    rig = {"preset": preset, "base": base, "scene": _choose(rng, r["scene"]), "motion": bool(r["motion"]),
           "randomise": bool(r["randomise"]), "fov_deg": fov, "left": left, "right": right, "roll": roll,
           "pitch": pitch, "yaw": yaw, "t": t.tolist(), "camera_height": _draw(rng, r["camera_height"]),
           "camera_pitch_deg": _draw(rng, r["camera_pitch_deg"]),
           "camera_roll_deg": float(rng.uniform(-1, 1)) * abs(r["camera_roll_deg"]), "width": width,
           "height": height, "ranges": ap.jsonable(r)}
    if rig["scene"] == "street":
        rig["town"] = sorted(sc.TOWN_STYLES)[int(rng.integers(len(sc.TOWN_STYLES)))]
    else:
        texture = _choose(rng, r["board_texture"])
        cells = int(rng.integers(6, 11))
        rig["board"] = {"texture": texture, "width": _draw(rng, r["board_width"]),   # one board per rig,
                        "cells": [cells, max(3, round(cells * 0.7))], "texture_seed": int(rng.integers(2**31))}
        rig["room"] = _room(_draw(rng, r["wall_distance"]), fov, abs(r["rotation_deg"]), rig["camera_height"])
    return rig


def relative_pose(rig: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(E, t, R, T): the right camera's world_from_flu E and centre t in the left camera's FLU frame, and OpenCV's
    stereo extrinsics (x_right_opt = R x_left_opt + T)."""
    roll, pitch, yaw = _tensor(rig["roll"], rig["pitch"], rig["yaw"])
    t = camera.as_float64([rig["t"]])
    R, T = camera.rig_to_stereo_extrinsics(roll, pitch, yaw, t)
    E = camera.euler_to_rotation(roll, pitch, yaw)[0].numpy()
    return E, t[0].numpy(), R[0].numpy(), T[0].numpy()


def _orientation(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    return camera.euler_to_rotation(*_tensor(*(math.radians(a) for a in (roll_deg, pitch_deg, yaw_deg))))[0].numpy()


def _pose(rig: dict, centre, heading_deg: float, moved: list) -> dict:
    """A frame's camera poses in the scene: the left camera at `centre` with the rig's pitch and roll and this
    heading, the right camera where the relative pose puts it."""
    E, t, _, _ = relative_pose(rig)
    rot = _orientation(rig["camera_roll_deg"], rig["camera_pitch_deg"], heading_deg)
    centre = np.asarray(centre, np.float64)
    return {"left_world_from_flu": rot.tolist(), "left_centre": centre.tolist(), "right_world_from_flu":
            (rot @ E).tolist(), "right_centre": (centre + rot @ t).tolist(), "heading_deg": float(heading_deg),
            "moved": moved}


def _street_path(rng: np.random.Generator, rig: dict, frames: int, lane_y: float) -> list[dict]:
    """A street rig's frames: set down at independent places along its lane (hop), or driving (motion): each
    frame turns by turn_deg (towards the lane centre) and moves step forward along the new heading."""
    r = rig["ranges"]
    x, y = float(rng.uniform(0.0, 20.0)), lane_y + float(rng.uniform(-1, 1)) * abs(r["lateral"])
    heading, out = 0.0, []
    for i in range(frames):
        if rig["motion"] and i:
            want = float(np.clip(-STEER_DEG_PER_M * (y - lane_y), -MAX_HEADING_DEG, MAX_HEADING_DEG))
            turn = _draw(rng, r["turn_deg"])
            heading += turn if want > heading else -turn
            step = _draw(rng, r["step"])
            x, y = x + step * math.cos(math.radians(heading)), y + step * math.sin(math.radians(heading))
        elif i:
            x += _draw(rng, r["hop"])
            y = lane_y + float(rng.uniform(-1, 1)) * abs(r["lateral"])
            heading = float(rng.uniform(-1, 1)) * abs(r["heading_deg"])
        out.append(_pose(rig, (x, y, rig["camera_height"]), heading, ["rig"] if i else []))
    return out


def _board(rng: np.random.Generator, rig: dict, pose: dict) -> dict:
    """A board pose in the room: its centre board_distance ahead (at least so far that the board spans at most 0.7
    of the view's width, so that its outline is seen; at most 0.4 m before the wall) within the middle of the left
    camera's view, facing the rig within +-board_tilt_deg (pitch and yaw) and +-20 deg in its plane; corners (4,3)
    in order around it."""
    r, room, board, cam = rig["ranges"], rig["room"], rig["board"], rig["left"]
    rot, centre = np.array(pose["left_world_from_flu"]), np.array(pose["left_centre"])
    half_u, half_v = math.atan(rig["width"] / 2 / cam["fx"]), math.atan(rig["height"] / 2 / cam["fy"])
    w = board["width"]
    h = w * board["cells"][1] / board["cells"][0]
    tilt = abs(r["board_tilt_deg"])
    for _ in range(MAX_TRIES):
        dist = min(max(_draw(rng, r["board_distance"]), w / (1.4 * math.tan(half_u))), room["wall"] - 0.4)
        au, av = (float(rng.uniform(-0.5, 0.5)) * a for a in (half_u, half_v))
        mid = centre + rot @ (dist * np.array([1.0, -math.tan(au), -math.tan(av)]))
        R_b = rot @ _orientation(float(rng.uniform(-20, 20)), float(rng.uniform(-tilt, tilt)),
                                 float(rng.uniform(-tilt, tilt)))
        s, up = R_b @ np.array([0.0, -1.0, 0.0]), R_b @ np.array([0.0, 0.0, 1.0])   # the board's right, up
        corners = np.array([mid + s * a * w / 2 + up * b * h / 2 for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
        inside = (corners[:, 0].max() < room["wall"] - 0.05 and np.abs(corners[:, 1]).max() < room["half_width"]
                  and 0.05 < corners[:, 2].min() and corners[:, 2].max() < room["ceiling"] - 0.05)
        if inside:
            return {"corners": corners.tolist(), "normal": (R_b @ np.array([-1.0, 0.0, 0.0])).tolist(),
                    "texture": board["texture"], "cells": board["cells"], "size": [w, h],
                    "texture_seed": board["texture_seed"]}
    raise ValueError(f"no board pose of a {w:.2f} m board at {r['board_distance']} m fits the room")


def _objects(rng: np.random.Generator, rig: dict) -> list[dict]:
    """Boxes on the floor between the rig and the wall, within the left camera's view; (lo, hi) corners, colour."""
    lo_n, hi_n = (int(v) for v in (rig["ranges"]["objects"] if isinstance(rig["ranges"]["objects"], list)
                                   else (rig["ranges"]["objects"],) * 2))
    half_u = math.atan(rig["width"] / 2 / rig["left"]["fx"])
    out = []
    for _ in range(int(rng.integers(lo_n, hi_n + 1))):
        near = _low(rig["ranges"]["board_distance"])           # no nearer than the board can be: a long lens
        x = float(rng.uniform(near, max(near + 0.1, rig["room"]["wall"] - 0.4)))
        y = x * math.tan(float(rng.uniform(-0.8, 0.8)) * half_u)
        sx, sy, sz = (float(rng.uniform(a, b)) for a, b in ((0.15, 0.5), (0.15, 0.5), (0.15, 0.7)))
        color = [255.0 * c for c in colorsys.hsv_to_rgb(float(rng.uniform()), float(rng.uniform(0.4, 0.9)),
                                                         float(rng.uniform(0.3, 0.95)))]
        out.append({"lo": [x - sx / 2, y - sy / 2, 0.0], "hi": [x + sx / 2, y + sy / 2, sz], "color": color})
    return out


def _room_path(rng: np.random.Generator, rig: dict, frames: int) -> list[dict]:
    """A room's frames: the rig stands still and the board and boxes move every frame, or (motion) the scene
    stands still and the rig turns by turn_deg and moves room_step sideways every frame (towards the middle)."""
    r = rig["ranges"]
    centre, heading, out = np.array([0.0, 0.0, rig["camera_height"]]), 0.0, []
    board = objects = None
    for i in range(frames):
        if rig["motion"] and i:
            heading += _draw(rng, r["turn_deg"]) * (1 if heading < 0 else -1)
            side = _draw(rng, r["room_step"]) * (1 if centre[1] < 0 else -1)
            centre = centre + _orientation(0, 0, heading) @ np.array([0.0, side, 0.0])
        moved = [] if i == 0 else ["rig"] if rig["motion"] else ["board", "objects"]
        pose = _pose(rig, centre, heading, moved)
        if board is None or not rig["motion"]:
            board, objects = _board(rng, rig, pose), _objects(rng, rig)
        out.append({**pose, "board": board, "objects": objects})
    return out


def sample_frames(rng: np.random.Generator, rig: dict, frames: int, lane_y: float = 0.0) -> list[dict]:
    """Each frame's left and right camera poses in the scene frame (world_from_flu (3,3), centre (3,)), heading_deg,
    what moved since the previous frame, and in a room the board (corners, texture) and the boxes. lane_y: y of
    the street lane the rig drives in (scene.rig_lateral)."""
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    return _street_path(rng, rig, frames, lane_y) if rig["scene"] == "street" else _room_path(rng, rig, frames)


def _room_rows(rng: np.random.Generator, rig: dict) -> sc._Builder:
    """The room without its board and boxes: a back wall of panels of random colour (texture to match everywhere
    on the plane that dominates the view), a tiled floor, plain side walls, ceiling and a wall behind the rig."""
    room = rig["room"]
    wall, half, top = room["wall"], room["half_width"], room["ceiling"]
    b = sc._Builder()
    # panels 4-12 % of the view's width on the wall whatever the FoV and the distance (some 10 across the view)
    scale = 0.16 * wall * rig["width"] / rig["left"]["fx"]
    z = 0.0
    while z < top - 1e-9:
        h = min(rng.uniform(0.25, 0.6) * scale, top - z)
        y = -half
        while y < half - 1e-9:
            w = min(rng.uniform(0.3, 1.0) * scale, half - y)
            color = [255.0 * c for c in colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(0.1, 0.6),
                                                             rng.uniform(0.3, 1.0))]
            b.quad([(wall, y, z), (wall, y + w, z), (wall, y + w, z + h), (wall, y, z + h)], (-1, 0, 0), sc.TRUNK,
                   color, tex_s=(0, 1, 0))
            y += w
        z += h
    grey = lambda lo, hi: [float(rng.uniform(lo, hi))] * 3   # noqa: E731
    back = -3.0
    b.quad([(back, -half, 0), (wall, -half, 0), (wall, half, 0), (back, half, 0)], (0, 0, 1), sc.SIDEWALK,
           grey(120, 200), tex_s=(1, 0, 0), param=(float(rng.uniform(0.4, 0.8)), 0.0))   # tile joints
    b.quad([(back, -half, top), (wall, -half, top), (wall, half, top), (back, half, top)], (0, 0, -1), sc.TRUNK,
           grey(190, 230), tex_s=(1, 0, 0))
    for side in (-1, 1):
        b.quad([(back, side * half, 0), (wall, side * half, 0), (wall, side * half, top), (back, side * half, top)],
               (0, -side, 0), sc.TRUNK, grey(150, 220), tex_s=(1, 0, 0))
    b.quad([(back, -half, 0), (back, half, 0), (back, half, top), (back, -half, top)], (1, 0, 0), sc.TRUNK,
           grey(150, 220), tex_s=(0, 1, 0))
    return b


def room_scene(rig: dict, room_seed: int, frame: dict) -> sc.Scene:
    """The scene of one room frame: the static room (from room_seed) plus that frame's board (cells: checker squares
    of 25 and 235 grey, or 3x3 times as many cells of random grey) and boxes."""
    b = sc._Builder()
    b.rows = list(_room_rows(np.random.default_rng(room_seed), rig).rows)
    board = frame["board"]
    corners = np.array(board["corners"])
    fine = 1 if board["texture"] == "checker" else 3     # noise: 3x3 cells per checker square, texture at any scale
    nx, ny = (n * fine for n in board["cells"])
    s, t = (corners[1] - corners[0]) / nx, (corners[3] - corners[0]) / ny
    greys = np.random.default_rng(board["texture_seed"]).uniform(15, 240, (nx, ny))
    for i in range(nx):
        for j in range(ny):
            g = (235.0 if (i + j) % 2 else 25.0) if board["texture"] == "checker" else float(greys[i, j])
            o = corners[0] + i * s + j * t
            b.quad([o, o + s, o + s + t, o + t], board["normal"], sc.POLE, (g, g, g), tex_s=s)
    for box in frame["objects"]:
        b.box(box["lo"], box["hi"], sc.CAR_BODY, box["color"])
    return b.build(ROOM_STYLE, room_seed)


def _pinhole(scene: sc.Scene, K: np.ndarray, rot: np.ndarray, centre: np.ndarray, height: int, width: int,
             supersample: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RGB float32 (H,W,3), face ids and inverse depth (H,W) of a pinhole view: render.render_view's steps, keeping
    the face ids, which the resampled depth of a distorted camera needs."""
    scales = (supersample, 1) if supersample != 1 else (1,)
    buffers = render.rasterize(scene, K, rot, centre, height, width, scales)
    Ks = render.scaled_intrinsics(K, supersample) if supersample != 1 else K
    rgb = render.shade(scene, *buffers[0], Ks, rot, centre).astype(np.float32)
    if supersample != 1:
        rgb = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)
    return rgb, *buffers[-1]


def undistortion_map(K: np.ndarray, D: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray,
                                                                                     np.ndarray, tuple[int, int]]:
    """Where each pixel of the distorted (height, width) image lies in a wider pinhole render.

    Returns (map_x, map_y) (H,W) float64 in the pinhole render's pixels, its K (that of the camera, the principal
    point shifted by the margin) and its (height, width): every map position lies at least 2 px inside it.
    ValueError if cv2.undistortPoints did not converge (checked by the round trip through cv2.projectPoints).
    """
    vv, uu = np.mgrid[0:height, 0:width].astype(np.float64)
    pixels = np.stack([uu, vv], -1).reshape(-1, 1, 2)
    und = cv2.undistortPoints(pixels, K, D, P=K, criteria=UNDISTORT).reshape(-1, 2)
    normalised = (und - K[:2, 2]) / np.diag(K)[:2]
    rays = np.concatenate([normalised, np.ones((len(und), 1))], 1)
    back, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, D)
    error = np.abs(back.reshape(-1, 2) - pixels.reshape(-1, 2)).max()
    if not error < 1e-3:
        raise ValueError(f"lens k1 {D[0]}, k2 {D[1]}: cv2.undistortPoints is {error:.3g} px off after 100 iterations")
    lo = np.floor(und.min(0)) - 2
    size = (np.ceil(und.max(0)) + 2 - lo + 1).astype(int)
    Kc = K.copy()
    Kc[:2, 2] -= lo
    return (und[:, 0] - lo[0]).reshape(height, width), (und[:, 1] - lo[1]).reshape(height, width), Kc, \
        (int(size[1]), int(size[0]))


def sample_depth(scene: sc.Scene, ids: np.ndarray, K: np.ndarray, rot: np.ndarray, centre: np.ndarray,
                 map_x: np.ndarray, map_y: np.ndarray) -> np.ndarray:
    """Depth (H,W) float32 (inf: sky) along the optical axis at sub-pixel positions (map_x, map_y) of a pinhole
    render (face ids, K, world_from_flu rot, centre): the ray through each position cut with the plane of the
    nearest render pixel's face, so exact wherever that face is the one hit (all but the pixels on a face's edge)."""
    xn, yn = np.floor(map_x + 0.5).astype(np.int64), np.floor(map_y + 0.5).astype(np.int64)
    face = ids[yn, xn]
    f = np.maximum(face, 0)
    rx, ry = (map_x - K[0, 2]) / K[0, 0], (map_y - K[1, 2]) / K[1, 1]    # optical ray (rx, ry, 1)
    R = render.world_to_optical(rot)
    normal, origin = scene.normal[f], scene.verts[f, 0]
    n_opt = normal @ R.T                                                # each face's normal in the optical frame
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.einsum("...k,...k->...", normal, origin - centre) / (n_opt[..., 0] * rx + n_opt[..., 1] * ry
                                                                          + n_opt[..., 2])
    return np.where(face >= 0, depth, np.inf).astype(np.float32)


def render_camera(scene: sc.Scene, cam: dict, rot: np.ndarray, centre: np.ndarray, height: int, width: int,
                  supersample: int = 1, maps: tuple | None = None) -> tuple[np.ndarray, np.ndarray]:
    """RGB float32 (H,W,3) 0-255 and depth (H,W) float32 of one camera (dict: fx, fy, px, py, k1, k2) in the scene.

    maps: undistortion_map(K, D, height, width) of a distorted camera (computed once per rig; None: computed here).
    """
    K, D = intrinsics(cam), lens(cam)
    if not D.any():
        rgb, ids, inv_z = _pinhole(scene, K, rot, centre, height, width, supersample)
        with np.errstate(divide="ignore"):
            return rgb, np.where(ids >= 0, 1.0 / inv_z, np.inf).astype(np.float32)
    map_x, map_y, Kc, (hc, wc) = maps if maps is not None else undistortion_map(K, D, height, width)
    rgb, ids, _ = _pinhole(scene, Kc, rot, centre, hc, wc, supersample)
    out = cv2.remap(rgb, map_x.astype(np.float32), map_y.astype(np.float32), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out, sample_depth(scene, ids, Kc, rot, centre, map_x, map_y)


def _street(rig: dict, frames: int, scene_seed: int, look: dict | None) -> tuple[sc.Scene, dict]:
    """The street of a rig, long enough for any path its ranges allow."""
    r = rig["ranges"]
    advance = max(np.max(r["step"] if rig["motion"] else r["hop"]), 0.0)
    x_range = (-20.0, 20.0 + (frames - 1) * float(advance) + 180.0)
    scene = sc.build_scene(rig["town"], scene_seed, x_range=x_range, style=look["style"] if look else None)
    return scene, {"kind": "street", "town": rig["town"], "scene_seed": scene_seed, "x_range": list(x_range)}


def truth_of(rig: dict, frames: list[dict], preset: str, seed: int, index: int, scene_info: dict) -> dict:
    """truth.json's content (see docs/raw-layouts.md)."""
    _, t, R, T = relative_pose(rig)
    left = rig["left"]
    cams = {side: {"K": intrinsics(rig[side]).tolist(), "D": lens(rig[side]).tolist()} for side in ("left", "right")}
    relative = {"fx": left["fx"], "fy": left["fy"], "px": left["px"], "py": left["py"], "b": float(np.linalg.norm(t)),
                "tx": t[0], "ty": t[1], "tz": t[2], "pitch": rig["pitch"], "yaw": rig["yaw"], "roll": rig["roll"]}
    moved = sorted({m for f in frames for m in f["moved"]})
    return ap.jsonable({"preset": preset, "seed": seed, "index": index, "width": rig["width"], "height": rig["height"],
                      **cams, "R": R, "T": T, "rig": relative, "motion": rig["motion"], "moved": moved,
                      "frames": frames, "scene": scene_info, "sampled": rig})


def scene_of(truth: dict, frame: int = 0) -> sc.Scene:
    """Rebuild the scene of one frame from a rig's truth.json (for checks against Scene.intersect)."""
    info = truth["scene"]
    if info["kind"] == "room":
        return room_scene(truth["sampled"], info["room_seed"], truth["frames"][frame])
    look = truth.get("appearance")
    return sc.build_scene(info["town"], info["scene_seed"], x_range=tuple(info["x_range"]),
                          style=look["style"] if look else None)


def write_rig(out: Path, index: int, preset: str, frames: int, width: int, height: int, seed: int,
              supersample: int = 2, overrides: dict | None = None) -> Path:
    """Render one rig of `frames` frames into out/rig_<index>; returns the folder. Deterministic in its arguments.

    The rig comes from sample_rig, its frames from sample_frames, each with its own random stream of (seed, index).
    ValueError for impossible options (unknown preset or key, frames < 1, a lens that folds over the image).
    """
    if frames < 1 or width < 8 or height < 8 or supersample < 1:
        raise ValueError(f"frames and supersample must be >= 1 and the size >= 8 (got frames {frames}, "
                         f"{width}x{height}, supersample {supersample})")
    rig = sample_rig(np.random.default_rng([seed, index, 0]), preset, width, overrides, height=height)
    scene_seed = int(np.random.default_rng([seed, index, 2]).integers(2**31))
    look = None
    if rig["randomise"]:   # street style and sensors; a room keeps its own look and takes the sensors only
        look = ap.draw(rig.get("town", "Town01"), np.random.default_rng([seed, index, 3]), frames)
    if rig["scene"] == "street":
        scene, info = _street(rig, frames, scene_seed, look)
        poses = sample_frames(np.random.default_rng([seed, index, 1]), rig, frames, sc.rig_lateral(scene))
    else:
        info = {"kind": "room", "room_seed": scene_seed, **rig["room"]}
        poses = sample_frames(np.random.default_rng([seed, index, 1]), rig, frames)
    maps = {side: undistortion_map(intrinsics(rig[side]), lens(rig[side]), height, width)
            for side in ("left", "right") if lens(rig[side]).any()}
    folder = Path(out) / f"rig_{index:04d}"
    for k, pose in enumerate(poses):
        if rig["scene"] == "room":
            scene = room_scene(rig, scene_seed, pose)
        frame_dir = folder / f"frame_{k:04d}"
        frame_dir.mkdir(parents=True, exist_ok=True)
        for side in ("left", "right"):
            rgb, depth = render_camera(scene, rig[side], np.array(pose[f"{side}_world_from_flu"]),
                                       np.array(pose[f"{side}_centre"]), height, width, supersample, maps.get(side))
            if look is not None:
                image = render.photometric(rgb, look["photometric"], look["sensor_gain"][side.title()][k],
                                           ap.image_rng(seed, index, k, side.title()))
            else:
                image = np.clip(np.round(rgb), 0, 255).astype(np.uint8)
            write_image_atomic(frame_dir / f"{side}.png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR),
                               (cv2.IMWRITE_PNG_COMPRESSION, 3), durable=False)
            write_npy_atomic(frame_dir / f"{side}_depth.npy", depth, durable=False)
    truth = truth_of(rig, poses, preset, seed, index, info)
    if look is not None:
        truth["appearance"] = look
    write_text_atomic(folder / "truth.json", json.dumps(truth, indent=1, sort_keys=True), durable=False)
    return folder
