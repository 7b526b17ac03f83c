"""OpenCV's files: calibration.yaml (cv2.FileStorage, stereoCalibrate's and stereoRectify's names, E and F) and
the stereo_calib sample's intrinsics.yml (M1 D1 M2 D2) and extrinsics.yml (R T R1 R2 P1 P2 Q), which tools built
on it read.

Convention: stereoCalibrate's, x_right_opt = R x_left_opt + T (optical frames, metres); E = [T]x R and
F = K2^-T E K1^-1 relate undistorted points (cv2.undistortPoints of the original pixels when D is not zero)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from model import camera
from pipeline.calibration import (Calibration, intrinsics, placeholder_note, rectification, replace_from_tmp,
                                  stereo_extrinsics)
from pipeline.transforms import RECTIFY_ALPHA

def essential_and_fundamental(cal: Calibration) -> tuple[np.ndarray, np.ndarray]:
    """E = [T]x R (T in metres) and F = K2^-T E K1^-1 (3,3) of the calibration: x2^T F x1 = 0 for undistorted
    pixels."""
    R, T = stereo_extrinsics(cal)
    K1, K2, R_t, T_t = (camera.as_float64(v[None]) for v in (intrinsics(cal), intrinsics(cal, "right"), R, T))
    E = camera.skew(T_t) @ R_t
    return E[0].numpy(), camera.fundamental_from_pose(K1, K2, R_t, T_t)[0].numpy()


def _image_size(fs: cv2.FileStorage, size) -> None:
    """image_size as a plain sequence [width, height]: tuple(...) of it is what cv2.stereoRectify takes."""
    fs.startWriteStruct("image_size", cv2.FileNode_SEQ | cv2.FileNode_FLOW)
    for v in size:
        fs.write("", int(v))
    fs.endWriteStruct()


def _write(path: Path, items) -> Path:
    """A cv2.FileStorage YAML of items in order: a str is a comment, ("image_size", (w, h)) a plain pair, any
    other (name, value) a node."""
    def write(tmp: Path) -> None:
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_YAML)
        for item in items:
            if isinstance(item, str):
                fs.writeComment(item)
            elif item[0] == "image_size":
                _image_size(fs, item[1])
            else:
                fs.write(*item)
        fs.release()

    return replace_from_tmp(path, write)


def _header(cal: Calibration, text: str) -> list:
    return [text] + ([placeholder_note(cal)] if placeholder_note(cal) else [])


def write_opencv_yaml(cal: Calibration, path: Path) -> Path:
    """calibration.yaml: K1 D1 K2 D2 R T of stereoCalibrate (D1, D2: 1x5, the lens distortion or zeros), E and F,
    image_size ([width, height]) and stereoRectify's R1 R2 P1 P2 Q of the project's rectification."""
    R, T = stereo_extrinsics(cal)
    E, F = essential_and_fundamental(cal)
    rect = rectification(cal)
    rectified = (f"cv2.stereoRectify(K1, D1, K2, D2, image_size, R, T, flags=CALIB_ZERO_DISPARITY, "
                 f"alpha={RECTIFY_ALPHA:g})")
    if rect.refitted:
        rectified = (f"R1, R2 of {rectified}; P1, P2, Q refitted to keep the images (one shared rectified camera, "
                     "zero disparity kept; docs/calibration-outputs.md)")
    header = _header(cal, "stereocal calibration, OpenCV stereoCalibrate convention: x_right = R x_left + T "
                          "(optical frames, metres); K, image_size in pixels of the original images; E, F of "
                          "undistorted points")
    return _write(path, [*header, ("K1", intrinsics(cal)), ("D1", cal.D("left").reshape(1, 5)),
                         ("K2", intrinsics(cal, "right")), ("D2", cal.D("right").reshape(1, 5)), ("R", R),
                         ("T", T.reshape(3, 1)), ("E", E), ("F", F), ("image_size", cal.image_size), rectified,
                         *[(name, getattr(rect, name)) for name in ("R1", "R2", "P1", "P2", "Q")]])


def write_intrinsics(cal: Calibration, path: Path) -> Path:
    """intrinsics.yml of OpenCV's stereo_calib sample: M1 D1 M2 D2."""
    return _write(path, ["stereocal calibration in the layout of OpenCV's stereo_calib sample",
                         ("M1", intrinsics(cal)), ("D1", cal.D("left").reshape(1, 5)),
                         ("M2", intrinsics(cal, "right")), ("D2", cal.D("right").reshape(1, 5))])


def write_extrinsics(cal: Calibration, path: Path) -> Path:
    """extrinsics.yml of OpenCV's stereo_calib sample: R T R1 R2 P1 P2 Q."""
    R, T = stereo_extrinsics(cal)
    rect = rectification(cal)
    return _write(path, [*_header(cal, "stereocal calibration in the layout of OpenCV's stereo_calib sample"),
                         ("R", R), ("T", T.reshape(3, 1)),
                         *[(n, getattr(rect, n)) for n in ("R1", "R2", "P1", "P2", "Q")]])
