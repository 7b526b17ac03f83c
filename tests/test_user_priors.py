"""pipeline calibrate with what the rig's owner knows (pipeline/user_priors.py): --baseline, --focal / --fov,
--aspect, --principal-point, --prior FILE; their precedence over the network's and the generic prior; the
placeholder b said once; a pair with no geometric fit rejected (or written, flagged, when asked). In-process
calibrate.main on 240 px renders to stay fast."""

import contextlib
import dataclasses
import io
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import validate_calibration_json

from model import solver
from pipeline import calibrate, user_priors
from pipeline.synth.cli import synth_cvgl


@pytest.fixture(scope="module")
def pairs(tmp_path_factory):
    """Two rendered pairs (240 px) as a folder of pairs, and an unrelated pair (two photographs, one size)."""
    root = tmp_path_factory.mktemp("user_priors")
    synth_cvgl(root / "raw", 2, 1, 240, seed=5, progress=False)
    folder = root / "folder"
    for i, episode in enumerate(sorted((root / "raw").glob("*/episode_*"))):
        for side in ("Left", "Right"):
            (folder / f"p{i}").mkdir(parents=True, exist_ok=True)
            (folder / f"p{i}" / f"{side.lower()}.png").write_bytes((episode / f"{side}RGB_000000.png").read_bytes())
    skimage = pytest.importorskip("skimage.data")
    unrelated = root / "unrelated"
    unrelated.mkdir()
    for side, image in (("left", skimage.astronaut()), ("right", skimage.coffee())):
        cv2.imwrite(str(unrelated / f"{side}.png"), cv2.cvtColor(image[:240, :320], cv2.COLOR_RGB2BGR))
    return {"folder": folder, "p0": [str(folder / "p0" / "left.png"), str(folder / "p0" / "right.png")],
            "unrelated": [str(unrelated / "left.png"), str(unrelated / "right.png")]}


@pytest.fixture(scope="module")
def plain(pairs, tmp_path_factory):
    """The folder of two pairs with no stated value, and what it printed."""
    out, printed = tmp_path_factory.mktemp("plain"), io.StringIO()
    with contextlib.redirect_stderr(printed):
        code = calibrate.main([str(pairs["folder"]), "--out", str(out), "--quiet"])
    return out, code, printed.getvalue()


def read(path):
    return json.loads(path.read_text())


def test_values_fixed_or_with_sigma_and_bad_ones_named(pairs, tmp_path, capsys):
    assert user_priors.parse_stated("0.12", "b") == user_priors.Stated(0.12, None)
    assert user_priors.parse_stated("0.12+-0.01", "b") == user_priors.Stated(0.12, 0.01)
    assert user_priors.parse_stated(" 800 ± 20 ", "f") == user_priors.Stated(800.0, 20.0)
    assert user_priors.parse_principal_point("160.5,119+-4") == (user_priors.Stated(160.5, 4.0),
                                                                 user_priors.Stated(119.0, 4.0))
    layer = user_priors.UserPriors(baseline=user_priors.Stated(0.12), fov=user_priors.Stated(90.0, 2.0)).flags_layer(320)
    assert layer["b"] == (0.12, 0.12 * user_priors.FIXED_SIGMA, "fixed")
    assert layer["fx"][0] == pytest.approx(160.0) and layer["fx"][2] == "user"   # 320 / (2 tan 45 deg)
    assert layer["fx"][1] == pytest.approx(320 / 4 / math.sin(math.pi / 4) ** 2 * math.radians(2.0))
    for flag, value, words in (("--baseline", "-0.5", "must be > 0"), ("--baseline", "nan", "must be > 0"),
                               ("--fov", "180", "(0, 180)"), ("--focal", "800+-", "not a focal length"),
                               ("--focal", "800+-0", "sigma after +-"), ("--aspect", "wide", "not a pixel aspect"),
                               ("--principal-point", "160", "PX,PY"), ("--principal-point", "-1,2", ">= 0")):
        with pytest.raises(SystemExit) as exit:
            calibrate.main([*pairs["p0"], "--out", str(tmp_path / "o"), f"{flag}={value}"])
        err = capsys.readouterr().err
        assert exit.value.code == 2 and f"argument {flag}" in err and words in err, err
    with pytest.raises(SystemExit):   # one of the two
        calibrate.main([*pairs["p0"], "--out", str(tmp_path / "o"), "--focal", "800", "--fov", "60"])
    bad_json = tmp_path / "bad.json"
    bad_json.write_text(json.dumps({"format": "stereocal.calibration", "version": 1}))
    bad_yaml = tmp_path / "bad.yaml"
    fs = cv2.FileStorage(str(bad_yaml), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_YAML)
    fs.write("R", np.eye(3))
    fs.release()
    for path, words in ((tmp_path / "missing.json", "cannot read"), (bad_json, "'parameters.fx.value' is missing"),
                        (bad_yaml, "'K1' is missing"), (pairs["p0"][0], "not a calibration.json")):
        code = calibrate.main([*pairs["p0"], "--out", str(tmp_path / "o"), "--prior", str(path)])
        err = capsys.readouterr().err
        assert code == 2 and f"--prior {path}" in err and words in err and "Traceback" not in err, err
    assert not (tmp_path / "o" / "calibration.json").exists()


def test_precedence_flags_over_file_over_network_over_generic(pairs, plain, tmp_path):
    network = {"fx": (300.0, 30.0), "fy": (303.0, 30.0), "b": (0.3, 0.1), "pitch": (0.2, 0.05), "d": (9.0, 2.0)}
    file = user_priors.PriorFile(tmp_path / "f.json", "calibration.json",
                                 {"fx": (250.0, 5.0), "fy": (250.0, 5.0), "b": (0.12, 1e-3), "pitch": (0.1, 0.01)},
                                 (240, 240))
    user = user_priors.UserPriors(focal=user_priors.Stated(200.0), file=file)
    prior, origins = user.prior(network, 240, 240)
    assert prior["fx"] == (200.0, 200.0 * user_priors.FIXED_SIGMA) and origins["fx"] == "fixed"     # flag > file
    assert prior["fy"] == prior["fx"] and origins["fy"] == "fixed"           # fy follows a stated fx
    assert prior["b"] == (0.12, 1e-3) and origins["b"] == "file"             # file > network
    assert prior["pitch"] == (0.1, 0.01) and origins["pitch"] == "file"
    assert prior["d"] == (9.0, 2.0) and origins["d"] == "network"            # network > generic
    assert "yaw" not in prior and origins["yaw"] == "generic"
    prior, origins = user_priors.UserPriors(aspect=user_priors.Stated(1.02, 0.01)).prior(network, 240, 240)
    assert "fy" not in prior and prior["aspect"] == (1.02, 0.01) and origins["fy"] == origins["aspect"] == "user"
    assert solver.merge_prior(prior, 240, 240)["fy"][0] == pytest.approx(1.02 * 300.0)   # the solver's fy = A fx
    with pytest.raises(ValueError, match="image_size is 240x240, the pair is 320x240"):
        user.prior(None, 320, 240)
    # calibrate hands these priors to the solver, for both methods (no fit here: the pair is then rejected)
    seen = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(solver, "solve", lambda m, p, refs, config: seen.append(p) or solver.prior_result(p, 240, 240))
        pair = calibrate.Pair("p0", *map(Path, pairs["p0"]))
        with pytest.raises(calibrate.RejectError, match="no geometric fit"):
            calibrate.calibrate_pair(pair, lambda left, right: network, calibrate.make_config({}), tmp_path / "x",
                                     user)
    assert seen[0]["fx"][0] == 200.0 and seen[0]["b"] == (0.12, 1e-3) and "d" not in seen[0]   # geometry
    assert seen[1]["fx"][0] == 200.0 and seen[1]["b"] == (0.12, 1e-3) and seen[1]["d"] == (9.0, 2.0)   # hybrid


def test_no_baseline_is_a_placeholder_said_once_and_unrelated_images_are_a_reject(plain, pairs, tmp_path, capsys):
    out, code, printed = plain
    assert code == 0 and printed.count("is a placeholder") == 1, printed
    keys = None
    for name in ("p0_left", "p1_left"):   # a pair's folder: its left image's path
        cal = read(out / name / "calibration.json")
        assert cal["flags"]["b_placeholder"] and cal["parameters"]["b"]["value"] == 0.5
        assert cal["parameters"]["b"]["source"] == "prior"
        assert cal["prior"]["b"] == "generic" and set(cal["prior"]) == set(solver.PRIOR_NAMES)
        assert cal["reference_depth_m"] == pytest.approx(
            cal["parameters"]["fx"]["value"] * 0.5 / cal["parameters"]["d"]["value"])
        lo, hi = cal["f_interval_px"]
        assert lo < cal["parameters"]["fx"]["value"] < hi and cal["focal_profile"]["closed"] in (True, False)
        assert keys in (None, set(cal["flags"]))
        keys = set(cal["flags"])
    # one pair with no geometric fit: exit 2, the pair and the reason named, nothing written for it
    code = calibrate.main([*pairs["unrelated"], "--out", str(tmp_path / "one"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "no geometric fit" in err and pairs["unrelated"][0] in err and "Traceback" not in err
    assert not (tmp_path / "one" / "calibration.json").exists()
    assert [r["kind"] for r in read(tmp_path / "one" / "rejects.json")] == ["no_geometric_fit"]
    # asked for: written, flagged, with the same flag keys as a fitted result
    code = calibrate.main([*pairs["unrelated"], "--out", str(tmp_path / "asked"), "--quiet", "--allow-prior-only",
                           "--baseline", "0.2"])
    cal = read(tmp_path / "asked" / "calibration.json")
    assert code == 0 and cal["model"] == "prior" and cal["flags"]["prior_only"] and set(cal["flags"]) == keys
    validate_calibration_json(cal)
    assert cal["parameters"]["b"]["value"] == 0.2 and calibrate.PRIOR_ONLY_NOTE in cal["notes"]
    assert not cal["flags"]["b_placeholder"] and cal["parameters"]["fx"]["source"] == "prior"


def test_a_folder_rejects_the_unfitted_pair_and_goes_on(pairs, tmp_path, capsys):
    folder = tmp_path / "in"
    for name, source in (("good", pairs["p0"]), ("unrelated", pairs["unrelated"])):
        (folder / name).mkdir(parents=True)
        for side, path in zip(("left", "right"), source):
            (folder / name / f"{side}.png").write_bytes(open(path, "rb").read())
    code = calibrate.main([str(folder), "--out", str(tmp_path / "out"), "--quiet", "--baseline", "0.12+-0.01"])
    assert code == 1, capsys.readouterr().err
    assert [(r["pair"], r["kind"]) for r in read(tmp_path / "out" / "rejects.json")] == [("unrelated_left", "no_geometric_fit")]
    assert not (tmp_path / "out" / "unrelated_left").exists()
    cal = read(tmp_path / "out" / "good_left" / "calibration.json")
    assert cal["parameters"]["b"]["value"] == 0.12 and cal["parameters"]["b"]["sigma"] == pytest.approx(0.01, rel=1e-3)
    assert cal["parameters"]["b"]["source"] == "user" and cal["prior"]["b"] == "user"
    assert "placeholder" not in capsys.readouterr().err


def test_baseline_makes_it_metric_and_leaves_d(pairs, plain, tmp_path):
    assert calibrate.main([*pairs["p0"], "--out", str(tmp_path), "--quiet", "--baseline", "0.12", "--aspect", "1"]) == 0
    cal, before = read(tmp_path / "calibration.json"), read(plain[0] / "p0_left" / "calibration.json")
    p = {k: v["value"] for k, v in cal["parameters"].items()}
    assert p["b"] == 0.12 and cal["parameters"]["b"]["source"] == "fixed" and not cal["flags"]["b_placeholder"]
    # a fixed aspect fixes fy / fx, not fy: fy is the fitted fx's
    assert cal["prior"]["aspect"] == "fixed" and p["fy"] == p["fx"] == before["parameters"]["fx"]["value"]
    assert cal["parameters"]["fy"]["source"] == cal["parameters"]["fx"]["source"] == "geometry+prior"
    assert math.dist((p["tx"], p["ty"], p["tz"]), (0, 0, 0)) == pytest.approx(0.12, rel=1e-9)
    fs = cv2.FileStorage(str(tmp_path / "calibration.yaml"), cv2.FILE_STORAGE_READ)
    assert np.linalg.norm(fs.getNode("T").mat()) == pytest.approx(0.12, rel=1e-9)
    fs.release()
    assert p["d"] == pytest.approx(before["parameters"]["d"]["value"], rel=1e-9)   # d is scale-free
    assert cal["reference_depth_m"] == pytest.approx(p["fx"] * 0.12 / p["d"], rel=1e-12)
    assert cal["reference_depth_m"] == pytest.approx(before["reference_depth_m"] * 0.12 / 0.5, rel=1e-9)


def test_prior_file_round_trips_and_a_flag_wins_over_it(pairs, tmp_path):
    first = tmp_path / "first"
    assert calibrate.main([*pairs["p0"], "--out", str(first), "--quiet", "--baseline", "0.12+-0.002"]) == 0
    earlier = read(first / "calibration.json")
    loaded = user_priors.load_prior_file(first / "calibration.json")
    for name in ("fx", "fy", "b", "tx", "ty", "tz", "pitch"):
        assert loaded.values[name] == (earlier["parameters"][name]["value"], earlier["parameters"][name]["sigma"])
    assert "d" not in loaded.values and "px" not in loaded.values   # the scene's d; the generic image centre
    focal = round(earlier["parameters"]["fx"]["value"] * 1.03, 3)
    (tmp_path / "fit_pp.toml").write_text("[solver]\nfit_principal_point = true\n")
    assert calibrate.main([*pairs["p0"], "--out", str(tmp_path / "again"), "--quiet", "--prior",
                           str(first / "calibration.json"), "--focal", str(focal), "--principal-point=121,118",
                           "--config", str(tmp_path / "fit_pp.toml")]) == 0
    cal = read(tmp_path / "again" / "calibration.json")
    assert cal["parameters"]["fx"]["value"] == focal and cal["parameters"]["fx"]["source"] == "fixed"
    for name, value in (("px", 121.0), ("py", 118.0)):   # fitted, but held by a fixed prior
        assert cal["parameters"][name]["value"] == pytest.approx(value, abs=1e-3)
        assert cal["parameters"][name]["source"] == "fixed" and cal["prior"][name] == "fixed"
    assert cal["prior"]["fx"] == "fixed" and cal["prior"]["b"] == cal["prior"]["pitch"] == "file"
    assert cal["parameters"]["b"]["value"] == 0.12 and cal["parameters"]["b"]["source"] == "prior file"
    assert not cal["flags"]["b_placeholder"]
    # the OpenCV YAML of the first run reads back as the same rig
    yaml = user_priors.load_prior_file(first / "calibration.yaml")
    for name in ("fx", "b", "tx", "ty", "tz", "pitch"):
        assert yaml.values[name][0] == pytest.approx(earlier["parameters"][name]["value"], abs=1e-9)
    assert yaml.values["yaw"][0] == pytest.approx(earlier["yaw"]["value"], abs=1e-9)
    assert yaml.image_size == (240, 240) and yaml.values["aspect"][0] == pytest.approx(1.0)


def test_a_weak_f_names_the_prior_and_says_what_helps():
    base = solver.prior_result(solver.generic_prior(320, 240), 320, 240)
    fitted = dataclasses.replace(base, model="general", inliers=50, sampson_rms_px=0.3, f_interval=(150.0, 400.0),
                                 sources={**base.sources, "fx": "geometry", "fy": "geometry"})
    fitted.flags.update(few_matches=False, f_unobservable=False, f_weak=True)
    note = calibrate.F_WEAK_NOTE.format(lo=150.0, hi=400.0)
    for closed, source in ((True, "geometry+prior"), (False, "prior")):
        fitted.profile = {"f": [150.0, 250.0, 400.0], "delta_cost": [1.5, 0.0, 0.6], "closed": closed}
        saved = json.loads(calibrate.to_calibration(fitted, (320, 240), [(100.0, 200.0)]).to_json())
        assert note in saved["notes"] and "150-400 px" in note and "--focal or --fov" in note
        assert saved["parameters"]["fx"]["source"] == saved["parameters"]["fy"]["source"] == source
        assert saved["f_interval_px"] == [150.0, 400.0] and saved["focal_profile"] == fitted.profile
    origins = {name: "generic" for name in solver.PRIOR_NAMES}
    stated = json.loads(calibrate.to_calibration(fitted, (320, 240), [(100.0, 200.0)],
                                                 {**origins, "fx": "user", "fy": "user"}).to_json())
    assert stated["notes"] == [] and stated["parameters"]["fx"]["source"] == "user"   # open: the user's prior
    filed = json.loads(calibrate.to_calibration(fitted, (320, 240), [(100.0, 200.0)],
                                                {**origins, "fx": "file", "fy": "file"}).to_json())
    assert filed["notes"] == [calibrate.F_WEAK_FILE_NOTE.format(lo=150.0, hi=400.0)]
    assert filed["parameters"]["fx"]["source"] == "prior file"


def test_a_stated_focal_ratio_gives_the_right_camera_its_own_f(pairs, tmp_path):
    """--focal-ratio: the right camera's own f in calibration.json and the YAML's K2, and a --prior of either file
    carries the ratio on."""
    out = tmp_path / "ratio"
    assert calibrate.main([*pairs["p0"], "--out", str(out), "--quiet", "--focal-ratio", "1.02+-0.01"]) == 0
    cal = read(out / "calibration.json")
    right = cal["right_camera"]
    assert cal["prior"]["focal_ratio"] == "user" and abs(right["focal_ratio"]["value"] - 1.02) < 0.03
    assert right["fx"]["value"] == pytest.approx(right["focal_ratio"]["value"] * cal["parameters"]["fx"]["value"])
    fs = cv2.FileStorage(str(out / "calibration.yaml"), cv2.FILE_STORAGE_READ)
    K1, K2 = fs.getNode("K1").mat(), fs.getNode("K2").mat()
    fs.release()
    assert K2[0, 0] == pytest.approx(right["fx"]["value"]) and K2[0, 2] == K1[0, 2]
    for name in ("calibration.json", "calibration.yaml"):
        ratio = user_priors.load_prior_file(out / name).values["focal_ratio"]
        assert ratio[0] == pytest.approx(right["focal_ratio"]["value"], rel=1e-9) and ratio[1] > 0
    assert calibrate.main([*pairs["p0"], "--out", str(tmp_path / "one"), "--quiet"]) == 0
    assert read(tmp_path / "one" / "calibration.json")["right_camera"] is None


def test_an_opencv_yaml_whose_matrix_is_a_number_names_the_field(tmp_path):
    """'K1: 3' (a scalar where a matrix belongs): on main a cv2.error traceback (isMap assertion)."""
    from pipeline.user_priors import PriorFileError, load_prior_file
    path = tmp_path / "prior.yaml"
    path.write_text("%YAML:1.0\n---\nK1: 3\n")
    with pytest.raises(PriorFileError, match=f"{path}: field 'K1' must be a matrix"):
        load_prior_file(path)
