"""`pipeline train --shards ...`: stream the shards and train a calibration network.

One CPU, one GPU, or many under torchrun (DDP: gloo on the CPU, nccl on GPUs;
only rank 0 writes). Per epoch: metrics.jsonl and metrics.csv (every loss term,
every weight, per-parameter MAE in physical units), curves.png (their plot), last.pt,
and best.pt when the validation total improves, all written atomically. --resume continues
from last.pt with the optimiser, scheduler and RNG states.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import csv
import io
import json
import math
import os
import random
import sys
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from model.backbones import BACKBONES
from model.config import merge_settings, read_toml
from model.losses import LOSS_DEFAULTS, LOSS_LIMITS, LOSSES, WEIGHTINGS, build_loss
from model.network import (FUSIONS, MODEL_DEFAULTS, MODEL_LIMITS, MODELS, CheckpointError, build_model, load_weights,
                           read_checkpoint)
from model.parameters import PARAMS
from model.uncertainty import LEVELS, interval_scale
from pipeline.augment import augment_pair
from pipeline.cli import command_parser, out_folder, report_error, setting_type
from pipeline.loader import KeyFilter, ShardError, make_loader, resolve_shards
from pipeline.locks import out_lock
from pipeline.progress import plural_count, progress_bar
from pipeline.shards.writer import write_atomic, write_json_atomic
from pipeline.sources import hold_out
from pipeline.verify import check_shards
from viz.plots import plot_training_curves

# Training settings; one comment per key (model and loss keys: MODEL_DEFAULTS, LOSS_DEFAULTS). Unknown keys
# are errors.
TRAIN_DEFAULTS = {
    "shards": "",             # SHARDS folder, its manifest.json, or a brace pattern of shard files
    "out": "",                # run folder
    "epochs": 10,
    "batch_size": 32,
    "lr": 1e-3,               # Adam
    "weight_decay": 0.0,
    "scheduler": "cosine",    # cosine (over the epochs) or constant
    "seed": 0,
    "workers": 2,             # DataLoader worker processes per rank (decoding happens there)
    "shuffle_buffer": 256,    # samples in the shuffle buffer of each worker
    "early_stopping": 0,      # patience in epochs without a better validation total (the paper: 5); 0 = off
    "max_batches": 0,         # cap on training batches per epoch (benchmarks, smoke runs); 0 = the whole split
    "val_split": "auto",      # what selects best.pt and early stopping: auto = val if the shards have it, else
                              # carve; carve = val_fraction of the train rigs held out; "" = none (the last epoch).
                              # Never test: the test split is for scoring only
    "val_fraction": 0.1,      # carve: fraction of the train split's rigs (episodes) held out for selection
    "dataset": "",            # the dataset the model expects (e.g. cvgl); "" = whatever the manifest says
    "amp": True,              # on a GPU: bfloat16 autocast and channels_last
    "threads": 0,             # torch CPU threads per rank (0: torch's default)
    "record_keys": False,     # write the sample keys each rank trained on (keys.json; for checks)
    "resume": False,          # continue from out/last.pt
    "overwrite": False,       # start afresh in an out that holds a run (its best.pt, last.pt, metrics replaced);
                              # without it (or resume) such an out is refused
    "augment": False,         # photometric augmentation of the training pairs (pipeline/augment.py; geometry exact)
    "verify": False,          # full sha256 of every shard read before starting (the cheap size / first-key /
                              # count check against the manifest always runs: pipeline/verify.py)
}
SELECTIONS = ("auto", "val", "carve", "")
TRAIN_LIMITS = {"epochs": "[1, inf)", "batch_size": "[1, inf)", "lr": "(0, inf)", "weight_decay": "[0, inf)",
                "scheduler": ("cosine", "constant"), "seed": "[0, inf)", "workers": "[0, 256]",
                "shuffle_buffer": "[0, inf)", "early_stopping": "[0, inf)", "max_batches": "[0, inf)",
                "val_split": SELECTIONS, "val_fraction": "(0, 1)", "threads": "[0, 1024]"}
# the σ heads' NLL is left out of the choice of best.pt: the paper's method picks the same epoch with or without them
SELECTION_RULE = "lowest validation total, σ NLL excluded"


class TrainError(Exception):
    """A problem with a training run's input: reported and exit code 2."""


class AgreedError(TrainError):
    """A set-up error every rank raises together (agree): each reports it before any exits."""


def make_config(overrides: dict) -> dict:
    """The training settings: TRAIN_DEFAULTS, MODEL_DEFAULTS and LOSS_DEFAULTS updated by overrides, each value
    checked against its LIMITS (a TrainError names the key and the reason)."""
    if overrides.get("val_split") == "test":
        raise TrainError("val_split 'test': the checkpoint is never selected on the split it is scored on; use val, "
                         "carve (part of train) or '' (the last epoch)")
    config = json.loads(json.dumps(merge_settings({**TRAIN_DEFAULTS, **MODEL_DEFAULTS, **LOSS_DEFAULTS}, overrides,
                                                  {**TRAIN_LIMITS, **MODEL_LIMITS, **LOSS_LIMITS}, "training config",
                                                  TrainError)))
    if not config["shards"] or not config["out"]:
        raise TrainError("shards and out are required")
    return config


def _subset(config: dict, defaults: dict) -> dict:
    return {k: config[k] for k in defaults}


# --- distributed ------------------------------------------------------------------

def setup_distributed() -> tuple[int, int, torch.device]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if torch.cuda.is_available():
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    else:
        device = torch.device("cpu")
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return rank, world, device


def agree(error: str, world: int) -> None:
    """Raise TrainError on every rank when any rank reports an error (the first, with its rank)."""
    errors = [error]
    if world > 1:
        errors = [""] * world
        dist.all_gather_object(errors, error)
    failed = [(r, e) for r, e in enumerate(errors) if e]
    if failed:
        rank, message = failed[0]
        raise AgreedError(message if world == 1 else f"rank {rank}: {message}")


def all_sum(values: dict, device, world: int) -> dict:
    """Sum a dict of floats over the ranks."""
    if world == 1:
        return dict(values)
    names = sorted(values)
    t = torch.tensor([values[n] for n in names], dtype=torch.float64,
                     device=device if device.type == "cuda" else "cpu")
    dist.all_reduce(t)
    return dict(zip(names, t.tolist()))


# --- one module for DDP: network + loss (the loss has learnable weights) ------------

class TrainModule(torch.nn.Module):
    def __init__(self, model, loss):
        super().__init__()
        self.model, self.loss = model, loss

    def forward(self, batch, amp: bool = False):
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=amp):
            pred = self.model(batch)
        pred = {k: v.float() for k, v in pred.items()}
        return self.loss(pred, batch)


def to_device(batch: dict, device, channels_last: bool) -> dict:
    out = {}
    for k, v in batch.items():
        if not torch.is_tensor(v):
            out[k] = v
        elif k in ("left", "right"):
            x = v.to(device, non_blocking=True).float().div_(255.0)
            out[k] = x.contiguous(memory_format=torch.channels_last) if channels_last else x
        elif v.is_floating_point():
            out[k] = v.to(device, dtype=torch.float32, non_blocking=True)
        else:
            out[k] = v.to(device, non_blocking=True)
    return out


def accumulate(sums: dict, losses: dict, metrics: dict) -> int:
    n = 0
    for k, v in {**losses, **metrics}.items():
        sums[k] += float(v.detach().double().sum())
        n = v.shape[0]
    return n


# --- checkpoints --------------------------------------------------------------------

def rng_state() -> dict:
    np_state = np.random.get_state()
    return {"torch": torch.get_rng_state(), "python": random.getstate(),
            "numpy": {"keys": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                      "has_gauss": int(np_state[3]), "gauss": float(np_state[4])}}


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    random.setstate(state["python"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))


def save_checkpoint(path: Path, payload: dict) -> None:
    buf = io.BytesIO()
    torch.save(payload, buf)
    write_atomic(path, buf.getvalue())


def share_file(src: Path, dst: Path) -> None:
    """dst becomes the same bytes as src, atomically: a hard link (no second write), else a copy."""
    tmp = dst.with_name(dst.name + ".tmp")
    tmp.unlink(missing_ok=True)
    try:
        os.link(src, tmp)
    except OSError:
        write_atomic(tmp, src.read_bytes())
    os.replace(tmp, dst)


# what --resume reads of last.pt (Run.checkpoint writes them)
RESUME_FIELDS = ("model", "loss", "optimizer", "scheduler", "rng", "epoch", "best", "bad_epochs", "architecture",
                 "dataset", "selection")


def load_checkpoint(path: Path, required: tuple = ()) -> dict:
    """A checkpoint's dict with the `required` fields; TrainError naming the file when it is unusable."""
    if not path.exists():
        raise TrainError(f"{path}: no checkpoint to resume from")
    try:
        return read_checkpoint(path, required)
    except CheckpointError as err:
        raise TrainError(str(err)) from err


def check_compatible(ckpt: dict, architecture: dict, dataset: str, path: Path) -> None:
    if ckpt.get("architecture") != architecture:
        raise TrainError(f"{path}: checkpoint of another architecture {ckpt.get('architecture')}; this run builds "
                         f"{architecture}")
    if ckpt.get("dataset") != dataset:
        raise TrainError(f"{path}: checkpoint trained on {ckpt.get('dataset')!r} shards, these are {dataset!r} "
                         "(the extrinsics mean different things)")


# --- metrics files --------------------------------------------------------------------

def write_metrics(out: Path, rows: list[dict]) -> None:
    write_atomic(out / "metrics.jsonl", "".join(json.dumps(r, sort_keys=True) + "\n" for r in rows).encode())
    columns = ["epoch"] + sorted({k for r in rows for k in r} - {"epoch"})
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns)
    writer.writeheader()
    for r in rows:
        writer.writerow(r)
    write_atomic(out / "metrics.csv", buf.getvalue().encode())


def read_metrics(out: Path) -> list[dict]:
    path = out / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line] if path.exists() else []


# --- evaluation of one pass ----------------------------------------------------------------

@torch.no_grad()
def validation_loss(module: TrainModule, selection: Selection, config: dict, device, amp: bool,
             channels_last: bool) -> dict:
    module.eval()
    loader, _ = make_loader(selection.urls, 0, config["batch_size"], config["workers"], 0, config["seed"],
                            train=False, dense_points=config["dense_points"], keys=selection.keys)
    sums, count, skipped, errors = defaultdict(float), 0, 0, []
    with loader:
        for batch in loader:
            skipped += batch["skipped"]
            errors += batch["errors"][:1]
            if not batch["keys"]:
                continue
            losses, metrics = module(to_device(batch, device, channels_last), amp)
            count += accumulate(sums, losses, metrics)
    module.train()
    if count == 0:
        raise TrainError(nothing_decoded(f"the selection samples ({selection.split} split)", selection.urls,
                                         skipped, errors))
    return {"sums": sums, "count": count, "skipped": skipped}


def nothing_decoded(what: str, urls: list, skipped: int, errors: list) -> str:
    """The error of a pass that gave no usable sample: every one of them corrupt (or none there)."""
    where = f"{Path(urls[0]).parent}/{{{', '.join(Path(u).name for u in urls[:4])}{', ...' if len(urls) > 4 else ''}}}"
    first = f"; the first: {errors[0]}" if errors else ""
    return f"{where}: no sample of {what} could be used ({skipped} corrupt and skipped{first})"


# --- what selects the checkpoint ---------------------------------------------------------------

@dataclass
class Selection:
    """The data that chooses best.pt and early stopping, and the training data that remains."""
    split: str                 # "val", "train" (rigs carved out of it) or "" (none: best.pt is the last epoch)
    urls: list                 # shards the selection samples are read from
    samples: int
    rigs: int
    keys: KeyFilter            # which samples of `urls` are selection samples
    train_keys: KeyFilter      # which samples of the train shards are trained on
    train_total: int

    def describe(self) -> str:
        if not self.split:
            return "no selection split: best.pt is the last epoch"
        where = "the val split" if self.split == "val" else "rigs carved out of the train split"
        return (f"best.pt chosen on {where} ({plural_count(self.samples, 'sample')}, "
                f"{plural_count(self.rigs, 'rig')}), never on test")

    def record(self) -> dict:
        return {"split": self.split, "samples": self.samples, "rigs": self.rigs,
                "rule": SELECTION_RULE if self.split else "last epoch"}


def _split_rows(shards, split: str, urls: list[str]):
    """The index rows (key, town, episode) of the selected shards of a split."""
    try:
        rows = shards.index(split, ["key", "shard", "town", "episode"])
    except (OSError, ValueError, KeyError) as err:
        raise TrainError(f"{shards.index_path(split)}: unreadable {split} index ({err})") from err
    names = {Path(u).name for u in urls}
    return rows[rows.shard.isin(names)]


def select_split(shards, config: dict) -> Selection:
    """Resolve val_split: the val split, rigs carved out of train (by rig: a rig never sits on both sides), or none."""
    train_urls, train_total = shards.urls("train")
    mode = config["val_split"]
    if mode == "auto":
        mode = "val" if "val" in shards.splits else "carve"
    if mode == "val":
        urls, total = shards.urls("val")
        if not urls:
            raise TrainError(f"{shards.manifest_path}: val_split 'val' but no val split among {sorted(shards.splits)}")
        rigs = _split_rows(shards, "val", urls).groupby(["town", "episode"]).ngroups
        return Selection("val", urls, total, rigs, KeyFilter(), KeyFilter(), train_total)
    if mode == "carve":
        rows = _split_rows(shards, "train", train_urls)
        chosen = hold_out(sorted(set(zip(rows.town, rows.episode))), config["val_fraction"], config["seed"])
        if chosen:
            keys = frozenset(k for k, t, e in zip(rows.key, rows.town, rows.episode) if (t, e) in chosen)
            return Selection("train", train_urls, len(keys), len(chosen), KeyFilter(keep=keys),
                             KeyFilter(drop=keys), train_total - len(keys))
    return Selection("", [], 0, 0, KeyFilter(), KeyFilter(), train_total)


# --- the run ----------------------------------------------------------------------------------

@dataclass
class Run:
    """One training run's state, passed between its steps (set_up, resume, train_one_epoch, end_epoch)."""
    config: dict
    rank: int
    world: int
    device: torch.device
    out: Path
    shards: object              # loader.ShardSet
    trained_on: dict
    train_urls: list
    selection: Selection
    model: torch.nn.Module
    loss: torch.nn.Module
    module: TrainModule
    optimizer: torch.optim.Optimizer
    scheduler: object
    amp: bool
    start: int = 0               # epochs done before this process (resume)
    best: float = math.inf       # lowest validation total so far (SELECTION_RULE)
    bad_epochs: int = 0          # epochs since it last improved
    rows: list = field(default_factory=list)        # metrics rows, one per epoch
    seen_keys: list = field(default_factory=list)   # record_keys: the keys this rank trained on
    ddp: torch.nn.Module | None = None

    def checkpoint(self, epoch: int) -> dict:
        return {"model": self.model.state_dict(), "loss": self.loss.state_dict(),
                "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                "rng": rng_state(), "epoch": epoch, "best": self.best, "bad_epochs": self.bad_epochs,
                "config": self.config, "architecture": self.model.architecture, "dataset": self.shards.dataset,
                "manifest_sha256": self.shards.manifest_sha256, "trained_on": self.trained_on,
                "selection": self.selection.record()}


RUN_FILES = ("best.pt", "last.pt", "metrics.jsonl", "metrics.csv")   # what a finished run holds


def check_out(config: dict) -> None:
    """TrainError where `out` holds a run that this one would replace: resume it or say overwrite."""
    out = Path(config["out"])
    found = [name for name in RUN_FILES if (out / name).exists()]
    if found and not config["resume"] and not config["overwrite"]:
        raise TrainError(f"{out}: holds a run ({', '.join(found)}): give --resume to continue it, --overwrite to "
                         "replace it, or another --out")


def set_up(config: dict, rank: int, world: int, device) -> Run:
    """Shards, selection, model, loss and optimiser of a run (no file written)."""
    check_out(config)
    try:
        shards = resolve_shards(config["shards"])
        trained_on = shards.trained_on()
    except ShardError as err:
        raise TrainError(str(err)) from err
    if config["dataset"] and shards.dataset != config["dataset"]:
        raise TrainError(f"{shards.manifest_path}: shards of dataset {shards.dataset!r}, the model expects "
                         f"{config['dataset']!r}")
    train_urls, _ = shards.urls("train")
    if not train_urls:
        raise TrainError(f"{shards.manifest_path}: no train split among {sorted(shards.splits)}")
    selection = select_split(shards, config)
    check_shards(shards, ["train"] + (["val"] if selection.split == "val" else []), full=config["verify"])
    stats = shards.label_stats
    if rank == 0:
        print(f"pipeline train: {selection.describe()}", file=sys.stderr)
    torch.manual_seed(config["seed"])
    random.seed(config["seed"])
    np.random.seed(config["seed"])
    if config["derotate"] == "auto":
        # from the manifest's semantics: labels of the right camera relative to the left (CVGL) carry a relative
        # pitch that rotates one view against the other; labels of the left camera's pose (Daimler) come with a
        # rectified pair
        config = {**config, "derotate": shards.manifest.get("labelled_camera") == "right"}
    model = build_model(_subset(config, MODEL_DEFAULTS), stats)
    loss = build_loss(_subset(config, LOSS_DEFAULTS), model.scaler, stats)
    module = TrainModule(model, loss).to(device)
    amp = bool(config["amp"]) and device.type == "cuda"
    if amp:
        module = module.to(memory_format=torch.channels_last)
    optimizer = torch.optim.Adam(module.parameters(), lr=config["lr"], weight_decay=config["weight_decay"])
    scheduler = (torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=max(1, config["epochs"]))
                 if config["scheduler"] == "cosine" else torch.optim.lr_scheduler.LambdaLR(optimizer, lambda e: 1.0))
    return Run(config, rank, world, device, Path(config["out"]), shards, trained_on, train_urls, selection, model,
               loss, module, optimizer, scheduler, amp)


RESUME_SAME = ("seed", "loss", "batch_size")   # settings a resumed run must share with the one it continues


def resume(run: Run) -> None:
    """Continue from out/last.pt: weights, optimiser, scheduler, RNG states, epoch, selection state and rows."""
    path = run.out / "last.pt"
    ckpt = load_checkpoint(path, RESUME_FIELDS)
    check_compatible(ckpt, run.model.architecture, run.shards.dataset, path)
    for key in RESUME_SAME:   # another of these would be another run, under the first one's name
        was, now = (ckpt.get("config") or {}).get(key), run.config[key]
        if was is not None and was != now:
            raise TrainError(f"{path}: trained with {key} {was}, this run has {key} {now}: resume with the same "
                             f"{key}, or start a new run (another --out, or --overwrite)")
    if ckpt.get("selection") != run.selection.record():
        raise TrainError(f"{path}: selected on {ckpt.get('selection')}, this run would select on "
                         f"{run.selection.record()} (same shards and val_split / val_fraction / seed to resume)")
    try:
        load_weights(run.model, ckpt["model"], path)
    except CheckpointError as err:
        raise TrainError(str(err)) from err
    for name, load in (("loss", run.loss.load_state_dict), ("optimizer", run.optimizer.load_state_dict),
                       ("scheduler", run.scheduler.load_state_dict), ("rng", set_rng_state)):
        try:
            load(ckpt[name])
        except (KeyError, TypeError, ValueError, RuntimeError, AttributeError, IndexError) as err:
            raise TrainError(f"{path}: field {name!r} does not restore ({type(err).__name__}: {err})") from err
    if not all(isinstance(ckpt[k], (int, float)) for k in ("epoch", "best", "bad_epochs")):
        raise TrainError(f"{path}: fields 'epoch', 'best', 'bad_epochs' must be numbers")
    run.start, run.best, run.bad_epochs = int(ckpt["epoch"]), float(ckpt["best"]), int(ckpt["bad_epochs"])
    run.rows = [r for r in read_metrics(run.out) if r["epoch"] <= run.start]


def write_run_config(run: Run) -> None:
    run.out.mkdir(parents=True, exist_ok=True)
    if run.selection.split == "train":   # which samples were held out, for anyone who checks
        write_json_atomic(run.out / "val_keys.json", sorted(run.selection.keys.keep), indent=None)
    write_json_atomic(run.out / "config.json", {**run.config, "world_size": run.world,
                                                "dataset_trained": run.shards.dataset,
                                                "manifest": str(run.shards.manifest_path),
                                                "manifest_sha256": run.shards.manifest_sha256,
                                                "architecture": run.model.architecture, "trained_on": run.trained_on,
                                                "selection": run.selection.record()})


def train_one_epoch(run: Run, epoch: int, progress: bool) -> dict:
    """One pass over this rank's share of the train split; returns the epoch's metrics row (summed over ranks)."""
    config, world = run.config, run.world
    t0 = time.perf_counter()
    loader, n_batches = make_loader(run.train_urls, run.selection.train_total, config["batch_size"],
                                    config["workers"], epoch, config["seed"], run.rank, world,
                                    config["shuffle_buffer"], train=True, dense_points=config["dense_points"],
                                    max_batches=config["max_batches"], keys=run.selection.train_keys)
    sums, count, skipped, wait, errors = defaultdict(float), 0, 0, 0.0, []
    bar = progress_bar(total=n_batches, desc=f"epoch {epoch + 1}/{config['epochs']}", unit="batch",
                       enabled=progress and run.rank == 0, final=False)   # train() writes the epoch's line
    t_data = time.perf_counter()
    with loader:   # the workers are joined on the way out, whatever ends the pass
        for batch in loader:
            wait += time.perf_counter() - t_data
            skipped += batch["skipped"]
            errors += batch["errors"][:1]
            if batch["keys"]:
                if config["record_keys"]:
                    run.seen_keys.extend(batch["keys"])
                batch = to_device(batch, run.device, run.amp)
                if config["augment"]:
                    batch["left"], batch["right"] = augment_pair(batch["left"], batch["right"])
                losses, metrics = run.ddp(batch, run.amp)
                loss = losses["total"].mean()
                check_finite(loss, epoch, bar.n + 1, run)   # a sync, as accumulate's float() already is
                run.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                run.optimizer.step()
                count += accumulate(sums, losses, metrics)
            bar.update(1)
            bar.set_postfix_str(f"{count * world / max(time.perf_counter() - t0, 1e-9):.1f} samples/s")
            t_data = time.perf_counter()
    bar.close()
    elapsed = time.perf_counter() - t0
    totals = all_sum({**sums, "__count": count, "__skipped": skipped, "__wait": wait}, run.device, world)
    if totals["__count"] == 0:   # every rank sees the same total: all raise together
        raise TrainError(nothing_decoded(f"the train split in epoch {epoch + 1}", run.train_urls,
                                         int(totals["__skipped"]), errors))
    run.scheduler.step()
    row = {"epoch": epoch + 1, "lr": run.optimizer.param_groups[0]["lr"], "time_s": round(elapsed, 3),
           "train_samples": int(totals["__count"]), "skipped": int(totals["__skipped"]),
           "samples_per_s": totals["__count"] / max(elapsed, 1e-9),
           "data_wait_fraction": totals["__wait"] / world / max(elapsed, 1e-9)}
    row.update({f"train/{k}": v / max(totals["__count"], 1) for k, v in totals.items() if not k.startswith("__")})
    return row


def check_finite(loss: torch.Tensor, epoch: int, batch: int, run: Run) -> None:
    """TrainError naming the epoch and batch where the training loss is NaN or infinite on any rank (every rank
    learns it at the same batch: one scalar all-reduce), before its gradient reaches the weights."""
    finite = torch.isfinite(loss.detach()).to(torch.float32).reshape(1)
    if run.world > 1:
        dist.all_reduce(finite, op=dist.ReduceOp.MIN)
    if not bool(finite.item()):
        raise TrainError(f"epoch {epoch + 1}, batch {batch}: the training loss is not finite "
                         f"({float(loss.detach()):g}): the optimiser diverged; lower --lr (now "
                         f"{run.optimizer.param_groups[0]['lr']:g}) or check the labels (pipeline verify)")


def end_epoch(run: Run, row: dict) -> bool:
    """Rank 0 validates, checkpoints (best.pt when the selection total improves) and writes metrics and curves;
    every rank learns whether to stop early."""
    stop = False
    if run.rank == 0:
        if run.selection.split:
            val = validation_loss(run.module, run.selection, run.config, run.device, run.amp, run.amp)
            row.update({f"val/{k}": v / max(val["count"], 1) for k, v in val["sums"].items()})
            row["val_samples"], row["val_skipped"] = val["count"], val["skipped"]
            row["val/selected_on"] = row["val/total"] - run.loss.sigma_weight * row["val/sigma"]   # SELECTION_RULE
            improved = row["val/selected_on"] < run.best
            run.best, run.bad_epochs = (row["val/selected_on"], 0) if improved else (run.best, run.bad_epochs + 1)
        else:   # nothing to select on: best.pt is the last epoch, and there is no early stop
            improved = True
        run.rows.append(row)
        save_checkpoint(run.out / "last.pt", run.checkpoint(row["epoch"]))
        if improved:
            share_file(run.out / "last.pt", run.out / "best.pt")
        write_metrics(run.out, run.rows)
        plot_training_curves(run.rows, run.out / "curves.png")
        patience = run.config["early_stopping"]
        stop = bool(patience and run.selection.split) and run.bad_epochs >= patience
    if run.world > 1:
        flag = torch.tensor([int(stop)], device=run.device if run.device.type == "cuda" else "cpu")
        dist.broadcast(flag, 0)
        stop = bool(flag.item())
    return stop


def epoch_line(row: dict, epochs: int) -> str:
    """The line an epoch ends with: its training loss, the validation loss and the mean normalised validation
    error (val/cam: |predicted - true| of the ten parameters in the scaler's units, averaged), the rate, the time."""
    val = (f", val loss {row['val/total']:.4f}, val error {row['val/cam']:.4f} (normalised, mean of the ten)"
           if "val/total" in row else ", no validation split")
    return (f"epoch {row['epoch']}/{epochs}: train loss {row['train/total']:.4f}{val}, "
            f"{plural_count(row['train_samples'], 'sample')} at {row['samples_per_s']:.1f} samples/s, "
            f"{row['time_s']:.1f} s")


SIGMA_MIN_SAMPLES = 20   # fewer selection samples than this: σ is left as the heads give it (too few for a quantile)


def selection_errors(model, selection: Selection, config: dict, device) -> tuple[np.ndarray, np.ndarray]:
    """(N,10) errors and σ (physical units, σ as the heads give it: sigma_scale 1) on the selection split."""
    model.eval()
    model.sigma_scale.fill_(1.0)
    loader, _ = make_loader(selection.urls, 0, config["batch_size"], config["workers"], 0, config["seed"],
                            train=False, dense_points=0, keys=selection.keys)
    errors, sigmas = [], []
    with loader, torch.no_grad():
        for batch in loader:
            if batch["keys"]:
                b = to_device(batch, device, False)
                out = model.predict_with_sigma(b)
                errors.append((out["params"] - b["params"]).double().cpu().numpy())
                sigmas.append(out["sigma"].double().cpu().numpy())
    model.train()
    empty = np.zeros((0, len(PARAMS)))
    return (np.concatenate(errors), np.concatenate(sigmas)) if errors else (empty, empty)


def calibrate_sigma(run: Run) -> dict | None:
    """Rescale each checkpoint's σ so that its 68 % intervals hold 68 % of the selection split's errors (one
    factor per parameter, model.sigma_scale; the values are untouched). The selection split is the one that
    chose the checkpoint, never test; without one σ stays as the heads give it."""
    if not run.selection.split:
        return None
    records = {}   # epoch -> record: best.pt is often last.pt's epoch, whose σ is then fitted once
    for name in ("last.pt", "best.pt"):
        path = run.out / name
        ckpt = load_checkpoint(path)
        model = copy.deepcopy(run.model)
        load_weights(model, ckpt["model"], path)
        if ckpt["epoch"] not in records:
            errors, sigmas = selection_errors(model, run.selection, run.config, run.device)
            if len(errors) < SIGMA_MIN_SAMPLES:
                return None
            records[ckpt["epoch"]] = {"split": run.selection.split, "samples": len(errors), "level": LEVELS[0],
                                      "factors": dict(zip(PARAMS, map(float, interval_scale(errors, sigmas))))}
        record = records[ckpt["epoch"]]
        model.sigma_scale.copy_(torch.tensor([record["factors"][p] for p in PARAMS]))
        save_checkpoint(path, {**ckpt, "model": model.state_dict(), "sigma_calibration": record})
    return record


def record_keys(run: Run) -> None:
    gathered = [run.seen_keys]
    if run.world > 1:
        gathered = [None] * run.world
        dist.all_gather_object(gathered, run.seen_keys)
    if run.rank == 0:
        write_json_atomic(run.out / "keys.json", {str(r): k for r, k in enumerate(gathered)}, indent=None)


def train(config: dict, progress: bool = True) -> dict:
    """Train with a config of make_config; returns a summary (best validation total, epochs, paths). Rank 0 holds
    out's lock (pipeline/locks.py) throughout: a second run into the same folder is refused."""
    rank, world, device = setup_distributed()
    with contextlib.ExitStack() as held:
        return _train(config, progress, rank, world, device, held)


def _train(config: dict, progress: bool, rank: int, world: int, device, held: contextlib.ExitStack) -> dict:
    if config["threads"]:
        torch.set_num_threads(config["threads"])
    # every rank sets up, then all learn whether any failed: one rank's error stops all of them cleanly
    # instead of leaving the others blocked in a collective
    try:
        if rank == 0:
            held.enter_context(out_lock(config["out"], "train"))
        run = set_up(config, rank, world, device)
        if config["resume"]:
            resume(run)
        error = ""
    except (TrainError, ShardError, ValueError, OSError, RuntimeError) as err:
        error = str(err)
    agree(error, world)
    run.ddp = torch.nn.parallel.DistributedDataParallel(run.module, find_unused_parameters=True) if world > 1 \
        else run.module
    if rank == 0:
        write_run_config(run)
    for epoch in range(run.start, run.config["epochs"]):
        row = train_one_epoch(run, epoch, progress)
        stop = end_epoch(run, row)
        if progress and rank == 0:
            print(epoch_line(row, run.config["epochs"]), file=sys.stderr, flush=True)
        if stop:
            break
    sigma_calibration = calibrate_sigma(run) if rank == 0 else None
    if run.config["record_keys"]:
        record_keys(run)
    if world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return {"out": str(run.out), "epochs": len(run.rows), "best": run.best, "rank": rank, "world": world,
            "sigma_calibration": sigma_calibration}


# --- command line ---------------------------------------------------------------------------

def auto_bool(text: str):
    """auto, true or false (a setting whose auto is resolved from the data) for argparse."""
    values = {"auto": "auto", "true": True, "false": False}
    if text not in values:
        raise argparse.ArgumentTypeError(f"expected auto, true or false, got {text!r}")
    return values[text]


def build_parser() -> argparse.ArgumentParser:
    parser = command_parser("train", __doc__)
    parser.add_argument("--config", type=Path, help="TOML recipe (its [train] table, or the top level)")
    parser.add_argument("--shards", help="SHARDS folder, its manifest.json, or a brace pattern of shards")
    parser.add_argument("--out", type=lambda text: str(out_folder(text)), help="run folder")
    parser.add_argument("--model", choices=MODELS, help=f"default {MODEL_DEFAULTS['model']}")
    parser.add_argument("--backbone", choices=BACKBONES, help=f"default {MODEL_DEFAULTS['backbone']}")
    parser.add_argument("--separate-towers", dest="shared_towers", action="store_false", default=None,
                        help="separate tower weights for the two images (default: shared)")
    parser.add_argument("--weights", help="local file of pretrained backbone weights")
    parser.add_argument("--fusion", choices=("auto", *FUSIONS),
                        help="late: the paper's; parallax: adds a derotated block-matching branch that learns b and t "
                             "(default auto: parallax for ugcl, late for the single-tower peers)")
    parser.add_argument("--sweep", type=auto_bool, metavar="{auto,true,false}",
                        help="the rotation sweep's features (model/sweep.py) in the heads of K and the pitch "
                             "(default auto: on where the pitch is relative, CVGL)")
    parser.add_argument("--augment", action="store_true", default=None,
                        help="photometric augmentation of the training pairs (pipeline/augment.py)")
    parser.add_argument("--val-split", choices=SELECTIONS,
                        help="what selects best.pt: val, carve (rigs held out of train) or '' (the last epoch); "
                             "default auto: val if the shards have it, else carve. Never test")
    parser.add_argument("--loss", choices=LOSSES, help=f"default {LOSS_DEFAULTS['loss']}")
    parser.add_argument("--weighting", choices=WEIGHTINGS, help=f"default {LOSS_DEFAULTS['weighting']}")
    parser.add_argument("--dense-points", type=_option("dense_points"),
                        help="dense CPL over this many disparity pixels (default 0)")
    parser.add_argument("--sigma-weight", type=_option("sigma_weight"),
                        help="weight of the σ heads' Laplace NLL in the total (default 1.0; 0: σ untrained)")
    parser.add_argument("--epochs", type=_option("epochs"), help="default 10")
    parser.add_argument("--batch-size", type=_option("batch_size"), help="default 32")
    parser.add_argument("--lr", type=_option("lr"), help="default 1e-3")
    parser.add_argument("--seed", type=_option("seed"), help="default 0")
    parser.add_argument("--workers", type=_option("workers"), help="DataLoader workers per rank (default 2)")
    parser.add_argument("--early-stopping", type=_option("early_stopping"), help="patience in epochs (default 0: off)")
    parser.add_argument("--max-batches", type=_option("max_batches"), help="cap on batches per epoch (default 0: all)")
    parser.add_argument("--dataset", help="dataset the model expects (default: any)")
    parser.add_argument("--record-keys", action="store_true", default=None, help="write keys.json")
    parser.add_argument("--resume", action="store_true", default=None, help="continue from OUT/last.pt")
    parser.add_argument("--overwrite", action="store_true", default=None,
                        help="replace the run OUT holds (otherwise such an OUT is refused)")
    parser.add_argument("--verify", action="store_true", default=None,
                        help="check the full sha256 of every shard read against the manifest before starting "
                             "(sizes, first samples and counts are always checked)")
    return parser


def _option(key: str):
    """The argparse type of the option of training setting `key` (its LIMITS)."""
    return setting_type({**TRAIN_DEFAULTS, **LOSS_DEFAULTS}, {**TRAIN_LIMITS, **LOSS_LIMITS}, key)


def read_recipe(path: Path) -> dict:
    try:
        data = read_toml(path)
    except ValueError as err:   # it names the file
        raise TrainError(str(err)) from None
    return data.get("train", data)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        overrides = read_recipe(args.config) if args.config else {}
        if args.config:   # checked alone first, so that its errors name it
            try:
                make_config({**overrides, "shards": "-", "out": "-"})
            except TrainError as err:
                raise TrainError(f"{args.config}: {err}") from None
        for key, value in vars(args).items():
            if key not in ("config", "quiet") and value is not None:
                overrides[key] = value
        summary = train(make_config(overrides), progress=not args.quiet)
    except dist.DistBackendError as err:   # a peer died: its own message says why
        return report_error("train", f"lost contact with another rank, whose error is above ({type(err).__name__})")
    except (TrainError, ShardError, ValueError, RuntimeError, OSError) as err:
        status = report_error("train", err)
        if isinstance(err, AgreedError) and dist.is_initialized():
            dist.barrier()   # torchrun stops the other ranks when the first exits: let each say it first
        return status
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    if summary["rank"] == 0:
        chosen = (f"best validation total {summary['best']:.4f} (σ NLL excluded)" if math.isfinite(summary["best"])
                  else "no selection split: best.pt is the last epoch")
        print(f"{summary['out']}: {plural_count(summary['epochs'], 'epoch')}, {chosen} (metrics.csv, best.pt, "
              "last.pt)")
        if summary["sigma_calibration"]:
            cal = summary["sigma_calibration"]
            factors = ", ".join(f"{p} {f:.2f}" for p, f in cal["factors"].items())
            print(f"σ rescaled on the {cal['split']} split ({plural_count(cal['samples'], 'sample')}) so that "
                  f"68 % intervals hold 68 %: {factors}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
