"""KITTI's calibration files: calib.txt, the object benchmark's layout (P0..P3 and R0_rect of the rectified rig:
what its devkit and loaders of the object and stereo benchmarks read), and calib_cam_to_cam.txt, the raw
recordings' layout (S, K, D, R, T, S_rect, R_rect, P_rect of cameras 00..03) that pykitti's raw loader reads.

Convention: KITTI's camera 00 is the reference (here the left camera, and 02 the same camera: one pair serves as
KITTI's grey 00/01 and colour 02/03 pairs); R_0x, T_0x take points of camera 00's frame into camera x's
(stereoCalibrate's R, T, metres), R_rect_0x rotates camera x's frame into the rectified frame the P_rect act on."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.calibration import Calibration, intrinsics, rectification, require_horizontal, stereo_extrinsics
from pipeline.shards.writer import write_atomic

RAW_FILE = "calib_cam_to_cam.txt"


def write_kitti_calib(cal: Calibration, path: Path) -> Path:
    """KITTI calib.txt of the rectified rig: P0 = P2 = the left P_rect, P1 = P3 = the right one (one pair serves as
    KITTI's grey and colour cameras), 12 numbers each, row-major; R0_rect = R1 (9 numbers), the rotation from the
    left camera's optical frame into the rectified frame the P act on."""
    rect = rectification(cal)
    require_horizontal(rect, "a KITTI calib")
    text = "".join(_row(f"P{i}", rect.P1 if i % 2 == 0 else rect.P2) for i in range(4)) + _row("R0_rect", rect.R1)
    write_atomic(Path(path), text.encode())
    return Path(path)


def read_kitti_calib(path: Path) -> dict:
    """{"P0".."P3": (3,4), "R0_rect": (3,3)} of a KITTI calib.txt (lines `NAME: numbers`)."""
    out = {}
    for line in Path(path).read_text().splitlines():
        name, _, numbers = line.partition(":")
        if numbers.strip():
            values = np.array([float(v) for v in numbers.split()])
            out[name.strip()] = values.reshape(3, 4) if values.size == 12 else values.reshape(3, 3)
    return out


def _row(name: str, values) -> str:
    return f"{name}: " + " ".join(f"{float(v):.12e}" for v in np.ravel(values)) + "\n"


def write_kitti_raw_calib(cal: Calibration, path: Path) -> Path:
    """calib_cam_to_cam.txt of the raw recordings: cameras 00 and 02 the left camera, 01 and 03 the right one;
    S the original size, K, D (5) the camera's, R, T its pose from camera 00, S_rect the rectified size, R_rect
    (stereoRectify's R1, R2), P_rect (P1, P2)."""
    rect = rectification(cal)
    require_horizontal(rect, "a KITTI raw calib")
    R, T = stereo_extrinsics(cal)
    size = [float(v) for v in cal.image_size]
    text = "calib_time: 01-Jan-2000 00:00:00\ncorner_dist: 0.000000e+00\n"   # fields pykitti skips; no board here
    for index in range(4):
        eye = "left" if index % 2 == 0 else "right"
        pose = (np.eye(3), np.zeros(3)) if eye == "left" else (R, T)
        rectified = (rect.R1, rect.P1) if eye == "left" else (rect.R2, rect.P2)
        text += "".join(_row(f"{name}_0{index}", value) for name, value in (
            ("S", size), ("K", intrinsics(cal, eye)), ("D", cal.D(eye)), ("R", pose[0]), ("T", pose[1]),
            ("S_rect", size), ("R_rect", rectified[0]), ("P_rect", rectified[1])))
    write_atomic(Path(path), text.encode())
    return Path(path)
