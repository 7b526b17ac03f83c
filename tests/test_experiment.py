"""pipeline experiment on a micro budget: every table and figure file, end to end."""

import json

import pytest

from pipeline import experiment

MICRO = """
[data]
episodes = 9
frames = 2
size = 32
shard_size = 8
workers = 1

[train]
epochs = 2
batch_size = 8
workers = 0
max_batches = 2

[experiment]
seeds = [0]
daimler_frames = 1
daimler_width = 128
daimler_height = 64
"""


@pytest.mark.slow   # minutes on 2 cores: the suite exceeded 10 minutes (1075 s at 12cc925); run by hand (make test-slow)
def test_micro_budget_ablation_writes_every_table_and_figure(tmp_path):
    recipe_path = tmp_path / "micro.toml"
    recipe_path.write_text(MICRO)
    recipe = experiment.load_recipe(recipe_path)
    assert recipe["experiment"]["methods"] == list(experiment.METHODS)
    summary = experiment.experiment(recipe, tmp_path / "exp", progress=False)
    out = tmp_path / "exp"
    for name in summary["files"]:
        assert (out / name).stat().st_size > 0, name
    table1 = (out / "table1.md").read_text()
    for method in experiment.METHODS:
        assert f"| {method} | 1 |" in table1
    assert "constant (train mean)" in table1 and "θp (deg)" in table1
    ablation = (out / "ablation.md").read_text()
    assert "UGCL-VP-WC-R is below Baseline on" in ablation and "DeepHomo" not in ablation
    assert "tested on Town03" in (out / "cross_town.md").read_text()
    daimler = (out / "daimler.md").read_text()
    assert "Middlebury" in daimler and "Caveat" in daimler
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((out / "summary.json").read_text())["wall_s"] > 0


def test_unknown_recipe_keys_are_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[experiment]\nseedz = [1]\n")
    with pytest.raises(experiment.ExperimentError, match="seedz"):
        experiment.load_recipe(bad)
    bad.write_text("[experiment]\nmethods = ['UGCL-XYZ']\n")
    with pytest.raises(experiment.ExperimentError, match="UGCL-XYZ"):
        experiment.load_recipe(bad)
