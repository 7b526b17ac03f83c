"""How much of the images the rectified pair keeps (issue 24), printed as JSON. Run by hand, not as a test:

    .venv/bin/python bench/rectification.py [--rigs 100] [--seed 1000]

For --rigs held-out rigs (seeds --seed and up; the tests use 0-200) of each kind: the CVGL renderer's rigs
(pipeline/synth/cvgl.sample_episode: right camera pitched by up to 30 deg, ahead by up to 0.8 m; 640x640) and the
rig presets of pipeline synth rig (parallel, moving, narrow, distorted, general; 640x480, the right camera's own
focal length and lens where the preset draws them), the true calibration's rectification as `pipeline calibrate`
writes it (calibration.rectification): its kept share (Rectification.kept_share: the share of the left image
whose rectified pixel is inside the frame with the right view's content there), against cv2.stereoRectify's
(zero disparity, alpha -1) alone. Per kind: min, median, the share of rigs below 50 % (KEPT_WARN, warned about),
the rectified focal length over the original (focal_scale; below 50 % is warned about too), the share warned
about, and how often the refitted rectified camera was taken.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from model import camera  # noqa: E402
from pipeline import calibration as C  # noqa: E402
from pipeline.synth import cvgl, rig  # noqa: E402


def _calibration(fx, fy, px, py, t, pitch, yaw, roll, size, right=None, lens=None) -> C.Calibration:
    t = np.asarray(t, float)
    params = {"fx": fx, "fy": fy, "px": px, "py": py, "b": float(np.linalg.norm(t)), "d": 1.0, "tx": t[0],
              "ty": t[1], "tz": t[2], "pitch": pitch}
    return C.Calibration(params=params, sigma={p: 0.0 for p in params}, image_size=size, yaw=yaw, roll=roll,
                         distortion=lens, right_focal=right)


def cvgl_rig(seed: int, size: int = 640) -> C.Calibration:
    r = cvgl.sample_episode(np.random.default_rng(seed))
    K = cvgl.intrinsics(r["params"]["fov"], size)
    p = r["params"]
    t, pitch = camera.carla_to_world(camera.as_float64([[p["x"], p["y"], p["z"]]]), camera.as_float64([p["pitch"]]))
    return _calibration(K[0, 0], K[1, 1], K[0, 2], K[1, 2], t[0].numpy(), float(pitch[0]), 0.0, 0.0, (size, size))


def preset_rig(preset: str, seed: int, width: int = 640) -> C.Calibration:
    r = rig.sample_rig(np.random.default_rng(seed), preset, width)
    left, right = r["left"], r["right"]
    own = right["fx"] != left["fx"] or right["fy"] != left["fy"]
    right_focal = {"fx": right["fx"], "fy": right["fy"], "sigma_fx": 0.0, "sigma_fy": 0.0,
                   "ratio": right["fx"] / left["fx"], "sigma_ratio": 0.0} if own else None
    lens = {eye: [float(c[k]) for k in ("k1", "k2")] + [0.0, 0.0, 0.0] for eye, c in (("left", left), ("right", right))}
    lens = lens if any(v for vs in lens.values() for v in vs) else None
    return _calibration(left["fx"], left["fy"], left["px"], left["py"], r["t"], r["pitch"], r["yaw"], r["roll"],
                        (r["width"], r["height"]), right_focal, lens)


def summary(cals: list) -> dict:
    kept, default, refitted, scale = [], [], [], []
    for cal in cals:
        rect = C.rectification(cal)
        kept.append(rect.kept_share())
        scale.append(rect.P1[0, 0] / rect.K[0, 0])
        refitted.append(rect.refitted)
        default.append(C.Rectification(rect.K, *C.stereo_rectify(rect.K, *C.stereo_extrinsics(cal), rect.size,
                                                                  rect.D1, rect.D2, rect.K2)[:5], rect.size,
                                       rect.D1, rect.D2, rect.K2).kept_share())
    stats = lambda v: {"min": round(float(np.min(v)), 3), "median": round(float(np.median(v)), 3),
                       "below_warn": round(float(np.mean(np.asarray(v) < C.KEPT_WARN)), 3)}
    return {"N": len(cals), "kept": stats(kept), "stereo_rectify_kept": stats(default), "focal_scale": stats(scale),
            "warned": round(float(np.mean((np.asarray(kept) < C.KEPT_WARN) | (np.asarray(scale) < C.KEPT_WARN))), 3),
            "refitted_share": round(float(np.mean(refitted)), 3)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rigs", type=int, default=100, help="rigs per kind (default 100)")
    parser.add_argument("--seed", type=int, default=1000, help="first seed (default 1000, held out)")
    args = parser.parse_args(argv)
    seeds = range(args.seed, args.seed + args.rigs)
    out = {"cvgl": summary([cvgl_rig(s) for s in seeds])}
    for preset in ("parallel", "moving", "narrow", "distorted", "general"):
        out[preset] = summary([preset_rig(preset, s) for s in seeds])
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
