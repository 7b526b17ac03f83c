"""pipeline review: both files read back with their own readers, checked against an independent
back-projection (OpenCV's reprojectImageTo3D), and bad input."""

import io
import json
import subprocess
import sys
import tarfile
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

pytest.importorskip("rerun")
pytest.importorskip("mcap_protobuf")

from mcap.reader import make_reader  # noqa: E402
from mcap_protobuf.decoder import DecoderFactory  # noqa: E402
from rerun.chunk import RrdReader  # noqa: E402

from model.network import PARAMS  # noqa: E402
from pipeline import evaluate, ingest, review  # noqa: E402
from pipeline.decode import decode_sample  # noqa: E402
from pipeline.shards.writer import sha256_file  # noqa: E402
from pipeline.synth import daimler as synth_daimler  # noqa: E402
from pipeline.synth.cli import synth_cvgl  # noqa: E402

SIZE = 64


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
            "split": "test", "skipped": 0, "caveat": ""}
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
    """{topic: [(message, decoded)]} (protobuf decoded by mcap_protobuf; JSON left as bytes) and metadata."""
    by_topic, factory, decoders = {}, DecoderFactory(), {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding == "protobuf":
                decoder = decoders.setdefault(channel.id, factory.decoder_for(channel.message_encoding, schema))
                decoded = decoder(message.data)
            else:
                assert schema.name == "stereocal.SampleErrors" and schema.encoding == "jsonschema"
                decoded = None
            by_topic.setdefault(channel.topic, []).append((message, decoded))
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    return by_topic, metadata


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
        errors = json.loads(by_topic["/errors"][i][0].data)
        assert errors["key"] == key and errors["errors"]["fx"] == pytest.approx(row["pred_fx"] - row["gt_fx"])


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
    refs = rrd_columns(rrd, "/world/ref/gt", "Points3D:positions")
    assert len(refs) == summary["samples"]
    images = rrd_columns(rrd, "/world/cameras/right_gt", "EncodedImage:blob")
    assert len(images) == summary["samples"]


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
    zeros = cv2.imencode(".png", np.zeros((SIZE, SIZE), np.uint16))[1].tobytes()
    with tarfile.open(tar_path, "w", format=tarfile.USTAR_FORMAT) as tar:
        for m, data in members:
            if m.name == f"{victim}.disp.png":
                data = zeros
                m.size = len(data)
            tar.addfile(m, io.BytesIO(data))
    summary = review.review(daimler / "predictions.parquet", str(shards), tmp_path / "c")
    assert summary["samples_without_cloud"] == 1 and summary["samples"] == 3
