"""The parallax branch (beyond the paper): what the pair says about the baseline and the translation.

Parallax, the image displacement that depends on depth, is the one cue for b and t in a stereo pair;
pooled per-image features (the paper's late fusion) cannot express a displacement between the images.
The branch rotates the right image into the left camera's orientation with the network's own prediction
of K and the relative pitch (model.camera.rotation_homography), so what remains between the two is
parallax (plus the prediction's error), measures it densely by block matching, and runs a small CNN
over the displacement field. Measured on rendered CVGL rigs, see bench/parallax_probe.py and the README.
"""

from __future__ import annotations

import torch
from torch import nn

from model import camera
from model.backbones import conv_bn


def grey(images: torch.Tensor) -> torch.Tensor:
    """(B,3,H,W) RGB in [0,1] to (B,1,H,W) luma (ITU-R BT.601)."""
    if images.dim() != 4 or images.shape[1] != 3:
        raise ValueError(f"expected (B,3,H,W) images, got {tuple(images.shape)}")
    return (0.299 * images[:, 0] + 0.587 * images[:, 1] + 0.114 * images[:, 2]).unsqueeze(1)


def box_mean(x: torch.Tensor, patch: int) -> torch.Tensor:
    """(..., H, W) -> (..., H - patch + 1, W - patch + 1): the mean of each patch x patch window (no padding).

    Separable sums of shifted slices: on the (B, candidates, H, W) cost volume of block_match, 3x faster on
    the CPU than avg_pool2d, whose (patch, 1) and (1, patch) kernels took half of a 48 px training step.
    """
    h, w = x.shape[-2] - patch + 1, x.shape[-1] - patch + 1
    rows = x[..., :h, :].clone()
    for k in range(1, patch):
        rows += x[..., k:k + h, :]
    out = rows[..., :w].clone()
    for k in range(1, patch):
        out += rows[..., k:k + w]
    return out / (patch * patch)


def local_mean(x: torch.Tensor, patch: int) -> torch.Tensor:
    """(B,C,H,W) -> (B,C,H,W): the mean of the odd patch x patch window around each pixel, the border replicated
    (so that it is not an edge)."""
    return box_mean(nn.functional.pad(x, (patch // 2,) * 4, mode="replicate"), patch)


def block_match(left: torch.Tensor, right: torch.Tensor, radius: int, patch: int = 5,
                temperature: float = 0.05) -> torch.Tensor:
    """Dense displacement left -> right: normalised cross-correlation of grey patches, soft-argmax over a window.

    Args:
        left, right: (B,1,H,W) grey images.
        radius: search radius in pixels, both axes ((2 radius + 1)^2 candidates).
        patch: side of the square patch; temperature: of the softmax over the candidates' NCC.
    Returns:
        (B,3,H,W): displacement (du, dv) in pixels such that left(u, v) ~ right(u + du, v + dv), and the
        peak probability of the soft-argmax (a confidence in (0, 1]).
    """
    if left.shape != right.shape or left.dim() != 4 or left.shape[1] != 1:
        raise ValueError(f"expected two equal (B,1,H,W) images, got {tuple(left.shape)} and {tuple(right.shape)}")

    def standardise(x):
        mean = local_mean(x, patch)
        return (x - mean) / (local_mean((x - mean) ** 2, patch).sqrt() + 1e-2)

    h, w = left.shape[-2:]
    zl = standardise(left)
    zr = nn.functional.pad(standardise(right), (radius,) * 4)
    offsets = [(dy, dx) for dy in range(-radius, radius + 1) for dx in range(-radius, radius + 1)]
    cost = local_mean(torch.cat([zl * zr[:, :, radius + dy:radius + dy + h, radius + dx:radius + dx + w]
                                 for dy, dx in offsets], 1), patch)
    prob = torch.softmax(cost / temperature, 1)
    off = torch.tensor(offsets, dtype=prob.dtype, device=prob.device)
    dv = (prob * off[:, 0].view(1, -1, 1, 1)).sum(1, keepdim=True)
    du = (prob * off[:, 1].view(1, -1, 1, 1)).sum(1, keepdim=True)
    return torch.cat([du, dv, prob.amax(1, keepdim=True)], 1)


class ParallaxBranch(nn.Module):
    """Derotate with the predicted K and pitch, block-match, CNN over (du, dv, confidence, valid, left grey).

    Args:
        derotate: False for rectified pairs (Daimler), whose pitch is not a rotation between the views.
        work_size: images larger than this (px) are matched at this size (area-resized), smaller as they are.
        radius: search radius as a fraction of the matched size (0.1: +-6 px at 64 px).
        width: channels of the first conv of the CNN over the displacement field.
    Gradients do not flow through the derotation (the caller passes a detached prediction: its heads learn
    from their own loss terms), and block matching has no parameters.
    """

    def __init__(self, derotate: bool = True, work_size: int = 64, radius: float = 0.1, width: int = 32):
        super().__init__()
        self.derotate = derotate
        self.work_size, self.radius = work_size, radius
        self.body = nn.Sequential(conv_bn(5, width, 3, 2), conv_bn(width, 2 * width, 3, 1),
                                  conv_bn(2 * width, 2 * width, 3, 2), conv_bn(2 * width, 4 * width, 3, 2),
                                  nn.AdaptiveAvgPool2d(4), nn.Flatten())
        self.features = 4 * width * 16

    def displacement(self, left: torch.Tensor, right: torch.Tensor, K: torch.Tensor, pitch: torch.Tensor) -> torch.Tensor:
        """(B,5,S,S): du/radius, dv/radius, confidence, valid, left grey at the matched size S.

        Args:
            left, right: (B,3,H,W) images in [0,1]; K: (B,3,3) of both cameras; pitch: (B,) relative pitch, rad.
        """
        with torch.no_grad():
            g_left, g_right = grey(left.float()), grey(right.float())
            valid = torch.ones_like(g_right)
            if self.derotate:
                H = camera.rotation_homography(K.float(), camera.relative_optical_rotation(pitch.float()))
                g_right, valid = camera.warp_by_homography(g_right, H)
            size = min(self.work_size, left.shape[-1])
            if size != left.shape[-1] or left.shape[-2] != left.shape[-1]:
                g_left, g_right, valid = (nn.functional.interpolate(x, size=(size, size), mode="area")
                                          for x in (g_left, g_right, valid))
            radius = max(1, round(self.radius * size))
            flow = block_match(g_left, g_right, radius)
            # displacements in units of the radius, so the CNN's input does not depend on the image size
            return torch.cat([flow[:, :2] / radius, flow[:, 2:], valid, g_left], 1)

    def forward(self, left, right, K, pitch):
        return self.body(self.displacement(left, right, K, pitch).to(left.dtype))
