"""`pipeline experiment --config manifests/ablation-cpu.toml --out EXP`: the paper's comparison and ablation.

Renders and ingests one CVGL set (plus a cross-town split and Daimler-layout shards), trains every method with
every seed on the same shards and budget, evaluates each on the test split, and writes:
- table1.md/.csv: the paper's Table 1 layout, MAE mean ± std over seeds per parameter, with the constant row;
- ablation.md/.csv: Table 3 layout (Baseline, CPL, UGCL-VP, UGCL-VP-WC, UGCL-VP-WC-R) and a line saying on
  how many of the ten parameters UGCL-VP-WC-R is below Baseline and below CPL, and where the difference
  exceeds the seed spread;
- curves.png and ablation_curves.png: training curves (matplotlib);
- cross_town.md: trained on the other town styles, tested on one;
- daimler.md: forward passes on Daimler-layout shards (rendered rigs, the real Middlebury pair), with the
  extrinsic-semantics caveat;
- summary.json: wall time, the recipe, the commit.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from model.config import merge_settings
from model.parameters import DISPLAY_UNITS, HEADERS, PARAMS
from pipeline import evaluate, ingest, train
from pipeline.cli import command_parser, out_folder, report_error
from pipeline.convert import write_motorcycle
from pipeline.shards.writer import write_text_atomic
from pipeline.recipe import RecipeError, merge_recipe
from pipeline.synth.cli import synth_cvgl
from pipeline.synth.daimler import write_daimler
from viz.plots import plot_curves

# Methods of the paper's comparison: (model, loss).
METHODS = {"Baseline": ("ugcl", "baseline"), "CPL": ("ugcl", "cpl"), "UGCL-VP": ("ugcl", "ugcl-vp"),
           "UGCL-VP-WC": ("ugcl", "ugcl-vp-wc"), "UGCL-VP-WC-R": ("ugcl", "ugcl-vp-wc-r"),
           "DeepFocal": ("deepfocal", "baseline"), "DeepHomo": ("deephomo", "baseline")}
ABLATION = ("Baseline", "CPL", "UGCL-VP", "UGCL-VP-WC", "UGCL-VP-WC-R")

# Defaults of a recipe; one comment per key. Unknown keys are errors.
EXPERIMENT_DEFAULTS = {
    "data": {"episodes": 200,          # CVGL episodes (one rig each)
             "frames": 2,              # frames per episode
             "size": 64,               # px, rendered and stored
             "seed": 0,
             "towns": ["Town01", "Town02", "Town03"],
             "shard_size": 64,
             "workers": 2},            # synth and ingest processes
    "train": {"epochs": 10, "batch_size": 32, "lr": 1e-3, "workers": 1, "weighting": "uncertainty",
              "backbone": "small"},    # shared by every run (train.TRAIN_DEFAULTS keys)
    "experiment": {"methods": list(METHODS),
                   "seeds": [0, 1, 2],
                   "cross_town_test": "Town03",          # trained on the other towns, tested on this one
                   "cross_town_methods": ["Baseline", "UGCL-VP-WC-R"],
                   "daimler_frames": 3,                   # rendered Daimler rigs for the forward-pass table
                   "daimler_width": 1024, "daimler_height": 512,
                   "middlebury": True},                   # the real pair, forward pass only
}
# the intervals of the [data] and [experiment] settings ([train]: train.make_config's)
EXPERIMENT_LIMITS = {"data": {"episodes": "[1, inf)", "frames": "[1, inf)", "size": "[8, 16384]", "seed": "[0, inf)",
                              "shard_size": "[1, inf)", "workers": "[1, 256]"},
                     "experiment": {"seeds": "[0, inf)", "daimler_frames": "[0, inf)", "daimler_width": "[16, 16384]",
                                    "daimler_height": "[16, 16384]"}}


class ExperimentError(Exception):
    pass


def load_recipe(path: Path) -> dict:
    try:
        recipe = merge_recipe(EXPERIMENT_DEFAULTS, path, ("train",))
        for section, limits in EXPERIMENT_LIMITS.items():
            merge_settings(EXPERIMENT_DEFAULTS[section], recipe[section], limits, f"[{section}]")
    except RecipeError as err:
        raise ExperimentError(str(err)) from err
    except ValueError as err:   # a bad value: name the file (read_toml's own errors already do)
        raise ExperimentError(err if str(err).startswith(str(path)) else f"{path}: {err}") from None
    unknown = sorted(set(recipe["experiment"]["methods"]) - set(METHODS))
    if unknown:
        raise ExperimentError(f"{path}: unknown method(s) {unknown}; known: {list(METHODS)}")
    train.make_config({**recipe["train"], "shards": "-", "out": "-"})
    return recipe


def commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent).stdout.strip() or "unknown"
    except OSError:
        return "unknown"


def run_method(name: str, seed: int, shards: Path, out: Path, recipe: dict, progress: bool) -> dict:
    model, loss = METHODS[name]
    config = train.make_config({**recipe["train"], "model": model, "loss": loss, "seed": seed, "shards": str(shards),
                                "out": str(out), "overwrite": True})   # the experiment's own run folder
    train.train(config, progress=progress)
    predictions = evaluate.predict(out, str(shards), out / "eval", "best", "test", progress=progress)
    return {"scores": evaluate.score(predictions)["scores"], "metrics": train.read_metrics(out)}


def mean_std(values: list[float]) -> tuple[float, float]:
    a = np.array(values, np.float64)
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0


def _header() -> list[str]:
    return [f"{HEADERS.get(p, p)} ({DISPLAY_UNITS[p]})" for p in PARAMS]


def results_table(results: dict, constant: dict, names, n: int, title: str) -> tuple[str, str]:
    """Markdown and CSV: MAE mean ± std over seeds per method, and the constant predictor."""
    lines = [title, "", f"MAE on the test split, N = {n} samples per run, mean ± std over seeds "
                        "(θp in degrees); constant = training-split mean.", "",
             "| method | seeds | " + " | ".join(_header()) + " |", "|---|---|" + "---|" * len(PARAMS)]
    csv = ["method,seeds," + ",".join(f"{h} mean,{h} std" for h in _header())]
    for name in names:
        runs = results[name]
        stats = [mean_std([r["scores"]["model"]["MAE"][p] for r in runs]) for p in PARAMS]
        lines.append(f"| {name} | {len(runs)} | " + " | ".join(f"{m:.4g} ± {s:.2g}" for m, s in stats) + " |")
        csv.append(f"{name},{len(runs)}," + ",".join(f"{m!r},{s!r}" for m, s in stats))
    lines.append("| constant (train mean) | - | " + " | ".join(f"{constant[p]:.4g}" for p in PARAMS) + " |")
    csv.append("constant,0," + ",".join(f"{constant[p]!r},0.0" for p in PARAMS))
    return "\n".join(lines) + "\n", "\n".join(csv) + "\n"


def comparison_line(results: dict) -> str:
    if not all(k in results for k in ("UGCL-VP-WC-R", "Baseline", "CPL")):
        return "UGCL-VP-WC-R, Baseline or CPL not in this experiment: no comparison line."
    parts = []
    for other in ("Baseline", "CPL"):
        below, beyond = 0, 0
        for p in PARAMS:
            m1, s1 = mean_std([r["scores"]["model"]["MAE"][p] for r in results["UGCL-VP-WC-R"]])
            m2, s2 = mean_std([r["scores"]["model"]["MAE"][p] for r in results[other]])
            if m1 < m2:
                below += 1
                beyond += int(m2 - m1 > max(s1, s2))
        parts.append(f"below {other} on {below} of 10 parameters (by more than the seed spread, the larger std "
                     f"of the two, on {beyond})")
    return "UGCL-VP-WC-R is " + "; ".join(parts) + "."


def scores_table(rows: list[tuple[str, dict, str]], title: str) -> str:
    lines = [title, ""]
    for label, scores, caveat in rows:
        lines.append(f"{label}: N = {scores['N']}" + (f". Caveat: {caveat}" if caveat else ""))
    lines += ["", "| evaluation | predictor | " + " | ".join(_header()) + " |", "|---|---|" + "---|" * len(PARAMS)]
    for label, scores, _ in rows:
        for who in ("model", "constant"):
            name = who if who == "model" else f"constant ({scores.get('constant_source', 'train mean')})"
            lines.append(f"| {label} | {name} | " + " | ".join(f"{scores[who]['MAE'][p]:.4g}" for p in PARAMS) + " |")
    return "\n".join(lines) + "\n"


def experiment(recipe: dict, out: Path, progress: bool = True) -> dict:
    start = time.time()
    d, e = recipe["data"], recipe["experiment"]
    raw, shards, xtown = out / "raw" / "cvgl", out / "shards" / "cvgl", out / "shards" / "cvgl-crosstown"
    synth_cvgl(raw, d["episodes"], d["frames"], d["size"], d["seed"], d["towns"], workers=d["workers"],
               progress=progress)
    base = {"size": d["size"], "shard_size": d["shard_size"], "workers": d["workers"]}
    manifest = ingest.ingest("cvgl", raw, shards, ingest.make_config(base), progress=progress)
    results = {}
    for name in e["methods"]:
        results[name] = [run_method(name, seed, shards, out / "runs" / name / f"seed{seed}", recipe, progress)
                         for seed in e["seeds"]]
    first = next(iter(results.values()))[0]["scores"]
    constant, n = first["constant"]["MAE"], first["N"]
    table1, table1_csv = results_table(results, constant, e["methods"], n,
                                       "# Table 1: comparison (CVGL-layout shards rendered by stereocal)")
    ablation_names = [m for m in ABLATION if m in results]
    ablation, ablation_csv = results_table(results, constant, ablation_names, n, "# Table 3: ablation")
    line = comparison_line(results)
    ablation += "\n" + line + "\n"
    write_text_atomic(out / "table1.md", table1)
    write_text_atomic(out / "table1.csv", table1_csv)
    write_text_atomic(out / "ablation.md", ablation)
    write_text_atomic(out / "ablation.csv", ablation_csv)
    plot_curves(results, e["methods"], out / "curves.png", "val/cam", "Training curves: every method")
    plot_curves(results, ablation_names, out / "ablation_curves.png", "val/cam", "Training curves: the ablation")
    # cross-town generalisation
    towns = sorted(set(d["towns"]))
    xrows = []
    if e["cross_town_test"] in towns and len(towns) > 1:
        ingest.ingest("cvgl", raw, xtown, ingest.make_config({**base, "test_towns": [e["cross_town_test"]]}),
                      progress=progress)
        for name in e["cross_town_methods"]:
            r = run_method(name, e["seeds"][0], xtown, out / "runs-crosstown" / name, recipe, progress)
            xrows.append((f"{name}, trained on {', '.join(t for t in towns if t != e['cross_town_test'])}, "
                          f"tested on {e['cross_town_test']}", r["scores"], ""))
    write_text_atomic(out / "cross_town.md", scores_table(xrows, "# Cross-town generalisation"))
    # forward passes on Daimler-layout shards
    drows = []
    model_name = "UGCL-VP-WC-R" if "UGCL-VP-WC-R" in results else e["methods"][0]
    model_run = out / "runs" / model_name / f"seed{e['seeds'][0]}"
    sources = []
    if e["daimler_frames"]:
        write_daimler(out / "raw" / "daimler", e["daimler_frames"], d["seed"], width=e["daimler_width"],
                      height=e["daimler_height"])
        sources.append(("rendered Daimler rigs", out / "raw" / "daimler"))
    if e["middlebury"]:
        write_motorcycle(out / "raw" / "middlebury")
        sources.append(("Middlebury Motorcycle (real)", out / "raw" / "middlebury"))
    for label, root in sources:
        dshards = out / "shards" / root.name
        ingest.ingest("daimler", root, dshards, ingest.make_config({"size": d["size"]}, "daimler"), progress=False)
        predictions = evaluate.predict(model_run, str(dshards), out / "eval-daimler" / root.name, "best", "test",
                                       progress=progress)
        scored = evaluate.score(predictions)
        _, meta = evaluate.read_predictions(predictions)
        drows.append((f"{model_name} on {label}", {**scored["scores"], "constant_source": meta["constant_source"]},
                      meta["caveat"]))
    write_text_atomic(out / "daimler.md", scores_table(drows, "# Forward pass on Daimler-layout shards"))
    summary = {"wall_s": round(time.time() - start, 1), "commit": commit(), "recipe": recipe,
               "test_samples": n, "train_samples": manifest["splits"]["train"]["samples"], "comparison": line,
               "files": ["table1.md", "table1.csv", "ablation.md", "ablation.csv", "curves.png",
                         "ablation_curves.png", "cross_town.md", "daimler.md"]}
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=1))
    return summary


def build_parser() -> argparse.ArgumentParser:
    parser = command_parser("experiment", __doc__)
    parser.add_argument("--config", type=Path, required=True, help="recipe TOML (manifests/ablation-cpu.toml)")
    parser.add_argument("--out", type=out_folder, required=True, help="output folder")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        recipe = load_recipe(args.config)
        summary = experiment(recipe, args.out, progress=not args.quiet)
    except (ExperimentError, train.TrainError, evaluate.EvalError, ingest.IngestError, OSError) as err:
        return report_error("experiment", err)
    for name in ("table1.md", "ablation.md", "cross_town.md", "daimler.md"):
        print((args.out / name).read_text())
    print(f"wall time {summary['wall_s']} s, commit {summary['commit']}; figures: {args.out / 'curves.png'}, "
          f"{args.out / 'ablation_curves.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
