"""Write rendered rectified-rig frames in the Tsinghua-Daimler / Cityscapes layout.

<out>/leftImg8bit/<split>/<city>/<stem>_leftImg8bit.png
<out>/rightImg8bit/<split>/<city>/<stem>_rightImg8bit.png   (not with no_right)
<out>/disparity/<split>/<city>/<stem>_disparity.png         16-bit, p = 256 d + 1, d = fx b / depth, 0 = sky
<out>/camera/<split>/<city>/<stem>_camera.json              Cityscapes camera JSON
plus ground truth the real dataset lacks:
<out>/groundtruth/<split>/<city>/<stem>_truth.json          scene, K and camera poses in the scene frame

stem = <city>_<sequence:06d>_<frame:06d>; one city per town style, one rig per city.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import cv2
import numpy as np

from model import camera
from pipeline.synth import render
from pipeline.synth import scene as sc
from pipeline.shards.schema import encode_disparity
from pipeline.shards.writer import write_image_atomic, write_text_atomic

# Daimler-like rectified rigs, sampled once per city; each key is a range.
RIG_RANGES = {
    "fx_at_2048": (2230.0, 2290.0),  # px, focal length for a 2048 px wide image (fy = fx)
    "u0_offset": (-12.0, 12.0),      # px (at 2048) from the image centre
    "v0_offset": (-12.0, 12.0),
    "baseline": (0.20, 0.22),        # m
    "x": (1.6, 1.8),                 # m, left camera ahead of the vehicle origin
    "y": (0.08, 0.14),               # m, left of the vehicle's centre line
    "z": (1.15, 1.25),               # m above the road
    "pitch": (0.03, 0.05),           # rad, positive looks down
    "step": (2.0, 5.0),              # m driven between frames
}


def sample_rig(rng: np.random.Generator, width: int, height: int) -> dict:
    r = {k: float(rng.uniform(*v)) for k, v in RIG_RANGES.items()}
    scale = width / 2048.0
    fx = r["fx_at_2048"] * scale
    return {"extrinsic": {"baseline": r["baseline"], "pitch": r["pitch"], "roll": 0.0, "yaw": 0.0, "x": r["x"],
                          "y": r["y"], "z": r["z"]},
            "intrinsic": {"fx": fx, "fy": fx, "u0": (width - 1) / 2 + r["u0_offset"] * scale,
                          "v0": (height - 1) / 2 + r["v0_offset"] * scale},
            "step": r["step"]}


def camera_poses(rig: dict, scene: sc.Scene, frame: int, x_start: float) -> dict:
    """Left and right camera (world_from_flu, centre) in the scene frame; the rig is rectified."""
    e = rig["extrinsic"]
    rot = camera.pitch_to_rotation(camera.as_float64([e["pitch"]]))[0].numpy()
    vehicle = np.array([x_start + rig["step"] * frame, sc.rig_lateral(scene), 0.0])
    left = vehicle + np.array([e["x"], e["y"], e["z"]])
    pitch, baseline = camera.as_float64([[e["pitch"]], [e["baseline"]]])
    right = camera.rectified_partner_centre(pitch, camera.as_float64(left[None]), baseline)
    return {"left_rot": rot, "left_centre": left, "right_rot": rot, "right_centre": right[0].numpy()}


def intrinsics_matrix(rig: dict) -> np.ndarray:
    i = rig["intrinsic"]
    return camera.intrinsics_matrix(*camera.as_float64([[i["fx"]], [i["fy"]], [i["u0"]], [i["v0"]]]))[0].numpy()


@functools.lru_cache(maxsize=8)
def city_rig(town: str, index: int, seed: int, width: int, height: int, frames: int) -> tuple:
    """(rig, scene, scene seed, x_range, x start) of a city: deterministic in its arguments."""
    rng = np.random.default_rng([seed, index])
    rig = sample_rig(rng, width, height)
    x_start = float(rng.uniform(0.0, 20.0))
    scene_seed = int(rng.integers(2**31))
    x_range = (-20.0, x_start + RIG_RANGES["step"][1] * frames + 180.0)
    return rig, sc.build_scene(town, scene_seed, x_range=x_range), scene_seed, x_range, x_start


def write_daimler_frame(out: Path, i: int, frames: int, seed: int, width: int = 2048, height: int = 1024,
                        split: str = "test", no_right: bool = False, towns: list | None = None,
                        supersample: int = 1) -> list[str]:
    """Render frame i of `frames` (cities, one per town style, in turn); returns [stem]."""
    towns = list(towns or sc.TOWN_STYLES)
    town = towns[i % len(towns)]
    city, k = town.lower(), i // len(towns)
    rig, scene, scene_seed, x_range, x_start = city_rig(town, i % len(towns), seed, width, height, frames)
    pose = camera_poses(rig, scene, k, x_start)
    K = intrinsics_matrix(rig)
    stem = f"{city}_{0:06d}_{k:06d}"
    paths = {kind: out / folder / split / city / f"{stem}_{suffix}" for kind, folder, suffix in (
        ("left", "leftImg8bit", "leftImg8bit.png"), ("right", "rightImg8bit", "rightImg8bit.png"),
        ("disparity", "disparity", "disparity.png"), ("camera", "camera", "camera.json"),
        ("truth", "groundtruth", "truth.json"))}
    for kind, path in paths.items():
        if kind != "right" or not no_right:
            path.parent.mkdir(parents=True, exist_ok=True)
    rgb, depth = render.render_view(scene, K, pose["left_rot"], pose["left_centre"], height, width, supersample)
    write_image_atomic(paths["left"], cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), (cv2.IMWRITE_PNG_COMPRESSION, 3), False)
    if not no_right:
        rgb_r, _ = render.render_view(scene, K, pose["right_rot"], pose["right_centre"], height, width, supersample)
        write_image_atomic(paths["right"], cv2.cvtColor(rgb_r, cv2.COLOR_RGB2BGR), (cv2.IMWRITE_PNG_COMPRESSION, 3),
                           False)
    disparity = camera.depth_to_disparity(camera.as_float64(depth)[None], camera.as_float64([rig["intrinsic"]["fx"]]),
                                          camera.as_float64([rig["extrinsic"]["baseline"]]))[0].numpy()
    disparity[disparity * 256.0 + 1.0 > 65535] = np.nan   # nearer than the 16-bit range: invalid, not clipped
    write_image_atomic(paths["disparity"], encode_disparity(disparity), durable=False)
    write_text_atomic(paths["camera"], json.dumps({k: rig[k] for k in ("extrinsic", "intrinsic")}, indent=2,
                                                  sort_keys=True), durable=False)
    truth = {"town": town, "scene_seed": scene_seed, "x_range": list(x_range), "K": K.tolist(), "size": [width, height],
             **{k: np.asarray(v).tolist() for k, v in pose.items()}}
    write_text_atomic(paths["truth"], json.dumps(truth, indent=1, sort_keys=True), durable=False)
    return [stem]


def write_daimler(out: Path, frames: int, seed: int, **kwargs) -> list[str]:
    """Render `frames` frames; keyword arguments as write_daimler_frame."""
    return [stem for i in range(frames) for stem in write_daimler_frame(out, i, frames, seed, **kwargs)]


def scene_of(truth: dict) -> sc.Scene:
    return sc.build_scene(truth["town"], truth["scene_seed"], x_range=tuple(truth["x_range"]))
