"""Image towers: a plain-torch CNN for the CPU, and torchvision's Inception-v3 / ResNet-18 when installed.

Every backbone maps (B,3,H,W) images in [0,1] to (B,F) features and has
`features` (F). Pretrained weights load only from a local file.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class Normalise(nn.Module):
    """Images in [0,1] to ImageNet-normalised values."""

    def __init__(self):
        super().__init__()
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, x):
        return (x - self.mean) / self.std


def conv_bn(cin: int, cout: int, kernel: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, kernel, stride, kernel // 2, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


def edge_orientation(images: torch.Tensor, contrast: float = 0.05) -> torch.Tensor:
    """(B,3,H,W) images in [0,1] to (B,2,H,W): m (cos 2φ, sin 2φ) of the grey gradient, φ its direction and
    m = |g| / (|g| + contrast) in [0, 1): where the edges are and which way they run, whatever their colour or
    contrast (φ and φ + π are the same line, hence 2φ)."""
    grey = (0.299 * images[:, 0] + 0.587 * images[:, 1] + 0.114 * images[:, 2]).unsqueeze(1)
    padded = nn.functional.pad(grey, (1, 1, 1, 1), mode="replicate")
    gx = (padded[..., 1:-1, 2:] - padded[..., 1:-1, :-2]) / 2
    gy = (padded[..., 2:, 1:-1] - padded[..., :-2, 1:-1]) / 2
    norm = (gx * gx + gy * gy).clamp_min(1e-12)
    m = norm.sqrt() / (norm.sqrt() + contrast)
    return torch.cat([m * (gx * gx - gy * gy) / norm, m * 2 * gx * gy / norm], 1)


class SmallCNN(nn.Module):
    """Plain CNN, the CPU default: six conv blocks (five strided) and a 2x2 spatial pool.

    The pool keeps a coarse layout (where the horizon and the road are), which
    calibration needs and a global average would throw away. orientation: two more input channels, the edges'
    orientation field (edge_orientation), a cue of vanishing points that holds for any texture and colour.
    """

    def __init__(self, width: int = 32, pool: int = 2, orientation: bool = False):
        super().__init__()
        w = width
        self.orientation = orientation
        self.body = nn.Sequential(Normalise(), conv_bn(5 if orientation else 3, w, 5, 2), conv_bn(w, 2 * w, 3, 2),
                                  conv_bn(2 * w, 4 * w, 3, 2), conv_bn(4 * w, 4 * w, 3, 1), conv_bn(4 * w, 8 * w, 3, 2),
                                  conv_bn(8 * w, 8 * w, 3, 2), nn.AdaptiveAvgPool2d(pool), nn.Flatten())
        self.features = 8 * w * pool * pool

    def forward(self, x):
        if not self.orientation:
            return self.body(x)
        return self.body[1:](torch.cat([self.body[0](x), edge_orientation(x)], 1))


class TorchvisionTower(nn.Module):
    """torchvision's Inception-v3 or ResNet-18 without its classifier; features from the global pool."""

    def __init__(self, name: str, weights: str | None = None):
        super().__init__()
        try:
            import torchvision
        except ImportError as err:  # optional extra
            raise RuntimeError(f"backbone '{name}' needs torchvision, which is not installed "
                               "(pip install stereocal[vision]); the CPU default is backbone 'small'") from err
        if name == "inception_v3":
            net = torchvision.models.inception_v3(weights=None, aux_logits=False, init_weights=True)
            self.features = net.fc.in_features
        else:
            net = torchvision.models.resnet18(weights=None)
            self.features = net.fc.in_features
        net.fc = nn.Identity()
        if weights:
            load_local_weights(net, weights)
        self.net = net
        self.normalise = Normalise()
        self.min_size = 75 if name == "inception_v3" else 32

    def forward(self, x):
        if min(x.shape[-2:]) < self.min_size:
            x = nn.functional.interpolate(x, size=(self.min_size, self.min_size), mode="bilinear", align_corners=False)
        return self.net(self.normalise(x))


def load_local_weights(module: nn.Module, path: str) -> None:
    """Load a state dict from a local file (never a download); unexpected or missing keys are errors."""
    file = Path(path)
    if not file.exists():
        raise FileNotFoundError(f"{file}: pretrained weights file not found (weights load only from a local file)")
    state = torch.load(file, map_location="cpu", weights_only=True)
    state = {k: v for k, v in state.items() if not k.startswith(("fc.", "AuxLogits."))}
    missing, unexpected = module.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.startswith("fc.")]
    if missing or unexpected:
        raise ValueError(f"{file}: weights do not fit the backbone (missing {missing[:5]}, unexpected "
                         f"{unexpected[:5]})")


BACKBONES = ("small", "resnet18", "inception_v3")


def build_backbone(name: str, weights: str | None = None, orientation: bool = False) -> nn.Module:
    if orientation and name != "small":
        raise ValueError(f"orientation channels are an input of the small backbone, not of {name!r}")
    if name == "small":
        tower = SmallCNN(orientation=orientation)
        if weights:
            load_local_weights(tower, weights)
        return tower
    if name in ("resnet18", "inception_v3"):
        return TorchvisionTower(name, weights)
    raise ValueError(f"unknown backbone {name!r}; choose from {BACKBONES}")
