"""σ calibration scores of a predictions file (its sigma_<p> columns): interval coverage and sparsification.

sigma_<p> is the standard deviation of the predicted Laplace, in SI units (model/uncertainty.py). Coverage:
the fraction of samples whose |pred - gt| lies inside the central interval of level q, μ ± σ ln(1/(1-q)) / √2
(the Laplace quantiles), for q in LEVELS; a calibrated σ covers about q of them.

Sparsification: remove the most uncertain samples (largest σ) a fraction at a time and take the MAE of the
rest, divided by the MAE of all N; the oracle removes the largest errors instead, and is the best any ranking
can do. A σ that ranks errors well falls with the oracle; a useless one stays near 1 (random removal).
AUSE (area under the sparsification error): the integral over the removed fraction, 0 to FRACTIONS[-1], of
(σ curve - oracle curve), by the trapezoid rule; 0 is a perfect ranking, unitless.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from model.parameters import DISPLAY_UNITS, HEADERS, PARAMS, to_display
from model.uncertainty import LEVELS, half_width

FRACTIONS = np.round(np.arange(0.0, 1.0, 0.05), 2)   # fractions of the N samples removed: 0, 0.05, ..., 0.95


def has_sigma(frame: pd.DataFrame) -> bool:
    return all(f"sigma_{p}" in frame for p in PARAMS)


def coverage(err: np.ndarray, sigma: np.ndarray, level: float) -> float:
    """Fraction of |err| inside the central Laplace interval of `level` for standard deviations sigma."""
    return float(np.mean(np.abs(err) <= half_width(sigma, level)))


def sparsification(err: np.ndarray, sigma: np.ndarray, fractions=FRACTIONS) -> tuple[np.ndarray, np.ndarray]:
    """(σ curve, oracle curve): MAE of the samples left after removing each fraction, the most uncertain (largest
    σ; the oracle: largest |err|) first, over the MAE of all; NaN where every error is 0."""
    err = np.abs(np.asarray(err, np.float64))
    n = len(err)
    keep_from = np.minimum((np.asarray(fractions) * n).astype(int), n - 1)   # at least one sample left

    def curve(order):
        tail = np.cumsum(err[order][::-1])[::-1]                            # tail[k] = sum of err[order][k:]
        return tail[keep_from] / (n - keep_from)

    full = err.mean()
    if full == 0:
        return np.full(len(keep_from), np.nan), np.full(len(keep_from), np.nan)
    # stable sorts: ties keep the file's order, so a constant σ removes samples as they come (no hidden ranking)
    by_sigma = np.argsort(-np.asarray(sigma, np.float64), kind="stable")
    by_error = np.argsort(-err, kind="stable")
    return curve(by_sigma) / full, curve(by_error) / full


def ause(fractions, model: np.ndarray, oracle: np.ndarray) -> float:
    return float(np.trapezoid(model - oracle, fractions))


def sigma_scores(frame: pd.DataFrame) -> dict | None:
    """Per parameter: mean and median σ (display units), coverage at LEVELS, the sparsification curves and
    AUSE; None for a frame without sigma_<p> columns (predictions of a model without σ heads)."""
    if not has_sigma(frame):
        return None
    out = {"N": len(frame), "levels": list(LEVELS), "fractions": FRACTIONS.tolist(), "sigma_mean": {},
           "sigma_median": {}, "coverage": {str(q): {} for q in LEVELS}, "ause": {}, "curves": {}}
    for p in PARAMS:
        err = to_display(p, frame[f"pred_{p}"].to_numpy(np.float64) - frame[f"gt_{p}"].to_numpy(np.float64))
        sigma = to_display(p, frame[f"sigma_{p}"].to_numpy(np.float64))
        out["sigma_mean"][p], out["sigma_median"][p] = float(sigma.mean()), float(np.median(sigma))
        for q in LEVELS:
            out["coverage"][str(q)][p] = coverage(err, sigma, q)
        model, oracle = sparsification(err, sigma)
        out["curves"][p] = {"sigma": model.tolist(), "oracle": oracle.tolist()}
        out["ause"][p] = ause(FRACTIONS, model, oracle)
    return out


def format_sigma_tables(scores: dict | None) -> tuple[str, str]:
    """(markdown, csv) of the σ calibration, parameters as columns in the paper's order."""
    if scores is None:
        return "No sigma_<p> columns (a model without σ heads): σ calibration not scored.\n", ""
    cols = [f"{HEADERS.get(p, p)} ({DISPLAY_UNITS[p]})" for p in PARAMS]
    rows = [("σ mean", scores["sigma_mean"], "{:.4g}"), ("σ median", scores["sigma_median"], "{:.4g}")]
    rows += [(f"in {q:.0%} interval", scores["coverage"][str(q)], "{:.3f}") for q in scores["levels"]]
    rows.append(("AUSE", scores["ause"], "{:.3f}"))
    lines = [f"σ calibration: N = {scores['N']} samples. σ: the predicted standard deviation, in the units shown; "
             "in q interval: the fraction of the N errors inside μ ± σ·ln(1/(1-q))/√2 (the central Laplace interval "
             f"of level q; calibrated: about q); AUSE: area between the sparsification curve and the oracle's, "
             f"removed fraction 0 to {FRACTIONS[-1]:.2f} (0 = σ ranks the errors perfectly; sparsification.png).",
             "", "| σ | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    csv_lines = ["metric,N," + ",".join(cols)]
    for label, values, fmt in rows:
        v = [values[p] for p in PARAMS]
        lines.append(f"| {label} | " + " | ".join(fmt.format(x) for x in v) + " |")
        csv_lines.append(f"{label},{scores['N']}," + ",".join(repr(x) for x in v))
    return "\n".join(lines) + "\n", "\n".join(csv_lines) + "\n"
