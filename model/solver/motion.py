"""Rig mode's f from the rig's own motion (focal_from_motion): each camera's consecutive frames a two-view
problem with its own pose and the rig's K, f from the sum of their focal profiles."""

from __future__ import annotations

import math
from dataclasses import replace
from functools import partial

import numpy as np

from model import camera
from model.solver.config import make_config
from model.solver.priors import _focal_prior_cost, merge_prior
from model.solver.profile import _crossing, focal_profile
from model.solver.select import _chosen, _general, _one_thread, _problem

MOTION_PRIOR = {"tx": (1.0, 10.0), "ty": (0.0, 10.0), "tz": (0.0, 10.0), "pitch": (0.0, math.radians(20.0)),
                "yaw": (0.0, math.radians(20.0)), "roll": (0.0, math.radians(20.0))}   # a camera's motion between
                # frames: any direction of travel (the sphere's rows at their weakest), turns up to some 20 deg
MOTION_MATCHES = 600     # matches of a motion pair that the profile fits (a deterministic subsample): its f
                         # information grows slowly past a few hundred, its cost linearly


def focal_from_motion(pairs: list, prior: dict | None, width: int, height: int, config: dict | None = None,
                      map_=map) -> dict:
    """f from the motion of a rig's cameras between frames: {"f", "sigma", "interval", "closed", "pairs" (used),
    "log_f", "delta", "sigma_profile", "sigma_jackknife"} (px, of the matches' images), or {"pairs": 0} when none
    could be fitted. sigma is the larger of the summed profile's (half its 68 % interval) and the delete-one-pair
    jackknife's; interval: the profile's 68 % interval, widened to f exp(-+jackknife sigma / f).

    Each pair (a camera's frame i and frame i+1, Matches) is a two-view problem with its own pose and the rig's K;
    rotation between the frames makes f visible even where the rig's two cameras are parallel (self-calibration
    from motion, Kruppa). The poses are each pair's own, f is shared, so the joint fit's cost over f is the sum of
    the pairs' profiles (each pose refitted at every f), f's prior counted once: coarse over the prior's range,
    then fine around the least. The pairs' spread (the jackknife) keeps sigma honest where they disagree.

    map_: how the pairs' fits and profiles are mapped (a process pool's map runs them side by side: each pair is
    its own problem, and the results are the same in any order)."""
    config = make_config({**(config or {}), "right_of_left": False, "per_camera_focal": False})   # one camera
    prior = merge_prior({**(prior or {}), **MOTION_PRIOR}, width, height)
    # each pair's fit and profile runs on one thread itself (_motion_fit, _fit_profile), here or in a worker
    fits = [f for f in map_(partial(_motion_fit, prior=prior, config=config), pairs) if f is not None]
    if not fits:
        return {"pairs": 0}
    lo, hi = prior.get("fx_band") or (math.log(prior["fx"][0]) - 3 * prior["fx"][1] / prior["fx"][0],
                                      math.log(prior["fx"][0]) + 3 * prior["fx"][1] / prior["fx"][0])
    coarse = np.arange(lo, hi + 1e-9, 0.2)
    f_prior, each = _profiles(fits, prior, coarse, config, map_)
    centre = coarse[int(np.argmin(f_prior + each.sum(0)))]
    fine = centre + np.arange(-0.24, 0.24 + 1e-9, 0.04)
    f_prior, each = _profiles(fits, prior, fine, config, map_)
    total = f_prior + each.sum(0)
    best = int(np.argmin(total))
    delta = total - total[best]
    down, closed_lo = _crossing(fine, delta, best, -1)
    up, closed_hi = _crossing(fine, delta, best, +1)
    log_f = _least(fine, total)
    sigma_profile = (up - down) / 2.0
    sigma_jackknife = _jackknife(fine, f_prior, each)
    f = math.exp(log_f)
    sigma = max(sigma_profile, sigma_jackknife)
    interval = (math.exp(min(down, log_f - sigma_jackknife)), math.exp(max(up, log_f + sigma_jackknife)))
    return {"f": f, "sigma": f * sigma, "interval": interval,
            "closed": closed_lo and closed_hi, "pairs": len(fits), "log_f": fine.tolist(), "delta": delta.tolist(),
            "sigma_profile": f * sigma_profile, "sigma_jackknife": f * sigma_jackknife}


def _least(log_f: np.ndarray, total: np.ndarray) -> float:
    """log f at the least of a summed profile on its grid (a parabola through the least point and its neighbours)."""
    return _parabola_minimum(log_f, total, int(np.argmin(total)))


def _jackknife(log_f: np.ndarray, f_prior: np.ndarray, each: np.ndarray) -> float:
    """The delete-one-pair jackknife's sigma of log f: the summed profile's least with each motion pair left out.

    The profile's interval treats every pair's matches as independent evidence of one f; pairs that disagree (a
    frame whose scene moved rather than the rig, a turn that the matches barely see) are not noise of that kind,
    and their spread is what f's sigma must at least be (0 with fewer than 3 pairs: nothing to compare)."""
    n = len(each)
    if n < 3:
        return 0.0
    total = each.sum(0)
    left_out = np.array([_least(log_f, f_prior + total - each[i]) for i in range(n)])
    return float(math.sqrt((n - 1) / n * ((left_out - left_out.mean()) ** 2).sum()))


def _motion_fit(matches, prior: dict, config: dict) -> dict | None:
    """A motion pair's chosen fit (general or rotation, GRIC), or None with too few inliers or no motion."""
    with _one_thread():
        return _chosen_motion_fit(matches, prior, config)


def _chosen_motion_fit(matches, prior: dict, config: dict) -> dict | None:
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
    chosen, _ = _chosen(general, problem, sub.H, prior, config)
    return {"fit": chosen, "F": problem.F if chosen is general else None}


def _profiles(fits: list, prior: dict, log_f: np.ndarray, config: dict, map_=map) -> tuple[np.ndarray, np.ndarray]:
    """f's prior cost (G,) and each motion fit's profile without it (P,G), each from its least: their sum is the
    joint fit's cost over f (the poses are each pair's own, f's prior counted once)."""
    each = list(map_(partial(_fit_profile, prior=prior, log_f=log_f, config=config), fits))
    return _focal_prior_cost(camera.as_float64(log_f), prior).numpy(), np.stack(each)


def _fit_profile(item: dict, prior: dict, log_f: np.ndarray, config: dict) -> np.ndarray:
    """(G,) one motion fit's profile over log_f without f's prior, from its least."""
    with _one_thread():
        _, cost = focal_profile(item["fit"], prior, camera.as_float64(log_f), config, with_prior=False, F=item["F"])
    return cost.numpy() - float(cost.min())


def _parabola_minimum(x: np.ndarray, y: np.ndarray, i: int) -> float:
    """The least of the parabola through the grid's least point and its neighbours (the point itself at an end)."""
    if i == 0 or i == len(x) - 1:
        return float(x[i])
    (x0, x1, x2), (y0, y1, y2) = x[i - 1:i + 2], y[i - 1:i + 2]
    denom = (x0 - x1) * (x0 - x2) * (x1 - x2)
    a = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / denom
    b = (x2 ** 2 * (y0 - y1) + x1 ** 2 * (y2 - y0) + x0 ** 2 * (y1 - y2)) / denom
    return float(np.clip(-b / (2 * a), x0, x2)) if a > 0 else float(x[i])
