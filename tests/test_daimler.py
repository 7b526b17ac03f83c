"""pipeline ingest daimler: labels against the camera JSON, dense back-projection against the renderer,
the warp path, the real Middlebury pair, bad input and resume."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import torch
import webdataset as wds

from model import camera
from pipeline import ingest
from pipeline.convert import MOTORCYCLE, motorcycle, write_motorcycle
from pipeline.decode import decode_sample
from pipeline.shards.schema import decode_disparity as disparity_from_png
from pipeline.synth import daimler as synth_daimler
from pipeline.synth import render
from pipeline.transforms import warp_left_to_right

A = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], np.float64)
W, H = 512, 256


def ingest_daimler(root: Path, out: Path, **overrides) -> dict:
    return ingest.ingest("daimler", root, out, ingest.make_config({"shard_size": 2, **overrides}, "daimler"),
                         progress=False)


def samples(out: Path) -> dict:
    urls = sorted(str(p) for p in out.glob("daimler-*.tar"))
    return {s["__key__"]: decode_sample(s) for s in wds.WebDataset(urls, shardshuffle=False, empty_check=False)}


def tree_bytes(out: Path) -> dict:
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    root = tmp_path_factory.mktemp("daimler_raw")
    synth_daimler.write_daimler(root, 3, seed=4, width=W, height=H)
    return root


@pytest.fixture(scope="module")
def rendered_no_right(tmp_path_factory):
    root = tmp_path_factory.mktemp("daimler_raw_noright")
    synth_daimler.write_daimler(root, 3, seed=4, width=W, height=H, no_right=True)
    return root


@pytest.fixture(scope="module")
def shards(rendered, tmp_path_factory):
    out = tmp_path_factory.mktemp("daimler_shards")
    ingest_daimler(rendered, out)
    return out


def true_points(truth: dict, K: np.ndarray, width: int, height: int) -> np.ndarray:
    """The renderer's 3D points (vehicle frame) at the pixel centres of a view with intrinsics K: (H,W,3), NaN sky."""
    scene = synth_daimler.scene_of(truth)
    rot, centre = np.array(truth["left_rot"]), np.array(truth["left_centre"])
    (ids, inv_z), = render.rasterize(scene, K, rot, centre, height, width)
    depth = np.where(ids >= 0, 1.0 / np.where(ids >= 0, inv_z, 1.0), np.nan)
    vv, uu = np.mgrid[0:height, 0:width]
    rays = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu, float)], -1)
    p_scene = centre + depth[..., None] * (rays @ (rot @ A.T).T)
    camera_json = json.loads(Path(truth["camera_path"]).read_text())["extrinsic"]
    vehicle = centre - np.array([camera_json["x"], camera_json["y"], camera_json["z"]])
    return p_scene - vehicle, depth


def back_project(disparity: np.ndarray, fx, fy, px, py, b, pitch, t) -> np.ndarray:
    f = lambda v: torch.tensor([v], dtype=torch.float64)
    K = camera.intrinsics_matrix(f(fx), f(fy), f(px), f(py))
    pts, _ = camera.disparity_map_to_points(torch.from_numpy(disparity.astype(np.float64))[None], K, f(b), f(pitch),
                                            torch.tensor([t], dtype=torch.float64))
    return pts[0].numpy()


def median_rel_error(pred: np.ndarray, truth: np.ndarray, depth: np.ndarray) -> tuple[float, int]:
    ok = np.isfinite(pred).all(-1) & np.isfinite(truth).all(-1)
    err = np.linalg.norm(pred - truth, axis=-1)[ok] / depth[ok]
    return float(np.median(err)), int(ok.sum())


def _truth(root: Path, stem: str) -> dict:
    city = stem.split("_")[0]
    truth = json.loads((root / "groundtruth" / "test" / city / f"{stem}_truth.json").read_text())
    truth["camera_path"] = str(root / "camera" / "test" / city / f"{stem}_camera.json")
    return truth


# --- labels and geometry on rendered data ------------------------------------------

def test_labels_equal_the_camera_json_after_rescaling(rendered, shards):
    rows = pd.read_parquet(shards / "daimler-test.parquet")
    assert len(rows) == 3 and set(rows.split) == {"test"} and set(rows.right_source) == {"captured"}
    sx, sy = 150 / W, 150 / H
    for row in rows.itertuples():
        cam = json.loads(Path(_truth(rendered, row.key)["camera_path"]).read_text())
        i, e = cam["intrinsic"], cam["extrinsic"]
        assert row.fx == pytest.approx(i["fx"] * sx) and row.fy == pytest.approx(i["fy"] * sy)
        assert row.px == pytest.approx((i["u0"] + 0.5) * sx - 0.5) and row.py == pytest.approx((i["v0"] + 0.5) * sy - 0.5)
        assert (row.b, row.tx, row.ty, row.tz, row.pitch) == pytest.approx(
            (e["baseline"], e["x"], e["y"], e["z"], e["pitch"]))
        assert row.Z == pytest.approx(0.0, abs=0.02)   # the default reference pixel is on the road
    manifest = json.loads((shards / "manifest.json").read_text())
    assert manifest["labelled_camera"] == "left" and "vehicle frame" in manifest["extrinsic_semantics"]
    assert "Not the CVGL semantics" in manifest["extrinsic_semantics"]


def test_dense_back_projection_full_size_matches_the_renderer(rendered):
    for stem in ("town01_000000_000000", "town03_000000_000000"):
        truth = _truth(rendered, stem)
        cam = json.loads(Path(truth["camera_path"]).read_text())
        i, e = cam["intrinsic"], cam["extrinsic"]
        raw = cv2.imread(str(rendered / "disparity" / "test" / stem.split("_")[0] / f"{stem}_disparity.png"),
                         cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint16
        pred = back_project(disparity_from_png(raw), i["fx"], i["fy"], i["u0"], i["v0"], e["baseline"], e["pitch"],
                            [e["x"], e["y"], e["z"]])
        points, depth = true_points(truth, np.array(truth["K"]), W, H)
        err, n = median_rel_error(pred, points, depth)
        assert n > 0.5 * W * H and err <= 0.01, (err, n)


@pytest.mark.parametrize("keep_aspect", [False, True])
def test_dense_back_projection_after_resize_matches_the_renderer(rendered, tmp_path, keep_aspect):
    out = tmp_path / "s"
    ingest_daimler(rendered, out, keep_aspect=keep_aspect)
    for key, s in samples(out).items():
        p = s["calib"]["params"]
        disp = s["disp"]
        assert disp.shape == (150, 150)
        pred = back_project(disp, p["fx"], p["fy"], p["px"], p["py"], p["b"], p["pitch"], [p["tx"], p["ty"], p["tz"]])
        K = np.array([[p["fx"], 0, p["px"]], [0, p["fy"], p["py"]], [0, 0, 1.0]])
        points, depth = true_points(_truth(rendered, key), K, 150, 150)
        err, n = median_rel_error(pred, points, depth)
        assert n > 0.3 * 150 * 150 and err <= 0.01, (key, err, n)
        if keep_aspect:
            oy = s["calib"]["offset"][1]
            assert oy > 0 and not np.isfinite(disp[:oy]).any() and (s["left"][:oy] == 0).all()
            assert p["fx"] == pytest.approx(p["fy"])   # one scale for both axes


def test_resized_disparity_never_mixes_invalid_pixels():
    from pipeline.transforms import fit_disparity, fit_geometry
    d = np.full((8, 8), 10.0, np.float32)
    d[:, :4] = np.nan          # left half invalid
    d[0, 4] = 1000.0           # one valid outlier stays local
    out = fit_disparity(d, fit_geometry(8, 8, 4))
    assert np.isnan(out[:, :2]).all()
    assert out[1:, 2:] == pytest.approx(np.full((3, 2), 5.0))   # 10 px at half width -> 5 px
    assert out[0, 2] == pytest.approx((1000 + 10 * 3) / 4 * 0.5)


# --- the warp path ------------------------------------------------------------------

def test_warped_right_view_on_rendered_data(rendered, rendered_no_right, tmp_path):
    out = tmp_path / "w"
    ingest_daimler(rendered_no_right, out)
    rows = pd.read_parquet(out / "daimler-test.parquet")
    assert set(rows.right_source) == {"warped"}
    for key, s in samples(out).items():
        assert s["calib"]["right_source"] == "warped"
    # at full size: the warp against the rendered right image
    stem = "town02_000000_000000"
    left = cv2.imread(str(rendered / "leftImg8bit" / "test" / "town02" / f"{stem}_leftImg8bit.png"))
    right = cv2.imread(str(rendered / "rightImg8bit" / "test" / "town02" / f"{stem}_rightImg8bit.png"))
    disp = disparity_from_png(cv2.imread(str(rendered / "disparity" / "test" / "town02" / f"{stem}_disparity.png"),
                                         cv2.IMREAD_UNCHANGED))
    warped, valid = warp_left_to_right(left, disp)
    mae = np.abs(warped.astype(float) - right.astype(float))[valid].mean()
    fake = np.clip(left.astype(float) - np.nan_to_num(disp)[..., None], 0, 255)
    fake_mae = np.abs(fake - right.astype(float))[valid].mean()
    assert valid.mean() > 0.5 and mae < 8 and mae < fake_mae / 3, (mae, fake_mae)


def test_warp_handles_occlusion_and_marks_holes():
    left = np.zeros((1, 10, 3), np.uint8)
    left[0, :, 0] = np.arange(10) * 20
    disp = np.full((1, 10), 1.0, np.float32)
    disp[0, 5] = 3.0            # a near pixel lands on u = 2, in front of the background there
    right, valid = warp_left_to_right(left, disp)
    assert right[0, 2, 0] == left[0, 5, 0]      # the nearer surface wins
    assert not valid[0, 9]                      # nothing lands at the right edge: a hole
    assert right[0, 9].sum() == 0


# --- real data: the Middlebury Motorcycle pair -------------------------------------

def test_middlebury_depth_through_the_camera_model(tmp_path):
    paths = write_motorcycle(tmp_path / "mb")
    cam = json.loads(paths["camera"].read_text())
    d_map = disparity_from_png(cv2.imread(str(paths["disparity"]), cv2.IMREAD_UNCHANGED))
    i, e = cam["intrinsic"], cam["extrinsic"]
    pts = back_project(d_map + i["dx"], i["fx"], i["fy"], i["u0"], i["v0"], e["baseline"], 0.0, [0.0, 0.0, 0.0])
    _, _, published = motorcycle()
    z_expected = MOTORCYCLE["fx"] * MOTORCYCLE["baseline"] / (published + MOTORCYCLE["dx"])
    ok = np.isfinite(published)
    rel = np.abs(pts[..., 0][ok] - z_expected[ok]) / z_expected[ok]
    assert ok.mean() > 0.8 and rel.max() <= 0.001


def test_middlebury_warp_beats_left_minus_disparity(tmp_path, record_property):
    left, right, d_map = motorcycle()
    warped, valid = warp_left_to_right(left, d_map)
    mae = float(np.abs(warped.astype(float) - right.astype(float))[valid].mean())
    fake = np.clip(left.astype(float) - np.nan_to_num(d_map)[..., None], 0, 255)
    fake_mae = float(np.abs(fake - right.astype(float))[valid].mean())
    record_property("middlebury_warp_mae", mae)
    record_property("middlebury_left_minus_disparity_mae", fake_mae)
    print(f"\nMiddlebury Motorcycle, right view on {valid.mean():.1%} of pixels: warp MAE {mae:.2f}, "
          f"left-minus-disparity MAE {fake_mae:.2f} (8-bit levels)")
    assert valid.mean() > 0.7 and mae < fake_mae / 4


def test_middlebury_ingests_with_and_without_right(tmp_path):
    write_motorcycle(tmp_path / "mb")
    write_motorcycle(tmp_path / "mb_noright", with_right=False)
    for name, source in (("mb", "captured"), ("mb_noright", "warped")):
        out = tmp_path / f"{name}_out"
        manifest = ingest_daimler(tmp_path / name, out)
        rows = pd.read_parquet(out / "daimler-test.parquet")
        assert manifest["counts"]["written"] == 1 and rows.right_source[0] == source
        row = rows.iloc[0]
        # d is fx b / depth at the stored size: depth = fx_stored b / d equals the published depth there
        assert row.fx * row.b / row.d == pytest.approx(row.X, rel=1e-9)
        assert 1.5 < row.X < 4.0


# --- bad input, resume ----------------------------------------------------------------

@pytest.fixture(scope="module")
def bad_tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("daimler_bad") / "raw"
    synth_daimler.write_daimler(root, 9, seed=8, width=128, height=64, towns=["Town01"])
    city = root / "camera" / "test" / "town01"
    stems = sorted(p.name[: -len("_camera.json")] for p in city.glob("*_camera.json"))
    (city / f"{stems[0]}_camera.json").unlink()                                          # missing JSON
    cam = json.loads((city / f"{stems[1]}_camera.json").read_text())
    del cam["intrinsic"]["fy"]
    (city / f"{stems[1]}_camera.json").write_text(json.dumps(cam))                       # missing field
    cam = json.loads((city / f"{stems[2]}_camera.json").read_text())
    cam["extrinsic"]["baseline"] = "0.2m"
    (city / f"{stems[2]}_camera.json").write_text(json.dumps(cam))                       # non-numeric
    disp_dir = root / "disparity" / "test" / "town01"
    d = cv2.imread(str(disp_dir / f"{stems[3]}_disparity.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(disp_dir / f"{stems[3]}_disparity.png"), cv2.resize(d, (64, 32), interpolation=cv2.INTER_NEAREST))
    cv2.imwrite(str(disp_dir / f"{stems[4]}_disparity.png"), (d >> 8).astype(np.uint8))   # 8-bit
    cv2.imwrite(str(disp_dir / f"{stems[5]}_disparity.png"), np.zeros_like(d))             # no valid pixel
    (root / "leftImg8bit" / "test" / "town01" / f"{stems[6]}_leftImg8bit.png").write_bytes(b"not a png")
    return root, stems


def test_bad_inputs_rejected_with_reasons(bad_tree, tmp_path):
    root, stems = bad_tree
    manifest = ingest_daimler(root, tmp_path / "out")
    rejects = pd.read_parquet(tmp_path / "out" / "rejects.parquet").set_index("key")
    expected = {stems[0]: ("missing_file", "camera JSON is missing"),
                stems[1]: ("camera_missing_field", "'intrinsic.fy' is missing"),
                stems[2]: ("camera_non_numeric", "'extrinsic.baseline' is not a finite number"),
                stems[3]: ("size_mismatch", "disparity is 64x32, the image is 128x64"),
                stems[4]: ("disparity_not_16bit", "expected 16-bit"),
                stems[5]: ("disparity_empty", "no valid pixel"),
                stems[6]: ("corrupt_image", "not a decodable image")}
    assert set(rejects.index) == set(expected)
    for key, (kind, text) in expected.items():
        assert rejects.loc[key, "kind"] == kind and text in rejects.loc[key, "reason"], rejects.loc[key].to_dict()
        assert key in rejects.loc[key, "reason"]   # the reason names the file
    assert manifest["counts"]["written"] == 2 and manifest["counts"]["inputs_seen"] == 9
    assert set(samples(tmp_path / "out")) == set(stems[7:])


def test_rerun_resumes_byte_identical(bad_tree, tmp_path):
    root, _ = bad_tree
    ingest_daimler(root, tmp_path / "a")
    before = tree_bytes(tmp_path / "a")
    shards = sorted((tmp_path / "a").glob("*.tar"))
    shards[-1].write_bytes(b"damaged")
    manifest = ingest_daimler(root, tmp_path / "a")
    assert manifest["_resumed_shards"] == len(shards) - 1
    assert tree_bytes(tmp_path / "a") == before
    ingest_daimler(root, tmp_path / "b")
    assert tree_bytes(tmp_path / "b") == before


def test_cli_errors_name_the_path(tmp_path):
    run = lambda *a: subprocess.run([sys.executable, "-m", "pipeline.cli", "ingest", "daimler", *a],
                                    capture_output=True, text=True)
    r = run("--root", str(tmp_path / "none"), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and str(tmp_path / "none") in r.stderr
    (tmp_path / "flat").mkdir()
    r = run("--root", str(tmp_path / "flat"), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "leftImg8bit" in r.stderr
    r = run("--root", str(tmp_path / "flat"), "--out", str(tmp_path / "o"), "--split", "nope")
    assert r.returncode == 2


def test_grey_and_16bit_images_are_stored_as_8bit_rgb(rendered, tmp_path):
    root = tmp_path / "raw"
    shutil.copytree(rendered, root)
    stem = "town01_000000_000000"
    path = root / "leftImg8bit" / "test" / "town01" / f"{stem}_leftImg8bit.png"
    grey = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2GRAY)
    cv2.imwrite(str(path), grey.astype(np.uint16) * 257)                     # 16-bit grey
    rpath = root / "rightImg8bit" / "test" / "town01" / f"{stem}_rightImg8bit.png"
    cv2.imwrite(str(rpath), cv2.cvtColor(cv2.imread(str(rpath)), cv2.COLOR_BGR2GRAY))   # 8-bit grey
    ingest_daimler(root, tmp_path / "out")
    s = samples(tmp_path / "out")[stem]
    assert s["left"].dtype == np.uint8 and s["left"].shape == (150, 150, 3)
    assert (s["left"][..., 0] == s["left"][..., 1]).all() and (s["right"][..., 1] == s["right"][..., 2]).all()
    expected = cv2.resize(grey, (150, 150), interpolation=cv2.INTER_AREA)
    assert np.abs(s["left"][..., 0].astype(int) - expected.astype(int)).max() <= 1
