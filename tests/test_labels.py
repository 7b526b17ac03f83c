"""Label truth on rendered data: stored labels against the renderer's own scene geometry."""

import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import torch

from model import camera
from pipeline import ingest
from pipeline.synth import cvgl

A = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], np.float64)
# Tolerances near the measured errors (printed by the tests), far below any real bug (+0.5 px on the principal
# point moves the projections by 0.5 px and the label points by about 0.5 / fx = 5e-3 of their depth)
LABEL_REL = 1e-6      # label point vs the true surface, relative to depth: measured 6e-8 (depth maps are float32)
PIXEL = 1e-10         # px, projections of float64 geometry: measured 4e-13
DISPARITY = 1e-5      # px, rectified d vs the stereo disparity: measured 9e-7 (float32 depth again)
PAPER_REL = 1e-12     # rectified: the paper's back-projection with the stereo disparity, exact: measured 3e-15


def _rows(shards: Path) -> pd.DataFrame:
    return pd.concat([pd.read_parquet(p) for p in sorted(shards.glob("cvgl-*.parquet"))], ignore_index=True)


def opencv_label_error(row, K: np.ndarray, pose: dict, rng: np.random.Generator, n: int = 200) -> float:
    """Largest pixel difference, over random scene points that the right camera sees, between OpenCV's
    projection with the renderer's pose and K (truth.json, scene frame) and OpenCV's projection with the stored
    labels (K from fx, fy, px, py; the rotation R_y(pitch) from cv2.Rodrigues; the centre t; in W, the left
    camera's FLU frame). Neither side uses model/camera.py; the points lie on neither camera's rays."""
    R_true = A @ pose["right_rot"].T                                          # scene -> right optical
    points = pose["right_centre"] + R_true[2] * 30.0 + rng.uniform(-25.0, 25.0, (n, 3))
    uv_true, _ = cv2.projectPoints(points, cv2.Rodrigues(R_true)[0], -R_true @ pose["right_centre"], K, None)
    uv_true = uv_true[:, 0]
    seen = ((points - pose["right_centre"]) @ R_true[2] > 1.0) & (uv_true >= -0.5).all(-1) \
        & (uv_true[:, 0] <= row.width - 0.5) & (uv_true[:, 1] <= row.height - 0.5)
    assert seen.sum() >= 20, seen.sum()
    points_w = (points[seen] - pose["left_centre"]) @ pose["left_rot"]       # scene -> W
    K_label = np.array([[row.fx, 0.0, row.px], [0.0, row.fy, row.py], [0.0, 0.0, 1.0]])
    R_label = A @ cv2.Rodrigues(np.array([0.0, row.pitch, 0.0]))[0].T       # W -> right optical
    uv_label, _ = cv2.projectPoints(points_w, cv2.Rodrigues(R_label)[0],
                                    -R_label @ np.array([row.tx, row.ty, row.tz]), K_label, None)
    return float(np.abs(uv_label[:, 0] - uv_true[seen]).max())


def surface_checks(raw: Path, shards: Path) -> list[dict]:
    """Per reference pixel: label point vs the scene's true surface point, and the projections of that point."""
    out = []
    scenes = {}
    for row in _rows(shards).itertuples():
        folder = raw / Path(row.source_left).parent
        truth = json.loads((folder / "truth.json").read_text())
        if folder not in scenes:
            scenes[folder] = cvgl.scene_of(truth)
        scene = scenes[folder]
        pose = {k: np.array(v) for k, v in truth["frames"][int(row.frame)].items()}
        K = np.array(truth["K"])
        # the true pose of the right camera in W (the left camera's FLU frame), from the renderer
        rot_w = pose["left_rot"].T @ pose["right_rot"]
        centre_w = pose["left_rot"].T @ (pose["right_centre"] - pose["left_centre"])
        px_err_cv = opencv_label_error(row, K, pose, np.random.default_rng(len(out)))
        for k in range(len(row.ref_u)):
            u, v, d = row.ref_u[k], row.ref_v[k], row.ref_d[k]
            d_opt = np.linalg.solve(K, [u, v, 1.0])
            direction = pose["right_rot"] @ A.T @ d_opt
            dist, _ = scene.intersect(pose["right_centre"], direction)
            depth = dist / np.linalg.norm(direction)
            p_scene = pose["right_centre"] + dist * direction / np.linalg.norm(direction)
            p_w = pose["left_rot"].T @ (p_scene - pose["left_centre"])
            label = np.array([row.ref_X[k], row.ref_Y[k], row.ref_Z[k]])
            # our P from the stored labels
            t = torch.tensor([[row.tx, row.ty, row.tz]], dtype=torch.float64)
            Kl = camera.intrinsics_matrix(*(torch.tensor([getattr(row, n)], dtype=torch.float64)
                                            for n in ("fx", "fy", "px", "py")))
            P = camera.camera_projection_matrix(Kl, torch.tensor([row.pitch], dtype=torch.float64), t)
            uv_p, _ = camera.project_points(P, torch.tensor(p_w[None, None]))
            # where the same point lands in the left image (the left camera is W itself)
            P_left = camera.camera_projection_matrix(Kl, torch.zeros(1, dtype=torch.float64),
                                                     torch.zeros(1, 3, dtype=torch.float64))
            uv_l, _ = camera.project_points(P_left, torch.tensor(p_w[None, None]))
            d_stereo = float(uv_l[0, 0, 0]) - u
            paper = camera.disparity_to_points(torch.tensor([[[u, v]]], dtype=torch.float64),
                                               torch.tensor([[d_stereo]], dtype=torch.float64), Kl,
                                               torch.tensor([row.b], dtype=torch.float64),
                                               torch.tensor([row.pitch], dtype=torch.float64), t)[0, 0].numpy()
            out.append({"key": row.key, "depth": depth, "label_err": np.linalg.norm(label - p_w) / depth,
                        "px_err_P": float(np.abs(uv_p[0, 0].numpy() - (u, v)).max()), "px_err_cv": px_err_cv,
                        "disparity_err": abs(d_stereo - d), "paper_err": np.linalg.norm(paper - p_w) / depth,
                        "v_frac": v / (row.height - 1)})
    return out


@pytest.fixture(scope="module")
def rectified_shards(raw_rectified, tmp_path_factory):
    out = tmp_path_factory.mktemp("rect_shards")
    ingest.ingest("cvgl", raw_rectified, out, ingest.make_config({"shard_size": 4}), progress=False)
    return out


def largest(checks: list[dict]) -> dict:
    """The largest error of each kind over the checks (printed: the measured errors the tolerances sit on)."""
    return {k: float(max(c[k] for c in checks)) for k in ("label_err", "px_err_P", "px_err_cv", "disparity_err",
                                                   "paper_err")}


def test_rectified_labels_land_on_the_true_surface(raw_rectified, rectified_shards):
    checks = surface_checks(raw_rectified, rectified_shards)
    assert len(checks) == 3 * 2 * 2  # episodes x frames x reference pixels
    print("\nrectified CVGL, largest errors:", largest(checks))
    for c in checks:
        assert np.isfinite(c["depth"]), c          # never the sky
        assert c["label_err"] <= LABEL_REL, c      # the stored point is the true surface point
        assert c["px_err_P"] <= PIXEL, c           # the labels' P puts it back on its pixel
        assert c["px_err_cv"] <= PIXEL, c          # OpenCV with the labels projects like the renderer's camera
        assert c["disparity_err"] <= DISPARITY, c  # rectified: d is the stereo disparity u_left - u_right
        assert c["paper_err"] <= PAPER_REL, c
        assert c["v_frac"] > 0.5                   # in the lower image, where the road is


def test_general_offsets_labels_exact_and_paper_deviation_reported(raw_cvgl, shards_cvgl, record_property):
    checks = surface_checks(raw_cvgl, shards_cvgl)
    assert len(checks) == 6 * 3 * 2
    print("\ngeneral CVGL offsets, largest errors:", largest(checks))
    for c in checks:
        assert c["label_err"] <= LABEL_REL, c    # d := fx b / depth makes the back-projection exact
        assert c["px_err_P"] <= PIXEL and c["px_err_cv"] <= PIXEL, c
    # reading d as a plain stereo disparity (u_left - u_right) is the paper's approximation for unrectified rigs
    paper = np.array([c["paper_err"] for c in checks])
    report = {"samples": len(paper), "median_rel_error": float(np.median(paper)),
              "max_rel_error": float(paper.max()), "share_over_1pct": float((paper > 0.01).mean())}
    record_property("paper_formula_deviation", report)
    print("\npaper formula with stereo disparity, general CVGL offsets:", json.dumps(report))
    assert np.isfinite(paper).all()
    assert report["max_rel_error"] > 0.01   # the deviation exists and is shown, not hidden
