"""Transforms from raw inputs to stored samples: resizing, reference pixels, labels.

The formulas are model/camera.py's; this module prepares their inputs and runs OpenCV (resizing, stereo
rectification and block matching, the disparity warp) on images.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from model import camera
from model.config import merge_settings
from pipeline.decode import RejectError

def resize_image(image: np.ndarray, width: int, height: int) -> np.ndarray:
    if image.shape[1] == width and image.shape[0] == height:
        return image
    shrink = width < image.shape[1] or height < image.shape[0]
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


@dataclass(frozen=True)
class Fit:
    """How a raw image maps onto the stored one: resize to `resized`, then pad to `size`;
    u' = (u + 0.5) sx - 0.5 + ox, v' = (v + 0.5) sy - 0.5 + oy."""
    size: tuple[int, int]      # stored (W, H)
    resized: tuple[int, int]   # (w, h) after the resize, before padding
    sx: float
    sy: float
    ox: int = 0
    oy: int = 0


def fit_geometry(width0: int, height0: int, size: int, keep_aspect: bool = False) -> Fit:
    """Square stretch (the paper's choice: separate x and y factors) or aspect-keeping resize + padding."""
    if not keep_aspect:
        return Fit((size, size), (size, size), size / width0, size / height0)
    s = size / max(width0, height0)
    w, h = max(1, round(width0 * s)), max(1, round(height0 * s))
    return Fit((size, size), (w, h), w / width0, h / height0, (size - w) // 2, (size - h) // 2)


def fit_image(image: np.ndarray, fit: Fit, fill=0) -> np.ndarray:
    out = resize_image(image, *fit.resized)
    if fit.resized == fit.size:
        return out
    (W, H), (w, h) = fit.size, fit.resized
    return cv2.copyMakeBorder(out, fit.oy, H - h - fit.oy, fit.ox, W - w - fit.ox, cv2.BORDER_CONSTANT, value=fill)


def fit_disparity(disparity: np.ndarray, fit: Fit, min_valid: float = 0.5) -> np.ndarray:
    """Resize a disparity map (NaN invalid) valid-aware and scale its values by sx.

    Each stored pixel is the mean of the valid raw pixels under it (invalid ones
    never enter the mean) and is valid when at least `min_valid` of them are.
    """
    valid = np.isfinite(disparity)
    total = resize_image(np.nan_to_num(disparity.astype(np.float32, copy=False), nan=0.0), *fit.resized)
    weight = resize_image(valid.astype(np.float32), *fit.resized)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(weight >= min_valid, total / weight * fit.sx, np.nan).astype(np.float32)
    return fit_image(mean, fit, fill=np.nan)


def disparity_reference_pixels(targets: list, disparity: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Reference pixels nearest to the targets (fractions of the image) with valid disparity, and a robust d:
    the median of the valid pixels in a window x window neighbourhood. Returns uv (R,2), d (R,)."""
    height, width = disparity.shape
    valid = np.isfinite(disparity)
    uv, ds = [], []
    half = window // 2
    for fu, fv in targets:
        hit = nearest_valid_pixel(lambda rows, cols: valid[rows, cols], valid.shape,
                                  (fu * (width - 1), fv * (height - 1)))
        if hit is None:
            raise RejectError("no_reference_pixel", "no valid disparity for a reference pixel")
        u, v = hit
        uv.append((float(u), float(v)))
        ds.append(float(np.nanmedian(disparity[max(v - half, 0):v + half + 1, max(u - half, 0):u + half + 1])))
    return np.array(uv, np.float64), np.array(ds, np.float64)


def warp_left_to_right(left: np.ndarray, disparity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Synthesise the right view of a rectified pair from the left image and its disparity (NaN invalid).

    The disparity is forward-warped to the right view (left pixel u lands at
    u - d; each lands on both neighbouring columns so stretched surfaces leave no
    cracks) with a z-buffer: where several land, the largest disparity, the
    nearest surface, wins, so occluded background never shows through. The
    colours are then sampled back from the left image at u_r + d_r (bilinear).
    Right pixels nothing lands on (disoccluded, or no disparity) are holes.

    Returns:
        right (H,W,3) uint8 (holes black), valid (H,W) bool (False: hole).
    """
    height, width = disparity.shape
    vs, us = np.nonzero(np.isfinite(disparity) & (disparity > 0))
    d = disparity[vs, us].astype(np.float64)
    target = us - d
    cols = np.concatenate([np.floor(target), np.floor(target) + 1]).astype(np.int64)
    rows, dd = np.concatenate([vs, vs]), np.concatenate([d, d])
    inside = (cols >= 0) & (cols < width) & (np.abs(cols - np.concatenate([target, target])) < 1.0)
    flat, dd = rows[inside] * width + cols[inside], dd[inside]
    order = np.lexsort((-dd, flat))                       # by target pixel, largest disparity first
    flat, dd = flat[order], dd[order]
    first = np.ones(len(flat), bool)
    first[1:] = flat[1:] != flat[:-1]
    right_disp = np.full(height * width, np.nan)
    right_disp[flat[first]] = dd[first]
    right_disp = right_disp.reshape(height, width)
    valid = np.isfinite(right_disp)
    map_x = (np.arange(width)[None, :] + np.where(valid, right_disp, 0)).astype(np.float32)
    map_y = np.repeat(np.arange(height, dtype=np.float32)[:, None], width, 1)
    right = cv2.remap(left, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    right[~valid] = 0
    return right, valid


def smooth_depth_mask(depth: np.ndarray, max_ratio: float = 1.05) -> np.ndarray:
    """Pixels with finite positive depth whose 3x3 neighbourhood lies on one surface (no depth edge)."""
    finite = np.isfinite(depth) & (depth > 0)
    d = np.where(finite, depth, np.inf).astype(np.float32)
    hi = cv2.dilate(d, np.ones((3, 3), np.uint8))
    lo = cv2.erode(np.where(finite, depth, 0).astype(np.float32), np.ones((3, 3), np.uint8))
    with np.errstate(invalid="ignore", divide="ignore"):
        return finite & np.isfinite(hi) & (lo > 0) & (hi / lo < max_ratio)


def smooth_depth_region(depth: np.ndarray, rows: slice, cols: slice) -> np.ndarray:
    """smooth_depth_mask of depth[rows, cols], computed on that region (plus a 1-pixel margin) only."""
    r0, r1 = max(rows.start - 1, 0), min(rows.stop + 1, depth.shape[0])
    c0, c1 = max(cols.start - 1, 0), min(cols.stop + 1, depth.shape[1])
    mask = smooth_depth_mask(depth[r0:r1, c0:c1])
    return mask[rows.start - r0:rows.stop - r0, cols.start - c0:cols.stop - c0]


def nearest_valid_pixel(valid_in, shape: tuple[int, int], target: tuple[float, float]) -> tuple[int, int] | None:
    """(u, v) of the valid pixel nearest to target (u, v); ties to the first in row-major order.

    valid_in(rows, cols) gives the validity mask of a region. Searches growing
    windows around the target: a valid pixel at distance <= r inside the window
    of radius r is the nearest overall; otherwise widen.
    """
    height, width = shape
    tu, tv = target
    for radius in (4, 16, max(height, width)):
        u0, v0 = max(int(np.floor(tu - radius)), 0), max(int(np.floor(tv - radius)), 0)
        u1, v1 = min(int(np.ceil(tu + radius)) + 1, width), min(int(np.ceil(tv + radius)) + 1, height)
        vs, us = np.nonzero(valid_in(slice(v0, v1), slice(u0, u1)))
        if len(us) == 0:
            continue
        dist2 = (us + u0 - tu) ** 2 + (vs + v0 - tv) ** 2
        i = int(np.argmin(dist2))
        if dist2[i] <= radius ** 2 or radius >= max(height, width):
            return int(us[i] + u0), int(vs[i] + v0)
    return None


# StereoSGBM settings of block_matching_disparity (the ingest's d and `pipeline calibrate`'s point cloud); one
# comment per key.
SGBM_DEFAULTS = {
    "width_fraction": 0.5,     # numDisparities: this fraction of the image width, rounded down to a multiple of 16
    "max_disparities": 256,    # ... and at most this many (SGBM's time and memory grow with it)
    "block_size": 5,           # px, the matched window (odd)
    "p1_per_pixel": 4,         # P1 = this x block_size^2: 4, not the usual 8: on rendered 150 px rigs the median
                               # error of d fell from 4.7 to 4.2 %
    "p2_per_pixel": 32,        # P2 = this x block_size^2 (OpenCV's suggestion), the penalty of a disparity jump
    "uniqueness_ratio": 10,    # %, the best match must beat the second best by this margin
    "speckle_window_size": 50,  # px, connected regions smaller than this are speckles and dropped
    "speckle_range": 2,        # px (x16 inside SGBM), disparity variation allowed inside one region
    "disp12_max_diff": 1,      # px, left-right consistency check
}
SGBM_LIMITS = {"width_fraction": "(0, 1]", "max_disparities": "[16, 4096]", "block_size": "[1, 51]",
               "p1_per_pixel": "[0, inf)", "p2_per_pixel": "[0, inf)", "uniqueness_ratio": "[0, 100]",
               "speckle_window_size": "[0, inf)", "speckle_range": "[0, inf)", "disp12_max_diff": "[-1, inf)"}


def block_matching_disparity(image_bgr: np.ndarray, other_bgr: np.ndarray, other_side: str,
                             settings: dict | None = None) -> np.ndarray:
    """Disparity of `image`'s pixels against `other` by OpenCV StereoSGBM (float32, NaN where unmatched), for a
    row-aligned (rectified) pair.

    other_side "right": `other` was taken from the right, a point at column u appears at u - d there (SGBM's own
    case, image = its left view); "left": from the left, the point appears at u + d (the right view of a pair):
    mirroring both images turns that into SGBM's case. settings: overrides of SGBM_DEFAULTS. An image too small
    for SGBM's window and its least disparity range (16) has no match: all NaN (OpenCV would crash on it).
    """
    if other_side not in ("left", "right"):
        raise ValueError(f"other_side must be 'left' or 'right', got {other_side!r}")
    s = merge_settings(SGBM_DEFAULTS, settings, SGBM_LIMITS, "StereoSGBM")
    mirror = (lambda a: np.ascontiguousarray(a[:, ::-1])) if other_side == "left" else np.ascontiguousarray
    first, second = (mirror(cv2.cvtColor(a, cv2.COLOR_BGR2GRAY)) for a in (image_bgr, other_bgr))
    num = max(16, min(int(s["max_disparities"]), int(first.shape[1] * s["width_fraction"]) // 16 * 16))
    if first.shape[1] <= num + s["block_size"] or first.shape[0] < s["block_size"]:   # segfaults at 15 px wide
        return np.full(first.shape, np.nan, np.float32)
    area = s["block_size"] ** 2
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=num, blockSize=s["block_size"],
                                 P1=s["p1_per_pixel"] * area, P2=s["p2_per_pixel"] * area,
                                 uniquenessRatio=s["uniqueness_ratio"], speckleWindowSize=s["speckle_window_size"],
                                 speckleRange=s["speckle_range"], disp12MaxDiff=s["disp12_max_diff"],
                                 mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    disp = mirror(sgbm.compute(first, second).astype(np.float32) / 16.0)
    return np.where(disp > 0, disp, np.nan).astype(np.float32)


# cv2.stereoRectify's settings, the same for every rectification of the project (the ingest's block matching, the
# review's camera_info, `pipeline calibrate`'s files); both are OpenCV's defaults, written out.
RECTIFY_FLAGS = cv2.CALIB_ZERO_DISPARITY   # one principal point for both rectified views: infinity has disparity 0
RECTIFY_ALPHA = -1.0                       # no zoom: the rectified focal length stays near the original one. alpha 0
                                           # would crop to pixels valid in both views, which for a strongly rotated
                                           # pair (CVGL: up to 30 degrees) leaves a sliver or nothing


def stereo_rectify(K: np.ndarray, R: np.ndarray, T: np.ndarray, size: tuple[int, int],
                   D1: np.ndarray | None = None, D2: np.ndarray | None = None, K2: np.ndarray | None = None,
                   alpha: float = RECTIFY_ALPHA) -> tuple:
    """cv2.stereoRectify of two cameras, K (3,3) the left one's (and the right one's unless K2), with
    stereoCalibrate's R (3,3), T (3,) and size (width, height): (R1, R2, P1, P2, Q, roi1, roi2) with RECTIFY_FLAGS
    and alpha (default RECTIFY_ALPHA). D1, D2: each camera's OpenCV distortion (5,) (None: distortion-free); the
    same D then goes to cv2.initUndistortRectifyMap."""
    dist = lambda D: np.zeros(5) if D is None else np.asarray(D, np.float64).reshape(-1)
    return cv2.stereoRectify(np.asarray(K, np.float64), dist(D1), np.asarray(K if K2 is None else K2, np.float64),
                             dist(D2),
                             (int(size[0]), int(size[1])), np.asarray(R, np.float64),
                             np.asarray(T, np.float64).reshape(3, 1), flags=RECTIFY_FLAGS, alpha=alpha)


def rectified_block_matching_depth(left_bgr: np.ndarray, right_bgr: np.ndarray, K: np.ndarray, pitch: float,
                                   t: np.ndarray) -> np.ndarray:
    """Depth (H,W) float32 along the right camera's optical axis of the right image's pixels (NaN: no reliable
    match), by StereoSGBM on the pair rectified with its calibration.

    CVGL rig: W is the left camera's FLU frame, the right camera has pitch and centre t in W, both share K (raw
    pixels). cv2.stereoRectify (with camera.stereo_extrinsics' R, T) gives each camera a rectifying rotation;
    the pair is remapped, matched along the baseline (rows, or columns for a vertical baseline), and every
    original right pixel reads the rectified right view's disparity where it lands there (cv2.undistortPoints),
    which camera.rectified_disparity_to_depth turns into depth along the original right axis.
    """
    height, width = right_bgr.shape[:2]
    R, T = (x[0].numpy() for x in camera.stereo_extrinsics(camera.as_float64([pitch]), camera.as_float64(np.asarray(t)[None])))
    none = np.zeros(5)
    R1, R2, P1, P2, _, _, _ = stereo_rectify(K, R, T, (width, height))
    axis = 0 if abs(P2[0, 3]) >= abs(P2[1, 3]) else 1        # stereoRectify picks the dominant baseline axis
    focal_baseline = float(P2[axis, 3])
    if not np.isfinite(focal_baseline) or focal_baseline == 0:
        return np.full((height, width), np.nan, np.float32)
    views = [cv2.remap(image, *cv2.initUndistortRectifyMap(K, none, rot, proj, (width, height), cv2.CV_32FC1),
                       cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
             for image, rot, proj in ((left_bgr, R1, P1), (right_bgr, R2, P2))]
    along = (lambda a: np.ascontiguousarray(np.swapaxes(a, 0, 1))) if axis == 1 else (lambda a: a)
    # f' t'_axis < 0: the right camera sits on the positive side, so the left view is on its "left"
    side = "left" if focal_baseline < 0 else "right"
    disp = along(block_matching_disparity(along(views[1]), along(views[0]), side))
    vs, us = np.mgrid[0:height, 0:width]
    uv = np.stack([us, vs], -1).reshape(-1, 1, 2).astype(np.float64)
    rect = cv2.undistortPoints(uv, K, none, R=R2, P=P2).reshape(height, width, 2).astype(np.float32)
    # bilinear: a pixel whose four rectified neighbours are not all matched stays NaN
    sampled = cv2.remap(disp, rect[..., 0], rect[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                        borderValue=np.nan)
    valid = np.isfinite(sampled) & (sampled > 0)
    safe = np.where(valid, sampled, 1.0).reshape(1, -1)
    depth = camera.rectified_disparity_to_depth(
        camera.as_float64(uv.reshape(1, -1, 2)), camera.as_float64(safe), camera.as_float64(K[None]),
        camera.as_float64(R2[None]), camera.as_float64([abs(focal_baseline)]))[0].numpy().reshape(height, width)
    return np.where(valid & (depth > 0), depth, np.nan).astype(np.float32)


def planar_depth_mask(depth: np.ndarray, radius: int = 1, tolerance: float = 0.01) -> np.ndarray:
    """Pixels of finite positive depth with no depth edge within `radius` pixels.

    On any plane the inverse depth is affine in the pixel coordinates, so a pixel lies on one surface with its
    8 neighbours when the second differences of 1/depth through it (along rows, columns and both diagonals) are
    at most `tolerance` times its 1/depth. Unlike smooth_depth_mask's depth ratio, this passes slanted planes
    (the road towards the horizon) and stops at jumps; the window then grows to the radius by erosion.
    """
    inverse = np.where(np.isfinite(depth) & (depth > 0), 1.0 / np.where(depth > 0, depth, 1.0), np.nan)
    padded = np.pad(inverse, 1, constant_values=np.nan)
    h, w = depth.shape
    at = lambda dv, du: padded[1 + dv:1 + dv + h, 1 + du:1 + du + w]
    planar = np.isfinite(inverse)
    with np.errstate(invalid="ignore"):
        for dv, du in ((0, 1), (1, 0), (1, 1), (1, -1)):
            planar &= np.abs(at(dv, du) + at(-dv, -du) - 2.0 * inverse) <= tolerance * inverse
    if radius > 1:
        planar = cv2.erode(planar.astype(np.uint8), np.ones((2 * radius - 1, 2 * radius - 1), np.uint8),
                           borderValue=0) > 0
    return planar


def dense_disparity(depth: np.ndarray, fx: float, baseline: float, fit: Fit, edges: bool) -> np.ndarray:
    """The stored disparity map d = fx b / depth (NaN invalid) of a raw depth map (inf / NaN: sky, no match).

    focal_baseline = fx b at the raw size (fit_disparity scales d by sx to the stored size). When the map is
    resized each stored pixel averages the raw pixels under it; with `edges` (an exact depth map) pixels near
    a depth edge are dropped first (planar_depth_mask over a stored pixel's footprint), so no stored pixel
    averages two surfaces, and a stored pixel needs its whole footprint valid: a partial one would move the
    mean off the pixel's centre (half a raw pixel is a few % of d on a wall seen at a grazing angle). A map
    stored at its raw size averages nothing: every finite pixel stays.
    """
    valid = np.isfinite(depth) & (depth > 0)
    resized = fit.resized != (depth.shape[1], depth.shape[0])
    if edges and resized:
        valid = planar_depth_mask(depth, radius=max(1, math.ceil(max(1.0 / fit.sx, 1.0 / fit.sy) - 1e-9)))
    d = camera.depth_to_disparity(torch.from_numpy(np.ascontiguousarray(depth))[None], camera.as_float64([fx]),
                                  camera.as_float64([baseline]))[0].numpy()
    raw = np.where(valid, d, np.nan).astype(np.float32)
    return fit_disparity(raw, fit, min_valid=1.0 - 1e-3 if edges else 0.5)


def derived_labels(params: dict, uv: np.ndarray, disparity: np.ndarray) -> dict[str, np.ndarray]:
    """Back-projected reference points, vanishing points and world-origin image of the labelled cameras.

    Args:
        params: the ten parameters, each (B,); uv: (B,R,2) reference pixels; disparity: (B,R) their d.
    Returns:
        {"points": (B,R,3), "vx", "vy", "vz", "wc": (B,3)}
    """
    K = camera.intrinsics_matrix(*(camera.as_float64(params[n]) for n in ("fx", "fy", "px", "py")))
    t = camera.as_float64(np.stack([params["tx"], params["ty"], params["tz"]], -1))
    pitch = camera.as_float64(params["pitch"])
    points = camera.disparity_to_points(camera.as_float64(uv), camera.as_float64(disparity), K,
                                        camera.as_float64(params["b"]), pitch, t)
    P = camera.camera_projection_matrix(K, pitch, t)
    V = camera.vanishing_points(P)
    return {"points": points.numpy(), "vx": V[:, :, 0].numpy(), "vy": V[:, :, 1].numpy(),
            "vz": V[:, :, 2].numpy(), "wc": camera.world_origin_image(P).numpy()}


def resolve_d_source(d_mode: str, loaded: dict) -> str:
    """The d source a CVGL input uses: "auto" is the renderer's depth when present, the array release's value when
    released, else block matching; an explicit "depth" needs the depth array."""
    if d_mode == "auto":
        return "depth" if loaded["depth_right"] is not None else ("released" if "disparity" in loaded["raw"]
                                                                  else "sgbm")
    if d_mode == "depth" and loaded["depth_right"] is None:
        raise RejectError("missing_file", f"{loaded.get('depth_file', loaded['sources']['right'])}: no RightDepth_ "
                                          "array for d")
    if d_mode not in ("depth", "sgbm", "released"):
        raise ValueError(f"unknown d source {d_mode!r}")
    return d_mode


def reference_pixels(targets: list, loaded: dict, size: tuple[int, int], sx: float, sy: float, d_mode: str,
                     disparity: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reference pixels of the labelled (right) image, in stored coordinates, and what gives their d.

    depth: the pixel nearest to each target on a smooth surface of finite depth
    (never sky); d = fx b / depth is exact by construction (computed by the caller).
    sgbm: the stored dense map (block matching on the rectified pair): the valid pixel nearest to each target,
    d the median of its 5x5 window, so the label and the map agree.
    released: the array release's disparity (one value per sample) at the target pixels.

    Args:
        d_mode: a resolved source (resolve_d_source); disparity: (H,W) the stored map, NaN invalid.
    Returns:
        uv (R,2); depth (R,) along the optical axis (NaN unless depth mode);
        disparity (R,) (NaN in depth mode).
    """
    width, height = size
    depth = loaded["depth_right"]
    uv, depths, ds = [], [], []
    if d_mode == "depth":
        h0, w0 = depth.shape
        raw = []
        for fu, fv in targets:
            hit = nearest_valid_pixel(lambda rows, cols: smooth_depth_region(depth, rows, cols), depth.shape,
                                      (fu * (w0 - 1), fv * (h0 - 1)))
            if hit is None:
                raise RejectError("no_reference_pixel", f"{loaded.get('depth_file', loaded['sources']['right'])}: "
                                                        "no pixel of finite depth on a smooth surface for the "
                                                        "reference pixel")
            raw.append(hit)
            depths.append(float(depth[hit[1], hit[0]]))
            ds.append(np.nan)
        uv = camera.rescale_pixels(camera.as_float64([raw]), camera.as_float64([sx]), camera.as_float64([sy]))[0].tolist()
    elif d_mode == "sgbm":
        try:
            uv, ds = disparity_reference_pixels(targets, disparity, 5)
        except RejectError as err:
            raise RejectError(err.kind, f"{loaded['sources']['right']}: block matching on the pair rectified with "
                                        "its calibration matched no pixel (a baseline mostly along the optical "
                                        "axis puts the epipole in the image, where planar rectification fails)"
                              ) from err
        depths = [np.nan] * len(ds)
    elif d_mode == "released":
        for fu, fv in targets:
            uv.append((float(round(fu * (width - 1))), float(round(fv * (height - 1)))))
            depths.append(np.nan)
            ds.append(loaded["raw"]["disparity"] * sx)
    else:
        raise ValueError(f"unknown d source {d_mode!r}")
    return np.array(uv, np.float64), np.array(depths, np.float64), np.array(ds, np.float64)
