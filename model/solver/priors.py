"""The priors {name: (mu, sigma)}: the generic one (generic_prior, f flat over focal_band), a caller's merged
into it (merge_prior), the prior's pose and rotation homography, and the rows a prior adds to a fit (_prior_rows)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import torch

from model import camera
from model.config import check_keys
from model.solver.config import (BAND_REGULARISER, BAND_SOFT, DISTORTION_NAMES, DISTORTION_SIGMA, FOV_RANGE_DEG,
                                 PIN_SIGMA, PRIOR_NAMES)

if TYPE_CHECKING:
    from model.solver.core import _Model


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
    held at mu with it on); "focal_ratio": (mu, sigma) of f_right / f_left, when given, gives each camera its own
    focal length (fitted with that prior; without it both cameras share one).
    """
    prior = dict(prior or {})
    aspect = prior.pop("aspect", None)
    ratio = prior.pop("focal_ratio", None)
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
    if ratio is not None:
        mu, sigma = (float(v) for v in ratio)
        if not (math.isfinite(mu) and mu > 0 and math.isfinite(sigma) and sigma > 0):
            raise ValueError(f"prior 'focal_ratio': need a finite f_right / f_left > 0 and a sigma > 0, got "
                             f"({mu}, {sigma})")
        merged["focal_ratio"] = (mu, sigma)
    if merged["fx"][0] <= 0 or merged["b"][0] <= 0:
        raise ValueError(f"prior fx and b must be positive, got fx {merged['fx'][0]}, b {merged['b'][0]}")
    return merged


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
    if model.ratio:
        rows.append(("log_ratio", math.log(prior["focal_ratio"][0]), prior["focal_ratio"][1] / prior["focal_ratio"][0]))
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


def _prior_direction(prior: dict) -> tuple[np.ndarray, np.ndarray]:
    rows = _direction_prior(prior)
    return np.array([mu for _, mu, _ in rows]), np.array([s for _, _, s in rows])


def _prior_translation(prior: dict) -> np.ndarray:
    """t of a prior-only result: the prior's direction at the prior's length b.

    A network predicts b and (tx, ty, tz) with separate heads, so |t| need not equal b; a calibration has one
    baseline (b = |t|), and b is the prior's metric word on it. A zero t keeps the generic prior's direction.
    """
    t = np.array([prior[k][0] for k in ("tx", "ty", "tz")], np.float64)
    norm = np.linalg.norm(t)
    direction = t / norm if norm > 0 else np.array([0.0, -1.0, 0.0])
    return direction * prior["b"][0]


def _pinned_focal(prior: dict, factor: float = 1.0) -> dict:
    """The prior with f (fx and fy) held at its mean times `factor` (no band)."""
    held = {k: v for k, v in prior.items() if k != "fx_band"}
    return {**held, **{k: (factor * prior[k][0], PIN_SIGMA * factor * prior[k][0]) for k in ("fx", "fy")}}


CONFLICT_GROUPS = {"fx": ("fx", "fy"), "pitch": ("pitch",), "yaw": ("yaw",), "roll": ("roll",),
                   "t_direction": ("tx", "ty", "tz")}   # what a conflict drops from a prior: f takes fy with it


def prior_conflicts(result, prior: dict, threshold: float) -> list[str]:
    """The CONFLICT_GROUPS of `prior` (a caller's partial prior, e.g. a network's {name: (mu, sigma)}) that a
    geometric result measured and contradicts: |fit - mu| > threshold x sqrt(sigma_fit^2 + sigma_prior^2), f in
    log f, the t direction by its angle. A value the result did not measure (an unobservable or f_weak f, a
    rotation model's t) or a plane-dominated fit (its values may be off by more than sigma says) is not judged.

    A network's prior is right in its training domain and confidently wrong outside it (a real indoor webcam
    pair: its t direction 90 deg off with a sigma of degrees): where the matches alone say otherwise by that much,
    the prior is the one to leave out, not the geometry."""
    if result.model == "prior" or result.flags.get("plane_dominant"):
        return []
    out = []
    if "fx" in prior and result.sources.get("fx") != "prior" and not result.flags.get("f_weak"):
        fit, sigma = result.params["fx"], result.sigma["fx"]
        mu, s = prior["fx"]
        if abs(math.log(fit / mu)) > threshold * math.hypot(sigma / fit, s / mu):
            out.append("fx")
    angles = {"pitch": (result.params["pitch"], result.sigma["pitch"]), "yaw": (result.yaw, result.sigma_yaw),
              "roll": (result.roll, result.sigma_roll)}
    for name, (fit, sigma) in angles.items():
        if name in prior and abs(fit - prior[name][0]) > threshold * math.hypot(sigma, prior[name][1]):
            out.append(name)
    direction = result.model == "general" and not result.flags.get("t_unobservable")
    if all(k in prior for k in ("tx", "ty", "tz")) and direction:
        if _direction_angle(result, prior) > threshold * math.hypot(*_direction_sigmas(result, prior)):
            out.append("t_direction")
    return out


def _direction_angle(result, prior: dict) -> float:
    """The angle (rad) between the result's t direction and the prior's."""
    u = np.array([result.params[k] for k in ("tx", "ty", "tz")])
    mu = np.array([prior[k][0] for k in ("tx", "ty", "tz")])
    cos = float(u @ mu) / max(float(np.linalg.norm(u) * np.linalg.norm(mu)), 1e-300)
    return math.acos(min(1.0, max(-1.0, cos)))


def _direction_sigmas(result, prior: dict) -> tuple[float, float]:
    """(fit's, prior's) sigma (rad) of the t direction: the covariance of t across its direction over b^2 (half the
    trace of the projected block), and the prior's _direction_prior rows (their RMS across the direction)."""
    names = list(result.covariance_names)
    index = [names.index(k) for k in ("tx", "ty", "tz")]
    t = np.array([result.params[k] for k in ("tx", "ty", "tz")])
    b = max(float(np.linalg.norm(t)), 1e-300)
    u = t / b
    across = np.eye(3) - np.outer(u, u)
    block = np.asarray(result.covariance)[np.ix_(index, index)]
    fit = math.sqrt(max(float(np.trace(across @ block @ across)) / 2.0, 0.0)) / b
    rows = _direction_prior(prior)
    return fit, math.sqrt(sum(s ** 2 for _, _, s in rows) / 3.0)
