"""The UGCL stereo network and its peers (DeepFocal, DeepHomo), with the paper's per-parameter heads.

Every model maps a batch {"left": (B,3,H,W), "right": (B,3,H,W)} (images in
[0,1]) to {"params": (B,10) in the normalised space of the manifest's label
statistics, "log_scale": (B,10) the log of each parameter's Laplace scale in
that space (model/uncertainty.py), "rotation": (B,3,3) a free (not
orthonormalised) world-to-optical rotation}; `ParamScaler` converts to physical
units, and `CalibrationModel.predict_with_sigma` gives values and σ (std) in them.
"""

from __future__ import annotations

import pickle
import re
from pathlib import Path

import torch
from torch import nn

from model import camera
from model.backbones import BACKBONES, build_backbone, conv_bn
from model.config import merge_settings
from model.parallax import ParallaxBranch, grey
from model.parameters import PARAMS
from model.sweep import RotationSweep
from model.uncertainty import STD_PER_SCALE, floor_log_scale


# Defaults of build_model; one comment per key. Unknown keys are errors.
MODEL_DEFAULTS = {
    "model": "ugcl",         # ugcl (two towers), deepfocal (single image), deephomo (stacked grey pair)
    "backbone": "small",     # ugcl towers: small (plain CNN, CPU), resnet18, inception_v3 (torchvision)
    "shared_towers": True,   # one tower for both images (False: separate weights)
    "weights": "",           # local file of pretrained backbone weights ("" = train from scratch)
    "head_hidden": [120, 84],  # the paper's regressor head, one per parameter
    "fusion": "auto",        # late: the paper (pooled tower features concatenated); parallax: adds model/parallax.py,
                             # which learns b and t where late fusion cannot; auto: parallax for ugcl, late for the peers
    "derotate": "auto",      # parallax: undo the predicted pitch first; auto = the dataset's pitch is relative (cvgl)
    "sweep": "auto",         # ugcl: model/sweep.py's score volume over (fy, pitch) hypotheses feeds the heads of K
                             # and the pitch; auto = on where the pitch is relative (derotate true)
    "sweep_alone": [],       # with the sweep: parameters whose heads read the sweep's features alone, not the towers'
                             # (e.g. fx, fy, pitch): then they cannot depend on the scene's appearance
    "aspect_input": True,    # ugcl: the heads of K and the pitch read log(sy / sx) (the original width / height of an
                             # image stretched to the stored square; calib.json's scale)
    "square_pixels": True,   # fx = fy * sx / sy: the original pixels are square (CARLA; real cameras to ~0.1 %), so
                             # the stored fx follows from fy and the ingest's stretch (sx, sy); false: two free heads
}
ARCHITECTURE_KEYS = ("model", "backbone", "shared_towers", "head_hidden", "fusion", "derotate", "sweep",
                     "sweep_alone", "aspect_input", "square_pixels")
# what a checkpoint of an earlier stereocal, whose config lacks a key, was built with
LEGACY_ARCHITECTURE = {"sweep": False, "sweep_alone": [], "aspect_input": False, "square_pixels": False}
FUSIONS = ("late", "parallax")
# with fusion "parallax": what the towers predict (and the derotation uses), and what sees the parallax too
FROM_TOWERS = ("fx", "fy", "px", "py", "d", "pitch")
FROM_PARALLAX = ("b", "tx", "ty", "tz")
MODELS = ("ugcl", "deepfocal", "deephomo")
MODEL_LIMITS = {"model": MODELS, "backbone": BACKBONES, "fusion": ("auto", *FUSIONS), "head_hidden": "[1, 100000]",
                "derotate": ("auto", True, False), "sweep": ("auto", True, False)}


class ParamScaler(nn.Module):
    """Physical <-> normalised parameters with the manifest's label statistics (train split)."""

    def __init__(self, stats: dict):
        super().__init__()
        missing = [p for p in PARAMS if p not in stats]
        if missing:
            raise ValueError(f"label statistics lack {missing}")
        self.register_buffer("mean", torch.tensor([stats[p]["mean"] for p in PARAMS], dtype=torch.float32))
        std = torch.tensor([stats[p]["std"] for p in PARAMS], dtype=torch.float32)
        # a parameter constant over the training set (e.g. a fixed baseline) must not divide by zero
        self.register_buffer("std", torch.where(std > 1e-9, std, torch.ones_like(std)))

    def normalise(self, physical):
        return (physical - self.mean) / self.std

    def physical(self, normalised):
        return normalised * self.std + self.mean


class ParamHeads(nn.Module):
    """One small MLP per parameter (120-84-1 in the paper), a free 3x3 rotation head, and a σ head: one MLP of
    the same shape with a log-scale output per parameter (model/uncertainty.py).

    The σ head reads the features detached: its loss trains it alone, so the paper's heads, towers and losses
    learn exactly what they learn without it.
    """

    def __init__(self, features: int, hidden=(120, 84), names=PARAMS):
        super().__init__()

        def mlp(out):
            layers, cin = [], features
            for h in hidden:
                layers += [nn.Linear(cin, h), nn.ReLU(inplace=True)]
                cin = h
            return nn.Sequential(*layers, nn.Linear(cin, out))

        self.heads = nn.ModuleList(mlp(1) for _ in names)
        self.rotation = mlp(9)
        # drawn from a fork of the RNG: every other weight starts as it did before the σ heads existed, so a
        # seed trains the paper's network to the same weights with and without them
        with torch.random.fork_rng(devices=[]):
            self.log_scale = mlp(len(names))

    def forward(self, f):
        params = torch.cat([h(f) for h in self.heads], -1)
        # start at A, the world-to-optical rotation of a level camera, plus a learned correction
        base = torch.tensor(camera.FLU_TO_OPTICAL, device=f.device, dtype=f.dtype)
        return {"params": params, "log_scale": floor_log_scale(self.log_scale(f.detach())),
                "rotation": base + self.rotation(f).view(-1, 3, 3)}


# the heads of K and the pitch read log(sy / sx), the original image's width / height when the ingest stretched it to
# a square: a squeezed 16:9 image looks like a square one of a larger horizontal FoV, and only this tells them apart.
# Repeated: one input among thousands would start with a negligible weight
ASPECT_COPIES = 16


def aspect_input(batch: dict, like: torch.Tensor, copies: int) -> torch.Tensor:
    """(B, copies) copies of log(sy / sx) from batch["scale"] (B,2); zeros for a batch without it."""
    scale = batch.get("scale")
    if scale is None or copies == 0:
        return like.new_zeros(len(like), copies)
    return torch.log(scale[:, 1] / scale[:, 0]).to(like.dtype)[:, None].expand(-1, copies)


class StereoNet(nn.Module):
    """The paper's network: a tower per image (shared or separate weights), features concatenated, heads.

    fusion "parallax" (beyond the paper): the towers' heads predict K and the pitch, which derotate the
    right image for model/parallax.py; the heads of b and t see the towers' and the parallax features.
    sweep (beyond the paper): model/sweep.py's features of the pair's rotation join the towers' features in
    the heads of K and the pitch (with late fusion: in every head); the heads of `sweep_alone` read them alone.
    """

    def __init__(self, backbone: str, shared: bool, weights: str, hidden, fusion: str = "late",
                 scaler: ParamScaler | None = None, derotate: bool = True, sweep: bool = False,
                 sweep_alone: tuple = (), aspect: bool = False):
        super().__init__()
        self.left = build_backbone(backbone, weights or None)
        self.right = self.left if shared else build_backbone(backbone, weights or None)
        towers = 2 * self.left.features
        self.sweep = RotationSweep() if sweep else None
        self.aspect = ASPECT_COPIES if aspect else 0
        first = towers + (self.sweep.features if sweep else 0) + self.aspect
        names = PARAMS if fusion == "late" else FROM_TOWERS
        tower_names = tuple(p for p in names if p not in sweep_alone)
        self.alone = ParamHeads(self.sweep.features + self.aspect, hidden, tuple(sweep_alone)) if sweep_alone else None
        self.register_buffer("first_order", torch.tensor([(tower_names + tuple(sweep_alone)).index(p) for p in names]),
                             persistent=False)
        if fusion == "late":
            self.heads, self.parallax = ParamHeads(first, hidden, tower_names), None
        else:
            self.heads = ParamHeads(first, hidden, tower_names)
            self.scaler, self.parallax = scaler, ParallaxBranch(derotate)
            self.parallax_heads = ParamHeads(towers + self.parallax.features, hidden, FROM_PARALLAX)
            self.register_buffer("order", torch.tensor([(FROM_TOWERS + FROM_PARALLAX).index(p) for p in PARAMS]),
                                 persistent=False)

    def forward(self, batch):
        f = torch.cat([self.left(batch["left"]), self.right(batch["right"])], -1)
        aspect = aspect_input(batch, f, self.aspect)
        if self.sweep is None:
            out = self.heads(torch.cat([f, aspect], -1))
        else:
            s = self.sweep(batch["left"], batch["right"])
            out = self.heads(torch.cat([f, s, aspect], -1))
            if self.alone is not None:
                alone = self.alone(torch.cat([s, aspect], -1))
                out = {"params": torch.cat([out["params"], alone["params"]], -1)[:, self.first_order],
                       "log_scale": torch.cat([out["log_scale"], alone["log_scale"]], -1)[:, self.first_order],
                       "rotation": out["rotation"]}
        if self.parallax is None:
            return out
        # the derotation uses the towers' K and pitch, detached (the zero slots, b and t, are not read)
        first = torch.cat([out["params"], out["params"].new_zeros(len(f), len(FROM_PARALLAX))], -1)[:, self.order]
        p = {name: v for name, v in zip(PARAMS, self.scaler.physical(first.detach().float()).unbind(-1))}
        K = camera.intrinsics_matrix(p["fx"].clamp_min(1.0), p["fy"].clamp_min(1.0), p["px"], p["py"])
        g = self.parallax(batch["left"], batch["right"], K, p["pitch"])
        # the towers' features are context here, not trained by it: the towers learn K, d and pitch, the branch b and t
        second = self.parallax_heads(torch.cat([f.detach(), g], -1))
        return {"params": torch.cat([out["params"], second["params"]], -1)[:, self.order],
                "log_scale": torch.cat([out["log_scale"], second["log_scale"]], -1)[:, self.order],
                "rotation": out["rotation"]}


class DeepFocal(nn.Module):
    """DeepFocal (single-image regression, AlexNet-like) on the left image, heads widened to ten parameters."""

    def __init__(self, hidden):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(3, 64, 11, 4, 2), nn.ReLU(inplace=True), nn.MaxPool2d(3, 2),
            nn.Conv2d(64, 192, 5, 1, 2), nn.ReLU(inplace=True), nn.MaxPool2d(3, 2),
            nn.Conv2d(192, 384, 3, 1, 1), nn.ReLU(inplace=True), nn.Conv2d(384, 256, 3, 1, 1), nn.ReLU(inplace=True),
            nn.Conv2d(256, 256, 3, 1, 1), nn.ReLU(inplace=True), nn.AdaptiveAvgPool2d(3), nn.Flatten(),
            nn.Linear(256 * 9, 1024), nn.ReLU(inplace=True))
        self.heads = ParamHeads(1024, hidden)

    def forward(self, batch):
        return self.heads(self.body(batch["left"]))


class DeepHomo(nn.Module):
    """DeepHomo (stacked grayscale pair, 10-layer VGG-like: 8 conv + 2 FC), heads widened to ten parameters."""

    def __init__(self, hidden):
        super().__init__()
        chans = [2, 64, 64, 64, 64, 128, 128, 128, 128]
        layers = []
        for i in range(8):
            layers.append(conv_bn(chans[i], chans[i + 1], 3, 1))
            if i % 2 == 1:
                layers.append(nn.MaxPool2d(2))
        self.body = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(3), nn.Flatten(), nn.Linear(128 * 9, 1024),
                                  nn.ReLU(inplace=True), nn.Linear(1024, 1024), nn.ReLU(inplace=True))
        self.heads = ParamHeads(1024, hidden)

    def forward(self, batch):
        return self.heads(self.body(torch.cat([grey(batch["left"]), grey(batch["right"])], 1) * 2 - 1))


def tie_focal_lengths(out: dict, ratio: torch.Tensor, scaler: ParamScaler) -> dict:
    """The network's output with fx = fy * ratio (and fx's Laplace scale fy's times ratio), in its normalised space.

    Args:
        out: {"params": (B,10), "log_scale": (B,10), ...} normalised by `scaler`; ratio: (B,) sx / sy, the stored
        fx / fy of square original pixels stretched by (sx, sy) (a batch without "scale": 1).
    """
    i, j = PARAMS.index("fx"), PARAMS.index("fy")
    mean, std = scaler.mean.to(ratio.dtype), scaler.std.to(ratio.dtype)
    fy = out["params"][:, j] * std[j] + mean[j]
    params, log_scale = out["params"].clone(), out["log_scale"].clone()
    params[:, i] = (fy * ratio - mean[i]) / std[i]
    log_scale[:, i] = out["log_scale"][:, j] + torch.log(ratio * std[j] / std[i])
    return {**out, "params": params, "log_scale": log_scale}


class CalibrationModel(nn.Module):
    """A network plus the label scaler it predicts in; `architecture` identifies it for checkpoints."""

    def __init__(self, net: nn.Module, scaler: ParamScaler, architecture: dict):
        super().__init__()
        self.net = net
        self.scaler = scaler
        self.architecture = architecture
        self.square_pixels = bool(architecture.get("square_pixels"))
        # per-parameter factor on the σ heads' output, fitted after training on the selection split (pipeline/
        # train.calibrate_sigma): heads fitted to training errors are too sure of held-out ones. 1 until then
        self.register_buffer("sigma_scale", torch.ones(len(PARAMS)))

    def forward(self, batch):
        out = self.net(batch)
        if self.square_pixels:
            scale = batch.get("scale")
            ratio = torch.ones(len(out["params"]), device=out["params"].device) if scale is None else \
                scale[:, 0] / scale[:, 1]
            out = tie_focal_lengths(out, ratio.to(out["params"].dtype), self.scaler)
        return out

    def predict_with_sigma(self, batch) -> dict:
        """{"params": (B,10), "sigma": (B,10)} in physical units: the values and the standard deviation of each
        one's predicted Laplace (√2 · scale · the label std; model/uncertainty.py)."""
        out = self.forward(batch)
        return {"params": self.scaler.physical(out["params"]),
                "sigma": STD_PER_SCALE * torch.exp(out["log_scale"]) * self.scaler.std * self.sigma_scale}


class CheckpointError(ValueError):
    """A checkpoint file that cannot be read, or weights that do not fit the model built for them; the message
    names the file."""


def read_checkpoint(path: Path, required: tuple = ()) -> dict:
    """The dict a stereocal checkpoint file holds, read with torch's weights_only unpickler (a pickle naming any
    other global is refused), with `required` keys present; CheckpointError naming the file otherwise."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no checkpoint")
    if not path.is_file():
        raise CheckpointError(f"{path}: not a checkpoint file (a {'folder' if path.is_dir() else 'special file'})")
    if path.stat().st_size == 0:
        raise CheckpointError(f"{path}: empty file, not a checkpoint")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:   # torch raises RuntimeError, EOFError, IndexError, pickle errors for a damaged file
        refused = re.search(r"WeightsUnpickler error: (.*?)(?: was not an allowed|$)", str(err), re.M)
        if isinstance(err, pickle.UnpicklingError) and refused:   # the globals a malicious pickle needs
            raise CheckpointError(f"{path}: refused: its pickle holds more than tensors and plain containers "
                                  f"(torch weights_only: {refused.group(1)})") from None
        reason = re.split(r"\.\s", str(err), maxsplit=1)[0]
        raise CheckpointError(f"{path}: not a readable checkpoint: truncated, damaged or not a torch file "
                              f"({type(err).__name__}: {reason})") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: not a stereocal checkpoint (holds a {type(state).__name__}, not a dict)")
    missing = [k for k in required if k not in state]
    if missing:
        raise CheckpointError(f"{path}: not a stereocal checkpoint of this version: no field(s) {missing}")
    if "model" in required and not isinstance(state["model"], dict):
        raise CheckpointError(f"{path}: field 'model' is a {type(state['model']).__name__}, not a state dict")
    return state


def load_weights(model: CalibrationModel, state: dict, source) -> None:
    """load_state_dict, with a clear error naming `source` for weights that do not fit (a checkpoint made before
    the σ heads existed, another architecture, tensors of other shapes)."""
    if not isinstance(state, dict):
        raise CheckpointError(f"{source}: field 'model' is a {type(state).__name__}, not a state dict")
    if "sigma_scale" not in state:   # trained before σ was rescaled after training: its heads' σ as they are
        state = {**state, "sigma_scale": torch.ones(len(PARAMS))}
    missing = [k for k in model.state_dict() if k not in state]
    if missing and all(".log_scale." in k for k in missing):
        raise CheckpointError(f"{source}: a checkpoint without σ heads (made before per-parameter uncertainty; "
                              f"no {missing[0]!r}): train it again")
    try:
        model.load_state_dict(state)
    except (RuntimeError, TypeError, ValueError, AttributeError) as err:
        raise CheckpointError(f"{source}: field 'model': weights that do not fit this model "
                              f"({str(err).splitlines()[0]}...)") from err


def model_config(overrides: dict) -> dict:
    config = merge_settings(MODEL_DEFAULTS, overrides, MODEL_LIMITS, "model config")
    if config["fusion"] == "auto":
        config["fusion"] = "parallax" if config["model"] == "ugcl" else "late"
    if config["fusion"] != "late" and config["model"] != "ugcl":
        raise ValueError(f"fusion {config['fusion']!r} is for the two-tower ugcl model, not {config['model']!r}")
    if config["sweep"] == "auto":
        config["sweep"] = config["model"] == "ugcl" and config["derotate"] is True
    if config["sweep"] and config["model"] != "ugcl":
        raise ValueError(f"sweep is for the two-tower ugcl model, not {config['model']!r}")
    alone = config["sweep_alone"]
    if not (isinstance(alone, list) and all(p in FROM_TOWERS for p in alone) and len(set(alone)) == len(alone)):
        raise ValueError(f"sweep_alone must be a list of distinct parameters of {FROM_TOWERS}, got {alone!r}")
    if alone and not config["sweep"]:
        raise ValueError(f"sweep_alone {alone} needs the sweep (sweep is {config['sweep']!r})")
    return config


def build_model(config: dict, stats: dict) -> CalibrationModel:
    """A model from its config (MODEL_DEFAULTS keys) and the manifest's label statistics."""
    config = model_config(config)
    hidden = tuple(config["head_hidden"])
    scaler = ParamScaler(stats)
    if config["model"] == "ugcl":
        net = StereoNet(config["backbone"], config["shared_towers"], config["weights"], hidden, config["fusion"],
                        scaler, config["derotate"] is not False, config["sweep"], tuple(config["sweep_alone"]),
                        config["aspect_input"])
    elif config["model"] == "deepfocal":
        net = DeepFocal(hidden)
    else:
        net = DeepHomo(hidden)
    architecture = {k: config[k] for k in ARCHITECTURE_KEYS}
    if config["model"] != "ugcl":
        architecture["backbone"] = config["model"]
    return CalibrationModel(net, scaler, {**architecture, "params": list(PARAMS)})
