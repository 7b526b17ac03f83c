"""The starts and the two fits: the prior's, PoseLib's shared-focal pose, the essential matrix's at several f
and the homography's f; LM from them all (_multistart); the general fit (f, R, t direction) with the stated side
(_on_stated_side) and the rotation-only fit (f, R)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import poselib
import torch

from model import camera
from model.solver.config import DISTORTION_MODES, DTYPE
from model.solver.core import (_cost, _data, _in_front, _Model, _noise_rows, _reported, _tangent_basis,
                               levenberg_marquardt)
from model.solver.priors import _prior_pose

CHEIRALITY_MATCHES = 300   # matches that vote on the side of the cameras in _essential_start


def _state(starts: list, pp: np.ndarray, log_aspect: float, model: _Model, log_ratio: float = 0.0) -> dict:
    """Batched state of starts [(f, R (3,3), T (3,) or None)]; log_ratio: log f_right / f_left (a model with a
    focal ratio only)."""
    B = len(starts)
    state = {"log_f": camera.as_float64([math.log(f) for f, _, _ in starts]),
             "R": camera.as_float64([R for _, R, _ in starts]),
             "pp": camera.as_float64(pp).expand(B, 2).clone(), "log_aspect": torch.full((B,), log_aspect, dtype=DTYPE)}
    if model.ratio:
        state["log_ratio"] = torch.full((B,), log_ratio, dtype=DTYPE)
    if model.distortion:   # only then: undistorting by zeros would cost a third of every residual's time
        state["dist"] = torch.zeros(B, 4, dtype=DTYPE)
    if model.translation:
        T = camera.as_float64([T for _, _, T in starts])
        state["T"] = T / T.norm(dim=-1, keepdim=True)
        state["basis"] = _tangent_basis(state["T"])
    return state


def _start_aspect(prior: dict, model: _Model) -> float:
    """log fy / fx of the starts: the stated aspect's (held there unless fitted), else the prior's fy / fx when
    the aspect is fitted, else 0."""
    if "aspect" in prior:
        return math.log(prior["aspect"][0])
    return math.log(prior["fy"][0] / prior["fx"][0]) if model.aspect else 0.0


def _start_ratio(prior: dict) -> float:
    """log f_right / f_left of the starts: the prior's focal ratio, else 0 (one focal length)."""
    return math.log(prior["focal_ratio"][0]) if "focal_ratio" in prior else 0.0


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
    """The MAGSAC F read with the prior's f: E = K^T F K, decomposed by cv2.recoverPose (cheirality): (f, R, T).
    The cheirality vote of CHEIRALITY_MATCHES evenly spread matches chooses among E's four poses as well as all
    of them do, at a fraction of the time (a profile asks at 20 focal lengths)."""
    if F is None or len(x1) < 5:
        return None
    K = np.array([[f, 0, pp[0]], [0, f, pp[1]], [0, 0, 1.0]])
    E = K.T @ F @ K
    few = np.linspace(0, len(x1) - 1, min(len(x1), CHEIRALITY_MATCHES)).round().astype(np.int64)
    _, R, T, _ = cv2.recoverPose(E, x1[few], x2[few], K)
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


def _multistart(state: dict, data: dict, model: _Model, config: dict, lost=None) -> tuple[dict, torch.Tensor]:
    """levenberg_marquardt from every start, first on an even subsample of start_matches matches (weighted up to
    the whole set's, so that the prior keeps its say), then on every match from the start_keep best only: the
    starts' basins are told apart by a few hundred matches, and LM's time grows with starts x matches.
    lost({"state": the subsample's best, "model"}) -> bool: that start already loses (the rotation model to the
    general one, by far): it is returned as it is, with its cost on every match, and not refitted on them."""
    n, B = data["x1"].shape[1], state["R"].shape[0]
    if n <= config["start_matches"] or (B <= config["start_keep"] and lost is None):
        return levenberg_marquardt(state, data, model, config)
    sub = torch.from_numpy(np.linspace(0, n - 1, config["start_matches"]).round().astype(np.int64))
    few = {**data, "x1": data["x1"][:, sub], "x2": data["x2"][:, sub], "noise": data["noise"][:, sub],
           "weight": data["weight"][:, sub] * (n / len(sub))}
    state, cost = levenberg_marquardt(state, few, model, config)
    keep = torch.argsort(torch.where(torch.isfinite(cost), cost, torch.inf))[:config["start_keep"]]
    state = {k: v[keep] for k, v in state.items()}
    best = {k: v[:1] for k, v in state.items()}
    if lost is not None and lost({"state": best, "model": model}):
        return best, _cost(best, data, model, config)
    return levenberg_marquardt(state, data, model, config)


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
    model = _Model(True, config["fit_principal_point"], not config["shared_focal"], distortion=_terms(config),
                   ratio="focal_ratio" in prior)
    f0 = prior["fx"][0]
    R0, T0 = _prior_pose(prior)
    closed_form = (extra_start, _essential_start(F, x1[inliers], x2[inliers], f0, pp))
    starts = [(f0, R0, T0)] + [s for s in closed_form if s is not None]
    starts += _essential_starts(x1[inliers], x2[inliers], [f0 * k for k in config["focal_starts"]], pp, config)
    data = {**_data(x1, x2, noise, prior, model, weight), "side": side}
    state = _state(starts, pp, _start_aspect(prior, model), model, _start_ratio(prior))
    state = _facing(state, data)
    state, cost = _multistart(state, data, model, config)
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
                  width: int, config: dict, extra_start: tuple | None, weight: np.ndarray, lost=None) -> dict:
    """MAP fit of the rotation-only model x2 ~ K R K^-1 x1 (f, R) from the prior's and the homography's starts
    (lost: _multistart's, the test that spares the refit on every match of a model that has lost)."""
    model = _Model(False, config["fit_principal_point"], not config["shared_focal"], distortion=_terms(config),
                   ratio="focal_ratio" in prior)
    starts = [(prior["fx"][0], _prior_pose(prior)[0], None)]
    if H is not None and np.all(np.isfinite(H)):
        starts.append((*focal_from_rotation_homography(H, pp, width), None))
    if extra_start is not None:
        starts.append(extra_start)
    data = _data(x1, x2, noise, prior, model, weight)
    state = _state(starts, pp, _start_aspect(prior, model), model, _start_ratio(prior))
    state, cost = _multistart(state, data, model, config, lost)
    best, best_cost = _best(state, cost, torch.ones_like(cost, dtype=torch.bool))
    return {"model": model, "state": best, "cost": best_cost, "data": data, "starts": len(starts)}
