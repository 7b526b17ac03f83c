"""Photometric augmentation of training pairs: appearance changes, the geometry exact.

Nothing here moves a pixel: no crop, flip, scale or warp, so every label (K, the pose, disparity, reference
pixels) stays true. Changes are drawn per pair (the scene's light, the camera model's colour response) and
per image (two sensors of one rig differ a little in gain, colour and noise).
"""

from __future__ import annotations

import torch

from model.config import merge_settings

# Defaults of augment_pair; one comment per key. Unknown keys are errors. (lo, hi): uniform ranges.
AUGMENT_DEFAULTS = {
    "gain": (0.6, 1.5),            # exposure of the pair (multiplies the image)
    "gain_image": (0.9, 1.1),      # and of each image on top
    "gamma": (0.7, 1.4),           # tone curve of the pair
    "contrast": (0.7, 1.3),        # around each image's mean
    "colour": (0.85, 1.15),        # per-channel gain of the pair
    "colour_image": (0.97, 1.03),  # and of each image
    "channel_shuffle": 0.2,        # probability that the pair's RGB channels are permuted (hue is not a cue)
    "grey": 0.1,                   # probability that the pair is made grey
    "blur": 0.3,                   # probability of a blur of each image (a mix with its 3x3 Gaussian blur)
    "noise": (0.0, 0.02),          # std of Gaussian noise per image, images in [0, 1]
}
AUGMENT_LIMITS = {"gain": "(0, inf)", "gain_image": "(0, inf)", "gamma": "(0, inf)", "contrast": "[0, inf)",
                  "colour": "(0, inf)", "colour_image": "(0, inf)", "channel_shuffle": "[0, 1]", "grey": "[0, 1]",
                  "blur": "[0, 1]", "noise": "[0, inf)"}


def _uniform(shape, bounds, like):
    lo, hi = bounds
    return torch.empty(shape, dtype=like.dtype, device=like.device).uniform_(lo, hi)


def _blur3(x: torch.Tensor) -> torch.Tensor:
    k = torch.tensor([0.25, 0.5, 0.25], dtype=x.dtype, device=x.device)
    kernel = (k[:, None] * k[None, :]).expand(x.shape[1], 1, 3, 3)
    return torch.nn.functional.conv2d(torch.nn.functional.pad(x, (1, 1, 1, 1), mode="replicate"), kernel,
                                      groups=x.shape[1])


def augment_pair(left: torch.Tensor, right: torch.Tensor, settings: dict | None = None) -> tuple[torch.Tensor, ...]:
    """Photometrically augmented copies of a batch of pairs (B,3,H,W) in [0,1], drawn from torch's RNG.

    Convention: the same draw of the pair's settings applies to both images of a pair; "_image" settings
    and the noise are drawn for each image.
    """
    if left.shape != right.shape or left.dim() != 4 or left.shape[1] != 3:
        raise ValueError(f"expected two equal (B,3,H,W) batches, got {tuple(left.shape)} and {tuple(right.shape)}")
    s = merge_settings(AUGMENT_DEFAULTS, settings, AUGMENT_LIMITS, "augment")
    b = len(left)
    pair = {"gain": _uniform((b, 1, 1, 1), s["gain"], left), "gamma": _uniform((b, 1, 1, 1), s["gamma"], left),
            "contrast": _uniform((b, 1, 1, 1), s["contrast"], left),
            "colour": _uniform((b, 3, 1, 1), s["colour"], left),
            "grey": torch.rand(b, 1, 1, 1, device=left.device) < s["grey"],
            # a random permutation per pair (argsort of uniforms), the identity for the pairs not shuffled
            "perm": torch.where(torch.rand(b, 1, device=left.device) < s["channel_shuffle"],
                                torch.rand(b, 3, device=left.device).argsort(1),
                                torch.arange(3, device=left.device).expand(b, 3))}
    out = []
    for x in (left, right):
        x = torch.gather(x, 1, pair["perm"][:, :, None, None].expand_as(x))
        x = torch.where(pair["grey"], x.mean(1, keepdim=True).expand_as(x), x)
        x = x.clamp(0, 1) ** pair["gamma"]
        mean = x.mean((1, 2, 3), keepdim=True)
        x = (x - mean) * pair["contrast"] + mean
        x = x * pair["gain"] * _uniform((b, 1, 1, 1), s["gain_image"], x)
        x = x * pair["colour"] * _uniform((b, 3, 1, 1), s["colour_image"], x)
        mix = (torch.rand(b, 1, 1, 1, device=x.device) < s["blur"]) * torch.rand(b, 1, 1, 1, device=x.device)
        x = x + mix * (_blur3(x) - x)
        x = x + torch.randn_like(x) * _uniform((b, 1, 1, 1), s["noise"], x)
        out.append(x.clamp(0, 1))
    return out[0], out[1]
