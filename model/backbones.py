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


class SmallCNN(nn.Module):
    """Plain CNN, the CPU default: six conv blocks (five strided) and a 2x2 spatial pool.

    The pool keeps a coarse layout (where the horizon and the road are), which
    calibration needs and a global average would throw away.
    """

    def __init__(self, width: int = 32, pool: int = 2):
        super().__init__()
        w = width
        self.body = nn.Sequential(Normalise(), conv_bn(3, w, 5, 2), conv_bn(w, 2 * w, 3, 2), conv_bn(2 * w, 4 * w, 3, 2),
                                  conv_bn(4 * w, 4 * w, 3, 1), conv_bn(4 * w, 8 * w, 3, 2), conv_bn(8 * w, 8 * w, 3, 2),
                                  nn.AdaptiveAvgPool2d(pool), nn.Flatten())
        self.features = 8 * w * pool * pool

    def forward(self, x):
        return self.body(x)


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


def build_backbone(name: str, weights: str | None = None) -> nn.Module:
    if name == "small":
        tower = SmallCNN()
        if weights:
            load_local_weights(tower, weights)
        return tower
    if name in ("resnet18", "inception_v3"):
        return TorchvisionTower(name, weights)
    raise ValueError(f"unknown backbone {name!r}; choose from {BACKBONES}")
