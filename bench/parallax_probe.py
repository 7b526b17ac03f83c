"""How much the parallax of a rendered CVGL pair says about b and t, printed as JSON. Run by hand, not as a test:

    .venv/bin/python bench/parallax_probe.py [--root DIR]

Renders (or reuses under --root) 1500 one-frame episodes at 48 px, ingests them (70/30 by episode), and fits a
ridge regression from pooled features of each train pair to b, tx, ty, tz; prints the held-out MAE divided by the
constant predictor's (1.0 = no information), for two feature sets:
- true_parallax: the translation part of the true image motion of every left pixel (from the renderer's depth
  and the labels), 6x6 pooled, with the visible fraction per cell: an upper bound for a linear read-out;
- block_matching: model/parallax.py's block matching after derotating with the true K and pitch, pooled alike.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from model import camera  # noqa: E402
from model.parallax import block_match, grey  # noqa: E402
from pipeline import ingest  # noqa: E402
from pipeline.synth.cli import synth_cvgl  # noqa: E402

TARGETS = ("b", "tx", "ty", "tz")
GRID = 6


def _pool(values: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """(C,H,W) values and (H,W) visibility -> per-cell means over visible pixels and the visible fraction."""
    c, h, w = values.shape
    sh, sw = h // GRID, w // GRID
    v = values[:, :sh * GRID, :sw * GRID].reshape(c, GRID, sh, GRID, sw)
    m = visible[:sh * GRID, :sw * GRID].reshape(GRID, sh, GRID, sw).astype(float)
    means = (v * m).sum((2, 4)) / np.maximum(m.sum((1, 3)), 1)
    return np.concatenate([means.ravel(), m.mean((1, 3)).ravel()])


def true_parallax(raw: Path, frame: pd.DataFrame) -> np.ndarray:
    """The left pixels' true motion into the right image minus the motion of the rotation alone, per sample."""
    depth = torch.stack([torch.from_numpy(np.load((raw / row.source_left).parent
                                                  / f"LeftDepth_{int(row.frame):06d}.npy")).double()
                         for row in frame.itertuples()])
    col = lambda c: torch.tensor(frame[c].values, dtype=torch.float64)
    K = camera.intrinsics_matrix(col("fx"), col("fy"), col("px"), col("py"))
    B, h, w = depth.shape
    zeros, ones = torch.zeros(B, 3, dtype=torch.float64), torch.ones(B, dtype=torch.float64)
    # CVGL's W is the left camera's FLU frame: back-project the left pixels (d = fx b / depth with b = 1)
    points, finite = camera.disparity_map_to_points(col("fx")[:, None, None] / depth, K, ones, 0 * ones, zeros)
    points = torch.nan_to_num(points).reshape(B, h * w, 3)
    t = torch.stack([col("tx"), col("ty"), col("tz")], -1)
    moved, z = camera.project_points(camera.camera_projection_matrix(K, col("pitch"), t), points)
    rotated, _ = camera.project_points(camera.camera_projection_matrix(K, col("pitch"), zeros), points)
    inside = (moved > -0.5).all(-1) & (moved[..., 0] < w - 0.5) & (moved[..., 1] < h - 0.5)
    visible = (finite.reshape(B, -1) & (z > 0.1) & inside).reshape(B, h, w)
    parallax = torch.where(visible[:, None], (moved - rotated).permute(0, 2, 1).reshape(B, 2, h, w), 0.0)
    return np.stack([_pool(parallax[i].numpy(), visible[i].numpy()) for i in range(B)])


def matched_parallax(raw: Path, frame: pd.DataFrame) -> np.ndarray:
    load = lambda names: torch.stack([torch.from_numpy(cv2.imread(str(raw / n))[..., ::-1].copy()).permute(2, 0, 1)
                                      for n in names]).float() / 255
    left, right = load(frame.source_left), load(frame.source_right)
    col = lambda c: torch.tensor(frame[c].values, dtype=torch.float32)
    K = camera.intrinsics_matrix(col("fx"), col("fy"), col("px"), col("py"))
    warped, valid = camera.warp_by_homography(grey(right), camera.rotation_homography(
        K, camera.relative_optical_rotation(col("pitch"))))
    flow = block_match(grey(left), warped, max(1, round(0.1 * left.shape[-1])))
    return np.stack([_pool(flow[i, :2].numpy(), valid[i, 0].numpy() > 0.99) for i in range(len(frame))])


def ridge_ratios(train_x, train, test_x, test, lam=10.0) -> dict:
    mu, sd = train_x.mean(0), train_x.std(0) + 1e-9
    a = np.c_[(train_x - mu) / sd, np.ones(len(train_x))]
    b = np.c_[(test_x - mu) / sd, np.ones(len(test_x))]
    out = {}
    for p in TARGETS:
        y = train[p].values
        w = np.linalg.solve(a.T @ a + lam * np.eye(a.shape[1]), a.T @ (y - y.mean()))
        const = np.abs(test[p].values - y.mean()).mean()
        out[p] = round(float(np.abs(b @ w + y.mean() - test[p].values).mean() / const), 3)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, help="folder with raw/ and shards/ from an earlier run (else a new one)")
    parser.add_argument("--episodes", type=int, default=1500)
    args = parser.parse_args(argv)
    root = args.root or Path(tempfile.mkdtemp(prefix="stereocal-parallax-probe-"))
    raw, shards = root / "raw", root / "shards"
    if not (shards / "manifest.json").exists():
        synth_cvgl(raw, args.episodes, 1, 48, seed=11, workers=2, progress=False)
        ingest.ingest("cvgl", raw, shards, ingest.make_config({"size": 48, "shard_size": 25, "workers": 2,
                                                                 "split": {"train": 0.7, "test": 0.3}}),
                      progress=False)
    train, test = (pd.read_parquet(shards / f"cvgl-{s}.parquet") for s in ("train", "test"))
    report = {"train_samples": len(train), "test_samples": len(test),
              "heldout_mae_over_constant": {
                  "true_parallax": ridge_ratios(true_parallax(raw, train), train, true_parallax(raw, test), test),
                  "block_matching": ridge_ratios(matched_parallax(raw, train), train, matched_parallax(raw, test),
                                                 test)}}
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
