"""Transforms from raw inputs to stored samples: resizing, reference pixels, labels.

All geometry is model/camera.py; this module only prepares its inputs.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import torch

from model import camera
from pipeline.decode import RejectError

PARAMS = ("fx", "fy", "px", "py", "b", "d", "tx", "ty", "tz", "pitch")   # the paper's column order
UNITS = {"fx": "px", "fy": "px", "px": "px", "py": "px", "b": "m", "d": "px", "tx": "m", "ty": "m", "tz": "m",
         "pitch": "rad", "X": "m", "Y": "m", "Z": "m"}
VECTOR_LABELS = ("vx", "vy", "vz", "wc")                                  # unit 3-vectors, columns vx_0..vx_2 ...
DERIVED = ("X", "Y", "Z") + tuple(f"{n}_{k}" for n in VECTOR_LABELS for k in range(3))


def resize_image(image: np.ndarray, width: int, height: int) -> np.ndarray:
    if image.shape[1] == width and image.shape[0] == height:
        return image
    shrink = width < image.shape[1] or height < image.shape[0]
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def stored_coordinate(raw: float, scale: float) -> float:
    """Pixel coordinate after a resize by `scale` (pixel centres at integers, cv2.resize convention)."""
    return (raw + 0.5) * scale - 0.5


def smooth_depth_mask(depth: np.ndarray, max_ratio: float = 1.05) -> np.ndarray:
    """Pixels with finite positive depth whose 3x3 neighbourhood lies on one surface (no depth edge)."""
    finite = np.isfinite(depth) & (depth > 0)
    d = np.where(finite, depth, np.inf).astype(np.float32)
    hi = cv2.dilate(d, np.ones((3, 3), np.uint8))
    lo = cv2.erode(np.where(finite, depth, 0).astype(np.float32), np.ones((3, 3), np.uint8))
    with np.errstate(invalid="ignore", divide="ignore"):
        return finite & np.isfinite(hi) & (lo > 0) & (hi / lo < max_ratio)


def nearest_valid_pixel(valid: np.ndarray, target: tuple[float, float]) -> tuple[int, int] | None:
    """(u, v) of the valid pixel nearest to target (u, v); ties to the first in row-major order.

    Searches growing windows around the target: a pixel inside a window of
    radius r at distance <= r is the nearest overall; otherwise widen.
    """
    height, width = valid.shape
    tu, tv = target
    for radius in (4, 16, max(height, width)):
        u0, v0 = max(int(np.floor(tu - radius)), 0), max(int(np.floor(tv - radius)), 0)
        u1, v1 = min(int(np.ceil(tu + radius)) + 1, width), min(int(np.ceil(tv + radius)) + 1, height)
        vs, us = np.nonzero(valid[v0:v1, u0:u1])
        if len(us) == 0:
            continue
        dist2 = (us + u0 - tu) ** 2 + (vs + v0 - tv) ** 2
        i = int(np.argmin(dist2))
        if dist2[i] <= radius ** 2 or radius >= max(height, width):
            return int(us[i] + u0), int(vs[i] + v0)
    return None


def right_view_disparity(left_bgr: np.ndarray, right_bgr: np.ndarray) -> np.ndarray:
    """Disparity of the right image's pixels by OpenCV StereoSGBM (float32, NaN where unmatched).

    SGBM gives the left view's disparity; mirroring both images and swapping
    them gives the right view's.
    """
    left = cv2.cvtColor(np.ascontiguousarray(right_bgr[:, ::-1]), cv2.COLOR_BGR2GRAY)
    right = cv2.cvtColor(np.ascontiguousarray(left_bgr[:, ::-1]), cv2.COLOR_BGR2GRAY)
    width = left.shape[1]
    num = max(16, min(256, int(width / 2) // 16 * 16))
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=num, blockSize=5, P1=8 * 25, P2=32 * 25,
                                 uniquenessRatio=10, speckleWindowSize=50, speckleRange=2, disp12MaxDiff=1,
                                 mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    disp = sgbm.compute(left, right).astype(np.float32)[:, ::-1] / 16.0
    return np.where(disp > 0, disp, np.nan).astype(np.float32)


def _t(values) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64)


def cvgl_camera(raw: dict, layout: str, units: str, npy_convention: str, width0: int, height0: int, sx: float,
                sy: float) -> dict:
    """The nine camera parameters (all but d) of the right camera, at the stored resolution.

    CVGL: W is the left camera's FLU frame, (tx, ty, tz, pitch) the right camera relative to it, b = |t|.
    """
    if layout == "episodes":
        position = _t([[raw["x"], raw["y"], raw["z"]]]) * {"m": 1.0, "cm": 0.01}[units]
        t, pitch = camera.carla_to_world(position, _t([raw["pitch"]]))
        f0 = camera.horizontal_fov_to_focal(_t([math.radians(raw["fov"])]), _t([float(width0)]))
        K0 = camera.intrinsics_matrix(f0, f0, _t([(width0 - 1) / 2.0]), _t([(height0 - 1) / 2.0]))
    else:
        if npy_convention == "carla":
            t, pitch = camera.carla_to_world(_t([[raw["x"], raw["y"], raw["z"]]]), _t([raw["pitch"]]))
        else:
            t, pitch = _t([[raw["x"], raw["y"], raw["z"]]]), _t([raw["pitch"]])
        K0 = camera.intrinsics_matrix(_t([raw["fx"]]), _t([raw["fy"]]), _t([raw["U0"]]), _t([raw["V0"]]))
    K = camera.rescale_intrinsics(K0, _t([sx]), _t([sy]))
    fx, fy, px, py = (c.item() for c in camera.matrix_to_intrinsics(K))
    tx, ty, tz = t[0].tolist()
    b = float(torch.linalg.norm(t[0])) if layout == "episodes" else raw["baseline"]
    return {"fx": fx, "fy": fy, "px": px, "py": py, "b": b, "tx": tx, "ty": ty, "tz": tz, "pitch": pitch.item()}


def derived_labels(params: dict, uv: np.ndarray, disparity: np.ndarray) -> dict:
    """Back-projected reference points, vanishing points and world-origin image of the labelled camera.

    Args:
        params: the ten parameters; uv: (R,2) reference pixels; disparity: (R,) their d.
    Returns:
        {"points": (R,3) list, "vx","vy","vz","wc": 3-lists}
    """
    K = camera.intrinsics_matrix(_t([params["fx"]]), _t([params["fy"]]), _t([params["px"]]), _t([params["py"]]))
    t = _t([[params["tx"], params["ty"], params["tz"]]])
    pitch = _t([params["pitch"]])
    points = camera.disparity_to_points(_t(uv)[None], _t(disparity)[None], K, _t([params["b"]]), pitch, t)[0]
    P = camera.camera_projection_matrix(K, pitch, t)
    V = camera.vanishing_points(P)[0]
    return {"points": points.tolist(), "vx": V[:, 0].tolist(), "vy": V[:, 1].tolist(), "vz": V[:, 2].tolist(),
            "wc": camera.world_origin_image(P)[0].tolist()}


def reference_pixels(targets: list, loaded: dict, params: dict, size: tuple[int, int], sx: float, sy: float,
                     d_mode: str, left_small: np.ndarray, right_small: np.ndarray) -> tuple[np.ndarray, np.ndarray, str]:
    """Reference pixels (R,2) in stored coordinates of the labelled (right) image, their d (R,), and d's source.

    depth: d = fx b / depth of the chosen pixel (exact by construction); the pixel
    is the nearest to each target on a smooth surface of finite depth (never sky).
    sgbm: d from OpenCV StereoSGBM (median of a 5x5 window of matches).
    released: the array release's disparity (one value per sample) at the target pixels.
    """
    width, height = size
    depth = loaded["depth_right"]
    uv, ds = [], []
    if d_mode == "auto":
        d_mode = "depth" if depth is not None else ("released" if "disparity" in loaded["raw"] else "sgbm")
    if d_mode == "depth":
        if depth is None:
            raise RejectError("missing_file", f"{loaded['sources']['right']}: no RightDepth_ array for d")
        valid = smooth_depth_mask(depth)
        h0, w0 = depth.shape
        for fu, fv in targets:
            hit = nearest_valid_pixel(valid, (fu * (w0 - 1), fv * (h0 - 1)))
            if hit is None:
                raise RejectError("no_reference_pixel", f"{loaded['sources']['right']}: no pixel of finite depth "
                                                        "on a smooth surface for the reference pixel")
            uv.append((stored_coordinate(hit[0], sx), stored_coordinate(hit[1], sy)))
            ds.append(params["fx"] * params["b"] / float(depth[hit[1], hit[0]]))
    elif d_mode == "sgbm":
        disp = right_view_disparity(left_small, right_small)
        valid = np.isfinite(disp)
        for fu, fv in targets:
            hit = nearest_valid_pixel(valid, (fu * (width - 1), fv * (height - 1)))
            if hit is None:
                raise RejectError("no_reference_pixel", f"{loaded['sources']['right']}: StereoSGBM matched no pixel")
            u, v = hit
            window = disp[max(v - 2, 0):v + 3, max(u - 2, 0):u + 3]
            uv.append((float(u), float(v)))
            ds.append(float(np.nanmedian(window)))
    elif d_mode == "released":
        d = loaded["raw"]["disparity"] * sx
        for fu, fv in targets:
            uv.append((float(round(fu * (width - 1))), float(round(fv * (height - 1)))))
            ds.append(d)
    else:
        raise ValueError(f"unknown d source {d_mode!r}")
    return np.array(uv, np.float64), np.array(ds, np.float64), d_mode
