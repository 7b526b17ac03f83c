"""Per-parameter uncertainty: the Laplace distribution the network's σ heads predict, defined once.

Each parameter head predicts, beside its value μ, log s: s is the scale of a Laplace distribution of the true
value around μ, in the normalised space of the label statistics (model/network.ParamScaler). Its negative
log-likelihood, less the constant log 2, is

    NLL = |x - μ| / s + log s.

Outside the network (predictions.parquet's sigma_<p>, the eval tables) σ is the STANDARD DEVIATION of that
Laplace in physical units: σ = √2 · s · std_p, with std_p the scaler's std of parameter p. Intervals use the
Laplace quantiles, not Gaussian ones: the central interval holding a fraction q of the mass is
μ ± s · ln(1 / (1 - q)) = μ ± σ · ln(1 / (1 - q)) / √2, i.e. ± 0.806 σ for q = 0.68 and ± 2.118 σ
for q = 0.95.
"""

from __future__ import annotations

import math

import numpy as np
import torch

STD_PER_SCALE = math.sqrt(2.0)   # the standard deviation of a Laplace of scale s is √2 s
LEVELS = (0.68, 0.95)            # the central intervals eval reports coverage for
# the smallest scale the heads can predict (normalised units: 0.1 % of a label std). A parameter that is
# constant in training (zero error) would otherwise drive log s, and with it the loss, to -inf
SCALE_FLOOR = 1e-3


def floor_log_scale(raw: torch.Tensor) -> torch.Tensor:
    """log(exp(raw) + SCALE_FLOOR): a smooth floor, so a head below it still gets a gradient back up."""
    return torch.logaddexp(raw, torch.full_like(raw, math.log(SCALE_FLOOR)))


def laplace_nll(mu: torch.Tensor, log_scale: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Element-wise Laplace NLL less log 2: |target - mu| / s + log s, with s = exp(log_scale)."""
    return (target - mu).abs() * torch.exp(-log_scale) + log_scale


def half_width(sigma, level: float):
    """Half-width of the central interval holding `level` of a Laplace of standard deviation sigma (tensor,
    array or float)."""
    return sigma / STD_PER_SCALE * math.log(1.0 / (1.0 - level))


def interval_scale(err, sigma, level: float = LEVELS[0]):
    """The factor c that makes the central `level` interval of the Laplaces of standard deviation c · sigma hold
    exactly `level` of the errors err (arrays (N, P) or (N,), one factor per column): the `level` quantile of
    |err| / half_width(sigma, level). Fitted on a split the model did not train on, it corrects σ heads that
    learnt the training errors (smaller than held-out ones) while keeping each sample's relative σ."""
    ratio = np.abs(np.asarray(err, np.float64)) / half_width(np.asarray(sigma, np.float64), level)
    return np.quantile(ratio, level, axis=0)
