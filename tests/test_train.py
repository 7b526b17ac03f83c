"""pipeline train: learning (not plumbing), DDP on uneven shards, kill-and-resume, bad input."""

import json
import re
import signal
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import torch

from model.losses import LOSSES
from pipeline import demo, evaluate, ingest, train
from pipeline.synth.cli import synth_cvgl
from viz.plots import plot_training_curves

SIZE = 48


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    """150 short episodes (many rigs: calibration is learnt across rigs, not frames), 48 px."""
    root = tmp_path_factory.mktemp("train_data")
    synth_cvgl(root / "raw", 150, 2, SIZE, seed=5, workers=2, progress=False)   # the same bytes as one worker
    ingest.ingest("cvgl", root / "raw", root / "shards",
                  ingest.make_config({"size": SIZE, "shard_size": 25, "workers": 2}), progress=False)
    return root / "shards"


# the paper's network (manifests/ablation-cpu.toml): late fusion, no rotation sweep, two free focal heads
PAPER_NETWORK = {"fusion": "late", "sweep": False, "aspect_input": False, "square_pixels": False}


def run(shards, out, **overrides):
    config = train.make_config({"shards": str(shards), "out": str(out), "workers": 1, "batch_size": 32,
                                **overrides})
    summary = train.train(config, progress=False)
    return summary, [json.loads(line) for line in (Path(out) / "metrics.jsonl").read_text().splitlines()]


def constant_predictor_mae(shards: Path, split: str = "val") -> dict:
    """The training mean's MAE on a split (val: what the validation rows are scored on)."""
    manifest = json.loads((shards / "manifest.json").read_text())
    rows = pd.read_parquet(shards / f"cvgl-{split}.parquet")
    return {p: float(np.abs(rows[p] - manifest["label_stats"][p]["mean"]).mean()) for p in ("fx", "b", "pitch")}


def train_count(shards: Path) -> int:
    return json.loads((shards / "manifest.json").read_text())["splits"]["train"]["samples"]


@pytest.mark.slow   # minutes on 2 cores: the suite exceeded 10 minutes (1075 s at 12cc925); run by hand (make test-slow)
def test_overfits_a_few_hundred_samples(shards, tmp_path):
    _, rows = run(shards, tmp_path / "overfit", loss="baseline", epochs=20, val_split="", **PAPER_NETWORK)
    first, last = rows[0]["train/cam"], rows[-1]["train/cam"]
    steps = sum(r["train_samples"] for r in rows) / 32
    assert rows[0]["train_samples"] == train_count(shards) // 32 * 32 and steps <= 120
    assert last < 0.25 * first and last < 0.2, (first, last)   # normalised MAE: from ~0.8 (a constant)


@pytest.mark.parametrize("loss", [pytest.param(loss, marks=() if loss == "baseline" else pytest.mark.slow)
                                  for loss in LOSSES])   # one variant in CI (the suite's 10 minutes), all by hand
def test_every_loss_variant_beats_the_constant_predictor(shards, tmp_path, loss, record_property):
    """The paper's late fusion on 180 rigs learns fx and θp; b needs the parallax branch and about a thousand rigs
    (the slow test below, at the demo's budget). At 6 epochs measured at 0.68-0.81 of the constant's fx MAE and
    0.30-0.42 of its θp MAE. An untrained network (lr 0) is at 0.98 and 0.97: just below the constant, so the
    bounds are tighter than "below the constant"."""
    _, rows = run(shards, tmp_path / loss, loss=loss, epochs=6, **PAPER_NETWORK)
    const = constant_predictor_mae(shards)
    final = {p: rows[-1][f"val/abs_err/{p}"] for p in const}
    record_property("val_mae", final)
    record_property("constant_mae", const)
    print(f"\n{loss}: held-out MAE {final} vs constant predictor {const}")
    assert final["fx"] < 0.9 * const["fx"] and final["pitch"] < 0.6 * const["pitch"], (final, const)


@pytest.fixture(scope="module")
def demo_shards(tmp_path_factory):
    """The demo's data budget (manifests/demo.toml): synthesised and ingested exactly as `pipeline demo` does."""
    root = tmp_path_factory.mktemp("demo_budget")
    s = demo.DEMO_DEFAULTS["synth"]
    synth_cvgl(root / "raw", s["episodes"], s["frames"], s["size"], s["seed"], s["towns"], s["supersample"],
               demo.DEMO_DEFAULTS["ingest"]["workers"], progress=False)
    ingest.ingest("cvgl", root / "raw", root / "shards", ingest.make_config(demo.DEMO_DEFAULTS["ingest"]),
                  progress=False)
    return root / "shards"


@pytest.mark.slow
@pytest.mark.parametrize("loss", LOSSES)
def test_at_the_demo_budget_every_loss_variant_beats_the_constant_on_fx_b_pitch(demo_shards, tmp_path, loss):
    """The demo's recipe with each loss: held-out MAE below the training mean's on fx, b and θp (minutes each)."""
    config = train.make_config({**demo.DEMO_DEFAULTS["train"], "loss": loss, "shards": str(demo_shards),
                                "out": str(tmp_path / loss)})
    train.train(config, progress=False)
    last = train.read_metrics(tmp_path / loss)[-1]
    const = constant_predictor_mae(demo_shards)
    final = {p: last[f"val/abs_err/{p}"] for p in const}
    print(f"\n{loss} at the demo budget: held-out MAE {final} vs constant predictor {const}")
    assert all(final[p] < const[p] for p in const), (final, const)


def torchrun_train(shards_arg: str, out: Path, tmp_path: Path, *extra: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "pipeline.cli",
           "train", "--shards", shards_arg, "--out", str(out), "--epochs", "1", "--workers", "1", "--record-keys",
           "--loss", "cpl", "--fusion", "late", "--quiet", "--config", str(_no_shuffle(tmp_path)), *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300)


@pytest.mark.slow   # minutes on 2 cores: the suite exceeded 10 minutes (1075 s at 12cc925); run by hand (make test-slow)
def test_torchrun_two_ranks_uneven_shards(shards, tmp_path):
    """Shards of 25, 25 and 5 samples on two ranks: rank 1 runs short and repeats, nobody hangs."""
    sizes = [s["samples"] for s in json.loads((shards / "manifest.json").read_text())["splits"]["train"]["shards"]]
    last = len(sizes) - 1
    out = tmp_path / "ddp"
    r = torchrun_train(str(shards / f"cvgl-train-{{000000,000001,{last:06d}}}.tar"), out, tmp_path, "--batch-size", "9")
    assert r.returncode == 0, r.stderr[-3000:]
    keys = json.loads((out / "keys.json").read_text())
    k0, k1 = keys["0"], keys["1"]
    batches = (sizes[0] + sizes[1] + sizes[last]) // 18
    assert len(k0) == len(k1) == 9 * batches > sizes[1]   # equal batches per rank ...
    assert not set(k0) & set(k1)                          # ... from disjoint shards ...
    assert len(set(k1)) == sizes[1] < len(k1)             # ... rank 1 had fewer samples and repeated its own
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert rows[0]["train_samples"] == 18 * batches and (out / "last.pt").exists()


@pytest.mark.slow   # minutes on 2 cores: the suite exceeded 10 minutes (1075 s at 12cc925); run by hand (make test-slow)
def test_torchrun_fewer_shards_than_ranks_splits_by_sample(shards, tmp_path):
    out = tmp_path / "one"
    r = torchrun_train(str(shards / "cvgl-train-000000.tar"), out, tmp_path, "--batch-size", "5")
    assert r.returncode == 0, r.stderr[-3000:]
    keys = json.loads((out / "keys.json").read_text())
    index = pd.read_parquet(shards / "cvgl-train.parquet")
    in_shard = set(index[index.shard == "cvgl-train-000000.tar"].key)
    assert len(keys["0"]) == len(keys["1"]) == 5 * (len(in_shard) // 10)
    assert not set(keys["0"]) & set(keys["1"]) and set(keys["0"]) | set(keys["1"]) <= in_shard


def test_torchrun_error_is_a_clean_message_on_every_rank(tmp_path):
    r = torchrun_train(str(tmp_path / "missing"), tmp_path / "o", tmp_path)
    assert r.returncode != 0
    ours = [line for line in r.stderr.splitlines() if line.startswith("pipeline train: error:")]
    assert len(ours) == 2 and all(str(tmp_path / "missing") in line for line in ours), r.stderr[-2000:]
    assert "/pipeline/" not in r.stderr    # no traceback through our code (torchrun's own summary may follow)


def _agree_worker(rank: int, init: str, errors: list, results):
    import torch.distributed as dist
    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=2)
    try:
        train.agree(errors[rank], 2)
        results.put((rank, "passed"))
    except train.TrainError as err:
        results.put((rank, str(err)))
    finally:
        dist.destroy_process_group()


def test_an_error_on_one_rank_stops_every_rank(tmp_path):
    """Only rank 1 fails its set-up: both ranks raise its message instead of rank 0 hanging in a collective."""
    import torch.multiprocessing as mp
    ctx = mp.get_context("spawn")
    results = ctx.Queue()
    procs = [ctx.Process(target=_agree_worker, args=(r, f"file://{tmp_path / 'init'}", ["", "no shards here"],
                                                      results)) for r in range(2)]
    for p in procs:
        p.start()
    got = dict(results.get(timeout=120) for _ in procs)
    for p in procs:
        p.join(30)
    assert got == {0: "rank 1: no shards here", 1: "rank 1: no shards here"}


# --- what selects the checkpoint ----------------------------------------------------------

def opened_shards(monkeypatch) -> list:
    """Record every shard the loader opens (in-process: workers=0)."""
    import pipeline.loader as loader
    opened, real = [], loader.wds.WebDataset

    def spy(urls, *args, **kwargs):
        opened.extend(urls)
        return real(urls, *args, **kwargs)
    monkeypatch.setattr(loader.wds, "WebDataset", spy)
    return opened


def test_training_with_defaults_never_reads_test(shards, tmp_path, monkeypatch):
    opened = opened_shards(monkeypatch)
    run(shards, tmp_path / "run", epochs=2, max_batches=2, loss="baseline", workers=0)
    names = {Path(u).name for u in opened}
    assert names and not {n for n in names if "-test-" in n} and {n for n in names if "-val-" in n}
    state = train.load_checkpoint(tmp_path / "run" / "best.pt")
    assert state["selection"]["split"] == "val" and state["selection"]["samples"] > 0
    assert json.loads((tmp_path / "run" / "config.json").read_text())["selection"] == state["selection"]
    assert state["trained_on"]["image_size"] == [SIZE, SIZE] and state["trained_on"]["dataset"] == "cvgl"


@pytest.mark.slow   # the suite's 10 minutes on 2 cores (703 s at 1b3bf77); run by hand (make test-slow)
def test_without_a_val_split_training_holds_out_train_rigs(shards, tmp_path, monkeypatch):
    two = tmp_path / "two"
    ingest.ingest("cvgl", shards.parent / "raw", two, ingest.make_config({"size": SIZE, "shard_size": 25,
                                                                            "split": {"train": 0.7, "test": 0.3}}),
                  progress=False)
    opened = opened_shards(monkeypatch)
    _, rows = run(two, tmp_path / "run", epochs=1, loss="baseline", workers=0, record_keys=True)
    assert not [u for u in opened if "-test-" in u]
    state = train.load_checkpoint(tmp_path / "run" / "best.pt")
    held = set(json.loads((tmp_path / "run" / "val_keys.json").read_text()))
    index = pd.read_parquet(two / "cvgl-train.parquet")
    rigs = index[index.key.isin(held)].groupby(["town", "episode"]).ngroups
    n_rigs = index.groupby(["town", "episode"]).ngroups
    assert state["selection"] == {"split": "train", "samples": len(held), "rigs": rigs,
                                  "rule": train.SELECTION_RULE} and rigs == round(0.1 * n_rigs)
    # whole rigs: every rig is either held out with all its samples or not at all
    assert index.assign(held=index.key.isin(held)).groupby(["town", "episode"]).held.nunique().max() == 1
    trained = set(json.loads((tmp_path / "run" / "keys.json").read_text())["0"])
    assert trained and not trained & held and rows[0]["val_samples"] == len(held)


def test_no_selection_keeps_the_last_epoch(shards, tmp_path):
    _, rows = run(shards, tmp_path / "run", epochs=2, max_batches=1, loss="baseline", val_split="",
                  early_stopping=1)
    best = train.load_checkpoint(tmp_path / "run" / "best.pt")
    assert len(rows) == 2 and best["epoch"] == 2 and best["selection"]["split"] == ""
    assert not any(k.startswith("val/") for k in rows[-1])
    with pytest.raises(train.TrainError, match="never selected on the split it is scored on"):
        train.make_config({"shards": "s", "out": "o", "val_split": "test"})


def _no_shuffle(tmp_path: Path) -> Path:
    recipe = tmp_path / "noshuffle.toml"
    recipe.write_text("[train]\nshuffle_buffer = 0\nval_split = \"\"\n")
    return recipe


@pytest.mark.slow   # minutes on 2 cores: the suite exceeded 10 minutes (1075 s at 12cc925); run by hand (make test-slow)
def test_killed_after_epoch_one_resumes_to_the_same_weights(shards, tmp_path):
    common = dict(epochs=3, max_batches=3, loss="ugcl-vp-wc-r", weighting="sigmoid")
    run(shards, tmp_path / "straight", **common)
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "pipeline.cli", "train", "--shards", str(shards), "--out", str(out), "--epochs", "3",
           "--max-batches", "3", "--loss", "ugcl-vp-wc-r", "--weighting", "sigmoid", "--workers", "1",
           "--batch-size", "32", "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while time.time() < deadline and not (out / "metrics.jsonl").exists():
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = torch.load(out / "last.pt", weights_only=True)["epoch"]
    assert 1 <= done < 3
    run(shards, out, resume=True, **common)
    a = torch.load(tmp_path / "straight" / "last.pt", weights_only=True)
    b = torch.load(out / "last.pt", weights_only=True)
    assert a["epoch"] == b["epoch"] == 3
    for name, tensor in a["model"].items():
        assert torch.equal(tensor, b["model"][name]), name
    for name, tensor in a["loss"].items():
        assert torch.equal(tensor, b["loss"][name]), name
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2, 3]


def test_corrupt_sample_is_skipped_and_counted(shards, tmp_path):
    """A sample damaged inside a shard of the manifest's size (what the start-up check cannot see without
    --verify): skipped and counted, the others trained on."""
    work = tmp_path / "shards"
    import shutil
    shutil.copytree(shards, work)
    victim = work / "cvgl-train-000000.tar"
    with tarfile.open(victim) as tar:
        first = tar.next()
        bad_key = first.name.split(".")[0]
        info = tar.getmember(f"{bad_key}.left.png")
    with open(victim, "r+b") as f:   # in place: the shard keeps its size
        f.seek(info.offset_data + 8)
        f.write(b"broken" * ((info.size - 8) // 6))
    _, rows = run(work, tmp_path / "run", loss="baseline", epochs=1, val_split="")
    assert rows[0]["skipped"] >= 1
    assert rows[0]["train_samples"] + rows[0]["skipped"] == train_count(shards) // 32 * 32


def test_clear_errors(shards, tmp_path):
    with pytest.raises(train.TrainError, match="matches no file"):
        run(str(shards / "cvgl-train-{000100..000101}.tar"), tmp_path / "x", epochs=1)
    with pytest.raises(train.TrainError, match="expects 'daimler'"):
        run(shards, tmp_path / "x", epochs=1, dataset="daimler")
    run(shards, tmp_path / "arch", epochs=1, max_batches=1, loss="baseline", val_split="")
    with pytest.raises(train.TrainError, match="another architecture"):
        run(shards, tmp_path / "arch", epochs=2, max_batches=1, loss="baseline", model="deephomo", resume=True)
    with pytest.raises(train.TrainError, match=r"training config key\(s\) 'epochz' \(did you mean 'epochs'\?\)"):
        train.make_config({"shards": "s", "out": "o", "epochz": 3})
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "train", "--shards", str(tmp_path / "none"), "--out",
                        str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode == 2 and str(tmp_path / "none") in r.stderr


@pytest.mark.slow   # the suite's 10 minutes on 2 cores (703 s at 1b3bf77); run by hand (make test-slow)
def test_every_run_plots_its_curves_each_epoch(shards, tmp_path):
    """curves.png: a decodable figure of sensible size, redrawn when an epoch ends (here: on resume)."""
    out = tmp_path / "run"
    _, rows = run(shards, out, loss="baseline", epochs=1, max_batches=1)
    first = cv2.imread(str(out / "curves.png"))
    assert first is not None and first.shape[0] >= 400 and first.shape[1] >= 600, getattr(first, "shape", None)
    before = (out / "curves.png").read_bytes()
    run(shards, out, loss="baseline", epochs=2, max_batches=1, resume=True)
    assert (out / "curves.png").read_bytes() != before and not list(out.glob("*.tmp*"))
    plot_training_curves([{k: v for k, v in r.items() if not k.startswith("val/")} for r in rows],
                         tmp_path / "train_only.png")   # a run without validation plots its training errors
    assert cv2.imread(str(tmp_path / "train_only.png")) is not None


def test_derotation_follows_the_manifests_semantics(shards, tmp_path):
    """auto: on for labels of the right camera relative to the left (a relative pitch), off for a left camera's
    pose (a rectified pair), whatever the dataset is called."""
    import shutil
    config = train.make_config({"shards": str(shards), "out": str(tmp_path / "o"), "workers": 0})
    assert train.set_up(config, 0, 1, torch.device("cpu")).model.architecture["derotate"] is True
    other = shutil.copytree(shards, tmp_path / "left")
    manifest = json.loads((other / "manifest.json").read_text())
    (other / "manifest.json").write_text(json.dumps({**manifest, "labelled_camera": "left"}))
    run_ = train.set_up({**config, "shards": str(other)}, 0, 1, torch.device("cpu"))
    assert run_.model.architecture["derotate"] is False and run_.shards.dataset == "cvgl"


def test_sigma_is_rescaled_on_the_selection_split(shards, tmp_path, monkeypatch):
    """After training each checkpoint's σ is scaled per parameter so that its 68 % intervals hold 68 % of the
    selection split's errors (eval's own predictions and coverage measure it), the values untouched."""
    from model.parameters import PARAMS
    from pipeline import evaluate
    from pipeline.sigma_eval import coverage
    summary, _ = run(shards, tmp_path / "run", epochs=1, max_batches=2, loss="baseline")
    cal = summary["sigma_calibration"]
    best = train.load_checkpoint(tmp_path / "run" / "best.pt")
    assert cal["split"] == "val" and best["sigma_calibration"] == cal and cal["samples"] >= train.SIGMA_MIN_SAMPLES
    assert best["model"]["sigma_scale"].tolist() == pytest.approx([cal["factors"][p] for p in PARAMS], rel=1e-6)
    monkeypatch.setattr(evaluate, "check_scorable", lambda *args: None)   # eval refuses val: it chose best.pt
    frame = pd.read_parquet(evaluate.predict(tmp_path / "run", str(shards), tmp_path / "pred", split="val",
                                             progress=False))
    assert len(frame) == cal["samples"]
    for p in PARAMS:
        held = coverage((frame[f"pred_{p}"] - frame[f"gt_{p}"]).to_numpy(), frame[f"sigma_{p}"].to_numpy(), 0.68)
        assert abs(held - 0.68) <= 1.5 / len(frame), (p, held)


def test_each_epoch_ends_with_its_losses_in_one_line(shards, tmp_path, capsys):
    config = train.make_config({"shards": str(shards), "out": str(tmp_path / "run"), "workers": 0, "batch_size": 4,
                                "epochs": 2, "max_batches": 1, "loss": "baseline"})
    train.train(config, progress=True)
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("epoch ")]
    assert len(lines) == 2                                   # one per epoch: the bar's own closing line is not kept
    for line, row in zip(lines, rows):
        assert line.startswith(f"epoch {row['epoch']}/2: train loss {row['train/total']:.4f}, ")
        assert f"val loss {row['val/total']:.4f}, val error {row['val/cam']:.4f} (normalised" in line
        assert f"{row['train_samples']} samples at {row['samples_per_s']:.1f} samples/s" in line
    assert train.epoch_line({**rows[0], "train_samples": 1}, 1).count("1 sample at") == 1


def test_a_finished_run_is_not_replaced_without_overwrite(shards, tmp_path):
    run(shards, tmp_path / "run", epochs=1, max_batches=1, loss="baseline", workers=0, val_split="")
    before = {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir() if p.suffix in (".pt", ".jsonl")}
    with pytest.raises(train.TrainError, match=r"best\.pt.*--resume.*--overwrite"):
        run(shards, tmp_path / "run", epochs=1, max_batches=1, loss="baseline", workers=0, val_split="")
    assert {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir() if p.suffix in (".pt", ".jsonl")} == before
    run(shards, tmp_path / "run", epochs=1, max_batches=1, loss="baseline", workers=0, val_split="", overwrite=True)


def test_a_loss_that_is_not_finite_stops_training_naming_epoch_and_batch(shards, tmp_path):
    with pytest.raises(train.TrainError, match=r"epoch 1, batch \d+: the training loss is not finite .*--lr"):
        run(shards, tmp_path / "run", epochs=2, max_batches=3, loss="baseline", workers=0, lr=1e30, val_split="")
    assert not (tmp_path / "run" / "best.pt").exists()


def test_eval_refuses_weights_that_are_not_finite(shards, tmp_path):
    run(shards, tmp_path / "run", epochs=1, max_batches=1, loss="baseline", workers=0, val_split="")
    state = train.load_checkpoint(tmp_path / "run" / "last.pt")
    name = next(k for k, v in state["model"].items() if v.is_floating_point() and v.numel() > 1)
    state["model"][name] = state["model"][name].clone().fill_(float("nan"))
    train.save_checkpoint(tmp_path / "run" / "last.pt", state)
    with pytest.raises(evaluate.EvalError, match=rf"last\.pt: weight {re.escape(name)} is not finite"):
        evaluate.load_model(tmp_path / "run", "last")
    # calibrate --run names the checkpoint, not the first pair's left image (as on main)
    from pipeline import calibrate
    train.save_checkpoint(tmp_path / "run" / "best.pt", state)
    with pytest.raises(calibrate.CalibrateError, match=r"best\.pt: weight .* is not finite"):
        calibrate.NetworkPrior(tmp_path / "run")


def test_resume_refuses_another_seed(shards, tmp_path):
    run(shards, tmp_path / "run", epochs=1, max_batches=1, loss="baseline", workers=0, val_split="", seed=0)
    config_before = (tmp_path / "run" / "config.json").read_text()
    with pytest.raises(train.TrainError, match=r"last\.pt: trained with seed 0, this run has seed 1"):
        run(shards, tmp_path / "run", epochs=2, max_batches=1, loss="baseline", workers=0, val_split="", seed=1,
            resume=True)
    assert (tmp_path / "run" / "config.json").read_text() == config_before
