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
from pipeline.transforms import fit_geometry, fit_image, warp_left_to_right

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


def point_errors(pred: np.ndarray, truth: np.ndarray, depth: np.ndarray) -> tuple[float, np.ndarray, int]:
    """Median |pred - truth| / depth, the per-axis median of (pred - truth) / depth (a systematic offset: x
    along the optical axis, y sideways, z up), and the number of points compared."""
    ok = np.isfinite(pred).all(-1) & np.isfinite(truth).all(-1)
    rel = (pred - truth)[ok] / depth[ok][:, None]
    return float(np.median(np.linalg.norm(rel, axis=-1))), np.median(rel, 0), int(ok.sum())


def _truth(root: Path, stem: str) -> dict:
    city = stem.split("_")[0]
    truth = json.loads((root / "groundtruth" / "test" / city / f"{stem}_truth.json").read_text())
    truth["camera_path"] = str(root / "camera" / "test" / city / f"{stem}_camera.json")
    return truth


def stored_intrinsics(intrinsic: dict, width0: int, height0: int, fit) -> np.ndarray:
    """K of the stored image, measured on the ingest's own resize rather than taken from a formula: coordinate
    ramps (raw u, raw v) go through fit_image like the images do, each stored pixel then holds the raw
    coordinate its content comes from, and a line through the interior pixels (away from the box filter's
    clipped border and the padding) gives the scale and the principal point. Agrees with the exact mapping
    u' = (u + 0.5) s - 0.5 + o to 3e-5 px; the naive u' = u s is 0.2-0.5 px off."""
    K = np.eye(3)
    for axis, (n, f, c) in enumerate(((width0, intrinsic["fx"], intrinsic["u0"]),
                                      (height0, intrinsic["fy"], intrinsic["v0"]))):
        ramp = np.arange(n, dtype=np.float32) + 1000.0          # > 0: the padding (0) stays apart
        image = np.tile(ramp[None], (height0, 1)) if axis == 0 else np.tile(ramp[:, None], (1, width0))
        stored = fit_image(image, fit).astype(np.float64)
        line = stored[stored.shape[0] // 2] if axis == 0 else stored[:, stored.shape[1] // 2]
        inside = np.nonzero(line > 0)[0][2:-2]
        slope, intercept = np.polyfit(inside, line[inside] - 1000.0, 1)    # raw = slope * stored + intercept
        K[axis, axis], K[axis, 2] = f / slope, (c - intercept) / slope
    return K


# --- labels and geometry on rendered data ------------------------------------------

def test_labels_equal_the_camera_json_after_rescaling(rendered, shards):
    rows = pd.read_parquet(shards / "daimler-test.parquet")
    assert len(rows) == 3 and set(rows.split) == {"test"} and set(rows.right_source) == {"captured"}
    for row in rows.itertuples():
        cam = json.loads(Path(_truth(rendered, row.key)["camera_path"]).read_text())
        i, e = cam["intrinsic"], cam["extrinsic"]
        # the documented mapping (docs/conventions.md), to float64 rounding ...
        sx, sy = 150 / W, 150 / H
        assert (row.fx, row.fy) == pytest.approx((i["fx"] * sx, i["fy"] * sy), rel=1e-12)
        assert (row.px, row.py) == pytest.approx(((i["u0"] + 0.5) * sx - 0.5, (i["v0"] + 0.5) * sy - 0.5), abs=1e-9)
        # ... which is the stored image's: measured on the resize, fx, fy agree to 7e-6, px, py to 3e-5 px
        K = stored_intrinsics(i, W, H, fit_geometry(W, H, 150))
        assert (row.fx, row.fy) == pytest.approx((K[0, 0], K[1, 1]), rel=1e-4)
        assert (row.px, row.py) == pytest.approx((K[0, 2], K[1, 2]), abs=1e-3)
        assert (row.b, row.tx, row.ty, row.tz, row.pitch) == pytest.approx(
            (e["baseline"], e["x"], e["y"], e["z"], e["pitch"]), rel=1e-12)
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
        err, bias, n = point_errors(pred, points, depth)
        print(f"\n{stem} at full size: median error {err:.1e} of the depth, median offset {bias}")
        # measured: median 1.2e-4 (the PNG's 1/256 px steps of d), offsets < 2e-6
        assert n > 0.5 * W * H and err <= 1e-3 and np.abs(bias).max() <= 2e-5, (err, bias, n)


@pytest.mark.parametrize("keep_aspect", [False, True])
def test_dense_back_projection_after_resize_matches_the_renderer(rendered, tmp_path, keep_aspect):
    """The stored map back-projected with the stored labels against the renderer's points at the stored pixels,
    the renderer looking through the K the resize gives (stored_intrinsics, not the labels): a label K that
    does not describe the stored image moves every point sideways or up and down by the same fraction."""
    out = tmp_path / "s"
    ingest_daimler(rendered, out, keep_aspect=keep_aspect)
    fit = fit_geometry(W, H, 150, keep_aspect)
    for key, s in samples(out).items():
        p = s["calib"]["params"]
        disp = s["disp"]
        assert disp.shape == (150, 150)
        pred = back_project(disp, p["fx"], p["fy"], p["px"], p["py"], p["b"], p["pitch"], [p["tx"], p["ty"], p["tz"]])
        truth = _truth(rendered, key)
        intrinsic = json.loads(Path(truth["camera_path"]).read_text())["intrinsic"]
        points, depth = true_points(truth, stored_intrinsics(intrinsic, W, H, fit), 150, 150)
        err, bias, n = point_errors(pred, points, depth)
        print(f"\n{key} resized (keep_aspect {keep_aspect}): median error {err:.1e}, median offset {bias}")
        # measured: median 5e-4 to 8e-4 (resized maps average surfaces), lateral and vertical offsets <= 8e-6,
        # along the axis 1.3e-4 (the averaging again); a principal point 0.35 px off shifts y by 2e-3
        assert n > 0.3 * 150 * 150 and err <= 2e-3, (key, err, n)
        assert np.abs(bias[1:]).max() <= 5e-5 and abs(bias[0]) <= 1e-3, (key, bias)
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

# Middlebury 2014 Motorcycle at the size scikit-image ships (MiddEval3 quarter size, calib.txt): written here,
# not read from pipeline.convert, so that a wrong constant there fails the tests
PUBLISHED = {"f": 994.978, "u0": 311.193, "v0": 254.877, "doffs": 31.086, "baseline": 0.193001}
QUANTUM = 0.5 / 256   # px: the 16-bit disparity PNG stores d in steps of 1/256, rounded


def published_points() -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's 3D points (H,W,3, its optical frame: x right, y down, z forward; metres) of the published
    disparity with the published calibration, cv2.reprojectImageTo3D with stereoRectify's Q (left camera
    principal point cx1, right cx2 = cx1 + doffs, Tx = -baseline), and that disparity (NaN invalid)."""
    p = PUBLISHED
    cx1, cx2, tx = p["u0"], p["u0"] + p["doffs"], -p["baseline"]
    Q = np.array([[1, 0, 0, -cx1], [0, 1, 0, -p["v0"]], [0, 0, 0, p["f"]], [0, 0, -1 / tx, (cx1 - cx2) / tx]])
    _, _, published = motorcycle()
    points = cv2.reprojectImageTo3D(np.nan_to_num(published, nan=-1e6).astype(np.float32), Q)
    ok = np.isfinite(published)
    return np.where(ok[..., None], points, np.nan), published


def depth_bound(published: np.ndarray) -> np.ndarray:
    """Largest relative depth error the PNG's rounding allows: half a step of d against d + doffs, plus the
    float32 of reprojectImageTo3D."""
    return QUANTUM / (published + PUBLISHED["doffs"]) + 1e-6


def test_middlebury_depth_through_the_camera_model(tmp_path):
    """The converted files (16-bit disparity, camera JSON with dx) back-projected by the camera model, against
    OpenCV's points from the published disparity and calibration: within the PNG's rounding at every pixel."""
    paths = write_motorcycle(tmp_path / "mb")
    cam = json.loads(paths["camera"].read_text())
    d_map = disparity_from_png(cv2.imread(str(paths["disparity"]), cv2.IMREAD_UNCHANGED))
    i, e = cam["intrinsic"], cam["extrinsic"]
    pts = back_project(d_map + i["dx"], i["fx"], i["fy"], i["u0"], i["v0"], e["baseline"], 0.0, [0.0, 0.0, 0.0])
    ref, published = published_points()
    ok = np.isfinite(published)
    depth = ref[..., 2][ok]
    # W is x forward, y left, z up: OpenCV's (z, -x, -y)
    ours = np.stack([pts[..., 0], -pts[..., 1], -pts[..., 2]], -1)[ok]
    rel = np.abs(ours - np.stack([depth, ref[..., 0][ok], ref[..., 1][ok]], -1)) / depth[:, None]
    excess = rel / depth_bound(published[ok])[:, None]
    print(f"\nMiddlebury through the camera model: largest relative error {rel.max():.1e}, "
          f"{excess.max():.2f} of the rounding bound")
    assert ok.mean() > 0.8 and excess.max() <= 1.0, (rel.max(), excess.max())


def test_middlebury_ingests_with_and_without_right(tmp_path):
    """Stored at the raw size (keep_aspect pads, no resampling) with d read at the reference pixel itself, the
    labels equal the published geometry: d = published disparity + doffs, the point (X, Y, Z) = OpenCV's from
    the published disparity and Q, within the PNG's rounding."""
    write_motorcycle(tmp_path / "mb")
    write_motorcycle(tmp_path / "mb_noright", with_right=False)
    ref, published = published_points()
    height0, width0 = published.shape
    for name, source in (("mb", "captured"), ("mb_noright", "warped")):
        out = tmp_path / f"{name}_out"
        manifest = ingest_daimler(tmp_path / name, out, size=width0, keep_aspect=True, disparity_window=1)
        rows = pd.read_parquet(out / "daimler-test.parquet")
        assert manifest["counts"]["written"] == 1 and rows.right_source[0] == source
        row = rows.iloc[0]
        assert (row.scale_x, row.scale_y, row.offset_x) == (1.0, 1.0, 0) and row.offset_y > 0
        assert (row.fx, row.px, row.py - row.offset_y, row.b) == pytest.approx(
            (PUBLISHED["f"], PUBLISHED["u0"], PUBLISHED["v0"], PUBLISHED["baseline"]), rel=1e-12)
        for u, v, d, X, Y, Z in zip(row.ref_u, row.ref_v, row.ref_d, row.ref_X, row.ref_Y, row.ref_Z):
            u0, v0 = int(u), int(v) - int(row.offset_y)            # the raw pixel
            assert (u0, v0 + row.offset_y) == (u, v) and np.isfinite(published[v0, u0])
            x_cv, y_cv, depth = ref[v0, u0]
            rel = np.abs(np.array([X, -Y, -Z]) - (depth, x_cv, y_cv)) / depth
            d_err = d - published[v0, u0] - PUBLISHED["doffs"]
            print(f"\n{name}, reference pixel ({u:.0f}, {v:.0f}): d off by {d_err:+.1e} px, the point by "
                  f"{rel.max():.1e} of its depth ({rel.max() / depth_bound(published[v0, u0]):.2f} of the bound)")
            assert abs(d_err) <= QUANTUM + 1e-5, (d, published[v0, u0])
            assert rel.max() <= depth_bound(published[v0, u0]), (name, rel, (X, Y, Z), ref[v0, u0])
            assert 1.5 < X < 4.0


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


@pytest.mark.slow   # the suite's 10 minutes on 2 cores (703 s at 1b3bf77); run by hand (make test-slow)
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
