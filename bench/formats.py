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


def main() -> int:
    tmp = Path(tempfile.mkdtemp())
    out = {}
    # every flag calibrate writes, so that calibration.json meets the schema
    cal = make_cal(flags={**{f: False for f in text.FLAG_WORDS}, "b_from_prior": True, "b_placeholder": True})
    K, R, T = true_rig(RIG); X, uv_l, uv_r = gt_correspondences()
    R1, R2, P1, P2, Q, *_ = true_rectification()
    # OpenCV
    fs = cv2.FileStorage(str(opencv.write_opencv_yaml(cal, tmp / "c.yaml")), cv2.FILE_STORAGE_READ)
    n = {k: fs.getNode(k).mat() for k in ("K1", "D1", "K2", "D2", "R", "T", "E", "F", "R1", "R2", "P1", "P2", "Q")}
    size = tuple(int(fs.getNode("image_size").at(i).real()) for i in range(2))
    cv = cv2.stereoRectify(n["K1"], n["D1"], n["K2"], n["D2"], size, n["R"], n["T"])
    h = lambda uv: np.array([uv[0], uv[1], 1.0])
    out["opencv calibration.yaml"] = {"reader": "cv2.FileStorage", "stereoRectify of the read values vs stored R1..Q": max(np.abs(a - b).max() for a, b in zip(cv[:5], [n[k] for k in ("R1", "R2", "P1", "P2", "Q")])),
      "true matches' Sampson distance under F (px)": max(np.sqrt(cv2.sampsonDistance(h(p), h(q), n["F"])) for p, q in zip(uv_l, uv_r)),
      "R, T vs truth": max(np.abs(n["R"] - R).max(), np.abs(n["T"][:, 0] - T).max())}
    # ROS
    info = {e: yaml.safe_load(ros.write_camera_info(cal, tmp / f"{e}.yaml", e).read_text()) for e in ("left", "right")}
    M = lambda d: np.array(d["data"]).reshape(d["rows"], d["cols"])
    rect = {e: cv2.undistortPoints(uv[:, None], M(info[e]["camera_matrix"]), M(info[e]["distortion_coefficients"]), R=M(info[e]["rectification_matrix"]), P=M(info[e]["projection_matrix"])[:, :3])[:, 0] for e, uv in (("left", uv_l), ("right", uv_r))}
    Pr = M(info["right"]["projection_matrix"])
    out["ROS left/right.yaml"] = {"reader": "PyYAML (camera_calibration_parsers' layout)", "row difference of rectified true matches (px)": float(np.abs(rect["left"][:, 1] - rect["right"][:, 1]).max()),
      "-Tx/fx' - b (m)": float(abs(-Pr[0, 3] / Pr[0, 0] - np.linalg.norm(T))), "P vs stereoRectify of the truth": float(max(np.abs(M(info["left"]["projection_matrix"]) - P1).max(), np.abs(Pr - P2).max()))}
    # Kalibr
    ch = yaml.safe_load(kalibr.write_camchain(cal, tmp / "k.yaml").read_text())
    Tc = np.array(ch["cam1"]["T_cn_cnm1"]); fu, fv, pu, pv = ch["cam1"]["intrinsics"]
    proj = cv2.projectPoints(X @ Tc[:3, :3].T + Tc[:3, 3], np.zeros(3), np.zeros(3), np.array([[fu, 0, pu], [0, fv, pv], [0, 0, 1]]), None)[0][:, 0]
    out["Kalibr camchain.yaml"] = {"reader": "PyYAML (Kalibr's layout)", "left points through T_cn_cnm1 and cam1 vs true right pixels (px)": float(np.abs(proj - uv_r).max())}
    # COLMAP
    for lens in (None, LENS):
        c = make_cal(distortion=lens); colmap.write_cameras(c, tmp / "cameras.txt"); (tmp / "images.txt").write_text(""); (tmp / "points3D.txt").write_text("")
        rec = pycolmap.Reconstruction(); rec.read_text(str(tmp))
        rig = pycolmap.read_rig_config(str(colmap.write_rig_config(c, tmp / "rig.json")))[0].cameras[1].cam_from_rig
        worst = 0.0
        for idx, eye in ((1, "left"), (2, "right")):
            pts = X if eye == "left" else X @ R.T + T
            D = np.zeros(5) if lens is None else np.asarray(lens[eye])
            ours = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, D)[0][:, 0] + 0.5
            theirs = np.array([rec.cameras[idx].img_from_cam(p / p[2]) for p in pts])
            worst = max(worst, float(np.abs(theirs - ours).max()))
        out[f"COLMAP cameras.txt + rig_config.json ({'OPENCV' if lens else 'PINHOLE'})"] = {"reader": "pycolmap 4.2.1 (Reconstruction.read_text, read_rig_config)", "img_from_cam vs cv2.projectPoints + 0.5 (px)": worst, "cam_from_rig vs R, T": float(max(np.abs(rig.rotation.matrix() - R).max(), np.abs(rig.translation - T).max()))}
    # KITTI raw
    kitti.write_kitti_raw_calib(cal, tmp / "calib_cam_to_cam.txt"); (tmp / "calib_velo_to_cam.txt").write_text("R: 1 0 0 0 1 0 0 0 1\nT: 0 0 0\n")
    ld = pykitti.raw.__new__(pykitti.raw); ld.calib_path = str(tmp); d = ld._load_calib_cam_to_cam("calib_velo_to_cam.txt", "calib_cam_to_cam.txt")
    worst = 0.0
    for Pk, uv, Rr, P in ((d["P_rect_00"], uv_l, R1, P1), (d["P_rect_10"], uv_r, R2, P2)):
        hh = np.c_[X, np.ones(len(X))] @ (Pk @ d["R_rect_00"]).T
        worst = max(worst, float(np.abs(hh[:, :2] / hh[:, 2:] - cv2.undistortPoints(uv[:, None], K, None, R=Rr, P=P)[:, 0]).max()))
    out["KITTI calib_cam_to_cam.txt"] = {"reader": "pykitti 0.3.1 raw loader (_load_calib_cam_to_cam)", "P_rect_0i R_rect_00 X vs rectified true pixels (px)": worst, "b_gray - b (m)": float(abs(d["b_gray"] - np.linalg.norm(T)))}
    k = kitti.read_kitti_calib(kitti.write_kitti_calib(cal, tmp / "calib.txt"))
    out["KITTI calib.txt"] = {"reader": "KITTI's `NAME: numbers` layout, parsed", "P0, P1, R0_rect vs stereoRectify of the truth": float(max(np.abs(k["P0"] - P1).max(), np.abs(k["P1"] - P2).max(), np.abs(k["R0_rect"] - R1).max()))}
    # calibration.json
    jsonschema.validate(json.loads(cal.to_json()), json.loads((ROOT / "docs" / "calibration.schema.json").read_text()))
    back = C.Calibration.from_json(cal.to_json())
    out["calibration.json"] = {"reader": "json + jsonschema (docs/calibration.schema.json) + Calibration.from_json", "parameters after a round trip": max(abs(back.params[p] - cal.params[p]) for p in cal.params)}
    print(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
