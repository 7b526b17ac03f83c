"""Correspondences between the two images of a stereo pair, and their robust two-view models (OpenCV).

Images in, matches out: SIFT keypoints, Lowe's ratio test and a mutual nearest-neighbour check, then MAGSAC++
(cv2.USAC_MAGSAC) for a fundamental matrix (the general two-view model) and a homography (a pure rotation, or a
plane). Given a prior's rotation, dense matches (OpenCV's DIS optical flow on a grid, the right image derotated
first) join SIFT's: on smooth, dark or noisy images SIFT finds few. The calibration solver (model/solver/)
takes these matches and their inlier masks; it never sees pixels.
This lives in pipeline/ beside the other image processing (pipeline/transforms.py's block matching) because it
works on images with OpenCV, while model/ holds the torch geometry and the solver that consume matches.

Pixels are those of the given images (pixel centres at integer coordinates, as OpenCV's keypoints).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from model.config import merge_settings

# Settings of the matcher; one comment per key.
DEFAULTS = {
    "max_features": 4000,          # SIFT keypoints kept per image (the strongest; cv2.SIFT_create nfeatures)
    "contrast_threshold": 0.01,    # SIFT's contrast threshold (OpenCV's 0.04 finds too few on flat or dark images)
    "ratio": 0.8,                  # Lowe's ratio test: best distance < ratio x second best
    "mutual": True,                # keep a match only if each keypoint is the other's nearest neighbour
    "f_threshold_px": 1.0,         # MAGSAC++ threshold for the fundamental matrix, px (Sampson)
    "h_threshold_px": 2.0,         # MAGSAC++ threshold for the homography, px (transfer error)
    "confidence": 0.9999,          # RANSAC confidence of both robust fits
    "max_iters": 10000,            # RANSAC iteration cap of both robust fits
    "seed": 0,                     # cv2.setRNGSeed before the robust fits, so a pair always gives the same inliers
    "dense_grid": 40,              # with a prior (calibrate --run): dense matches added to SIFT's, a grid this many
                                   # points across the width, each followed by OpenCV's DIS optical flow into the
                                   # right image derotated by the prior's rotation (0: SIFT only). On smooth, dark or
                                   # noisy images (a road at dusk) SIFT finds 20-60 matches, the flow hundreds
    "dense_fb_px": 0.3,            # a grid point is kept when the backward flow returns it within this (px)
    "dense_texture_share": 0.7,    # and when its image gradient is among this share of the grid's strongest
    "sift_max_pixels": 8_000_000,  # SIFT runs on a copy of a larger image resized to this many pixels (INTER_AREA),
                                   # keypoints mapped back: OpenCV's SIFT doubles the image first and holds its
                                   # pyramid in float32, 5.6 GB and 20 s for a 24 MP image (1.9 GB at 8 MP)
}
LIMITS = {"max_features": "[8, inf)", "contrast_threshold": "(0, 1)", "ratio": "(0, 1]", "f_threshold_px": "(0, inf)",
          "h_threshold_px": "(0, inf)", "confidence": "(0, 1)", "max_iters": "[1, inf)", "seed": "[0, inf)",
          "dense_grid": "[0, 10000]", "dense_fb_px": "(0, inf)", "dense_texture_share": "(0, 1]",
          "sift_max_pixels": "[1000, inf)"}
MIN_GRADIENT = 8.0                 # least blurred Sobel magnitude of a dense grid point (1 grey level per px): a blank
                                   # or flat image gives no dense matches
MATCH_BLOCK = 1024                 # descriptor rows per block of the distance matrix (1024 x 4000 float32: 16 MB)
MIN_MODEL_MATCHES = 8              # below this many matches neither robust fit is attempted


@dataclass
class Matches:
    """Tentative correspondences of one pair and what the two robust models make of them.

    x1, x2: (N,2) float64 pixels of the left and right image (x1[i] <-> x2[i]);
    inliers_f, inliers_h: (N,) bool, MAGSAC++ inliers of F and of H (all False where no model was fitted);
    F, H: (3,3) with x2^T F x1 = 0 and x2 ~ H x1, or None; size: (width, height) of both images;
    keypoints: (left, right) SIFT keypoint counts; dense: how many of the matches (the last ones) are dense flow's.
    """
    x1: np.ndarray
    x2: np.ndarray
    inliers_f: np.ndarray
    inliers_h: np.ndarray
    F: np.ndarray | None
    H: np.ndarray | None
    size: tuple[int, int]
    keypoints: tuple[int, int]
    dense: int = 0

    def __len__(self) -> int:
        return len(self.x1)


def make_config(overrides: dict | None = None) -> dict:
    """DEFAULTS updated by `overrides`; an unknown key or a value out of LIMITS is a ValueError naming it."""
    return merge_settings(DEFAULTS, overrides, LIMITS, "[matching]")


def to_gray(image: np.ndarray, name: str) -> np.ndarray:
    """8-bit single-channel view of an (H,W) or (H,W,3|4) BGR image; ValueError naming `name` otherwise."""
    if not isinstance(image, np.ndarray) or image.ndim not in (2, 3) or image.size == 0:
        raise ValueError(f"{name}: expected an image array (H,W) or (H,W,C), got "
                         f"{getattr(image, 'shape', type(image).__name__)}")
    if image.ndim == 3 and image.shape[2] not in (1, 3, 4):
        raise ValueError(f"{name}: expected 1, 3 or 4 channels, got {image.shape[2]}")
    if image.dtype != np.uint8:   # 16-bit or float images: scale their range to 8 bits (SIFT runs on 8 bits)
        image = image.astype(np.float64)
        lo, hi = np.nanmin(image), np.nanmax(image)
        image = np.zeros(image.shape, np.uint8) if hi <= lo else ((image - lo) * (255.0 / (hi - lo))).astype(np.uint8)
    if image.ndim == 3:
        image = image[..., 0] if image.shape[2] == 1 else cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY if image.shape[2] == 4
                                                                         else cv2.COLOR_BGR2GRAY)
    return np.ascontiguousarray(image)


def sift_features(gray: np.ndarray, config: dict) -> tuple[np.ndarray, np.ndarray]:
    """(K,2) float64 keypoint pixels and (K,128) float32 SIFT descriptors of an 8-bit image (found on a copy of
    at most sift_max_pixels, their pixels those of the image given)."""
    sift = cv2.SIFT_create(nfeatures=config["max_features"], contrastThreshold=config["contrast_threshold"])
    scale = min(1.0, math.sqrt(config["sift_max_pixels"] / gray.size))
    small = gray if scale == 1.0 else cv2.resize(gray, (max(1, round(gray.shape[1] * scale)),
                                                         max(1, round(gray.shape[0] * scale))),
                                                 interpolation=cv2.INTER_AREA)
    keypoints, descriptors = sift.detectAndCompute(small, None)
    if descriptors is None:
        return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
    points = np.array([k.pt for k in keypoints], np.float64)
    if small is not gray:   # pixel centres at integers: x = (x' + 0.5) W / W' - 0.5
        points = (points + 0.5) * (np.array(gray.shape[1::-1]) / np.array(small.shape[1::-1])) - 0.5
    return points, descriptors


def match_descriptors(d1: np.ndarray, d2: np.ndarray, ratio: float, mutual: bool) -> np.ndarray:
    """(M,2) index pairs (i into d1, j into d2) passing the ratio test (and the mutual check).

    Exact nearest neighbours by brute force, as cv2.BFMatcher(NORM_L2) finds them, from one matrix product of the
    descriptors in blocks of rows: a row's ranking needs |b|^2 - 2 a.b, a column's |a|^2 - 2 a.b, so both directions
    come from the same product, and torch does in 0.15 s on one core what two knnMatch passes did in 0.6 s (4000 x
    4000 SIFT). float32 is exact: OpenCV's SIFT descriptors are whole numbers of norm ~512, so every product and
    sum is an integer below 2^24.
    """
    if len(d1) < 2 or len(d2) < 2:
        return np.zeros((0, 2), np.int64)
    a, b = torch.as_tensor(np.asarray(d1, np.float32)), torch.as_tensor(np.asarray(d2, np.float32))
    norms_a, norms_b = (a * a).sum(1), (b * b).sum(1)
    nearest, best, columns = [], [], []
    for start in range(0, len(a), MATCH_BLOCK):
        block = slice(start, start + MATCH_BLOCK)
        product = a[block] @ b.T
        two, index = torch.topk(norms_b - 2.0 * product, 2, dim=1, largest=False)
        nearest.append(two + norms_a[block, None])           # squared distances of the two nearest
        best.append(index[:, 0])
        value, row = (norms_a[block, None] - 2.0 * product).min(0)
        columns.append((value, row + start))
    squared = torch.cat(nearest).clamp_min(0.0).numpy()
    chosen = torch.cat(best).numpy().astype(np.int64)
    keep = np.sqrt(squared[:, 0]) < ratio * np.sqrt(squared[:, 1])
    pairs = np.stack([np.flatnonzero(keep), chosen[keep]], 1)
    if mutual:   # the nearest left descriptor of each matched right one must be the one that chose it
        values = torch.stack([v for v, _ in columns])
        rows = torch.stack([r for _, r in columns])
        backward = rows.gather(0, values.argmin(0, keepdim=True))[0].numpy()
        pairs = pairs[backward[pairs[:, 1]] == pairs[:, 0]]
    return pairs


def robust_models(x1: np.ndarray, x2: np.ndarray, config: dict) -> tuple:
    """MAGSAC++ fundamental matrix and homography with their inlier masks; (None, no inliers) where the fit fails."""
    n = len(x1)
    none = np.zeros(n, bool)
    if n < MIN_MODEL_MATCHES:
        return None, none, None, none
    F, mask_f = _robust_fit(lambda: cv2.findFundamentalMat(x1, x2, cv2.USAC_MAGSAC, config["f_threshold_px"],
                                                           config["confidence"], config["max_iters"]), config)
    if F is None or F.shape != (3, 3):   # no model, or several stacked (7-point solutions)
        F, mask_f = None, None
    H, mask_h = _robust_fit(lambda: cv2.findHomography(x1, x2, cv2.USAC_MAGSAC, config["h_threshold_px"],
                                                       maxIters=config["max_iters"], confidence=config["confidence"]),
                            config)
    inliers = lambda mask: none if mask is None else mask.ravel().astype(bool)
    return F, inliers(mask_f), H, inliers(mask_h)


def _robust_fit(fit, config: dict) -> tuple:
    """(model, mask) of one seeded MAGSAC++ fit; (None, None) where OpenCV finds none.

    USAC asserts rather than returning nothing on some degenerate sets (e.g. a few matches, most of them the same
    keypoint repeated at other SIFT orientations): that is this pair's lack of a model, not an error of the run.
    """
    cv2.setRNGSeed(config["seed"])
    try:
        return fit()
    except cv2.error:
        return None, None


def dense_matches(g1: np.ndarray, g2: np.ndarray, H: np.ndarray, config: dict) -> tuple[np.ndarray, np.ndarray]:
    """(M,2) left and (M,2) right pixels of a grid over the left grey image, matched by DIS optical flow into the
    right grey image derotated by H (right ~ H left, e.g. a rotation homography K R K^-1): grid points whose
    forward-backward flow closes within dense_fb_px, that land inside the right image, on texture."""
    h, w = g1.shape
    step = max(1, round(w / config["dense_grid"]))
    warped = cv2.warpPerspective(g2, H, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)   # warped(x) = g2(H x)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    forward, backward = dis.calc(g1, warped, None), dis.calc(warped, g1, None)
    ys, xs = np.mgrid[step // 2:h:step, step // 2:w:step]
    x1 = np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float32)
    moved = forward[ys, xs].reshape(-1, 2)
    xd = x1 + moved
    back = cv2.remap(backward, xd[:, :1], xd[:, 1:], cv2.INTER_LINEAR).reshape(-1, 2)
    gradient = cv2.GaussianBlur(cv2.magnitude(cv2.Sobel(g1, cv2.CV_32F, 1, 0), cv2.Sobel(g1, cv2.CV_32F, 0, 1)),
                                (5, 5), 0)[ys, xs].ravel()
    x2 = cv2.perspectiveTransform(xd.reshape(-1, 1, 2).astype(np.float64), H).reshape(-1, 2)
    inside = lambda x: (x[:, 0] >= 0) & (x[:, 0] <= w - 1) & (x[:, 1] >= 0) & (x[:, 1] <= h - 1)
    keep = (inside(xd) & inside(x2) & (np.linalg.norm(moved + back, axis=1) < config["dense_fb_px"])
            & (gradient >= np.quantile(gradient, 1.0 - config["dense_texture_share"])) & (gradient >= MIN_GRADIENT))
    return x1[keep].astype(np.float64), x2[keep]


def match_pair(left: np.ndarray, right: np.ndarray, config: dict | None = None,
               features: tuple | None = None) -> Matches:
    """SIFT's matches between a left and a right image of the same size (BGR or grey, uint8 or wider); densify
    adds dense flow matches to them given a prior's rotation. features: both images' sift_features where the
    caller has them already (rig mode matches every image three times: stereo, and its camera's motion both ways).

    A blank or featureless image gives few or no matches (the solver flags it); images of different sizes or
    that are not images raise ValueError naming what is wrong.
    """
    config = make_config(config)
    g1, g2 = to_gray(left, "left image"), to_gray(right, "right image")
    if g1.shape != g2.shape:
        raise ValueError(f"the images differ in size: left {g1.shape[1]}x{g1.shape[0]}, right "
                         f"{g2.shape[1]}x{g2.shape[0]} (a stereo pair shares one image size)")
    (k1, d1), (k2, d2) = features or (sift_features(g1, config), sift_features(g2, config))
    pairs = match_descriptors(d1, d2, config["ratio"], config["mutual"])
    x1, x2 = k1[pairs[:, 0]], k2[pairs[:, 1]]
    F, inliers_f, H, inliers_h = robust_models(x1, x2, config)
    return Matches(x1, x2, inliers_f, inliers_h, F, H, (g1.shape[1], g1.shape[0]), (len(k1), len(k2)))


def densify(left: np.ndarray, right: np.ndarray, matches: Matches, config: dict | None,
            derotation: np.ndarray) -> Matches:
    """`matches` with its dense rows made anew: dense_matches of the right image derotated by `derotation` (3x3,
    right ~ H left) after the SIFT rows, and both robust models refitted on them all. Unchanged where dense_grid
    is 0 or an image is under 16 px.

    Only with a prior's rotation: DIS follows small motions, and without a prior on f the dense rows of a
    rectified pair let the fit trade a yaw for a baseline on the other side at a far too long f (a rendered
    480x240 pair: f 8x the truth, the right camera on the left)."""
    config = make_config(config)
    g1, g2 = to_gray(left, "left image"), to_gray(right, "right image")
    if config["dense_grid"] <= 0 or min(g1.shape) < 16:
        return matches
    d1, d2 = dense_matches(g1, g2, np.asarray(derotation, np.float64), config)
    sift = len(matches) - matches.dense
    x1 = np.concatenate([np.reshape(matches.x1, (-1, 2))[:sift], d1])
    x2 = np.concatenate([np.reshape(matches.x2, (-1, 2))[:sift], d2])
    F, inliers_f, H, inliers_h = robust_models(x1, x2, config)
    return Matches(x1, x2, inliers_f, inliers_h, F, H, matches.size, matches.keypoints, len(d1))
