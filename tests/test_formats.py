"""pipeline/formats/: each file read back by the reader its users have (OpenCV's FileStorage, PyYAML for ROS's
camera_info and Kalibr's camchain, pycolmap for COLMAP's cameras.txt and rig config, pykitti's raw loader) and
checked against the rig's true projections (cv2.projectPoints, cv2.stereoRectify of the true rig)."""

import json

import cv2
import numpy as np
import pytest
import yaml

from pipeline import calibration as C
from pipeline.formats import colmap, kalibr, kitti, opencv, ros
from test_calibration_outputs import LENS, RIG, SIZE, gt_correspondences, make_cal, true_rectification, true_rig

ROS_KEYS = {"image_width", "image_height", "camera_name", "camera_matrix", "distortion_model",
            "distortion_coefficients", "rectification_matrix", "projection_matrix"}   # camera_calibration_parsers'


def matrix(node: dict) -> np.ndarray:
    return np.array(node["data"], float).reshape(node["rows"], node["cols"])


def test_ros_camera_info_rectifies_true_correspondences(tmp_path):
    info = {eye: yaml.safe_load(ros.write_camera_info(make_cal(), tmp_path / f"{eye}.yaml", eye).read_text())
            for eye in ("left", "right")}
    K, R, T = true_rig(RIG)
    R1, R2, P1, P2, *_ = true_rectification()
    for eye, (R_rect, P) in (("left", (R1, P1)), ("right", (R2, P2))):
        assert set(info[eye]) == ROS_KEYS and info[eye]["camera_name"] == eye
        assert (info[eye]["image_width"], info[eye]["image_height"]) == SIZE
        assert info[eye]["distortion_model"] == "plumb_bob" and matrix(info[eye]["distortion_coefficients"]).shape == (1, 5)
        np.testing.assert_allclose(matrix(info[eye]["camera_matrix"]), K, atol=1e-9)
        np.testing.assert_allclose(matrix(info[eye]["rectification_matrix"]), R_rect, atol=1e-9)
        np.testing.assert_allclose(matrix(info[eye]["projection_matrix"]), P, atol=1e-7)
    P_right = matrix(info["right"]["projection_matrix"])
    assert matrix(info["left"]["projection_matrix"])[0, 3] == 0.0
    np.testing.assert_allclose(-P_right[0, 3] / P_right[0, 0], np.linalg.norm(T), rtol=1e-9)   # Tx = -fx' b
    # image_geometry's StereoCameraModel: rectify each camera's pixels with its own K, D, R, P: rows agree
    _, uv_l, uv_r = gt_correspondences()
    rect = {eye: cv2.undistortPoints(uv[:, None], matrix(info[eye]["camera_matrix"]),
                                     matrix(info[eye]["distortion_coefficients"]),
                                     R=matrix(info[eye]["rectification_matrix"]),
                                     P=matrix(info[eye]["projection_matrix"])[:, :3])[:, 0]
            for eye, uv in (("left", uv_l), ("right", uv_r))}
    assert np.abs(rect["left"][:, 1] - rect["right"][:, 1]).max() < 1e-6


def test_kalibr_camchain_maps_the_left_frame_into_the_right_camera(tmp_path):
    chain = yaml.safe_load(kalibr.write_camchain(make_cal(distortion=LENS), tmp_path / "camchain.yaml").read_text())
    assert set(chain) == {"cam0", "cam1"}
    X, uv_l, uv_r = gt_correspondences()
    T_cn = np.array(chain["cam1"]["T_cn_cnm1"])
    assert T_cn.shape == (4, 4) and np.array_equal(T_cn[3], [0, 0, 0, 1])
    for name, eye, points, seen in (("cam0", "left", X, uv_l), ("cam1", "right", X @ T_cn[:3, :3].T + T_cn[:3, 3],
                                                                 uv_r)):
        cam = chain[name]
        assert cam["camera_model"] == "pinhole" and cam["distortion_model"] == "radtan"
        assert cam["resolution"] == list(SIZE)
        fu, fv, pu, pv = cam["intrinsics"]
        K = np.array([[fu, 0, pu], [0, fv, pv], [0, 0, 1]])
        D = np.array(cam["distortion_coeffs"] + [0.0])
        np.testing.assert_allclose(D, LENS[eye], atol=1e-12)
        # the chain's pose and intrinsics project the left frame's points where the true rig does (no lens)
        projected = cv2.projectPoints(points, np.zeros(3), np.zeros(3), K, None)[0][:, 0]
        np.testing.assert_allclose(projected, seen, atol=1e-7)
    with pytest.raises(ValueError, match="k3"):
        kalibr.camchain_yaml(make_cal(distortion={**LENS, "left": [-0.1, 0.01, 0.0, 0.0, 0.002]}))


def read_colmap_cameras(cal, folder):
    """pycolmap's Reconstruction of the cameras.txt written for cal into folder (with empty images and points)."""
    import pycolmap
    colmap.write_cameras(cal, folder / "cameras.txt")
    (folder / "images.txt").write_text("")
    (folder / "points3D.txt").write_text("")
    model = pycolmap.Reconstruction()
    model.read_text(str(folder))
    return model


@pytest.mark.parametrize("lens", [None, LENS], ids=["pinhole", "opencv"])
def test_colmap_cameras_and_rig_read_by_pycolmap_project_as_opencv(lens, tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    cal = make_cal(distortion=lens)
    model = read_colmap_cameras(cal, tmp_path)
    cameras = {camera_id: model.cameras[camera_id] for camera_id in (1, 2)}
    assert cameras[1].model.name == ("PINHOLE" if lens is None else "OPENCV")
    assert (cameras[1].width, cameras[1].height) == SIZE
    rig = pycolmap.read_rig_config(str(colmap.write_rig_config(cal, tmp_path / "rig_config.json")))
    left, right = rig[0].cameras
    assert left.ref_sensor and not right.ref_sensor and (left.image_prefix, right.image_prefix) == ("left/", "right/")
    K, R, T = true_rig(RIG)
    X, _, _ = gt_correspondences()
    posed = right.cam_from_rig
    np.testing.assert_allclose(posed.rotation.matrix(), R, atol=1e-12)
    np.testing.assert_allclose(posed.translation, T, atol=1e-12)
    for index, eye, config in ((1, "left", left), (2, "right", right)):
        points = X if eye == "left" else X @ R.T + T
        D = np.zeros(5) if lens is None else np.asarray(lens[eye])
        ours = cv2.projectPoints(points, np.zeros(3), np.zeros(3), K, D)[0][:, 0]
        for cam in (cameras[index], config.camera):   # COLMAP's pixel centres at +0.5
            theirs = np.array([cam.img_from_cam(p / p[2]) for p in points])
            np.testing.assert_allclose(theirs, ours + 0.5, atol=1e-6)


def test_kitti_raw_calib_through_pykittis_raw_loader(tmp_path):
    pykitti = pytest.importorskip("pykitti")
    kitti.write_kitti_raw_calib(make_cal(), tmp_path / "calib_cam_to_cam.txt")
    (tmp_path / "calib_velo_to_cam.txt").write_text("R: 1 0 0 0 1 0 0 0 1\nT: 0 0 0\n")   # the velodyne at camera 0
    loader = pykitti.raw.__new__(pykitti.raw)            # only the calibration: no drive on disk
    loader.calib_path = str(tmp_path)
    data = loader._load_calib_cam_to_cam("calib_velo_to_cam.txt", "calib_cam_to_cam.txt")
    K, R, T = true_rig(RIG)
    R1, R2, P1, P2, *_ = true_rectification()
    np.testing.assert_allclose(data["b_gray"], np.linalg.norm(T), rtol=1e-9)
    np.testing.assert_allclose(data["b_rgb"], np.linalg.norm(T), rtol=1e-9)
    np.testing.assert_allclose(data["K_cam0"], P1[:, :3], atol=1e-7)
    # KITTI's rectified projection of camera 0's points, x = P_rect_0i R_rect_00 X: the true rectified pixels
    X, uv_l, uv_r = gt_correspondences()
    for P_rect, uv, R_rect, P in ((data["P_rect_00"], uv_l, R1, P1), (data["P_rect_10"], uv_r, R2, P2)):
        h = np.c_[X, np.ones(len(X))] @ (P_rect @ data["R_rect_00"]).T
        np.testing.assert_allclose(h[:, :2] / h[:, 2:], cv2.undistortPoints(uv[:, None], K, None, R=R_rect, P=P)[:, 0],
                                   atol=1e-6)
    raw = pykitti.utils.read_calib_file(str(tmp_path / "calib_cam_to_cam.txt"))
    np.testing.assert_allclose(raw["R_01"].reshape(3, 3), R, atol=1e-12)
    np.testing.assert_allclose(raw["T_01"], T, atol=1e-12)
    np.testing.assert_allclose(raw["S_00"], SIZE)


def test_stereo_calib_sample_files_are_calibration_yamls_values(tmp_path):
    cal = make_cal(distortion=LENS)
    yaml_path = opencv.write_opencv_yaml(cal, tmp_path / "calibration.yaml")
    read = lambda path, names: (lambda fs: ({n: fs.getNode(n).mat() for n in names}, fs.release())[0])(
        cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ))
    full = read(yaml_path, ("K1", "D1", "K2", "D2", "R", "T", "R1", "R2", "P1", "P2", "Q"))
    intr = read(opencv.write_intrinsics(cal, tmp_path / "intrinsics.yml"), ("M1", "D1", "M2", "D2"))
    extr = read(opencv.write_extrinsics(cal, tmp_path / "extrinsics.yml"), ("R", "T", "R1", "R2", "P1", "P2", "Q"))
    for ours, theirs in (("K1", intr["M1"]), ("K2", intr["M2"]), ("D1", intr["D1"]), ("D2", intr["D2"]),
                         *[(n, extr[n]) for n in ("R", "T", "R1", "R2", "P1", "P2", "Q")]):
        np.testing.assert_array_equal(full[ours], theirs, err_msg=ours)
    np.testing.assert_allclose(intr["D1"].ravel(), LENS["left"], atol=1e-15)


def test_write_all_writes_every_format(tmp_path):
    left = np.random.default_rng(0).integers(0, 255, (SIZE[1], SIZE[0], 3), dtype=np.uint8)
    paths = C.write_all(make_cal(), left, left.copy(), tmp_path)
    assert {k: p.name for k, p in paths.items()} == C.FILES
    assert json.loads((tmp_path / "rig_config.json").read_text())[0]["cameras"][0]["ref_sensor"] is True


@pytest.mark.parametrize("placeholder", [True, False])
def test_the_yaml_files_say_placeholder_only_where_b_is_one(placeholder, tmp_path):
    """b_from_prior is set on every calibration (the images have no scale); only b_placeholder (no baseline
    stated) makes T's length a guess, and only then do the files say so."""
    cal = make_cal(flags={"b_from_prior": True, "b_placeholder": placeholder})
    texts = [opencv.write_opencv_yaml(cal, tmp_path / "c.yaml").read_text(),
             opencv.write_extrinsics(cal, tmp_path / "e.yml").read_text(),
             kalibr.write_camchain(cal, tmp_path / "k.yaml").read_text(),
             ros.write_camera_info(cal, tmp_path / "r.yaml", "right").read_text()]
    assert [("placeholder" in t) for t in texts] == [placeholder] * 4
