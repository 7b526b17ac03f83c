"""pipeline demo: the checked-in recipe is the embedded default, and a small run goes end to end."""

import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from pipeline import demo

ROOT = Path(__file__).resolve().parents[1]


def test_manifest_recipe_equals_embedded_default():
    assert tomllib.loads((ROOT / "manifests" / "demo.toml").read_text()) == demo.DEMO_DEFAULTS
    assert demo.load_recipe(ROOT / "manifests" / "demo.toml") == demo.DEMO_DEFAULTS


def test_unknown_recipe_keys_are_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[synth]\nepisodez = 3\n")
    with pytest.raises(ValueError, match="episodez"):
        demo.load_recipe(bad)
    bad.write_text("[ingest]\nshardsize = 3\n")
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "demo", "--config", str(bad), "--out",
                        str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode == 2 and "shardsize" in r.stderr
    bad.write_text("[synth]\nrandomise = 1.5\n")
    with pytest.raises(ValueError, match=r"\[synth\] randomise: must be a number in \[0, 1\], got 1.5"):
        demo.load_recipe(bad)


@pytest.mark.slow   # the suite's 10 minutes on 2 cores (1b3bf77 still ran over); run by hand (make test-slow)
def test_small_demo_runs_end_to_end(tmp_path):
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "demo", "--out", str(tmp_path), "--episodes", "4",
                        "--frames", "2", "--epochs", "1"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    # stderr is a pipe: one progress line per stage, no carriage-return redraws
    assert "\r" not in r.stderr
    stages = [m.group(1) for m in re.finditer(r"^([\w /]+): \d+ \w+, [\d.]+ s", r.stderr, re.M)]
    assert stages == ["synth cvgl", "ingest cvgl", "eval test", "review", "synth cvgl", "calibrate"], r.stderr
    assert re.search(r"^epoch 1/1: train loss [\d.]+, val loss [\d.]+, val error [\d.]+ ", r.stderr, re.M), r.stderr
    # calibrate --run on two held-out full-size pairs, each beside its truth
    assert "pipeline calibrate --run" in r.stdout and "fx [px] truth / calibrated" in r.stdout
    assert len(list((tmp_path / "calibrate").glob("*/calibration.json"))) == 2
    manifest = json.loads((tmp_path / "shards" / "cvgl" / "manifest.json").read_text())
    assert manifest["counts"]["written"] == 8
    assert str(tmp_path / "shards" / "cvgl" / "manifest.json") in r.stdout
    assert (tmp_path / "runs" / "ugcl" / "last.pt").exists() and "Scores on the test split" in r.stdout
    assert "MAE on the val split (selection)" in r.stdout and "chosen on the val split" in r.stdout
    assert (tmp_path / "eval" / "scores.md").exists() and "constant (train mean)" in r.stdout
    assert (tmp_path / "review" / "review.rrd").exists() and (tmp_path / "review" / "review.mcap").exists()
    assert "rerun " in r.stdout
    summary = json.loads((tmp_path / "review" / "review.json").read_text())
    assert summary["samples"] >= 1 and summary["samples_without_cloud"] == 0   # CVGL shards carry disp.png
