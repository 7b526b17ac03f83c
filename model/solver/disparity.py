"""d of the reference pixels: fx / depth of the triangulated inliers around each, through a robust local plane,
with its variance, fused with the prior's d."""

from __future__ import annotations

import math

import numpy as np
import torch

from model import camera
from model.solver.config import COVARIANCE_NAMES, DTYPE
from model.solver.core import _apply, _covariance, _data_residuals, _depths, central_jacobian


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


def _other_disparity(fit: dict, plan: dict, config: dict) -> tuple[float, float]:
    """(d, variance) at a further reference pixel: the fit's posterior pushed through its d, plus the plane fit's."""
    model, state, data = fit["model"], fit["state"], fit["data"]
    d_of = lambda z: _disparity(_apply(state, z.unsqueeze(0), model), data, plan)[0]
    zero = torch.zeros(len(model.names), dtype=DTYPE)
    J = central_jacobian(lambda z: d_of(z).unsqueeze(0), zero)[0]
    local = _covariance(state, data, model, config)[0]
    return float(d_of(zero)), float(J @ local @ J) + plan["variance"]


def _fuse(value: float, variance: float, mu: float, sigma: float) -> tuple[float, float]:
    """Inverse-variance combination of an estimate with an independent prior."""
    w1, w2 = 1.0 / max(variance, 1e-300), 1.0 / sigma ** 2
    return (w1 * value + w2 * mu) / (w1 + w2), 1.0 / (w1 + w2)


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
