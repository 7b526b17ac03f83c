"""`pipeline eval`: predict to a file, then score from that file (the paper's per-parameter tables, honestly).

predict: EVAL/predictions.parquet, one row per sample of the split: key, split, every ground-truth and
predicted parameter in physical units (gt_<p>, pred_<p>), the predicted standard deviation of each
(sigma_<p>, same units; model/uncertainty.py), and the proxies (X, Y, Z of the reference pixel, vanishing
points, world-origin image) from both. The file's metadata names the checkpoint (path, sha256,
epoch), the run and the shard manifest (sha256).

score (also alone: `pipeline eval --score EVAL/predictions.parquet`): per-parameter MAE, median absolute
error and normalised MAE (MAE / mean |GT|, labelled so), divided by the true count N of scored samples, in
physical units (θp in degrees), in the paper's column order, with a constant-predictor row (the training
split's mean, from the manifest) in every table. Refuses predictions made with another checkpoint than the
one now in the run. The published notebooks divided the test error sum by the training-set size and the
Daimler fx error by 10; these tables do neither. Then the σ calibration (pipeline/sigma_eval.py): the fraction
of errors inside the 68 % and 95 % intervals, AUSE, and the sparsification plot (EVAL/sparsification.png).
"""

from __future__ import annotations

import argparse
import io
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from model.losses import projection_proxies, reference_points
from model.network import (ARCHITECTURE_KEYS, LEGACY_ARCHITECTURE, CheckpointError, build_model, load_weights,
                           read_checkpoint)
from model.parameters import DISPLAY_UNITS, HEADERS, PARAMS, UNITS, to_display
from pipeline.cli import command_parser, non_negative_int, out_folder, positive_int, report_error
from pipeline.loader import ShardError, make_loader, resolve_shards
from pipeline.locks import LockError, out_lock
from pipeline.progress import plural_count, progress_bar
from pipeline.shards.schema import DERIVED
from pipeline.shards.writer import sha256_file, write_atomic, write_json_atomic
from pipeline.sigma_eval import format_sigma_tables, sigma_scores
from pipeline.train import TrainError, to_device
from pipeline.verify import check_shards
from viz.plots import plot_sparsification

META_KEY = b"stereocal"


class EvalError(Exception):
    """Predictions or scores that cannot be trusted: reported and exit code 2."""


def _proxies(params: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    X = reference_points(params, uv)
    V, W = projection_proxies(params)
    return torch.cat([X, V[:, :, 0], V[:, :, 1], V[:, :, 2], W], -1)   # (B, 15) in DERIVED order


def check_scorable(state: dict, shards, split: str, path: Path) -> None:
    """Refuse what would give wrong or optimistic numbers: shards of another image size than the model was
    trained on (K would be read at the wrong scale), and the split that chose the checkpoint."""
    check_image_size(state["trained_on"]["image_size"], shards, path)
    chosen = state["selection"]["split"]
    if chosen and chosen == split and state["manifest_sha256"] == shards.manifest_sha256:
        raise EvalError(f"{path}: this checkpoint was chosen on the {split!r} split of {shards.manifest_path} "
                        f"(best.pt and early stopping): scores there are optimistic; score another split (test)")


def check_image_size(trained: list, shards, source: Path) -> None:
    try:
        stored = shards.image_size
    except ShardError as err:
        raise EvalError(str(err)) from err
    if list(trained) != stored:
        raise EvalError(f"{source}: the model was trained on {trained[0]}x{trained[1]} images, "
                        f"{shards.manifest_path} holds {stored[0]}x{stored[1]} (field 'config.size'): its predictions "
                        f"would be at the wrong scale; ingest again with --size {trained[0]}")


def checkpoint_path(run: Path, ckpt: str) -> Path:
    return Path(ckpt) if ckpt not in ("best", "last") else run / f"{ckpt}.pt"


# what eval, review and calibrate read of a checkpoint (train.Run.checkpoint writes them)
CHECKPOINT_FIELDS = ("model", "config", "architecture", "epoch", "dataset", "manifest_sha256")


def load_model(run: Path, ckpt: str = "best") -> tuple:
    """(model in eval mode, checkpoint state) of a run's checkpoint; EvalError naming the file when unusable."""
    path = checkpoint_path(run, ckpt)
    try:
        state = read_checkpoint(path)
    except CheckpointError as err:
        raise EvalError(str(err)) from err
    if "trained_on" not in state or "selection" not in state:
        raise EvalError(f"{path}: checkpoint without 'trained_on' / 'selection' records (made by an older "
                        "stereocal); train it again")
    missing = [k for k in CHECKPOINT_FIELDS if k not in state]
    if missing:
        raise EvalError(f"{path}: not a stereocal checkpoint of this version: no field(s) {missing}")
    for name, inner in (("config", None), ("trained_on", "image_size"), ("selection", "split")):
        if not isinstance(state[name], dict) or (inner and inner not in state[name]):
            raise EvalError(f"{path}: field {name!r} of the checkpoint is damaged (" +
                            (f"no {inner!r})" if isinstance(state[name], dict) else "not a dict)"))
    config = state["config"]
    # the checkpoint holds every weight: the pretrained file it may have started from is not needed
    try:
        model = build_model({**LEGACY_ARCHITECTURE, **{k: config[k] for k in ARCHITECTURE_KEYS if k in config},
                             "weights": ""}, {p: {"mean": 0.0, "std": 1.0} for p in PARAMS})
    except (ValueError, TypeError, KeyError) as err:
        raise EvalError(f"{path}: field 'config' does not build a model ({err})") from err
    if model.architecture != {**LEGACY_ARCHITECTURE, **state["architecture"]}:
        raise EvalError(f"{path}: architecture {state['architecture']} does not rebuild ({model.architecture})")
    try:
        load_weights(model, state["model"], path)
    except CheckpointError as err:
        raise EvalError(str(err)) from err
    for name, value in model.state_dict().items():   # a diverged run's weights would predict NaN tables
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise EvalError(f"{path}: weight {name} is not finite (NaN or inf): the run diverged; train it again")
    return model.eval(), state


@torch.no_grad()
def predict(run: Path, shards_spec: str, out: Path, ckpt: str = "best", split: str = "test", batch_size: int = 64,
            workers: int = 0, progress: bool = True, verify: bool = False) -> Path:
    """Write out/predictions.parquet for one split; returns its path. The split's shards are checked against the
    manifest first (pipeline/verify.py; verify: their full sha256 too)."""
    model, state = load_model(run, ckpt)
    path, config = checkpoint_path(run, ckpt), state["config"]
    try:
        shards = resolve_shards(shards_spec)
    except ShardError as err:
        raise EvalError(str(err)) from err
    urls, total = shards.urls(split)
    if not urls:
        raise EvalError(f"{shards.manifest_path}: no {split!r} split (splits: {sorted(shards.splits)})")
    check_scorable(state, shards, split, path)
    try:
        check_shards(shards, [split], full=verify)
    except ShardError as err:
        raise EvalError(str(err)) from err
    caveat = ""
    if state["dataset"] != shards.dataset:
        caveat = (f"the model was trained on {state['dataset']!r} shards and is scored on {shards.dataset!r}: the "
                  f"extrinsics (b, tx, ty, tz, θp) mean different things there ({shards.manifest['extrinsic_semantics']}"
                  "); intrinsics and d are comparable, extrinsic errors are not")
        print(f"pipeline eval: caveat: {caveat}", file=sys.stderr)
    if shards.manifest.get("label_stats_split") == "train":
        try:
            constant_source, train_stats = "train mean", shards.label_stats
        except ShardError as err:
            raise EvalError(str(err)) from err
    else:   # shards without a train split (e.g. a Daimler test set): the labels the model was trained on
        constant_source = f"mean of the model's {state['dataset']} training labels"
        train_stats = {p: {"mean": float(model.scaler.mean[i])} for i, p in enumerate(PARAMS)}
    loader, _ = make_loader(urls, total, batch_size, workers, 0, 0, train=False)
    rows, skipped, errors = [], 0, []
    bar = progress_bar(total=total, desc=f"eval {split}", unit="sample", enabled=progress)
    with loader:   # the workers are joined on the way out, whatever ends the pass
        for batch in loader:
            bar.update(len(batch["keys"]) + batch["skipped"])
            skipped += batch["skipped"]
            errors += batch["errors"][:1]
            if batch["keys"]:
                rows += prediction_rows(model, batch, split)
    bar.close()
    if not rows:
        first = f"; the first: {errors[0]}" if errors else ""
        raise EvalError(f"{shards.manifest_path}: the {split!r} split gave no decodable sample ({skipped} corrupt "
                        f"and skipped{first})")
    if skipped:
        print(f"pipeline eval: {skipped} corrupt sample(s) of the {split!r} split skipped (named above; counted in "
              "the predictions' metadata)", file=sys.stderr)
    meta = {"checkpoint": str(path.resolve()), "checkpoint_sha256": sha256_file(path), "epoch": state["epoch"],
            "selection": state["selection"], "trained_image_size": state["trained_on"]["image_size"],
            "run": str(run.resolve()), "run_config": config, "architecture": state["architecture"],
            "trained_on": state["dataset"], "dataset": shards.dataset, "manifest": shards.manifest_name,
            "manifest_sha256": shards.manifest_sha256, "label_stats_train": train_stats,
            "constant_source": constant_source,
            "split": split, "skipped": skipped, "caveat": caveat}
    return write_predictions(out / "predictions.parquet", rows, meta)


def prediction_rows(model, batch: dict, split: str) -> list[dict]:
    """One predictions row per sample of a batch: ground truth, prediction, sigma and proxies of both."""
    b = to_device(batch, torch.device("cpu"), False)
    predicted = model.predict_with_sigma(b)
    pred, sigma = predicted["params"].double(), predicted["sigma"].double()
    gt = batch["params"].double()
    proxy_pred, proxy_gt = _proxies(pred, batch["uv"].double()), _proxies(gt, batch["uv"].double())
    rows = []
    for i, key in enumerate(batch["keys"]):
        row = {"key": key, "split": split}
        row.update({f"gt_{p}": float(gt[i, j]) for j, p in enumerate(PARAMS)})
        row.update({f"pred_{p}": float(pred[i, j]) for j, p in enumerate(PARAMS)})
        row.update({f"sigma_{p}": float(sigma[i, j]) for j, p in enumerate(PARAMS)})
        row.update({f"gt_{c}": float(proxy_gt[i, j]) for j, c in enumerate(DERIVED)})
        row.update({f"pred_{c}": float(proxy_pred[i, j]) for j, c in enumerate(DERIVED)})
        rows.append(row)
    return rows


def write_predictions(path: Path, rows: list[dict], meta: dict) -> Path:
    """Rows and their provenance (parquet schema metadata) in one file, atomically."""
    table = pa.Table.from_pylist(rows)
    # units in each field's metadata: the data stay in SI units (θp in radians), whatever the tables print
    fields = [f.with_metadata({"unit": UNITS.get(f.name.split("_", 1)[-1], "1")})
              if f.name.startswith(("gt_", "pred_", "sigma_")) else f for f in table.schema]
    table = table.cast(pa.schema(fields)).replace_schema_metadata({META_KEY: json.dumps(meta).encode()})
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    pq.write_table(table, buf)
    write_atomic(path, buf.getvalue())
    return path


# what score and review read of a predictions file's metadata (predict writes them)
META_FIELDS = ("checkpoint", "checkpoint_sha256", "epoch", "selection", "run_config", "architecture", "trained_on",
               "dataset", "manifest_sha256", "label_stats_train", "split", "caveat")


def read_predictions(path: Path) -> tuple[pd.DataFrame, dict]:
    """(rows, metadata) of a predictions file; EvalError naming the file when it is not one (missing, a folder,
    truncated, not parquet, without stereocal's metadata or columns)."""
    if not path.exists():
        raise EvalError(f"{path}: no predictions file")
    if not path.is_file():
        raise EvalError(f"{path}: not a predictions file (a folder)")
    try:
        table = pq.read_table(path)
    except (OSError, ValueError) as err:   # pyarrow: ArrowInvalid (a ValueError) for a truncated or foreign file
        raise EvalError(f"{path}: not a readable parquet file, truncated or of another kind "
                        f"({type(err).__name__}: {str(err).splitlines()[0][:200]})") from None
    meta = (table.schema.metadata or {}).get(META_KEY)
    if meta is None:
        raise EvalError(f"{path}: not a stereocal predictions file (no metadata)")
    try:
        meta = json.loads(meta)
    except (UnicodeDecodeError, ValueError) as err:
        raise EvalError(f"{path}: its stereocal metadata is not valid JSON ({err})") from None
    missing = [k for k in META_FIELDS if not isinstance(meta, dict) or k not in meta]
    columns = [f"{w}_{p}" for p in PARAMS for w in ("gt", "pred")] + ["key"]
    missing += [f"column {c}" for c in columns if c not in table.column_names]
    if missing:
        raise EvalError(f"{path}: not a predictions file of this stereocal: no {missing[:5]}")
    stats = meta["label_stats_train"]
    if not (isinstance(stats, dict) and all(isinstance(stats.get(p), dict) and "mean" in stats[p] for p in PARAMS)):
        raise EvalError(f"{path}: metadata field 'label_stats_train' lacks the mean of some of {list(PARAMS)}")
    return table.to_pandas(), meta


def score_frame(frame: pd.DataFrame, train_means: dict) -> dict:
    """Per-parameter MAE, median AE and MAE / mean |GT| of the model and of the constant predictor.

    Returns {"N": n, "model": {metric: {param: value}}, "constant": {...}} in physical units, θp in degrees.
    """
    n = len(frame)
    if n == 0:
        raise EvalError("no predictions to score")
    out = {"N": n, "model": {"MAE": {}, "MedAE": {}, "nMAE": {}}, "constant": {"MAE": {}, "MedAE": {}, "nMAE": {}}}
    for p in PARAMS:
        gt = to_display(p, frame[f"gt_{p}"].to_numpy(np.float64))
        for who, pred in (("model", to_display(p, frame[f"pred_{p}"].to_numpy(np.float64))),
                          ("constant", np.full(n, to_display(p, train_means[p])))):
            err = np.abs(pred - gt)
            mae = float(err.sum() / n)          # divided by the number of samples scored, nothing else
            out[who]["MAE"][p] = mae
            out[who]["MedAE"][p] = float(np.median(err))
            denom = float(np.abs(gt).mean())
            out[who]["nMAE"][p] = mae / denom if denom > 0 else float("nan")
    return out


def selection_text(selection: dict) -> str:
    if not selection["split"]:
        return "the last epoch (no selection split)"
    where = "the val split" if selection["split"] == "val" else "rigs held out of the train split"
    return (f"chosen on {where} ({plural_count(selection['samples'], 'sample')}, "
            f"{plural_count(selection['rigs'], 'rig')})")


def format_tables(scores: dict, meta: dict) -> tuple[str, str]:
    """(markdown, csv) in the paper's column order."""
    cols = [f"{HEADERS.get(p, p)} ({DISPLAY_UNITS[p]})" for p in PARAMS]
    lines = [f"Scores on the {meta['split']} split of {meta['dataset']}: N = {scores['N']} samples "
             f"(errors divided by N); checkpoint epoch {meta['epoch']} ({meta['checkpoint_sha256'][:12]}), "
             f"{selection_text(meta['selection'])}.",
             "MAE, MedAE: mean and median absolute error in the units shown (θp in degrees); "
             "nMAE: normalised MAE = MAE / mean |GT| (unitless).", ""]
    if meta.get("caveat"):
        lines += [f"**Caveat:** {meta['caveat']}.", ""]
    lines.append("| predictor | metric | " + " | ".join(cols) + " |")
    lines.append("|---|---|" + "---|" * len(cols))
    csv_lines = ["predictor,metric,N," + ",".join(cols)]
    for who, label in (("model", meta["architecture"]["model"] + " / " + meta["run_config"]["loss"]),
                       ("constant", f"constant ({meta.get('constant_source', 'train mean')})")):
        for metric in ("MAE", "MedAE", "nMAE"):
            values = [scores[who][metric][p] for p in PARAMS]
            lines.append(f"| {label} | {metric} | " + " | ".join(f"{v:.4g}" for v in values) + " |")
            csv_lines.append(f"{label},{metric},{scores['N']}," + ",".join(repr(v) for v in values))
    return "\n".join(lines) + "\n", "\n".join(csv_lines) + "\n"


def score(predictions: Path, out: Path | None = None, check_checkpoint: bool = True) -> dict:
    """Score a predictions file; writes scores.md, scores.csv, scores.json and run_config.json beside it, and
    with sigma_<p> columns sigma.csv and sparsification.png."""
    frame, meta = read_predictions(predictions)
    out = out or predictions.parent
    ckpt = Path(meta["checkpoint"])
    if check_checkpoint and ckpt.exists() and sha256_file(ckpt) != meta["checkpoint_sha256"]:
        raise EvalError(f"{predictions}: stale predictions: made with checkpoint {meta['checkpoint_sha256'][:12]}, "
                        f"but {ckpt} is now {sha256_file(ckpt)[:12]}; predict again")
    train_means = {p: meta["label_stats_train"][p]["mean"] for p in PARAMS}
    scores = score_frame(frame, train_means)
    markdown, csv_text = format_tables(scores, meta)
    sigma = sigma_scores(frame)
    sigma_md, sigma_csv = format_sigma_tables(sigma)
    markdown += "\n" + sigma_md
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "scores.md", markdown.encode())
    write_atomic(out / "scores.csv", csv_text.encode())
    if sigma is not None:
        write_atomic(out / "sigma.csv", sigma_csv.encode())
        plot_sparsification(sigma, out / "sparsification.png", f"Sparsification on the {meta['split']} split of "
                            f"{meta['dataset']}, N = {sigma['N']} samples")
    write_json_atomic(out / "scores.json", {**scores, "sigma": sigma, "units": DISPLAY_UNITS, "split": meta["split"], "dataset": meta["dataset"],
                                            "trained_on": meta["trained_on"], "caveat": meta["caveat"],
                                            "checkpoint": meta["checkpoint"], "checkpoint_sha256":
                                                meta["checkpoint_sha256"], "manifest_sha256": meta["manifest_sha256"],
                                            "predictions_sha256": sha256_file(predictions)})
    write_json_atomic(out / "run_config.json", meta["run_config"])
    return {"scores": scores, "sigma": sigma, "markdown": markdown}


# --- pipeline calibrate's results (calibrations.parquet): network, geometry and hybrid on the same pairs -------

def _direction_error_deg(frame: pd.DataFrame) -> np.ndarray:
    """Angle (deg) between the predicted and the true t of each row."""
    t = frame[[f"pred_{c}" for c in ("tx", "ty", "tz")]].to_numpy(np.float64)
    g = frame[[f"gt_{c}" for c in ("tx", "ty", "tz")]].to_numpy(np.float64)
    cos = (t * g).sum(1) / (np.linalg.norm(t, axis=1) * np.linalg.norm(g, axis=1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def calibration_scores(frame: pd.DataFrame) -> pd.DataFrame:
    """One row per method over the pairs every method answered (same N): raw errors in physical units, the
    fraction of errors inside the 1-sigma (68 %) interval, and the pairs without a geometric fit."""
    common = set.intersection(*(set(g.key) for _, g in frame.groupby("method")))
    fitted = frame[frame.method != "network"]   # the flag is the pair's (its matches'), whichever method solved it
    plane = (fitted.groupby("key").flag_plane_dominant.any() if "flag_plane_dominant" in fitted
             else pd.Series(dtype=bool))
    rows = []
    for method, g in frame[frame.key.isin(common)].groupby("method", sort=False):
        fx_rel = (g.pred_fx - g.gt_fx).abs() / g.gt_fx * 100
        pitch = to_display("pitch", (g.pred_pitch - g.gt_pitch).abs())
        direction = _direction_error_deg(g)
        on_plane = g.key.map(plane).fillna(False).astype(bool).to_numpy()
        inside = {p: float(((g[f"pred_{p}"] - g[f"gt_{p}"]).abs() <= g[f"sigma_{p}"]).mean())
                  for p in ("fx", "pitch", "b")}
        rows.append({"method": method, "N": len(g), "fx rel. error mean %": fx_rel.mean(),
                     "fx rel. error median %": fx_rel.median(),
                     "fx nMAE %": float((g.pred_fx - g.gt_fx).abs().mean() / g.gt_fx.abs().mean() * 100),
                     "r(fx)": float(np.corrcoef(g.gt_fx, g.pred_fx)[0, 1])   # does fx follow the truth at all
                     if len(g) > 2 and g.pred_fx.std() > 0 and g.gt_fx.std() > 0 else float("nan"),
                     "θp MAE deg": pitch.mean(),
                     "θp median deg": pitch.median(), "t-direction mean deg": direction.mean(),
                     "t-direction median deg": float(np.median(direction)),
                     "t-direction > 10 deg %": float((direction > 10).mean() * 100),
                     "plane-dominant pairs %": float(on_plane.mean() * 100),
                     "t-direction > 10 deg % of the others": float((direction[~on_plane] > 10).mean() * 100)
                     if (~on_plane).any() else float("nan"),
                     "d nMAE %": float((g.pred_d - g.gt_d).abs().mean() / g.gt_d.abs().mean() * 100),   # MAE / mean |GT|
                     "b MAE m": float((g.pred_b - g.gt_b).abs().mean()),
                     "68 % holds fx": inside["fx"], "68 % holds θp": inside["pitch"], "68 % holds b": inside["b"],
                     "no geometric fit": int((g.model == "prior").sum()) if method != "network" else 0})
    return pd.DataFrame(rows)


def score_calibrations(path: Path) -> str:
    """The markdown table of calibration_scores for a calibrations.parquet (needs its gt_ columns)."""
    try:
        frame = pd.read_parquet(path)
    except (OSError, ValueError) as err:
        raise EvalError(f"{path}: not a readable calibrations file ({err})") from err
    missing = [f"gt_{p}" for p in PARAMS if f"gt_{p}" not in frame]
    if missing:
        raise EvalError(f"{path}: no ground truth (columns {missing[:3]}...): calibrate --shards writes it")
    table = calibration_scores(frame)
    header = "| " + " | ".join(table.columns) + " |\n|" + "---|" * len(table.columns) + "\n"
    body = "".join("| " + " | ".join(f"{v:.3g}" if isinstance(v, float) else str(v) for v in r) + " |\n"
                   for r in table.itertuples(index=False))
    return f"Calibration of {path} (errors in original-image pixels; 68 %: |error| <= sigma)\n\n" + header + body


def build_parser() -> argparse.ArgumentParser:
    parser = command_parser("eval", __doc__)
    parser.add_argument("--run", type=Path, help="training run folder (with best.pt / last.pt)")
    parser.add_argument("--ckpt", default="best", help="best, last, or a checkpoint path (default best)")
    parser.add_argument("--shards", help="SHARDS folder, manifest.json or brace pattern")
    parser.add_argument("--split", default="test", help="split to evaluate (default test)")
    parser.add_argument("--out", type=out_folder, help="output folder (predictions.parquet, scores.*)")
    parser.add_argument("--score", type=Path, metavar="PREDICTIONS", help="only score this predictions file")
    parser.add_argument("--calibrations", type=Path, metavar="CALIBRATIONS",
                        help="score pipeline calibrate's calibrations.parquet (network, geometry, hybrid rows)")
    parser.add_argument("--batch-size", type=positive_int, default=64, help="samples per forward pass (default 64)")
    parser.add_argument("--workers", type=non_negative_int, default=0, help="DataLoader workers (default 0)")
    parser.add_argument("--verify", action="store_true",
                        help="check the full sha256 of the split's shards against the manifest before predicting "
                             "(sizes, first samples and counts are always checked)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.calibrations is not None:
            print(score_calibrations(args.calibrations))
            return 0
        if args.score is None and not (args.run and args.shards and args.out):
            raise EvalError("--run, --shards and --out are needed to predict (or --score PREDICTIONS)")
        with out_lock(args.out or args.score.parent, "eval"):   # one command at a time writes a folder
            predictions = args.score or predict(args.run, args.shards, args.out, args.ckpt, args.split,
                                                args.batch_size, args.workers, progress=not args.quiet,
                                                verify=args.verify)
            result = score(predictions, args.out)
    except (EvalError, TrainError, LockError) as err:
        return report_error("eval", err)
    print(result["markdown"])
    print(f"written: {predictions}, {(args.out or predictions.parent) / 'scores.md'}, scores.csv, scores.json"
          + (", sigma.csv, sparsification.png" if result["sigma"] is not None else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
