"""Does the network generalise beyond the scenes it was trained on? (issue 14). Prints JSON; run by hand.

One model per seed is trained on two town styles (Town01 downtown, Town02 avenue) with the demo's training
recipe, then scored, with the same weights (so the same budget), on:
- in-town: held-out rigs of the training towns (the ingest's test split);
- cross-town: the third town style (Town03 suburban), never seen in training;
- held-out style: the renderer's held-out style (Town10: textures, lighting, camera heights outside every
  training range), never seen in training; with the Pearson r of predicted and true fx;
- Middlebury Motorcycle (real, N = 1): fx in original pixels against 994.978 px.
Every row has the constant predictor (the training labels' mean) beside it. nMAE = MAE / mean |GT|.

  .venv/bin/python bench/generalisation.py --out /tmp/gen [--seeds 0,1,2] [--set sweep=false] [--randomise 0.5]

--set KEY=VALUE overrides a training setting (the value read as JSON when it parses: --set sweep=false).
Data are rendered once per --out and reused by later runs with other --set values (--runs names them).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from model.parameters import PARAMS, to_display
from pipeline import evaluate, ingest, sigma_eval, train
from pipeline.convert import write_motorcycle
from pipeline.demo import DEMO_DEFAULTS
from pipeline.synth.cli import synth_cvgl

MIDDLEBURY_FX = 994.978     # px at the original 741 px width (scikit-image's Motorcycle calibration)
REPORTED = ("fx", "fy", "pitch", "b", "d")
SETS = ("intown", "crosstown", "style")   # the rendered test sets (render's keys); Middlebury is scored apart


def render(out: Path, args) -> dict:
    """Raw sets and shards: in-town (Town01, Town02), cross-town (Town03), held-out style, Middlebury."""
    sets = {"intown": (["Town01", "Town02"], args.episodes, 0, {"train": 0.7, "val": 0.1, "test": 0.2}),
            "crosstown": (["Town03"], args.test_episodes, 1, {"test": 1.0}),
            "style": (["Town10"], args.test_episodes, 2, {"test": 1.0})}
    shards = {}
    for name, (towns, episodes, seed, split) in sets.items():
        raw, dst = out / "raw" / name, out / "shards" / name
        if not (dst / "manifest.json").exists():
            options = {"randomise": args.randomise} if name != "style" else {}
            synth_cvgl(raw, episodes, 1, args.size, seed, towns, 2, args.workers, progress=True, **options)
            ingest.ingest("cvgl", raw, dst, ingest.make_config({"size": args.size, "workers": args.workers,
                                                                "shard_size": 64, "split": split}), progress=True)
        shards[name] = dst
    dst = out / "shards" / "middlebury"
    if not (dst / "manifest.json").exists():
        write_motorcycle(out / "raw" / "middlebury")
        ingest.ingest("daimler", out / "raw" / "middlebury", dst, ingest.make_config({"size": args.size}, "daimler"),
                      progress=False)
    shards["middlebury"] = dst
    return shards


def scores(predictions: Path) -> dict:
    frame, meta = evaluate.read_predictions(predictions)
    s = evaluate.score_frame(frame, {p: v["mean"] for p, v in meta["label_stats_train"].items()})
    out = {"N": s["N"]}
    for who in ("model", "constant"):
        out[who] = {p: {"MAE": s[who]["MAE"][p], "nMAE": s[who]["nMAE"][p]} for p in REPORTED}
    for p in ("fx", "pitch"):   # σ: does its 68 % interval still hold 68 % off the training distribution?
        out[f"inside68_{p}"] = sigma_eval.coverage(frame[f"pred_{p}"] - frame[f"gt_{p}"], frame[f"sigma_{p}"], 0.68)
    out["by_pitch"] = by_pitch(frame)
    gt, pred = frame["gt_fx"].to_numpy(), frame["pred_fx"].to_numpy()
    out["pearson_fx"] = float(np.corrcoef(gt, pred)[0, 1]) if len(frame) > 2 and pred.std() > 0 else float("nan")
    out["pred_fx_std_over_gt_std"] = float(pred.std() / gt.std()) if gt.std() > 0 else float("nan")
    return out


PITCH_BINS_DEG = (0, 5, 10, 20, 40)   # |relative pitch| bins: f is unseen by the pair's rotation below about 5 deg


def by_pitch(frame) -> dict:
    """fx nMAE and θp MAE (deg) per |true θp| bin: where the errors are (a large relative pitch: less overlap)."""
    pitch = np.degrees(np.abs(frame["gt_pitch"].to_numpy()))
    out = {}
    for lo, hi in zip(PITCH_BINS_DEG[:-1], PITCH_BINS_DEG[1:]):
        rows = frame[(pitch >= lo) & (pitch < hi)]
        if len(rows):
            fx_nmae = (rows["pred_fx"] - rows["gt_fx"]).abs().sum() / rows["gt_fx"].abs().sum()
            pitch_mae = np.degrees((rows["pred_pitch"] - rows["gt_pitch"]).abs().mean())
            out[f"{lo}-{hi}"] = {"N": len(rows), "fx_nMAE": float(fx_nmae), "pitch_MAE_deg": float(pitch_mae)}
    return out


def middlebury_fx(predictions: Path) -> float:
    frame, _ = evaluate.read_predictions(predictions)
    # stored fx = original fx * sx (the ingest's stretch to the stored square), sx = size / 741
    return float(frame["pred_fx"].iloc[0] / frame["gt_fx"].iloc[0] * MIDDLEBURY_FX)


def run_seed(seed: int, shards: dict, out: Path, overrides: dict, epochs: int) -> dict:
    run = out / f"seed{seed}"
    if not (run / "best.pt").exists():
        config = {**DEMO_DEFAULTS["train"], "epochs": epochs, **overrides, "seed": seed,
                  "shards": str(shards["intown"]), "out": str(run)}
        start = time.time()
        train.train(train.make_config(config), progress=True)
        (run / "bench_train_s.txt").write_text(f"{time.time() - start:.1f}\n")
    result = {"train_s": float((run / "bench_train_s.txt").read_text())}
    for name in SETS:
        result[name] = scores(evaluate.predict(run, str(shards[name]), run / f"eval-{name}", progress=False))
    result["middlebury_fx_px"] = middlebury_fx(evaluate.predict(run, str(shards["middlebury"]),
                                                                run / "eval-middlebury", progress=False))
    return result


def summarise(results: list[dict]) -> dict:
    def mean(values):
        return float(np.mean(values)), float(np.std(values, ddof=1)) if len(values) > 1 else 0.0

    summary = {}
    for name in SETS:
        summary[name] = {"N": results[0][name]["N"], **{k: mean([r[name][k] for r in results])
                                                        for k in ("pearson_fx", "inside68_fx", "inside68_pitch")}}
        for who in ("model", "constant"):
            summary[name][who] = {p: {m: mean([r[name][who][p][m] for r in results]) for m in ("MAE", "nMAE")}
                                  for p in REPORTED}
    for name in SETS[1:]:
        summary[f"{name}_over_intown_nMAE"] = {
            p: float(np.mean([r[name]["model"][p]["nMAE"] / r["intown"]["model"][p]["nMAE"] for r in results]))
            for p in ("fx", "pitch")}
    summary["middlebury_fx_px"] = mean([r["middlebury_fx_px"] for r in results])
    summary["middlebury_fx_rel_err"] = float(np.mean([abs(r["middlebury_fx_px"] / MIDDLEBURY_FX - 1)
                                                      for r in results]))
    return summary


def markdown(summary: dict, seeds: list) -> str:
    head = ("| test set | N | predictor | " + " | ".join(f"{p} MAE | {p} nMAE" for p in REPORTED)
            + " | r(fx) | 68 % holds fx | 68 % holds θp |")
    lines = [f"Mean ± std over seeds {seeds}; fx, fy, d in px at the stored size, θp in degrees, b in m.", "",
             head, "|---|---|---|" + "---|---|" * len(REPORTED) + "---|---|---|"]
    for name in SETS:
        s = summary[name]
        for who in ("model", "constant"):
            cells = [f"{s[who][p]['MAE'][0]:.3g} ± {s[who][p]['MAE'][1]:.2g} | {s[who][p]['nMAE'][0]:.3f}"
                     for p in REPORTED]
            extra = " | ".join(f"{s[k][0]:.3f} ± {s[k][1]:.2g}" if who == "model" else "-"
                               for k in ("pearson_fx", "inside68_fx", "inside68_pitch"))
            lines.append(f"| {name} | {s['N']} | {who} | " + " | ".join(cells) + f" | {extra} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, help="folder for data and runs (reused)")
    parser.add_argument("--runs", default="runs", help="name of the runs folder under --out (default runs)")
    parser.add_argument("--seeds", default="0,1,2", help="training seeds (default 0,1,2)")
    parser.add_argument("--episodes", type=int, default=1500, help="in-town rigs (default 1500: 1050 train, the "
                                                                   "demo's training set size)")
    parser.add_argument("--test-episodes", type=int, default=300, help="cross-town and style rigs (default 300)")
    parser.add_argument("--size", type=int, default=48, help="px (default 48, the demo's)")
    parser.add_argument("--epochs", type=int, default=10, help="default 10, the demo's")
    parser.add_argument("--randomise", type=float, nargs="?", const=1.0, default=0.0, metavar="SHARE",
                        help="render this share of the in-town and cross-town episodes randomised (default 0; 1 "
                             "when given alone)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="training override")
    args = parser.parse_args(argv)
    overrides = {}
    for item in args.set:
        key, _, value = item.partition("=")
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key] = value
    seeds = [int(s) for s in args.seeds.split(",")]
    shards = render(args.out, args)
    runs = args.out / args.runs
    results = [run_seed(seed, shards, runs, overrides, args.epochs) for seed in seeds]
    summary = summarise(results)
    table = markdown(summary, seeds)
    (runs / "generalisation.md").write_text(table)
    print(table, file=sys.stderr)
    print(json.dumps({"seeds": seeds, "overrides": overrides, "randomise": args.randomise, "summary": summary,
                      "per_seed": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
