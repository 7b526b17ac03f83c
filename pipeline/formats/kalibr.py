"""Kalibr's camera chain, camchain.yaml: cam0 (left) and cam1 (right), each camera_model pinhole, intrinsics
[fu, fv, pu, pv], distortion_model radtan with distortion_coeffs [k1, k2, r1, r2], resolution [width, height];
cam1's T_cn_cnm1, the 4x4 transform taking points of cam0's frame into cam1's.

Convention: Kalibr's frames are the optical ones (x right, y down, z forward), so T_cn_cnm1 = [R T; 0 0 0 1] of
stereoCalibrate (x_right = R x_left + T, metres). radtan has no k3: a calibration with k3 != 0 cannot be written."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.calibration import Calibration, intrinsics, placeholder_note, stereo_extrinsics
from pipeline.shards.writer import write_atomic

def _camera(cal: Calibration, eye: str) -> str:
    K, D = intrinsics(cal, eye), cal.D(eye)
    if D[4] != 0.0:
        raise ValueError(f"distortion['{eye}'] k3 = {D[4]}: Kalibr's radtan model has no k3")
    numbers = lambda values: "[" + ", ".join(f"{float(v):.12g}" for v in values) + "]"
    return (f"  camera_model: pinhole\n  intrinsics: {numbers([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])}\n"
            f"  distortion_model: radtan\n  distortion_coeffs: {numbers(D[:4])}\n"
            f"  resolution: [{int(cal.image_size[0])}, {int(cal.image_size[1])}]\n  rostopic: /{eye}/image_raw\n")


def camchain_yaml(cal: Calibration) -> str:
    """camchain.yaml's text."""
    R, T = stereo_extrinsics(cal)
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, T
    rows = "".join(f"  - [{', '.join(f'{float(v):.12g}' for v in row)}]\n" for row in M)
    note = "# stereocal calibration\n" + (f"# {placeholder_note(cal)}\n" if placeholder_note(cal) else "")
    return (note + "cam0:\n" + _camera(cal, "left") + "  cam_overlaps: [1]\n"
            + "cam1:\n  T_cn_cnm1:\n" + rows + _camera(cal, "right")
            + "  cam_overlaps: [0]\n")


def write_camchain(cal: Calibration, path: Path) -> Path:
    write_atomic(Path(path), camchain_yaml(cal).encode())
    return Path(path)
