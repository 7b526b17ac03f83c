"""CVGL disp.png: the right camera's dense d = fx b / depth, from the renderer's depth or from block matching on
the pair rectified with its calibration, checked against the renderer's own geometry."""

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
import webdataset as wds

from model import camera
from pipeline import ingest, review
from pipeline.decode import decode_sample
from pipeline.synth import cvgl, render

from conftest import render_tree


def samples(out: Path) -> dict:
    urls = sorted(str(p) for p in out.glob("cvgl-*.tar"))
    return {s["__key__"]: decode_sample(s) for s in wds.WebDataset(urls, shardshuffle=False, empty_check=False)}


def index(out: Path) -> pd.DataFrame:
    return pd.concat([pd.read_parquet(p) for p in sorted(out.glob("cvgl-*.parquet"))]).set_index("key")


def truth_of(raw: Path, calib: dict) -> tuple[dict, dict]:
    folder = raw / Path(calib["source"]["right"]).parent
    truth = json.loads((folder / "truth.json").read_text())
    return truth, {k: np.array(v) for k, v in truth["frames"][int(calib["frame"])].items()}


def true_right_points(truth: dict, pose: dict, size: int) -> tuple[np.ndarray, np.ndarray]:
    """The renderer's 3D points (W: the left camera's FLU frame) at the pixel centres of the stored right image,
    from its exact depth (rasterised at the stored K) and the true poses of truth.json: (H,W,3), depth (H,W)."""
    # the resize's pixel mapping u' = (u + 0.5) s - 0.5, written out (not the labels' code; tests/test_camera.py
    # checks it against cv2.resize)
    s = size / truth["size"]
    K = np.array(truth["K"]) * [[s, 1, s], [1, s, s], [1, 1, 1]] + [[0, 0, 0.5 * s - 0.5], [0, 0, 0.5 * s - 0.5],
                                                                    [0, 0, 0]]
    (ids, inv_z), = render.rasterize(cvgl.scene_of(truth), K, pose["right_rot"], pose["right_centre"], size, size)
    depth = np.where(ids >= 0, 1.0 / np.where(ids >= 0, inv_z, 1.0), np.nan)
    v, u = np.mgrid[0:size, 0:size]
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    world_from_optical = camera.optical_to_world_rotation(torch.from_numpy(pose["right_rot"])[None])[0].numpy()
    scene = pose["right_centre"] + depth[..., None] * (rays @ world_from_optical.T)
    return (scene - pose["left_centre"]) @ pose["left_rot"], depth       # left_rot^T (p - c), row vectors


# --- the renderer's depth ---------------------------------------------------------------------------------

def test_every_rendered_sample_has_a_disparity_map_of_fx_b_over_depth(raw_cvgl, shards_cvgl):
    rows = index(shards_cvgl)
    found = samples(shards_cvgl)
    assert len(found) == 18
    for key, s in found.items():
        disp, calib, p = s["disp"], s["calib"], s["calib"]["params"]
        valid = np.isfinite(disp)
        assert disp.shape == (150, 150) and valid.mean() >= 0.25, (key, valid.mean())
        assert calib["disparity_source"] == rows.loc[key, "disparity_source"] == "depth"
        assert calib["disparity_valid_pixels"] == rows.loc[key, "disparity_valid_pixels"] == valid.sum()
        depth = np.load(raw_cvgl / calib["source"]["right"].replace("RightRGB_", "RightDepth_").replace(".png", ".npy"))
        assert not (valid & ~np.isfinite(depth)).any()                           # never the sky
        # stored at the raw size: d = fx b / depth at every pixel, to the 1/256 px of the encoding
        np.testing.assert_allclose(disp[valid], p["fx"] * p["b"] / depth[valid], atol=1 / 256)
        # the label d is the map's value at the reference pixel
        u, v = int(rows.loc[key, "ref_u"][0]), int(rows.loc[key, "ref_v"][0])
        assert disp[v, u] == pytest.approx(p["d"], abs=1 / 512 + 1e-6)


@pytest.fixture(scope="module")
def shards_75(raw_cvgl, tmp_path_factory):
    out = tmp_path_factory.mktemp("shards_75")
    ingest.ingest("cvgl", raw_cvgl, out, ingest.make_config({"size": 75, "shard_size": 9}), progress=False)
    return out


@pytest.mark.parametrize("stored", ["raw size", "halved"])
def test_gt_cloud_is_the_renderers_geometry(raw_cvgl, shards_cvgl, shards_75, stored, record_property):
    """The review's ground-truth cloud (disp.png back-projected with the stored labels) against the true 3D
    points of the right camera's pixels; halved, every stored pixel averages 2x2 raw pixels of one surface."""
    out, size = (shards_cvgl, 150) if stored == "raw size" else (shards_75, 75)
    errors, worst, offsets = [], [], []
    for key, s in samples(out).items():
        pixels = review.choose_pixels(s["disp"], review.DEFAULT_BUDGET, key)
        assert len(pixels[0]) == s["calib"]["disparity_valid_pixels"] >= 0.25 * size * size
        points = review.cloud(s["disp"], s["calib"]["params"], pixels)
        truth, depth = true_right_points(*truth_of(raw_cvgl, s["calib"]), size)
        rel = (points - truth[pixels]) / depth[pixels][:, None]
        err = np.linalg.norm(rel, axis=-1)
        assert np.isfinite(err).all()                                            # no valid pixel on the sky
        errors.append(float(np.median(err)))
        worst.append(float(np.percentile(err, 99)))
        offsets.append(np.abs(np.median(rel, 0)))
    record_property("gt_cloud_median_rel_error", max(errors))
    offset = np.max(offsets, 0)
    print(f"\nGT cloud vs renderer ({stored}): worst median {max(errors):.2e}, worst 99th pct {max(worst):.2e}, "
          f"largest median offset (x, y, z) {offset}")
    # measured: medians <= 3.1e-4, 99th percentiles <= 8.3e-3, offsets <= 3.2e-5 (a principal point 0.25 px off,
    # the naive resize at half size, moves the cloud sideways by about 5e-3)
    assert max(errors) <= 2e-3
    assert max(worst) <= 0.02      # no pixel mixes two surfaces: even the tail stays on the surface
    assert offset.max() <= 2e-4, offset


# --- block matching on the rectified pair -------------------------------------------------------------------

RIGS = {"pitched": {"right_pitch_deg": 10.0, "right_x": 0.1},
        "vertical baseline": {"right_x": 0.05, "right_y": 0.2, "right_z": 0.5, "right_pitch_deg": -5.0}}
TOLERANCE = {"pitched": 0.07, "vertical baseline": 0.03}   # measured medians: 5.8 % and 2.3 %


@pytest.mark.parametrize("rig", RIGS)
def test_block_matching_map_agrees_with_the_true_disparity(rig, tmp_path, record_property):
    raw = render_tree(tmp_path / "raw", 2, 1, seed=3, overrides=RIGS[rig])
    nodepth = tmp_path / "nodepth"
    shutil.copytree(raw, nodepth)
    for p in nodepth.rglob("*Depth_*.npy"):
        p.unlink()
    manifest = ingest.ingest("cvgl", nodepth, tmp_path / "out", ingest.make_config({}), progress=False)
    assert manifest["d_source"] == {"sgbm": 2}
    rows = index(tmp_path / "out")
    rel_all = []
    for key, s in samples(tmp_path / "out").items():
        disp, calib, p = s["disp"], s["calib"], s["calib"]["params"]
        assert calib["disparity_source"] == rows.loc[key, "disparity_source"] == "sgbm"
        assert abs(p["pitch"]) > 0.05                                            # a pitched rig, not rectified
        depth = np.load(raw / calib["source"]["right"].replace("RightRGB_", "RightDepth_").replace(".png", ".npy"))
        valid = np.isfinite(disp)
        solid = valid & np.isfinite(depth)
        truth = p["fx"] * p["b"] / depth[solid]
        rel = np.abs(disp[solid] - truth) / truth
        rel_all.append(rel)
        assert valid.mean() >= 0.2 and solid.sum() >= 0.9 * valid.sum(), (key, valid.mean(), solid.sum())
        # the label d is the map's median around the reference pixel: label and map agree
        u, v = int(rows.loc[key, "ref_u"][0]), int(rows.loc[key, "ref_v"][0])
        assert np.isfinite(disp[v, u])
        assert p["d"] == pytest.approx(np.nanmedian(disp[max(v - 2, 0):v + 3, max(u - 2, 0):u + 3]), abs=1 / 256)
        assert p["d"] == pytest.approx(p["fx"] * p["b"] / depth[v, u], rel=0.1)
    median = float(np.median(np.concatenate(rel_all)))
    record_property(f"sgbm_median_rel_error_{rig}", median)
    print(f"\nblock matching, {rig} rig: median relative error of d {median:.4f}")
    assert median <= TOLERANCE[rig]


def test_a_forward_baseline_without_depth_is_rejected_with_its_reason(tmp_path):
    """Right camera mostly ahead of the left: the epipole lies in the image, planar rectification leaves nothing to
    match, and the sample is rejected (naming the file) rather than labelled with a d of no match."""
    raw = render_tree(tmp_path / "raw", 1, 1, size=64, seed=3,
                      overrides={"right_x": 0.8, "right_y": 0.2, "right_z": 0.0, "right_pitch_deg": 0.0})
    for p in raw.rglob("*Depth_*.npy"):
        p.unlink()
    manifest = ingest.ingest("cvgl", raw, tmp_path / "out", ingest.make_config({"size": 64}), progress=False)
    rejects = pd.read_parquet(tmp_path / "out" / "rejects.parquet")
    assert manifest["counts"]["written"] == 0 and list(rejects.kind) == ["no_reference_pixel"]
    assert "RightRGB_000000.png" in rejects.reason[0] and "epipole" in rejects.reason[0]
