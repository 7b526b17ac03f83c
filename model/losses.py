"""UGCL / CPL losses: the per-parameter MAE plus disentangled geometric proxies (docs/method.md).

A loss maps (prediction, batch) to (losses, metrics): dicts of per-sample (B,)
tensors; losses["total"] is the one optimised. All geometry is model/camera.py.

Disentangled: the proxy term of parameter k evaluates the proxy with k
predicted and every other parameter from ground truth, so its gradient reaches
output k only. Fixes of the published code (docs/method.md):
- vanishing points and the world-origin image are homogeneous unit vectors
  (V_y at infinity is fine; no "+1" added to P);
- the rotation terms constrain the network's free rotation head (orthonormality,
  ground truth, and consistency with the pitch head), not R(predicted pitch),
  which is orthonormal by construction (tests/test_losses.py shows it);
- besides the paper's sigmoid weights, which collapse to 0, an uncertainty
  weighting that cannot collapse, and fixed weights.
Beyond the paper: a Laplace NLL trains the σ heads (model/uncertainty.py) with the
predicted values detached, so it leaves the paper's terms and their gradients as
they are; it is added to the total with its own weight, outside the weighting.
"""

from __future__ import annotations

import torch
from torch import nn

from model import camera
from model.config import merge_settings
from model.parameters import PARAMS
from model.uncertainty import STD_PER_SCALE, half_width, laplace_nll

# Defaults of build_loss; one comment per key. Unknown keys are errors.
LOSS_DEFAULTS = {
    "loss": "ugcl-vp-wc-r",     # baseline, cpl, ugcl-vp, ugcl-vp-wc, ugcl-vp-wc-r
    "weighting": "uncertainty",  # sigmoid (the paper's learnable omega), uncertainty (Kendall; cannot collapse), fixed
    "dense_points": 0,          # > 0: add a dense CPL term over this many pixels of the stored disparity map
    "sigma_weight": 1.0,        # weight of the σ heads' Laplace NLL in the total (>= 0; 0: the σ heads stay
                                # untrained). It never changes the predicted values' gradient
}
LOSSES = ("baseline", "cpl", "ugcl-vp", "ugcl-vp-wc", "ugcl-vp-wc-r")
WEIGHTINGS = ("sigmoid", "uncertainty", "fixed")
LOSS_LIMITS = {"loss": LOSSES, "weighting": WEIGHTINGS, "dense_points": "[0, inf)", "sigma_weight": "[0, inf)"}
INDEX = {p: i for i, p in enumerate(PARAMS)}
# What the unit vanishing points (columns 1-3 of P = K R) depend on for a pitch-only camera. Not fx: it only
# scales V_y = (-fx, 0, 0), a point at infinity along u, whose unit vector is (-1, 0, 0) for every fx (the
# published code saw fx there only through the "+1" it added to P).
VP_PARAMS = ("fy", "px", "py", "pitch")
WC_PARAMS = ("fx", "fy", "px", "py", "pitch", "tx", "ty", "tz")    # what column 4, -K R t, depends on
DENSE_PARAMS = tuple(p for p in PARAMS if p != "d")                # dense pixels take d from the map


def split_params(p: torch.Tensor) -> tuple:
    """(N,10) physical parameters -> K (N,3,3), b (N,), d (N,), t (N,3), pitch (N,)."""
    c = {name: p[:, i] for i, name in enumerate(PARAMS)}
    K = camera.intrinsics_matrix(c["fx"], c["fy"], c["px"], c["py"])
    return K, c["b"], c["d"], torch.stack([c["tx"], c["ty"], c["tz"]], -1), c["pitch"]


def disentangled(pred: torch.Tensor, gt: torch.Tensor, names) -> torch.Tensor:
    """(len(names)*B, 10): for each named parameter k, the batch with k predicted and the rest ground truth."""
    rows = []
    for name in names:
        mask = torch.zeros(len(PARAMS), dtype=torch.bool, device=pred.device)
        mask[INDEX[name]] = True
        rows.append(torch.where(mask, pred, gt))
    return torch.cat(rows, 0)


def reference_points(params: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """3D points (N,3) of the reference pixels uv (N,2) with d from the parameters."""
    K, b, d, t, pitch = split_params(params)
    return camera.disparity_to_points(uv.unsqueeze(1), d.unsqueeze(1), K, b, pitch, t)[:, 0]


def projection_proxies(params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit vanishing points (N,3,3) and world-origin image (N,3) of the cameras."""
    K, _, _, t, pitch = split_params(params)
    P = camera.camera_projection_matrix(K, pitch, t)
    return camera.vanishing_points(P), camera.world_origin_image(P)


def rotation_terms(rotation: torch.Tensor, pitch_pred: torch.Tensor, pitch_gt: torch.Tensor) -> dict:
    """Terms on the free rotation head M (B,3,3): orthonormality (M M^T = I, det M = 1), agreement with the
    ground-truth rotation, and consistency with the rotation of the predicted pitch (ties the two heads)."""
    eye = torch.eye(3, dtype=rotation.dtype, device=rotation.device)
    R_gt = camera.world_to_optical_rotation(camera.pitch_to_rotation(pitch_gt))
    R_pitch = camera.world_to_optical_rotation(camera.pitch_to_rotation(pitch_pred))
    return {"r_orth": (rotation @ rotation.transpose(-1, -2) - eye).abs().mean((-1, -2))
            + (torch.linalg.det(rotation) - 1).abs(),
            "r_gt": (rotation - R_gt).abs().mean((-1, -2)),
            "r_cons": (rotation - R_pitch).abs().mean((-1, -2))}


class Weighting(nn.Module):
    """Combines the loss groups: L = (w_cam L_cam + w_3d L_3d + w_con L_con) / n (docs/method.md)."""

    def __init__(self, kind: str, groups: tuple):
        super().__init__()
        self.kind, self.groups = kind, groups
        self.raw = nn.Parameter(torch.zeros(len(groups)), requires_grad=kind != "fixed")

    def forward(self, terms: dict) -> tuple[torch.Tensor, dict]:
        total, metrics = 0.0, {}
        for i, g in enumerate(self.groups):
            if self.kind == "sigmoid":
                w = torch.sigmoid(self.raw[i])
                total = total + w * terms[g]
            elif self.kind == "uncertainty":
                w = torch.exp(-self.raw[i])
                total = total + w * terms[g] + self.raw[i]
            else:
                w = torch.ones((), device=terms[g].device)
                total = total + terms[g]
            metrics[f"w_{g}"] = w.detach().expand_as(terms[g])
        return total / len(self.groups), metrics


class CalibrationLoss(nn.Module):
    """One of the paper's losses (LOSSES) with a weighting (WEIGHTINGS)."""

    def __init__(self, config: dict, scaler: nn.Module, proxy_scale: torch.Tensor, d_floor: float = 1e-3):
        super().__init__()
        self.d_floor = d_floor
        config = loss_config(config)
        self.name, self.dense_points = config["loss"], config["dense_points"]
        self.sigma_weight = float(config["sigma_weight"])
        self.scaler = scaler
        self.register_buffer("proxy_scale", proxy_scale.float().clamp_min(1e-3))
        groups = ("cam",) if self.name == "baseline" else ("cam", "3d") if self.name == "cpl" else ("cam", "3d", "con")
        self.weighting = Weighting(config["weighting"], groups)

    def forward(self, pred: dict, batch: dict) -> tuple[dict, dict]:
        gt_phys = batch["params"].to(pred["params"].dtype)
        gt_norm = self.scaler.normalise(gt_phys)
        pred_phys = self.scaler.physical(pred["params"])
        B = gt_phys.shape[0]
        losses, metrics = {}, {}
        losses["cam"] = (pred["params"] - gt_norm).abs().mean(-1)
        for i, p in enumerate(PARAMS):
            metrics[f"abs_err/{p}"] = (pred_phys[:, i] - gt_phys[:, i]).detach().abs()
        if self.name != "baseline":
            scale = self.proxy_scale.to(gt_phys.dtype)
            uv = batch["uv"].to(gt_phys.dtype)
            X_gt = reference_points(gt_phys, uv)
            # a predicted d <= 0 is behind the camera; there the proxy's gradient would push d to -inf (the error
            # saturates at |X| as d -> -inf), so the proxy sees d floored at the smallest training d
            floored = torch.where(torch.arange(len(PARAMS), device=pred_phys.device) == INDEX["d"],
                                  pred_phys.clamp_min(self.d_floor), pred_phys)
            X_k = reference_points(disentangled(floored, gt_phys, PARAMS), uv.repeat(len(PARAMS), 1))
            per_k = ((X_k.view(len(PARAMS), B, 3) - X_gt) / scale).abs().mean(-1)
            for i, p in enumerate(PARAMS):
                metrics[f"3d/{p}"] = per_k[i].detach()
            losses["3d"] = per_k.mean(0)
            if self.dense_points and "dense" in batch:
                losses["3d_dense"] = self.dense_term(pred_phys, gt_phys, batch, scale)
                losses["3d"] = (losses["3d"] + losses["3d_dense"]) / 2
        if self.name.startswith("ugcl"):
            V_gt, W_gt = projection_proxies(gt_phys)
            con = []
            V_k, _ = projection_proxies(disentangled(pred_phys, gt_phys, VP_PARAMS))
            vp = (V_k.view(len(VP_PARAMS), B, 3, 3) - V_gt).abs().mean((-1, -2))
            for i, p in enumerate(VP_PARAMS):
                metrics[f"vp/{p}"] = vp[i].detach()
            losses["vp"] = vp.mean(0)
            con.append(losses["vp"])
            if self.name in ("ugcl-vp-wc", "ugcl-vp-wc-r"):
                _, W_k = projection_proxies(disentangled(pred_phys, gt_phys, WC_PARAMS))
                wc = (W_k.view(len(WC_PARAMS), B, 3) - W_gt).abs().mean(-1)
                for i, p in enumerate(WC_PARAMS):
                    metrics[f"wc/{p}"] = wc[i].detach()
                losses["wc"] = wc.mean(0)
                con.append(losses["wc"])
            if self.name == "ugcl-vp-wc-r":
                rot = rotation_terms(pred["rotation"].to(gt_phys.dtype), pred_phys[:, INDEX["pitch"]],
                                     gt_phys[:, INDEX["pitch"]])
                losses.update(rot)
                losses["rot"] = rot["r_orth"] + rot["r_gt"] + rot["r_cons"]
                con.append(losses["rot"])
            losses["con"] = torch.stack(con, 0).mean(0)
        if self.name == "baseline":
            losses["total"] = losses["cam"]
        else:
            losses["total"], weights = self.weighting(losses)
            metrics.update(weights)
        losses["sigma"] = self.sigma_term(pred, gt_norm, metrics)
        losses["total"] = losses["total"] + self.sigma_weight * losses["sigma"]
        return losses, metrics

    def sigma_term(self, pred: dict, gt_norm: torch.Tensor, metrics: dict) -> torch.Tensor:
        """The σ heads' Laplace NLL on the normalised parameters, mean over the ten, with μ detached: its
        gradient reaches the σ heads only. Metrics: each σ (std) in physical units and whether the error lies
        in its 68 % interval."""
        if "log_scale" not in pred:
            raise ValueError("the prediction has no 'log_scale' (the σ heads' output); models of "
                             "model/network.py give it")
        log_scale = pred["log_scale"].to(gt_norm.dtype)
        nll = laplace_nll(pred["params"].detach(), log_scale, gt_norm)
        sigma = STD_PER_SCALE * torch.exp(log_scale.detach())      # normalised units: the error is too
        err = (pred["params"].detach() - gt_norm).abs()
        std = self.scaler.std.to(gt_norm.dtype)
        for i, p in enumerate(PARAMS):
            metrics[f"sigma/{p}"] = sigma[:, i] * std[i]
            metrics[f"in68/{p}"] = (err[:, i] <= half_width(sigma[:, i], 0.68)).to(gt_norm.dtype)
        return nll.mean(-1)

    def dense_term(self, pred_phys, gt_phys, batch, scale):
        """CPL over many pixels of the stored disparity map (d from the map), disentangled like the paper's."""
        dense, mask = batch["dense"].to(gt_phys.dtype), batch["dense_mask"]
        B, N, _ = dense.shape
        n = len(DENSE_PARAMS)
        mixed = disentangled(pred_phys, gt_phys, DENSE_PARAMS)

        def points(params, rep):
            K, b, _, t, pitch = split_params(params)
            uv, d = dense[..., :2].repeat(rep, 1, 1), dense[..., 2].repeat(rep, 1)
            return camera.disparity_to_points(uv, d.clamp_min(1e-3), K, b, pitch, t)

        err = ((points(mixed, n).view(n, B, N, 3) - points(gt_phys, 1)) / scale).abs().mean(-1)   # (n,B,N)
        m = mask.to(err.dtype)
        return ((err * m).sum(-1) / m.sum(-1).clamp_min(1)).mean(0)


def loss_config(overrides: dict) -> dict:
    return merge_settings(LOSS_DEFAULTS, overrides, LOSS_LIMITS, "loss config")


def build_loss(config: dict, scaler: nn.Module, stats: dict) -> CalibrationLoss:
    """A loss from its config (LOSS_DEFAULTS keys); the 3D proxy is scaled by the label std of X, Y, Z."""
    scale = torch.tensor([stats[c]["std"] if c in stats else 1.0 for c in ("X", "Y", "Z")])
    d_floor = max(float(stats.get("d", {}).get("min", 0.0)), 1e-3)
    return CalibrationLoss(config, scaler, scale, d_floor)
