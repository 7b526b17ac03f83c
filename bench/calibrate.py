"""Benchmark of pipeline calibrate on one core, printed as JSON. Run by hand, not as a test:

    .venv/bin/python bench/calibrate.py [--pairs 6] [--width 800 --height 600]

Renders Daimler-layout pairs at 800x600 (pipeline synth daimler), then times on one thread (torch and OpenCV):
SIFT extraction alone on both images (the bound: nothing that matches SIFT can be faster), matching plus the
solver (what a calibration costs), what a prior's fit adds (the dense flow rows and a second solve), and the whole
of calibrate_pair (without a prior) with every output file written.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from model import solver  # noqa: E402
from pipeline import calibrate, matching  # noqa: E402
from pipeline.synth.daimler import write_daimler  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=int, default=6, help="pairs rendered and timed (default 6)")
    parser.add_argument("--width", type=int, default=800)
    parser.add_argument("--height", type=int, default=600)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    work = Path(tempfile.mkdtemp(prefix="stereocal-bench-calibrate-"))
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
    print(json.dumps({"pairs": n, "size": [args.width, args.height], "threads": 1,
                      "sift_only_pairs_per_s": round(n / times["sift"], 2),
                      "match_and_solve_pairs_per_s": round(n / times["match_and_solve"], 2),
                      "dense_and_solve_pairs_per_s": round(n / times["dense_and_solve"], 2),
                      "calibrate_pair_with_outputs_pairs_per_s": round(n / times["calibrate_pair"], 2),
                      "seconds_per_pair": {k: round(v / n, 3) for k, v in times.items()}}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
