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


def _rows(shards: Path) -> pd.DataFrame:
    return pd.concat([pd.read_parquet(p) for p in sorted(shards.glob("cvgl-*.parquet"))], ignore_index=True)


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
        for k in range(len(row.ref_u)):
            u, v, d = row.ref_u[k], row.ref_v[k], row.ref_d[k]
            d_opt = np.linalg.solve(K, [u, v, 1.0])
            direction = pose["right_rot"] @ A.T @ d_opt
            dist, _ = scene.intersect(pose["right_centre"], direction)
            depth = dist / np.linalg.norm(direction)
            p_scene = pose["right_centre"] + dist * direction / np.linalg.norm(direction)
            p_w = pose["left_rot"].T @ (p_scene - pose["left_centre"])
            label = np.array([row.ref_X[k], row.ref_Y[k], row.ref_Z[k]])
            # independent oracle: OpenCV projects the true point with the renderer's pose
            R_opt = A @ rot_w.T
            rvec, _ = cv2.Rodrigues(R_opt)
            uv_cv, _ = cv2.projectPoints(p_w[None], rvec, -R_opt @ centre_w, K, None)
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
                        "px_err_P": float(np.abs(uv_p[0, 0].numpy() - (u, v)).max()),
                        "px_err_cv": float(np.abs(uv_cv.ravel() - (u, v)).max()),
                        "disparity_err": abs(d_stereo - d), "paper_err": np.linalg.norm(paper - p_w) / depth,
                        "v_frac": v / (row.height - 1)})
    return out


@pytest.fixture(scope="module")
def rectified_shards(raw_rectified, tmp_path_factory):
    out = tmp_path_factory.mktemp("rect_shards")
    ingest.ingest("cvgl", raw_rectified, out, ingest.make_config({"shard_size": 4}), progress=False)
    return out


def test_rectified_labels_land_on_the_true_surface(raw_rectified, rectified_shards):
    checks = surface_checks(raw_rectified, rectified_shards)
    assert len(checks) == 3 * 2 * 2  # episodes x frames x reference pixels
    for c in checks:
        assert np.isfinite(c["depth"]), c          # never the sky
        assert c["label_err"] <= 0.01, c           # paper back-projection of the stored labels: <= 1 %
        assert c["px_err_P"] <= 0.5, c             # the right camera's P puts it back on the pixel
        assert c["px_err_cv"] <= 0.5, c            # and so does OpenCV with the renderer's pose
        assert c["disparity_err"] <= 0.5, c        # rectified: d is the stereo disparity u_left - u_right
        assert c["paper_err"] <= 0.01, c
        assert c["v_frac"] > 0.5                   # in the lower image, where the road is


def test_general_offsets_labels_exact_and_paper_deviation_reported(raw_cvgl, shards_cvgl, record_property):
    checks = surface_checks(raw_cvgl, shards_cvgl)
    assert len(checks) == 6 * 3 * 2
    for c in checks:
        assert c["label_err"] <= 0.01, c    # d := fx b / depth makes the back-projection exact
        assert c["px_err_P"] <= 0.5 and c["px_err_cv"] <= 0.5, c
    # reading d as a plain stereo disparity (u_left - u_right) is the paper's approximation for unrectified rigs
    paper = np.array([c["paper_err"] for c in checks])
    report = {"samples": len(paper), "median_rel_error": float(np.median(paper)),
              "max_rel_error": float(paper.max()), "share_over_1pct": float((paper > 0.01).mean())}
    record_property("paper_formula_deviation", report)
    print("\npaper formula with stereo disparity, general CVGL offsets:", json.dumps(report))
    assert np.isfinite(paper).all()
    assert report["max_rel_error"] > 0.01   # the deviation exists and is shown, not hidden
