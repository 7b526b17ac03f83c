"""pipeline verify: shards against their manifest (size, sha256, sample counts, index checksums); and what the
start-up check of train / eval / review sees without and with --verify."""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest

from pipeline import train, verify
from pipeline.loader import ShardError, resolve_shards
from runtime_helpers import build_tiny, copy, manifest_edit


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return build_tiny(tmp_path_factory.mktemp("verify"), run=False)["shards"]


def verify_main(capsys, *argv) -> tuple[int, str, str]:
    capsys.readouterr()
    status = verify.main([str(a) for a in argv])
    out = capsys.readouterr()
    return status, out.out, out.err


def flip_byte(path, offset=None):
    data = bytearray(path.read_bytes())
    data[len(data) // 2 if offset is None else offset] ^= 0xFF
    path.write_bytes(bytes(data))


def test_intact_shards_verify_with_a_summary_per_split(shards, capsys):
    status, out, err = verify_main(capsys, shards)
    assert status == 0 and not err, err
    assert "train: 4 shards, 14 samples" in out and "val: 1 shard, 3 samples" in out and "test: 2 shards, 7" in out
    assert out.count(": ok") == 3


def test_verify_has_help():
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "verify", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "sha256" in r.stdout and "--verify" in r.stdout


@pytest.mark.parametrize("damage,field", [
    ("flipped byte", "sha256"), ("truncated", "bytes"), ("missing", "path"), ("test over train", "first sample"),
    ("count 1e9", "samples"), ("index changed", "index_sha256")])
def test_every_mismatch_is_listed_with_the_file_and_the_field(shards, tmp_path, capsys, damage, field):
    work = copy(shards, tmp_path / "s")
    victim = work / "cvgl-train-000000.tar"
    if damage == "flipped byte":
        flip_byte(victim)
    elif damage == "truncated":
        victim.write_bytes(victim.read_bytes()[:5000])
    elif damage == "missing":
        victim.unlink()
    elif damage == "test over train":
        shutil.copyfile(work / "cvgl-test-000000.tar", victim)
    elif damage == "count 1e9":
        manifest_edit(work, lambda m: m["splits"]["train"]["shards"][0].update(samples=10**9))
    else:
        victim = work / "cvgl-train.parquet"
        flip_byte(victim, offset=100)
    status, out, err = verify_main(capsys, work)
    assert status == 2 and f"{victim}: field '" in err and field in err, err
    assert "train: 4 shards" in out and "mismatch" in out.split("train:")[1].splitlines()[0]
    assert [line for line in out.splitlines() if line.startswith("val:")][0].endswith(": ok")   # the others: ok


def test_the_start_check_sees_sizes_keys_and_counts_and_verify_adds_the_checksum(shards, tmp_path):
    work = copy(shards, tmp_path / "s")
    flip_byte(work / "cvgl-train-000001.tar")   # same size, same first key: only a checksum sees it
    s = resolve_shards(str(work))
    verify.check_shards(s, ["train", "val"])
    with pytest.raises(ShardError, match=r"cvgl-train-000001\.tar: field 'splits\.train\.shards\[.*\]\.sha256'"):
        verify.check_shards(s, ["train", "val"], full=True)
    config = train.make_config({"shards": str(work), "out": str(tmp_path / "run"), "epochs": 1, "batch_size": 8,
                                "workers": 0, "verify": True})
    with pytest.raises(train.TrainError, match="sha256"):
        train.train(config, progress=False)
    assert not (tmp_path / "run").exists()


def test_a_brace_pattern_checks_only_the_shards_it_selects(shards, tmp_path):
    work = copy(shards, tmp_path / "s")
    (work / "cvgl-train-000003.tar").unlink()
    verify.check_shards(resolve_shards(str(work / "cvgl-train-{000000..000002}.tar")), ["train"])
    with pytest.raises(ShardError, match="cvgl-train-000003.tar"):
        verify.check_shards(resolve_shards(str(work)), ["train"])
