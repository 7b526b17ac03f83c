"""COLMAP's files: cameras.txt (one camera per sensor, the text model format) and rig_config.json (the stereo rig
as `colmap rig_configurator` and pycolmap.read_rig_config take it: the left camera the reference sensor).

Convention: COLMAP puts the centre of the top-left pixel at (0.5, 0.5) where this project puts it at (0, 0), so
its principal point is ours + 0.5 px. Its model is PINHOLE (fx fy cx cy) without a lens, OPENCV (fx fy cx cy k1 k2
p1 p2) with one, FULL_OPENCV where k3 is not zero. cam_from_rig of the right camera is stereoCalibrate's R, T
(x_right = R x_left + T, metres; the rotation as a quaternion [w, x, y, z])."""

from __future__ import annotations

import json
from pathlib import Path

from model import camera
from pipeline.calibration import Calibration, intrinsics, stereo_extrinsics
from pipeline.shards.writer import write_atomic

PIXEL_CENTRE = 0.5                                   # COLMAP's coordinate of the top-left pixel's centre
IMAGE_PREFIX = {"left": "left/", "right": "right/"}   # the folders of rig_config.json's sensors


def camera_model(cal: Calibration, eye: str) -> tuple[str, list]:
    """(COLMAP model name, its parameters) of camera `eye`."""
    K, D = intrinsics(cal, eye), cal.D(eye)
    pinhole = [K[0, 0], K[1, 1], K[0, 2] + PIXEL_CENTRE, K[1, 2] + PIXEL_CENTRE]
    if cal.distortion is None:
        return "PINHOLE", [float(v) for v in pinhole]
    if D[4] == 0.0:
        return "OPENCV", [float(v) for v in (*pinhole, *D[:4])]
    return "FULL_OPENCV", [float(v) for v in (*pinhole, *D, 0.0, 0.0, 0.0)]


def cameras_txt(cal: Calibration) -> str:
    """cameras.txt's text: camera 1 the left, 2 the right."""
    width, height = (int(v) for v in cal.image_size)
    lines = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
             "# Number of cameras: 2", "# stereocal calibration: camera 1 is the left camera, 2 the right one"]
    for index, eye in enumerate(("left", "right"), 1):
        model, params = camera_model(cal, eye)
        lines.append(f"{index} {model} {width} {height} " + " ".join(f"{v:.12g}" for v in params))
    return "\n".join(lines) + "\n"


def rig_config(cal: Calibration) -> list:
    """rig_config.json's content: one rig of two sensors (images under left/ and right/), the left the reference."""
    R, T = stereo_extrinsics(cal)
    x, y, z, w = camera.rotation_to_quaternion(camera.as_float64(R[None]))[0].tolist()
    sensor = lambda eye: dict(zip(("camera_model_name", "camera_params"), camera_model(cal, eye)))
    return [{"cameras": [
        {"image_prefix": IMAGE_PREFIX["left"], "ref_sensor": True, **sensor("left")},
        {"image_prefix": IMAGE_PREFIX["right"], "cam_from_rig_rotation": [w, x, y, z],
         "cam_from_rig_translation": [float(v) for v in T], **sensor("right")}]}]


def write_cameras(cal: Calibration, path: Path) -> Path:
    write_atomic(Path(path), cameras_txt(cal).encode())
    return Path(path)


def write_rig_config(cal: Calibration, path: Path) -> Path:
    write_atomic(Path(path), (json.dumps(rig_config(cal), indent=1) + "\n").encode())
    return Path(path)
