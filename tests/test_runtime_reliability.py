"""train / eval / review / calibrate on bad input: a clear error naming the file (exit 2, no traceback), a damaged
sample skipped and named while the rest go on, numeric options refused by argparse. Each case calls the
command's main() in-process, as `pipeline <command>` does."""

from __future__ import annotations

import argparse
import json
import shutil

import pytest
import torch

from pipeline import calibrate, evaluate, review, train
from runtime_helpers import (broken_png, build_tiny, copy, garbage, keys_of, manifest_edit,
                             overwrite_member)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return build_tiny(tmp_path_factory.mktemp("runtime"))


def run_main(main, argv, capsys) -> tuple[int, str]:
    """(exit status, stderr) of a command's main(); an exception escaping it fails the test (a traceback)."""
    capsys.readouterr()
    status = main([str(a) for a in argv])
    return status, capsys.readouterr().err


# --- checkpoints ------------------------------------------------------------------------------------------------

def _truncated(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _directory(path):
    path.unlink()
    path.mkdir()


def _refused(path):
    torch.save({"model": argparse.Namespace(payload="os.system")}, path)   # a global outside weights_only's list


def _foreign(path):
    torch.save({"model": {"weight": torch.zeros(2)}, "epoch": "three"}, path)   # a torch file, not ours


BAD_CHECKPOINTS = {"truncated": _truncated, "not a torch file": lambda p: p.write_bytes(b"not a checkpoint\n" * 50),
                   "empty": lambda p: p.write_bytes(b""), "refused pickle": _refused, "a directory": _directory,
                   "another program's torch file": _foreign}


@pytest.mark.parametrize("kind", BAD_CHECKPOINTS)
def test_a_bad_checkpoint_is_a_clear_error_in_eval_calibrate_and_resume(tiny, tmp_path, capsys, kind):
    run = copy(tiny["run"], tmp_path / "run")
    BAD_CHECKPOINTS[kind](run / "best.pt")
    BAD_CHECKPOINTS[kind](run / "last.pt")
    before = sorted(p.name for p in run.iterdir())
    left = sorted(tiny["raw"].rglob("LeftRGB_*.png"))[0]
    right = left.with_name(left.name.replace("Left", "Right"))
    cases = [(evaluate.main, ["--run", run, "--shards", tiny["shards"], "--out", tmp_path / "ev", "--quiet"],
              run / "best.pt"),
             (calibrate.main, [left, right, "--run", run, "--out", tmp_path / "cal", "--quiet"], run / "best.pt"),
             (train.main, ["--shards", tiny["shards"], "--out", run, "--resume", "--epochs", "2", "--batch-size", "8",
                           "--workers", "0", "--quiet"], run / "last.pt")]
    for main, argv, named in cases:
        status, err = run_main(main, argv, capsys)
        assert status == 2 and f"{named}:" in err and "Traceback" not in err, (main.__module__, err)
    assert sorted(p.name for p in run.iterdir()) == before   # nothing of the run replaced or removed


def test_a_checkpoint_is_read_with_the_weights_only_unpickler(tiny, tmp_path):
    from model.network import CheckpointError, read_checkpoint
    path = tmp_path / "evil.pt"
    _refused(path)
    with pytest.raises(CheckpointError, match="refused.*weights_only.*argparse.Namespace"):
        read_checkpoint(path)
    assert read_checkpoint(tiny["run"] / "best.pt", evaluate.CHECKPOINT_FIELDS)["epoch"] == 1


# --- predictions files ----------------------------------------------------------------------------------------

BAD_PREDICTIONS = {"truncated": _truncated, "not parquet": lambda p: p.write_bytes(b"key,gt_fx\nk,1\n"),
                   "empty": lambda p: p.write_bytes(b""), "a directory": _directory}


@pytest.mark.parametrize("kind", BAD_PREDICTIONS)
def test_a_bad_predictions_file_is_a_clear_error_in_eval_and_review(tiny, tmp_path, capsys, kind):
    path = tmp_path / "predictions.parquet"
    shutil.copyfile(tiny["predictions"], path)
    BAD_PREDICTIONS[kind](path)
    for main, argv in ((evaluate.main, ["--score", path, "--out", tmp_path / "s", "--quiet"]),
                       (review.main, ["--predictions", path, "--shards", tiny["shards"], "--out", tmp_path / "r",
                                      "--quiet"])):
        status, err = run_main(main, argv, capsys)
        assert status == 2 and f"{path}:" in err and "Traceback" not in err, err
    assert not (tmp_path / "r").exists()


# --- shards -------------------------------------------------------------------------------------------------------

def _train(shards, out, *extra):
    return [train.main, ["--shards", shards, "--out", out, "--epochs", "1", "--batch-size", "8", "--workers", "0",
                         "--quiet", *extra]]


def _eval(tiny, shards, out):
    return [evaluate.main, ["--run", tiny["run"], "--shards", shards, "--out", out, "--quiet"]]


def _review(tiny, shards, out):
    return [review.main, ["--predictions", tiny["predictions"], "--shards", shards, "--out", out, "--quiet"]]


@pytest.mark.parametrize("damage", ["truncated", "missing"])
@pytest.mark.parametrize("command", ["train", "eval", "review"])
def test_a_truncated_or_missing_shard_is_a_clear_error(tiny, tmp_path, capsys, damage, command):
    shards = copy(tiny["shards"], tmp_path / "shards")
    victim = shards / ("cvgl-train-000001.tar" if command == "train" else "cvgl-test-000000.tar")
    if damage == "missing":
        victim.unlink()
    else:
        _truncated(victim)
    main, argv = {"train": _train(shards, tmp_path / "run"), "eval": _eval(tiny, shards, tmp_path / "ev"),
                  "review": _review(tiny, shards, tmp_path / "rv")}[command]
    status, err = run_main(main, argv, capsys)
    field = "path" if damage == "missing" else "bytes"
    assert status == 2 and str(victim) in err and f".{field}'" in err and "Traceback" not in err, err
    assert not (tmp_path / "run" / "last.pt").exists() and not (tmp_path / "rv").exists()


def test_a_test_shard_copied_over_a_train_shard_of_the_same_size_is_refused(tiny, tmp_path, capsys):
    shards = copy(tiny["shards"], tmp_path / "shards")
    src, dst = shards / "cvgl-test-000000.tar", shards / "cvgl-train-000000.tar"
    assert src.stat().st_size == dst.stat().st_size   # sizes alone cannot tell them apart
    shutil.copyfile(src, dst)
    status, err = run_main(*_train(shards, tmp_path / "run"), capsys)
    assert status == 2 and str(dst) in err and "first sample" in err, err


def test_a_manifest_count_inconsistent_with_the_index_is_refused(tiny, tmp_path, capsys):
    shards = copy(tiny["shards"], tmp_path / "shards")

    def edit(m):
        m["splits"]["train"]["shards"][0]["samples"] = 1_000_000_000
        m["splits"]["train"]["samples"] += 1_000_000_000 - 4
    manifest_edit(shards, edit)
    # --max-batches: a reader that believed the count would plan 125 million batches; here it ends quickly instead
    status, err = run_main(*_train(shards, tmp_path / "run", "--max-batches", "2"), capsys)
    assert status == 2 and "samples'" in err and "1000000000" in err and "index rows" in err, err


@pytest.mark.parametrize("command", ["train", "eval"])
def test_a_manifest_without_label_stats_is_a_clear_error(tiny, tmp_path, capsys, command):
    shards = copy(tiny["shards"], tmp_path / "shards")
    manifest_edit(shards, lambda m: m.pop("label_stats"))
    main, argv = _train(shards, tmp_path / "run") if command == "train" else _eval(tiny, shards, tmp_path / "ev")
    status, err = run_main(main, argv, capsys)
    assert status == 2 and f"{shards / 'manifest.json'}: field 'label_stats'" in err, err


# --- damaged samples inside intact-looking shards -------------------------------------------------------------------

def test_a_corrupt_calib_json_is_skipped_counted_and_named_in_train_and_eval(tiny, tmp_path, capsys):
    shards = copy(tiny["shards"], tmp_path / "shards")
    train_tar, test_tar = shards / "cvgl-train-000000.tar", shards / "cvgl-test-000000.tar"
    bad_train, bad_test = keys_of(train_tar)[0], keys_of(test_tar)[0]
    overwrite_member(train_tar, bad_train, "calib.json", garbage)

    def nan_fx(old):   # valid JSON, an impossible label
        calib = json.loads(old)
        calib["params"]["fx"] = float("nan")
        text = json.dumps(calib, sort_keys=True).encode()
        return text + b" " * (len(old) - len(text))
    overwrite_member(test_tar, bad_test, "calib.json", nan_fx)
    recipe = tmp_path / "in_order.toml"   # no shuffle: the damaged first sample is in the one batch of 8
    recipe.write_text("[train]\nshuffle_buffer = 0\nval_split = \"\"\n")
    status, err = run_main(*_train(shards, tmp_path / "run", "--config", recipe), capsys)
    assert status == 0 and f"{train_tar}: sample {bad_train}: calib.json: not valid JSON" in err, err
    row = json.loads((tmp_path / "run" / "metrics.jsonl").read_text().splitlines()[0])
    assert row["skipped"] == 1 and row["train_samples"] == 7
    status, err = run_main(*_eval(tiny, shards, tmp_path / "ev"), capsys)
    assert status == 0 and f"{bad_test}: calib.json field 'params.fx'" in err and "1 corrupt sample" in err, err
    frame, meta = evaluate.read_predictions(tmp_path / "ev" / "predictions.parquet")
    assert meta["skipped"] == 1 and len(frame) == 6 and bad_test not in set(frame.key)


def test_shards_whose_every_sample_is_corrupt_are_a_clear_error(tiny, tmp_path, capsys):
    shards = copy(tiny["shards"], tmp_path / "shards")
    for tar in sorted(shards.glob("*.tar")):
        for key in keys_of(tar):
            overwrite_member(tar, key, "calib.json", garbage)
    status, err = run_main(*_train(shards, tmp_path / "run"), capsys)
    assert status == 2 and "no sample of the train split in epoch 1 could be used (8 corrupt" in err, err
    assert str(shards) in err.splitlines()[-1] and not (tmp_path / "run" / "last.pt").exists()
    status, err = run_main(*_eval(tiny, shards, tmp_path / "ev"), capsys)
    assert status == 2 and "gave no decodable sample (7 corrupt" in err, err


@pytest.mark.parametrize("member,damage", [("calib.json", garbage), ("left.png", broken_png),
                                           ("right.png", broken_png)])
def test_review_skips_and_reports_an_unreadable_sample_and_writes_the_others(tiny, tmp_path, capsys, member, damage):
    shards = copy(tiny["shards"], tmp_path / "shards")
    tar = shards / "cvgl-test-000000.tar"
    victim = keys_of(tar)[1]
    overwrite_member(tar, victim, member, damage)
    status, err = run_main(*_review(tiny, shards, tmp_path / "rv"), capsys)
    assert status == 0 and f"{tar}: {victim}: {member}" in err and "Traceback" not in err, err
    summary = json.loads((tmp_path / "rv" / "review.json").read_text())
    assert summary["samples"] == 6 and [s["key"] for s in summary["skipped"]] == [victim]


# --- options -----------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("command,option,value", [
    ("train", "--epochs", "-1"), ("train", "--epochs", "0"), ("train", "--batch-size", "0"), ("train", "--lr", "-1"),
    ("train", "--lr", "0"), ("train", "--lr", "nan"), ("train", "--workers", "-1"), ("train", "--max-batches", "-2"),
    ("train", "--seed", "-1"), ("eval", "--batch-size", "0"), ("eval", "--workers", "-1"), ("review", "--limit", "-1"),
    ("review", "--budget", "-5")])
def test_out_of_range_numeric_options_are_argparse_errors(tmp_path, capsys, command, option, value):
    main = {"train": train.main, "eval": evaluate.main, "review": review.main}[command]
    required = {"train": ["--shards", "s", "--out", tmp_path / "o"], "eval": ["--score", "p"],
                "review": ["--predictions", "p", "--shards", "s", "--out", tmp_path / "o"]}[command]
    with pytest.raises(SystemExit) as stop:
        main([str(a) for a in required] + [option, value])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and f"argument {option}" in err and value in err, err
    assert not (tmp_path / "o").exists()


def test_a_recipe_with_an_out_of_range_number_is_refused():
    for key, value in (("epochs", -1), ("epochs", 0), ("batch_size", 0), ("lr", 0.0), ("workers", -1),
                       ("epochs", 2.5), ("lr", float("inf")), ("epochs", True)):
        with pytest.raises(train.TrainError, match=f"training config {key}: must be"):
            train.make_config({"shards": "s", "out": "o", key: value})
