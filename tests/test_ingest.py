"""pipeline ingest cvgl: round trip, manifest, splits, bad input, resume, the array release."""

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import webdataset as wds

from pipeline import calibrate, ingest
from pipeline.shards.writer import sha256_file
from model.parameters import PARAMS
from pipeline.sources.cvgl import camera_parameters as cvgl_cameras

from conftest import copy_tree, render_tree


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *args], capture_output=True, text=True)


def read_shards(out: Path) -> dict:
    urls = sorted(str(p) for p in out.glob("cvgl-*.tar"))
    return {s["__key__"]: s for s in wds.WebDataset(urls, shardshuffle=False, empty_check=False)}


def index(out: Path) -> pd.DataFrame:
    return pd.concat([pd.read_parquet(p) for p in sorted(out.glob("cvgl-*.parquet"))], ignore_index=True)


def tree_bytes(out: Path) -> dict:
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


# --- round trip -----------------------------------------------------------------

def test_round_trip_pixels_labels_and_manifest(raw_cvgl, shards_cvgl):
    samples = read_shards(shards_cvgl)
    rows = index(shards_cvgl).set_index("key")
    assert set(samples) == set(rows.index) and len(samples) == 18
    for key, s in samples.items():
        row = rows.loc[key]
        for side, col in (("left", "source_left"), ("right", "source_right")):
            stored = cv2.imdecode(np.frombuffer(s[f"{side}.png"], np.uint8), cv2.IMREAD_UNCHANGED)
            source = cv2.imread(str(raw_cvgl / row[col]), cv2.IMREAD_UNCHANGED)
            np.testing.assert_array_equal(stored, source)
        calib = json.loads(s["calib.json"])
        for p in PARAMS:
            assert calib["params"][p] == row[p]          # the very same float in the shard and the index
        assert calib["derived"]["X"] == row["X"] and calib["derived"]["vz"] == [row[f"vz_{k}"] for k in range(3)]
        assert calib["image_size"] == [150, 150] and calib["raw"]["fov"] > 0
        assert row["left_sha256"] == __import__("hashlib").sha256(s["left.png"]).hexdigest()
        assert set(key) <= set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-")
    manifest = json.loads((shards_cvgl / "manifest.json").read_text())
    total = 0
    for split, info in manifest["splits"].items():
        for shard in info["shards"]:
            path = shards_cvgl / shard["path"]
            assert sha256_file(path) == shard["sha256"] and path.stat().st_size == shard["bytes"]
            assert sum(1 for k in samples if k in set(rows[rows["shard"] == shard["path"]].index)) == shard["samples"]
            total += shard["samples"]
        assert sha256_file(shards_cvgl / info["index"]) == info["index_sha256"]
        assert len(pd.read_parquet(shards_cvgl / info["index"])) == info["samples"]
    assert total == manifest["counts"]["written"] == manifest["counts"]["inputs_seen"] == 18
    assert manifest["d_source"] == {"depth": 18} and manifest["dataset"] == "cvgl"
    train = rows[rows["split"] == "train"]
    assert manifest["label_stats"]["fx"]["mean"] == pytest.approx(train["fx"].mean())
    assert manifest["label_stats"]["fx"]["std"] == pytest.approx(train["fx"].std(ddof=0))


def test_index_columns_and_units_follow_the_schema(shards_cvgl):
    import pyarrow.parquet as pq
    from model.parameters import UNITS
    from pipeline.shards import schema
    fields = pq.read_schema(shards_cvgl / "cvgl-train.parquet")
    assert fields.names[:len(schema.INDEX_COLUMNS)] == list(schema.INDEX_COLUMNS)
    units = {f.name: schema.column_unit(f) for f in fields}
    assert {p: units[p] for p in PARAMS} == {p: UNITS[p] for p in PARAMS} and units["pitch"] == "rad"
    assert units["u"] == units["ref_d"] == "px" and units["X"] == units["ref_Z"] == "m" and units["vz_1"] == "1"
    assert units["key"] == "" and fields.field("ref_u").type == schema.INDEX_COLUMNS["ref_u"][0]
    sample = next(iter(read_shards(shards_cvgl).values()))
    assert set(sample) - {"__key__", "__url__", "__local_path__"} == set(schema.MEMBERS)
    assert set(json.loads(sample[schema.CALIB])) >= set(schema.CALIB_FIELDS)


def test_labels_follow_the_camera_model(shards_cvgl):
    rows = index(shards_cvgl)
    for row in rows.itertuples():
        assert row.fx == pytest.approx(row.fy) and row.px == pytest.approx(74.5) and row.py == pytest.approx(74.5)
        assert row.b == pytest.approx(math.sqrt(row.tx ** 2 + row.ty ** 2 + row.tz ** 2))
        assert -0.7 <= row.ty <= -0.2  # CARLA's "to the right" is our negative y


def test_non_square_resize_rescales_each_axis():
    raw = {"fov": 90.0, "x": 0.1, "y": 0.5, "z": 0.2, "pitch": 10.0}
    raw_cm = {**raw, "x": 10.0, "y": 50.0, "z": 20.0}
    one = lambda r, unit_scale, size0, scale: {k: v[0] for k, v in cvgl_cameras(
        [r], "episodes", unit_scale, "carla", np.array([size0], float), np.array([scale], float)).items()}
    cam = one(raw, 1.0, (800, 600), (150 / 800, 150 / 600))
    f0 = 800 / 2  # tan(45 deg) = 1
    assert cam["fx"] == pytest.approx(f0 * 150 / 800) and cam["fy"] == pytest.approx(f0 * 150 / 600)
    assert cam["px"] == pytest.approx(74.5) and cam["py"] == pytest.approx(74.5)
    assert cam["ty"] == pytest.approx(-0.5) and cam["pitch"] == pytest.approx(-math.radians(10.0))
    assert one(raw_cm, 0.01, (800, 600), (1, 1))["b"] == pytest.approx(cam["b"])


def test_resize_on_ingest(raw_rectified, tmp_path):
    out = tmp_path / "s96"
    ingest.ingest("cvgl", raw_rectified, out, ingest.make_config({"size": 96}), progress=False)
    rows = index(out)
    s = next(iter(read_shards(out).values()))
    assert cv2.imdecode(np.frombuffer(s["left.png"], np.uint8), cv2.IMREAD_COLOR).shape == (96, 96, 3)
    params = json.loads((raw_rectified / Path(rows.source_left[0]).parent / "truth.json").read_text())["params"]
    assert rows.fx[0] == pytest.approx(96 / (2 * math.tan(math.radians(params["fov"]) / 2)))
    assert rows.px[0] == pytest.approx(47.5)


# --- splits ---------------------------------------------------------------------

def test_splits_never_share_an_episode(shards_cvgl):
    rows = index(shards_cvgl)
    by_episode = rows.groupby(["town", "episode"])["split"].nunique()
    assert (by_episode == 1).all()
    assert set(rows["split"]) == {"train", "val", "test"}   # the default: val to select on, test to score


def test_daimler_train_split_without_val_gives_up_whole_rigs_to_val(tmp_path):
    """A raw train folder with three rigs (cities) and no val folder: one rig becomes val, the test folder stays."""
    from pipeline.synth import daimler as synth_daimler
    for i in range(6):
        synth_daimler.write_daimler_frame(tmp_path / "raw", i, 2, seed=3, width=128, height=64, split="train")
    synth_daimler.write_daimler_frame(tmp_path / "raw", 6, 7, seed=3, width=128, height=64, split="test")
    ingest.ingest("daimler", tmp_path / "raw", tmp_path / "out", ingest.make_config({"size": 32}, "daimler"),
                  progress=False)
    rows = pd.concat([pd.read_parquet(p) for p in (tmp_path / "out").glob("daimler-*.parquet")])
    fit = rows[rows.split != "test"]
    assert fit.groupby("town").split.nunique().max() == 1          # a rig never on both sides of train / val
    assert sorted(rows[rows.split == "val"].town.unique()) and rows[rows.split == "val"].town.nunique() == 1
    assert rows[rows.split == "train"].town.nunique() == 2 and len(rows[rows.split == "test"]) == 1


def test_split_by_town_and_val(raw_cvgl, tmp_path):
    out = tmp_path / "towns"
    ingest.ingest("cvgl", raw_cvgl, out, ingest.make_config({"test_towns": ["Town03"], "val_towns": ["Town02"]}),
                  progress=False)
    rows = index(out)
    assert set(rows[rows.split == "test"].town) == {"Town03"} and set(rows[rows.split == "val"].town) == {"Town02"}
    assert set(rows[rows.split == "train"].town) == {"Town01"}
    with pytest.raises(ingest.IngestError, match="Town09"):
        ingest.ingest("cvgl", raw_cvgl, tmp_path / "x", ingest.make_config({"test_towns": ["Town09"]}), progress=False)


def test_unknown_config_key_is_an_error():
    with pytest.raises(ingest.IngestError, match="unknown key"):
        ingest.make_config({"shard_sise": 3})


# --- bad input ------------------------------------------------------------------

@pytest.fixture(scope="module")
def bad_tree(tmp_path_factory):
    root = render_tree(tmp_path_factory.mktemp("bad") / "raw", 6, 3, size=48, seed=5)
    eps = sorted(root.glob("*/episode_*"))
    corrupt = bytearray((eps[0] / "LeftRGB_000000.png").read_bytes())
    corrupt[60:400] = os.urandom(340)                                                            # corrupt data
    (eps[0] / "LeftRGB_000000.png").write_bytes(bytes(corrupt))
    data = (eps[0] / "RightRGB_000001.png").read_bytes()
    (eps[0] / "RightRGB_000001.png").write_bytes(data[: len(data) // 2])                        # truncated
    (eps[1] / "params.txt").write_text((eps[1] / "params.txt").read_text().replace("pitch", "ptch"))
    (eps[2] / "params.txt").write_text((eps[2] / "params.txt").read_text().replace("fov: ", "fov: abc"))
    right = cv2.imread(str(eps[3] / "RightRGB_000002.png"))
    cv2.imwrite(str(eps[3] / "RightRGB_000002.png"), cv2.resize(right, (40, 48)))                # size mismatch
    (eps[4] / "LeftRGB_000002.png").unlink()                                                     # unpaired
    empty = root / "Town01" / "episode_0099"
    empty.mkdir()
    (empty / "params.txt").write_text("fov: 90\n")                                               # empty episode
    return root


def test_bad_inputs_rejected_with_reasons_good_ones_written(bad_tree, tmp_path):
    out = tmp_path / "out"
    manifest = ingest.ingest("cvgl", bad_tree, out, ingest.make_config({"shard_size": 5}), progress=False)
    rejects = pd.read_parquet(out / "rejects.parquet")
    kinds = rejects.groupby("kind").size().to_dict()
    assert kinds == {"corrupt_image": 1, "truncated_image": 1, "params_missing_field": 3, "params_non_numeric": 3,
                     "size_mismatch": 1, "missing_file": 1, "empty_episode": 1}
    reasons = " ".join(rejects.reason)
    assert "field 'pitch' is missing" in reasons and "field 'fov' is not a finite number" in reasons
    assert "episode_0099" in reasons and "truncated PNG" in reasons and "40x48" in reasons
    good = 6 * 3 - (1 + 1 + 3 + 3 + 1 + 1)
    assert manifest["counts"] == {"inputs_seen": 6 * 3 + 1, "written": good, "rejected": 11,
                                  "rejected_by_kind": kinds}
    assert len(read_shards(out)) == good and set(read_shards(out)) == set(index(out).key)
    assert not set(rejects.key) & set(index(out).key)


def test_missing_root_and_unknown_layout_are_clear_errors(tmp_path):
    r = run_cli("ingest", "cvgl", "--root", str(tmp_path / "nope"), "--out", str(tmp_path / "o"))
    assert r.returncode != 0 and str(tmp_path / "nope") in r.stderr and "does not exist" in r.stderr
    (tmp_path / "odd").mkdir()
    (tmp_path / "odd" / "readme.txt").write_text("hi")
    r = run_cli("ingest", "cvgl", "--root", str(tmp_path / "odd"), "--out", str(tmp_path / "o"))
    assert r.returncode != 0 and "unknown layout" in r.stderr and str(tmp_path / "odd") in r.stderr


def _write_npy_release(root: Path, n: int, short: dict | None = None):
    rng = np.random.default_rng(0)
    root.mkdir(parents=True)
    lengths = {name: n for name in ("left_img", "right_img", "fx", "fy", "U0", "V0", "baseline", "disparity", "x",
                                    "y", "z", "pitch", "xworld", "yworld", "zworld")}
    lengths.update(short or {})
    rig = lambda i: i // 4  # four samples per rig
    values = {"fx": lambda i: 80.0 + rig(i), "fy": lambda i: 80.0 + rig(i), "U0": lambda i: 74.5,
              "V0": lambda i: 74.5, "baseline": lambda i: 0.5, "disparity": lambda i: 5.0 + rig(i),
              "x": lambda i: 0.1, "y": lambda i: 0.5, "z": lambda i: 0.1 * rig(i), "pitch": lambda i: 3.0,
              "xworld": lambda i: 1.0, "yworld": lambda i: 2.0, "zworld": lambda i: 3.0}
    for name, m in lengths.items():
        if name.endswith("_img"):
            arr = rng.integers(0, 256, (m, 150, 150, 3), dtype=np.uint8)
        else:
            arr = np.array([values[name](i) for i in range(m)], np.float64)
        np.save(root / f"{name}.npy", arr)


def test_npy_release_and_arrays_of_different_lengths(tmp_path):
    root = tmp_path / "npy"
    _write_npy_release(root, 12, short={"fx": 10})
    out = tmp_path / "out"
    manifest = ingest.ingest("cvgl", root, out, ingest.make_config({}), progress=False)
    rejects = pd.read_parquet(out / "rejects.parquet")
    assert list(rejects.kind) == ["array_length", "array_length"] and "fx.npy" in rejects.reason[0]
    rows = index(out)
    assert len(rows) == 10 and manifest["d_source"] == {"released": 10} and manifest["layout"] == "npy"
    assert (rows.groupby("episode").split.nunique() == 1).all()  # rigs are episodes
    assert rows.ty.iloc[0] == pytest.approx(-0.5) and rows.pitch.iloc[0] == pytest.approx(-math.radians(3.0))
    s = read_shards(out)[rows.key.iloc[0]]
    stored = cv2.cvtColor(cv2.imdecode(np.frombuffer(s["left.png"], np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(stored, np.load(root / "left_img.npy")[int(rows.frame.iloc[0])])
    # the dense map comes from block matching; the d label stays the released value (5 px + rig, at 150 px)
    assert set(rows.disparity_source) == {"sgbm"} and "disp.png" in s
    assert json.loads(s["calib.json"])["disparity_source"] == "sgbm"
    assert (rows.d == 5.0 + rows.frame.astype(int) // 4).all()


def test_sgbm_fallback_when_no_depth(raw_rectified, tmp_path):
    root = copy_tree(raw_rectified, tmp_path / "nodepth")
    for p in root.rglob("*Depth_*.npy"):
        p.unlink()
    out = tmp_path / "out"
    manifest = ingest.ingest("cvgl", root, out, ingest.make_config({}), progress=False)
    assert manifest["d_source"] == {"sgbm": 6}
    rows = index(out)
    assert set(rows.disparity_source) == {"sgbm"} and (rows.disparity_valid_pixels > 0.2 * 150 * 150).all()
    # rectified pair: SGBM's d and the depth label agree on a smooth road pixel to within a few pixels
    ref = tmp_path / "ref"
    ingest.ingest("cvgl", raw_rectified, ref, ingest.make_config({}), progress=False)
    exact = index(ref).set_index("key")
    assert np.median(np.abs(rows.set_index("key").d - exact.d)) < 2.0


# --- resume and reproducibility ---------------------------------------------------

def test_rerun_is_byte_identical_and_repairs_damage(raw_cvgl, shards_cvgl, tmp_path):
    before = tree_bytes(shards_cvgl)
    work = copy_tree(shards_cvgl, tmp_path / "work")
    shards = sorted(work.glob("cvgl-train-*.tar"))
    shards[0].unlink()
    shards[1].write_bytes(shards[1].read_bytes()[:100])
    dead = subprocess.Popen([sys.executable, "-c", ""])
    dead.wait()   # a writer that is gone: its temporary file is a killed run's, never complete
    (work / f"cvgl-train-000000.tar.stereocal-partial-{dead.pid}-0123abcd.tmp").write_bytes(b"partial")
    (work / "_parts" / f"cvgl-train-000000.tar.json.stereocal-partial-{dead.pid}-0123abcd.tmp").write_bytes(b"{")
    (work / "junk.tar.tmp").write_bytes(b"the user's")   # not the ingest's pattern: stays
    manifest = ingest.ingest("cvgl", raw_cvgl, work, ingest.make_config({"shard_size": 4}), progress=False)
    assert manifest["_resumed_shards"] == len(list(work.glob("cvgl-*.tar"))) - 2
    assert tree_bytes(work) == {**before, "junk.tar.tmp": b"the user's"}


@pytest.mark.parametrize("signum", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_killed_ingest_resumes_to_identical_output(raw_cvgl, shards_cvgl, tmp_path, signum):
    """SIGTERM stops it cleanly (on main it died where it stood, its lock file left in --out)."""
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "pipeline.cli", "ingest", "cvgl", "--root", str(raw_cvgl), "--out", str(out),
           "--shard-size", "4", "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while time.time() < deadline and not list((out / "_parts").glob("*.json")):
        time.sleep(0.02)
    proc.send_signal(signum)
    err = proc.communicate()[1]
    assert not (out / "manifest.json").exists()  # killed before the end
    if signum == signal.SIGTERM:
        assert proc.returncode == 143 and "stopped by SIGTERM" in err and "Traceback" not in err, err
        assert not (out / ".stereocal.lock").exists() and not list(out.rglob("*.stereocal-partial-*"))
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert tree_bytes(out) == tree_bytes(shards_cvgl)


def test_parallel_workers_give_identical_output(raw_cvgl, shards_cvgl, tmp_path):
    out = tmp_path / "par"
    r = run_cli("ingest", "cvgl", "--root", str(raw_cvgl), "--out", str(out), "--shard-size", "4", "--workers", "2",
                "--quiet")
    assert r.returncode == 0, r.stderr
    assert "18 samples written" in r.stdout
    assert tree_bytes(out) == tree_bytes(shards_cvgl)


def test_reference_pixel_search_is_the_global_nearest():
    from pipeline.transforms import nearest_valid_pixel, smooth_depth_mask, smooth_depth_region
    rng = np.random.default_rng(3)
    # surfaces of 4x4 pixels at two depths, a third of them sky: valid pixels sit inside same-depth patches
    depth = np.kron(rng.choice([5.0, 10.0, np.inf], (15, 20)), np.ones((4, 4)))
    valid = smooth_depth_mask(depth)
    assert 50 < valid.sum() < 0.8 * valid.size
    region = lambda rows, cols: smooth_depth_region(depth, rows, cols)
    for target in [(0.0, 0.0), (31.2, 21.7), (79.0, 59.0), (10.5, 50.0)]:
        vs, us = np.nonzero(valid)
        d2 = (us - target[0]) ** 2 + (vs - target[1]) ** 2
        expected = (int(us[np.argmin(d2)]), int(vs[np.argmin(d2)]))
        assert nearest_valid_pixel(region, depth.shape, target) == expected
    assert nearest_valid_pixel(lambda r, c: np.zeros((r.stop - r.start, c.stop - c.start), bool), (5, 5),
                               (2, 2)) is None


def test_a_relative_root_is_stored_absolute(raw_cvgl, tmp_path, monkeypatch):
    """On main a --root typed relative was stored as typed: calibrate --shards (which reads the raw pairs through
    it) failed from any other working directory."""
    monkeypatch.chdir(raw_cvgl.parent)
    ingest.ingest("cvgl", Path(raw_cvgl.name), tmp_path / "out", ingest.make_config({"size": 48}), progress=False)
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert manifest["config"]["root"] == str(raw_cvgl)
    monkeypatch.chdir(tmp_path)
    pairs = calibrate.shard_pairs(str(tmp_path / "out"), "test")
    assert pairs and all(p.left.is_file() and p.right.is_file() for p in pairs)
