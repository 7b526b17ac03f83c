"""Benchmark of pipeline review, printed as JSON. Run by hand, not as a test:

    .venv/bin/python bench/review.py

Renders Daimler-layout frames (with disparity maps: every sample has a cloud), ingests them at 150 px, makes a
predictions file (ground truth perturbed), and writes each format alone at the default point budget:
samples/s and bytes per sample for .rrd and .mcap.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from pipeline import ingest, review  # noqa: E402
from pipeline.synth.daimler import write_daimler  # noqa: E402
from test_review import make_predictions  # noqa: E402  (the tests' predictions maker: GT perturbed)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=30, help="Daimler frames (default 30)")
    parser.add_argument("--budget", type=int, default=review.DEFAULT_BUDGET)
    args = parser.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="stereocal-bench-review-"))
    write_daimler(work / "raw", args.frames, seed=0, width=1024, height=512)
    ingest.ingest("daimler", work / "raw", work / "shards", ingest.make_config({}, "daimler"), progress=False)
    predictions = make_predictions(work / "shards", work / "predictions.parquet", "daimler-test.parquet")
    report = {"samples": args.frames, "budget": args.budget, "stored_size": 150}
    for fmt in ("rrd", "mcap"):
        start = time.perf_counter()
        summary = review.review(predictions, str(work / "shards"), work / fmt, rrd=fmt == "rrd", mcap=fmt == "mcap",
                                budget=args.budget)
        seconds = time.perf_counter() - start
        report[f"{fmt}_samples_per_s"] = round(summary["samples"] / seconds, 1)
        report[f"{fmt}_bytes_per_sample"] = round(summary["files"][f"review.{fmt}"] / summary["samples"])
        report["points_per_cloud"] = min(args.budget, 150 * 150)
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
