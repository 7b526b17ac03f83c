"""pipeline calibrate: finding pairs, the resize undone, one rendered pair end to end, a rectified real pair,
bad input as rejects (never a traceback), and eval's table of the methods."""

import json
import math
import os
import signal
import subprocess
import sys
import time

import cv2
import jsonschema
import numpy as np
import pandas as pd
import pytest
from conftest import pipeline_in_process, validate_calibration_json

from model import camera
from model.parameters import PARAMS
from pipeline import calibrate, evaluate, ingest, train, transforms
from pipeline.decode import decode_image
from pipeline.synth.cli import synth_cvgl


def run_cli(*args, own_process: bool = False):
    """`pipeline calibrate ARGS` in this process, or in its own (own_process: the installed entry point)."""
    if own_process:
        return subprocess.run([sys.executable, "-m", "pipeline.cli", "calibrate", *args], capture_output=True,
                              text=True)
    return pipeline_in_process("calibrate", *args)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    root = tmp_path_factory.mktemp("calibrate_raw")
    synth_cvgl(root, 2, 1, 240, seed=5, progress=False)
    return root


def test_find_pairs_by_folder_name_and_by_file_name(tmp_path):
    for rel in ("a/left/x.png", "a/right/x.png", "b/LeftRGB_01.png", "b/RightRGB_01.png", "c/im0.png",
                "c/im1.png", "d/s_leftImg8bit.png", "d/s_rightImg8bit.png", "e/left_only.png",
                "f/leftImg8bit/test/c/s_leftImg8bit.png", "f/rightImg8bit/test/c/s_rightImg8bit.png"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes(b"")
    pairs = {p.left.relative_to(tmp_path).as_posix(): p.right.relative_to(tmp_path).as_posix()
             for p in calibrate.find_pairs([str(tmp_path)])}
    assert pairs == {"e/left_only.png": "e/right_only.png",   # not there: the pair is a reject (no_right_image)
                     "a/left/x.png": "a/right/x.png", "b/LeftRGB_01.png": "b/RightRGB_01.png",
                     "c/im0.png": "c/im1.png", "d/s_leftImg8bit.png": "d/s_rightImg8bit.png",
                     "f/leftImg8bit/test/c/s_leftImg8bit.png": "f/rightImg8bit/test/c/s_rightImg8bit.png"}
    with pytest.raises(calibrate.CalibrateError, match="no stereo pair"):
        calibrate.find_pairs([str(tmp_path / "e")])
    with pytest.raises(calibrate.CalibrateError, match="nope.png: No such file or directory"):
        calibrate.find_pairs([str(tmp_path / "nope.png"), str(tmp_path / "c/im1.png")])
    (tmp_path / "loop.png").symlink_to(tmp_path / "loop.png")   # on main: "not found"
    with pytest.raises(calibrate.CalibrateError, match="loop.png: Too many levels of symbolic links"):
        calibrate.find_pairs([str(tmp_path / "loop.png"), str(tmp_path / "c/im1.png")])


def test_pairs_whose_names_meet_after_sanitising_or_differ_by_case_are_all_found(tmp_path):
    """On main "x y" and "x_y" (and "é", "ü") wrote 4 pairs into 2 folders, and right.png beside left.PNG was
    neither paired nor reported."""
    for rel in ("x y/left.png", "x y/right.png", "x_y/left.png", "x_y/right.png", "é/left.png", "é/right.png",
                "ü/left.png", "ü/right.png", "c/left.PNG", "c/right.png", "d/Left/a.png", "d/right/a.png",
                "e/left.png"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes(b"")
    pairs = [p for p in calibrate.find_pairs([str(tmp_path)]) if p.right.exists()]
    found = {p.left.relative_to(tmp_path).as_posix(): p.right.relative_to(tmp_path).as_posix() for p in pairs}
    assert found == {f"{d}/left.png": f"{d}/right.png" for d in ("x y", "x_y", "é", "ü")} | \
        {"c/left.PNG": "c/right.png", "d/Left/a.png": "d/right/a.png"}
    names = [p.name for p in pairs]
    assert len(set(names)) == len(names) == 6 and "c_left" in names and "d_Left_a" in names, names
    assert calibrate.find_pairs([str(tmp_path)])[0].name == pairs[0].name   # the same on every run


def test_stored_to_original_undoes_the_ingest_resize():
    K = camera.intrinsics_matrix(*camera.as_float64([[700.0], [690.0], [399.5], [299.5]]))
    sx, sy = 48 / 800, 48 / 600
    fx, fy, px, py = (float(v[0]) for v in camera.matrix_to_intrinsics(
        camera.rescale_intrinsics(K, *camera.as_float64([[sx], [sy]]))))
    stored = {"fx": fx, "fy": fy, "px": px, "py": py, "d": 20.0 * sx, **{p: 0.1 for p in ("b", "tx", "ty", "tz", "pitch")}}
    back = calibrate.stored_to_original(stored, sx, sy)
    assert back["fx"] == pytest.approx(700.0, rel=1e-12) and back["py"] == pytest.approx(299.5, rel=1e-12)
    assert back["d"] == pytest.approx(20.0) and back["b"] == 0.1
    sigma = calibrate.stored_to_original({**stored, "fx": 1.0}, sx, sy, sigma=True)
    assert sigma["fx"] == pytest.approx(1 / sx) and sigma["py"] == pytest.approx(stored["py"] / sy)
    assert sigma["d"] == pytest.approx(20.0)    # d scales with fx (d = fx b / depth), by sx


def test_one_rendered_pair_end_to_end(rendered, tmp_path):
    episode = sorted(rendered.glob("*/episode_*"))[0]
    truth = json.loads((episode / "truth.json").read_text())
    result = run_cli(str(episode / "LeftRGB_000000.png"), str(episode / "RightRGB_000000.png"), "--out",
                     str(tmp_path), "--quiet", own_process=True)
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr and "1 of 1 pair calibrated" in result.stdout
    for name in ("calibration.json", "calibration.yaml", "left_rect.png", "right_rect.png", "calibration.rrd",
                 "calibration.mcap", "calibrations.parquet"):
        assert (tmp_path / name).exists(), name
    cal = json.loads((tmp_path / "calibration.json").read_text())
    assert cal["model"] == "general" and not cal["flags"]["f_unobservable"]
    assert abs(cal["parameters"]["fx"]["value"] / truth["K"][0][0] - 1) < 0.05   # the renderer's K
    assert cal["parameters"]["b"]["source"] == "prior" and cal["flags"]["b_from_prior"]
    assert all(cal["parameters"][p]["sigma"] > 0 for p in PARAMS)
    rows = pd.read_parquet(tmp_path / "calibrations.parquet")
    assert list(rows.method) == ["geometry"] and rows.pred_fx.iloc[0] == cal["parameters"]["fx"]["value"]
    assert rows.pred_yaw.iloc[0] == cal["yaw"]["value"] and rows.sigma_roll.iloc[0] == cal["roll"]["sigma"]
    # the schema in docs/ holds, the covariance's diagonal is the sigmas', R and T are the YAML's
    validate_calibration_json(cal)
    names, C = cal["covariance"]["names"], np.array(cal["covariance"]["matrix"])
    sigma = [cal["parameters"][n]["sigma"] if n in PARAMS else cal[n]["sigma"] for n in names]
    np.testing.assert_allclose(np.sqrt(np.diag(C)), sigma, rtol=1e-9)
    assert np.all(np.linalg.eigvalsh(C / np.outer(sigma, sigma)) > -1e-9)          # a correlation matrix
    fs = cv2.FileStorage(str(tmp_path / "calibration.yaml"), cv2.FILE_STORAGE_READ)
    np.testing.assert_allclose(cal["stereo_extrinsics"]["R"], fs.getNode("R").mat(), atol=1e-12)
    np.testing.assert_allclose(cal["stereo_extrinsics"]["T"], fs.getNode("T").mat()[:, 0], atol=1e-12)
    fs.release()
    for bad in ({**cal, "flags": {**cal["flags"], "matches": True}}, {**cal, "extra": 1}):   # extras are caught
        with pytest.raises(jsonschema.ValidationError):
            validate_calibration_json(bad)


def test_middlebury_rectified_pair_reports_f_unobservable(tmp_path):
    skimage = pytest.importorskip("skimage.data")
    left, right, _ = skimage.stereo_motorcycle()
    for name, image in (("im0.png", left), ("im1.png", right)):
        cv2.imwrite(str(tmp_path / name), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    result = run_cli(str(tmp_path / "im0.png"), str(tmp_path / "im1.png"), "--out", str(tmp_path / "out"), "--quiet")
    assert result.returncode == 0, result.stderr
    cal = json.loads((tmp_path / "out" / "calibration.json").read_text())
    p = {k: v["value"] for k, v in cal["parameters"].items()}
    assert cal["flags"]["f_unobservable"] and cal["parameters"]["fx"]["source"] == "prior"
    assert abs(math.degrees(p["pitch"])) < 0.1 and abs(math.degrees(cal["yaw"]["value"])) < 0.1
    t = np.array([p["tx"], p["ty"], p["tz"]])
    assert abs(t[1]) / np.linalg.norm(t) > 0.999   # the right camera straight to the right (W: -y)
    assert t[1] < 0


@pytest.mark.parametrize("shift", [12, 40])
def test_a_left_image_shifted_sideways_leaves_f_unobservable(tmp_path, shift):
    """The right image = the left moved sideways (an ideal rectified pair of a plane): a rotation of a lens longer
    than any fits it ever better as f grows. On main the fit stopped at the band's wall, 3939 +- 148 px for a
    700 px image, source geometry+prior and no flag; f must be the prior's and said to be."""
    skimage = pytest.importorskip("skimage.data")
    left = cv2.cvtColor(skimage.stereo_motorcycle()[0], cv2.COLOR_RGB2BGR)
    right = cv2.warpAffine(left, np.float32([[1, 0, -shift], [0, 1, 0]]), left.shape[1::-1],
                           borderMode=cv2.BORDER_REFLECT)
    for name, image in (("left.png", left[:, 20:-20]), ("right.png", right[:, 20:-20])):
        cv2.imwrite(str(tmp_path / name), image)
    result = run_cli(str(tmp_path / "left.png"), str(tmp_path / "right.png"), "--out", str(tmp_path / "out"),
                     "--quiet")
    assert result.returncode == 0, result.stderr
    cal = json.loads((tmp_path / "out" / "calibration.json").read_text())
    assert cal["flags"]["f_unobservable"] and cal["parameters"]["fx"]["source"] == "prior", cal["parameters"]["fx"]


def test_bad_pairs_are_rejects_and_the_good_one_is_kept(rendered, tmp_path):
    good = sorted(rendered.glob("*/episode_*"))[0]
    image = cv2.imread(str(good / "LeftRGB_000000.png"))
    cases = {"corrupt": (b"not a png", image), "sizes": (image, image[:100]), "blank": (np.zeros_like(image), image),
             "same": (image, image)}
    for name, (left, right) in cases.items():
        folder = tmp_path / "in" / name
        folder.mkdir(parents=True)
        for side, content in (("left", left), ("right", right)):
            path = folder / f"{side}.png"
            path.write_bytes(content) if isinstance(content, bytes) else cv2.imwrite(str(path), content)
    result = run_cli(str(tmp_path / "in"), "--out", str(tmp_path / "out"), "--quiet")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    kinds = {r["pair"].split("_")[0]: r["kind"] for r in json.loads((tmp_path / "out" / "rejects.json").read_text())}
    assert kinds == {"corrupt": "corrupt_image", "sizes": "size_mismatch", "blank": "blank_image",
                     "same": "identical_images"}
    for side in ("left", "right"):
        (tmp_path / "in" / "ok").mkdir(exist_ok=True)
        (tmp_path / "in" / "ok" / f"{side}.png").write_bytes((good / f"{side.capitalize()}RGB_000000.png").read_bytes())
    result = run_cli(str(tmp_path / "in"), "--out", str(tmp_path / "out2"), "--quiet")
    assert result.returncode == 1 and "1 of 5 pairs calibrated" in result.stdout, result.stdout + result.stderr
    assert "fx " not in result.stdout and "\npair " not in result.stdout              # --quiet: no block, no table
    # without --quiet (and not on a terminal): the good pair's block, then the folder's table with the rejects
    result = run_cli(str(tmp_path / "in"), "--out", str(tmp_path / "out3"))
    cal = json.loads((tmp_path / "out3" / "ok_left" / "calibration.json").read_text())
    fx, sigma = cal["parameters"]["fx"]["value"], cal["parameters"]["fx"]["sigma"]
    block = result.stdout[result.stdout.index("ok_left: "):]
    assert f"fx {fx:.1f} +- {sigma:.1f} px" in block and f"yaw {math.degrees(cal['yaw']['value']):+.3f}" in block
    assert "b 0.5 m: a placeholder, give --baseline M" in block and "files: " + str(tmp_path / "out3" / "ok_left") in block
    table = result.stdout[result.stdout.index("\npair ") + 1:].splitlines()
    assert table[2].startswith("ok_left ") and f"{fx:>8.1f} +- {sigma:<5.1f}" in table[2]
    assert sum("rejected: " in line for line in table) == 4


def test_a_rerun_after_a_pair_went_bad_leaves_no_old_calibration_beside_its_reject(rendered, tmp_path):
    """On main the first run's calibration.json (and the other files) stayed beside a rejects.json listing the
    pair; files that are not calibrate's own are left alone."""
    folder = tmp_path / "in"
    for n, episode in enumerate(sorted(rendered.glob("*/episode_*"))):
        (folder / f"p{n}").mkdir(parents=True)
        for side in ("left", "right"):
            (folder / f"p{n}" / f"{side}.png").write_bytes((episode / f"{side.capitalize()}RGB_000000.png").read_bytes())
    assert run_cli(str(folder), "--out", str(tmp_path / "out"), "--quiet").returncode == 0
    (tmp_path / "out" / "p0_left" / "mine.txt").write_text("the user's")
    (folder / "p0" / "right.png").write_bytes(b"broken")
    result = run_cli(str(folder), "--out", str(tmp_path / "out"), "--quiet")
    assert result.returncode == 1 and "removed 16 files of an earlier calibration" in result.stderr, result.stderr
    rejects = json.loads((tmp_path / "out" / "rejects.json").read_text())
    assert [r["pair"] for r in rejects] == ["p0_left"]
    assert sorted(p.name for p in (tmp_path / "out" / "p0_left").iterdir()) == ["mine.txt"]
    assert (tmp_path / "out" / "p1_left" / "calibration.json").exists()
    keys = set(pd.read_parquet(tmp_path / "out" / "calibrations.parquet").key)
    assert keys == {"p1_left"}, keys


def _png_declaring(width: int, height: int) -> bytes:
    import struct
    import zlib
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xffffffff)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\0" * 100)) + chunk(b"IEND", b""))


def test_files_no_camera_writes_are_rejects_naming_them(rendered, tmp_path, capsys):
    """On main a PNG header declaring 40000 x 40000 and a 3 GB sparse file ended the run in a cv2.error traceback
    (the sparse file read whole into memory first); each is now its pair's reject, the good pair calibrated."""
    good = sorted(rendered.glob("*/episode_*"))[0]
    for name, left in (("huge", _png_declaring(40000, 40000)), ("sparse", None), ("ok", None)):
        (tmp_path / "in" / name).mkdir(parents=True)
        (tmp_path / "in" / name / "right.png").write_bytes((good / "RightRGB_000000.png").read_bytes())
        path = tmp_path / "in" / name / "left.png"
        if name == "sparse":
            path.touch()
            os.truncate(path, 3 << 30)
        else:
            path.write_bytes(left or (good / "LeftRGB_000000.png").read_bytes())
    assert calibrate.main([str(tmp_path / "in"), "--out", str(tmp_path / "out"), "--quiet"]) == 1
    rejects = {r["pair"]: r for r in json.loads((tmp_path / "out" / "rejects.json").read_text())}
    assert {k: r["kind"] for k, r in rejects.items()} == {"huge_left": "image_too_large", "sparse_left": "image_too_large"}
    assert all(r["reason"].startswith(r["left"]) for r in rejects.values())
    assert (tmp_path / "out" / "ok_left" / "calibration.json").exists()


def test_a_folder_s_pairs_that_cannot_be_read_are_rejects_not_dropped(rendered, tmp_path, capsys):
    """On main a left image that is a folder or a FIFO, a right image that is a dangling link or a link loop, and
    left.jpg beside right.jpeg were dropped without a word (a left alone was only a note on stderr); each is now
    in rejects.json with its kind, and the .jpg / .jpeg pair is calibrated."""
    good = sorted(rendered.glob("*/episode_*"))[0]
    left, right = ((good / f"{side}RGB_000000.png").read_bytes() for side in ("Left", "Right"))
    root = tmp_path / "in"
    for name in ("folder", "fifo", "dangling", "loop", "alone", "ok"):
        (root / name).mkdir(parents=True)
    (root / "folder" / "left.png").mkdir()
    os.mkfifo(root / "fifo" / "left.png")
    (root / "dangling" / "right.png").symlink_to(root / "gone.png")
    (root / "loop" / "right.png").symlink_to(root / "loop" / "right.png")
    for name in ("folder", "fifo"):
        (root / name / "right.png").write_bytes(right)
    for name in ("dangling", "loop", "alone"):
        (root / name / "left.png").write_bytes(left)
    cv2.imwrite(str(root / "ok" / "left.jpg"), cv2.imdecode(np.frombuffer(left, np.uint8), cv2.IMREAD_COLOR))
    cv2.imwrite(str(root / "ok" / "right.jpeg"), cv2.imdecode(np.frombuffer(right, np.uint8), cv2.IMREAD_COLOR))
    assert calibrate.main([str(root), "--out", str(tmp_path / "out"), "--quiet"]) == 1
    rejects = {r["pair"]: r for r in json.loads((tmp_path / "out" / "rejects.json").read_text())}
    assert {k: r["kind"] for k, r in rejects.items()} == {
        "folder_left": "unreadable_image", "fifo_left": "unreadable_image", "dangling_left": "unreadable_image",
        "loop_left": "unreadable_image", "alone_left": "no_right_image"}
    assert rejects["dangling_left"]["reason"] == f"{root / 'dangling' / 'right.png'}: No such file or directory"
    assert rejects["loop_left"]["reason"].endswith("right.png: Too many levels of symbolic links")
    assert rejects["fifo_left"]["reason"] == f"{root / 'fifo' / 'left.png'}: not a regular file"
    assert rejects["alone_left"]["reason"].startswith(f"{root / 'alone' / 'left.png'}: no right image")
    assert (tmp_path / "out" / "ok_left" / "calibration.json").exists()
    assert "1 of 6 pairs calibrated, 5 rejected" in capsys.readouterr().out


def test_sigterm_stops_calibrate_cleanly_leaving_no_partial_file_and_no_lock(rendered, tmp_path):
    """On main SIGTERM killed calibrate where it stood: a temporary file and the lock file stayed in OUT."""
    good = sorted(rendered.glob("*/episode_*"))[0]
    for n in range(40):
        for side in ("left", "right"):
            (tmp_path / "in" / f"p{n:02d}").mkdir(parents=True, exist_ok=True)
            os.link(good / f"{side.capitalize()}RGB_000000.png", tmp_path / "in" / f"p{n:02d}" / f"{side}.png")
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "calibrate", str(tmp_path / "in"), "--out",
                             str(out), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None and not (out / "p00_left" / "calibration.json").exists():
            time.sleep(0.02)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM and "stopped by SIGTERM" in err and "Traceback" not in err, err
    left = [p.relative_to(out).as_posix() for p in out.rglob("*") if p.name == ".stereocal.lock"
            or ".stereocal-partial-" in p.name]
    assert not left, left


def test_a_killed_calibrate_s_temporary_files_go_with_the_next_run(rendered, tmp_path):
    """SIGKILL leaves a temporary file (nothing can clean up after it); on main it stayed for ever. The next
    calibrate into that folder removes those of a writer that is gone, for its own files only."""
    good = sorted(rendered.glob("*/episode_*"))[0]
    dead = subprocess.Popen([sys.executable, "-c", ""])
    dead.wait()
    out = tmp_path / "out"
    out.mkdir()
    names = {"gone": f"calibration.rrd.stereocal-partial-{dead.pid}-0123abcd.tmp",
             "gone_table": f"calibrations.parquet.stereocal-partial-{dead.pid}-0123abcd.tmp",
             "alive": f"calibration.mcap.stereocal-partial-{os.getpid()}-89abcdef.tmp",
             "not_ours": f"notes.txt.stereocal-partial-{dead.pid}-0123abcd.tmp", "user": "mine.tmp"}
    for name in names.values():
        (out / name).write_bytes(b"partial")
    result = run_cli(good / "LeftRGB_000000.png", good / "RightRGB_000000.png", "--out", out, "--quiet")
    assert result.returncode == 0, result.stderr
    assert {k for k, name in names.items() if (out / name).exists()} == {"alive", "not_ours", "user"}


def test_12_bit_data_in_a_16_bit_png_keeps_its_contrast():
    """A 12-bit sensor's 0..4095 in a 16-bit PNG: on main its top byte (0..15) was taken, a 'blank' image."""
    ramp = np.tile(np.linspace(0, 4095, 64).astype(np.uint16), (8, 1))
    ok, buf = cv2.imencode(".png", ramp)
    image = decode_image(buf.tobytes(), "x.png")
    assert image.dtype == np.uint8 and np.array_equal(image[..., 0], (ramp >> 4).astype(np.uint8))
    full = (ramp.astype(np.uint32) * 16).astype(np.uint16)   # 16-bit data: the top byte, as before
    assert np.array_equal(decode_image(cv2.imencode(".png", full)[1].tobytes(), "x.png")[..., 0], full >> 8)


def test_unknown_setting_and_no_input_are_clear_errors(tmp_path):
    config = tmp_path / "c.toml"
    config.write_text("min_contrst = 3\n")
    result = run_cli(str(tmp_path), "--out", str(tmp_path / "o"), "--config", str(config))
    assert result.returncode == 2 and "min_contrast" in result.stderr and "Traceback" not in result.stderr
    result = run_cli("--out", str(tmp_path / "o"))
    assert result.returncode == 2 and "LEFT RIGHT" in result.stderr


def test_eval_scores_every_method_on_the_same_pairs(tmp_path):
    rows = []
    for i in range(4):
        gt = {"fx": 500.0, "fy": 500.0, "px": 99.5, "py": 99.5, "b": 0.5, "d": 10.0, "tx": 0.0, "ty": -0.5,
              "tz": 0.0, "pitch": 0.1}
        for method, rel in (("geometry", 0.01), ("network", 0.1)):
            if method == "geometry" and i == 3:
                continue   # geometry missed a pair: the table compares the 3 both answered
            pred = {**gt, "fx": 500.0 * (1 + rel), "pitch": 0.1 + math.radians(rel)}
            if i == 0:   # a plane-dominant pair (the geometry row's flag), its t direction 20 deg off
                pred.update(tx=0.5 * math.sin(math.radians(20)), ty=-0.5 * math.cos(math.radians(20)))
            flags = {"flag_plane_dominant": i == 0} if method == "geometry" else {}
            rows.append({"key": f"k{i}", "method": method, "model": "general", **{f"gt_{p}": gt[p] for p in PARAMS},
                         **{f"pred_{p}": pred[p] for p in PARAMS}, **{f"sigma_{p}": 1.0 for p in PARAMS}, **flags})
    path = tmp_path / "calibrations.parquet"
    pd.DataFrame(rows).to_parquet(path)
    table = evaluate.calibration_scores(pd.read_parquet(path)).set_index("method")
    assert list(table.N) == [3, 3]
    assert table.loc["geometry", "fx rel. error median %"] == pytest.approx(1.0)
    assert table.loc["network", "θp MAE deg"] == pytest.approx(0.1)
    assert table.loc["geometry", "t-direction median deg"] == pytest.approx(0.0, abs=1e-6)
    for method in ("geometry", "network"):   # 1 of 3 beyond 10 deg, and it is the plane-dominant pair
        assert table.loc[method, "t-direction > 10 deg %"] == pytest.approx(100 / 3)
        assert table.loc[method, "plane-dominant pairs %"] == pytest.approx(100 / 3)
        assert table.loc[method, "t-direction > 10 deg % of the others"] == 0.0
    assert table.loc["network", "d nMAE %"] == pytest.approx(0.0) and table.loc["network", "68 % holds fx"] == 0.0
    assert "| geometry | 3 |" in evaluate.score_calibrations(path)
    assert math.isnan(table.loc["geometry", "r(fx)"])   # every true fx the same: no correlation to speak of


def test_calibration_scores_give_fx_nmae_and_its_correlation(tmp_path):
    """nMAE is MAE / mean |GT| (the issue's measure), not the mean relative error; r is Pearson's, as pandas has it."""
    gt_fx, pred_fx = [100.0, 200.0, 400.0], [110.0, 200.0, 380.0]
    base = {"px": 99.5, "py": 99.5, "b": 0.5, "d": 10.0, "tx": 0.0, "ty": -0.5, "tz": 0.0, "pitch": 0.1}
    rows = [{"key": f"k{i}", "method": "hybrid", "model": "general",
             **{f"gt_{p}": v for p, v in {**base, "fx": g, "fy": g}.items()},
             **{f"pred_{p}": v for p, v in {**base, "fx": f, "fy": f}.items()}, **{f"sigma_{p}": 1.0 for p in PARAMS}}
            for i, (g, f) in enumerate(zip(gt_fx, pred_fx))]
    table = evaluate.calibration_scores(pd.DataFrame(rows)).set_index("method")
    assert table.loc["hybrid", "fx nMAE %"] == pytest.approx(100 * 30 / 700)
    assert table.loc["hybrid", "fx rel. error mean %"] == pytest.approx(100 * (0.1 + 0.05) / 3)
    assert table.loc["hybrid", "r(fx)"] == pytest.approx(pd.Series(gt_fx).corr(pd.Series(pred_fx)))


@pytest.mark.slow   # the suite's 10 minutes on 2 cores (1b3bf77 still ran over); run by hand (make test-slow)
def test_rendered_daimler_rig_is_rectified_f_from_the_prior(tmp_path):
    from pipeline.synth.daimler import write_daimler
    write_daimler(tmp_path / "raw", 1, seed=4, width=480, height=240)
    result = run_cli(str(tmp_path / "raw"), "--out", str(tmp_path / "out"), "--quiet")
    assert result.returncode == 0, result.stderr
    cal = json.loads((tmp_path / "out" / "calibration.json").read_text())   # one pair: OUT itself
    p = {k: v["value"] for k, v in cal["parameters"].items()}
    assert cal["flags"]["f_unobservable"] and cal["parameters"]["fx"]["sigma"] > 0.3 * p["fx"]
    assert abs(math.degrees(p["pitch"])) < 0.1
    t = np.array([p["tx"], p["ty"], p["tz"]])
    assert -t[1] / np.linalg.norm(t) > 0.999


@pytest.fixture(scope="module")
def trained(rendered, tmp_path_factory):
    """The two rendered rigs ingested at 48 px (one train, one test) and a model trained for one batch."""
    root = tmp_path_factory.mktemp("calibrate_run")
    ingest.ingest("cvgl", rendered, root / "shards",
                  ingest.make_config({"size": 48, "split": {"train": 0.5, "test": 0.5}}), progress=False)
    train.train(train.make_config({"shards": str(root / "shards"), "out": str(root / "run"), "epochs": 1,
                                   "max_batches": 1, "workers": 0, "val_split": ""}), progress=False)
    return root


def test_shards_and_network_prior_in_original_pixels(trained, rendered, tmp_path):
    result = run_cli("--shards", str(trained / "shards"), "--split", "test", "--run", str(trained / "run"),
                     "--out", str(tmp_path), "--quiet")
    assert result.returncode == 0, result.stderr
    rows = pd.read_parquet(tmp_path / "calibrations.parquet").set_index("method")
    assert set(rows.index) == {"network", "geometry", "hybrid"}
    # the ground truth, back in the raw pixels: the renderer's own K
    test_key = rows.key.iloc[0]
    town, ep = test_key.split("-")[:2]
    truth = json.loads(next(rendered.glob(f"{town}/episode_{int(ep[2:]):04d}/truth.json")).read_text())
    assert rows.loc["hybrid", "gt_fx"] == pytest.approx(truth["K"][0][0], rel=1e-9)
    assert rows.loc["hybrid", "gt_py"] == pytest.approx(truth["K"][1][2], rel=1e-9)
    # the network's prior is what pipeline eval predicts on the stored 48 px images, scaled back to 240 px
    predictions = evaluate.predict(trained / "run", str(trained / "shards"), tmp_path / "eval", ckpt="last",
                                   split="test", progress=False)
    pred = pd.read_parquet(predictions).iloc[0]
    scale = 48 / 240
    assert rows.loc["network", "pred_fx"] == pytest.approx(pred.pred_fx / scale, rel=1e-5)
    assert rows.loc["network", "pred_px"] == pytest.approx((pred.pred_px + 0.5) / scale - 0.5, rel=1e-5)
    assert rows.loc["network", "sigma_d"] == pytest.approx(pred.sigma_d / scale, rel=1e-5)
    assert rows.loc["network", "pred_pitch"] == pytest.approx(pred.pred_pitch, rel=1e-5, abs=1e-7)


def test_the_prior_of_a_non_square_pair_has_square_pixels(trained):
    """The prior passes the resize factors to the network: a 4:3 image stretched to 48 x 48 gets fx = fy in the
    original pixels (without them fx = fy in the stored ones: 4/3 apart)."""
    rng = np.random.default_rng(0)
    left, right = (rng.integers(0, 255, (180, 240, 3), dtype=np.uint8) for _ in range(2))
    prior = calibrate.NetworkPrior(trained / "run", "last")(left, right)
    assert prior["fx"][0] == pytest.approx(prior["fy"][0], rel=1e-5)
    assert prior["fx"][1] == pytest.approx(prior["fy"][1], rel=1e-5)


@pytest.mark.parametrize("flag, note", [("plane_dominant", calibrate.PLANE_NOTE),
                                        ("side_from_order", calibrate.SIDE_NOTE),
                                        ("prior_conflict", calibrate.CONFLICT_NOTE)])
def test_a_flagged_pair_gets_its_note_in_calibration_json(flag, note):
    from model import solver
    result = solver.prior_result(solver.generic_prior(320, 240), 320, 240)
    for flagged in (False, True):
        result.flags[flag] = flagged
        saved = json.loads(calibrate.to_calibration(result, (320, 240), [(100.0, 200.0)]).to_json())
        assert (note in saved["notes"]) is flagged and saved["flags"][flag] is flagged
        assert saved["notes"] == ([note] if flagged else [])


def _direction_error_deg(parameters: dict, truth: dict) -> float:
    u, v = (np.array([p[k] for k in ("tx", "ty", "tz")]) for p in (parameters, truth))
    return math.degrees(math.acos(np.clip(u @ v / np.linalg.norm(u) / np.linalg.norm(v), -1.0, 1.0)))


def test_a_network_prior_the_matches_contradict_is_left_out(tmp_path):
    """A network sure of a t direction 90 deg off and of a pitch 17 deg off (a real indoor pair out of its
    domain): the matches contradict both, they are left out, flagged and named, and the result is as good as the
    matches' own; with the check off the network wins."""
    from pipeline.synth import rig as synth_rig
    folder = synth_rig.write_rig(tmp_path, 0, "general", 1, 320, 240, 7, supersample=1)
    truth = json.loads((folder / "truth.json").read_text())["rig"]
    wrong = {"fx": (truth["fx"], 0.05 * truth["fx"]), "b": (0.25, 0.05), "tx": (0.0, 0.01), "ty": (0.0, 0.01),
             "tz": (-0.25, 0.01), "pitch": (truth["pitch"] + 0.3, 0.005)}
    pair = calibrate.Pair("p", folder / "frame_0000" / "left.png", folder / "frame_0000" / "right.png")
    values = {}
    for name, overrides in (("checked", {}), ("unchecked", {"solver": {"prior_conflict": 1e9}})):
        rows = calibrate.calibrate_pair(pair, lambda left, right: dict(wrong), calibrate.make_config(overrides),
                                        tmp_path / name)
        values[name] = json.loads((tmp_path / name / "calibration.json").read_text())
        geometry = {k[5:]: v for k, v in rows[0].items() if k.startswith("pred_")}
        assert rows[2]["pred_tz"] == wrong["tz"][0]      # the network's row is the network's, conflicts and all
        assert [(r["method"], r.get("flag_network_conflict")) for r in rows] == [
            ("geometry", False), ("hybrid", name == "checked"), ("network", None)]
    checked, unchecked = values["checked"], values["unchecked"]
    assert checked["flags"]["network_conflict"] and not unchecked["flags"]["network_conflict"]
    assert any("pitch, t direction" in note for note in checked["notes"])
    value = lambda cal: {k: v["value"] for k, v in cal["parameters"].items()}
    assert _direction_error_deg(value(checked), truth) < _direction_error_deg(geometry, truth) + 3.0
    assert _direction_error_deg(value(unchecked), truth) > 45.0
    assert abs(value(checked)["pitch"] - truth["pitch"]) < abs(geometry["pitch"] - truth["pitch"]) + math.radians(0.2)
    assert abs(value(unchecked)["pitch"] - truth["pitch"]) > math.radians(10.0)


def test_images_too_small_to_block_match_are_no_crash(rendered, tmp_path):
    """Pairs narrower or lower than SGBM's window and disparity range (15-30 px) beside a good pair: no segfault
    and no traceback (written prior-only, as asked, with an empty cloud), and the good pair is still calibrated."""
    good = sorted(rendered.glob("*/episode_*"))[0]
    rng = np.random.default_rng(0)
    for w, h in ((15, 40), (16, 16), (30, 12)):
        image = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
        folder = tmp_path / "in" / f"tiny{w}x{h}"
        folder.mkdir(parents=True)
        cv2.imwrite(str(folder / "left.png"), image)
        cv2.imwrite(str(folder / "right.png"), np.roll(image, 1, 1))
    (tmp_path / "in" / "ok").mkdir()
    for side in ("left", "right"):
        (tmp_path / "in" / "ok" / f"{side}.png").write_bytes((good / f"{side.capitalize()}RGB_000000.png").read_bytes())
    result = run_cli(str(tmp_path / "in"), "--out", str(tmp_path / "out"), "--quiet", "--allow-prior-only")
    assert result.returncode in (0, 1) and "Traceback" not in result.stderr, result.stderr
    assert json.loads((tmp_path / "out" / "ok_left" / "calibration.json").read_text())["model"] == "general"
    for w, h in ((15, 40), (16, 16), (30, 12)):
        assert all(np.isnan(transforms.block_matching_disparity(*(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
                                                                  for _ in range(2)), "right")).ravel())


def test_ctrl_c_stops_calibrate_with_one_line_and_no_traceback(rendered, tmp_path):
    episodes = sorted(rendered.glob("*/episode_*"))
    for i in range(6):   # enough pairs that the interrupt lands inside the run
        folder = tmp_path / "in" / f"p{i}"
        folder.mkdir(parents=True)
        for side in ("Left", "Right"):
            (folder / f"{side.lower()}.png").write_bytes((episodes[i % len(episodes)] / f"{side}RGB_000000.png")
                                                         .read_bytes())
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "calibrate", str(tmp_path / "in"), "--out",
                             str(tmp_path / "out"), "--quiet"], stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (tmp_path / "out").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=120)[1]
    assert proc.returncode == 130 and "Traceback" not in err and "pipeline calibrate: stopped by Ctrl-C" in err, err


def test_outputs_never_overwrite_the_inputs(rendered, tmp_path):
    """--out the folder of the inputs, whose names are outputs' names (left_rect.png): refused, inputs intact."""
    good = sorted(rendered.glob("*/episode_*"))[0]
    for side in ("left", "right"):
        (tmp_path / f"{side}_rect.png").write_bytes((good / f"{side.capitalize()}RGB_000000.png").read_bytes())
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    result = run_cli(str(tmp_path / "left_rect.png"), str(tmp_path / "right_rect.png"), "--out", str(tmp_path),
                     "--quiet")
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert "left_rect.png" in result.stderr and "input" in result.stderr
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.name in before} == before


@pytest.mark.parametrize("orientation", [3, 6, 8])
def test_images_are_read_the_way_the_camera_meant_them(orientation):
    """A JPEG whose EXIF orientation tag says it was taken turned (3: 180 deg, 6 and 8: +-90 deg) is read turned
    upright, as Pillow's exif_transpose shows it, not as stored (a 90-degree roll for the solver)."""
    import io

    from PIL import Image, ImageOps
    rng = np.random.default_rng(orientation)
    image = Image.fromarray(rng.integers(0, 255, (40, 64, 3), dtype=np.uint8))
    exif = image.getexif()
    exif[0x0112] = orientation
    buffer = io.BytesIO()
    image.save(buffer, "JPEG", exif=exif.tobytes(), quality=95)
    data = buffer.getvalue()
    upright = np.asarray(ImageOps.exif_transpose(Image.open(io.BytesIO(data))).convert("RGB"))[..., ::-1]
    decoded = decode_image(data, "turned.jpg")
    assert decoded.shape == upright.shape
    assert np.abs(decoded.astype(int) - upright.astype(int)).mean() < 2.0   # two JPEG decoders


def test_a_negative_limit_is_an_error_not_the_last_pair_dropped(tmp_path):
    result = run_cli(str(tmp_path), "--out", str(tmp_path / "o"), "--limit", "-1")
    assert result.returncode == 2 and "--limit" in result.stderr and "Traceback" not in result.stderr, result.stderr
    result = run_cli("--left-video", "a.mp4", "--right-video", "b.mp4", "--every", "0", "--out", str(tmp_path / "o"))
    assert result.returncode == 2 and "--every" in result.stderr and "Traceback" not in result.stderr, result.stderr
