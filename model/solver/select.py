"""One solve (solve): the problem its fits share (_Problem: rows, weights, noise per match, each frame its own in
rig mode), the general fit with the lens's distortion where it pays (_general), the rotation fit, GRIC's choice
between them, and f pinned at the prior's where the fit's f is a wrong basin or unobservable (_observed)."""

from __future__ import annotations

import math
import time
from contextlib import contextmanager
from dataclasses import dataclass, replace

import numpy as np
import torch

from model import camera
from model.solver.config import (BAND_SHARE_68, DISTORTION_MODES, DISTORTION_NAMES, DISTORTION_STARTS, DTYPE,
                                 JACKKNIFE_FRAMES, OUTER_RADIUS, SolveResult, make_config)
from model.solver.core import _data, _squared_errors, levenberg_marquardt
from model.solver.priors import _pinned_focal, merge_prior
from model.solver.profile import _profiled
from model.solver.result import _result, prior_result
from model.solver.starts import _best, _fit_general, _fit_rotation, _on_stated_side, _poselib_start, _refit

# Reference pixels when the caller gives none: fractions (u / (W-1), v / (H-1)) of the right image, the ingest's
# default targets (the road, off the image centre).
DEFAULT_REFERENCE = ((0.3, 0.85), (0.7, 0.85))
ROTATION_TIE = 0.3      # GRIC per match within which the rotation model wins where one homography fits the matches
ROTATION_MARGIN = 0.5   # GRIC per match by which the rotation model, fitted on the starts' subsample, must lose to
                        # the general one to be left there (its refit on every match took a third of a solve; on a
                        # translating pair its errors are capped for most matches, GRIC 2 per match above)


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


def _solve(matches, prior: dict | None, reference_pixels, config: dict | None, frames=None) -> SolveResult:
    started = time.perf_counter()
    config = make_config(config)
    width, height = (int(v) for v in matches.size)
    prior = merge_prior(prior, width, height)
    if config["per_camera_focal"] and "focal_ratio" not in prior:   # a stated ratio turns it on by itself
        prior["focal_ratio"] = (1.0, config["focal_ratio_sigma"])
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
    # judged on SIFT's matches too: the dense grid covers the road, a plane, in every street scene
    judged = inliers_f & problem.judged
    on_plane = float((judged & np.asarray(matches.inliers_h, bool)).sum() / max(judged.sum(), 1))
    chosen, scores = _chosen(general, problem, matches.H, prior, config, on_plane)
    chosen, profile, pinned = _observed(chosen, problem, prior, config, side_from_order)
    return _result(chosen, prior, refs, problem.whitening(chosen["model"].translation), scores, config, started,
                   on_plane, side_from_order and chosen["model"].translation, pinned, profile, problem.size)


def _chosen(general: dict, problem: "_Problem", H, prior: dict, config: dict,
            on_plane: float = 0.0) -> tuple[dict, dict]:
    """(fit, GRIC scores): the general fit or the rotation model's (fitted here, from the general fit's f and R too),
    whichever GRIC prefers, both judged on every tentative match (an outlier costs each model its cap). Where
    nearly every match fits one homography (on_plane >= plane_share), the rotation model also where it scores
    within ROTATION_TIE per match of the general one: F = [e]x H fits a pure rotation's matches for any epipole e,
    and so takes up part of SIFT's systematic errors along its epipolar lines; the general model won GRIC on 35 of
    100 rendered pure rotations (bench/rotation.py) by 0.05-0.25 per inlier, a t fitted to those errors."""
    noise = np.median(problem.noise)
    scores = {"general": gric(_squared_errors(general, problem.x1, problem.x2), noise, 3, len(general["model"].names))}
    score = lambda fit: gric(_squared_errors(fit, problem.x1, problem.x2), noise, 2, len(fit["model"].names))
    start = (float(torch.exp(general["state"]["log_f"][0])), general["state"]["R"][0].numpy(), None)
    rotation = _fit_rotation(*problem.rotation_rows(), H, prior, problem.pp, problem.whitening(False),
                             problem.size[0], config, start, problem.weight[problem.rotation_set],
                             lost=lambda fit: score(fit) > scores["general"] + ROTATION_MARGIN * len(problem.x1))
    scores["rotation"] = score(rotation)
    tie = on_plane >= config["plane_share"] and scores["rotation"] <= scores["general"] + ROTATION_TIE * len(problem.x1)
    return (rotation if scores["rotation"] < scores["general"] or tie else general), scores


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


def _reference_pixels(reference_pixels, width: int, height: int) -> np.ndarray:
    if reference_pixels is None:
        return np.array([(fu * (width - 1), fv * (height - 1)) for fu, fv in DEFAULT_REFERENCE])
    refs = np.asarray(reference_pixels, np.float64).reshape(-1, 2)
    if len(refs) == 0 or not np.all(np.isfinite(refs)):
        raise ValueError(f"reference_pixels must be finite (R,2) pixels of the right image, got {refs.tolist()}")
    return refs


def gric(e2: np.ndarray, sigma: float, manifold_dim: int, n_params: int) -> float:
    """Torr's Geometric Robust Information Criterion of a model with squared geometric errors e2 (N,) px^2.

    GRIC = sum min(e2 / sigma^2, 2 (4 - d)) + N d ln 4 + k ln(4 N) for correspondences in 4D (r = 4), a model
    manifold of dimension d (F: 3, H: 2) and k parameters; the lower score wins.
    """
    n = len(e2)
    return float(np.minimum(e2 / sigma ** 2, 2.0 * (4 - manifold_dim)).sum() + n * manifold_dim * math.log(4.0)
                 + n_params * math.log(4.0 * max(n, 1)))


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
    fit, sided = _lens_fit(problem, prior, config)
    if auto and terms and _with_distortion(fit, problem, prior, {**config, "distortion": terms})[1]:
        problem.used, problem.rotation_set, problem.noise = saved
        config = {**config, "distortion": terms}
        fit, sided = _lens_fit(problem, prior, config)
    config = {**config, "distortion": fit["model"].distortion}
    fit = _framed(fit, problem)
    x1, x2, inliers = problem.rows()
    fit, still = _on_stated_side(fit, x1, x2, inliers, problem.F, prior, problem.pp, problem.whitening(), config,
                                 problem.start, problem.weight[problem.used])
    return fit, sided or still, config


def _lens_fit(problem: _Problem, prior: dict, config: dict) -> tuple[dict, bool]:
    """(fit, side_from_order): the general fit from every start with config's terms of distortion (resolved: 0, 1,
    2), on the stated side where the matches could not place the right camera, again with the noise of its own
    residuals, and (terms > 0) continued on every tentative match, its rows chosen anew (a distorted lens's corner
    matches are outliers of every F). The side is settled before the noise is measured on the fit: a fit on the
    wrong side (a mirrored basin) has residuals too large, and under that noise the stated side's fit chose a
    wrong basin too (a 160 px render: f 615 px for 127, the data's own 0.4 px residuals at 1.0 px)."""
    x1, x2, inliers = problem.rows()
    fit = _fit_general(x1, x2, inliers, problem.F, prior, problem.pp, problem.whitening(), config, problem.start,
                       problem.weight[problem.used])
    fit, sided = _on_stated_side(fit, x1, x2, inliers, problem.F, prior, problem.pp, problem.whitening(), config,
                                 problem.start, problem.weight[problem.used])
    e = np.sqrt(_squared_errors(fit, problem.x1, problem.x2))   # the fit's, every match (unused ones: not judged)
    problem.noise = _noise_per_match(e, problem.judged & problem.used, problem.frames, config)
    fit = _refit(fit, problem.whitening(), config)
    if config["distortion"]:
        fit = _with_distortion(fit, problem, prior, config, test=False)[0]
    return fit, sided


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
    state, cost = levenberg_marquardt(starts, data, model, config)
    state, cost = _best(state, cost, torch.ones_like(cost, dtype=torch.bool))
    before = _plain_cost(fit, state, problem, prior, config, noise) if test else 0.0
    if test and before - cost <= len(DISTORTION_NAMES[model.distortion]) * math.log(len(problem.x1)):
        return fit, False
    e = np.sqrt(_squared_errors({"state": state, "model": model}, problem.x1, problem.x2))
    problem.used = e < 3.0 * noise
    problem.rotation_set = problem.rotation_set | problem.used
    data = _data(*problem.rows()[:2], problem.whitening(), prior, model, problem.weight[problem.used])
    state, cost = levenberg_marquardt(state, data, model, config)
    return {**fit, "model": model, "state": state, "cost": float(cost[0]), "data": data}, True


def _plain_cost(fit: dict, lens: dict, problem: _Problem, prior: dict, config: dict, noise) -> float:
    """The test's baseline: the least robust cost without a lens on what the lens fit sees (every tentative match),
    refitted from the plain fit and from the lens fit's f, R, t (its lens taken out). Credited otherwise with
    what refitting on more matches gains, or with the better basin of f it reached (a parallel rig's f valley has
    several), a lens paid for itself on undistorted renders (k1 +0.49, k2 +0.62, f 11 % off)."""
    model = replace(fit["model"], distortion=0)
    data = {**_data(problem.x1, problem.x2, noise, prior, model, problem.weight), "side": fit["data"].get("side")}
    states = [{k: v for k, v in s.items() if k != "dist"} for s in (fit["state"], lens)]
    starts = {k: torch.cat([s[k] for s in states]) for k in states[0]}
    return float(levenberg_marquardt(starts, data, model, config)[1].min())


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
    look bounded by the wall). Also where the fit's f lies beyond the band's top and the matches' own cost stays
    that low up to the profile's end: they prefer f -> infinity (an image shifted sideways, a rectified pair,
    fitted as a rotation of a lens longer than any in the band) and the fit's f is where the wall stopped it."""
    if profile is None or "fx_band" not in prior:
        return False
    log_f = float(fit["state"]["log_f"][0])
    lo, hi = prior["fx_band"]
    if log_f > hi and profile["data_open"][1]:
        return True
    width = min(log_f + profile["data_interval"][1], hi) - max(log_f + profile["data_interval"][0], lo)
    return bool(width >= config["f_unobservable_ratio"] * BAND_SHARE_68 * (hi - lo))


def _prior_conflict(fit: dict, prior: dict, config: dict) -> bool:
    """The fit's f further than prior_conflict prior sigma (in log f) from the prior's f."""
    mu, sigma = prior["fx"]
    return abs(float(fit["state"]["log_f"][0]) - math.log(mu)) > config["prior_conflict"] * sigma / mu
