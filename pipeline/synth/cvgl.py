"""Write rendered episodes in the CVGL episode layout (docs/raw-layouts.md).

<out>/<town>/episode_<n>/params.txt          CARLA convention: fov (deg), x y z (m, y right), pitch yaw roll (deg)
<out>/<town>/episode_<n>/LeftRGB_<frame>.png / RightRGB_<frame>.png
plus ground truth the real dataset lacks:
<out>/<town>/episode_<n>/LeftDepth_<frame>.npy / RightDepth_<frame>.npy   float32 depth along the optical axis, m (inf: sky)
<out>/<town>/episode_<n>/truth.json          the scene, K and every camera pose in the scene frame
                                             (and, when randomised or held out, the drawn "appearance")
"""

from __future__ import annotations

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

# CVGL's camera ranges (updated CVGL release) and our rig motion; each key is sampled per episode.
RIG_RANGES = {
    "fov_deg": (50.0, 110.0),        # shared horizontal field of view
    "right_x": (0.0, 0.8),           # m, right camera ahead of the left
    "right_y": (0.2, 0.7),           # m, to the right (CARLA +y)
    "right_z": (0.0, 0.5),           # m, above
    "right_pitch_deg": (-30.0, 30.0),  # relative pitch, CARLA sign (positive nose-up)
    "left_height": (1.3, 1.9),       # m above the road
    "left_pitch_deg": (-2.0, 8.0),   # our sign (positive looks down)
    "left_yaw_deg": (-4.0, 4.0),     # heading relative to the street
    "lateral_jitter": (-0.4, 0.4),   # m around the lane centre
    "step": (1.5, 4.0),              # m travelled between frames
}


def frame_name(kind: str, frame: int, ext: str = "png") -> str:
    return f"{kind}_{frame:06d}.{ext}"


def write_params(path: Path, params: dict) -> None:
    write_text_atomic(path, "".join(f"{k}: {params[k]:.6f}\n" for k in ("fov", "x", "y", "z", "pitch", "yaw", "roll")),
                      durable=False)


def sample_episode(rng: np.random.Generator, overrides: dict | None = None) -> dict:
    """Rig and motion of one episode; values rounded as params.txt stores them, so labels are exact."""
    r = {k: float(rng.uniform(*v)) for k, v in RIG_RANGES.items()}
    r.update(overrides or {})
    params = {"fov": r["fov_deg"], "x": r["right_x"], "y": r["right_y"], "z": r["right_z"],
              "pitch": r["right_pitch_deg"], "yaw": 0.0, "roll": 0.0}
    r["params"] = {k: round(v, 6) for k, v in params.items()}
    return r


def rig_poses(rig: dict, scene: sc.Scene, frames: int, x_start: float) -> list[dict]:
    """Left and right camera poses (world_from_flu, centre) in the scene frame, per frame."""
    p = rig["params"]
    t_rel, pitch_rel = camera.carla_to_world(camera.as_float64([[p["x"], p["y"], p["z"]]]),
                                             camera.as_float64([p["pitch"]]))
    right_from_left = camera.pitch_to_rotation(pitch_rel)[0].numpy()
    roll_pitch_yaw = camera.as_float64([[0.0], [math.radians(rig["left_pitch_deg"])],
                                        [math.radians(rig["left_yaw_deg"])]])
    left_rot = camera.euler_to_rotation(*roll_pitch_yaw)[0].numpy()
    heading = left_rot[:, 0] * np.array([1.0, 1.0, 0.0])
    heading /= np.linalg.norm(heading)
    start = np.array([x_start, sc.rig_lateral(scene) + rig["lateral_jitter"], rig["left_height"]])
    poses = []
    for i in range(frames):
        centre = start + heading * rig["step"] * i
        poses.append({"left_rot": left_rot, "left_centre": centre,
                      "right_rot": left_rot @ right_from_left, "right_centre": centre + left_rot @ t_rel[0].numpy()})
    return poses


# image width / height of randomised episodes: CARLA's 800 x 600 and common sensors; each stretched to the
# stored square by the ingest, as real images are
RANDOM_ASPECTS = (1.0, 4 / 3, 16 / 9)
# horizontal FoV of randomised episodes, deg: wider than CVGL's 50-110 on both sides (real CARLA rigs reach 120,
# many real cameras are narrower than 50)
RANDOM_FOV_DEG = (30.0, 120.0)


def intrinsics(fov_deg: float, size: int, height: int | None = None) -> np.ndarray:
    """K of square pixels with a horizontal FoV over `size` px and the principal point at the centre of a
    size x height image (height: size when not given)."""
    height = size if height is None else height
    fov, width = camera.as_float64([[math.radians(fov_deg)], [float(size)]])
    f = camera.horizontal_fov_to_focal(fov, width)[0].item()
    cx, cy = (size - 1) / 2.0, (height - 1) / 2.0
    return camera.intrinsics_matrix(*camera.as_float64([[f], [f], [cx], [cy]]))[0].numpy()


def write_episode(out: Path, town: str, episode: int, frames: int, size: int, seed: int, supersample: int = 2,
                  overrides: dict | None = None, randomise: bool = False) -> Path:
    """Render one episode; returns its folder. Deterministic in (town, episode, seed, overrides, randomise).

    randomise: domain randomisation of the scene layout, colours, light, fog, the
    left camera's height and the images (appearance.draw), from its own random
    stream, so that the rig (params.txt) is the one drawn without it, and the
    image's width / height from RANDOM_ASPECTS (its height `size`) and the FoV from RANDOM_FOV_DEG. A held-out
    town (scene.HELDOUT_STYLES) is always drawn so, within its own ranges, its aspect too, but keeps CVGL's FoV.
    """
    rng = np.random.default_rng([seed, episode])
    if randomise and not ap.is_heldout(town) and "fov_deg" not in (overrides or {}):
        overrides = {**(overrides or {}),
                     "fov_deg": float(np.random.default_rng([seed, episode, 13]).uniform(*RANDOM_FOV_DEG))}
    rig = sample_episode(rng, overrides)
    scene_seed = int(rng.integers(2**31))
    x_start = float(rng.uniform(0.0, 20.0))
    travel = rig["step"] * frames
    look = None
    if randomise or ap.is_heldout(town):
        look = ap.draw(town, np.random.default_rng([seed, episode, 7]), frames)
        if "left_height" not in (overrides or {}):
            rig["left_height"] = look["left_height"]
    scene = sc.build_scene(town, scene_seed, x_range=(-20.0, x_start + travel + 180.0),
                           style=look["style"] if look else None)
    width = size
    if look is not None:
        width = round(size * RANDOM_ASPECTS[np.random.default_rng([seed, episode, 11]).integers(len(RANDOM_ASPECTS))])
    K = intrinsics(rig["params"]["fov"], width, size)
    folder = out / town / f"episode_{episode:04d}"
    folder.mkdir(parents=True, exist_ok=True)
    write_params(folder / "params.txt", rig["params"])
    poses = rig_poses(rig, scene, frames, x_start)
    for i, pose in enumerate(poses):
        for side in ("Left", "Right"):
            post = {} if look is None else {"photo": look["photometric"], "gain": look["sensor_gain"][side][i],
                                            "rng": ap.image_rng(seed, episode, i, side)}
            rgb, depth = render.render_view(scene, K, pose[f"{side.lower()}_rot"], pose[f"{side.lower()}_centre"],
                                            size, width, supersample, **post)
            write_image_atomic(folder / frame_name(f"{side}RGB", i), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                               (cv2.IMWRITE_PNG_COMPRESSION, 3), durable=False)
            write_npy_atomic(folder / frame_name(f"{side}Depth", i, "npy"), depth, durable=False)
    truth = {
        "town": town, "style": scene.style["style"], "scene_seed": scene_seed, "episode": episode, "seed": seed,
        "size": size, "width": width, "height": size, "K": K.tolist(), "params": rig["params"],
        "rig": {k: v for k, v in rig.items() if k != "params"},
        "x_range": [-20.0, x_start + travel + 180.0],
        "frames": [{k: np.asarray(v).tolist() for k, v in pose.items()} for pose in poses],
    }
    if look is not None:
        truth["appearance"] = look
    write_text_atomic(folder / "truth.json", json.dumps(truth, indent=1, sort_keys=True), durable=False)
    return folder


def scene_of(truth: dict) -> sc.Scene:
    """Rebuild an episode's scene from its truth.json (for label checks)."""
    look = truth.get("appearance")
    return sc.build_scene(truth["town"], truth["scene_seed"], x_range=tuple(truth["x_range"]),
                          style=look["style"] if look else None)
