"""Benchmark of pipeline calibrate on one core, printed as JSON. Run by hand, not as a test:

    .venv/bin/python bench/calibrate.py [--pairs 6] [--width 800 --height 600] [--threads 1]
                                        [--rig-frames 25] [--rig-sizes 640x480,800x600] [--rig-preset moving]
                                        [--no-pairs] [--no-rig]

Renders Daimler-layout pairs at 800x600 (pipeline synth daimler), then times on --threads threads (torch and
OpenCV; default 1): SIFT extraction alone on both images (the bound: nothing that matches SIFT can be faster),
matching plus the solver (what a calibration costs), what a prior's fit adds (the dense flow rows and a second
solve), and the whole of calibrate_pair (without a prior) with every output file written.

Rig mode (unless --no-rig): one rendered rig (pipeline synth rig, --rig-preset, default moving, render seed 1000,
supersample 1) of --rig-frames frames (default 25) at each of --rig-sizes, timed through calibrate.calibrate_rig
(`pipeline calibrate --rig`'s whole path, every file written, default settings: distortion auto, motion auto):
seconds in all and per frame, and the split over its stages (match_frames: reading and matching the frames;
motion_pairs: matching each camera's consecutive frames; focal_from_motion; the stereo solves, counted from
solver.solve; other: the rest, the union's robust refit, the frames' agreement and the files) by wrapping those
functions. The single pair on the same rig's first frame (calibrate_pair) is timed
too. "goals" sets the figures against their targets: one pair at 800x600 within 1.5 s on one core (calibrate_pair
on the Daimler pairs), 25 frames at 640x480 within 60 s on two cores (run it with --threads 2 for that one).
"""

from __future__ import annotations

import argparse
import functools
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from model import solver  # noqa: E402
from pipeline import calibrate, matching, rig  # noqa: E402
from pipeline.synth import rig as synth_rig  # noqa: E402
from pipeline.synth.daimler import write_daimler  # noqa: E402

STAGES = ((rig, "match_frames"), (rig, "motion_pairs"), (solver, "focal_from_motion"), (solver, "solve"))


def _timed(stages: dict):
    """Wrap STAGES' functions so that their wall time adds up in stages[name] (the rig's split); returns undo."""
    originals = []
    for module, name in STAGES:
        original = getattr(module, name)

        @functools.wraps(original)
        def wrapper(*a, _original=original, _name=name, **k):
            start = time.perf_counter()
            try:
                return _original(*a, **k)
            finally:
                stages[_name] = stages.get(_name, 0.0) + time.perf_counter() - start
                stages[f"{_name}_calls"] = stages.get(f"{_name}_calls", 0) + 1
        originals.append((module, name, original))
        setattr(module, name, wrapper)

    def undo():
        for module, name, original in originals:
            setattr(module, name, original)
    return undo


def time_rig(work: Path, preset: str, frames: int, width: int, height: int) -> dict:
    """Rig mode's seconds on one rendered rig (calibrate_rig, files written), its split, and the single pair's."""
    start = time.perf_counter()
    folder = synth_rig.write_rig(work / f"rig_{width}x{height}", 0, preset, frames, width, height, 1000,
                                 supersample=1)
    render_s = time.perf_counter() - start
    config = calibrate.make_config({})
    found = rig.find_frames(folder)
    stages: dict = {}
    undo = _timed(stages)
    try:
        start = time.perf_counter()
        summary = calibrate.calibrate_rig(found, work / f"out_rig_{width}x{height}", None, config, progress=False)
        seconds = time.perf_counter() - start
    finally:
        undo()
    out = work / f"out_rig_{width}x{height}"
    report = json.loads((out / "rig.json").read_text()) if summary["calibrated"] else {}
    calibration = json.loads((out / "calibration.json").read_text()) if summary["calibrated"] else {}
    truth = json.loads((folder / "truth.json").read_text())
    fx = calibration["parameters"]["fx"]["value"] if calibration else None
    first = found[0]
    start = time.perf_counter()
    calibrate.calibrate_pair(calibrate.Pair("first", first.left, first.right), None, config,
                             work / f"out_pair_{width}x{height}")
    pair_s = time.perf_counter() - start
    return {"preset": preset, "size": [width, height], "frames": len(found), "calibrated": summary["calibrated"],
            "frames_fitted": summary["frames"], "motion_pairs": (report.get("motion") or {}).get("pairs", 0),
            "seconds": round(seconds, 2), "seconds_per_frame": round(seconds / len(found), 3),
            "stages_seconds": {**{k: round(v, 2) for k, v in stages.items() if not k.endswith("_calls")},
                               "other": round(seconds - sum(v for k, v in stages.items()
                                                            if not k.endswith("_calls")), 2)},
            "stages_calls": {k[:-6]: v for k, v in stages.items() if k.endswith("_calls")},
            "fx_rel_pct": round(100.0 * (fx / truth["rig"]["fx"] - 1.0), 2) if fx else None,
            "distortion_fitted": (calibration.get("distortion") or {}).get("fitted"),
            "single_pair_first_frame_seconds": round(pair_s, 3), "render_seconds": round(render_s, 1)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=int, default=6, help="pairs rendered and timed (default 6)")
    parser.add_argument("--width", type=int, default=800)
    parser.add_argument("--height", type=int, default=600)
    parser.add_argument("--threads", type=int, default=1, help="threads of torch and OpenCV (default 1)")
    parser.add_argument("--rig-frames", type=int, default=25, help="frames of the timed rig (default 25)")
    parser.add_argument("--rig-sizes", default="640x480,800x600", help="WxH list of the rig (default 640x480,800x600)")
    parser.add_argument("--rig-preset", default="moving", choices=sorted(synth_rig.PRESETS),
                        help="pipeline synth rig preset of the timed rig (default moving)")
    parser.add_argument("--no-pairs", action="store_true", help="leave the Daimler pairs out")
    parser.add_argument("--no-rig", action="store_true", help="leave rig mode out")
    args = parser.parse_args(argv)
    sizes = [tuple(int(v) for v in s.lower().split("x")) for s in args.rig_sizes.split(",") if s.strip()]
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    work = Path(tempfile.mkdtemp(prefix="stereocal-bench-calibrate-"))
    try:
        out = {"threads": args.threads}
        if not args.no_pairs:
            out.update(time_pairs(work, args))
        if not args.no_rig:
            out["rig"] = [time_rig(work, args.rig_preset, args.rig_frames, w, h) for w, h in sizes]
    finally:
        shutil.rmtree(work, ignore_errors=True)
    goals = {}
    if "seconds_per_pair" in out and (args.width, args.height) == (800, 600):
        goals["single_pair_800x600_s"] = {"measured": out["seconds_per_pair"]["calibrate_pair"], "goal": 1.5,
                                          "threads": args.threads}
    for r in out.get("rig", []):
        if tuple(r["size"]) == (640, 480):
            goals[f"rig_{r['frames']}_frames_640x480_s"] = {"measured": r["seconds"],
                                                              "goal": round(60.0 * r["frames"] / 25, 1),
                                                              "threads": args.threads}
    out["goals"] = goals
    print(json.dumps(out, indent=1))
    return 0


def time_pairs(work: Path, args) -> dict:
    """The Daimler pairs' figures."""
    write_daimler(work / "raw", args.pairs, seed=3, width=args.width, height=args.height)
    pairs = calibrate.find_pairs([str(work / "raw")])
    config = calibrate.make_config({})
    sift = cv2.SIFT_create(nfeatures=matching.DEFAULTS["max_features"],
                           contrastThreshold=matching.DEFAULTS["contrast_threshold"])
    times = {"sift": 0.0, "match_and_solve": 0.0, "dense_and_solve": 0.0, "calibrate_pair": 0.0}
    for pair in pairs:
        left, right = calibrate.read_image(pair.left), calibrate.read_image(pair.right)
        start = time.perf_counter()
        for image in (left, right):
            sift.detectAndCompute(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), None)
        times["sift"] += time.perf_counter() - start
        start = time.perf_counter()
        matches = matching.match_pair(left, right, config["matching"])
        solver.solve(matches, None, None, config["solver"])
        times["match_and_solve"] += time.perf_counter() - start
        start = time.perf_counter()   # what a prior's fit adds: the dense rows (derotated by the generic prior's K)
        prior = solver.generic_prior(args.width, args.height)
        dense = matching.densify(left, right, matches, config["matching"],
                                 solver.prior_rotation_homography(prior, args.width, args.height))
        solver.solve(dense, prior, None, config["solver"])
        times["dense_and_solve"] += time.perf_counter() - start
        start = time.perf_counter()
        calibrate.calibrate_pair(pair, None, config, work / "out" / pair.name)
        times["calibrate_pair"] += time.perf_counter() - start
    n = len(pairs)
    return {"pairs": n, "size": [args.width, args.height],
            "sift_only_pairs_per_s": round(n / times["sift"], 2),
            "match_and_solve_pairs_per_s": round(n / times["match_and_solve"], 2),
            "dense_and_solve_pairs_per_s": round(n / times["dense_and_solve"], 2),
            "calibrate_pair_with_outputs_pairs_per_s": round(n / times["calibrate_pair"], 2),
            "seconds_per_pair": {k: round(v / n, 3) for k, v in times.items()}}


if __name__ == "__main__":
    sys.exit(main())
