"""The profile of the cost over f: the fit refitted with f held on a grid of log f (focal_profile), the 68 %
interval where it stays within 1 of its least, and a lower basin it finds (_profiled)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import torch

from model import camera
from model.solver.config import PROFILE_INNER
from model.solver.core import _behind, _reported, _tangent_basis, _with_prior, levenberg_marquardt
from model.solver.priors import _focal_prior_cost
from model.solver.starts import _essential_start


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
    offsets, "closed" (both sides), "data_interval" (lo, hi) and "data_open" (lo, hi): the same of the matches'
    own cost (f's prior taken out) at f_unobservable_delta, "slope" (12,): how each output moves per unit of log f across the interval,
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
    (data_lo, data_closed_lo), (data_hi, data_closed_hi) = (_crossing(offsets, data_delta, centre, step, level)
                                                            for step in (-1, +1))
    return {"offsets": offsets, "delta": delta, "interval": (lo, hi), "closed": closed_lo and closed_hi,
            "slope": slope, "better": better, "data_interval": (data_lo, data_hi),
            "data_open": (not data_closed_lo, not data_closed_hi)}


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


def _profile_summary(profile: dict | None, f: float) -> dict | None:
    """What a result keeps of its focal profile: f (px) at each grid point and the cost above the fit's there."""
    if profile is None:
        return None
    return {"f": (f * np.exp(profile["offsets"])).tolist(), "delta_cost": profile["delta"].tolist(),
            "closed": bool(profile["closed"])}
