"""`pipeline demo`: the whole path on a small synthetic set, every stage's output under --out.

stages:
  synth   OUT/raw/cvgl      render CVGL episodes (as `pipeline synth cvgl`)
  ingest  OUT/shards/cvgl   webdataset shards, parquet indexes, manifest.json, rejects.parquet
  train   OUT/runs/ugcl     metrics.jsonl/.csv, curves.png, best.pt, last.pt
  eval    OUT/eval          predictions.parquet and scores.md/.csv/.json on the held-out split
  review  OUT/review        review.rrd (rerun) and review.mcap (Foxglove) of 20 held-out samples
  calibrate OUT/calibrate   `pipeline calibrate --run` on [calibrate] pairs held-out pairs rendered at their full
                            size (the network's prior, geometry on the full images), printed beside the truth

The recipe is a TOML file of four tables; the default is manifests/demo.toml (built in as well, so the
demo runs from any folder). A --config recipe is merged over it key by key; unknown keys are errors.
  [synth]   episodes, frames, size, seed, towns, supersample, randomise (the options of `pipeline synth cvgl`)
  [ingest]  the ingest settings (size, shard_size, workers, seed, split, ...: `pipeline ingest cvgl`'s
            options with underscores)
  [train]   the training settings (model, backbone, fusion, loss, epochs, batch_size, lr, ...:
            `pipeline train`'s options with underscores)
  [calibrate] pairs, size, seed of the pairs `pipeline calibrate --run` is shown on
--episodes, --frames and --epochs override the recipe (a smoke run: --episodes 4 --frames 2 --epochs 1).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from model.config import merge_settings
from model.parameters import DISPLAY_UNITS, to_display
from pipeline import calibrate, evaluate, ingest, review, train
from pipeline.sources import cvgl as cvgl_source
from pipeline.cli import command_parser, out_folder, positive_int, report_error
from pipeline.progress import plural_count
from pipeline.recipe import merge_recipe
from pipeline.synth.cli import synth_cvgl

# The default recipe, equal to manifests/demo.toml; one comment per key there.
DEMO_DEFAULTS = {
    "synth": {"episodes": 1750, "frames": 1, "size": 48, "seed": 0, "towns": ["Town01", "Town02", "Town03"],
              "supersample": 2, "randomise": 0.5},
    "ingest": {"size": 48, "shard_size": 64, "workers": 2, "seed": 0, "split": {"train": 0.6, "val": 0.1, "test": 0.3}},
    "train": {"model": "ugcl", "backbone": "small", "fusion": "parallax", "loss": "ugcl-vp-wc-r",
              "weighting": "uncertainty", "epochs": 10, "batch_size": 32, "lr": 1e-3, "workers": 1, "seed": 0,
              "augment": True},
    "calibrate": {"pairs": 2, "size": 320, "seed": 1_000_000},
}
# the intervals of the [synth] and [calibrate] settings ([ingest] and [train]: their make_config's)
DEMO_LIMITS = {"synth": {"episodes": "[1, inf)", "frames": "[1, inf)", "size": "[8, 16384]", "seed": "[0, inf)",
                         "supersample": "[1, 8]", "randomise": "[0, 1]"},
               "calibrate": {"pairs": "[1, inf)", "size": "[64, 16384]", "seed": "[0, inf)"}}


def load_recipe(path: Path | None) -> dict:
    """The demo's recipe: DEMO_DEFAULTS, merged with the TOML at path (when given); errors name the file."""
    if path is None:
        return copy.deepcopy(DEMO_DEFAULTS)
    recipe = merge_recipe(DEMO_DEFAULTS, path, ("ingest", "train"))
    try:
        for section, limits in DEMO_LIMITS.items():
            merge_settings(DEMO_DEFAULTS[section], recipe[section], limits, f"[{section}]")
        ingest.make_config(recipe["ingest"])  # unknown ingest and train keys are errors too
        train.make_config({**recipe["train"], "shards": "-", "out": "-"})
    except (ValueError, ingest.IngestError, train.TrainError) as err:
        raise ValueError(f"{path}: {err}") from None
    return recipe


def build_parser() -> argparse.ArgumentParser:
    parser = command_parser("demo", __doc__)
    parser.add_argument("--out", type=out_folder, default=Path("demo-out"), help="output folder (default demo-out)")
    parser.add_argument("--config", type=Path, help="recipe TOML (default: manifests/demo.toml, built in)")
    parser.add_argument("--episodes", type=positive_int, help="override [synth] episodes")
    parser.add_argument("--frames", type=positive_int, help="override [synth] frames")
    parser.add_argument("--epochs", type=positive_int, help="override [train] epochs")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        recipe = load_recipe(args.config)
    except (OSError, ValueError) as err:
        return report_error("demo", err)
    for key in ("episodes", "frames"):
        if getattr(args, key) is not None:
            recipe["synth"][key] = getattr(args, key)
    if args.epochs is not None:
        recipe["train"]["epochs"] = args.epochs
    raw, shards, run = args.out / "raw" / "cvgl", args.out / "shards" / "cvgl", args.out / "runs" / "ugcl"
    start = time.time()
    s = recipe["synth"]
    synth_cvgl(raw, s["episodes"], s["frames"], s["size"], s["seed"], s["towns"], s["supersample"],
               recipe["ingest"].get("workers", 1), progress=not args.quiet, randomise=s["randomise"])
    t_synth = time.time() - start
    manifest = ingest.ingest("cvgl", raw, shards, ingest.make_config(recipe["ingest"]), progress=not args.quiet)
    t_ingest = time.time() - start - t_synth
    train.train(train.make_config({**recipe["train"], "shards": str(shards), "out": str(run),
                                   "overwrite": True}), progress=not args.quiet)   # the demo's own run folder
    t_train = time.time() - start - t_synth - t_ingest
    counts = manifest["counts"]
    print(f"\nstereocal demo ({time.time() - start:.0f} s)")
    print(f"  raw CVGL episodes   {raw}  ({plural_count(s['episodes'], 'episode')} x "
          f"{plural_count(s['frames'], 'frame')}, {t_synth:.1f} s)")
    print(f"  shards              {shards}  ({plural_count(counts['written'], 'sample')}, "
          f"{counts['rejected']} rejected, {t_ingest:.1f} s)")
    for split, info in manifest["splits"].items():
        print(f"    {split:<5} {plural_count(info['samples'], 'sample'):>12}, "
              f"{plural_count(info['episodes'], 'episode')}, {plural_count(len(info['shards']), 'shard')}, "
              f"index {shards / info['index']}")
    print(f"  manifest            {shards / 'manifest.json'}")
    print(f"  rejects             {shards / 'rejects.parquet'}")
    rows = train.read_metrics(run)
    last = rows[-1]
    print(f"  training run        {run}  ({plural_count(len(rows), 'epoch')} of {recipe['train']['loss']}, "
          f"{t_train:.0f} s; "
          f"metrics.csv, best.pt, last.pt)")
    prefix = "val" if any(k.startswith("val/") for k in last) else "train"
    errors = ", ".join(f"{p} {to_display(p, last[f'{prefix}/abs_err/{p}']):.3g} {DISPLAY_UNITS[p]}"
                       for p in ("fx", "b", "pitch"))
    print(f"    last epoch, MAE on the {prefix} split ({'selection' if prefix == 'val' else 'training data'}): "
          f"{errors}")
    # the test split is never seen by training or by the choice of best.pt: it is scored here only
    predictions = evaluate.predict(run, str(shards), args.out / "eval", "best", "test", progress=not args.quiet)
    result = evaluate.score(predictions)
    print(f"  evaluation          {args.out / 'eval'}  (predictions.parquet, scores.md, scores.csv)\n")
    print(result["markdown"])
    summary = review.review(predictions, str(shards), args.out / "review", limit=20, progress=not args.quiet)
    print(f"  review              {args.out / 'review'}  ({summary['samples']} test samples)")
    print(f"    rerun viewer:     rerun {args.out / 'review' / 'review.rrd'}")
    print(f"    Foxglove:         open {args.out / 'review' / 'review.mcap'} (app.foxglove.dev, Open local file)")
    return calibrate_held_out(recipe["calibrate"], run, args.out, not args.quiet)


def calibrate_held_out(settings: dict, run: Path, out: Path, progress: bool) -> int:
    """The product's main use: `pipeline calibrate --run RUN` on pairs rendered at their full size from seeds the
    training never saw, each result printed (calibrate's block), then beside its truth (params.txt)."""
    raw = out / "raw" / "calibrate"
    synth_cvgl(raw, settings["pairs"], 1, settings["size"], settings["seed"], progress=progress)
    pairs = calibrate.find_pairs([str(raw)])
    print(f"\n  calibrate           {out / 'calibrate'}  (pipeline calibrate --run {run} on {len(pairs)} held-out "
          f"pairs of {settings['size']} px)")
    summary = calibrate.calibrate(pairs, out / "calibrate", run, calibrate.make_config({}), progress=progress)
    print("    pair                       fx [px] truth / calibrated      pitch [deg] truth / calibrated   "
          "t direction error [deg]   b [m] truth / calibrated")
    for pair in pairs:
        folder = out / "calibrate" / (pair.name if len(pairs) > 1 else "")
        if not (folder / "calibration.json").exists():
            print(f"    {pair.name:<26} rejected (rejects.json)")
            continue
        cal = json.loads((folder / "calibration.json").read_text())["parameters"]
        truth = _truth(pair.left.parent / "params.txt", settings["size"])
        got = lambda name: cal[name]["value"]
        t_true = np.array([truth[n] for n in ("tx", "ty", "tz")])
        t_got = np.array([got(n) for n in ("tx", "ty", "tz")])
        angle = math.degrees(math.acos(np.clip(t_true @ t_got / np.linalg.norm(t_true) / np.linalg.norm(t_got), -1, 1)))
        print(f"    {pair.name[:26]:<26} {truth['fx']:>8.1f} / {got('fx'):.1f} +- {cal['fx']['sigma']:<8.1f}"
              f"{math.degrees(truth['pitch']):>10.2f} / {math.degrees(got('pitch')):.2f} +- "
              f"{math.degrees(cal['pitch']['sigma']):<8.2f}{angle:>10.2f}{'':>16}{truth['b']:.3f} / {got('b'):.3f} "
              f"+- {cal['b']['sigma']:.3f}")
    return 0 if summary["calibrated"] == len(pairs) else 1


def _truth(params_txt: Path, size: int) -> dict:
    """The true fx, pitch and t of a rendered CVGL pair (params.txt, the ingest's conversion), full size."""
    raw = cvgl_source.parse_params(params_txt)
    cams = cvgl_source.camera_parameters([raw], "episodes", cvgl_source.UNIT_SCALE["m"], "carla",
                                         np.array([[size, size]], np.float64), np.ones((1, 2)))
    return {k: float(v[0]) for k, v in cams.items()}


if __name__ == "__main__":
    sys.exit(main())
