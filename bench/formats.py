"""The formats' round trips as one table of largest differences (issue 24), printed as JSON. Run by hand:

    .venv/bin/python bench/formats.py

Each file of pipeline/formats/ written for the tests' general rig (tests/test_calibration_outputs.py: RIG, its true
correspondences and cv2.stereoRectify of the truth), read back by the reader its users have (cv2.FileStorage,
PyYAML, pycolmap, pykitti's raw loader, jsonschema) and compared with the truth: the largest difference of each
comparison. tests/test_formats.py asserts the same comparisons with tolerances.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import cv2
import jsonschema
import numpy as np
import pycolmap
import pykitti
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from pipeline import calibration as C  # noqa: E402
from pipeline.formats import colmap, kalibr, kitti, opencv, ros, text  # noqa: E402
from test_calibration_outputs import LENS, RIG, gt_correspondences, make_cal, true_rectification, true_rig  # noqa: E402
from test_formats import read_colmap_cameras  # noqa: E402

K, R, T = true_rig(RIG)
X, UV_L, UV_R = gt_correspondences()
R1, R2, P1, P2, Q, *_ = true_rectification()
worst = lambda *arrays: float(max(np.abs(a).max() for a in arrays))   # noqa: E731


def rectified(uv, K_, D, R_, P):
    return cv2.undistortPoints(uv[:, None], K_, D, R=R_, P=P)[:, 0]


def opencv_yaml(cal, tmp: Path) -> dict:
    fs = cv2.FileStorage(str(opencv.write_opencv_yaml(cal, tmp / "c.yaml")), cv2.FILE_STORAGE_READ)
    n = {k: fs.getNode(k).mat() for k in ("K1", "D1", "K2", "D2", "R", "T", "E", "F", "R1", "R2", "P1", "P2", "Q")}
    size = tuple(int(fs.getNode("image_size").at(i).real()) for i in range(2))
    again = cv2.stereoRectify(n["K1"], n["D1"], n["K2"], n["D2"], size, n["R"], n["T"])[:5]
    h = lambda uv: np.array([uv[0], uv[1], 1.0])   # noqa: E731
    sampson = [np.sqrt(cv2.sampsonDistance(h(p), h(q), n["F"])) for p, q in zip(UV_L, UV_R)]
    return {"reader": "cv2.FileStorage",
            "stereoRectify of the read values vs stored R1..Q": worst(*(a - n[k] for a, k in zip(
                again, ("R1", "R2", "P1", "P2", "Q")))),
            "true matches' Sampson distance under F (px)": float(max(sampson)),
            "R, T vs truth": worst(n["R"] - R, n["T"][:, 0] - T)}


def ros_camera_info(cal, tmp: Path) -> dict:
    M = lambda d: np.array(d["data"]).reshape(d["rows"], d["cols"])   # noqa: E731
    info = {e: yaml.safe_load(ros.write_camera_info(cal, tmp / f"{e}.yaml", e).read_text()) for e in ("left", "right")}
    rows = {e: rectified(uv, M(info[e]["camera_matrix"]), M(info[e]["distortion_coefficients"]),
                         M(info[e]["rectification_matrix"]), M(info[e]["projection_matrix"])[:, :3])
            for e, uv in (("left", UV_L), ("right", UV_R))}
    P_right = M(info["right"]["projection_matrix"])
    return {"reader": "PyYAML (camera_calibration_parsers' layout)",
            "row difference of rectified true matches (px)": worst(rows["left"][:, 1] - rows["right"][:, 1]),
            "-Tx/fx' - b (m)": abs(float(-P_right[0, 3] / P_right[0, 0] - np.linalg.norm(T))),
            "P vs stereoRectify of the truth": worst(M(info["left"]["projection_matrix"]) - P1, P_right - P2)}


def kalibr_camchain(cal, tmp: Path) -> dict:
    chain = yaml.safe_load(kalibr.write_camchain(cal, tmp / "k.yaml").read_text())
    T_cn = np.array(chain["cam1"]["T_cn_cnm1"])
    fu, fv, pu, pv = chain["cam1"]["intrinsics"]
    K1 = np.array([[fu, 0, pu], [0, fv, pv], [0, 0, 1]])
    seen = cv2.projectPoints(X @ T_cn[:3, :3].T + T_cn[:3, 3], np.zeros(3), np.zeros(3), K1, None)[0][:, 0]
    return {"reader": "PyYAML (Kalibr's layout)",
            "left points through T_cn_cnm1 and cam1 vs true right pixels (px)": worst(seen - UV_R)}


def colmap_files(lens, tmp: Path) -> dict:
    cal = make_cal(distortion=lens)
    model = read_colmap_cameras(cal, tmp)
    posed = pycolmap.read_rig_config(str(colmap.write_rig_config(cal, tmp / "rig.json")))[0].cameras[1].cam_from_rig
    errors = []
    for index, eye in ((1, "left"), (2, "right")):
        points = X if eye == "left" else X @ R.T + T
        D = np.zeros(5) if lens is None else np.asarray(lens[eye])
        ours = cv2.projectPoints(points, np.zeros(3), np.zeros(3), K, D)[0][:, 0] + 0.5
        errors.append(np.array([model.cameras[index].img_from_cam(p / p[2]) for p in points]) - ours)
    return {"reader": "pycolmap 4.2.1 (Reconstruction.read_text, read_rig_config)",
            "img_from_cam vs cv2.projectPoints + 0.5 (px)": worst(*errors),
            "cam_from_rig vs R, T": worst(posed.rotation.matrix() - R, posed.translation - T)}


def kitti_raw(cal, tmp: Path) -> dict:
    kitti.write_kitti_raw_calib(cal, tmp / "calib_cam_to_cam.txt")
    (tmp / "calib_velo_to_cam.txt").write_text("R: 1 0 0 0 1 0 0 0 1\nT: 0 0 0\n")
    loader = pykitti.raw.__new__(pykitti.raw)
    loader.calib_path = str(tmp)
    data = loader._load_calib_cam_to_cam("calib_velo_to_cam.txt", "calib_cam_to_cam.txt")
    errors = []
    for P_rect, uv, R_rect, P in ((data["P_rect_00"], UV_L, R1, P1), (data["P_rect_10"], UV_R, R2, P2)):
        h = np.c_[X, np.ones(len(X))] @ (P_rect @ data["R_rect_00"]).T
        errors.append(h[:, :2] / h[:, 2:] - rectified(uv, K, None, R_rect, P))
    return {"reader": "pykitti 0.3.1 raw loader (_load_calib_cam_to_cam)",
            "P_rect_0i R_rect_00 X vs rectified true pixels (px)": worst(*errors),
            "b_gray - b (m)": abs(float(data["b_gray"] - np.linalg.norm(T)))}


def kitti_object(cal, tmp: Path) -> dict:
    calib = kitti.read_kitti_calib(kitti.write_kitti_calib(cal, tmp / "calib.txt"))
    return {"reader": "KITTI's `NAME: numbers` layout, parsed",
            "P0, P1, R0_rect vs stereoRectify of the truth": worst(calib["P0"] - P1, calib["P1"] - P2,
                                                                  calib["R0_rect"] - R1)}


def calibration_json(cal) -> dict:
    jsonschema.validate(json.loads(cal.to_json()), json.loads((ROOT / "docs" / "calibration.schema.json").read_text()))
    back = C.Calibration.from_json(cal.to_json())
    return {"reader": "json + jsonschema (docs/calibration.schema.json) + Calibration.from_json",
            "parameters after a round trip": max(abs(back.params[p] - cal.params[p]) for p in cal.params)}


def main() -> int:
    tmp = Path(tempfile.mkdtemp(prefix="stereocal-bench-formats-"))
    # every flag calibrate writes, so that calibration.json meets the schema
    cal = make_cal(flags={**{f: False for f in text.FLAG_WORDS}, "b_from_prior": True, "b_placeholder": True})
    out = {"opencv calibration.yaml": opencv_yaml(cal, tmp), "ROS left/right.yaml": ros_camera_info(cal, tmp),
           "Kalibr camchain.yaml": kalibr_camchain(cal, tmp),
           "COLMAP cameras.txt + rig_config.json (PINHOLE)": colmap_files(None, tmp),
           "COLMAP cameras.txt + rig_config.json (OPENCV)": colmap_files(LENS, tmp),
           "KITTI calib_cam_to_cam.txt": kitti_raw(cal, tmp), "KITTI calib.txt": kitti_object(cal, tmp),
           "calibration.json": calibration_json(cal)}
    print(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
