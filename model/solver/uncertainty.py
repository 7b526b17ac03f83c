"""The outputs' covariance: the posterior pushed through the outputs (_output_covariance), widened to the
delete-a-block jackknife's (_jackknife_variance) and along the focal profile's valley (_focal_uncertainty), f's
68 % interval, and what the prior's sigma of a held f does (_focal_spread)."""

from __future__ import annotations

import math

import numpy as np
import torch

from model import camera
from model.solver.config import COVARIANCE_NAMES, DTYPE
from model.solver.core import (_apply, _covariance, _Model, _reported, _with_prior, central_jacobian,
                               levenberg_marquardt)
from model.solver.disparity import _disparity
from model.solver.priors import _pinned_focal, _prior_direction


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
    G = central_jacobian(lambda z: _outputs(state, z, data, plan, prior, model), z0)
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


def _replace(values: np.ndarray, cov: np.ndarray, index: int, mu: float, sigma: float) -> None:
    """Make entry `index` the prior's (mu, sigma), uncorrelated with the rest (in place)."""
    values[index] = mu
    cov[index, :] = 0.0
    cov[:, index] = 0.0
    cov[index, index] = sigma ** 2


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


def _focal_ratio(fit: dict, prior: dict, config: dict) -> float:
    """Posterior sigma of log f over the prior's: what the data add to a Gaussian prior of the prior's spread (a
    band's walls left out: a fit that the noise pushed to a wall would otherwise look measured there)."""
    plain = {k: v for k, v in prior.items() if k != "fx_band"}
    cov = _covariance(fit["state"], _with_prior(fit["data"], plain, fit["model"]), fit["model"], config)[0]
    i = fit["model"].index("log_f")
    return math.sqrt(max(float(cov[i, i]), 0.0)) / (prior["fx"][1] / prior["fx"][0])


def _focal_interval(f: float, variance: float, profile: dict | None) -> tuple[float, float]:
    """The 68 % interval of f (px): the profile's where there is one (asymmetric: a valley is often longer on the
    long-lens side), widened to at least f exp(-+ the posterior's sigma / f) (in log f, where f lives: f - sigma
    would reach below 0 for a sigma beyond f)."""
    s = math.sqrt(max(variance, 0.0)) / f
    lo, hi = profile["interval"] if profile is not None else (0.0, 0.0)
    return f * math.exp(min(lo, -s)), f * math.exp(max(hi, s))


def _focal_spread(fit: dict, plan: dict | None, prior: dict, config: dict) -> np.ndarray:
    """(12,12) what the prior's sigma of f does to the outputs of a fit made with f held at the prior's: the fit
    continued at f e^(+-s) (s: the prior's sigma of log f), the outer product of half the outputs' difference."""
    s = prior["fx"][1] / prior["fx"][0]
    outs = [_continued_outputs(fit, _with_prior(fit["data"], _pinned_focal(prior, factor), fit["model"]), plan,
                               prior, config) for factor in (math.exp(s), math.exp(-s))]
    half = (outs[0] - outs[1]) / 2.0
    return np.outer(half, half)
