"""pipeline review: both files read back with their own readers, checked against an independent
back-projection (OpenCV's reprojectImageTo3D), the viewers' conventions (ROS stereo camera_info, one MCAP schema
per type, a JSON Schema that validates /errors, a fresh recording id, degrees in human text), and bad input."""

import io
import json
import subprocess
import sys
import tarfile
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pandas as pd
import pytest

pytest.importorskip("rerun")
pytest.importorskip("mcap_protobuf")

from mcap.decoder import DecoderFactory as McapDecoderFactory  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from mcap_protobuf.decoder import DecoderFactory  # noqa: E402
from rerun.chunk import RrdReader  # noqa: E402

from model.network import PARAMS  # noqa: E402
from model.parameters import DISPLAY_UNITS  # noqa: E402
from pipeline import evaluate, ingest, review  # noqa: E402
from pipeline.decode import decode_sample  # noqa: E402
from pipeline.shards.writer import sha256_file  # noqa: E402
from pipeline.synth import daimler as synth_daimler  # noqa: E402
from pipeline.synth.cli import synth_cvgl  # noqa: E402
from viz.mcap_writer import ERRORS_SCHEMA, stereo_calibration  # noqa: E402

SIZE = 64
A = np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]])   # optical from FLU, written out by hand


def rotation_y(pitch):
    """world_from_flu R_y(pitch), written out by hand."""
    c, s_ = np.cos(pitch), np.sin(pitch)
    return np.array([[c, 0, s_], [0, 1, 0], [-s_, 0, c]])


def make_predictions(shards, path, index_name, perturb=True):
    """A predictions file for every sample of a split: gt from the index, pred perturbed by known amounts."""
    rows = []
    for r in pd.read_parquet(shards / index_name).to_dict("records"):
        row = {"key": r["key"], "split": r["split"]}
        for p in PARAMS:
            row[f"gt_{p}"] = r[p]
            row[f"pred_{p}"] = r[p] * (1.05 if perturb and p in ("fx", "fy", "b") else 1.0) + (
                0.02 if perturb and p == "pitch" else 0.0)
        for c in ("X", "Y", "Z"):
            row[f"gt_{c}"], row[f"pred_{c}"] = r[c], r[c] + 0.5
        rows.append(row)
    manifest = json.loads((shards / "manifest.json").read_text())
    meta = {"checkpoint": "/none/best.pt", "checkpoint_sha256": "ab" * 32, "epoch": 1, "run": "/none",
            "run_config": {"loss": "cpl"}, "architecture": {"model": "ugcl"}, "trained_on": manifest["dataset"],
            "dataset": manifest["dataset"], "manifest": str(shards / "manifest.json"),
            "manifest_sha256": sha256_file(shards / "manifest.json"), "label_stats_train": manifest["label_stats"],
            "split": "test", "skipped": 0, "caveat": "", "trained_image_size": [manifest["config"]["size"]] * 2,
            "selection": {"split": "val", "samples": 1, "rigs": 1, "rule": "lowest validation total"}}
    return evaluate.write_predictions(path, rows, meta)


@pytest.fixture(scope="module")
def daimler(tmp_path_factory):
    root = tmp_path_factory.mktemp("review_daimler")
    synth_daimler.write_daimler(root / "raw", 3, seed=1, width=256, height=128)
    ingest.ingest("daimler", root / "raw", root / "shards",
                  ingest.make_config({"size": SIZE, "keep_aspect": True}, "daimler"), progress=False)
    make_predictions(root / "shards", root / "predictions.parquet", "daimler-test.parquet")
    return root


def shard_samples(shards):
    import webdataset as wds
    urls = sorted(str(p) for p in shards.glob("*.tar"))
    return {s["__key__"]: decode_sample(s) for s in wds.WebDataset(urls, shardshuffle=False, empty_check=False)}


def independent_points(sample):
    """OpenCV's reprojectImageTo3D of the stored disparity: (optical-frame points, valid mask)."""
    p = sample["calib"]["params"]
    assert p["fx"] == pytest.approx(p["fy"])   # keep_aspect: one focal length, as Q assumes
    Q = np.array([[1, 0, 0, -p["px"]], [0, 1, 0, -p["py"]], [0, 0, 0, p["fx"]], [0, 0, 1 / p["b"], 0]])
    disp = np.nan_to_num(sample["disp"], nan=0.0).astype(np.float32)
    return cv2.reprojectImageTo3D(disp, Q), np.isfinite(sample["disp"])


def rrd_columns(path, entity, column):
    out = {}
    for chunk in RrdReader(path).stream().to_chunks():
        if chunk.entity_path == entity:
            rb = chunk.to_record_batch()
            if column in rb.schema.names:
                for t, v in zip(rb.column("sample").to_pylist(), rb.column(column).to_pylist()):
                    out[t] = v
    return out


def check_json_schema(value, schema, where="$"):
    """`value` against the JSON Schema subset the review uses (type, properties, required, additionalProperties,
    enum, minimum), by hand (jsonschema is not in the venv); every schema node must give its type."""
    types = {"object": dict, "string": str, "integer": int, "number": (int, float)}
    assert schema.get("type") in types, f"{where}: the schema gives no usable type"
    assert isinstance(value, types[schema["type"]]) and not isinstance(value, bool), f"{where}: {value!r}"
    if schema["type"] == "object":
        assert set(schema["required"]) <= set(value), f"{where}: missing {set(schema['required']) - set(value)}"
        assert set(value) <= set(schema["properties"]), f"{where}: undescribed {set(value) - set(schema['properties'])}"
        assert schema["additionalProperties"] is False
        for k, v in value.items():
            check_json_schema(v, schema["properties"][k], f"{where}.{k}")
    if "enum" in schema:
        assert value in schema["enum"], f"{where}: {value!r} not in {schema['enum']}"
    if "minimum" in schema:
        assert value >= schema["minimum"], f"{where}: {value!r} < {schema['minimum']}"


class JsonSchemaDecoderFactory(McapDecoderFactory):
    """JSON messages with a JSON Schema, decoded by the mcap reader and checked against the file's schema."""

    def decoder_for(self, message_encoding, schema):
        if message_encoding != "json" or schema is None or schema.encoding != "jsonschema":
            return None
        spec = json.loads(schema.data)

        def decode(data):
            value = json.loads(data)
            check_json_schema(value, spec)
            return value
        return decode


def rrd_colors(packed):
    """Rerun's packed 0xRRGGBBAA colours to (N,4) uint8."""
    v = np.array(packed, np.uint64)[:, None]
    return ((v >> np.array([24, 16, 8, 0], np.uint64)) & 255).astype(np.uint8)


def cloud_fields(msg):
    """A foxglove PointCloud read by its own field table: {name: (N,) or (N,3) array}."""
    types = {7: "<f4", 1: "u1"}   # PackedElementField.FLOAT32, UINT8
    dtype = np.dtype({"names": [f.name for f in msg.fields], "formats": [types[f.type] for f in msg.fields],
                      "offsets": [f.offset for f in msg.fields], "itemsize": msg.point_stride})
    data = np.frombuffer(msg.data, dtype)
    out = {n: data[n] for n in dtype.names}
    out["xyz"] = np.stack([data["x"], data["y"], data["z"]], -1)
    return out


def mcap_messages(path):
    """{topic: [(message, decoded)]} decoded by the mcap reader (protobuf, JSON with JSON Schema) and metadata."""
    by_topic = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), JsonSchemaDecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages():
            by_topic.setdefault(channel.topic, []).append((message, decoded))
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    return by_topic, metadata


def rrd_static(path, entity, column):
    """The static value of a component column of an entity in an rrd."""
    for chunk in RrdReader(path).stream().to_chunks():
        if chunk.entity_path == entity:
            rb = chunk.to_record_batch()
            if column in rb.schema.names:
                return rb.column(column).to_pylist()[0]
    raise KeyError(f"{entity} {column}")


def rectified_pixels(left, right, x_left, x_right):
    """ROS CameraInfo: (N,2) rectified pixels of world points in the left and the right image from the messages.

    x_left, x_right: (N,3) the points in each camera's own (unrectified) optical frame. Each message's R takes its
    camera's frame to the rectified one; P of both cameras projects points of the left camera's rectified frame
    (the right P's Tx, Ty carry the baseline), so the right image is reached twice: by P_right from the left
    rectified frame, and by P_right[:, :3] from the right camera's own rectified frame; both must agree.
    """
    def mat(info, field, cols):
        return np.array(getattr(info, field)).reshape(3, cols)

    def pixels(P, x):
        h = np.c_[x, np.ones(len(x))] @ P.T
        return h[:, :2] / h[:, 2:]
    x_rect = x_left @ mat(left, "R", 3).T
    uv_right = pixels(mat(right, "P", 4), x_rect)
    own = pixels(np.c_[mat(right, "P", 4)[:, :3], np.zeros(3)], x_right @ mat(right, "R", 3).T)
    np.testing.assert_allclose(own, uv_right, atol=1e-6)
    return pixels(mat(left, "P", 4), x_rect), uv_right, x_rect[:, 2]


def test_rrd_and_mcap_read_back_and_match_an_independent_back_projection(daimler, tmp_path):
    summary = review.review(daimler / "predictions.parquet", str(daimler / "shards"), tmp_path, budget=10**6)
    assert summary["samples"] == 3 and summary["samples_without_cloud"] == 0
    preds = pd.read_parquet(daimler / "predictions.parquet").set_index("key")
    samples = shard_samples(daimler / "shards")
    keys = list(preds.index)   # review order = predictions order
    rrd = str(tmp_path / "review.rrd")
    rerun_bin = Path(sys.executable).with_name("rerun")
    if rerun_bin.exists():   # the viewer's own verifier, shipped in the wheel
        r = subprocess.run([str(rerun_bin), "rrd", "verify", rrd], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0 and "verified without error" in r.stdout + r.stderr, r.stderr
    entities = {c.entity_path for c in RrdReader(rrd).stream().to_chunks()}
    for e in ("/world", "/world/cameras/left_gt", "/world/cameras/right_pred", "/world/points/gt",
              "/world/points/pred", "/world/ref/gt", "/errors/fx", "/table"):
        assert e in entities, e
    pinholes = rrd_columns(rrd, "/world/cameras/left_gt", "Pinhole:image_from_camera")
    pinholes_pred = rrd_columns(rrd, "/world/cameras/left_pred", "Pinhole:image_from_camera")
    clouds = rrd_columns(rrd, "/world/points/gt", "Points3D:positions")
    colors = rrd_columns(rrd, "/world/points/gt", "Points3D:colors")
    assert sorted(pinholes) == sorted(clouds) == sorted(colors) == [0, 1, 2]
    by_topic, metadata = mcap_messages(tmp_path / "review.mcap")
    assert set(by_topic) >= {"/tf", "/cam_left/image_compressed", "/cam_right/image_compressed",
                             "/cam_left_gt/camera_info", "/cam_right_pred/camera_info", "/points/gt", "/points/pred",
                             "/errors"}
    assert len(by_topic["/tf"]) == 4 * 3 and len(by_topic["/points/gt"]) == 3 and "run" in metadata
    for i, key in enumerate(keys):
        row = preds.loc[key]
        for who, logged in (("gt", pinholes[i]), ("pred", pinholes_pred[i])):
            K = np.array([[row[f"{who}_fx"], 0, row[f"{who}_px"]], [0, row[f"{who}_fy"], row[f"{who}_py"]], [0, 0, 1]])
            np.testing.assert_allclose(np.array(logged[0]).reshape(3, 3).T, K, rtol=1e-6)   # column-major
        opt, valid = independent_points(samples[key])
        assert len(clouds[i]) == valid.sum()
        # the rerun cloud is in W: the same points moved by the left camera's pose (written out by hand)
        c, s_ = np.cos(row["gt_pitch"]), np.sin(row["gt_pitch"])
        world_from_flu = np.array([[c, 0, s_], [0, 1, 0], [-s_, 0, c]])
        flu_from_optical = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]])
        expected = opt[valid] @ (world_from_flu @ flu_from_optical).T + [row["gt_tx"], row["gt_ty"], row["gt_tz"]]
        np.testing.assert_allclose(np.array(clouds[i]), expected, rtol=1e-4, atol=1e-3)
        # the MCAP cloud is in the labelled (left) camera's optical frame: exactly what OpenCV returns
        msg = by_topic["/points/gt"][i][1]
        assert msg.frame_id == "cam_left_gt"
        fields = cloud_fields(msg)
        np.testing.assert_allclose(fields["xyz"], opt[valid], rtol=1e-4, atol=1e-3)
        # coloured from the labelled (left) image, pixel for pixel, in both files
        left = samples[key]["left"][valid]
        np.testing.assert_array_equal(np.stack([fields[c] for c in ("red", "green", "blue")], -1), left)
        assert (fields["alpha"] == 255).all()
        np.testing.assert_array_equal(rrd_colors(colors[i])[:, :3], left)
        info = [d for _, d in by_topic["/cam_left_pred/camera_info"]][i]
        np.testing.assert_allclose(np.array(info.K).reshape(3, 3)[0, 0], row["pred_fx"], rtol=1e-9)
        errors = by_topic["/errors"][i][1]
        assert errors["key"] == key and errors["errors"]["fx"] == pytest.approx(row["pred_fx"] - row["gt_fx"])
        assert errors["units"]["pitch"] == "deg"
        assert errors["errors"]["pitch"] == pytest.approx(np.degrees(row["pred_pitch"] - row["gt_pitch"]))


def test_camera_info_of_a_rectified_rig_follows_the_ros_stereo_convention(daimler, tmp_path):
    review.review(daimler / "predictions.parquet", str(daimler / "shards"), tmp_path, rrd=False)
    by_topic, _ = mcap_messages(tmp_path / "review.mcap")
    preds = pd.read_parquet(daimler / "predictions.parquet")
    for i, row in preds.iterrows():
        for who in ("gt", "pred"):
            K = np.array([[row[f"{who}_fx"], 0, row[f"{who}_px"]], [0, row[f"{who}_fy"], row[f"{who}_py"]], [0, 0, 1]])
            left, right = (by_topic[f"/cam_{eye}_{who}/camera_info"][i][1] for eye in ("left", "right"))
            for info in (left, right):   # the stored images are rectified: R = I, P[:, :3] = K
                np.testing.assert_allclose(np.array(info.R).reshape(3, 3), np.eye(3))
                np.testing.assert_allclose(np.array(info.K).reshape(3, 3), K, rtol=1e-12)
                np.testing.assert_allclose(np.array(info.P).reshape(3, 4)[:, :3], K, rtol=1e-12)
            np.testing.assert_allclose(np.array(left.P).reshape(3, 4)[:, 3], 0.0)
            np.testing.assert_allclose(np.array(right.P).reshape(3, 4)[:, 3],
                                       [-row[f"{who}_fx"] * row[f"{who}_b"], 0, 0], rtol=1e-12)
    # with fx != fy (no keep_aspect) the right camera's Tx still takes fx
    K = np.array([[300.0, 0, 30], [0, 280.0, 20], [0, 0, 1]])
    (_, P_left), (_, P_right) = stereo_calibration(K, {"b": 0.3}, "left", (64, 48)).values()
    np.testing.assert_allclose(P_right, np.c_[K, [-300.0 * 0.3, 0, 0]])
    np.testing.assert_allclose(P_left, np.c_[K, np.zeros(3)])


# CVGL rigs (W = left camera FLU; t, pitch: the right camera) and the axis their baseline is rectified along
RIGS = {"beside": ((0.1, -0.5, 0.05), 0.1, 0), "ahead": ((0.8, -0.2, 0.0), -0.3, 0),
        "above": ((0.0, -0.1, 0.5), 0.05, 1)}


@pytest.mark.parametrize("rig", sorted(RIGS))
def test_camera_info_rectifies_a_cvgl_rig(rig):
    t, pitch, axis = RIGS[rig]
    params = {"fx": 300.0, "fy": 300.0, "px": 319.5, "py": 239.5, "b": float(np.linalg.norm(t)), "pitch": pitch,
              "tx": t[0], "ty": t[1], "tz": t[2]}
    K = np.array([[300.0, 0, 319.5], [0, 300.0, 239.5], [0, 0, 1]])
    cams = stereo_calibration(K, params, "right", (640, 480))
    info = {eye: SimpleNamespace(R=cams[eye][0].ravel(), P=cams[eye][1].ravel()) for eye in cams}
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(5, 40, 50), rng.uniform(-8, 8, 50), rng.uniform(-2, 4, 50)]   # W, ahead of the rig
    uv_left, uv_right, depth = rectified_pixels(info["left"], info["right"], X @ A.T,
                                                (X - t) @ (A @ rotation_y(pitch).T).T)
    # rectified: a world point lands on the same row (column, for a vertical baseline) of both images
    np.testing.assert_allclose(uv_left[:, 1 - axis], uv_right[:, 1 - axis], atol=1e-9)
    P_left, P_right = cams["left"][1], cams["right"][1]
    np.testing.assert_allclose(P_left[:, 3], 0.0)
    assert P_right[1 - axis, 3] == pytest.approx(0.0, abs=1e-9) and P_right[2, 3] == 0.0
    assert abs(P_right[axis, 3]) == pytest.approx(P_right[axis, axis] * params["b"], rel=1e-9)
    if axis == 0:   # ROS: Tx = -fx' b, the right camera to the right
        assert P_right[0, 3] == pytest.approx(-P_right[0, 0] * params["b"], rel=1e-9)
    # and the disparity along the baseline is -T / depth in the rectified frame (f' b / depth for a right camera)
    np.testing.assert_allclose(uv_left[:, axis] - uv_right[:, axis], -P_right[axis, 3] / depth, rtol=1e-9)


def test_mcap_has_one_schema_per_message_type(daimler, tmp_path):
    review.review(daimler / "predictions.parquet", str(daimler / "shards"), tmp_path, rrd=False, limit=2)
    with open(tmp_path / "review.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    names = [schema.name for schema in summary.schemas.values()]
    assert sorted(names) == sorted({"foxglove.FrameTransform", "foxglove.CameraCalibration",
                                    "foxglove.CompressedImage", "foxglove.PointCloud", "stereocal.SampleErrors"})
    assert {c.schema_id for c in summary.channels.values()} == set(summary.schemas)
    errors = next(c for c in summary.channels.values() if c.topic == "/errors")
    spec = json.loads(summary.schemas[errors.schema_id].data)
    assert summary.schemas[errors.schema_id].encoding == "jsonschema" and errors.message_encoding == "json"
    assert set(spec["required"]) == set(spec["properties"]) and set(spec["properties"]["errors"]["required"]) == set(PARAMS)
    assert "deg" in spec["properties"]["errors"]["properties"]["pitch"]["description"]
    by_topic, _ = mcap_messages(tmp_path / "review.mcap")   # decodes /errors and checks it against the schema
    assert [m[1]["index"] for m in by_topic["/errors"]] == [0, 1]


def test_check_json_schema_rejects_what_the_schema_does_not_describe():
    good = {"key": "k", "index": 0, "errors": dict.fromkeys(PARAMS, 0.5), "valid_pixels": 3,
            "units": {p: DISPLAY_UNITS[p] for p in PARAMS}}
    check_json_schema(good, ERRORS_SCHEMA)
    for bad in (dict(good, extra=1), {k: v for k, v in good.items() if k != "units"}, dict(good, index="0"),
                dict(good, units=dict(good["units"], pitch="rad")), dict(good, valid_pixels=-1)):
        with pytest.raises(AssertionError):
            check_json_schema(bad, ERRORS_SCHEMA)


def test_each_review_gets_its_own_recording_id(daimler, tmp_path):
    ids = []
    for name in ("a", "b"):
        summary = review.review(daimler / "predictions.parquet", str(daimler / "shards"), tmp_path / name,
                                mcap=False, limit=1)
        rrd = str(tmp_path / name / "review.rrd")
        (recording,) = RrdReader(rrd).recordings()
        run = json.loads(rrd_static(rrd, "/run", "TextDocument:text")[0])
        assert recording.recording_id == summary["recording_id"] == run["recording_id"]
        assert json.loads((tmp_path / name / "review.json").read_text())["recording_id"] == summary["recording_id"]
        ids.append(recording.recording_id)
    assert ids[0] != ids[1]


def test_human_text_shows_the_pitch_in_degrees(daimler, tmp_path):
    review.review(daimler / "predictions.parquet", str(daimler / "shards"), tmp_path, mcap=False)
    rrd = str(tmp_path / "review.rrd")
    tables = rrd_columns(rrd, "/table", "TextDocument:text")
    preds = pd.read_parquet(daimler / "predictions.parquet")
    for i, row in preds.iterrows():
        text = tables[i][0] if isinstance(tables[i], list) else tables[i]
        cells = next(line for line in text.splitlines() if line.startswith("| pitch |")).strip("|").split("|")
        name, unit, gt, pred, error = (c.strip() for c in cells)
        assert unit == "deg"
        assert float(gt) == pytest.approx(np.degrees(row["gt_pitch"]), rel=1e-4)
        assert float(pred) == pytest.approx(np.degrees(row["pred_pitch"]), rel=1e-4)
        assert float(error) == pytest.approx(np.degrees(row["pred_pitch"] - row["gt_pitch"]), rel=1e-3)
    assert rrd_static(rrd, "/errors/pitch", "SeriesLines:names") == ["pitch (deg)"]


def test_budget_subsamples_the_clouds(daimler, tmp_path):
    review.review(daimler / "predictions.parquet", str(daimler / "shards"), tmp_path, budget=300, mcap=False)
    clouds = rrd_columns(str(tmp_path / "review.rrd"), "/world/points/pred", "Points3D:positions")
    assert [len(c) for _, c in sorted(clouds.items())] == [300, 300, 300]


def test_cvgl_review_draws_coloured_gt_and_pred_clouds_of_every_valid_pixel(tmp_path):
    synth_cvgl(tmp_path / "raw", 3, 1, SIZE, seed=1, progress=False)
    ingest.ingest("cvgl", tmp_path / "raw", tmp_path / "shards", ingest.make_config({"size": SIZE}), progress=False)
    make_predictions(tmp_path / "shards", tmp_path / "p.parquet", "cvgl-test.parquet")
    summary = review.review(tmp_path / "p.parquet", str(tmp_path / "shards"), tmp_path / "out")
    assert summary["samples_without_cloud"] == 0 and summary["samples"] >= 1
    preds = pd.read_parquet(tmp_path / "p.parquet").set_index("key")
    samples = shard_samples(tmp_path / "shards")
    rrd = str(tmp_path / "out" / "review.rrd")
    by_topic, _ = mcap_messages(tmp_path / "out" / "review.mcap")
    for who in ("gt", "pred"):
        clouds = rrd_columns(rrd, f"/world/points/{who}", "Points3D:positions")
        colors = rrd_columns(rrd, f"/world/points/{who}", "Points3D:colors")
        assert sorted(clouds) == sorted(colors) == list(range(summary["samples"]))
        assert len(by_topic[f"/points/{who}"]) == summary["samples"]
        for i, key in enumerate(preds.index):
            disp, calib = samples[key]["disp"], samples[key]["calib"]
            valid = np.isfinite(disp)
            assert valid.sum() == calib["disparity_valid_pixels"] > 0.25 * SIZE * SIZE
            right = samples[key]["right"][valid]            # CVGL labels (and disp.png) are the right camera's
            assert len(clouds[i]) == valid.sum()
            np.testing.assert_array_equal(rrd_colors(colors[i])[:, :3], right)
            msg = by_topic[f"/points/{who}"][i][1]
            fields = cloud_fields(msg)
            assert msg.frame_id == f"cam_right_{who}" and len(fields["xyz"]) == valid.sum()
            np.testing.assert_array_equal(np.stack([fields[c] for c in ("red", "green", "blue")], -1), right)
            # in the right camera's own (gt or predicted) optical frame every point's depth is fx b / d
            row = preds.loc[key]
            np.testing.assert_allclose(fields["xyz"][:, 2], row[f"{who}_fx"] * row[f"{who}_b"] / disp[valid],
                                       rtol=1e-5)
    assert len(by_topic["/ref_point/pred"]) == summary["samples"]
    for i, row in pd.read_parquet(tmp_path / "p.parquet").iterrows():
        # the reference point, by hand into each camera's optical frame, then by the message's R and P
        X, t = np.array([[row["gt_X"], row["gt_Y"], row["gt_Z"]]]), np.array([row["gt_tx"], row["gt_ty"], row["gt_tz"]])
        left, right = (by_topic[f"/cam_{eye}_gt/camera_info"][i][1] for eye in ("left", "right"))
        uv_left, uv_right, _ = rectified_pixels(left, right, X @ A.T,
                                                (X - t) @ (A @ rotation_y(row["gt_pitch"]).T).T)
        assert np.array(right.P)[7] == pytest.approx(0.0, abs=1e-9)   # this rig is rectified horizontally
        assert uv_left[0, 1] == pytest.approx(uv_right[0, 1], abs=1e-6)
        assert np.array(right.P)[3] == pytest.approx(-np.array(right.P)[0] * row["gt_b"], rel=1e-6)
    refs = rrd_columns(rrd, "/world/ref/gt", "Points3D:positions")
    assert len(refs) == summary["samples"]
    images = rrd_columns(rrd, "/world/cameras/right_gt", "EncodedImage:blob")
    assert len(images) == summary["samples"]


def padded_png(png: bytes, length: int) -> bytes:
    """The same image in `length` bytes: a tEXt chunk of padding before IEND (readers skip it)."""
    import struct
    import zlib
    text = b"pad\0" + b"x" * (length - len(png) - 12 - 4)
    chunk = struct.pack(">I", len(text)) + b"tEXt" + text + struct.pack(">I", zlib.crc32(b"tEXt" + text))
    out = png[:-12] + chunk + png[-12:]
    assert len(out) == length
    return out


def test_bad_input(daimler, tmp_path):
    frame, meta = evaluate.read_predictions(daimler / "predictions.parquet")
    rows = frame.to_dict("records")
    rows[0]["key"] = "nowhere_000000_000000"
    evaluate.write_predictions(tmp_path / "ghost.parquet", rows, meta)
    with pytest.raises(review.ReviewError, match="not in the shards"):
        review.review(tmp_path / "ghost.parquet", str(daimler / "shards"), tmp_path / "a")
    evaluate.write_predictions(tmp_path / "other.parquet", frame.to_dict("records"),
                               dict(meta, manifest_sha256="0" * 64))
    with pytest.raises(review.ReviewError, match="other shards"):
        review.review(tmp_path / "other.parquet", str(daimler / "shards"), tmp_path / "b")
    # a sample whose disparity map is all invalid: logged without a cloud and counted
    import shutil
    shards = tmp_path / "shards"
    shutil.copytree(daimler / "shards", shards)
    tar_path = sorted(shards.glob("*.tar"))[0]
    with tarfile.open(tar_path) as tar:
        members = [(m, tar.extractfile(m).read()) for m in tar.getmembers()]
    victim = members[0][0].name.split(".")[0]
    old = dict((m.name, data) for m, data in members)[f"{victim}.disp.png"]
    zeros = padded_png(cv2.imencode(".png", np.zeros((SIZE, SIZE), np.uint16))[1].tobytes(), len(old))
    with tarfile.open(tar_path, "w", format=tarfile.USTAR_FORMAT) as tar:   # the shard keeps the manifest's size
        for m, data in members:
            if m.name == f"{victim}.disp.png":
                data = zeros
            tar.addfile(m, io.BytesIO(data))
    summary = review.review(daimler / "predictions.parquet", str(shards), tmp_path / "c")
    assert summary["samples_without_cloud"] == 1 and summary["samples"] == 3


@pytest.mark.parametrize("where", ["init", "write", "close"])
def test_a_review_stopped_midway_leaves_no_file_under_a_final_name_and_no_partial_one(daimler, tmp_path, monkeypatch,
                                                                                         where):
    """SIGTERM (SystemExit) as review.rrd is opened, written or closed: on main a stop at the end of the writer's
    set-up (its temporary file open, the writer not yet in the list) or inside its close left the temporary file."""
    from viz.rerun_writer import RerunReview
    name = {"init": "__init__", "write": "write", "close": "close"}[where]
    real = getattr(RerunReview, name)

    def stopped(self, *args, **kwargs):
        if where == "init":
            real(self, *args, **kwargs)
        if where != "close" or kwargs.get("commit", args[0] if args else True):
            raise SystemExit(143)
        real(self, *args, **kwargs)
    monkeypatch.setattr(RerunReview, name, stopped)
    with pytest.raises(SystemExit):
        review.review(daimler / "predictions.parquet", str(daimler / "shards"), tmp_path, mcap=False, limit=2)
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith("review.")], list(tmp_path.iterdir())
