"""ROS camera_info files: left.yaml and right.yaml in the layout camera_calibration writes and camera_info_manager
(camera_calibration_parsers) reads: image_width, image_height, camera_name, camera_matrix, distortion_model,
distortion_coefficients, rectification_matrix, projection_matrix ({rows, cols, data} row-major).

Convention: ROS's stereo camera_info: K and D of the original camera, R the rotation into the rectified frame
(stereoRectify's R1, R2), P the rectified projection; the right camera's P[0][3] = Tx = -fx' b (fx' the rectified
focal length, b metres), the left camera's 0."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.calibration import Calibration, intrinsics, placeholder_note, rectification, require_horizontal
from pipeline.shards.writer import write_atomic

DISTORTION_MODEL = "plumb_bob"   # ROS's name for OpenCV's (k1, k2, p1, p2, k3)


def _matrix(name: str, value: np.ndarray) -> str:
    rows, cols = value.shape
    data = ", ".join(f"{float(v):.12g}" for v in value.ravel())
    return f"{name}:\n  rows: {rows}\n  cols: {cols}\n  data: [{data}]\n"


def camera_info_yaml(cal: Calibration, eye: str) -> str:
    """The camera_info YAML text of camera `eye` ("left", "right")."""
    rect = rectification(cal)
    require_horizontal(rect, "a ROS stereo camera_info")
    R, P = (rect.R1, rect.P1) if eye == "left" else (rect.R2, rect.P2)
    width, height = (int(v) for v in cal.image_size)
    note = "# stereocal calibration; the right camera's P[0][3] = -fx' b\n" + (
        f"# {placeholder_note(cal)}\n" if placeholder_note(cal) else "")
    return (note + f"image_width: {width}\nimage_height: {height}\ncamera_name: {eye}\n"
            + _matrix("camera_matrix", intrinsics(cal, eye)) + f"distortion_model: {DISTORTION_MODEL}\n"
            + _matrix("distortion_coefficients", cal.D(eye).reshape(1, 5)) + _matrix("rectification_matrix", R)
            + _matrix("projection_matrix", P))


def write_camera_info(cal: Calibration, path: Path, eye: str) -> Path:
    """The camera_info YAML of camera `eye` ("left", "right") at path."""
    write_atomic(Path(path), camera_info_yaml(cal, eye).encode())
    return Path(path)
