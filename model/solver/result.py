"""The SolveResult of a fit (_result): values, covariance, observability flags and sources, d at every reference
pixel, the lens distortion in OpenCV's model; and the prior itself as a result (prior_result)."""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from model import camera
from model.parameters import PARAMS
from model.solver.config import (COVARIANCE_NAMES, DISTORTION_COLUMNS, DISTORTION_NAMES, DTYPE, PRIOR_NAMES,
                                 SolveResult, _no_distortion)
from model.solver.core import _covariance, _intrinsics, _Model, _squared_errors
from model.solver.disparity import _disparities, _disparity_plans
from model.solver.priors import _prior_direction, _prior_pose, _prior_translation, merge_prior
from model.solver.profile import _profile_summary
from model.solver.uncertainty import (_focal_ratio, _focal_spread, _focal_uncertainty, _jackknife_variance,
                                      _output_covariance, _widened)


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
        distortion=_distortion_output(fit, config, size),
        right_focal=_right_focal(fit, config, values[0], sigma[0], values[1], sigma[1]))


def _right_focal(fit: dict, config: dict, fx: float, sigma_fx: float, fy: float, sigma_fy: float) -> dict | None:
    """SolveResult.right_focal of a fit with a focal ratio: the ratio f_right / f_left and the right camera's fx,
    fy with their sigmas: the left's (jackknife and profile in) combined with the ratio's posterior variance and
    its covariance with log f (None: both cameras share the left one's)."""
    model, state = fit["model"], fit["state"]
    if not model.ratio:
        return None
    local = _covariance(state, fit["data"], model, config)[0]
    r = model.index("log_ratio")
    var_ratio = float(local[r, r])
    cross = float(local[r, model.index("log_f")])
    ratio = math.exp(float(state["log_ratio"][0]))
    log_sigma = lambda s, f: math.sqrt(max((s / f) ** 2 + var_ratio + 2.0 * cross, 0.0))
    fx, fy, sigma_fx, sigma_fy = (float(v) for v in (fx, fy, sigma_fx, sigma_fy))
    return {"ratio": ratio, "sigma_ratio": ratio * math.sqrt(max(var_ratio, 0.0)), "fx": ratio * fx,
            "fy": ratio * fy, "sigma_fx": ratio * fx * log_sigma(sigma_fx, fx),
            "sigma_fy": ratio * fy * log_sigma(sigma_fy, fy)}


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
