"""Training curves as PNG (matplotlib's Agg canvas, no pyplot: no global backend state, nothing to leak).

plot_training_curves: one run's metrics rows (pipeline train's metrics.jsonl) to RUN/curves.png.
plot_curves: one metric over epochs for several methods, mean and seed range (pipeline experiment).
plot_sparsification: per parameter, the MAE left after removing the most uncertain samples (pipeline eval).
Files are written atomically: a reader (or a viewer left open) never sees half a PNG.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from pipeline.shards.writer import write_atomic
from model.parameters import DISPLAY_UNITS, HEADERS, PARAMS, to_display

__all__ = ["plot_curves", "plot_sparsification", "plot_training_curves"]

DPI = 90
LOSS_KEYS = (("total", "loss (total)"), ("cam", "normalised MAE of the ten parameters"))


def _save(fig: Figure, path: Path, dpi: int = DPI) -> None:
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    write_atomic(Path(path), buf.getvalue())


def _series(rows: list[dict], key: str, scale: float = 1.0) -> np.ndarray:
    return np.array([row.get(key, np.nan) * scale for row in rows], np.float64)


def plot_training_curves(rows: list[dict], path: Path) -> None:
    """Loss and per-parameter error over epochs of one run.

    rows: metrics rows with "epoch", "train/<term>", optionally "val/<term>", and "<split>/abs_err/<param>"
    in physical units (pitch in radians, plotted in degrees). Panels: the total loss and the normalised MAE,
    train and val; then each parameter's mean absolute error on val (on train when the run has no val).
    """
    epochs = [row["epoch"] for row in rows]
    has_val = any(k.startswith("val/") for row in rows for k in row)
    fig = Figure(figsize=(13, 8))
    # fixed margins, not tight_layout: that is one more full draw, and this figure is redrawn every epoch
    fig.subplots_adjust(left=0.05, right=0.98, bottom=0.07, top=0.95, wspace=0.32, hspace=0.5)
    axes = fig.subplots(3, 4).ravel()
    for ax, (term, label) in zip(axes, LOSS_KEYS):
        for split in ("train", "val") if has_val else ("train",):
            ax.plot(epochs, _series(rows, f"{split}/{term}"), marker="o", ms=3, label=split)
        ax.set_title(label, fontsize=9)
        ax.legend(fontsize=8)
    split = "val" if has_val else "train"
    for ax, p in zip(axes[len(LOSS_KEYS):], PARAMS):
        ax.plot(epochs, _series(rows, f"{split}/abs_err/{p}", to_display(p, 1.0)), marker="o",
                ms=3, color="C1" if has_val else "C0")
        ax.set_title(f"{split} MAE {'θp' if p == 'pitch' else p} ({DISPLAY_UNITS[p]})", fontsize=9)
    for ax in axes:
        ax.set_xlabel("epoch", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.locator_params(nbins=5)
        ax.ticklabel_format(axis="y", useOffset=False)   # "13.62", not "+1.362e1" and 0.002
    _save(fig, path)


def plot_curves(results: dict, names, path: Path, key: str, title: str) -> None:
    """`key` over epochs for each method in `names`: results[name] is a list of runs (seeds), each with
    "metrics" rows; the line is the mean over seeds, the band their range."""
    fig = Figure(figsize=(7, 4.5))
    ax = fig.subplots()
    for name in names:
        runs = [r["metrics"] for r in results[name]]
        epochs = [row["epoch"] for row in runs[0]]
        values = np.array([[row.get(key, np.nan) for row in m[:len(epochs)]] for m in runs])
        mean = np.nanmean(values, 0)
        ax.plot(epochs, mean, marker="o", label=name)
        if len(runs) > 1:
            ax.fill_between(epochs, np.nanmin(values, 0), np.nanmax(values, 0), alpha=0.15)
    ax.set_xlabel("epoch")
    ax.set_ylabel(key + " (normalised MAE of the ten parameters)")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    _save(fig, path, dpi=110)


def plot_sparsification(scores: dict, path: Path, title: str = "") -> None:
    """One panel per parameter: MAE of the samples left / MAE of all N against the fraction removed, the most
    uncertain (largest σ) first, beside the oracle (largest error first) and random removal (1).

    scores: pipeline/sigma_eval.sigma_scores' dict ("fractions", "curves" {p: {"sigma", "oracle"}}, "ause", "N").
    """
    x = np.asarray(scores["fractions"])
    fig = Figure(figsize=(14, 6))
    fig.subplots_adjust(left=0.05, right=0.98, bottom=0.1, top=0.86, wspace=0.3, hspace=0.45)
    axes = fig.subplots(2, 5).ravel()
    for ax, p in zip(axes, PARAMS):
        curves = scores["curves"][p]
        ax.plot(x, curves["sigma"], marker="o", ms=3, label="by σ")
        ax.plot(x, curves["oracle"], ls="--", color="k", label="oracle (by error)")
        ax.axhline(1.0, color="0.6", lw=0.8, label="random")
        ax.set_title(f"{HEADERS.get(p, p)}: AUSE {scores['ause'][p]:.3f}", fontsize=9)
        ax.set_ylim(bottom=0)
        ax.set_xlabel("fraction removed", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0].set_ylabel("MAE left / MAE of all", fontsize=8)
    axes[0].legend(fontsize=7)
    fig.suptitle(title or f"Sparsification, N = {scores['N']} samples", fontsize=10)
    _save(fig, path)
