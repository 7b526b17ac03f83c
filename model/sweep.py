"""The rotation sweep (beyond the paper): what the pair says about the focal length and the relative pitch.

A relative pitch between the two cameras maps the far scene of one image onto the other by the rotation
homography G = K R(θ) K^-1 (model.camera.rotation_homography), and its shape depends on the focal length:
at θ = 15° the right image is the left one shifted by fy tan θ, stretched and keystoned by an amount that
only the right fy explains. That cue is geometry, not appearance: it holds for any texture, colour, town or
real camera, which the towers' pooled appearance features do not (they learn what a focal length *looks
like* in the training renders).

The sweep tests a fixed grid of (fy, θ) hypotheses: it warps the right image by each hypothesis's G and
scores the agreement with the left image by zero-normalised cross-correlation of their high-passed grey
images, in a few image cells (near scene with parallax spoils some cells, far scene aligns in others). The
score volume (cells, fy, θ) goes through a small CNN; its features join the towers' features in the heads
of K and the pitch. The grid and the warps do not depend on the sample, so they are built once; the sweep
has no parameters, and a pair with θ = 0 (a rectified rig) gives a flat score along fy: then the heads
have to fall back on the towers' cues, and they learn to.

Convention: square pixels are not assumed: only fy enters G for a rotation about the camera's x axis
(u' - cx = (u - cx) / (sin θ ry + cos θ), ry = (v - cy) / fy). The principal point is the image centre, as
in the renders and in CVGL; θ is the right camera's pitch relative to the left, positive looks down
(model.camera.relative_optical_rotation).
"""

from __future__ import annotations

import math
import warnings

import torch
from torch import nn

from model import camera
from model.backbones import conv_bn
from model.config import merge_settings
from model.parallax import grey, local_mean

# Defaults of RotationSweep; one comment per key.
SWEEP_DEFAULTS = {
    "work_size": 32,                 # px: images are area-resized to this square before the sweep (CPU cost)
    "focal_range": (0.2, 3.4),       # hypotheses of fy / H (image height): a square's FoV 17-136 deg; a 16:9 image
                                     # stretched to a square: 30 deg at 3.3
    "focal_steps": 14,               # log-spaced fy hypotheses, 1.24 apart
    "pitch_range_deg": (-40.0, 40.0),  # relative pitch hypotheses, deg (CVGL's rigs: -30..30)
    "pitch_steps": 25,               # 3.3 deg apart
    "cells": 2,                      # the score is kept per cell of a cells x cells grid over the left image
    "width": 32,                     # channels of the first conv over the score volume
}
SWEEP_LIMITS = {"work_size": "[4, 1024]", "focal_range": "(0, inf)", "focal_steps": "[1, 1000]",
                "pitch_range_deg": "(-90, 90)", "pitch_steps": "[1, 1000]", "cells": "[1, 64]", "width": "[1, 4096]"}


def sweep_homographies(size: int, focal: torch.Tensor, pitch: torch.Tensor) -> torch.Tensor:
    """Rotation homographies of every (fy, θ) hypothesis for a square image of `size` px, centred principal point.

    Args:
        focal: (F,) fy in pixels; pitch: (P,) relative pitch in radians.
    Returns:
        (F*P,3,3), hypothesis (i, j) at row i * P + j: from left pixels to right pixels.
    """
    f = focal.repeat_interleave(len(pitch))
    c = torch.full_like(f, (size - 1) / 2.0)
    K = camera.intrinsics_matrix(f, f, c, c)
    return camera.rotation_homography(K, camera.relative_optical_rotation(pitch.repeat(len(focal))))


def high_pass(images: torch.Tensor) -> torch.Tensor:
    """(B,1,H,W) grey minus its 5x5 box blur: edges and texture, not the sky's gradient or the exposure."""
    return images - local_mean(images, 5)


def bilinear_matrix(grid: torch.Tensor, valid: torch.Tensor, size: int) -> torch.Tensor:
    """grid_sample (bilinear, zeros padding, align_corners=False) of a square image as one sparse matrix.

    Args:
        grid: (N,S,S,2) sampling grids; valid: (N,S,S) output pixels kept (the others are zero rows).
    Returns:
        (N*S*S, S*S) sparse CSR: row (n, y, x) holds the bilinear weights of output pixel (x, y) of grid n, so that
        `matrix @ image.view(S*S)` equals grid_sample's output, masked by valid.
    """
    x = (grid[..., 0] + 1) * size / 2 - 0.5
    y = (grid[..., 1] + 1) * size / 2 - 0.5
    x0, y0 = x.floor(), y.floor()
    row = torch.arange(x.numel()).view(x.shape)
    rows, cols, weights = [], [], []
    for dx in (0, 1):
        for dy in (0, 1):
            xi, yi = x0 + dx, y0 + dy
            w = (1 - (x - xi).abs()) * (1 - (y - yi).abs())
            keep = (xi >= 0) & (xi < size) & (yi >= 0) & (yi < size) & (w > 0) & valid.bool()
            rows.append(row[keep])
            cols.append((yi * size + xi)[keep].long())
            weights.append(w[keep])
    index = torch.stack([torch.cat(rows), torch.cat(cols)])
    matrix = torch.sparse_coo_tensor(index, torch.cat(weights).float(), (x.numel(), size * size),
                                     check_invariants=True)
    with warnings.catch_warnings():   # torch calls its CSR support beta; a product with a dense matrix is all we use
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        return matrix.coalesce().to_sparse_csr()


def cell_indicator(size: int, cells: int) -> torch.Tensor:
    """(S*S, cells*cells) one-hot: which cell of a cells x cells grid each pixel of a square image lies in."""
    band = torch.arange(size) * cells // size
    cell = (band[:, None] * cells + band[None, :]).reshape(-1)
    return nn.functional.one_hot(cell, cells * cells).float()


class RotationSweep(nn.Module):
    """Score volume over (fy, θ) hypotheses and a CNN over it; `features` outputs per pair."""

    def __init__(self, **settings):
        super().__init__()
        s = merge_settings(SWEEP_DEFAULTS, settings, SWEEP_LIMITS, "sweep")
        self.size, self.cells = s["work_size"], s["cells"]
        lo, hi = s["focal_range"]
        ratios = torch.logspace(math.log10(lo), math.log10(hi), s["focal_steps"], dtype=torch.float64)
        pitch = torch.deg2rad(torch.linspace(*s["pitch_range_deg"], s["pitch_steps"], dtype=torch.float64))
        G = sweep_homographies(self.size, ratios * self.size, pitch)
        # the sampling grid of every hypothesis, built once: it does not depend on the pair
        grid, valid = camera.homography_grid(G, self.size, self.size)
        valid = valid[:, 0]
        cells = cell_indicator(self.size, self.cells)                                   # (S²,C)
        # built once, as they do not depend on the pair: the warps as one sparse matrix, and per hypothesis the
        # valid pixels of each cell (for the left image's moments: Σ w l = l @ inside)
        warp = bilinear_matrix(grid, valid, self.size)                                  # (N·S², S²)
        # kept as its three dense CSR arrays: a sparse buffer would not survive deepcopy or DDP's broadcast
        self.register_buffer("warp_rows", warp.crow_indices(), persistent=False)
        self.register_buffer("warp_cols", warp.col_indices(), persistent=False)
        self.register_buffer("warp_weights", warp.values(), persistent=False)
        self.warp_shape = tuple(warp.shape)
        self.register_buffer("cell", cells, persistent=False)
        inside = valid.reshape(len(G), -1, 1).float() * cells                           # (N,S²,C)
        self.register_buffer("inside", inside.permute(1, 0, 2).reshape(self.size ** 2, -1), persistent=False)
        self.register_buffer("count", inside.sum(1), persistent=False)                 # (N,C)
        self.shape = (s["focal_steps"], s["pitch_steps"])
        w = s["width"]
        self.body = nn.Sequential(conv_bn(self.cells ** 2, w, 3, 1), conv_bn(w, 2 * w, 3, 2),
                                  conv_bn(2 * w, 2 * w, 3, 1), nn.AdaptiveAvgPool2d((4, 4)), nn.Flatten())
        self.features = 2 * w * 16

    def scores(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """(B,cells²,F,P) ZNCC of the left image with the right one warped by each hypothesis, per cell, over
        the pixels whose warp falls inside the right image (0 where a cell has under a quarter of them).

        Args:
            left, right: (B,3,H,W) images in [0,1] (area-resized to work_size here).
        """
        if left.dim() != 4 or left.shape != right.shape or left.shape[1] != 3:
            raise ValueError(f"expected two equal (B,3,H,W) images, got {tuple(left.shape)} and {tuple(right.shape)}")
        with torch.no_grad():
            pair = torch.cat([grey(left.float()), grey(right.float())], 1)
            if pair.shape[-2:] != (self.size, self.size):
                pair = nn.functional.interpolate(pair, size=(self.size, self.size), mode="area")
            b, n = len(pair), len(self.count)
            hl = high_pass(pair[:, :1]).reshape(b, -1)                                  # (B,S²)
            hr = high_pass(pair[:, 1:]).reshape(b, -1)
            with warnings.catch_warnings():   # (built from arrays bilinear_matrix checked)
                warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
                warp = torch.sparse_csr_tensor(self.warp_rows, self.warp_cols, self.warp_weights, self.warp_shape,
                                               check_invariants=False)
            # (N,S²,B), 0 off valid: kept in the sparse product's own layout (a (B,N,S²) copy cost a third of this)
            warped = (warp @ hr.T).view(n, -1, b)
            # the five moments of each (hypothesis, cell) as matrix products, (B,N,cells²) each
            sum_l = (hl @ self.inside).view(b, n, -1)
            sum_ll = ((hl * hl) @ self.inside).view(b, n, -1)
            per_cell = lambda x: (x.transpose(1, 2) @ self.cell).transpose(0, 1)
            sum_r = per_cell(warped)
            sum_lr = per_cell(warped * hl.T)
            sum_rr = per_cell(warped.square_())
            count = self.count.clamp_min(1.0)
            cov = sum_lr - sum_l * sum_r / count
            var = (sum_ll - sum_l ** 2 / count).clamp_min(0) * (sum_rr - sum_r ** 2 / count).clamp_min(0)
            z = cov / (var.sqrt() + 1e-6)
            z = torch.where(self.count > 0.25 * self.size ** 2 / self.cells ** 2, z, torch.zeros_like(z))
            return z.view(b, *self.shape, -1).permute(0, 3, 1, 2).contiguous()

    def forward(self, left, right):
        return self.body(self.scores(left, right).to(left.dtype))
