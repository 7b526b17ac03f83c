"""`pipeline calibrate`'s files (pipeline/calibration.py) against independent oracles: the rig's R, T written out by
hand and projected by cv2.projectPoints, rectified by cv2.stereoRectify / undistortPoints; the Cityscapes JSON read
back by the real `pipeline ingest daimler`; a rendered pair with known depth; the viewers' files read back by
their own readers; bad input."""

import json
import math
import warnings

import cv2
import numpy as np
import pandas as pd
import pytest
import torch

pytest.importorskip("rerun")
pytest.importorskip("mcap_protobuf")

from mcap.reader import make_reader  # noqa: E402
from mcap_protobuf.decoder import DecoderFactory  # noqa: E402
from rerun.chunk import RrdReader  # noqa: E402

from model import camera  # noqa: E402
from model.parameters import PARAMS, UNITS  # noqa: E402
from pipeline import calibration as C  # noqa: E402
from pipeline import ingest  # noqa: E402
from pipeline.formats import cityscapes, kitti, opencv  # noqa: E402
from pipeline.synth import daimler as synth_daimler  # noqa: E402
from pipeline.synth import render  # noqa: E402
from pipeline.synth import scene as sc  # noqa: E402

A = np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]])   # optical from FLU, written out by hand
SIZE = (320, 240)
# a general rig: the right camera ahead, to the right and above, pitched, yawed and rolled
RIG = {"fx": 300.0, "fy": 302.0, "px": 163.5, "py": 117.0, "t": (0.12, -0.55, 0.06), "pitch": 0.06, "yaw": 0.035,
       "roll": -0.025}


def rot(axis: str, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]), "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def true_rig(rig: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K and stereoCalibrate's R, T of the rig, by hand: world_from_flu = R_z(yaw) R_y(pitch) R_x(roll)."""
    K = np.array([[rig["fx"], 0, rig["px"]], [0, rig["fy"], rig["py"]], [0, 0, 1]])
    world_from_flu = rot("z", rig["yaw"]) @ rot("y", rig["pitch"]) @ rot("x", rig["roll"])
    R = A @ world_from_flu.T @ A.T
    return K, R, -R @ A @ np.asarray(rig["t"])


def make_cal(rig: dict = RIG, size=SIZE, **overrides) -> C.Calibration:
    t = np.asarray(rig["t"], float)
    params = {"fx": rig["fx"], "fy": rig["fy"], "px": rig["px"], "py": rig["py"], "b": float(np.linalg.norm(t)),
              "d": 12.5, "tx": t[0], "ty": t[1], "tz": t[2], "pitch": rig["pitch"]}
    fields = dict(params=params, sigma={p: 0.01 * abs(v) + 1e-3 for p, v in params.items()}, image_size=size,
                  model="general", yaw=rig["yaw"], roll=rig["roll"], sigma_yaw=0.002, sigma_roll=0.003, inliers=321,
                  sampson_rms_px=0.41, flags={"f_unobservable": False, "t_unobservable": False, "b_from_prior": True},
                  reference_pixels=[(96.0, 204.0), (224.0, 204.0)], notes=["test rig"])
    fields.update(overrides)
    return C.Calibration(**fields)


def true_rectification(rig: dict = RIG, size=SIZE):
    """cv2.stereoRectify of the true rig, with the rectification the files promise (zero disparity, alpha -1)."""
    K, R, T = true_rig(rig)
    return cv2.stereoRectify(K, np.zeros(5), K, np.zeros(5), size, R, T.reshape(3, 1),
                             flags=cv2.CALIB_ZERO_DISPARITY, alpha=-1)


def gt_correspondences(rig: dict = RIG, n: int = 200, seed: int = 0):
    """Random points in the left optical frame seen by both cameras: (points, left pixels, right pixels)."""
    K, R, T = true_rig(rig)
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-6, 6, n), rng.uniform(-3, 2, n), rng.uniform(4, 40, n)]
    uv_l = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, None)[0][:, 0]
    uv_r = cv2.projectPoints(X, cv2.Rodrigues(R)[0], T, K, None)[0][:, 0]
    return X, uv_l, uv_r


# --- model/camera.py's new formulas -----------------------------------------------------------------------------

def test_rig_stereo_extrinsics_match_hand_and_cv2_projection():
    f = lambda v: torch.tensor([v], dtype=torch.float64)
    world_from_flu = camera.euler_to_rotation(f(RIG["roll"]), f(RIG["pitch"]), f(RIG["yaw"]))
    R, T = camera.rig_stereo_extrinsics(world_from_flu, torch.tensor([RIG["t"]], dtype=torch.float64))
    K, R_hand, T_hand = true_rig(RIG)
    np.testing.assert_allclose(R[0].numpy(), R_hand, atol=1e-14)
    np.testing.assert_allclose(T[0].numpy(), T_hand, atol=1e-14)
    # the right camera's projection of W points (P = K [R | -R t]) is OpenCV's of the left optical points
    X, _, uv_r = gt_correspondences()
    P = camera.projection_matrix(torch.as_tensor(K)[None], camera.world_to_optical_rotation(world_from_flu),
                                 torch.tensor([RIG["t"]], dtype=torch.float64))
    uv, _ = camera.project_points(P, torch.as_tensor(X @ A)[None])                 # A^T x_opt: left FLU = W
    np.testing.assert_allclose(uv[0].numpy(), uv_r, atol=1e-9)
    # pitch only: the same as stereo_extrinsics
    R0, T0 = camera.stereo_extrinsics(f(0.2), torch.tensor([[0.1, -0.5, 0.0]], dtype=torch.float64))
    R1, T1 = camera.rig_stereo_extrinsics(camera.pitch_to_rotation(f(0.2)), torch.tensor([[0.1, -0.5, 0.0]],
                                                                                         dtype=torch.float64))
    torch.testing.assert_close((R0, T0), (R1, T1))


def test_rectified_points_to_world_undoes_r1():
    R1 = true_rectification()[0]
    X, _, _ = gt_correspondences()
    x_rect = X @ R1.T                                                           # left optical -> rectified
    world = camera.rectified_points_to_world(torch.as_tensor(x_rect)[None], torch.as_tensor(R1)[None],
                                             torch.eye(3, dtype=torch.float64)[None],
                                             torch.zeros(1, 3, dtype=torch.float64))[0].numpy()
    np.testing.assert_allclose(world, X @ A, atol=1e-12)                        # FLU = A^T optical
    with pytest.raises(ValueError, match=r"got shape \("):
        camera.rectified_points_to_world(torch.zeros(1, 4, 2), torch.eye(3)[None], torch.eye(3)[None],
                                         torch.zeros(1, 3))


# --- OpenCV YAML, Cityscapes JSON, KITTI calib --------------------------------------------------------------------

@pytest.mark.parametrize("rig", [RIG, {**RIG, "t": (0.0, -0.3, 0.0), "pitch": 0.0, "yaw": 0.0, "roll": 0.0}],
                         ids=["general", "rectified"])
def test_opencv_yaml_read_back_rectifies_gt_correspondences(rig, tmp_path):
    path = opencv.write_opencv_yaml(make_cal(rig), tmp_path / "calibration.yaml")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    node = {n: fs.getNode(n).mat() for n in ("K1", "D1", "K2", "D2", "R", "T", "E", "F", "R1", "R2", "P1", "P2",
                                             "Q")}
    size = fs.getNode("image_size")                       # a plain [width, height]: tuple() of it is stereoRectify's
    node["image_size"] = np.array([int(size.at(i).real()) for i in range(size.size())])
    fs.release()
    K, R, T = true_rig(rig)
    np.testing.assert_allclose(node["K1"], K, atol=1e-12)
    np.testing.assert_array_equal(node["K2"], node["K1"])
    assert not node["D1"].any() and not node["D2"].any() and node["D1"].size == 5
    np.testing.assert_allclose(node["R"], R, atol=1e-12)
    np.testing.assert_allclose(node["T"][:, 0], T, atol=1e-12)
    assert tuple(node["image_size"].ravel()) == SIZE
    # OpenCV's default flags and alpha give the stored rectification
    R1, R2, P1, P2, Q, *_ = cv2.stereoRectify(node["K1"], node["D1"], node["K2"], node["D2"],
                                              tuple(int(v) for v in node["image_size"].ravel()), node["R"], node["T"])
    for name, value in (("R1", R1), ("R2", R2), ("P1", P1), ("P2", P2), ("Q", Q)):
        np.testing.assert_allclose(node[name], value, atol=1e-9, err_msg=name)
    _, uv_l, uv_r = gt_correspondences(rig)
    rect_l = cv2.undistortPoints(uv_l[:, None], node["K1"], node["D1"], R=R1, P=P1)[:, 0]
    rect_r = cv2.undistortPoints(uv_r[:, None], node["K2"], node["D2"], R=R2, P=P2)[:, 0]
    assert np.abs(rect_l[:, 1] - rect_r[:, 1]).max() < 1e-6                        # measured ~1e-12
    assert (rect_l[:, 0] - rect_r[:, 0]).min() > 0                                  # positive disparities
    # E = [T]x R and F: the true correspondences on their epipolar lines (OpenCV's Sampson distance), E with
    # cv2.recoverPose's pose of them
    h = lambda uv: np.array([uv[0], uv[1], 1.0])
    sampson = [cv2.sampsonDistance(h(p), h(q), node["F"]) for p, q in zip(uv_l, uv_r)]
    assert max(sampson) < 1e-16                                                     # px^2, measured ~1e-24
    n_l = cv2.undistortPoints(uv_l[:, None], node["K1"], None)[:, 0]
    n_r = cv2.undistortPoints(uv_r[:, None], node["K2"], None)[:, 0]
    _, R_e, T_e, _ = cv2.recoverPose(node["E"], n_l, n_r, np.eye(3))
    np.testing.assert_allclose(R_e, R, atol=1e-9)
    np.testing.assert_allclose(T_e[:, 0], T / np.linalg.norm(T), atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(node["E"]), np.sqrt(2) * np.linalg.norm(T), rtol=1e-12)


@pytest.fixture(scope="module")
def daimler_raw(tmp_path_factory):
    """A one-frame Cityscapes tree (256 x 128) to carry the Cityscapes JSON into the real ingest."""
    root = tmp_path_factory.mktemp("outputs_daimler")
    synth_daimler.write_daimler(root, 1, seed=0, width=256, height=128)
    return root


def test_cityscapes_json_read_back_by_pipeline_ingest_daimler(daimler_raw, tmp_path):
    size = (256, 128)
    rig = {**RIG, "fx": 240.0, "fy": 241.0, "px": 130.0, "py": 62.5}
    (camera_json,) = (daimler_raw / "camera").rglob("*_camera.json")
    cityscapes.write_cityscapes_json(make_cal(rig, size), camera_json)
    assert ingest.main(["daimler", "--root", str(daimler_raw), "--out", str(tmp_path / "shards"), "--size", "64",
                        "--quiet"]) == 0
    (row,) = pd.read_parquet(tmp_path / "shards" / "daimler-test.parquet").to_dict("records")
    _, _, P1, P2, *_ = true_rectification(rig, size)
    sx, sy = row["scale_x"], row["scale_y"]
    assert (row["orig_width"], row["orig_height"], sx, sy) == (256, 128, 64 / 256, 64 / 128)
    assert row["fx"] == pytest.approx(P1[0, 0] * sx, rel=1e-9) and row["fy"] == pytest.approx(P1[1, 1] * sy, rel=1e-9)
    assert row["px"] == pytest.approx((P1[0, 2] + 0.5) * sx - 0.5, abs=1e-9)      # cv2.resize's pixel centres
    assert row["py"] == pytest.approx((P1[1, 2] + 0.5) * sy - 0.5, abs=1e-9)
    assert row["b"] == pytest.approx(np.linalg.norm(rig["t"]), rel=1e-9)
    assert row["b"] == pytest.approx(-P2[0, 3] / P2[0, 0], rel=1e-9)
    assert (row["tx"], row["ty"], row["tz"], row["pitch"]) == (0.0, 0.0, 0.0, 0.0)


def test_kitti_calib_reprojects_gt_points(tmp_path):
    calib = kitti.read_kitti_calib(kitti.write_kitti_calib(make_cal(), tmp_path / "calib.txt"))
    text = (tmp_path / "calib.txt").read_text().splitlines()
    assert [line.split(":")[0] for line in text] == ["P0", "P1", "P2", "P3", "R0_rect"]
    assert all(len(line.split()) == 13 for line in text[:4])
    np.testing.assert_array_equal(calib["P0"], calib["P2"])
    np.testing.assert_array_equal(calib["P1"], calib["P3"])
    R1, R2, P1, P2, *_ = true_rectification()
    X, uv_l, uv_r = gt_correspondences()
    X_rect = X @ R1.T                                        # GT points in the left rectified frame
    # oracle: OpenCV's projection through the true cameras, then into the rectified views
    rect_l = cv2.undistortPoints(uv_l[:, None], true_rig(RIG)[0], None, R=R1, P=P1)[:, 0]
    rect_r = cv2.undistortPoints(uv_r[:, None], true_rig(RIG)[0], None, R=R2, P=P2)[:, 0]
    for P, oracle in ((calib["P0"], rect_l), (calib["P1"], rect_r)):
        h = np.c_[X_rect, np.ones(len(X))] @ P.T
        assert np.abs(h[:, :2] / h[:, 2:] - oracle).max() < 1e-6                   # measured ~1e-9 (12 digits)
    assert calib["P1"][0, 3] == pytest.approx(-calib["P1"][0, 0] * np.linalg.norm(RIG["t"]), rel=1e-9)
    np.testing.assert_allclose(calib["R0_rect"], R1, atol=1e-11)


# --- rectified pair and cloud on a rendered pair ------------------------------------------------------------------

RENDER = {"fx": 150.0, "fy": 150.0, "px": 130.5, "py": 61.5, "t": (0.1, -0.5, 0.05), "pitch": 0.05, "yaw": 0.03,
          "roll": -0.02}


@pytest.fixture(scope="module")
def rendered():
    """A 256 x 128 pair of the renderer with the RENDER rig (BGR images, left depth along the optical axis)."""
    scene = sc.build_scene("Town01", 3, x_range=(-20.0, 200.0))
    K, _, _ = true_rig(RENDER)
    left_rot = rot("y", 0.04)                                   # the left camera looks slightly down the street
    centre = np.array([10.0, sc.rig_lateral(scene), 1.5])
    right_rot = left_rot @ rot("z", RENDER["yaw"]) @ rot("y", RENDER["pitch"]) @ rot("x", RENDER["roll"])
    left, depth = render.render_view(scene, K, left_rot, centre, 128, 256, 2)
    right, _ = render.render_view(scene, K, right_rot, centre + left_rot @ np.asarray(RENDER["t"]), 128, 256, 2)
    return cv2.cvtColor(left, cv2.COLOR_RGB2BGR), cv2.cvtColor(right, cv2.COLOR_RGB2BGR), depth


def row_offsets(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """|dy| of corners tracked from one image to the other (pyramidal Lucas-Kanade, forward-backward checked)."""
    a, b = (cv2.cvtColor(x, cv2.COLOR_BGR2GRAY) for x in (first, second))
    p0 = cv2.goodFeaturesToTrack(a, 400, 0.01, 4)
    p1, ok1, _ = cv2.calcOpticalFlowPyrLK(a, b, p0, None, winSize=(21, 21), maxLevel=3)
    back, ok2, _ = cv2.calcOpticalFlowPyrLK(b, a, p1, None, winSize=(21, 21), maxLevel=3)
    ok = (ok1[:, 0] == 1) & (ok2[:, 0] == 1) & (np.linalg.norm(back - p0, axis=-1)[:, 0] < 0.2)
    assert ok.sum() >= 50, f"only {ok.sum()} tracked corners"
    return np.abs((p1 - p0)[ok, 0, 1])


def test_rectify_pair_aligns_rows_of_tracked_features(rendered):
    left, right, _ = rendered
    assert np.median(row_offsets(left, right)) > 3.0                            # unrectified: ~8 px
    left_rect, right_rect, rect = C.rectify_pair(make_cal(RENDER, (256, 128)), left, right)
    assert left_rect.shape == left.shape and rect.horizontal
    assert np.median(row_offsets(left_rect, right_rect)) < 0.35                # measured 0.17 px
    # the roll's sign matters: the mirrored roll leaves rows off by about a pixel
    wrong = C.rectify_pair(make_cal({**RENDER, "roll": -RENDER["roll"]}, (256, 128)), left, right)
    assert np.median(row_offsets(*wrong[:2])) > 0.5


def test_rectified_cloud_depth_matches_the_renderer(rendered):
    left, right, depth = rendered
    cal = make_cal(RENDER, (256, 128))
    left_rect, right_rect, rect = C.rectify_pair(cal, left, right)
    points, colors = C.rectified_cloud(left_rect, right_rect, rect)
    assert len(points) > 10_000 and colors.shape == (len(points), 3) and colors.dtype == np.uint8
    # each point in W projected into the left image (K [A | 0]) must sit at the renderer's depth there
    K = true_rig(RENDER)[0]
    x_opt = points.astype(np.float64) @ A.T
    uv = np.round((x_opt @ K.T)[:, :2] / x_opt[:, 2:]).astype(int)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < 256) & (uv[:, 1] >= 0) & (uv[:, 1] < 128)
    truth = depth[uv[inside, 1], uv[inside, 0]]
    seen = np.isfinite(truth)
    assert inside.mean() > 0.95 and seen.mean() > 0.95
    rel = np.abs(x_opt[inside][seen, 2] - truth[seen]) / truth[seen]
    assert np.median(rel) < 0.05                                                # measured 2.0 %
    assert np.median(points[:, 0]) == pytest.approx(np.median(truth[seen]), rel=0.05)   # x forward = depth
    # each point is a pixel of the left rectified view (P1 R1 x_opt) and has its colour, as RGB
    h = (x_opt @ rect.R1.T) @ rect.P1[:, :3].T
    pixel = np.round(h[:, :2] / h[:, 2:]).astype(int)
    np.testing.assert_allclose(h[:, :2] / h[:, 2:], pixel, atol=1e-3)
    np.testing.assert_array_equal(colors, left_rect[pixel[:, 1], pixel[:, 0], ::-1])


def test_a_large_pair_is_block_matched_on_a_bounded_copy(rendered):
    """cloud max_pixels: SGBM on the rectified pair resized to at most that many pixels (a 24 MP pair took 6 GB),
    each point back on the full-size pixel its small-pixel centre covers, at the renderer's depth."""
    left, right, depth = rendered
    cal = make_cal(RENDER, (256, 128))
    left_rect, right_rect, rect = C.rectify_pair(cal, left, right)
    points, _ = C.rectified_cloud(left_rect, right_rect, rect, {"max_pixels": 128 * 64})   # half size each way
    K = true_rig(RENDER)[0]
    x_opt = points.astype(np.float64) @ A.T
    h = (x_opt @ rect.R1.T) @ rect.P1[:, :3].T
    small = (h[:, :2] / h[:, 2:] + 0.5) / 2 - 0.5          # the small copy's pixels: whole numbers
    np.testing.assert_allclose(small, np.round(small), atol=1e-3)
    uv = np.round((x_opt @ K.T)[:, :2] / x_opt[:, 2:]).astype(int)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < 256) & (uv[:, 1] >= 0) & (uv[:, 1] < 128)
    truth = depth[uv[inside, 1], uv[inside, 0]]
    seen = np.isfinite(truth)
    assert len(points) > 2000 and inside.mean() > 0.95 and seen.mean() > 0.95
    assert np.median(np.abs(x_opt[inside][seen, 2] - truth[seen]) / truth[seen]) < 0.05


# --- viewers' files, write_all, calibration.json ------------------------------------------------------------------

def rrd_entities(path) -> dict:
    """{entity path: {column: first value}} of an rrd, read by rerun's own reader."""
    out = {}
    for chunk in RrdReader(path).stream().to_chunks():
        rb = chunk.to_record_batch()
        out.setdefault(chunk.entity_path, {}).update({n: rb.column(n).to_pylist()[0] for n in rb.schema.names})
    return out


def mcap_topics(path) -> tuple[dict, dict]:
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        topics = {}
        for _, channel, _, decoded in reader.iter_decoded_messages():
            topics.setdefault(channel.topic, []).append(decoded)
        return topics, {m.name: m.metadata for m in reader.iter_metadata()}


def test_write_review_read_back(rendered, tmp_path):
    left, right, _ = rendered
    cal = make_cal(RENDER, (256, 128))
    points, colors = C.rectified_cloud(*C.rectify_pair(cal, left, right))
    paths = C.write_review(cal, left, right, tmp_path, cloud=(points, colors))
    entities = rrd_entities(paths["rrd"])
    assert {"/world/cameras/left", "/world/cameras/right", "/world/points", "/calibration"} <= set(entities)
    assert len(entities["/world/points"]["Points3D:positions"]) == len(points)
    np.testing.assert_allclose(entities["/world/points"]["Points3D:positions"], points, atol=1e-6)
    assert entities["/world/cameras/right"]["Transform3D:translation"][0] == pytest.approx(RENDER["t"], abs=1e-7)
    assert json.loads(entities["/calibration"]["TextDocument:text"][0])["parameters"]["fx"]["value"] == 150.0
    topics, metadata = mcap_topics(paths["mcap"])
    assert {"/tf", "/cam_left/camera_info", "/cam_right/camera_info", "/cam_left/image_compressed",
            "/cam_right/image_compressed", "/points"} <= set(topics)
    (cloud,) = topics["/points"]
    assert cloud.frame_id == "base_link" and len(cloud.data) // cloud.point_stride == len(points)
    P2 = np.array(topics["/cam_right/camera_info"][0].P).reshape(3, 4)
    np.testing.assert_allclose(P2, true_rectification(RENDER, (256, 128))[3], atol=1e-9)
    right_tf = [m for m in topics["/tf"] if m.child_frame_id == "cam_right"][0]
    assert (right_tf.translation.x, right_tf.translation.y, right_tf.translation.z) == pytest.approx(RENDER["t"])
    assert metadata["calibration"]["points"] == str(len(points)) and metadata["calibration"]["model"] == "general"


def test_the_viewers_images_of_a_large_pair_are_bounded_with_their_cameras(rendered, tmp_path, monkeypatch):
    """REVIEW_PIXELS: a pair above it is shown resized (a 24 MP pair wrote 200 MB of review files), each camera's
    K and P those of the image shown: a point projects to the same place on the small image as on the big one."""
    left, right, _ = rendered
    cal = make_cal(RENDER, (256, 128))
    monkeypatch.setattr(C, "REVIEW_PIXELS", 128 * 64)
    paths = C.write_review(cal, left, right, tmp_path, cloud=(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)))
    topics, _ = mcap_topics(paths["mcap"])
    image = cv2.imdecode(np.frombuffer(bytes(topics["/cam_left/image_compressed"][0].data), np.uint8), 1)
    info = topics["/cam_right/camera_info"][0]
    assert image.shape == (64, 128, 3) and (info.width, info.height) == (128, 64)
    K = np.array(info.K).reshape(3, 3)
    full = C.intrinsics(cal, "right")
    np.testing.assert_allclose(K, [[full[0, 0] / 2, 0, (full[0, 2] + 0.5) / 2 - 0.5],
                                   [0, full[1, 1] / 2, (full[1, 2] + 0.5) / 2 - 0.5], [0, 0, 1]], atol=1e-12)
    P2 = np.array(info.P).reshape(3, 4)
    big = true_rectification(RENDER, (256, 128))[3]
    x = np.array([0.3, -0.2, 4.0, 1.0])
    np.testing.assert_allclose((P2 @ x)[:2] / (P2 @ x)[2], ((big @ x)[:2] / (big @ x)[2] + 0.5) / 2 - 0.5, atol=1e-9)
    pinhole = rrd_entities(paths["rrd"])["/world/cameras/left"]
    assert pinhole["Pinhole:resolution"][0] == pytest.approx([128, 64])


def test_write_all_files_and_calibration_json(rendered, tmp_path):
    left, right, _ = rendered
    cal = make_cal(RENDER, (256, 128), flags={"f_unobservable": True, "b_from_prior": True})
    paths = C.write_all(cal, left, right, tmp_path)
    assert {k: p.name for k, p in paths.items()} == C.FILES and all(p.stat().st_size > 0 for p in paths.values())
    assert cv2.imread(str(paths["left_rect"])).shape == left.shape
    data = json.loads(paths["json"].read_text())
    assert data["format"] == C.FORMAT and data["version"] == C.VERSION and data["model"] == "general"
    assert list(data["parameters"]) == list(PARAMS)
    assert all(data["parameters"][p]["unit"] == UNITS[p] for p in PARAMS) and data["yaw"]["unit"] == "rad"
    assert data["parameters"]["fx"]["source"] == "prior" and data["parameters"]["b"]["source"] == "prior"
    assert data["parameters"]["pitch"]["source"] == "geometry" and data["parameters"]["px"]["source"] == "fixed"
    assert data["image_size"] == {"width": 256, "height": 128} and data["inliers"] == 321
    back = C.Calibration.from_json(paths["json"].read_text())
    assert back.params == cal.params and back.sigma == cal.sigma and back.yaw == cal.yaw and back.roll == cal.roll
    assert (back.image_size, back.flags, back.sampson_rms_px) == ((256, 128), cal.flags, cal.sampson_rms_px)
    assert back.reference_pixels == cal.reference_pixels and back.notes == cal.notes
    assert back.to_json() == paths["json"].read_text()


def test_blank_pair_gives_an_empty_cloud_not_an_error(tmp_path):
    blank = np.full((SIZE[1], SIZE[0], 3), 128, np.uint8)
    paths = C.write_all(make_cal(), blank, blank.copy(), tmp_path)
    assert "/world/points" in rrd_entities(paths["rrd"])
    (cloud,) = mcap_topics(paths["mcap"])[0]["/points"]
    assert len(cloud.data) == 0


def test_vertical_rig_gets_no_horizontal_formats(tmp_path):
    cal = make_cal({**RIG, "t": (0.0, -0.05, 0.4), "yaw": 0.0, "roll": 0.0})
    with pytest.raises(ValueError, match="vertical"):
        kitti.write_kitti_calib(cal, tmp_path / "calib.txt")
    blank = np.zeros((SIZE[1], SIZE[0], 3), np.uint8)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        paths = C.write_all(cal, blank, blank, tmp_path)
    assert "cityscapes" not in paths and "kitti" not in paths and "yaml" in paths
    assert any("vertical" in str(w.message) for w in caught)


def _with(params=None, **fields):
    cal = make_cal()
    cal.params.update(params or {})
    for k, v in fields.items():
        setattr(cal, k, v)
    return cal


@pytest.mark.parametrize("cal,size,match", [
    (_with(), (SIZE[0] + 2, SIZE[1]), "right image is 322x240, left image is 320x240"),
    (_with({"fx": float("nan")}), SIZE, r"params\['fx'\] must be a finite number"),
    (_with({"pitch": float("inf")}), SIZE, r"params\['pitch'\] must be a finite number"),
    (_with(sigma={**make_cal().sigma, "b": -1.0}), SIZE, r"sigma\['b'\] must be >= 0"),
    (_with(sigma={p: 0.1 for p in PARAMS if p != "d"}), SIZE, r"sigma: missing \['d'\]"),
    (_with(yaw=float("nan")), SIZE, "yaw must be a finite number"),
    (_with({"b": 1.0}), SIZE, r"params\['b'\] = 1.0 m must equal \|t\|"),
    (_with({"ty": 0.55}), SIZE, r"params\['ty'\] = 0.55 m: the right camera sits to the left"),
    (_with(model="magic"), SIZE, "model must be one of"),
    (_with(image_size=(320.0, 240)), SIZE, "image_size must be"),
    (_with(image_size=(640, 480)), SIZE, r"left image is 320x240, image_size is \(640, 480\)"),
])
def test_bad_input_raises_a_value_error_naming_the_field(cal, size, match, tmp_path):
    left = np.zeros((SIZE[1], SIZE[0], 3), np.uint8)
    right = np.zeros((size[1], size[0], 3), np.uint8)
    with pytest.raises(ValueError, match=match):
        C.write_all(cal, left, right, tmp_path / "out")
    assert not (tmp_path / "out").exists()                                     # nothing half-written


def test_from_json_names_the_missing_field():
    data = json.loads(make_cal().to_json())
    del data["parameters"]["py"]["sigma"]
    with pytest.raises(ValueError, match="'parameters.py.sigma' is missing"):
        C.Calibration.from_json(json.dumps(data))
    with pytest.raises(ValueError, match="version"):
        C.Calibration.from_json(json.dumps({**json.loads(make_cal().to_json()), "version": 99}))


# --- lens distortion (the solver's, as OpenCV's 5-vector) -----------------------------------------------------------

LENS = {"left": [-0.2, 0.05, 0.0, 0.0, 0.0], "right": [-0.1, 0.02, 0.0, 0.0, 0.0]}   # two different barrel lenses


def distorted_grid(rig: dict = RIG, margin: float = 8.0):
    """A grid of points on a plane 6 m ahead (rows of it are straight lines), kept where OpenCV's distorted
    projections (cv2.projectPoints with LENS) fall inside both images: (points in the left optical frame, left
    pixels, right pixels)."""
    K, R, T = true_rig(rig)
    xs, ys = np.meshgrid(np.linspace(-5.0, 5.0, 21), np.linspace(-3.6, 3.6, 13))
    X = np.c_[xs.ravel(), ys.ravel(), np.full(xs.size, 6.0)]
    uv_l = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, np.array(LENS["left"]))[0][:, 0]
    uv_r = cv2.projectPoints(X, cv2.Rodrigues(R)[0], T, K, np.array(LENS["right"]))[0][:, 0]
    inside = lambda uv: (uv >= margin).all(1) & (uv <= np.array(SIZE) - 1 - margin).all(1)
    keep = inside(uv_l) & inside(uv_r)
    return X[keep], uv_l[keep], uv_r[keep]


def rectified_pixels(rect: C.Rectification, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where the points X (left optical frame) belong in the rectified views: P1, P2 of R1 X (pinhole, no lens)."""
    h = np.c_[X @ rect.R1.T, np.ones(len(X))]
    return [(h @ P.T)[:, :2] / (h @ P.T)[:, 2:] for P in (rect.P1, rect.P2)]


def inside_both(left_at: np.ndarray, right_at: np.ndarray, margin: float) -> np.ndarray:
    """(N,) bool: rectified pixels inside both rectified views by margin (a barrel lens's corners fall outside)."""
    inside = lambda uv: (uv >= margin).all(1) & (uv <= np.array(SIZE) - 1 - margin).all(1)
    return inside(left_at) & inside(right_at)


def test_distortion_reaches_the_yaml_and_the_rectification_maps(tmp_path):
    cal = make_cal(distortion=LENS)
    path = opencv.write_opencv_yaml(cal, tmp_path / "calibration.yaml")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    node = {n: fs.getNode(n).mat() for n in ("K1", "D1", "K2", "D2", "R", "T", "R1", "R2", "P1", "P2", "Q")}
    node["image_size"] = np.array([fs.getNode("image_size").at(i).real() for i in range(2)], int)
    fs.release()
    np.testing.assert_array_equal(node["D1"], [LENS["left"]])
    np.testing.assert_array_equal(node["D2"], [LENS["right"]])
    # the stored rotations are OpenCV's of the stored K, D, R, T (default flags and alpha); this barrel lens's
    # corners reach beyond stereoRectify's frame, so its P's were refitted to keep them (the file says so)
    R1, R2, P1, P2, Q, *_ = cv2.stereoRectify(node["K1"], node["D1"], node["K2"], node["D2"], SIZE, node["R"],
                                              node["T"])
    for name, value in (("R1", R1), ("R2", R2)):
        np.testing.assert_allclose(node[name], value, atol=1e-9, err_msg=name)
    assert C.rectification(cal).refitted and "refitted" in path.read_text()
    assert node["P1"][0, 0] < P1[0, 0] and C.rectification(cal).kept_share() > C.Rectification(
        node["K1"], R1, R2, P1, P2, Q, SIZE, node["D1"].ravel(), node["D2"].ravel()).kept_share() + C.KEPT_GAIN
    # cv2.initUndistortRectifyMap's maps (the product's) fetch each rectified pixel from where OpenCV's distorted
    # projection put the point, so a point lands on the same row of both rectified views
    X, uv_l, uv_r = distorted_grid()
    assert len(X) > 80 and np.linalg.norm(uv_l - np.array(SIZE) / 2, axis=1).max() > 160   # out to the corners
    for lens, worst in ((cal, 0.01), (make_cal(), 3.0)):                     # without the lens: pixels off
        rect = C.rectification(lens)
        at = rectified_pixels(rect, X)
        keep = inside_both(*at, 1.0)
        assert keep.sum() > 70
        errors = []
        for eye, want, where in zip(("left", "right"), (uv_l, uv_r), at):
            grid = where[keep].astype(np.float32).reshape(1, -1, 2)
            got = np.stack([cv2.remap(m, grid[..., 0], grid[..., 1], cv2.INTER_LINEAR)[0] for m in rect.maps(eye)], -1)
            errors.append(np.abs(got - want[keep]).max())
        # measured 0.0003 px with the lens, 4.8 and 9.3 px without
        assert (max(errors) < worst) if lens is cal else (min(errors) > worst), errors
    left_at, right_at = rectified_pixels(C.rectification(cal), X)
    np.testing.assert_allclose(left_at[:, 1], right_at[:, 1], atol=1e-9)      # rows agree (zero disparity rig)


def blob_image(uv: np.ndarray, sigma: float = 1.3) -> np.ndarray:
    """An 8-bit BGR image of Gaussian dots centred at the (subpixel) pixels uv (N,2), on black."""
    vs, us = np.mgrid[0:SIZE[1], 0:SIZE[0]]
    image = np.zeros(us.shape)
    for u, v in uv:
        image = np.maximum(image, np.exp(-((us - u) ** 2 + (vs - v) ** 2) / (2 * sigma ** 2)))
    return cv2.cvtColor(np.round(255 * image).astype(np.uint8), cv2.COLOR_GRAY2BGR)


def centroids(image: np.ndarray, near: np.ndarray, half: int = 4) -> np.ndarray:
    """Intensity-weighted centroids (N,2) of the dots of `image` in windows around the pixels `near`."""
    grey = image[..., 0].astype(np.float64)
    out = []
    for u, v in np.round(near).astype(int):
        patch = grey[v - half:v + half + 1, u - half:u + half + 1]
        dv, du = np.mgrid[-half:half + 1, -half:half + 1]
        out.append([u + (patch * du).sum() / patch.sum(), v + (patch * dv).sum() / patch.sum()])
    return np.array(out)


def test_rectify_pair_straightens_a_distorted_grid_and_every_file_has_the_lens(tmp_path):
    X, uv_l, uv_r = distorted_grid(margin=10.0)
    left, right = blob_image(uv_l), blob_image(uv_r)
    cal = make_cal(distortion={**LENS, "sigma_left": [0.01, 0.004, 0, 0, 0], "sigma_right": [0.02, 0.005, 0, 0, 0]})
    paths = C.write_all(cal, left, right, tmp_path)
    rect = C.rectification(cal)
    left_at, right_at = rectified_pixels(rect, X)
    keep = inside_both(left_at, right_at, 6.0)
    assert keep.sum() > 50
    found = [centroids(cv2.imread(str(paths[key])), at[keep]) for key, at in (("left_rect", left_at),
                                                                           ("right_rect", right_at))]
    # each dot where the pinhole rectified camera sees its point: rows agree, the grid's rows are straight
    assert np.abs(found[0] - left_at[keep]).max() < 0.1 and np.abs(found[1] - right_at[keep]).max() < 0.1
    assert np.abs(found[0][:, 1] - found[1][:, 1]).max() < 0.1     # measured 0.07, 0.05 px; rows 0.04 px
    # the same images rectified as if distortion-free: rows disagree by pixels
    plain = C.rectify_pair(make_cal(), left, right)
    at = rectified_pixels(plain[2], X)
    seen = inside_both(*at, 6.0)
    off = [centroids(view, a[seen]) for view, a in zip(plain[:2], at)]
    assert np.abs(off[0][:, 1] - off[1][:, 1]).max() > 1.0                     # measured 2.2 px
    # calibration.json and calibration.mcap carry the lens
    data = json.loads(paths["json"].read_text())
    assert data["distortion"] == {"model": "opencv_radial", "coefficients": ["k1", "k2", "p1", "p2", "k3"],
                                  **cal.distortion, "fitted": True}
    topics, _ = mcap_topics(paths["mcap"])
    for eye in ("left", "right"):
        info = topics[f"/cam_{eye}/camera_info"][0]
        assert list(info.D) == LENS[eye] and info.distortion_model == "plumb_bob"


def test_distortion_round_trips_through_calibration_json_and_is_validated():
    cal = make_cal(distortion=LENS)
    back = C.Calibration.from_json(cal.to_json())
    assert back.distortion == LENS and back.to_json() == cal.to_json()
    # no distortion: the same block, zeros, fitted false; it reads back as none, as does a file written before it
    data = json.loads(make_cal().to_json())
    assert data["distortion"]["fitted"] is False and data["distortion"]["left"] == [0.0] * 5
    assert data["distortion"]["sigma_left"] is None
    assert C.Calibration.from_json(json.dumps(data)).distortion is None
    del data["distortion"]
    assert C.Calibration.from_json(json.dumps(data)).distortion is None
    for bad, match in (({"left": [0.1] * 4, "right": [0.0] * 5}, r"distortion\['left'\] must be five numbers"),
                       ({**LENS, "right": [float("nan")] + [0.0] * 4}, r"distortion\['right'\] k1 must be a finite"),
                       ({"left": LENS["left"]}, "distortion must be None or"),
                       ({**LENS, "sigma_left": [-0.1] + [0.0] * 4}, r"distortion\['sigma_left'\] k1 must be >= 0")):
        with pytest.raises(ValueError, match=match):
            make_cal(distortion=bad).validate()


def test_a_right_camera_with_its_own_focal_length_reaches_the_yaml_the_maps_and_json(tmp_path):
    """right_focal (the right camera 4 % longer): K2 in the YAML is its own, stereoRectify on the file's values
    rectifies true correspondences (projected by OpenCV with each camera's K) to the same rows, the rectification
    maps agree, and calibration.json round-trips it."""
    ratio = 1.04
    right = {"fx": ratio * RIG["fx"], "fy": ratio * RIG["fy"], "sigma_fx": 1.5, "sigma_fy": 1.5, "ratio": ratio,
             "sigma_ratio": 0.002}
    cal = make_cal(right_focal=right)
    path = opencv.write_opencv_yaml(cal, tmp_path / "calibration.yaml")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    node = {n: fs.getNode(n).mat() for n in ("K1", "K2", "D1", "D2", "R", "T", "P1", "P2", "R1", "R2")}
    fs.release()
    K, R, T = true_rig(RIG)
    K2 = K.copy()
    K2[0, 0], K2[1, 1] = right["fx"], right["fy"]
    np.testing.assert_allclose(node["K1"], K, atol=1e-12)
    np.testing.assert_allclose(node["K2"], K2, atol=1e-12)
    X, uv_l, _ = gt_correspondences()
    uv_r = cv2.projectPoints(X, cv2.Rodrigues(R)[0], T, K2, None)[0][:, 0]
    R1, R2, P1, P2, *_ = cv2.stereoRectify(node["K1"], node["D1"], node["K2"], node["D2"], SIZE, node["R"],
                                           node["T"], flags=cv2.CALIB_ZERO_DISPARITY, alpha=-1)
    rect_l = cv2.undistortPoints(uv_l[:, None], node["K1"], None, R=R1, P=P1)[:, 0]
    rect_r = cv2.undistortPoints(uv_r[:, None], node["K2"], None, R=R2, P=P2)[:, 0]
    assert np.abs(rect_l[:, 1] - rect_r[:, 1]).max() < 1e-6
    rect = C.rectification(cal)
    np.testing.assert_allclose(rect.P2, P2, atol=1e-9)
    mapx, mapy = rect.maps("right")
    expected = cv2.initUndistortRectifyMap(K2, np.zeros(5), R2, P2, SIZE, cv2.CV_32FC1)
    np.testing.assert_allclose(mapx, expected[0], atol=1e-3)
    assert C.rig_cameras(cal)["right"][0][0, 0] == right["fx"] and C.rig_cameras(cal)["left"][0][0, 0] == RIG["fx"]
    back = C.Calibration.from_json(cal.to_json())
    assert back.right_focal == pytest.approx(right)
    assert C.Calibration.from_json(make_cal().to_json()).right_focal is None
    with pytest.raises(ValueError, match="right_focal"):
        make_cal(right_focal={**right, "fx": -1.0}).validate()


# --- rectification that keeps the image ---------------------------------------------------------------------------

def overlap_share(cal) -> float:
    """The physical bound of the kept share: the left image's pixels whose rays (at infinity) the right camera
    sees, by cv2.projectPoints of the rotated rays."""
    K, R, _ = true_rig({**RIG, **{k: cal.params[k] for k in ("fx", "fy", "px", "py", "pitch")},
                        "t": tuple(cal.params[k] for k in ("tx", "ty", "tz")), "yaw": cal.yaw, "roll": cal.roll})
    w, h = cal.image_size
    xs, ys = np.meshgrid(np.arange(2.5, w, 5), np.arange(2.5, h, 5))
    rays = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], -1) @ np.linalg.inv(K).T
    uv = cv2.projectPoints(rays, cv2.Rodrigues(R)[0], np.zeros(3), K, None)[0][:, 0]
    front = rays @ R.T
    return float(np.mean((front[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0)
                         & (uv[:, 1] <= h - 1)))


def test_kept_share_is_the_views_overlap_on_a_mild_rig():
    cal = make_cal({**RIG, "yaw": 0.17, "pitch": 0.0, "roll": 0.0, "t": (0.0, -0.5, 0.0)})   # turned by 10 deg
    rect = C.rectification(cal)
    assert not rect.refitted
    assert rect.kept_share() == pytest.approx(overlap_share(cal), abs=0.02)       # measured 0.006 apart
    assert rect.kept_share() < 0.95


CONVERGED = {**RIG, "fx": 140.0, "fy": 140.0, "px": 159.5, "py": 119.5, "t": (0.48, -0.44, 0.1), "pitch": -0.03,
             "yaw": 0.0, "roll": 0.0}   # the right camera 0.48 m ahead: stereoRectify turns both by ~48 deg


def test_a_converged_rig_is_rectified_to_keep_the_image(tmp_path):
    cal = make_cal(CONVERGED)
    K, R, T = true_rig(CONVERGED)
    opencv_kept = C.Rectification(K, *cv2.stereoRectify(K, np.zeros(5), K, np.zeros(5), SIZE, R, T.reshape(3, 1),
                                                        flags=cv2.CALIB_ZERO_DISPARITY, alpha=-1)[:5], SIZE).kept_share()
    rect = C.rectification(cal)
    assert rect.refitted and rect.kept_share() > 0.75 and opencv_kept < 0.05         # measured 0.81 and 0.0
    assert rect.kept_share() <= overlap_share(cal) + 0.01                            # of at most 0.95
    # still a rectification: true matches on one row, positive disparity, Q's points the true ones
    X, uv_l, uv_r = gt_correspondences(CONVERGED)
    X = X[X[:, 2] > 0]
    rect_l = cv2.undistortPoints(uv_l[:, None], K, None, R=rect.R1, P=rect.P1)[:, 0]
    rect_r = cv2.undistortPoints(uv_r[:, None], K, None, R=rect.R2, P=rect.P2)[:, 0]
    assert np.abs(rect_l[:, 1] - rect_r[:, 1]).max() < 1e-6
    disparity = rect_l[:, 0] - rect_r[:, 0]
    assert disparity.min() > 0
    points = cv2.perspectiveTransform(np.c_[rect_l, disparity][:, None], rect.Q)[:, 0]
    np.testing.assert_allclose(points, gt_correspondences(CONVERGED)[0] @ rect.R1.T, atol=1e-6)
    assert rect.Q[0, 0] == pytest.approx(1.0) and rect.Q[2, 3] == pytest.approx(rect.P1[0, 0])
    # calibration.json says how, the YAML names it, a rig keeping less than half gets a warning
    data = json.loads(cal.to_json())["rectification"]
    assert data["method"] == "refitted" and data["kept_share"] == pytest.approx(rect.kept_share(), abs=1e-4)
    assert data["focal_scale"] == pytest.approx(rect.P1[0, 0] / 140.0)
    assert "refitted" in opencv.write_opencv_yaml(cal, tmp_path / "c.yaml").read_text()
    left = np.random.default_rng(1).integers(0, 255, (SIZE[1], SIZE[0], 3), dtype=np.uint8)
    with pytest.warns(UserWarning, match="keeps .* of the left image"):
        C.write_all(cal, left, left.copy(), tmp_path / "out")


@pytest.mark.parametrize("where", ["write", "init", "close"])
@pytest.mark.parametrize("fails", ["RerunCalibration", "McapCalibration"])
def test_a_viewer_file_stopped_midway_never_stands_under_its_final_name(fails, where, monkeypatch, tmp_path):
    """SIGTERM (SystemExit) while calibration.rrd or .mcap is written: neither is left under its final name half
    written, and no temporary file stays behind. On main a stop at the end of the writer's set-up (its temporary
    file open, the writer not yet returned) or inside its close left the temporary file (bench/reliability_calibrate
    .py's signal:SIGTERM_*_writing cases)."""
    from viz import mcap_writer, rerun_writer
    cls = getattr(rerun_writer if fails == "RerunCalibration" else mcap_writer, fails)
    real = getattr(cls, {"write": "write", "init": "__init__", "close": "close"}[where])

    def stopped(self, *args, **kwargs):
        if where == "init":
            real(self, *args, **kwargs)   # the temporary file is open: then the signal
        raise SystemExit(143)
    monkeypatch.setattr(cls, {"write": "write", "init": "__init__", "close": "close"}[where],
                        stopped if where != "close" else
                        lambda self, commit=True: stopped(self) if commit else real(self, commit=False))
    left = np.random.default_rng(2).integers(0, 255, (SIZE[1], SIZE[0], 3), dtype=np.uint8)
    with pytest.raises(SystemExit):
        C.write_review(make_cal(), left, left.copy(), tmp_path)
    name = C.FILES["rrd" if fails == "RerunCalibration" else "mcap"]
    assert not (tmp_path / name).exists()
    assert not [p.name for p in tmp_path.iterdir() if ".stereocal-partial-" in p.name]


def test_sift_on_a_large_image_runs_on_a_bounded_copy_in_the_images_pixels(rendered):
    """matching sift_max_pixels: SIFT of an image twice the bound is found on a copy at half size (OpenCV's SIFT
    took 5.6 GB for a 24 MP image) and its keypoints land on the big image's pixels: those of SIFT on the
    original, mapped by u' = 2 (u + 0.5) - 0.5."""
    from pipeline import matching
    grey = cv2.cvtColor(rendered[0], cv2.COLOR_BGR2GRAY)
    big = cv2.resize(grey, (512, 256), interpolation=cv2.INTER_CUBIC)
    config = matching.make_config({"sift_max_pixels": 256 * 128})
    points, descriptors = matching.sift_features(big, config)
    direct, _ = matching.sift_features(grey, config)
    assert len(points) > 100 and descriptors.shape == (len(points), 128)
    mapped = 2 * (direct + 0.5) - 0.5
    nearest = np.min(np.linalg.norm(points[:, None] - mapped[None], axis=-1), axis=1)
    assert np.median(nearest) < 0.2, np.median(nearest)   # measured 0.0: the copy is the original's size
