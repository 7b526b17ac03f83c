"""pipeline eval: scoring math by hand, the constant-predictor row, stale predictions, end to end."""

import json
import math
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from conftest import pipeline_in_process
from model.network import PARAMS
from pipeline import evaluate, ingest, train
from pipeline.synth.cli import synth_cvgl

TRAIN_MEANS = {"fx": 100.0, "fy": 100.0, "px": 74.5, "py": 74.5, "b": 0.5, "d": 8.0, "tx": 0.4, "ty": -0.45,
               "tz": 0.25, "pitch": 0.1}


def meta(**extra):
    return {"checkpoint": "/nonexistent/best.pt", "checkpoint_sha256": "0" * 64, "epoch": 3, "run": "/nonexistent",
            "run_config": {"loss": "cpl"}, "architecture": {"model": "ugcl"}, "trained_on": "cvgl", "dataset": "cvgl",
            "manifest": "m", "manifest_sha256": "1" * 64,
            "label_stats_train": {p: {"mean": v, "std": 1.0} for p, v in TRAIN_MEANS.items()}, "split": "test",
            "skipped": 0, "caveat": "", "trained_image_size": [150, 150],
            "selection": {"split": "val", "samples": 7, "rigs": 4, "rule": "lowest validation total"}, **extra}


def rows_with(pred_of, gts):
    rows = []
    for i, gt in enumerate(gts):
        row = {"key": f"k{i}", "split": "test"}
        pred = pred_of(gt)
        row.update({f"gt_{p}": gt[p] for p in PARAMS})
        row.update({f"pred_{p}": pred[p] for p in PARAMS})
        rows.append(row)
    return rows


def test_scoring_math_by_hand(tmp_path):
    gts = [dict(TRAIN_MEANS, fx=f, pitch=pt) for f, pt in ((90.0, 0.0), (110.0, 0.2), (100.0, -0.1))]
    offsets = [4.0, -2.0, 0.0]   # fx errors: |4|, |-2|, |0|
    preds = iter([dict(g, fx=g["fx"] + o, pitch=g["pitch"] + math.radians(3.0)) for g, o in zip(gts, offsets)])
    path = evaluate.write_predictions(tmp_path / "predictions.parquet", rows_with(lambda g: next(preds), gts), meta())
    result = evaluate.score(path)
    s = result["scores"]
    assert s["N"] == 3
    assert s["model"]["MAE"]["fx"] == pytest.approx((4 + 2 + 0) / 3)           # divided by the test count
    assert s["model"]["MedAE"]["fx"] == pytest.approx(2.0)
    assert s["model"]["nMAE"]["fx"] == pytest.approx(2.0 / 100.0)
    assert s["model"]["MAE"]["pitch"] == pytest.approx(3.0)                     # degrees
    # constant predictor: the training mean (fx 100, pitch 0.1 rad) against the same ground truth
    assert s["constant"]["MAE"]["fx"] == pytest.approx((10 + 10 + 0) / 3)
    assert s["constant"]["MAE"]["pitch"] == pytest.approx(math.degrees((0.1 + 0.1 + 0.2) / 3))
    table = (tmp_path / "scores.md").read_text()
    assert "N = 3 samples" in table and "θp (deg)" in table and "constant (train mean)" in table
    csv = pd.read_csv(tmp_path / "scores.csv")
    assert list(csv.columns[3:]) == [f"{'θp' if p == 'pitch' else p} ({'deg' if p == 'pitch' else u})"
                                     for p, u in zip(PARAMS, ["px"] * 4 + ["m", "px", "m", "m", "m", "deg"])]
    assert (csv["N"] == 3).all()


def test_mean_predictor_scores_exactly_the_constant_row(tmp_path):
    rng = np.random.default_rng(0)
    gts = [{p: v + rng.normal() for p, v in TRAIN_MEANS.items()} for _ in range(7)]
    path = evaluate.write_predictions(tmp_path / "p.parquet", rows_with(lambda g: dict(TRAIN_MEANS), gts), meta())
    s = evaluate.score(path)["scores"]
    for metric in ("MAE", "MedAE", "nMAE"):
        assert s["model"][metric] == s["constant"][metric]


def test_stale_predictions_are_refused(tmp_path):
    ckpt = tmp_path / "best.pt"
    ckpt.write_bytes(b"one")
    from pipeline.shards.writer import sha256_file
    path = evaluate.write_predictions(tmp_path / "p.parquet", rows_with(lambda g: g, [TRAIN_MEANS]),
                                      meta(checkpoint=str(ckpt), checkpoint_sha256=sha256_file(ckpt)))
    evaluate.score(path)
    ckpt.write_bytes(b"two")   # the run trained on: another checkpoint now
    with pytest.raises(evaluate.EvalError, match="stale predictions"):
        evaluate.score(path)


def laplace_rows(n: int, seed: int, sigma_factor: float = 1.0) -> list[dict]:
    """Rows whose errors are drawn from a Laplace of a known scale per sample (scales spread over 20x), with
    sigma_<p> = sigma_factor x its standard deviation √2 x scale."""
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n):
        row = {"key": f"k{i}", "split": "test"}
        for p, v in TRAIN_MEANS.items():
            scale = 0.01 * (1 + abs(v)) * 10 ** rng.uniform(0, 1.3)
            row.update({f"gt_{p}": v, f"pred_{p}": v + rng.laplace(0.0, scale),
                        f"sigma_{p}": sigma_factor * math.sqrt(2) * scale})
        rows.append(row)
    return rows


def test_sigma_coverage_of_laplace_errors(tmp_path):
    """Errors drawn from the predicted Laplace: about 68 % and 95 % inside the intervals (binomial sd at
    N = 4000: 0.007 and 0.0035); a σ twice too large covers far more. Table, csv, json and plot written."""
    import cv2
    import pyarrow.parquet as pq
    path = evaluate.write_predictions(tmp_path / "predictions.parquet", laplace_rows(4000, 0), meta())
    assert pq.read_schema(path).field("sigma_pitch").metadata == {b"unit": b"rad"}
    result = evaluate.score(path)
    sigma = result["sigma"]
    for p in PARAMS:
        assert sigma["coverage"]["0.68"][p] == pytest.approx(0.68, abs=0.025), p
        assert sigma["coverage"]["0.95"][p] == pytest.approx(0.95, abs=0.012), p
        assert sigma["ause"][p] > 0   # a σ that knows the scale, not the draw: short of the oracle
    wide = evaluate.score(evaluate.write_predictions(tmp_path / "wide" / "predictions.parquet",
                                                     laplace_rows(4000, 0, 2.0), meta()))["sigma"]
    assert all(wide["coverage"]["0.68"][p] > 0.85 for p in PARAMS)   # 1 - 0.32^2 = 0.90 expected
    table = (tmp_path / "scores.md").read_text()
    assert "σ calibration: N = 4000 samples" in table and "| in 68% interval |" in table and "θp (deg)" in table
    assert json.loads((tmp_path / "scores.json").read_text())["sigma"]["N"] == 4000
    assert pd.read_csv(tmp_path / "sigma.csv")["N"].eq(4000).all()
    image = cv2.imread(str(tmp_path / "sparsification.png"))
    assert image is not None and image.shape[1] >= 800


def test_sparsification_curves_by_hand():
    from pipeline.sigma_eval import FRACTIONS, ause, sparsification
    err = np.array([4.0, 3.0, 2.0, 1.0])
    quarter = int(np.flatnonzero(FRACTIONS == 0.25)[0])
    right, oracle = sparsification(err, 0.5 * err)                        # σ proportional to |error|
    np.testing.assert_array_equal(right, oracle)
    assert right[0] == 1.0 and right[quarter] == pytest.approx(2.0 / 2.5)   # the 4 gone: mean(3, 2, 1) / 2.5
    assert (np.diff(right) <= 0).all() and ause(FRACTIONS, right, oracle) == 0
    wrong, _ = sparsification(err, 1.0 / err)                             # the smallest errors seem the surest
    assert wrong[quarter] == pytest.approx(3.0 / 2.5) and (np.diff(wrong) >= 0).all()
    assert ause(FRACTIONS, wrong, oracle) > 0.4
    rng = np.random.default_rng(1)
    big = rng.laplace(0.0, 1.0, 5000) * np.repeat([0.2, 5.0], 2500)       # σ that knows which half is noisy
    by_sigma, by_error = sparsification(big, np.repeat([0.2, 5.0], 2500))
    assert by_sigma[10] < 0.2 and (by_error <= by_sigma + 1e-12).all()    # half removed: only the quiet half left


def test_predictions_without_sigma_are_scored_without_the_sigma_table(tmp_path):
    path = evaluate.write_predictions(tmp_path / "p.parquet", rows_with(lambda g: g, [TRAIN_MEANS]), meta())
    result = evaluate.score(path)
    assert result["sigma"] is None and "σ calibration not scored" in result["markdown"]
    assert not (tmp_path / "sparsification.png").exists()


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    synth_cvgl(root / "raw", 12, 2, 48, seed=2, progress=False)
    ingest.ingest("cvgl", root / "raw", root / "shards", ingest.make_config({"size": 48, "shard_size": 8}),
                  progress=False)
    train.train(train.make_config({"shards": str(root / "shards"), "out": str(root / "run"), "epochs": 1,
                                   "workers": 0, "loss": "cpl"}), progress=False)
    return root


def test_eval_end_to_end(trained, tmp_path):
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "eval", "--run", str(trained / "run"), "--shards",
                        str(trained / "shards"), "--out", str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    frame, m = evaluate.read_predictions(tmp_path / "predictions.parquet")
    test = pd.read_parquet(trained / "shards" / "cvgl-test.parquet")
    assert sorted(frame.key) == sorted(test.key) and m["dataset"] == "cvgl" and m["epoch"] == 1
    merged = frame.merge(test, on="key")
    for p in PARAMS:
        np.testing.assert_allclose(merged[f"gt_{p}"], merged[p], rtol=1e-12)
    np.testing.assert_allclose(merged["gt_X"], merged["X"], rtol=1e-9, atol=1e-9)   # proxies from the camera model
    scores = json.loads((tmp_path / "scores.json").read_text())
    assert scores["N"] == len(test) and (tmp_path / "run_config.json").exists()
    assert "constant (train mean)" in r.stdout
    assert f"σ calibration: N = {len(test)} samples" in r.stdout and (tmp_path / "sparsification.png").exists()
    rows = train.read_metrics(trained / "run")
    assert rows[0]["val/selected_on"] == pytest.approx(rows[0]["val/total"] - rows[0]["val/sigma"])
    r = pipeline_in_process("eval", "--score", tmp_path / "predictions.parquet")
    assert r.returncode == 0 and "N = " in r.stdout
    assert "chosen on the val split (" in r.stdout   # the header says what chose the checkpoint


def test_eval_refuses_the_split_that_chose_the_checkpoint(trained, tmp_path):
    state = train.load_checkpoint(trained / "run" / "best.pt")
    assert state["selection"]["split"] == "val"       # the default ingest has a val split, and it selects
    r = pipeline_in_process("eval", "--run", trained / "run", "--shards", trained / "shards", "--out", tmp_path,
                            "--split", "val")
    assert r.returncode == 2 and "chosen on the 'val' split" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "predictions.parquet").exists()


@pytest.mark.slow   # the suite's 10 minutes on 2 cores (1b3bf77 still ran over); run by hand (make test-slow)
def test_a_model_refuses_shards_of_another_size(trained, tmp_path):
    """A 48 px model on 32 px shards would predict K at the wrong scale with exit 0: eval and review refuse."""
    ingest.ingest("cvgl", trained / "raw", tmp_path / "s32", ingest.make_config({"size": 32, "shard_size": 8}),
                  progress=False)
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "eval", "--run", str(trained / "run"), "--shards",
                        str(tmp_path / "s32"), "--out", str(tmp_path / "ev")], capture_output=True, text=True)
    assert r.returncode == 2 and "trained on 48x48 images" in r.stderr and "32x32" in r.stderr, r.stderr
    assert "--size 48" in r.stderr and not (tmp_path / "ev" / "predictions.parquet").exists()
    evaluate.predict(trained / "run", str(trained / "shards"), tmp_path / "ev48")
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "review", "--predictions",
                        str(tmp_path / "ev48" / "predictions.parquet"), "--shards", str(tmp_path / "s32"), "--out",
                        str(tmp_path / "rev")], capture_output=True, text=True)
    assert r.returncode == 2 and "trained on 48x48 images" in r.stderr, r.stderr


def test_predictions_keep_si_units_in_the_field_metadata(trained, tmp_path):
    import pyarrow.parquet as pq
    path = evaluate.predict(trained / "run", str(trained / "shards"), tmp_path)
    schema = pq.read_schema(path)
    assert schema.field("gt_pitch").metadata == {b"unit": b"rad"} and schema.field("pred_b").metadata == {b"unit": b"m"}
    assert schema.field("pred_fx").metadata == {b"unit": b"px"} and schema.field("gt_vx_0").metadata == {b"unit": b"1"}
    # σ of every parameter after one epoch: finite, positive, in the parameter's unit
    assert schema.field("sigma_pitch").metadata == {b"unit": b"rad"} and schema.field("sigma_b").metadata == {b"unit": b"m"}
    frame, _ = evaluate.read_predictions(path)
    sigma = frame[[f"sigma_{p}" for p in PARAMS]].to_numpy()
    assert np.isfinite(sigma).all() and (sigma > 0).all()


def test_eval_on_other_dataset_prints_the_caveat(trained, tmp_path):
    from pipeline.convert import write_motorcycle
    write_motorcycle(tmp_path / "mb")
    ingest.ingest("daimler", tmp_path / "mb", tmp_path / "mbs", ingest.make_config({"size": 48}, "daimler"),
                  progress=False)
    evaluate.predict(trained / "run", str(tmp_path / "mbs"), tmp_path / "ev")
    result = evaluate.score(tmp_path / "ev" / "predictions.parquet")
    assert "Caveat" in result["markdown"] and "'cvgl'" in result["markdown"] and "'daimler'" in result["markdown"]
    # no train split in these shards: the constant row is the mean of the labels the model was trained on
    assert "constant (mean of the model's cvgl training labels)" in result["markdown"]
    train_fx = json.loads((trained / "shards" / "manifest.json").read_text())["label_stats"]["fx"]["mean"]
    frame, _ = evaluate.read_predictions(tmp_path / "ev" / "predictions.parquet")
    assert result["scores"]["constant"]["MAE"]["fx"] == pytest.approx(float((frame.gt_fx - train_fx).abs().mean()),
                                                                      rel=1e-6)
