"""The geometric calibration solver: matches in, MAP calibration + covariance out (docs/calibrate.md).

Unknowns (the left camera is the reference, W its FLU frame): a shared focal length f (log f; fx = fy unless
`shared_focal` is off), the right camera's rotation relative to the left (three angles, updated on SO(3)), the
direction of its centre t (two degrees of freedom on the sphere) and, when asked, the principal point. The
residuals are a robust (Cauchy or Huber) Sampson distance of the inlier matches, whitened by the matching noise,
plus one row (theta - mu) / sigma per prior; a match that triangulates behind a camera counts as an outlier.
Levenberg-Marquardt runs batched over several starts (the prior, PoseLib's shared-focal relative pose, OpenCV's
essential matrix at the prior's f and at multiples of it) with forward-mode autograd Jacobians (torch.func);
the rotation-only model (x2 ~ K R K^-1 x1, no t) is fitted alike and GRIC chooses between the two. The posterior covariance is the inverse Gauss-Newton Hessian of the whitened residuals (prior rows
included). What two views cannot give (b = |t|, metric scale; f of a pair without relative rotation; t of a pure
rotation) is the prior's, with its sigma, and flagged. d = fx b / depth of the reference pixel(s) along the right
camera's optical axis comes from the triangulated inliers around it (scale-free: depth / |t| is observable).

Pixels are those of the images the matches were made on (the original images): the caller's priors must be too.
All formulas are model/camera.py's; this module holds the optimisation and the bookkeeping.
"""

from __future__ import annotations

import math
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
import poselib
import torch
from torch.func import jacfwd

from model import camera
from model.config import check_keys
from model.parameters import PARAMS

__all__ = ["DEFAULTS", "PRIOR_NAMES", "SolveResult", "make_config", "generic_prior", "merge_prior", "solve",
           "focal_from_motion", "focal_profile", "focal_band",
           "prior_result", "prior_rotation_homography", "focal_from_rotation_homography", "gric"]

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
    "distortion": "off",           # radial lens distortion per camera: off (held at 0, flag distortion_fixed), auto
                                   # (k1, k2 where the matches reach the outer image and they pay their BIC price),
                                   # k1, k1k2; rig mode's default is auto (its frames reach the corners)
    "distortion_outer": 40,        # auto: at least this many matches in each image beyond OUTER_RADIUS of the way
                                   # from the centre to the corners
    "d_neighbours": 24,            # triangulated inliers nearest to a reference pixel that give its d
    "d_min_neighbours": 6,         # fewer: d from the prior (flag d_from_prior)
    "d_extrapolation": 4.0,        # sigma_d grows by this x d x (gap / width)^2, gap: the 3rd-nearest match's distance
}
# The names a prior may give (mu, sigma) for: the ten parameters plus the two other angles of the rotation.
PRIOR_NAMES = PARAMS + ("yaw", "roll")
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
    fitted: flags["distortion_fixed"]).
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


def _no_distortion() -> dict:
    """SolveResult.distortion of a fit without radial terms: both lenses held distortion-free."""
    return {"left": [0.0, 0.0], "right": [0.0, 0.0], "sigma_left": [0.0, 0.0], "sigma_right": [0.0, 0.0],
            "fitted": False}


def make_config(overrides: dict | None = None) -> dict:
    """DEFAULTS updated by `overrides`; an unknown key or loss is a ValueError naming it."""
    check_keys(overrides or {}, DEFAULTS, "solver")
    config = {**DEFAULTS, **(overrides or {})}
    if config["distortion"] not in (*DISTORTION_MODES, "auto"):
        raise ValueError(f"unknown solver distortion {config['distortion']!r}; choose from auto, "
                         f"{', '.join(DISTORTION_MODES)}")
    if config["loss"] not in LOSSES:
        raise ValueError(f"unknown solver loss {config['loss']!r}; choose from {LOSSES}")
    if config["fit_set"] not in FIT_SETS:
        raise ValueError(f"unknown solver fit_set {config['fit_set']!r}; choose from {FIT_SETS}")
    blocks = config["jackknife_blocks"]
    if not isinstance(blocks, int) or blocks < 0 or (blocks > 1 and blocks & (blocks - 1)):
        raise ValueError(f"solver jackknife_blocks must be 0, 1 or a power of two, not {blocks!r}")
    return config


def focal_band(width: int) -> tuple[float, float]:
    """(f_lo, f_hi) px: the focal lengths of a lens whose horizontal field of view over `width` px is
    FOV_RANGE_DEG[1] (the shortest) and FOV_RANGE_DEG[0] (the longest)."""
    return tuple(float(width) / (2.0 * math.tan(math.radians(fov) / 2.0)) for fov in FOV_RANGE_DEG[::-1])


def generic_prior(width: int, height: int) -> dict:
    """Weak priors for a camera nothing is known about: {name: (mu, sigma)} for PRIOR_NAMES.

    f: flat in log f over the focal lengths of real lenses (focal_band: fields of view 15-130 deg; merge_prior adds
    the band, here (mu, sigma) is its centre and its spread, sigma of log f = (log f_hi - log f_lo) / sqrt(12));
    a Gaussian around the image width would pull a narrow lens (f 2.4 x the width) to the width. Principal point
    at the image centre +- 3 % of the width; the relative rotation 0 +- 10 deg per angle; t: the right camera
    0.5 m to the right (W: -y) +- 0.3 m per axis, a placeholder length (images cannot show it); d: that baseline
    seeing a point 10 m away (f = W), +- 5x that.
    """
    w = float(width)
    deg10 = math.radians(10.0)
    lo, hi = focal_band(width)
    centre, spread = math.sqrt(lo * hi), math.log(hi / lo) / math.sqrt(12.0)
    prior = {"fx": (centre, centre * spread), "fy": (centre, centre * spread), "px": ((width - 1) / 2.0, 0.03 * w),
             "py": ((height - 1) / 2.0, 0.03 * w), "b": (0.5, 0.5), "tx": (0.0, 0.3), "ty": (-0.5, 0.3),
             "tz": (0.0, 0.3), "pitch": (0.0, deg10), "yaw": (0.0, deg10), "roll": (0.0, deg10),
             "d": (0.05 * w, 0.25 * w)}
    return {k: prior[k] for k in PRIOR_NAMES}


def merge_prior(prior: dict | None, width: int, height: int) -> dict:
    """The generic prior overridden by `prior`'s (mu, sigma) entries; unknown names or sigma <= 0 are ValueErrors.

    Where `prior` gives no fx, the merged prior also holds "fx_band": (log f_lo, log f_hi) of focal_band, the flat
    prior the fit uses instead of a Gaussian on f (the Gaussian row then only regularises, sigma BAND_REGULARISER);
    "aspect": (mu, sigma) of fy / fx, when given, is a prior on the pixel aspect (fitted with shared_focal off,
    held at mu with it on).
    """
    prior = dict(prior or {})
    aspect = prior.pop("aspect", None)
    check_keys(prior, PRIOR_NAMES, "prior")
    merged = generic_prior(width, height)
    if "fx" not in prior:
        merged["fx_band"] = tuple(math.log(f) for f in focal_band(width))
    for name, value in prior.items():
        mu, sigma = (float(v) for v in value)
        if not (math.isfinite(mu) and math.isfinite(sigma) and sigma > 0):
            raise ValueError(f"prior {name!r}: need a finite mu and a sigma > 0, got ({mu}, {sigma})")
        merged[name] = (mu, sigma)
    if aspect is not None:
        mu, sigma = (float(v) for v in aspect)
        if not (math.isfinite(mu) and mu > 0 and math.isfinite(sigma) and sigma > 0):
            raise ValueError(f"prior 'aspect': need a finite fy / fx > 0 and a sigma > 0, got ({mu}, {sigma})")
        merged["aspect"] = (mu, sigma)
        if "fy" not in prior:   # fy follows fx at the stated aspect
            merged["fy"] = (mu * merged["fx"][0], mu * merged["fx"][1])
    if merged["fx"][0] <= 0 or merged["b"][0] <= 0:
        raise ValueError(f"prior fx and b must be positive, got fx {merged['fx'][0]}, b {merged['b'][0]}")
    return merged


# --- the models: parameters, residuals, priors ------------------------------------------------------------------


@dataclass
class _Model:
    """Which local parameters a model has: log f (unless held: a focal profile), rotation increment (3), t on the
    sphere (2), pp (2), aspect."""
    translation: bool
    principal_point: bool
    aspect: bool
    focal: bool = True
    distortion: int = 0     # radial division terms fitted per camera: 0, 1 (l1) or 2 (l1, l2)

    @property
    def names(self) -> tuple:
        names = (("log_f",) if self.focal else ()) + ("w1", "w2", "w3") + (("t1", "t2") if self.translation else ())
        names += (("px", "py") if self.principal_point else ()) + (("log_aspect",) if self.aspect else ())
        return names + DISTORTION_NAMES[self.distortion]

    def index(self, name: str) -> int:
        return self.names.index(name)


def _tangent_basis(T: torch.Tensor) -> torch.Tensor:
    """(B,3,2) two unit vectors orthogonal to each unit T (B,3): the sphere's local coordinates at T."""
    axis = torch.zeros_like(T)
    axis[torch.arange(T.shape[0]), T.abs().argmin(-1)] = 1.0          # the axis least aligned with T
    e1 = torch.nn.functional.normalize(torch.linalg.cross(T, axis), dim=-1)
    return torch.stack([e1, torch.linalg.cross(T, e1)], -1)


def _apply(state: dict, delta: torch.Tensor, model: _Model) -> dict:
    """The state moved by local increments delta (B,p): f and pp additively, R on SO(3), T on the sphere."""
    out = dict(state)
    at = lambda name, n=1: delta[:, model.index(name):model.index(name) + n]
    if model.focal:
        out["log_f"] = state["log_f"] + at("log_f")[:, 0]
    out["R"] = camera.axis_angle_to_rotation(at("w1", 3)) @ state["R"]
    if model.translation:
        moved = state["T"] + (state["basis"] @ at("t1", 2).unsqueeze(-1)).squeeze(-1)
        out["T"] = moved / moved.norm(dim=-1, keepdim=True)
    if model.principal_point:
        out["pp"] = state["pp"] + at("px", 2)
    if model.aspect:
        out["log_aspect"] = state["log_aspect"] + at("log_aspect")[:, 0]
    if model.distortion:
        columns = [DISTORTION_COLUMNS[name] for name in DISTORTION_NAMES[model.distortion]]
        step = torch.zeros_like(state["dist"])
        step[:, columns] = at(DISTORTION_NAMES[model.distortion][0], len(columns))
        out["dist"] = state["dist"] + step
    return out


def _intrinsics(state: dict) -> torch.Tensor:
    f = torch.exp(state["log_f"])
    return camera.intrinsics_matrix(f, f * torch.exp(state["log_aspect"]), state["pp"][:, 0], state["pp"][:, 1])


def _undistorted(state: dict, x1: torch.Tensor, x2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B,N,2) both images' matches undistorted by each camera's division terms (state "dist": l1, l2 of the
    left camera, then the right's; none: the matches as they are)."""
    K = _intrinsics(state)
    B = K.shape[0]
    x1, x2 = x1.expand(B, -1, -1), x2.expand(B, -1, -1)
    if "dist" not in state:
        return x1, x2
    return camera.undistort_division(x1, K, state["dist"][:, :2]), camera.undistort_division(x2, K, state["dist"][:, 2:])


def _data_residuals(state: dict, x1: torch.Tensor, x2: torch.Tensor, model: _Model) -> torch.Tensor:
    """(B,N,c) pixel residuals of the undistorted matches: the signed Sampson distance (c = 1) or, for a rotation,
    half the transfer errors both ways (c = 4), whose squared norm approximates the 4D geometric error as
    Sampson's does."""
    K = _intrinsics(state)
    u1, u2 = _undistorted(state, x1, x2)
    if model.translation:
        rows = camera.sampson_distance(camera.fundamental_from_pose(K, K, state["R"], state["T"]), u1, u2).unsqueeze(-1)
    else:
        H = camera.rotation_homography(K, state["R"])
        rows = 0.5 * torch.cat([u2 - camera.homography_transfer(H, u1),
                                u1 - camera.homography_transfer(torch.linalg.inv(H), u2)], -1)
    return rows * _magnification(state, x1, x2, u1, u2) if "dist" in state else rows


def _magnification(state: dict, x1: torch.Tensor, x2: torch.Tensor, u1: torch.Tensor,
                   u2: torch.Tensor) -> torch.Tensor:
    """(B,N,1) how much a residual in undistorted pixels grows back in the distorted image where the matches were
    measured (to first order the radial scale |x_d - pp| / |x_u - pp|, both images' mean): without it an
    undistortion that shrinks the image towards the principal point would shrink every residual and win."""
    pp = state["pp"].unsqueeze(1)
    ratio = lambda x, u: ((x - pp).norm(dim=-1) + 1.0) / ((u - pp).norm(dim=-1) + 1.0)   # +1 px: the centre
    return (0.5 * (ratio(x1.expand_as(u1), u1) + ratio(x2.expand_as(u2), u2))).unsqueeze(-1)


def _reported(state: dict) -> dict:
    """What the priors and the result speak of, as (B,) tensors: log fx, log fy, px, py, angles, t direction."""
    R = state["R"]
    T = state.get("T", torch.zeros(R.shape[0], 3, dtype=R.dtype))    # a rotation has no t: u comes out 0
    roll, pitch, yaw, u = camera.stereo_extrinsics_to_rig(R, T)
    return {"log_fx": state["log_f"], "log_fy": state["log_f"] + state["log_aspect"], "px": state["pp"][:, 0],
            "py": state["pp"][:, 1], "pitch": pitch, "yaw": yaw, "roll": roll, "ux": u[:, 0], "uy": u[:, 1],
            "uz": u[:, 2], "log_aspect": state["log_aspect"],
            **({name: state["dist"][:, i] for name, i in DISTORTION_COLUMNS.items()} if "dist" in state else {})}


def _prior_rows(prior: dict, model: _Model) -> list:
    """(reported name, mu, sigma) of each prior row the model has, in the units of _reported. A model with f held
    (a focal profile) has no row on f: the profile adds f's prior itself (_focal_prior_cost)."""
    rows = [(name, 0.0, DISTORTION_SIGMA[name]) for name in DISTORTION_NAMES[model.distortion]]
    if model.focal:
        sigma = BAND_REGULARISER if "fx_band" in prior else prior["fx"][1] / prior["fx"][0]
        rows.append(("log_fx", math.log(prior["fx"][0]), sigma))
    if model.aspect and "aspect" in prior:
        rows.append(("log_aspect", math.log(prior["aspect"][0]), prior["aspect"][1] / prior["aspect"][0]))
    elif model.aspect:
        rows.append(("log_fy", math.log(prior["fy"][0]), prior["fy"][1] / prior["fy"][0]))
    if model.principal_point:
        rows += [("px", *prior["px"]), ("py", *prior["py"])]
    rows += [(name, *prior[name]) for name in ("pitch", "yaw", "roll")]
    if model.translation:
        rows += _direction_prior(prior)
    return rows


def _direction_prior(prior: dict) -> list:
    """The t prior as rows on the unit direction: mu_t / |mu_t|, sigma_t / |mu_t| (clipped to 0.02..1)."""
    mu = np.array([prior[k][0] for k in ("tx", "ty", "tz")])
    norm = float(np.linalg.norm(mu))
    if norm < 1e-9:
        raise ValueError("the t prior (tx, ty, tz) has no direction: its mean is the zero vector")
    return [(f"u{axis}", mu[i] / norm, float(np.clip(prior[f"t{axis}"][1] / norm, 0.02, 1.0)))
            for i, axis in enumerate("xyz")]


def _residuals(state: dict, delta: torch.Tensor, data: dict, model: _Model) -> tuple[torch.Tensor, torch.Tensor]:
    """Whitened data residuals (B,N,c) (pixels / noise) and prior rows (B,P) at state + delta."""
    moved = _apply(state, delta, model)
    data_rows = _data_residuals(moved, data["x1"], data["x2"], model) / data["noise"].unsqueeze(-1)
    reported = _reported(moved)
    values = torch.stack([reported[name] for name, _, _ in data["prior_rows"]], -1)
    prior_rows = (values - data["prior_mu"]) / data["prior_sigma"]
    if data.get("side"):   # one-sided: zero (no cost, no gradient) while the right camera is SIDE_SIGMA right
        prior_rows = torch.cat([prior_rows, torch.relu(reported["uy"] / SIDE_SIGMA + 1.0).unsqueeze(-1)], -1)
    if data.get("band") is not None and model.focal:   # flat inside the band, walls outside
        prior_rows = torch.cat([prior_rows, _band_row(reported["log_fx"], data["band"]).unsqueeze(-1)], -1)
    return data_rows, prior_rows


def _band_row(log_f: torch.Tensor, band: tuple) -> torch.Tensor:
    """(B,) the band prior's row: 0 inside [log f_lo, log f_hi], growing by one per BAND_SOFT outside."""
    return (torch.relu(band[0] - log_f) + torch.relu(log_f - band[1])) / BAND_SOFT


def _focal_prior_cost(log_f: torch.Tensor, prior: dict) -> torch.Tensor:
    """(B,) what f's prior adds to the cost (chi^2 units) at log f: the band's walls and its regulariser, or the
    Gaussian of a stated f."""
    mu = math.log(prior["fx"][0])
    if "fx_band" in prior:
        return ((log_f - mu) / BAND_REGULARISER) ** 2 + _band_row(log_f, prior["fx_band"]) ** 2
    return ((log_f - mu) / (prior["fx"][1] / prior["fx"][0])) ** 2


# --- Levenberg-Marquardt, batched over starts -------------------------------------------------------------------


def _robust(s: torch.Tensor, config: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """Robust loss rho(s) of squared whitened residuals s and its IRLS weight rho'(s)."""
    c2 = config["loss_scale"] ** 2
    if config["loss"] == "cauchy":
        return c2 * torch.log1p(s / c2), 1.0 / (1.0 + s / c2)
    root = torch.sqrt(s)
    inside = root <= config["loss_scale"]
    return (torch.where(inside, s, 2.0 * config["loss_scale"] * root - c2),
            torch.where(inside, torch.ones_like(s), config["loss_scale"] / root.clamp_min(1e-12)))


def _behind(state: dict, data: dict, model: _Model) -> torch.Tensor:
    """(B,N) matches that triangulate clearly behind either camera (rays apart by more than 3 noise / f).

    Sampson's error cannot see the side of the cameras on which a match lands; a wrong (R, t) that fits the
    inliers of a mostly planar scene plus a few mismatches puts some of them behind, the true one none. Rays
    closer than the noise (points near infinity, or near the epipole) can land on either side: they are not judged.
    """
    if not model.translation:
        return torch.zeros(data["x1"].shape[:2], dtype=torch.bool).expand(state["R"].shape[0], -1)
    with torch.no_grad():
        z1, z2 = _midpoint_depths(state, data["x1"], data["x2"])
        K_inv = torch.linalg.inv(_intrinsics(state))
        u1, u2 = _undistorted(state, data["x1"], data["x2"])
        ones = torch.ones_like(u1[..., :1])
        r1 = torch.cat([u1, ones], -1) @ K_inv.transpose(-1, -2)
        r2 = torch.cat([u2, ones], -1) @ K_inv.transpose(-1, -2) @ state["R"]   # right rays, left frame
        cos = (r1 * r2).sum(-1) / (r1.norm(dim=-1) * r2.norm(dim=-1))
        apart = torch.acos(cos.clamp(-1.0, 1.0)) > 3.0 * data["noise"] / torch.exp(state["log_f"]).unsqueeze(-1)
        return ((z1 <= 0) | (z2 <= 0)) & apart


def _behind_mask(state: dict, data: dict, model: _Model) -> torch.Tensor:
    """_behind, or the mask the data hold ("behind": a profile judges every f with the fit's behind matches, so
    that one match changing side, a jump of one cap, does not read as information about f)."""
    held = data.get("behind")
    return _behind(state, data, model) if held is None else held.expand(state["R"].shape[0], -1)


def _cost(state: dict, data: dict, model: _Model, config: dict) -> torch.Tensor:
    """(B,) robust cost: sum of rho over matches (a match behind a camera costs what one 5 sigma off does) plus
    the squared prior rows."""
    zero = torch.zeros(state["R"].shape[0], len(model.names), dtype=DTYPE)
    rows, prior = _residuals(state, zero, data, model)
    rho = _robust((rows ** 2).sum(-1), config)[0]
    cap = _robust(torch.tensor(25.0 * config["loss_scale"] ** 2, dtype=DTYPE), config)[0]
    return (torch.where(_behind_mask(state, data, model), cap, rho) * data["weight"]).sum(-1) + (prior ** 2).sum(-1)


def _jacobian(state: dict, data: dict, model: _Model) -> tuple:
    """Residuals and their Jacobians w.r.t. the local parameters, (B,N,c), (B,P), (B,N,c,p), (B,P,p).

    One forward-mode pass: every start is repeated p times and copy k moves along parameter k's tangent, so a
    single torch.func.jvp gives all p columns of every start's Jacobian (the starts are independent rows of one
    batch); vmap over jvp (jacfwd) gives the same numbers about 20x slower on the CPU.
    """
    B, p = state["R"].shape[0], len(model.names)
    repeated = {k: v.repeat_interleave(p, 0) for k, v in state.items()}
    tangent = torch.eye(p, dtype=DTYPE).repeat(B, 1)
    (rows, prior), (j_rows, j_prior) = torch.func.jvp(lambda d: _residuals(repeated, d, data, model),
                                                      (torch.zeros(B * p, p, dtype=DTYPE),), (tangent,))
    n, c = rows.shape[1:]
    return (rows.view(B, p, n, c)[:, 0], prior.view(B, p, -1)[:, 0],
            j_rows.view(B, p, n, c).permute(0, 2, 3, 1), j_prior.view(B, p, -1).transpose(-1, -2))


def _normal_equations(state: dict, data: dict, model: _Model, config: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """Gauss-Newton Hessian (B,p,p) and gradient (B,p) of the IRLS-weighted whitened residuals at the state."""
    B, p = state["R"].shape[0], len(model.names)
    rows, prior, j_rows, j_prior = _jacobian(state, data, model)
    weight = torch.where(_behind_mask(state, data, model), 0.0, _robust((rows ** 2).sum(-1), config)[1]) * data["weight"]
    root_w = torch.sqrt(weight)[..., None]
    J = torch.cat([(root_w[..., None] * j_rows).reshape(B, -1, p), j_prior], 1)
    r = torch.cat([(root_w * rows).reshape(B, -1), prior], 1)
    return J.transpose(-1, -2) @ J, (J.transpose(-1, -2) @ r.unsqueeze(-1)).squeeze(-1)


def _select(accept: torch.Tensor, new: dict, old: dict) -> dict:
    out = {}
    for key, value in old.items():
        mask = accept.view(-1, *([1] * (value.dim() - 1)))
        out[key] = torch.where(mask, new[key], value)
    return out


def levenberg_marquardt(state: dict, data: dict, model: _Model, config: dict) -> tuple[dict, torch.Tensor]:
    """Minimise the robust cost from every start at once; returns the states and their costs (B,).

    Marquardt's damping (H + lambda diag H), lambda per start; a step is kept only if it lowers the true robust
    cost (the IRLS weights are refreshed every iteration); a start stops when its cost no longer moves.
    """
    B = state["R"].shape[0]
    lam = torch.full((B,), 1e-3, dtype=DTYPE)
    cost = _cost(state, data, model, config)
    done = torch.zeros(B, dtype=torch.bool)
    snapshot = cost
    for iteration in range(config["max_iterations"]):
        H, g = _normal_equations(state, data, model, config)
        diag = torch.diagonal(H, dim1=-2, dim2=-1).clamp_min(1e-12)
        step = -torch.linalg.solve(H + lam.view(-1, 1, 1) * torch.diag_embed(diag), g.unsqueeze(-1)).squeeze(-1)
        step = torch.where(done.unsqueeze(-1) | ~torch.isfinite(step), torch.zeros_like(step), step)
        trial = _apply(state, step, model)
        if model.translation:
            trial["basis"] = _tangent_basis(trial["T"])
        new_cost = _cost(trial, data, model, config)
        accept = torch.isfinite(new_cost) & (new_cost < cost) & ~done
        decrease = torch.where(accept, cost - new_cost, torch.zeros_like(cost))
        state = _select(accept, trial, state)
        cost = torch.where(accept, new_cost, cost)
        lam = torch.where(accept, lam / 10.0, lam * 10.0).clamp(1e-10, 1e10)
        # converged: a step gains (or the quadratic model promises) less than `tolerance` of the cost, or no step
        # is kept even with heavy damping (the cheirality test makes the cost jump where a point changes side)
        promised = -2.0 * (g * step).sum(-1) - (step.unsqueeze(-2) @ H @ step.unsqueeze(-1))[:, 0, 0]
        small = config["tolerance"]
        done |= (accept & (decrease <= small)) | (promised.abs() <= small) | (lam >= 1e6)
        if iteration % 5 == 4:   # IRLS crawls along flat valleys: stop where five steps gained < 10 x tolerance;
            done |= (snapshot - cost < 10.0 * small) | (cost > 2.0 * cost.min())   # a start at 2x the best won't win
            snapshot = cost
        if bool(done.all()):
            break
    return state, cost


def _covariance(state: dict, data: dict, model: _Model, config: dict) -> torch.Tensor:
    """(B,p,p) posterior covariance of the local parameters: the inverse Gauss-Newton Hessian (prior rows in)."""
    H, _ = _normal_equations(state, data, model, config)
    return torch.linalg.pinv(H, hermitian=True)


# --- starts -----------------------------------------------------------------------------------------------------


def _state(starts: list, pp: np.ndarray, log_aspect: float, model: _Model) -> dict:
    """Batched state of starts [(f, R (3,3), T (3,) or None)]."""
    B = len(starts)
    state = {"log_f": camera.as_float64([math.log(f) for f, _, _ in starts]),
             "R": camera.as_float64([R for _, R, _ in starts]),
             "pp": camera.as_float64(pp).expand(B, 2).clone(), "log_aspect": torch.full((B,), log_aspect, dtype=DTYPE)}
    if model.distortion:   # only then: undistorting by zeros would cost a third of every residual's time
        state["dist"] = torch.zeros(B, 4, dtype=DTYPE)
    if model.translation:
        T = camera.as_float64([T for _, _, T in starts])
        state["T"] = T / T.norm(dim=-1, keepdim=True)
        state["basis"] = _tangent_basis(state["T"])
    return state


def prior_rotation_homography(prior: dict, width: int, height: int) -> np.ndarray:
    """(3,3) K R K^-1 of a prior's intrinsics and rotation (generic_prior filling what it lacks): where the far
    scene of the left image lands in the right one (right ~ H left)."""
    prior = merge_prior(prior, width, height)
    K = camera.intrinsics_matrix(*camera.as_float64([[prior[k][0]] for k in ("fx", "fy", "px", "py")]))
    return camera.rotation_homography(K, camera.as_float64(_prior_pose(prior)[0]).unsqueeze(0))[0].numpy()


def _prior_pose(prior: dict) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV (R, unit T) of the prior's angles and t direction."""
    angle = lambda name: camera.as_float64([prior[name][0]])
    t = camera.as_float64([[prior["tx"][0], prior["ty"][0], prior["tz"][0]]])
    R, T = camera.rig_to_stereo_extrinsics(angle("roll"), angle("pitch"), angle("yaw"), t)
    return R[0].numpy(), (T[0] / T[0].norm()).numpy()


def _start_aspect(prior: dict, model: _Model) -> float:
    """log fy / fx of the starts: the stated aspect's (held there unless fitted), else the prior's fy / fx when
    the aspect is fitted, else 0."""
    if "aspect" in prior:
        return math.log(prior["aspect"][0])
    return math.log(prior["fy"][0] / prior["fx"][0]) if model.aspect else 0.0


def _poselib_start(x1: np.ndarray, x2: np.ndarray, pp: np.ndarray, config: dict) -> tuple:
    """PoseLib's shared-focal relative pose (6-point LO-RANSAC + refinement) on all matches: ((f, R, unit T) or
    None, its inlier mask). Its model has our six degrees of freedom, so its consensus is not MAGSAC's F's."""
    none = np.zeros(len(x1), bool)
    if len(x1) < 7:
        return None, none
    try:
        pair, info = poselib.estimate_shared_focal_relative_pose(
            x1, x2, pp, {"max_epipolar_error": config["poselib_threshold_px"], "seed": 0}, {})
    except RuntimeError:
        return None, none
    f, t = pair.camera1.focal(), np.asarray(pair.pose.t, np.float64)
    if not (math.isfinite(f) and f > 0 and np.linalg.norm(t) > 0 and info.get("num_inliers", 0) >= 7):
        return None, none
    return (f, np.asarray(pair.pose.R, np.float64), t / np.linalg.norm(t)), np.asarray(info["inliers"], bool)


def _essential_starts(x1: np.ndarray, x2: np.ndarray, focals, pp: np.ndarray, config: dict) -> list:
    """(f, R, T) for each trial f: MAGSAC++ essential matrix (5-point) with K(f), decomposed by cv2.recoverPose.

    A dominant plane leaves (f, R, t) a one-parameter family that a few mismatches can pin down anywhere; starts
    spread over f let the cheirality-aware cost choose the basin rather than the first closed-form answer.
    """
    starts = []
    for f in focals:
        K = np.array([[f, 0, pp[0]], [0, f, pp[1]], [0, 0, 1.0]])
        cv2.setRNGSeed(0)
        try:
            E, mask = cv2.findEssentialMat(x1, x2, K, cv2.USAC_MAGSAC, 0.999, config["poselib_threshold_px"])
        except cv2.error:   # USAC asserts on some degenerate sets (see matching.robust_models): no start at this f
            continue
        if E is None or E.shape != (3, 3):
            continue
        _, R, T, _ = cv2.recoverPose(E, x1, x2, K, mask=mask)
        starts.append((float(f), R, T.ravel() / max(np.linalg.norm(T), 1e-12)))
    return starts


def _essential_start(F: np.ndarray | None, x1: np.ndarray, x2: np.ndarray, f: float, pp: np.ndarray) -> tuple | None:
    """The MAGSAC F read with the prior's f: E = K^T F K, decomposed by cv2.recoverPose (cheirality): (f, R, T)."""
    if F is None or len(x1) < 5:
        return None
    K = np.array([[f, 0, pp[0]], [0, f, pp[1]], [0, 0, 1.0]])
    E = K.T @ F @ K
    _, R, T, _ = cv2.recoverPose(E, x1, x2, K)
    return f, R, T.ravel() / max(np.linalg.norm(T), 1e-12)


def focal_from_rotation_homography(H: np.ndarray, pp: np.ndarray, width: int) -> tuple[float, np.ndarray]:
    """(f, R) of the rotation homography nearest to H: the f in [0.1, 10] x width for which K^-1 H K is closest to
    a scaled rotation (a log-spaced search, refined once), and the nearest rotation (SVD) at that f.

    OpenCV and PoseLib decompose a homography for a known K only; with K unknown a one-dimensional search over f
    is simple and exact enough as a start (Levenberg-Marquardt refines it). A rotation about the optical axis
    alone (or none) leaves f free: the search then returns an arbitrary f, which the prior corrects.
    """
    shift = np.array([[1.0, 0, pp[0]], [0, 1, pp[1]], [0, 0, 1]])
    centred = np.linalg.inv(shift) @ H @ shift

    def deviation(f: float) -> tuple[float, np.ndarray]:
        K = np.diag([f, f, 1.0])
        M = np.linalg.inv(K) @ centred @ K
        M = M / np.cbrt(np.linalg.det(M)) if abs(np.linalg.det(M)) > 1e-300 else M
        return float(np.linalg.norm(M @ M.T - np.eye(3))), M

    grid = width * np.logspace(-1, 1, 121)
    best = grid[int(np.argmin([deviation(f)[0] for f in grid]))]
    fine = best * np.logspace(-0.02, 0.02, 41)
    f = float(fine[int(np.argmin([deviation(f)[0] for f in fine]))])
    U, _, Vt = np.linalg.svd(deviation(f)[1])
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return f, R


# --- model checks: cheirality, GRIC ---------------------------------------------------------------------------


def _projections(state: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """P1 = K [I | 0], P2 = K [R | T] (|T| = 1) of each start, left optical frame."""
    K = _intrinsics(state)
    B = K.shape[0]
    eye = torch.eye(3, dtype=DTYPE).expand(B, 3, 3)
    zero = torch.zeros(B, 3, 1, dtype=DTYPE)
    return K @ torch.cat([eye, zero], -1), K @ torch.cat([state["R"], state["T"].unsqueeze(-1)], -1)


def _depths(state: dict, x1: torch.Tensor, x2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Depths (B,N) of the triangulated matches along the left and the right optical axis, in units of |t|."""
    P1, P2 = _projections(state)
    X = camera.triangulate_points(P1, P2, *_undistorted(state, x1, x2))
    right = (X @ state["R"].transpose(-1, -2) + state["T"].unsqueeze(1))[..., 2]
    return X[..., 2], right


def _midpoint_depths(state: dict, x1: torch.Tensor, x2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    K = _intrinsics(state)
    return camera.midpoint_depths(K, K, state["R"], state["T"], *_undistorted(state, x1, x2))


def _in_front(state: dict, x1: torch.Tensor, x2: torch.Tensor) -> torch.Tensor:
    """(B,) fraction of matches triangulated in front of both cameras (the sign of T that the data choose)."""
    z1, z2 = _midpoint_depths(state, x1, x2)
    return ((z1 > 0) & (z2 > 0)).to(DTYPE).mean(-1)


def gric(e2: np.ndarray, sigma: float, manifold_dim: int, n_params: int) -> float:
    """Torr's Geometric Robust Information Criterion of a model with squared geometric errors e2 (N,) px^2.

    GRIC = sum min(e2 / sigma^2, 2 (4 - d)) + N d ln 4 + k ln(4 N) for correspondences in 4D (r = 4), a model
    manifold of dimension d (F: 3, H: 2) and k parameters; the lower score wins.
    """
    n = len(e2)
    return float(np.minimum(e2 / sigma ** 2, 2.0 * (4 - manifold_dim)).sum() + n * manifold_dim * math.log(4.0)
                 + n_params * math.log(4.0 * max(n, 1)))


def _noise(e: np.ndarray, config: dict) -> float:
    """Matching noise sigma (px) from first-order geometric errors e of all matches: a MAD estimate, then the RMS
    of those within 3 of it (corrected for the cut); at least noise_floor_px."""
    if config["noise_px"] is not None:
        return float(config["noise_px"])
    e = np.abs(e[np.isfinite(e)])
    if len(e) == 0:
        return float(config["noise_floor_px"])
    sigma = 1.4826 * float(np.median(e))
    inside = e[e < 3.0 * sigma]
    if len(inside) >= 5:
        sigma = float(np.sqrt(np.mean(inside ** 2))) / 0.9866
    return max(sigma, float(config["noise_floor_px"]))


# --- the two fits -----------------------------------------------------------------------------------------------


def _noise_rows(noise, n: int) -> torch.Tensor:
    """(1,N) matching noise per match (px) of a scalar or an (N,) array (rig mode: each frame its own)."""
    return camera.as_float64(np.broadcast_to(np.asarray(noise, np.float64), (n,)).copy()).unsqueeze(0)


def _data(x1: np.ndarray, x2: np.ndarray, noise, prior: dict, model: _Model, weight: np.ndarray) -> dict:
    return _with_prior({"x1": camera.as_float64(x1).unsqueeze(0), "x2": camera.as_float64(x2).unsqueeze(0),
                        "noise": _noise_rows(noise, len(x1)), "weight": camera.as_float64(weight).unsqueeze(0)},
                       prior, model)


def _with_prior(data: dict, prior: dict, model: _Model) -> dict:
    """data with the prior rows of `prior`."""
    rows = _prior_rows(prior, model)
    return {**data, "prior_rows": rows, "prior_mu": camera.as_float64([mu for _, mu, _ in rows]),
            "prior_sigma": camera.as_float64([sigma for _, _, sigma in rows]), "band": prior.get("fx_band")}


def _best(state: dict, cost: torch.Tensor, usable: torch.Tensor) -> tuple[dict, float]:
    """The start with the lowest cost among the usable ones (all when none is), as a batch of one."""
    masked = torch.where(usable, cost, torch.full_like(cost, float("inf")))
    b = int(torch.argmin(masked if bool(usable.any()) else cost))
    return {k: v[b:b + 1] for k, v in state.items()}, float(cost[b])


def _facing(state: dict, data: dict) -> dict:
    """Sampson's error cannot tell T from -T: take the sign that puts most matches in front of both cameras."""
    flip = _in_front(state, data["x1"], data["x2"]) < 0.5
    out = dict(state)
    out["T"] = torch.where(flip.unsqueeze(-1), -state["T"], state["T"])
    out["basis"] = _tangent_basis(out["T"])
    return out


def _terms(config: dict) -> int:
    """The radial terms a fit has: the resolved count (_general), 0 before it is resolved ("auto")."""
    mode = config["distortion"]
    return mode if isinstance(mode, int) else DISTORTION_MODES.get(mode, 0)


def _fit_general(x1: np.ndarray, x2: np.ndarray, inliers: np.ndarray, F: np.ndarray | None, prior: dict,
                 pp: np.ndarray, noise: float, config: dict, extra_start: tuple | None, weight: np.ndarray,
                 side: bool = False) -> dict:
    """MAP fit of the general model (f, R, t direction) to the matches x1 <-> x2 from the prior's, PoseLib's
    (extra_start) and the essential matrix's starts (from the F inliers); weight: each match's (N,); side: the
    right camera kept on the left camera's right (t's W-y <= 0, a one-sided row)."""
    model = _Model(True, config["fit_principal_point"], not config["shared_focal"], distortion=_terms(config))
    f0 = prior["fx"][0]
    R0, T0 = _prior_pose(prior)
    closed_form = (extra_start, _essential_start(F, x1[inliers], x2[inliers], f0, pp))
    starts = [(f0, R0, T0)] + [s for s in closed_form if s is not None]
    starts += _essential_starts(x1[inliers], x2[inliers], [f0 * k for k in config["focal_starts"]], pp, config)
    data = {**_data(x1, x2, noise, prior, model, weight), "side": side}
    state = _state(starts, pp, _start_aspect(prior, model), model)
    state = _facing(state, data)
    state, cost = levenberg_marquardt(state, data, model, config)
    front = _in_front(state, data["x1"], data["x2"])
    best, best_cost = _best(state, cost, front >= 0.5)
    return {"model": model, "state": best, "cost": best_cost, "data": data, "starts": len(starts),
            "in_front": float(front.max()), "width": 2.0 * pp[0] + 1.0}


def _on_stated_side(fit: dict, x1: np.ndarray, x2: np.ndarray, inliers: np.ndarray, F: np.ndarray | None,
                    prior: dict, pp: np.ndarray, noise: float, config: dict, extra_start: tuple | None,
                    weight: np.ndarray) -> tuple:
    """(fit, side_from_order): a general fit with the right camera on the left camera's left refitted with the
    stated side imposed, and the refit kept unless the free fit's cost is lower by more than side_evidence."""
    if not config["right_of_left"] or float(_reported(fit["state"])["uy"][0]) <= 0.0:
        return fit, False
    sided = _fit_general(x1, x2, inliers, F, prior, pp, noise, config, extra_start, weight, side=True)
    if sided["cost"] > fit["cost"] + config["side_evidence"]:
        return fit, False
    return sided, True


def _refit(fit: dict, noise, config: dict) -> dict:
    """The fit continued from where it ended with the data whitened by a new noise level (a scalar or per match)."""
    data = {**fit["data"], "noise": _noise_rows(noise, fit["data"]["x1"].shape[1])}
    state, cost = levenberg_marquardt(fit["state"], data, fit["model"], config)
    return {**fit, "state": state, "cost": float(cost[0]), "data": data}


def _fit_rotation(x1: np.ndarray, x2: np.ndarray, H: np.ndarray | None, prior: dict, pp: np.ndarray, noise: float,
                  width: int, config: dict, extra_start: tuple | None, weight: np.ndarray) -> dict:
    """MAP fit of the rotation-only model x2 ~ K R K^-1 x1 (f, R) from the prior's and the homography's starts."""
    model = _Model(False, config["fit_principal_point"], not config["shared_focal"], distortion=_terms(config))
    starts = [(prior["fx"][0], _prior_pose(prior)[0], None)]
    if H is not None and np.all(np.isfinite(H)):
        starts.append((*focal_from_rotation_homography(H, pp, width), None))
    if extra_start is not None:
        starts.append(extra_start)
    data = _data(x1, x2, noise, prior, model, weight)
    state = _state(starts, pp, _start_aspect(prior, model), model)
    state, cost = levenberg_marquardt(state, data, model, config)
    best, best_cost = _best(state, cost, torch.ones_like(cost, dtype=torch.bool))
    return {"model": model, "state": best, "cost": best_cost, "data": data, "starts": len(starts)}


def _squared_errors(fit: dict, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """(N,) squared first-order geometric errors (px^2) of matches under a fitted model."""
    rows = _data_residuals(fit["state"], camera.as_float64(x1).unsqueeze(0), camera.as_float64(x2).unsqueeze(0), fit["model"])
    return (rows ** 2).sum(-1)[0].numpy()


# --- the profile of the cost over f ----------------------------------------------------------------------------


def focal_profile(fit: dict, prior: dict, log_f: torch.Tensor, config: dict, with_prior: bool = True,
                  F: np.ndarray | None = None) -> tuple:
    """The fit refitted with f held at each of log_f (G,): (states, costs (G,)), the pose (and the principal point,
    aspect where fitted) free. with_prior: the cost includes f's prior (_focal_prior_cost), else the data and the
    other priors only (to add profiles of fits that share f, the prior counted once). F: the robust fundamental
    matrix of a general fit: each f also starts from its essential matrix K^T F K, the best of the two kept.

    A nearly parallel rig, a narrow lens or a planar scene leave a long flat valley along log f in which f trades
    with the rotation and the depth: the Hessian at the fit sees its curvature at one point only, the profile sees
    the valley. Starting every f from the fit's pose alone would follow the fit's basin (a rectified pair's fit at
    a long f trades a yaw for the baseline; at the true f the pose is another)."""
    model = replace(fit["model"], focal=False)
    data = _with_prior(fit["data"], prior, model)
    data["behind"] = _behind(fit["state"], fit["data"], fit["model"])
    G = log_f.shape[0]
    state = {k: v.expand(G, *v.shape[1:]).clone() for k, v in fit["state"].items()}
    state["log_f"] = log_f.clone()
    starts = _essential_profile_starts(fit, log_f, F) if model.translation and F is not None else None
    if starts is not None:
        state = {k: torch.cat([v, starts[k]]) for k, v in state.items()}
    state, cost = levenberg_marquardt(state, data, model, config)
    if starts is not None:   # per f the better of the two starts
        pick = torch.where(cost[G:] < cost[:G], torch.arange(G) + G, torch.arange(G))
        state, cost = {k: v[pick] for k, v in state.items()}, cost[pick]
    return state, cost + _focal_prior_cost(state["log_f"], prior) if with_prior else cost


def _essential_profile_starts(fit: dict, log_f: torch.Tensor, F: np.ndarray) -> dict:
    """States at each log f whose pose is the essential matrix K^T F K's (cv2.recoverPose on the fit's matches)."""
    x1, x2 = fit["data"]["x1"][0].numpy(), fit["data"]["x2"][0].numpy()
    pp = fit["state"]["pp"][0].numpy()
    poses = [_essential_start(F, x1, x2, math.exp(float(v)), pp) for v in log_f]
    state = {k: v.expand(len(poses), *v.shape[1:]).clone() for k, v in fit["state"].items()}
    state["log_f"] = log_f.clone()
    state["R"] = camera.as_float64([R for _, R, _ in poses])
    T = camera.as_float64([T for _, _, T in poses])
    sign = torch.sign((T * fit["state"]["T"]).sum(-1, keepdim=True)).clamp_min(0.0) * 2.0 - 1.0
    state["T"] = T * sign    # the sign of the fit's (cheirality decided it there)
    state["basis"] = _tangent_basis(state["T"])
    return state


def _crossing(offsets: np.ndarray, delta: np.ndarray, start: int, step: int, level: float = 1.0) -> tuple:
    """The offset where delta first exceeds `level` walking from `start` by `step` (linear between grid points),
    and whether it does within the grid (False: the interval is open on that side, at the grid's end)."""
    i = start
    while 0 <= i + step < len(offsets):
        j = i + step
        if delta[j] > level:
            share = (level - delta[i]) / max(delta[j] - delta[i], 1e-12)
            return float(offsets[i] + np.clip(share, 0.0, 1.0) * (offsets[j] - offsets[i])), True
        i = j
    return float(offsets[i]), False


def _profile_outputs(state: dict, b: float) -> np.ndarray:
    """(G,12) the outputs over COVARIANCE_NAMES that a profile's states give (d, px, py and b: nan, no floor)."""
    rep = {k: v.detach().numpy() for k, v in _reported(state).items()}
    fx = np.exp(rep["log_fx"])
    nan = np.full_like(fx, np.nan)
    return np.stack([fx, np.exp(rep["log_fy"]), nan, nan, nan, nan, b * rep["ux"], b * rep["uy"], b * rep["uz"],
                     rep["pitch"], rep["yaw"], rep["roll"]], -1)


def _profile(fit: dict, prior: dict, config: dict, F: np.ndarray | None = None) -> dict | None:
    """The focal profile around a fit: {"offsets", "delta" (cost above the fit's), "interval" (lo, hi) of log f
    offsets, "closed" (both sides), "slope" (12,): how each output moves per unit of log f across the interval,
    "better": the profile's state where it beat the fit by more than 1 (a lower basin), else None}."""
    steps = np.asarray(config["profile_offsets"], np.float64)
    if len(steps) == 0:
        return None
    fit = _thinned(fit, config["profile_matches"])
    log_f0 = float(fit["state"]["log_f"][0])
    inner = steps[steps <= PROFILE_INNER]
    offsets = np.concatenate([-inner[::-1], [0.0], inner])
    states, cost = focal_profile(fit, prior, camera.as_float64(log_f0 + offsets), config, F=F)
    delta = cost.numpy() - cost.numpy()[len(inner)]
    outer = steps[steps > PROFILE_INNER]
    wide = [sign * outer for sign, end in ((-1, 0), (1, -1)) if delta[end] < config["f_unobservable_delta"]]
    if len(outer) and wide:   # the valley reaches the inner grid's end: follow it out
        more = np.concatenate(wide)
        extra, extra_cost = focal_profile(fit, prior, camera.as_float64(log_f0 + more), config, F=F)
        order = np.argsort(np.concatenate([offsets, more]))
        offsets = np.concatenate([offsets, more])[order]
        states = {k: torch.cat([v, extra[k]])[torch.as_tensor(order)] for k, v in states.items()}
        cost = torch.cat([cost, extra_cost])[torch.as_tensor(order)]
    c = cost.numpy()
    centre = int(np.flatnonzero(offsets == 0.0)[0])
    delta = c - c[centre]
    lo, closed_lo = _crossing(offsets, delta, centre, -1)
    hi, closed_hi = _crossing(offsets, delta, centre, +1)
    outs = _profile_outputs(states, prior["b"][0])
    ends = np.stack([[np.interp(g, offsets, outs[:, k]) for k in range(outs.shape[1])] for g in (lo, hi)])
    slope = np.nan_to_num((ends[1] - ends[0]) / max(hi - lo, 1e-12), nan=0.0)
    best = int(np.argmin(delta))
    better = {k: v[best:best + 1] for k, v in states.items()} if delta[best] < -1.0 else None
    f_prior = _focal_prior_cost(states["log_f"], prior).numpy()
    data_delta = delta - (f_prior - f_prior[centre])   # what the matches alone say (f's prior taken out)
    level = config["f_unobservable_delta"]
    data_interval = (_crossing(offsets, data_delta, centre, -1, level)[0],
                     _crossing(offsets, data_delta, centre, +1, level)[0])
    return {"offsets": offsets, "delta": delta, "interval": (lo, hi), "closed": closed_lo and closed_hi,
            "slope": slope, "better": better, "data_interval": data_interval}


def _thinned(fit: dict, most: int) -> dict:
    """The fit with at most `most` of its matches (evenly spread over the rows, so every frame and part of the image
    keeps its share), each weighing (all matches' weight / kept weight) as much: the profile's cost stays in the
    units of the whole set at a fraction of the work (rig mode fits tens of thousands of matches)."""
    data = fit["data"]
    n = data["x1"].shape[1]
    if n <= most:
        return fit
    keep = torch.as_tensor(np.linspace(0, n - 1, most).round().astype(np.int64))
    weight = data["weight"][:, keep]
    weight = weight * (data["weight"].sum() / weight.sum().clamp_min(1e-12))
    thin = {**data, "x1": data["x1"][:, keep], "x2": data["x2"][:, keep], "noise": data["noise"][:, keep],
            "weight": weight}
    for key in ("blocks", "d_rows", "behind"):
        thin.pop(key, None)
    return {**fit, "data": thin}


def _profiled(fit: dict, prior: dict, config: dict, F: np.ndarray | None) -> tuple[dict, dict | None]:
    """(fit, profile): where the profile finds a lower basin, the fit continued from there and profiled again."""
    profile = _profile(fit, prior, config, F)
    if profile is not None and profile["better"] is not None:
        state, cost = levenberg_marquardt(profile["better"], fit["data"], fit["model"], config)
        fit = {**fit, "state": state, "cost": float(cost[0])}
        profile = _profile(fit, prior, config, F)
    return fit, profile


# --- d of the reference pixels ----------------------------------------------------------------------------------


def _plane_coefficients(uv: np.ndarray, d: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, float]:
    """Weights c (k,) with d(ref) = c . d of a robust affine fit d = a u + b v + c0 around ref, and its variance.

    On a plane the inverse depth, hence d, is affine in the pixel coordinates, so the fit is exact for the road
    or a facade; Cauchy IRLS (five rounds, scale from the MAD) drops neighbours on other surfaces. Collinear or
    too few neighbours fall back to a robust mean.
    """
    X = np.column_stack([uv - ref, np.ones(len(d))])
    if len(d) < 6 or np.linalg.cond(X.T @ X) > 1e10:
        X = X[:, 2:]
    w = np.ones(len(d))
    for _ in range(5):
        A = X.T @ (w[:, None] * X)
        beta = np.linalg.solve(A, X.T @ (w * d))
        residual = d - X @ beta
        scale = max(1.4826 * float(np.median(np.abs(residual))), 1e-6 * float(np.median(np.abs(d))), 1e-12)
        w = 1.0 / (1.0 + (residual / (2.0 * scale)) ** 2)
    coeffs = np.linalg.solve(X.T @ (w[:, None] * X), (w[:, None] * X).T)[-1]
    dof = max(len(d) - X.shape[1], 1)
    variance = float((w * residual ** 2).sum() / dof) * float((coeffs ** 2 / w).sum())
    return coeffs, variance


def _disparity_plans(fit: dict, refs: np.ndarray, config: dict) -> list:
    """Per reference pixel (right image): its neighbours among the triangulated inliers and the fit's weights."""
    state, data = fit["state"], fit["data"]
    z1, z2 = (z[0] for z in _depths(state, data["x1"], data["x2"]))
    d = (torch.exp(state["log_f"][0]) / z2).numpy()
    rows = _data_residuals(state, data["x1"], data["x2"], fit["model"])[0, :, 0].numpy() / data["noise"][0].numpy()
    valid = (z1 > 0).numpy() & (z2 > 0).numpy() & np.isfinite(d) & (np.abs(rows) < 3.0)
    valid = np.flatnonzero(valid & data["d_rows"][0].numpy() if "d_rows" in data else valid)   # rig: one frame's
    x2 = data["x2"][0].numpy()
    plans = []
    for ref in refs:
        order = valid[np.argsort(np.linalg.norm(x2[valid] - ref, axis=-1))][:config["d_neighbours"]]
        if len(order) < config["d_min_neighbours"]:
            plans.append(None)
            continue
        coeffs, variance = _plane_coefficients(x2[order], d[order], ref)
        # the plane is a guess that grows worse with the distance to the matches that carry it: where SIFT found
        # nothing near the pixel (a smooth road close by) the fit extrapolates from other surfaces
        gap = float(np.linalg.norm(x2[order[min(2, len(order) - 1)]] - ref)) / fit["width"]
        extrapolation = config["d_extrapolation"] * float(coeffs @ d[order]) * gap ** 2
        plans.append({"index": torch.as_tensor(order), "coeffs": camera.as_float64(coeffs),
                      "variance": variance + extrapolation ** 2})
    return plans


def _disparity(state: dict, data: dict, plan: dict) -> torch.Tensor:
    """(1,) d at a reference pixel: the plan's weights on fx / depth (|t| = 1) of its triangulated neighbours."""
    index = plan["index"]
    _, z2 = _depths(state, data["x1"][:, index], data["x2"][:, index])
    return (torch.exp(state["log_f"]).unsqueeze(-1) / z2 * plan["coeffs"]).sum(-1)


# --- the result -------------------------------------------------------------------------------------------------

COVARIANCE_NAMES = PRIOR_NAMES            # fx fy px py b d tx ty tz pitch yaw roll
# Reference pixels when the caller gives none: fractions (u / (W-1), v / (H-1)) of the right image, the ingest's
# default targets (the road, off the image centre).
DEFAULT_REFERENCE = ((0.3, 0.85), (0.7, 0.85))


def _prior_direction(prior: dict) -> tuple[np.ndarray, np.ndarray]:
    rows = _direction_prior(prior)
    return np.array([mu for _, mu, _ in rows]), np.array([s for _, _, s in rows])


def _outputs(state: dict, z: torch.Tensor, data: dict, plan: dict | None, prior: dict, model: _Model) -> torch.Tensor:
    """(12,) outputs over COVARIANCE_NAMES of the state moved by local increments z[:p], with b = z[p]: t is b
    times the fitted direction (the prior's where there is none), d the plan's (the prior's without one)."""
    p = len(model.names)
    moved = _apply(state, z[:p].unsqueeze(0), model)
    rep = {k: v[0] for k, v in _reported(moved).items()}
    b = z[p]
    u = torch.stack([rep["ux"], rep["uy"], rep["uz"]]) if model.translation else \
        camera.as_float64(_prior_direction(prior)[0])
    d = _disparity(moved, data, plan)[0] if plan is not None else camera.as_float64(prior["d"][0])
    return torch.stack([torch.exp(rep["log_fx"]), torch.exp(rep["log_fy"]), rep["px"], rep["py"], b, d,
                        b * u[0], b * u[1], b * u[2], rep["pitch"], rep["yaw"], rep["roll"]])


def _at_fit(model: _Model, prior: dict) -> torch.Tensor:
    """The argument z of _outputs at the fitted state: no increment, b the prior's."""
    return torch.cat([torch.zeros(len(model.names), dtype=DTYPE), camera.as_float64([prior["b"][0]])])


def _output_covariance(fit: dict, plan: dict | None, prior: dict, config: dict) -> tuple[np.ndarray, np.ndarray]:
    """Values (12,) and covariance (12,12) over COVARIANCE_NAMES: the fit's posterior pushed through the outputs
    (b = |t| an independent input with the prior's sigma), plus the prior's variance where nothing was fitted."""
    model, state, data = fit["model"], fit["state"], fit["data"]
    p = len(model.names)
    su_prior = _prior_direction(prior)[1]
    z0 = _at_fit(model, prior)
    G = jacfwd(lambda z: _outputs(state, z, data, plan, prior, model))(z0)
    inputs = torch.zeros(p + 1, p + 1, dtype=DTYPE)
    inputs[:p, :p] = _covariance(state, data, model, config)[0]
    inputs[p, p] = prior["b"][1] ** 2
    cov = (G @ inputs @ G.T).numpy()
    extra = np.zeros(len(COVARIANCE_NAMES))
    if not model.principal_point:
        extra[2], extra[3] = prior["px"][1] ** 2, prior["py"][1] ** 2
    extra[5] = plan["variance"] if plan is not None else prior["d"][1] ** 2
    if not model.translation:
        extra[6:9] = (prior["b"][0] * su_prior) ** 2
    return _outputs(state, z0, data, plan, prior, model).detach().numpy(), cov + np.diag(extra)


def _spatial_blocks(x: np.ndarray, blocks: int) -> list:
    """Index arrays of `blocks` (a power of two) compact groups of near-equal count of the points x (N,2): split
    at the median u, then each half at its median v, and so on."""
    parts = [np.arange(len(x))]
    for level in range(blocks.bit_length() - 1):
        parts = [half for part in parts
                 for half in np.array_split(part[np.argsort(x[part, level % 2], kind="stable")], 2)]
    return parts


def _jackknife_variance(fit: dict, plan: dict | None, prior: dict, config: dict) -> np.ndarray | None:
    """(12,) delete-a-block jackknife variance of the outputs: the fit continued with one block of the matches left
    out at a time, (k - 1) / k times the sum of squared deviations; None when there are fewer than 2 blocks. The
    blocks are the data's "blocks" (rig mode: groups of whole frames) or else jackknife_blocks spatial ones.

    The posterior's covariance counts independent matching noise only. Errors shared by the matches of one part of
    the image (a plane, a blurred or fogged region, a near object's parallax) move the fit when that part is left
    out: on unseen scenes those dominate (docs/method.md)."""
    data, outs = fit["data"], []
    blocks = data.get("blocks") or (_spatial_blocks(data["x1"][0].numpy(), int(config["jackknife_blocks"]))
                                    if config["jackknife_blocks"] >= 2 else [])
    k = len(blocks)
    if k < 2:
        return None
    for block in blocks:
        weight = data["weight"].clone()
        weight[0, torch.as_tensor(block)] = 0.0
        outs.append(_continued_outputs(fit, {**data, "weight": weight}, plan, prior, config))
    v = np.stack(outs)
    return (k - 1) / k * ((v - v.mean(0)) ** 2).sum(0)


def _continued_outputs(fit: dict, data: dict, plan: dict | None, prior: dict, config: dict) -> np.ndarray:
    """(12,) outputs of the fit continued by LM from its state on other data (other weights or prior rows)."""
    state, _ = levenberg_marquardt(fit["state"], data, fit["model"], config)
    return _outputs(state, _at_fit(fit["model"], prior), data, plan, prior, fit["model"]).detach().numpy()


def _widened(cov: np.ndarray, variance: np.ndarray | None) -> np.ndarray:
    """cov with every variance raised to at least `variance` (12,), its correlations kept."""
    if variance is None:
        return cov
    scale = np.sqrt(np.maximum(1.0, variance / np.maximum(np.diag(cov), 1e-300)))
    return cov * np.outer(scale, scale)


def _fuse(value: float, variance: float, mu: float, sigma: float) -> tuple[float, float]:
    """Inverse-variance combination of an estimate with an independent prior."""
    w1, w2 = 1.0 / max(variance, 1e-300), 1.0 / sigma ** 2
    return (w1 * value + w2 * mu) / (w1 + w2), 1.0 / (w1 + w2)


def _replace(values: np.ndarray, cov: np.ndarray, index: int, mu: float, sigma: float) -> None:
    """Make entry `index` the prior's (mu, sigma), uncorrelated with the rest (in place)."""
    values[index] = mu
    cov[index, :] = 0.0
    cov[:, index] = 0.0
    cov[index, index] = sigma ** 2


def _sources(model: _Model, flags: dict) -> dict:
    """Where each reported value comes from: "geometry", "prior" or "triangulation"."""
    src = {name: "geometry" for name in COVARIANCE_NAMES}
    src["b"] = "prior"
    if not model.principal_point:
        src["px"] = src["py"] = "prior"
    if flags["f_unobservable"]:
        src["fx"] = src["fy"] = "prior"
    direction = "prior" if flags["t_unobservable"] else "geometry"
    for name in ("tx", "ty", "tz"):
        src[name] = f"direction: {direction}, length: prior"
    src["d"] = "prior" if flags["d_from_prior"] else "triangulation"
    return src


def _flags(fit: dict, values: np.ndarray, cov: np.ndarray, prior: dict, config: dict, plane_share: float,
           side_from_order: bool, pinned: str | None, has_plan: bool) -> dict:
    """The observability flags of a fit from its posterior (before the jackknife widens it)."""
    model = fit["model"]
    flags = {"few_matches": False,
             "f_unobservable": bool(pinned or _focal_ratio(fit, prior, config) > config["f_unobservable_ratio"]),
             "t_unobservable": not model.translation, "d_from_prior": not has_plan, "b_from_prior": True,
             "plane_dominant": bool(plane_share >= config["plane_share"]), "side_from_order": bool(side_from_order),
             "prior_conflict": pinned == "prior_conflict", "f_weak": False}
    if model.translation:   # t's spread on the sphere against the prior's (the length's part taken out)
        u, (u_prior, su_prior) = values[6:9] / prior["b"][0], _prior_direction(prior)
        post = (np.trace(cov[6:9, 6:9]) - prior["b"][1] ** 2 * float(u @ u)) / prior["b"][0] ** 2
        tangent_prior = float((su_prior ** 2).sum() - (u_prior ** 2 * su_prior ** 2).sum())
        flags["t_unobservable"] = bool(math.sqrt(max(post, 0.0) / tangent_prior) > config["t_unobservable_ratio"])
    return flags


def _along_valley(cov: np.ndarray, f: float, profile: dict) -> np.ndarray:
    """cov with the variance of log f raised to the profile's (half its 68 % interval, squared) along the valley:
    the outputs move together by the profile's slopes (fy with fx, the angles and t with f), so a long valley
    widens f and what trades with it, not the aspect or what does not."""
    lo, hi = profile["interval"]
    extra = ((hi - lo) / 2.0) ** 2 - cov[0, 0] / f ** 2
    return cov + max(extra, 0.0) * np.outer(profile["slope"], profile["slope"])


def _focal_uncertainty(values: np.ndarray, cov: np.ndarray, flags: dict, prior: dict, profile: dict | None,
                       config: dict) -> tuple[np.ndarray, tuple]:
    """(cov, f's 68 % interval): cov widened along the profile's valley, flag f_weak set; an unobservable f is the
    prior's (in place)."""
    interval = _focal_interval(values[0], cov[0, 0], profile)
    if profile is not None and not flags["f_unobservable"]:
        cov = _along_valley(cov, values[0], profile)
        half = (interval[1] - interval[0]) / 2.0 / values[0]
        flags["f_weak"] = bool(half > config["f_weak"] or not profile["closed"])
    if flags["f_unobservable"]:
        _replace(values, cov, 0, *prior["fx"])
        _replace(values, cov, 1, *(prior["fx"] if config["shared_focal"] else prior["fy"]))
        if config["shared_focal"]:
            cov[1, 0] = cov[0, 1] = prior["fx"][1] ** 2
        flags["f_weak"] = True
        interval = (values[0] - prior["fx"][1], values[0] + prior["fx"][1])
    return cov, (float(interval[0]), float(interval[1]))


def _disparities(fit: dict, plans: list, values: np.ndarray, cov: np.ndarray, flags: dict, prior: dict,
                 config: dict) -> tuple[list, list]:
    """d and its sigma at every reference pixel (the first one's written into values and cov, in place)."""
    i_d = COVARIANCE_NAMES.index("d")
    d_all, sd_all = [], []
    for i, plan in enumerate(plans):
        if plan is None:
            d, var = prior["d"]
            var = var ** 2
        elif i == 0:
            d, var = float(values[i_d]), float(cov[i_d, i_d])
        else:
            d, var = _other_disparity(fit, plan, config)
        if plan is not None and not d > 0:   # behind the camera or at infinity: no disparity, the prior's instead
            plan, d, var = None, prior["d"][0], prior["d"][1] ** 2
            flags["d_from_prior"] = flags["d_from_prior"] or i == 0
        if plan is not None:   # the prior's d (the network's, or the weak generic one) is independent of the
            d, var = _fuse(d, var, *prior["d"])   # triangulation; it matters only where the plane is a guess
        d_all.append(d)
        sd_all.append(math.sqrt(var))
    if plans[0] is not None:
        scale = sd_all[0] / max(math.sqrt(cov[i_d, i_d]), 1e-300)
        cov[i_d, :] *= scale
        cov[:, i_d] *= scale
        values[i_d] = d_all[0]
    return d_all, sd_all


def _result(fit: dict, prior: dict, refs: np.ndarray, noise, scores: dict, config: dict,
            started: float, plane_share: float = 0.0, side_from_order: bool = False,
            pinned: str | None = None, profile: dict | None = None, size: tuple | None = None) -> SolveResult:
    """The SolveResult of a fitted model: outputs, covariance, observability flags, d at every reference pixel,
    the lens distortion (size: the images' (width, height); None: twice the principal point's, plus one)."""
    model = fit["model"]
    idx = {name: i for i, name in enumerate(COVARIANCE_NAMES)}
    plans = _disparity_plans(fit, refs, config) if model.translation else [None] * len(refs)
    values, cov = _output_covariance(fit, plans[0], prior, config)
    if pinned:   # f held at the prior's: its sigma moves R, t and d
        cov = cov + _focal_spread(fit, plans[0], prior, config)
    flags = _flags(fit, values, cov, prior, config, plane_share, side_from_order, pinned, plans[0] is not None)
    flags["distortion_fixed"] = not model.distortion   # no radial term fitted: both lenses held at 0
    # what the data say of f and t (the flags) from the posterior; how far to trust it from the jackknife and the
    # profile too
    cov = _widened(cov, _jackknife_variance(fit, plans[0], prior, config))
    cov, f_interval = _focal_uncertainty(values, cov, flags, prior, profile, config)
    d_all, sd_all = _disparities(fit, plans, values, cov, flags, prior, config)
    sigma = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    e2 = _squared_errors(fit, fit["data"]["x1"][0].numpy(), fit["data"]["x2"][0].numpy())
    inside = e2 < (3.0 * np.asarray(noise)) ** 2
    R = fit["state"]["R"][0].numpy()
    if model.translation:   # OpenCV's T is the fitted unit T at the prior's length
        unit = fit["state"]["T"][0].numpy()
        T = prior["b"][0] * unit / np.linalg.norm(unit)
    else:                   # t is the prior's direction at the prior's length: T = -R A t
        T = -R @ np.array(camera.FLU_TO_OPTICAL) @ values[6:9]
    return SolveResult(
        params={n: float(values[idx[n]]) for n in PARAMS}, sigma={n: float(sigma[idx[n]]) for n in PARAMS},
        yaw=float(values[idx["yaw"]]), roll=float(values[idx["roll"]]), sigma_yaw=float(sigma[idx["yaw"]]),
        sigma_roll=float(sigma[idx["roll"]]), model="general" if model.translation else "rotation",
        sources=_sources(model, flags), inliers=int(inside.sum()),
        sampson_rms_px=float(np.sqrt(e2[inside].mean())) if inside.any() else float("nan"), flags=flags,
        covariance=cov, covariance_names=COVARIANCE_NAMES, R=R, T=T, d_all=d_all, sigma_d_all=sd_all,
        noise_px=float(np.median(noise)) / config["noise_inflation"], gric=scores,
        seconds=time.perf_counter() - started, f_interval=f_interval, profile=_profile_summary(profile, values[0]),
        distortion=_distortion_output(fit, config, size))


def _distortion_output(fit: dict, config: dict, size: tuple | None) -> dict:
    """SolveResult.distortion of a fit: each camera's division terms (l1, l2) as OpenCV's nearest (k1, k2) over the
    distorted normalised radii out to the image corner farthest from the principal point
    (camera.division_to_opencv), and their sigmas: the local posterior covariance of the l's (the fit's LM
    covariance, not the jackknife's) pushed through that conversion's Jacobian (to first order sigma_k1 ~ sigma_l1;
    where l2 is held, k2 ~ 2 l1^2 follows l1)."""
    model, state = fit["model"], fit["state"]
    if not model.distortion:
        return _no_distortion()
    fx, fy, px, py = (float(v[0]) for v in camera.matrix_to_intrinsics(_intrinsics(state)))
    size = size if size is not None else (2.0 * px + 1.0, 2.0 * py + 1.0)
    far = np.maximum([px, py], np.asarray(size, np.float64) - 1.0 - np.array([px, py])) / np.array([fx, fy])
    r_max = torch.full((2,), float(np.linalg.norm(far)), dtype=DTYPE)
    convert = lambda coeffs: camera.division_to_opencv(coeffs, r_max)
    coeffs = state["dist"][0].detach().reshape(2, 2)                  # rows: (l1L, l2L), (l1R, l2R)
    J = torch.autograd.functional.jacobian(convert, coeffs)           # (2,2,2,2): camera, k | camera, l
    names = DISTORTION_NAMES[model.distortion]
    local = _covariance(state, fit["data"], model, config)[0][np.ix_(*[[model.index(n) for n in names]] * 2)]
    cov = torch.zeros(4, 4, dtype=DTYPE)                              # over the state's "dist" columns; held: 0
    cov[np.ix_(*[[DISTORTION_COLUMNS[n] for n in names]] * 2)] = local
    k, out = convert(coeffs), {"fitted": True}
    for c, eye in enumerate(("left", "right")):
        Jc = J[c, :, c, :]
        var = torch.diagonal(Jc @ cov[2 * c:2 * c + 2, 2 * c:2 * c + 2] @ Jc.T)
        out[eye], out[f"sigma_{eye}"] = k[c].tolist(), var.clamp(min=0.0).sqrt().tolist()
    return out


def _focal_ratio(fit: dict, prior: dict, config: dict) -> float:
    """Posterior sigma of log f over the prior's: what the data add to a Gaussian prior of the prior's spread (a
    band's walls left out: a fit that the noise pushed to a wall would otherwise look measured there)."""
    plain = {k: v for k, v in prior.items() if k != "fx_band"}
    cov = _covariance(fit["state"], _with_prior(fit["data"], plain, fit["model"]), fit["model"], config)[0]
    i = fit["model"].index("log_f")
    return math.sqrt(max(float(cov[i, i]), 0.0)) / (prior["fx"][1] / prior["fx"][0])


def _focal_interval(f: float, variance: float, profile: dict | None) -> tuple[float, float]:
    """The 68 % interval of f (px): the profile's where there is one (asymmetric: a valley is often longer on the
    long-lens side), widened to at least f +- the posterior's sigma."""
    sigma = math.sqrt(max(variance, 0.0))
    if profile is None:
        return f - sigma, f + sigma
    lo, hi = profile["interval"]
    return min(f * math.exp(lo), f - sigma), max(f * math.exp(hi), f + sigma)


def _profile_summary(profile: dict | None, f: float) -> dict | None:
    """What a result keeps of its focal profile: f (px) at each grid point and the cost above the fit's there."""
    if profile is None:
        return None
    return {"f": (f * np.exp(profile["offsets"])).tolist(), "delta_cost": profile["delta"].tolist(),
            "closed": bool(profile["closed"])}


def _other_disparity(fit: dict, plan: dict, config: dict) -> tuple[float, float]:
    """(d, variance) at a further reference pixel: the fit's posterior pushed through its d, plus the plane fit's."""
    model, state, data = fit["model"], fit["state"], fit["data"]
    d_of = lambda z: _disparity(_apply(state, z.unsqueeze(0), model), data, plan)[0]
    zero = torch.zeros(len(model.names), dtype=DTYPE)
    J = jacfwd(d_of)(zero)
    local = _covariance(state, data, model, config)[0]
    return float(d_of(zero)), float(J @ local @ J) + plan["variance"]


def prior_result(prior: dict, width: int, height: int, reason: dict | None = None, refs: int = 1) -> SolveResult:
    """The prior itself as a result (model "prior"): what is returned when there is nothing to fit."""
    prior = merge_prior(prior, width, height) if not set(PRIOR_NAMES) <= set(prior) else prior
    flags = {"few_matches": True, "f_unobservable": True, "t_unobservable": True, "d_from_prior": True,
             "b_from_prior": True, "plane_dominant": False, "side_from_order": False, "prior_conflict": False,
             "f_weak": True, "distortion_fixed": True, **(reason or {})}
    R, T = _prior_pose(prior)
    t = _prior_translation(prior)
    params = {**{n: prior[n][0] for n in PARAMS}, **dict(zip(("tx", "ty", "tz"), t.tolist()))}
    return SolveResult(
        params=params, sigma={n: prior[n][1] for n in PARAMS}, yaw=prior["yaw"][0],
        roll=prior["roll"][0], sigma_yaw=prior["yaw"][1], sigma_roll=prior["roll"][1], model="prior",
        sources={n: "prior" for n in COVARIANCE_NAMES}, inliers=0, sampson_rms_px=float("nan"), flags=flags,
        covariance=np.diag([prior[n][1] ** 2 for n in COVARIANCE_NAMES]), covariance_names=COVARIANCE_NAMES,
        R=R, T=-R @ np.array(camera.FLU_TO_OPTICAL) @ t, d_all=[prior["d"][0]] * refs,
        sigma_d_all=[prior["d"][1]] * refs)


def _prior_translation(prior: dict) -> np.ndarray:
    """t of a prior-only result: the prior's direction at the prior's length b.

    A network predicts b and (tx, ty, tz) with separate heads, so |t| need not equal b; a calibration has one
    baseline (b = |t|), and b is the prior's metric word on it. A zero t keeps the generic prior's direction.
    """
    t = np.array([prior[k][0] for k in ("tx", "ty", "tz")], np.float64)
    norm = np.linalg.norm(t)
    direction = t / norm if norm > 0 else np.array([0.0, -1.0, 0.0])
    return direction * prior["b"][0]


def _reference_pixels(reference_pixels, width: int, height: int) -> np.ndarray:
    if reference_pixels is None:
        return np.array([(fu * (width - 1), fv * (height - 1)) for fu, fv in DEFAULT_REFERENCE])
    refs = np.asarray(reference_pixels, np.float64).reshape(-1, 2)
    if len(refs) == 0 or not np.all(np.isfinite(refs)):
        raise ValueError(f"reference_pixels must be finite (R,2) pixels of the right image, got {refs.tolist()}")
    return refs


@contextmanager
def _one_thread():
    """Run torch on one thread: the solver's tensors are tiny (a few thousand numbers), and intra-op threads cost
    more to wake than they save (a 3x3 inverse took 40x longer on two busy cores)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def solve(matches, prior: dict | None = None, reference_pixels=None, config: dict | None = None,
          frames=None) -> SolveResult:
    """MAP calibration of a stereo pair from its matches (pipeline/matching.Matches or anything with x1, x2,
    inliers_f, inliers_h, F, H and size), a prior {name: (mu, sigma)} (a network's, in the matches' pixels; the
    weak generic_prior fills what it lacks) and the reference pixels of d (right image; default: the ingest's
    targets). Returns a SolveResult; with fewer than min_inliers F inliers, the prior flagged few_matches.

    Rig mode: `frames` (N,) gives each match's frame, the matches being the union of a fixed rig's frames (one F
    for them all, so one fit): each frame has its own noise, the jackknife leaves out whole frames (errors one
    frame's matches share count once), and d is the first frame's."""
    with _one_thread():
        return _solve(matches, prior, reference_pixels, config, frames)


# --- f from a moving rig's own motion ---------------------------------------------------------------------------

MOTION_PRIOR = {"tx": (1.0, 10.0), "ty": (0.0, 10.0), "tz": (0.0, 10.0), "pitch": (0.0, math.radians(20.0)),
                "yaw": (0.0, math.radians(20.0)), "roll": (0.0, math.radians(20.0))}   # a camera's motion between
                # frames: any direction of travel (the sphere's rows at their weakest), turns up to some 20 deg
MOTION_MATCHES = 600     # matches of a motion pair that the profile fits (a deterministic subsample): its f
                         # information grows slowly past a few hundred, its cost linearly


def focal_from_motion(pairs: list, prior: dict | None, width: int, height: int, config: dict | None = None) -> dict:
    """f from the motion of a rig's cameras between frames: {"f", "sigma", "interval", "closed", "pairs" (used),
    "log_f", "delta"} (px, of the matches' images), or {"pairs": 0} when none could be fitted.

    Each pair (a camera's frame i and frame i+1, Matches) is a two-view problem with its own pose and the rig's K;
    rotation between the frames makes f visible even where the rig's two cameras are parallel (self-calibration
    from motion, Kruppa). The poses are each pair's own, f is shared, so the joint fit's cost over f is the sum of
    the pairs' profiles (each pose refitted at every f), f's prior counted once: coarse over the prior's range,
    then fine around the least."""
    config = make_config({**(config or {}), "right_of_left": False})
    prior = merge_prior({**(prior or {}), **MOTION_PRIOR}, width, height)
    with _one_thread():
        fits = [f for f in (_motion_fit(m, prior, config) for m in pairs) if f is not None]
        if not fits:
            return {"pairs": 0}
        lo, hi = prior.get("fx_band") or (math.log(prior["fx"][0]) - 3 * prior["fx"][1] / prior["fx"][0],
                                          math.log(prior["fx"][0]) + 3 * prior["fx"][1] / prior["fx"][0])
        coarse = np.arange(lo, hi + 1e-9, 0.2)
        total = _summed_profile(fits, prior, coarse, config)
        centre = coarse[int(np.argmin(total))]
        fine = centre + np.arange(-0.24, 0.24 + 1e-9, 0.04)
        total = _summed_profile(fits, prior, fine, config)
    best = int(np.argmin(total))
    delta = total - total[best]
    down, closed_lo = _crossing(fine, delta, best, -1)
    up, closed_hi = _crossing(fine, delta, best, +1)
    f = math.exp(_parabola_minimum(fine, total, best))
    return {"f": f, "sigma": f * (up - down) / 2.0, "interval": (math.exp(down), math.exp(up)),
            "closed": closed_lo and closed_hi, "pairs": len(fits), "log_f": fine.tolist(), "delta": delta.tolist()}


def _motion_fit(matches, prior: dict, config: dict) -> dict | None:
    """A motion pair's chosen fit (general or rotation, GRIC), or None with too few inliers or no motion."""
    x1, x2 = np.asarray(matches.x1, np.float64).reshape(-1, 2), np.asarray(matches.x2, np.float64).reshape(-1, 2)
    inliers_f = np.asarray(matches.inliers_f, bool)
    if inliers_f.sum() < config["min_inliers"] or matches.F is None:
        return None
    keep = np.flatnonzero(inliers_f | np.asarray(matches.inliers_h, bool))
    keep = keep[np.linspace(0, len(keep) - 1, min(len(keep), MOTION_MATCHES)).astype(int)]
    sub = replace(matches, x1=x1[keep], x2=x2[keep], inliers_f=inliers_f[keep],
                  inliers_h=np.asarray(matches.inliers_h, bool)[keep], dense=0)
    problem = _problem(sub, sub.x1, sub.x2, sub.inliers_f, prior, config, None)
    general, _, config = _general(problem, prior, config)
    rotation = _fit_rotation(*problem.rotation_rows(), sub.H, prior, problem.pp, problem.whitening(False),
                             int(2 * problem.pp[0] + 1), config, None, problem.weight[problem.rotation_set])
    noise = float(np.median(problem.noise))
    scores = [gric(_squared_errors(fit, sub.x1, sub.x2), noise, dim, len(fit["model"].names))
              for fit, dim in ((general, 3), (rotation, 2))]
    chosen = general if scores[0] <= scores[1] else rotation
    return {"fit": chosen, "F": problem.F if chosen is general else None}


def _summed_profile(fits: list, prior: dict, log_f: np.ndarray, config: dict) -> np.ndarray:
    """(G,) the sum over motion fits of their profiles without f's prior (each from its least), plus f's prior."""
    grid = camera.as_float64(log_f)
    total = _focal_prior_cost(grid, prior).numpy()
    for item in fits:
        _, cost = focal_profile(item["fit"], prior, grid, config, with_prior=False, F=item["F"])
        total = total + (cost.numpy() - float(cost.min()))
    return total


def _parabola_minimum(x: np.ndarray, y: np.ndarray, i: int) -> float:
    """The least of the parabola through the grid's least point and its neighbours (the point itself at an end)."""
    if i == 0 or i == len(x) - 1:
        return float(x[i])
    (x0, x1, x2), (y0, y1, y2) = x[i - 1:i + 2], y[i - 1:i + 2]
    denom = (x0 - x1) * (x0 - x2) * (x1 - x2)
    a = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / denom
    b = (x2 ** 2 * (y0 - y1) + x1 ** 2 * (y2 - y0) + x0 ** 2 * (y1 - y2)) / denom
    return float(np.clip(-b / (2 * a), x0, x2)) if a > 0 else float(x[i])


def _solve(matches, prior: dict | None, reference_pixels, config: dict | None, frames=None) -> SolveResult:
    started = time.perf_counter()
    config = make_config(config)
    width, height = (int(v) for v in matches.size)
    prior = merge_prior(prior, width, height)
    refs = _reference_pixels(reference_pixels, width, height)
    x1, x2 = np.asarray(matches.x1, np.float64).reshape(-1, 2), np.asarray(matches.x2, np.float64).reshape(-1, 2)
    inliers_f = np.asarray(matches.inliers_f, bool)
    if inliers_f.sum() < config["min_inliers"]:
        return prior_result(prior, width, height, {}, len(refs))
    F = matches.F
    if F is None or np.shape(F) != (3, 3) or not np.all(np.isfinite(F)):
        return prior_result(prior, width, height, {}, len(refs))
    problem = _problem(matches, x1, x2, inliers_f, prior, config, frames)
    general, side_from_order, config = _general(problem, prior, config)
    rotation = _fit_rotation(*problem.rotation_rows(), matches.H, prior, problem.pp, problem.whitening(False), width,
                             config, (float(torch.exp(general["state"]["log_f"][0])),
                                      general["state"]["R"][0].numpy(), None), problem.weight[problem.rotation_set])
    # GRIC judges both models on every tentative match (an outlier costs each model its cap)
    noise = np.median(problem.noise)
    scores = {"general": gric(_squared_errors(general, x1, x2), noise, 3, len(general["model"].names)),
              "rotation": gric(_squared_errors(rotation, x1, x2), noise, 2, len(rotation["model"].names))}
    chosen = general if scores["general"] <= scores["rotation"] else rotation
    chosen, profile, pinned = _observed(chosen, problem, prior, config, side_from_order)
    # judged on SIFT's matches too: the dense grid covers the road, a plane, in every street scene
    judged = inliers_f & problem.judged
    on_plane = float((judged & np.asarray(matches.inliers_h, bool)).sum() / max(judged.sum(), 1))
    return _result(chosen, prior, refs, problem.whitening(chosen["model"].translation), scores, config, started,
                   on_plane, side_from_order and chosen["model"].translation, pinned, profile, problem.size)


@dataclass
class _Problem:
    """One solve's matches and what every fit of it shares: the fitted rows (used), weights, the noise per match
    (each frame its own in rig mode), the principal point, the F and H of the robust fits, PoseLib's start."""
    x1: np.ndarray
    x2: np.ndarray
    inliers_f: np.ndarray
    used: np.ndarray
    rotation_set: np.ndarray
    judged: np.ndarray
    weight: np.ndarray
    noise: np.ndarray
    pp: np.ndarray
    F: np.ndarray
    H: np.ndarray | None
    start: tuple | None
    frames: np.ndarray | None
    inflation: float
    size: tuple = (0, 0)

    def rows(self) -> tuple:
        return self.x1[self.used], self.x2[self.used], self.inliers_f[self.used]

    def rotation_rows(self) -> tuple:
        return self.x1[self.rotation_set], self.x2[self.rotation_set]

    def whitening(self, general: bool = True):
        """The noise that whitens the fitted rows (inflated): per match in rig mode, else one number."""
        rows = self.used if general else self.rotation_set
        noise = self.noise[rows] * self.inflation
        return noise if self.frames is not None else float(noise[0]) if len(noise) else 1.0


def _problem(matches, x1, x2, inliers_f, prior: dict, config: dict, frames) -> _Problem:
    pp = np.array([prior["px"][0], prior["py"][0]])   # the image centre unless the user or a prior says otherwise
    F = np.asarray(matches.F, np.float64)
    e_all = camera.sampson_distance(camera.as_float64(F).unsqueeze(0), camera.as_float64(x1).unsqueeze(0),
                                    camera.as_float64(x2).unsqueeze(0))[0].numpy()
    start, inliers_p = _poselib_start(x1, x2, pp, config)
    used = {"f_inliers": inliers_f, "union": inliers_f | inliers_p, "all": np.ones(len(x1), bool)}[config["fit_set"]]
    is_sift = np.arange(len(x1)) < len(x1) - getattr(matches, "dense", 0)   # the dense-flow rows come last
    # the noise from SIFT's matches where there are enough: the flow's are smooth, their residuals too small
    judged = is_sift if (is_sift & inliers_f).sum() >= config["min_inliers"] else np.ones(len(x1), bool)
    frames = None if frames is None else np.asarray(frames)
    problem = _Problem(x1, x2, inliers_f, used, used | np.asarray(matches.inliers_h, bool), judged,
                       np.where(is_sift, 1.0, config["dense_weight"]), np.ones(len(x1)), pp, F, matches.H, start,
                       frames, config["noise_inflation"], tuple(int(v) for v in matches.size))
    problem.noise = _noise_per_match(e_all, judged, frames, config)
    return problem


def _noise_per_match(e: np.ndarray, judged: np.ndarray, frames: np.ndarray | None, config: dict) -> np.ndarray:
    """(N,) the matching noise (px) of each match from first-order errors e: one robust estimate over the judged
    matches, or in rig mode one per frame (each frame's matches have their own sharpness, blur, distance)."""
    if frames is None:
        return np.full(len(e), _noise(e[judged], config))
    out = np.empty(len(e))
    for k in np.unique(frames):
        rows = frames == k
        out[rows] = _noise(e[rows & judged], config)
    return out


def _general(problem: _Problem, prior: dict, config: dict) -> tuple[dict, bool, dict]:
    """The general model's fit (_lens_fit), with the lens's radial distortion where the matches reach the outer
    image: for "auto" kept only where it pays (_with_distortion's test on the plain fit), and then fitted from
    every start with the lens in (from the plain fit's noise and pose LM can stay in a wrong basin); with the
    stated side imposed where the matches could not place the right camera (side_from_order). Returns (fit,
    side_from_order, config with "distortion" resolved to the number of terms fitted)."""
    terms = _distortion_terms(problem, config)
    auto = config["distortion"] == "auto"
    saved = (problem.used.copy(), problem.rotation_set.copy(), problem.noise)
    config = {**config, "distortion": 0 if auto else terms}
    fit = _lens_fit(problem, prior, config)
    if auto and terms and _with_distortion(fit, problem, prior, {**config, "distortion": terms})[1]:
        problem.used, problem.rotation_set, problem.noise = saved
        config = {**config, "distortion": terms}
        fit = _lens_fit(problem, prior, config)
    config = {**config, "distortion": fit["model"].distortion}
    fit = _framed(fit, problem)
    x1, x2, inliers = problem.rows()
    return (*_on_stated_side(fit, x1, x2, inliers, problem.F, prior, problem.pp, problem.whitening(), config,
                             problem.start, problem.weight[problem.used]), config)


def _lens_fit(problem: _Problem, prior: dict, config: dict) -> dict:
    """The general fit from every start with config's terms of distortion (resolved: 0, 1, 2), again with the noise
    of its own residuals, and (terms > 0) continued on every tentative match, its rows chosen anew (a distorted
    lens's corner matches are outliers of every F)."""
    fit = _fit_general(*problem.rows(), problem.F, prior, problem.pp, problem.whitening(), config, problem.start,
                       problem.weight[problem.used])
    e = np.sqrt(_squared_errors(fit, problem.x1, problem.x2))   # the fit's, every match (unused ones: not judged)
    problem.noise = _noise_per_match(e, problem.judged & problem.used, problem.frames, config)
    fit = _refit(fit, problem.whitening(), config)
    if config["distortion"]:
        fit = _with_distortion(fit, problem, prior, config, test=False)[0]
    return fit


def _distortion_terms(problem: _Problem, config: dict) -> int:
    """How many radial terms per camera to fit: the setting's, or for "auto" 2 where at least distortion_outer
    matches of each image lie beyond OUTER_RADIUS of the way to the corners (none there: no lens to see)."""
    mode = config["distortion"]
    if mode != "auto":
        return DISTORTION_MODES[mode]
    corner = np.linalg.norm(np.maximum(problem.pp, np.asarray(problem.size, np.float64) - 1.0 - problem.pp))
    outer = [np.linalg.norm(x - problem.pp, axis=1) > OUTER_RADIUS * corner for x in (problem.x1, problem.x2)]
    # two terms: one division term misses a wide lens's curve by pixels at the corners (OpenCV k1 -0.2 at FoV 72)
    return 2 * int(min(int(o.sum()) for o in outer) >= config["distortion_outer"])


def _with_distortion(fit: dict, problem: _Problem, prior: dict, config: dict,
                     test: bool = True) -> tuple[dict, bool]:
    """(fit, kept): the fit continued with the division terms free on every tentative match (robust loss), then on
    the matches within 3 noise of it (problem.used and rotation_set updated); kept only where the terms lower the
    robust cost of every match by more than BIC's price of their parameters (2 terms ln N each): an undistorted
    lens then keeps the fit without them, whose f they would only loosen (distortion trades with f)."""
    model = replace(fit["model"], distortion=config["distortion"])
    noise = problem.noise * problem.inflation
    data = {**_data(problem.x1, problem.x2, noise, prior, model, problem.weight), "side": fit["data"].get("side")}
    lenses = [[l1, 0.0, l1, 0.0] for l1 in DISTORTION_STARTS] + fit["state"].get("dist", torch.zeros(0, 4)).tolist()
    starts = {k: v.expand(len(lenses), *v.shape[1:]).clone() for k, v in fit["state"].items()}
    starts["dist"] = torch.tensor(lenses, dtype=DTYPE)
    before = float(_cost({k: v[:1] for k, v in starts.items()}, data, model, config)[0])   # the first: no lens
    state, cost = levenberg_marquardt(starts, data, model, config)
    state, cost = _best(state, cost, torch.ones_like(cost, dtype=torch.bool))
    if test and before - cost <= len(DISTORTION_NAMES[model.distortion]) * math.log(len(problem.x1)):
        return fit, False
    e = np.sqrt(_squared_errors({"state": state, "model": model}, problem.x1, problem.x2))
    problem.used = e < 3.0 * noise
    problem.rotation_set = problem.rotation_set | problem.used
    data = _data(*problem.rows()[:2], problem.whitening(), prior, model, problem.weight[problem.used])
    state, cost = levenberg_marquardt(state, data, model, config)
    return {**fit, "model": model, "state": state, "cost": float(cost[0]), "data": data}, True


def _framed(fit: dict, problem: _Problem) -> dict:
    """Rig mode: the fit's data know the frames: jackknife blocks of whole frames (at most JACKKNIFE_FRAMES
    groups), d from the first frame's matches alone (the reference pixel's depth is one frame's)."""
    if problem.frames is None:
        return fit
    frames = problem.frames[problem.used]
    ids = np.unique(frames)
    groups = [np.flatnonzero(np.isin(frames, ids[g::min(len(ids), JACKKNIFE_FRAMES)]))
              for g in range(min(len(ids), JACKKNIFE_FRAMES))]
    data = {**fit["data"], "blocks": groups if len(groups) >= 2 else None,
            "d_rows": torch.as_tensor(frames == ids[0]).unsqueeze(0)}
    return {**fit, "data": data}


def _observed(chosen: dict, problem: _Problem, prior: dict, config: dict, side: bool) -> tuple:
    """(fit, profile, pinned): the chosen fit profiled over f; refitted with f held at the prior's where its f
    was a wrong basin (pinned "prior_conflict") or where the data leave f free (pinned "f_unobservable": a flat
    prior's band mostly open), R and t then those at the prior's f."""
    profile, pinned = None, None
    if _prior_conflict(chosen, prior, config):
        pinned = "prior_conflict"
    else:
        chosen, profile = _profiled(chosen, prior, config, problem.F if chosen["model"].translation else None)
        if _band_unobservable(chosen, profile, prior, config):
            pinned = "f_unobservable"
    if pinned is None:
        return chosen, profile, None
    held = _pinned_focal(prior)
    if chosen["model"].translation:
        x1, x2, inliers = problem.rows()
        refit = _fit_general(x1, x2, inliers, problem.F, held, problem.pp, problem.whitening(), config, None,
                             problem.weight[problem.used], side=side)
    else:
        refit = _fit_rotation(*problem.rotation_rows(), problem.H, held, problem.pp, problem.whitening(False),
                              2 * int(problem.pp[0]) + 1, config, None, problem.weight[problem.rotation_set])
    return _framed(refit, problem), None, pinned


def _band_unobservable(fit: dict, profile: dict | None, prior: dict, config: dict) -> bool:
    """Under a flat prior on f: the matches' own interval (the profile without f's prior, cost within
    f_unobservable_delta), within the band, spans at least f_unobservable_ratio of the band's 68 % (the data cannot
    exclude most focal lengths a lens could have; with the prior in, a fit that the noise took to a wall would
    look bounded by the wall)."""
    if profile is None or "fx_band" not in prior:
        return False
    log_f = float(fit["state"]["log_f"][0])
    lo, hi = prior["fx_band"]
    width = min(log_f + profile["data_interval"][1], hi) - max(log_f + profile["data_interval"][0], lo)
    return bool(width >= config["f_unobservable_ratio"] * BAND_SHARE_68 * (hi - lo))


def _prior_conflict(fit: dict, prior: dict, config: dict) -> bool:
    """The fit's f further than prior_conflict prior sigma (in log f) from the prior's f."""
    mu, sigma = prior["fx"]
    return abs(float(fit["state"]["log_f"][0]) - math.log(mu)) > config["prior_conflict"] * sigma / mu


def _pinned_focal(prior: dict, factor: float = 1.0) -> dict:
    """The prior with f (fx and fy) held at its mean times `factor` (no band)."""
    held = {k: v for k, v in prior.items() if k != "fx_band"}
    return {**held, **{k: (factor * prior[k][0], PIN_SIGMA * factor * prior[k][0]) for k in ("fx", "fy")}}


def _focal_spread(fit: dict, plan: dict | None, prior: dict, config: dict) -> np.ndarray:
    """(12,12) what the prior's sigma of f does to the outputs of a fit made with f held at the prior's: the fit
    continued at f e^(+-s) (s: the prior's sigma of log f), the outer product of half the outputs' difference."""
    s = prior["fx"][1] / prior["fx"][0]
    outs = [_continued_outputs(fit, _with_prior(fit["data"], _pinned_focal(prior, factor), fit["model"]), plan,
                               prior, config) for factor in (math.exp(s), math.exp(-s))]
    half = (outs[0] - outs[1]) / 2.0
    return np.outer(half, half)
