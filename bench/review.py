"""Benchmark of pipeline review, printed as JSON. Run by hand, not as a test:

    .venv/bin/python bench/review.py

Renders Daimler-layout frames or CVGL episodes (--dataset; both store a disparity map, so every sample has a
coloured cloud), ingests them at 150 px, trains a model for one batch and predicts with it (pipeline train and
pipeline eval: what review reads; the predictions' quality does not matter here), and writes each format alone at
the default point budget (every valid pixel): samples/s, bytes per sample and points per cloud.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline import evaluate, ingest, review, train  # noqa: E402
from pipeline.synth.cli import synth_cvgl  # noqa: E402
from pipeline.synth.daimler import write_daimler  # noqa: E402


def make_predictions(work: Path, dataset: str, split: str) -> Path:
    """Predictions of a model trained for one batch on a small set of its own (the last epoch: nothing selected)."""
    if dataset == "daimler":
        write_daimler(work / "train_raw", 4, seed=1, width=256, height=128, split="train")
    else:
        synth_cvgl(work / "train_raw", 4, 1, 150, seed=1, progress=False)
    ingest.ingest(dataset, work / "train_raw", work / "train_shards", ingest.make_config({}, dataset), progress=False)
    train.train(train.make_config({"shards": str(work / "train_shards"), "out": str(work / "run"), "epochs": 1,
                                   "max_batches": 1, "workers": 0, "val_split": ""}), progress=False)
    return evaluate.predict(work / "run", str(work / "shards"), work / "eval", ckpt="last", split=split,
                            progress=False)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", choices=("daimler", "cvgl"), default="daimler")
    parser.add_argument("--frames", type=int, default=30, help="Daimler frames or CVGL episodes (default 30)")
    parser.add_argument("--budget", type=int, default=review.DEFAULT_BUDGET, help="points per cloud (0: all)")
    args = parser.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="stereocal-bench-review-"))
    if args.dataset == "daimler":
        write_daimler(work / "raw", args.frames, seed=0, width=1024, height=512)
    else:
        synth_cvgl(work / "raw", args.frames, 1, 150, seed=0, progress=False)
    manifest = ingest.ingest(args.dataset, work / "raw", work / "shards", ingest.make_config({}, args.dataset),
                             progress=False)
    split = "test" if "test" in manifest["splits"] else next(iter(manifest["splits"]))
    predictions = make_predictions(work, args.dataset, split)
    report = {"dataset": args.dataset, "samples": manifest["splits"][split]["samples"], "budget": args.budget,
              "stored_size": 150}
    for fmt in ("rrd", "mcap"):
        start = time.perf_counter()
        summary = review.review(predictions, str(work / "shards"), work / fmt, rrd=fmt == "rrd", mcap=fmt == "mcap",
                                budget=args.budget)
        seconds = time.perf_counter() - start
        report[f"{fmt}_samples_per_s"] = round(summary["samples"] / seconds, 1)
        report[f"{fmt}_bytes_per_sample"] = round(summary["files"][f"review.{fmt}"] / summary["samples"])
        report["samples_without_cloud"] = summary["samples_without_cloud"]
    valid = pd.read_parquet(work / "shards" / f"{args.dataset}-{split}.parquet")["disparity_valid_pixels"]
    report["points_per_cloud"] = round(float(valid.clip(upper=args.budget or None).mean()))
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
