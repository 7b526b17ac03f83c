"""How well the geometric solver (pipeline/matching.py + model/solver/) recovers rendered rigs, printed as JSON.
Run by hand, not as a test:

    .venv/bin/python bench/solver.py [--seed 21] [--episodes 100] [--size 300] [--mode both] [--root DIR]
                                     [--towns Town10] [--matches truth --noise 0.1]

Renders (or reuses under --root) one-frame CVGL episodes at --size px with a seed of their own (21 is the held-out
seed of the figures we report; tune on another, e.g. 7) of --towns (default the training styles; Town10 is the
renderer's held-out style), matches each pair at that size and solves it. The matches are SIFT's
(pipeline/matching.py, what `pipeline calibrate` uses) or, with --matches truth, the true correspondences of a
grid of right pixels (from the renderer's depth) with Gaussian noise of --noise px per coordinate, through the
same robust fits: how well the pair's geometry could give the calibration at that size with matches of that
accuracy (the bound of any matcher, learned or not). Priors:
- geometry: weak generic priors only (solver.generic_prior);
- prior: a simulated network prior, fx ~ truth (1 + N(0, 0.1)), pitch ~ truth + N(0, 3 deg), b ~ truth
  (1 + N(0, 0.1)), each with that width as its sigma (the other parameters keep the generic prior).
Per parameter: fx relative error, pitch error (deg), the angle between the true and the solved t direction (deg),
d's nMAE (MAE / mean |truth|) at the ingest's first reference pixel, the share of errors inside the reported
1-sigma interval (68 % when sigma is calibrated), the pairs the solver could not fit (model "prior"), and the
seconds per pair (matching + solving, one process).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from model import camera, solver  # noqa: E402
from pipeline import matching  # noqa: E402
from bench.generalisation import PITCH_BINS_DEG  # noqa: E402
from pipeline.decode import RejectError  # noqa: E402
from pipeline.sources import cvgl as cvgl_source  # noqa: E402
from pipeline.synth.cli import synth_cvgl  # noqa: E402
from pipeline.sources.cvgl import camera_parameters  # noqa: E402
from pipeline.transforms import reference_pixels  # noqa: E402

REF_TARGET = [(0.3, 0.85)]          # the ingest's first reference-pixel target (fractions of the right image)
PRIOR_WIDTHS = {"fx": 0.10, "pitch": math.radians(3.0), "b": 0.10}   # simulated network: relative, rad, relative


def truth_of(folder: Path) -> dict:
    """The right camera's parameters at the stored size and d at the ingest's first reference pixel."""
    raw = cvgl_source.parse_params(folder / "params.txt")
    left = cv2.imread(str(folder / "LeftRGB_000000.png"))
    h, w = left.shape[:2]
    cams = {k: float(v[0]) for k, v in camera_parameters([raw], "episodes", 1.0, "carla", np.array([[w, h]], float),
                                                      np.ones((1, 2))).items()}
    depth = np.load(folder / "RightDepth_000000.npy").astype(np.float64)
    loaded = {"depth_right": depth, "sources": {"right": str(folder)}, "raw": raw}
    uv, z, _ = reference_pixels(REF_TARGET, loaded, (w, h), 1.0, 1.0, "depth", None)
    cams["d"] = float(camera.depth_to_disparity(camera.as_float64([float(z[0])]), camera.as_float64([cams["fx"]]),
                                                camera.as_float64([cams["b"]]))[0])
    cams["ref"] = uv[0].tolist()
    return cams


def simulated_prior(truth: dict, rng: np.random.Generator) -> dict:
    fx = truth["fx"] * (1.0 + rng.normal(0.0, PRIOR_WIDTHS["fx"]))
    pitch = truth["pitch"] + rng.normal(0.0, PRIOR_WIDTHS["pitch"])
    b = truth["b"] * (1.0 + rng.normal(0.0, PRIOR_WIDTHS["b"]))
    return {"fx": (fx, PRIOR_WIDTHS["fx"] * fx), "fy": (fx, PRIOR_WIDTHS["fx"] * fx),
            "pitch": (pitch, PRIOR_WIDTHS["pitch"]), "b": (b, PRIOR_WIDTHS["b"] * b)}


def errors_of(result: solver.SolveResult, truth: dict) -> dict:
    p, s = result.params, result.sigma
    t_true = np.array([truth["tx"], truth["ty"], truth["tz"]])
    t_est = np.array([p["tx"], p["ty"], p["tz"]])
    cos = float(t_true @ t_est / (np.linalg.norm(t_true) * np.linalg.norm(t_est)))
    out = {"fx_rel": abs(p["fx"] - truth["fx"]) / truth["fx"], "pitch_deg": math.degrees(abs(p["pitch"] -
                                                                                             truth["pitch"])),
           "t_deg": math.degrees(math.acos(max(-1.0, min(1.0, cos)))), "d_abs": abs(p["d"] - truth["d"]),
           "d_true": truth["d"], "pitch_true_deg": math.degrees(truth["pitch"]),
           "model": result.model, "f_unobservable": bool(result.flags["f_unobservable"]),
           "answered": all(math.isfinite(v) and v > 0 for v in s.values()), "seconds": result.seconds}
    for name in ("fx", "pitch", "b", "d", "tx", "ty", "tz"):
        out[f"in_sigma_{name}"] = abs(p[name] - truth[name]) <= s[name]
        out[f"z_{name}"] = abs(p[name] - truth[name]) / s[name]
    return out


def by_pitch(fx_rel: np.ndarray, pitch_deg: np.ndarray) -> dict:
    """Mean fx relative error and N per |true pitch| bin: a pair without relative rotation says nothing of f."""
    bins = {}
    for lo, hi in zip(PITCH_BINS_DEG[:-1], PITCH_BINS_DEG[1:]):
        m = (np.abs(pitch_deg) >= lo) & (np.abs(pitch_deg) < hi)
        bins[f"{lo}-{hi}"] = {"N": int(m.sum()), "mean": float(fx_rel[m].mean()) if m.any() else None}
    return bins


def summarise(rows: list) -> dict:
    col = lambda k: np.array([r[k] for r in rows], dtype=float)
    fx, pitch, t = col("fx_rel"), col("pitch_deg"), col("t_deg")
    return {"N": len(rows),
            "fx_rel_error": {"mean": float(fx.mean()), "median": float(np.median(fx))},
            "pitch_error_deg": {"MAE": float(pitch.mean()), "median": float(np.median(pitch))},
            "t_direction_error_deg": {"mean": float(t.mean()), "median": float(np.median(t)),
                                      "fraction_beyond_10deg": float((t > 10).mean())},
            "d_nMAE": float(col("d_abs").mean() / np.abs(col("d_true")).mean()),
            "fraction_in_1sigma": {n: float(col(f"in_sigma_{n}").mean())
                                   for n in ("fx", "pitch", "b", "d", "tx", "ty", "tz")},
            "fx_rel_error_by_pitch": by_pitch(fx, col("pitch_true_deg")),
            "fails": int(sum(r["model"] == "prior" for r in rows)),
            "models": {m: int(sum(r["model"] == m for r in rows)) for m in ("general", "rotation", "prior")},
            "f_unobservable": int(col("f_unobservable").sum()),
            "answered_with_sigma": int(col("answered").sum()),
            "seconds_per_pair": float(col("seconds").mean())}


def true_matches(folder: Path, truth: dict, noise_px: float, rng: np.random.Generator, step: int) -> matching.Matches:
    """Matches of every `step`-th right pixel with its true left pixel (the right depth back-projected by the
    true rig and projected into the left camera), each coordinate plus N(0, noise_px), fitted as SIFT's are."""
    depth = np.load(folder / "RightDepth_000000.npy").astype(np.float64)
    h, w = depth.shape
    v, u = np.mgrid[step // 2:h:step, step // 2:w:step]
    uv = np.stack([u.ravel(), v.ravel()], -1).astype(np.float64)
    z = depth[v.ravel(), u.ravel()]
    uv, z = uv[np.isfinite(z) & (z > 0)], z[np.isfinite(z) & (z > 0)]
    f64 = lambda *x: camera.as_float64([list(x)])
    K = camera.intrinsics_matrix(*(camera.as_float64([truth[k]]) for k in ("fx", "fy", "px", "py")))
    t, pitch, b = f64(truth["tx"], truth["ty"], truth["tz"]), *(camera.as_float64([truth[k]]) for k in ("pitch", "b"))
    d = camera.depth_to_disparity(camera.as_float64(z)[None], K[:, 0, 0], b)
    points = camera.disparity_to_points(camera.as_float64(uv)[None], d, K, b, pitch, t)
    left, depth_left = camera.project_points(camera.camera_projection_matrix(K, camera.as_float64([0.0]),
                                                                              f64(0.0, 0.0, 0.0)), points)
    left, depth_left = left[0].numpy(), depth_left[0].numpy()
    seen = (depth_left > 0) & (left[:, 0] >= 0) & (left[:, 0] <= w - 1) & (left[:, 1] >= 0) & (left[:, 1] <= h - 1)
    x1 = left[seen] + rng.normal(0.0, noise_px, left[seen].shape)
    x2 = uv[seen] + rng.normal(0.0, noise_px, uv[seen].shape)
    F, inliers_f, H, inliers_h = matching.robust_models(x1, x2, matching.make_config())
    return matching.Matches(x1, x2, inliers_f, inliers_h, F, H, (w, h), (len(x1), len(x2)))


def run(root: Path, episodes: int, size: int, seed: int, modes: list, workers: int, config: dict | None = None,
        rows_out: Path | None = None, towns: list | None = None, truth_noise: float | None = None) -> dict:
    folders = sorted(root.glob("*/episode_*"))
    if len(folders) < episodes:
        synth_cvgl(root, episodes, 1, size, seed, towns=towns, workers=workers, progress=False)
        folders = sorted(root.glob("*/episode_*"))
    folders = sorted(folders, key=lambda f: f.name)[:episodes]
    rows = {mode: [] for mode in modes}
    skipped = []
    for folder in folders:
        try:
            truth = truth_of(folder)
        except RejectError as err:   # as the ingest would: no label for this pair (e.g. no reference pixel)
            skipped.append(f"{folder.name}: {err.reason}")
            continue
        left, right = (cv2.imread(str(folder / f"{s}RGB_000000.png")) for s in ("Left", "Right"))
        started = time.perf_counter()
        episode = int(folder.name.split("_")[-1])
        if truth_noise is None:
            matches = matching.match_pair(left, right)
        else:
            matches = true_matches(folder, truth, truth_noise, np.random.default_rng([seed, episode, 5]),
                                   max(1, round(left.shape[0] / 40)))
        match_seconds = time.perf_counter() - started
        for mode in modes:
            prior = simulated_prior(truth, np.random.default_rng([seed, episode, 99])) if mode == "prior" else None
            result = solver.solve(matches, prior, reference_pixels=[truth["ref"]], config=config)
            result.seconds += match_seconds
            rows[mode].append({"episode": episode, **errors_of(result, truth)})
    if rows_out is not None:
        rows_out.write_text(json.dumps(rows, indent=0))
    return {"seed": seed, "size": size, "episodes": len(folders), "root": str(root), "towns": towns or "training",
            "matches": "sift" if truth_noise is None else f"truth + N(0, {truth_noise} px)", "skipped": skipped,
            **{mode: summarise(r) for mode, r in rows.items()}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seed", type=int, default=21, help="render seed (default 21, the held-out one)")
    parser.add_argument("--episodes", type=int, default=100, help="pairs (default 100)")
    parser.add_argument("--size", type=int, default=300, help="image size in px (default 300)")
    parser.add_argument("--mode", choices=("geometry", "prior", "both"), default="both")
    parser.add_argument("--root", type=Path, default=None, help="render here (reused when present)")
    parser.add_argument("--workers", type=int, default=2, help="render processes (default 2)")
    parser.add_argument("--config", type=json.loads, default=None,
                        help="solver settings as JSON (model/solver/config.py)")
    parser.add_argument("--rows", type=Path, default=None, help="also write every pair's errors here (JSON)")
    parser.add_argument("--towns", type=lambda s: s.split(","), default=None,
                        help="comma-separated towns to render (default the training styles; Town10: held-out style)")
    parser.add_argument("--matches", choices=("sift", "truth"), default="sift",
                        help="SIFT's matches (default) or the true correspondences plus --noise")
    parser.add_argument("--noise", type=float, default=0.0, help="with --matches truth: noise px per coordinate")
    args = parser.parse_args(argv)
    modes = ["geometry", "prior"] if args.mode == "both" else [args.mode]
    towns = "-".join(args.towns) if args.towns else "train"
    root = args.root or Path(tempfile.gettempdir()) / f"stereocal-bench-solver-s{args.seed}-{args.size}-{towns}"
    noise = args.noise if args.matches == "truth" else None
    print(json.dumps(run(root, args.episodes, args.size, args.seed, modes, args.workers, args.config, args.rows,
                         args.towns, noise), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
