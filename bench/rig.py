"""Rig mode against one pair and against pycolmap on rendered rigs (issue 23), printed as JSON. Run by hand, not
as a test:

    .venv/bin/python bench/rig.py [--presets parallel,moving,narrow,general] [--rigs 6] [--frames 10]
                                  [--width 320 --height 240] [--seed 1000] [--motion auto] [--out DIR]
                                  [--distortion auto|off|k1|k1k2] [--skip-pycolmap] [--threads 1]

Renders --rigs rigs of --frames frames per preset (pipeline/synth/rig.py's write_rig, supersample 1, render seed
--seed: 1000 and up are held out, the tests and the tuning used 0-200) into --out (default a temporary folder,
removed at the end; a given --out is kept, and a rig already there with the same preset, seed, size and frames is
reused), then calibrates every rig by:
- rig: the product's rig mode, exactly `pipeline calibrate --rig`'s path (calibrate.calibrate_rig's calls, without
  its files): calibrate.make_config({"rig": {"motion": --motion}}), rig.find_frames, rig.match_frames
  (calibrate.read_image, calibrate's frame check), rig.solve_rig without a prior, with calibrate's reference pixels
  and its rig solver settings calibrate.rig_solver_config(config, --distortion) (by default the product's: radial
  distortion "auto"; --distortion is `pipeline calibrate --distortion`);
- single: solver.solve on the first matched frame's matches alone with calibrate's [solver] settings (distortion
  off) and reference pixels (today's `pipeline calibrate LEFT RIGHT` geometry);
- pycolmap (4.2.1, optional: `pip install pycolmap==4.2.1`; never a dependency): what a user would run instead,
  over all left and right images of the rig: pycolmap.extract_features (camera_mode SINGLE: ONE camera for all
  images, model SIMPLE_PINHOLE, SIMPLE_RADIAL for the distorted preset, COLMAP's own start f 1.2 x max(W, H)),
  pycolmap.match_exhaustive, pycolmap.incremental_mapping (defaults but --threads and a fixed random seed; the
  largest model is read). f is the camera's; the rig's R and T are the chordal mean of every frame's
  right-from-left pose (both images registered), T's direction the mean of the frames' unit directions (COLMAP's
  scale is arbitrary; each rig's row also has the per-frame medians). COLMAP knows nothing of the left/right
  pairing here (no rig config), as a user's first run would not. No sigma: its 2-sigma and f_weak shares are
  null. A rig without a model counts in N and in "failed", not in the error statistics (which flatters it);
  --skip-pycolmap, or pycolmap missing, gives "pycolmap": "not run: <why>";
- constant_width, constant_prior: fx = the image width, or the generic prior's centre (solver.generic_prior),
  R = I and the generic prior's t direction (the right camera to the left camera's right): the baseline.
Per preset (and over all of them), per method: N, fx relative error (%) median and mean, the rotation error
(deg, the angle of R_est R_true^T, R being OpenCV's x_right = R x_left + T), the t direction error (deg, the unit
(tx, ty, tz) in the left camera's FLU frame against truth's), the share with |fx error| <= 2 sigma_fx and the share
with the true fx inside the reported 68 % f_interval, the share flagged f_weak (and f_unobservable), the share
that fell back to the prior (model "prior"), and seconds per rig and per frame (one thread: torch, OpenCV,
pycolmap). Rig mode also gives its motion f (report["motion"], where the rig moved): the share of rigs where it
closed and its median error. The single pair's seconds are its frame's share of the matching (match_frames' time
over the frames) plus its solve. Progress goes to stderr; "rigs" lists every rig's own numbers.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from model import camera, solver  # noqa: E402
from pipeline import calibrate, rig  # noqa: E402
from pipeline.synth import rig as synth_rig  # noqa: E402

DEFAULT_PRESETS = "parallel,moving,narrow,general"
METHODS = ("rig", "single", "pycolmap", "constant_width", "constant_prior")
A = np.array(camera.FLU_TO_OPTICAL)          # optical = A flu


def log(*args) -> None:
    print(*args, file=sys.stderr, flush=True)


def rotation_angle_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0))))


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    if not (na > 0 and nb > 0 and math.isfinite(na) and math.isfinite(nb)):
        return float("nan")
    return math.degrees(math.acos(max(-1.0, min(1.0, float(a @ b) / (na * nb)))))


def render(out: Path, preset: str, index: int, frames: int, width: int, height: int, seed: int) -> Path:
    """One rig's folder, reused when its truth.json says it was rendered so."""
    folder = out / preset / f"rig_{index:04d}"
    truth = folder / "truth.json"
    if truth.is_file():
        t = json.loads(truth.read_text())
        if (t["preset"], t["seed"], t["width"], t["height"], len(t["frames"])) == (preset, seed, width, height,
                                                                                   frames):
            return folder
        shutil.rmtree(folder)
    return synth_rig.write_rig(out / preset, index, preset, frames, width, height, seed, supersample=1)


def errors(truth: dict, fx: float, R: np.ndarray, t_flu: np.ndarray) -> dict:
    fx_true = truth["rig"]["fx"]
    t_true = np.array([truth["rig"][k] for k in ("tx", "ty", "tz")])
    return {"fx": fx, "fx_true": fx_true, "fx_rel_pct": 100.0 * (fx - fx_true) / fx_true,
            "rotation_deg": rotation_angle_deg(np.asarray(R) @ np.asarray(truth["R"]).T),
            "t_direction_deg": angle_deg(np.asarray(t_flu, float), t_true)}


def solver_row(result: solver.SolveResult, truth: dict, seconds: float) -> dict:
    p, s = result.params, result.sigma
    row = errors(truth, p["fx"], result.R, np.array([p["tx"], p["ty"], p["tz"]]))
    lo, hi = result.f_interval
    row.update({"sigma_fx": s["fx"], "f_interval": [lo, hi],
                "in_2sigma": bool(abs(p["fx"] - row["fx_true"]) <= 2.0 * s["fx"]),
                "in_interval": bool(lo <= row["fx_true"] <= hi),
                "f_weak": bool(result.flags.get("f_weak", False)),
                "f_unobservable": bool(result.flags.get("f_unobservable", False)),
                "model": result.model, "failed": False, "seconds": seconds})
    return row


def constant_row(truth: dict, fx: float) -> dict:
    width, height = truth["width"], truth["height"]
    t = np.array([solver.generic_prior(width, height)[k][0] for k in ("tx", "ty", "tz")])
    row = errors(truth, fx, np.eye(3), t)
    row.update({"in_2sigma": None, "in_interval": None, "f_weak": None, "f_unobservable": None, "model": "constant",
                "failed": False, "seconds": 0.0})
    return row


def run_rig_mode(folder: Path, motion: str, truth: dict, distortion: str | None = None) -> tuple[dict, dict, dict]:
    """(rig row, single row, report summary): the product's rig path (calibrate.calibrate_rig's calls, without its
    files), then the first matched frame alone (calibrate_pair's solve)."""
    config = calibrate.make_config({"rig": {"motion": motion}})
    stages = rig.make_config(config["rig"])
    width, height = truth["width"], truth["height"]
    refs = [((width - 1) * u, (height - 1) * v) for u, v in config["reference_pixels"]]
    start = time.perf_counter()
    frames = rig.find_frames(folder)
    matched, rejects = rig.match_frames(frames, calibrate.read_image, calibrate._frame_check(config), stages,
                                        config["matching"], False)
    matching_s = time.perf_counter() - start
    if not matched:
        raise RuntimeError(f"{folder}: every frame rejected: {rejects}")
    result, report = rig.solve_rig(matched, None, refs, calibrate.rig_solver_config(config, distortion),
                                   config["matching"], stages, False)
    rig_s = time.perf_counter() - start
    row = solver_row(result, truth, rig_s)
    motion_report = report.get("motion") or {}
    fx_true = truth["rig"]["fx"]
    row.update({"frames_fitted": len(report["frames"]), "frames_rejected": len(rejects) + len(report["rejects"]),
                "rejects": [r["kind"] for r in rejects + report["rejects"]],
                "distortion_fitted": bool(result.distortion.get("fitted", False)),
                "k1_left": result.distortion["left"][0],
                "motion_pairs": int(motion_report.get("pairs", 0)),
                "motion_closed": bool(motion_report.get("closed", False)),
                "motion_f": motion_report.get("f"),
                "motion_f_rel_pct": (100.0 * (motion_report["f"] - fx_true) / fx_true
                                     if motion_report.get("f") is not None else None)})
    start = time.perf_counter()
    single = solver.solve(matched[0].matches, None, refs, config["solver"])
    single_s = matching_s / len(frames) + (time.perf_counter() - start)
    srow = solver_row(single, truth, single_s)
    srow["frame"] = matched[0].frame.name
    return row, srow, {"kept": len(matched), "frames": len(frames)}


# --- pycolmap ----------------------------------------------------------------------------------------------------

def pycolmap_status() -> tuple[object | None, str | None]:
    try:
        import pycolmap
    except ImportError as err:
        return None, f"not run: pycolmap is not installed ({err}; pip install pycolmap==4.2.1)"
    pycolmap.logging.minloglevel = 2     # COLMAP's own log: errors only (its INFO lines are pages per rig)
    return pycolmap, None


def _pose(image) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_world (R (3,3), t (3,)) of a pycolmap Image (a method in COLMAP 4, a property before)."""
    pose = image.cam_from_world
    pose = pose() if callable(pose) else pose
    return np.asarray(pose.rotation.matrix()), np.asarray(pose.translation)


def run_pycolmap(pycolmap, folder: Path, work: Path, truth: dict, distorted: bool, threads: int,
                 seed: int) -> dict:
    start = time.perf_counter()
    names = sorted(str(p.relative_to(folder)) for p in folder.glob("frame_*/*.png"))
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    database = work / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "SIMPLE_RADIAL" if distorted else "SIMPLE_PINHOLE"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = threads
    pycolmap.extract_features(database, folder, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
    matching_options = pycolmap.FeatureMatchingOptions()
    matching_options.num_threads = threads
    pycolmap.match_exhaustive(database, matching_options=matching_options, device=pycolmap.Device.cpu)
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = threads
    options.random_seed = seed
    models = pycolmap.incremental_mapping(database, folder, work / "sparse", options)
    seconds = time.perf_counter() - start
    row = {"camera_model": reader.camera_model, "images": len(names), "models": len(models), "seconds": seconds,
           "in_2sigma": None, "in_interval": None, "f_weak": None, "f_unobservable": None, "model": "colmap"}
    if not models:
        return {**row, "failed": True, "reason": "no model", "registered": 0}
    model = max(models.values(), key=lambda m: m.num_reg_images())
    poses = {}
    for image in model.images.values():
        if getattr(image, "has_pose", True):
            poses[image.name] = _pose(image)
    Rs, ts, cameras = [], [], {image.camera_id for image in model.images.values()}
    t_true = np.array([truth["rig"][k] for k in ("tx", "ty", "tz")])
    for name in names:
        if name.endswith("left.png") and name in poses and name.replace("left.png", "right.png") in poses:
            (Rl, tl), (Rr, tr) = poses[name], poses[name.replace("left.png", "right.png")]
            R = Rr @ Rl.T                    # x_right = R x_left + T (OpenCV's stereo extrinsics)
            T = tr - R @ tl
            Rs.append(R)
            ts.append(A.T @ (-R.T @ T) / max(np.linalg.norm(T), 1e-12))   # the right centre, left FLU, unit
    row["registered"] = len(poses)
    row["frames_with_pose"] = len(Rs)
    if not Rs:
        return {**row, "failed": True, "reason": "no frame with both images registered"}
    U, _, Vt = np.linalg.svd(np.sum(Rs, 0))
    R_mean = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    cam = model.cameras[sorted(cameras)[0]]
    f = float(cam.params[0])
    row.update(errors(truth, f, R_mean, np.mean(ts, 0)))
    row.update({"failed": False, "cameras": len(cameras), "camera_params": [float(v) for v in cam.params],
                "rotation_deg_per_frame_median": float(np.median([rotation_angle_deg(R @ np.asarray(truth["R"]).T)
                                                                  for R in Rs])),
                "t_direction_deg_per_frame_median": float(np.median([angle_deg(t, t_true) for t in ts]))})
    return row


# --- summary -----------------------------------------------------------------------------------------------------

def _share(rows: list, key: str):
    values = [r[key] for r in rows if r.get(key) is not None]
    return float(np.mean(values)) if values else None


def _stat(values: list, fn):
    values = [v for v in values if v is not None and math.isfinite(v)]
    return float(fn(values)) if values else None


def summarise(rows: list, frames: int) -> dict:
    ok = [r for r in rows if not r["failed"]]
    fx = [abs(r["fx_rel_pct"]) for r in ok]
    out = {"N": len(rows), "failed": len(rows) - len(ok),
           "fx_abs_rel_error_pct": {"median": _stat(fx, np.median), "mean": _stat(fx, np.mean)},
           "fx_signed_rel_error_pct_median": _stat([r["fx_rel_pct"] for r in ok], np.median),
           "rotation_error_deg_median": _stat([r["rotation_deg"] for r in ok], np.median),
           "t_direction_error_deg_median": _stat([r["t_direction_deg"] for r in ok], np.median),
           "share_fx_within_2sigma": _share(ok, "in_2sigma"),
           "share_fx_in_68pct_interval": _share(ok, "in_interval"),
           "share_f_weak": _share(ok, "f_weak"), "share_f_unobservable": _share(ok, "f_unobservable"),
           "share_model_prior": float(np.mean([r.get("model") == "prior" for r in rows])) if rows else None,
           "seconds_per_rig": _stat([r["seconds"] for r in rows], np.mean)}
    out["seconds_per_frame"] = out["seconds_per_rig"] / frames if out["seconds_per_rig"] is not None else None
    if any("motion_pairs" in r for r in rows):
        out["motion"] = {"share_with_pairs": float(np.mean([r.get("motion_pairs", 0) > 0 for r in rows])),
                         "share_closed": float(np.mean([r.get("motion_closed", False) for r in rows])),
                         "f_abs_rel_error_pct_median": _stat([abs(r["motion_f_rel_pct"]) for r in rows
                                                              if r.get("motion_f_rel_pct") is not None], np.median)}
    return out


def _clean(x):
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return round(float(x), 4) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def code_state() -> dict:
    """The checkout this run imported: its commit, the files of model/ and pipeline/ that differ from it, and a
    digest of those folders' .py files as read at the start (two runs with one digest ran the same product code)."""
    digest = hashlib.sha256()
    for path in sorted(p for folder in ("model", "pipeline") for p in (ROOT / folder).rglob("*.py")):
        digest.update(str(path.relative_to(ROOT)).encode() + b"\0" + path.read_bytes())
    try:
        commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True,
                                check=True).stdout.strip()
        status = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--", "model", "pipeline"],
                                capture_output=True, text=True, check=True).stdout.splitlines()
    except (OSError, subprocess.CalledProcessError):
        return {"root": str(ROOT), "commit": None, "sources_sha256": digest.hexdigest()[:16]}
    return {"root": str(ROOT), "commit": commit, "modified": [line[3:] for line in status],
            "sources_sha256": digest.hexdigest()[:16]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", default=DEFAULT_PRESETS,
                        help=f"comma list of pipeline/synth/rig.py presets (default {DEFAULT_PRESETS})")
    parser.add_argument("--rigs", type=int, default=6, help="rigs per preset (default 6)")
    parser.add_argument("--frames", type=int, default=10, help="frames per rig (default 10)")
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--seed", type=int, default=1000,
                        help="render seed (default 1000; held out: the tests and the tuning used 0-200)")
    parser.add_argument("--motion", choices=rig.MOTION_MODES, default="auto", help="rig mode's motion setting")
    parser.add_argument("--distortion", choices=("auto", *solver.DISTORTION_MODES),
                        help="rig mode's lens distortion, as pipeline calibrate --distortion (default: the product's, "
                             "auto)")
    parser.add_argument("--out", type=Path, help="folder of the renders, kept (default a temporary one, removed)")
    parser.add_argument("--skip-pycolmap", action="store_true", help="leave pycolmap out")
    parser.add_argument("--threads", type=int, default=1, help="threads of torch, OpenCV and pycolmap (default 1)")
    args = parser.parse_args(argv)
    presets = [p.strip() for p in args.presets.split(",") if p.strip()]
    unknown = [p for p in presets if p not in synth_rig.PRESETS]
    if unknown or args.rigs < 1 or args.frames < 1:
        parser.error(f"unknown preset(s) {unknown}; choose from {', '.join(synth_rig.PRESETS)}" if unknown
                     else "--rigs and --frames must be >= 1")
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    pycolmap, why_not = (None, "not run: --skip-pycolmap") if args.skip_pycolmap else pycolmap_status()
    code = code_state()
    made = args.out is None
    out = Path(tempfile.mkdtemp(prefix="stereocal-bench-rig-")) if made else args.out
    out.mkdir(parents=True, exist_ok=True)
    wall = time.perf_counter()
    rows = {p: {m: [] for m in METHODS} for p in presets}
    per_rig = []
    render_s = 0.0
    try:
        for preset in presets:
            for index in range(args.rigs):
                start = time.perf_counter()
                folder = render(out, preset, index, args.frames, args.width, args.height, args.seed)
                render_s += time.perf_counter() - start
                truth = json.loads((folder / "truth.json").read_text())
                got = {}
                try:
                    got["rig"], got["single"], kept = run_rig_mode(folder, args.motion, truth, args.distortion)
                except Exception as err:   # noqa: BLE001 - a crash of the product on one rig is its failure there
                    failed = {"failed": True, "reason": f"{type(err).__name__}: {err}", "seconds": 0.0}
                    got["rig"], got["single"], kept = dict(failed), dict(failed), {"kept": 0, "frames": None}
                if pycolmap is not None:
                    try:
                        got["pycolmap"] = run_pycolmap(pycolmap, folder, out / "colmap" / preset / folder.name,
                                                       truth, preset == "distorted", args.threads, args.seed + index)
                    except Exception as err:   # noqa: BLE001 - a crash of the anchor is its failure, not ours
                        got["pycolmap"] = {"failed": True, "reason": f"{type(err).__name__}: {err}", "seconds": 0.0}
                got["constant_width"] = constant_row(truth, float(truth["width"]))
                got["constant_prior"] = constant_row(truth, solver.generic_prior(truth["width"],
                                                                                 truth["height"])["fx"][0])
                for method, row in got.items():
                    rows[preset][method].append(row)
                per_rig.append({"preset": preset, "folder": folder.name, "fx_true": truth["rig"]["fx"],
                                "scene": truth["scene"]["kind"], "motion": truth["motion"], **kept,
                                **{m: got[m] for m in ("rig", "single", "pycolmap") if m in got}})
                log(f"{preset} {folder.name}: fx true {truth['rig']['fx']:.1f}; "
                    + "; ".join(f"{m} {r['fx']:.1f} ({r['fx_rel_pct']:+.1f} %, rot {r['rotation_deg']:.2f} deg, "
                                f"t {r['t_direction_deg']:.1f} deg, {r['seconds']:.1f} s)" if not r["failed"]
                                else f"{m} failed ({r.get('reason')})"
                                for m, r in got.items() if not m.startswith("constant")))
    finally:
        if made:
            shutil.rmtree(out, ignore_errors=True)
    summary = {p: {m: summarise(rows[p][m], args.frames) for m in METHODS if rows[p][m]} for p in presets}
    summary["all"] = {m: summarise([r for p in presets for r in rows[p][m]], args.frames)
                      for m in METHODS if any(rows[p][m] for p in presets)}
    result = {"presets": presets, "rigs_per_preset": args.rigs, "frames": args.frames,
              "size": [args.width, args.height], "seed": args.seed, "motion": args.motion,
              "distortion": solver.make_config(calibrate.rig_solver_config(calibrate.make_config({}),
                                                                           args.distortion))["distortion"],
              "threads": args.threads,
              "pycolmap": why_not or f"run: pycolmap {pycolmap.__version__}, extract_features (camera_mode SINGLE, "
                                     "SIMPLE_PINHOLE; SIMPLE_RADIAL for distorted), match_exhaustive, "
                                     "incremental_mapping (largest model)",
              "code": code, "render_seconds": render_s, "wall_seconds": time.perf_counter() - wall,
              "summary": summary, "rigs": per_rig}
    print(json.dumps(_clean(result), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
