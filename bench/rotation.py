"""Pure rotations (issue 23): does the solver choose the rotation model, and how good are f and the angles? Printed
as JSON. Run by hand, not as a test:

    .venv/bin/python bench/rotation.py [--pairs 100] [--seed 3000] [--width 320 --height 240] [--threads 1]

Renders --pairs pairs (pipeline/synth's street renderer, supersample 2) whose two cameras share one centre (b = 0):
a horizontal field of view drawn in 60-120 deg, the second camera turned by 1-45 deg about a random axis (mostly
about the vertical: the yaw of a camera panned on a tripod, with pitch and roll up to a third of it). Render seeds
--seed and up (3000 and up: never used for tuning). Each pair goes through calibrate's matching and solver.solve
(the generic prior, calibrate's [solver] settings). Per pair and in all: the model chosen ("rotation" wanted: t is
unobservable), fx's relative error (%), the rotation error (deg: the angle of R_est R_true^T), whether |fx error|
<= 2 sigma, and the seconds. The share choosing the rotation model is the figure asked for (>= 95 %).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from model import camera, solver  # noqa: E402
from pipeline import calibrate, matching  # noqa: E402
from pipeline.synth import render  # noqa: E402
from pipeline.synth import scene as sc  # noqa: E402


def draw(rng: np.random.Generator, width: int) -> dict:
    """One pair's truth: f from a FoV in 60-120 deg, a rotation of 1-45 deg (yaw-dominant), the left camera's tilt."""
    fov = math.radians(rng.uniform(60.0, 120.0))
    f = width / (2.0 * math.tan(fov / 2.0))
    angle = math.radians(rng.uniform(1.0, 45.0))
    axis = np.array([rng.uniform(-1, 1) / 3.0, rng.uniform(-1, 1) / 3.0, 1.0])   # FLU: z up, yaw-dominant
    axis = axis / np.linalg.norm(axis) * (1 if rng.random() < 0.5 else -1)
    return {"f": f, "fov_deg": math.degrees(fov), "w": (axis * angle).tolist(), "angle_deg": math.degrees(angle),
            "tilt": rng.uniform(-0.05, 0.1), "town": str(rng.choice(["Town01", "Town02", "Town03"])),
            "scene_seed": int(rng.integers(0, 2 ** 31))}


def render_pair(truth: dict, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(left BGR, right BGR, R_true): R_true is OpenCV's x_right = R x_left of the right camera."""
    scene = sc.build_scene(truth["town"], truth["scene_seed"], x_range=(-20.0, 200.0))
    K = np.array([[truth["f"], 0, (width - 1) / 2], [0, truth["f"], (height - 1) / 2], [0, 0, 1.0]])
    c, s = math.cos(truth["tilt"]), math.sin(truth["tilt"])
    left_rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])           # world_from_flu: pitched down by tilt
    relative = camera.axis_angle_to_rotation(camera.as_float64([truth["w"]]))[0].numpy()   # right in left FLU
    centre = np.array([10.0, sc.rig_lateral(scene), 1.5])
    left, _ = render.render_view(scene, K, left_rot, centre, height, width, 2)
    right, _ = render.render_view(scene, K, left_rot @ relative, centre, height, width, 2)
    A = np.array(camera.FLU_TO_OPTICAL)
    R_true = A @ relative.T @ A.T                                        # optical: x_right = R x_left
    return cv2.cvtColor(left, cv2.COLOR_RGB2BGR), cv2.cvtColor(right, cv2.COLOR_RGB2BGR), R_true


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=int, default=100, help="pairs rendered and solved (default 100)")
    parser.add_argument("--seed", type=int, default=3000, help="first render seed (default 3000: held out)")
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--threads", type=int, default=1, help="threads of torch and OpenCV (default 1)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    config = calibrate.make_config({})
    rows = []
    for i in range(args.pairs):
        truth = draw(np.random.default_rng(args.seed + i), args.width)
        left, right, R_true = render_pair(truth, args.width, args.height)
        start = time.perf_counter()
        result = solver.solve(matching.match_pair(left, right, config["matching"]), None, None, config["solver"])
        seconds = time.perf_counter() - start
        cos = (np.trace(result.R @ R_true.T) - 1.0) / 2.0
        fx_err = 100.0 * (result.params["fx"] / truth["f"] - 1.0)
        rows.append({"seed": args.seed + i, "fov_deg": round(truth["fov_deg"], 1),
                     "angle_deg": round(truth["angle_deg"], 1), "model": result.model, "fx_rel_pct": round(fx_err, 2),
                     "rotation_error_deg": round(math.degrees(math.acos(min(1.0, max(-1.0, cos)))), 3),
                     "fx_within_2sigma": bool(abs(result.params["fx"] - truth["f"]) <= 2 * result.sigma["fx"]),
                     "flags": sorted(k for k, v in result.flags.items() if v), "seconds": round(seconds, 2)})
        print(f"pair {i}: fov {truth['fov_deg']:.0f} deg, turn {truth['angle_deg']:.1f} deg: {result.model}, "
              f"fx {fx_err:+.1f} %, rot {rows[-1]['rotation_error_deg']:.2f} deg", file=sys.stderr)
    fitted = [r for r in rows if r["model"] != "prior"]
    median = lambda key: float(np.median([abs(r[key]) for r in fitted])) if fitted else None
    out = {"pairs": len(rows), "size": [args.width, args.height], "seed": args.seed, "threads": args.threads,
           "share_rotation_model": sum(r["model"] == "rotation" for r in rows) / max(len(rows), 1),
           "share_general_model": sum(r["model"] == "general" for r in rows) / max(len(rows), 1),
           "share_no_fit": sum(r["model"] == "prior" for r in rows) / max(len(rows), 1),
           "fx_abs_rel_error_pct_median": median("fx_rel_pct"),
           "rotation_error_deg_median": median("rotation_error_deg"),
           "share_fx_within_2sigma": sum(r["fx_within_2sigma"] for r in fitted) / max(len(fitted), 1),
           "seconds_per_pair": round(float(np.mean([r["seconds"] for r in rows])), 3) if rows else None, "rows": rows}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
