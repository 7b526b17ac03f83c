"""The solver's settings (DEFAULTS, one comment per key, make_config), its constants and its result (SolveResult)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from model.config import merge_settings
from model.parameters import PARAMS

# Settings of the solver; one comment per key.
DEFAULTS = {
    "min_inliers": 15,             # fewer F inliers than this: no fit, the prior is returned (flag few_matches)
    "fit_set": "union",            # matches fitted: f_inliers (MAGSAC's F), union (with PoseLib's inliers) or all
    "loss": "cauchy",              # robust loss on the whitened Sampson residual: cauchy or huber
    "loss_scale": 2.0,             # the robust loss's scale, in units of the matching noise
    "noise_px": None,              # matching noise (px) per match; None: robust estimate (MAD) from the inliers
    "noise_floor_px": 0.1,         # least noise the estimate may give (renders match to about 0.15 px)
    "noise_inflation": 1.7,        # noise multiplier for what independent errors miss (so that 68 % intervals hold
                                   # 68 % of the errors on held-out renders; set on seed 7, not the reported seed)
    "fit_principal_point": False,  # also fit px, py (otherwise fixed at the image centre, sigma from the prior)
    "shared_focal": True,          # fx = fy (otherwise log(fy / fx) is fitted too, with its prior)
    "per_camera_focal": False,     # each camera its own focal length: log(f_right / f_left) fitted with the prior
                                   # focal_ratio (the user's --focal-ratio R+-S turns it on, else 1 +- focal_ratio_sigma).
                                   # F shows the ratio even on a parallel rig (vertical disparity grows with the row);
                                   # held at 1, a 3 % mismatch took a synthetic nearly parallel rig's f from 212 to
                                   # 1222 px (true 220). Not the default: on a 4-frame parallel room rig the free ratio
                                   # traded with the weak f (548 +- 503 px for 179, f_unobservable no longer seen)
    "focal_ratio_sigma": 0.02,     # sigma of the generic prior on f_right / f_left around 1 (per_camera_focal): two
                                   # cameras of one model (0.1 gave 663 +- 932 px on that room rig)
    "max_iterations": 60,          # Levenberg-Marquardt iterations per start
    "tolerance": 1e-2,             # converged when a step lowers the cost (chi^2 units) by less: moves ~0.1 sigma
    "poselib_threshold_px": 1.0,   # PoseLib's epipolar threshold (px) for the shared-focal start
    "focal_starts": (0.5, 0.7, 1.4, 2.5),  # further starts: the essential matrix at these multiples of the prior's f
    "f_unobservable_ratio": 0.9,   # f is "prior" when the posterior sigma of log f exceeds this x the prior's
    "t_unobservable_ratio": 0.9,   # t direction is "prior" when its posterior sigma exceeds this x the prior's
    "plane_share": 0.85,           # flag plane_dominant when this share of F's inliers also fit one homography: a
                                   # (nearly) planar scene leaves f, R, t a one-parameter family the prior decides
                                   # (set on seed 8 renders: 13 % of pairs flagged, 5 of the 8 t errors > 10 deg)
    "right_of_left": True,         # the order LEFT RIGHT: the right camera's centre lies to the left camera's right
                                   # (t's W-y <= 0). A general fit that puts it on the left is refitted with that side
                                   # imposed and the refit kept, flag side_from_order, unless the matches fit the left
                                   # side better by more than side_evidence (then the images are swapped and the fit
                                   # says so): a mostly planar scene leaves two (R, t) twins that fit about alike
    "dense_weight": 0.1,           # weight of a dense-flow match (pipeline/matching.py) against a SIFT one in the fit:
                                   # neighbouring grid points share DIS's patches, so their errors are not
                                   # independent (set on seed-7 renders of the training styles at 240 px: the 68 %
                                   # intervals of fx and pitch held 63 % and 52 % of the errors at 0.25, 62 % and
                                   # 60 % at 0.1; SIFT alone, 60 % and 58 % without the prior)
    "side_evidence": 40.0,         # robust cost (chi^2 units) by which the left side must win to be kept (set on
                                   # seed-5 renders of the training styles at 240 px: 58 swapped pairs won by a
                                   # median 285, 52 at the 10th percentile; the two twins of 60 unswapped, 1 and 37)
    "prior_conflict": 4.0,         # a fitted f further than this many prior sigma (in log f) from the prior's is a
                                   # wrong basin, not a measurement (f -> infinity trades the pitch for an image
                                   # shift on a plane): R, t are refitted at the prior's f, flag prior_conflict (set
                                   # on seed-5 and seed-7 renders of the training styles: the largest pull 2.4 sigma)
    "jackknife_blocks": 4,         # sigma at least the delete-a-block jackknife's over this many spatial blocks of
                                   # the matches (a power of two; 0: the posterior's alone): errors shared within a
                                   # part of the image are not independent noise (set on seed-7 renders at 240 px:
                                   # 68 % intervals of fx / pitch held 30 / 25 % of the held-out style's errors
                                   # with 0, 40 / 40 % with 2, 55 / 40 % with 4, 50 / 40 % with 8 blocks; 62 / 60 %
                                   # and 78 / 73 % (4 blocks) on the training styles)
    "profile_offsets": (0.02, 0.05, 0.1, 0.18, 0.3, 0.5, 0.8, 1.2, 1.8, 2.8),   # log f offsets (each side of the fit) at
                                   # which the focal profile refits the pose with f held: the 68 % interval of f is
                                   # where the profile's cost stays within 1 (chi^2 units) of its least; () : none
    "f_unobservable_delta": 4.0,   # under the flat generic prior, f is unobservable (the prior's) where the matches'
                                   # own profile stays within this (chi^2, 2 sigma) over f_unobservable_ratio x 68 % of
                                   # the band: a rectified pair's spurious pull (Middlebury: 1 chi^2 between 480 and
                                   # 1000 px) is no measurement
    "profile_matches": 1500,       # the profile fits at most this many matches (evenly spread, weighted up to the
                                   # whole set's): a rig's union has tens of thousands
    "f_weak": 0.1,                 # flag f_weak when the 68 % interval of f is wider than +- this share of f
    "start_matches": 400,          # the starts are fitted first on this many matches (an even subsample), then
    "start_keep": 2,               # the best this many of them on every match
    "distortion": "off",           # radial lens distortion per camera: off (held at 0, flag distortion_fixed), auto
                                   # (k1, k2 where the matches reach the outer image and they pay their BIC price),
                                   # k1, k1k2 (auto over-fits: docs/rig.md)
    "distortion_outer": 40,        # auto: at least this many matches in each image beyond OUTER_RADIUS of the way
                                   # from the centre to the corners
    "d_neighbours": 24,            # triangulated inliers nearest to a reference pixel that give its d
    "d_min_neighbours": 6,         # fewer: d from the prior (flag d_from_prior)
    "d_extrapolation": 4.0,        # sigma_d grows by this x d x (gap / width)^2, gap: the 3rd-nearest match's distance
}
# The names a prior may give (mu, sigma) for: the ten parameters plus the two other angles of the rotation.
PRIOR_NAMES = PARAMS + ("yaw", "roll")

COVARIANCE_NAMES = PRIOR_NAMES            # fx fy px py b d tx ty tz pitch yaw roll

LOSSES = ("cauchy", "huber")
FOV_RANGE_DEG = (15.0, 130.0)   # horizontal fields of view of real lenses (a 15 deg tele to a 130 deg fisheye-like
                                # wide angle): the generic prior on f is flat over them
BAND_SHARE_68 = 0.6827          # the share of a flat prior's band that holds 68 % of it
BAND_SOFT = 0.05                # the band's walls: one chi^2 unit at 5 % outside it
BAND_REGULARISER = 3.0          # sigma of log f of the Gaussian row under a band: it keeps the normal equations
                                # regular where the data leave f free, and pulls by < 0.1 chi^2 inside the band
FIT_SETS = ("f_inliers", "union", "all")
DTYPE = torch.float64
DISTORTION_NAMES = ((), ("l1L", "l1R"), ("l1L", "l2L", "l1R", "l2R"))   # the model's names per term count
DISTORTION_COLUMNS = {"l1L": 0, "l2L": 1, "l1R": 2, "l2R": 3}            # their columns in the state's "dist"
DISTORTION_SIGMA = {"l1L": 0.3, "l1R": 0.3, "l2L": 0.1, "l2R": 0.1}      # priors: real lenses have |k1| < 0.4
DISTORTION_MODES = {"off": 0, "k1": 1, "k1k2": 2}
DISTORTION_STARTS = (0.0, -0.2, 0.1)   # l1 of both lenses at the starts of the distortion fit: none, barrel,
                                       # pincushion (a wide barrel lens's basin is not reached from 0)
OUTER_RADIUS = 0.6      # "the outer image": beyond this share of the way from the principal point to the corners
PROFILE_INNER = 1.2     # log f offsets beyond this are profiled only where the valley reaches them
JACKKNIFE_FRAMES = 12   # rig mode: the frame jackknife leaves out one of at most this many groups of whole frames
PIN_SIGMA = 1e-4    # relative sigma of f held at the prior's (prior_conflict): the fit of R and t at that f
SIDE_SIGMA = 1e-3   # the imposed side's row: zero up to 0.001 (unit direction) right of the left camera, one chi^2
                    # unit at 0 and stiff beyond, so that its balance with the data lies on the stated side


@dataclass
class SolveResult:
    """One pair's calibration in the project's frame and units (docs/conventions.md), pixels of the original image.

    params, sigma: the ten PARAMS (fx, fy, px, py in px; b, tx, ty, tz in m; d in px; pitch in rad) and one sigma
    each; yaw, roll (rad) and their sigmas: the rest of the right camera's relative rotation;
    model: "general" (F), "rotation" (K R K^-1, no translation) or "prior" (no fit);
    sources: per parameter "geometry" (fitted, prior fused in), "prior" (unobservable or not fitted) or
    "triangulation" (d);
    inliers: fitted matches within 3 noise of the chosen model; sampson_rms_px: their RMS first-order geometric
    error (Sampson's for F, the transfer error's for a rotation);
    flags: few_matches, f_unobservable, t_unobservable, d_from_prior, b_from_prior (always: metric scale),
    plane_dominant (most matches on one plane: f and the t direction may be off by more than sigma says),
    side_from_order (the matches could not tell on which side of the left camera the right one is; the order
    LEFT RIGHT decided), prior_conflict (the fit's f was further from the prior's than prior_conflict sigma: f is
    the prior's, R and t fitted at it);
    covariance: (12,12) over covariance_names (the ten PARAMS, yaw, roll), the fit's posterior with the prior's
    variance for what was not fitted; R, T: OpenCV's stereo extrinsics, x_right_opt = R x_left_opt + T, T in m;
    d_all, sigma_d_all: d at every reference pixel; noise_px: the matching noise estimated (before
    noise_inflation); gric: both models' GRIC scores (lower wins); seconds: the solve's wall time;
    distortion: each camera's radial distortion in OpenCV's model, {"left": [k1, k2], "right": [k1, k2],
    "sigma_left": [sk1, sk2], "sigma_right": [...], "fitted": bool} (zeros and fitted False where no term was
    fitted: flags["distortion_fixed"]); right_focal: where each camera has its own focal length (a prior
    "focal_ratio"), {"ratio": f_right / f_left, "sigma_ratio", "fx", "fy", "sigma_fx", "sigma_fy"} of the right
    camera (params' fx, fy are the left one's), else None (one focal length for both).
    """
    params: dict
    sigma: dict
    yaw: float
    roll: float
    sigma_yaw: float
    sigma_roll: float
    model: str
    sources: dict
    inliers: int
    sampson_rms_px: float
    flags: dict
    covariance: np.ndarray
    covariance_names: tuple
    R: np.ndarray
    T: np.ndarray
    d_all: list = field(default_factory=list)
    sigma_d_all: list = field(default_factory=list)
    noise_px: float = float("nan")
    gric: dict = field(default_factory=dict)
    seconds: float = 0.0
    f_interval: tuple = (float("nan"), float("nan"))
    profile: dict | None = None
    distortion: dict = field(default_factory=lambda: _no_distortion())
    right_focal: dict | None = None


def _no_distortion() -> dict:
    """SolveResult.distortion of a fit without radial terms: both lenses held distortion-free."""
    return {"left": [0.0, 0.0], "right": [0.0, 0.0], "sigma_left": [0.0, 0.0], "sigma_right": [0.0, 0.0],
            "fitted": False}


# each setting's interval, or its choices (model/config.py's merge_settings)
LIMITS = {"min_inliers": "[8, inf)", "fit_set": FIT_SETS, "loss": LOSSES, "loss_scale": "(0, inf)",
          "noise_px": "(0, inf)", "noise_floor_px": "(0, inf)", "noise_inflation": "(0, inf)",
          "focal_ratio_sigma": "(0, inf)", "max_iterations": "[1, inf)", "tolerance": "(0, inf)",
          "poselib_threshold_px": "(0, inf)", "focal_starts": "(0, inf)", "f_unobservable_ratio": "(0, inf)",
          "t_unobservable_ratio": "(0, inf)", "plane_share": "(0, 1]", "dense_weight": "(0, inf)",
          "side_evidence": "[0, inf)", "prior_conflict": "(0, inf)", "jackknife_blocks": "[0, 1024]",
          "profile_offsets": "(0, inf)", "f_unobservable_delta": "[0, inf)", "profile_matches": "[8, inf)",
          "f_weak": "(0, inf)", "start_matches": "[8, inf)", "start_keep": "[1, inf)",
          "distortion": ("auto", *DISTORTION_MODES), "distortion_outer": "[0, inf)", "d_neighbours": "[1, inf)",
          "d_min_neighbours": "[1, inf)", "d_extrapolation": "[0, inf)"}


def make_config(overrides: dict | None = None) -> dict:
    """DEFAULTS updated by `overrides`; an unknown key or a value out of LIMITS is a ValueError naming it."""
    config = merge_settings(DEFAULTS, overrides, LIMITS, "[solver]")
    blocks = config["jackknife_blocks"]
    if blocks > 1 and blocks & (blocks - 1):
        raise ValueError(f"[solver] jackknife_blocks: must be 0, 1 or a power of two, got {blocks!r}")
    return config
