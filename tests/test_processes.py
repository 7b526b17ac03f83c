"""No process outlives the command that started it: `pipeline train --workers 2` run to the end, killed with
SIGKILL, or stopped with SIGTERM leaves none of its processes (DataLoader workers, their fork server, the
resource tracker) behind. A command's processes are found by a tag in their environment, which every
descendant inherits."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid

import pytest

from pipeline import train
from runtime_helpers import build_tiny, copy, descendants, garbage, keys_of, overwrite_member, process_name, tagged_pids

TAG = "STEREOCAL_TEST_TAG"


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    return build_tiny(tmp_path_factory.mktemp("processes"), run=False)["shards"]


def start_training(shards, out, epochs: int, stderr) -> tuple[subprocess.Popen, str]:
    """The command, tagged; stderr to a file (a pipe would stay open for as long as any child lives)."""
    tag = uuid.uuid4().hex
    cmd = [sys.executable, "-m", "pipeline.cli", "train", "--shards", str(shards), "--out", str(out), "--epochs",
           str(epochs), "--batch-size", "2", "--workers", "2", "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=stderr, env={**os.environ, TAG: tag})
    return proc, tag


def left_after(tag: str, seconds: float) -> list[int]:
    """The tagged processes still alive `seconds` after the command ended (polled: the first empty look wins)."""
    deadline = time.time() + seconds
    while True:
        pids = tagged_pids(tag, TAG)
        if not pids or time.time() > deadline:
            return pids
        time.sleep(0.05)


def kill_all(pids: list[int]) -> None:
    """The test started them: end what a failed check found, so that the suite leaves nothing behind either."""
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass


@pytest.mark.slow   # minutes on 2 cores: the suite exceeded 10 minutes (1075 s at 12cc925); run by hand (make test-slow)
def test_a_training_with_workers_leaves_no_process_when_it_ends(shards, tmp_path):
    with open(tmp_path / "stderr.txt", "w") as stderr:
        proc, tag = start_training(shards, tmp_path / "run", epochs=2, stderr=stderr)
        proc.wait(timeout=600)
    left = left_after(tag, 2.0)
    kill_all(left)
    assert proc.returncode == 0, (tmp_path / "stderr.txt").read_text()[-2000:]
    assert not left, [(pid, process_name(pid)) for pid in left]


@pytest.mark.parametrize("signum", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_a_killed_training_leaves_no_process_behind(shards, tmp_path, signum):
    stderr = open(tmp_path / "stderr.txt", "w")
    proc, tag = start_training(shards, tmp_path / "run", epochs=10_000, stderr=stderr)
    try:
        deadline = time.time() + 240
        while time.time() < deadline and proc.poll() is None:   # until its loader workers run
            if any(process_name(pid) == "pt_data_worker" for pid in tagged_pids(tag, TAG)):
                break
            time.sleep(0.05)
        assert proc.poll() is None, (tmp_path / "stderr.txt").read_text()[-2000:]
        time.sleep(0.3)
        proc.send_signal(signum)
        proc.wait(timeout=60)
        left = left_after(tag, 2.0)
    finally:
        proc.kill()
        kill_all(tagged_pids(tag, TAG))
        stderr.close()
    err = (tmp_path / "stderr.txt").read_text()
    assert not left, [(pid, process_name(pid)) for pid in left]
    if signum == signal.SIGTERM:   # a clean stop: the loaders joined their workers, no traceback
        assert proc.returncode == 128 + signal.SIGTERM and "stopped by SIGTERM" in err and "Traceback" not in err, \
            err[-2000:]


def test_a_pass_that_fails_joins_its_workers_before_the_error_is_raised(shards, tmp_path):
    """In-process, the error's traceback keeps the failed pass's frames alive (as pytest or a caller holding it
    does): the workers must be gone already, not whenever the iterator is collected."""
    work = copy(shards, tmp_path / "shards")
    for tar in sorted(work.glob("cvgl-train-*.tar")):
        for key in keys_of(tar):
            overwrite_member(tar, key, "calib.json", garbage)
    config = train.make_config({"shards": str(work), "out": str(tmp_path / "run"), "epochs": 1, "batch_size": 2,
                                "workers": 2})
    with pytest.raises(train.TrainError, match="no sample of the train split") as failure:
        train.train(config, progress=False)
    workers = [pid for pid in descendants(os.getpid()) if process_name(pid) == "pt_data_worker"]
    kill_all(workers)
    assert failure.value and not workers, workers


def test_a_forked_pool_s_workers_stop_at_its_end_after_exit_on_sigterm():
    """rig mode forks its pool in calibrate, whose SIGTERM handler raises SystemExit: on main the workers inherited
    it, Pool.terminate()'s SIGTERM printed "stopped by SIGTERM" from each, and in the suite one worker's exit left
    the task queue's lock taken and its sibling waiting for ever (the pool's end never came)."""
    script = ("from pipeline import rig\nfrom pipeline.processes import exit_on_sigterm\nexit_on_sigterm('calibrate')\n"
              "for _ in range(10):\n    with rig._pool(2) as pool:\n        assert pool.map(abs, range(-4, 4)) == "
              "[4, 3, 2, 1, 0, 1, 2, 3]\nprint('done')")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0 and result.stdout.strip() == "done", result.stderr
    assert "SIGTERM" not in result.stderr, result.stderr


@pytest.mark.parametrize("command", [["synth", "cvgl", "--episodes", "2000", "--frames", "1", "--size", "48",
                                      "--workers", "2"], ["demo"]], ids=["synth", "demo"])
def test_sigterm_stops_every_command_cleanly(tmp_path, command):
    """SIGTERM is caught for every command (pipeline/cli.py): on main synth and demo died where they stood, their
    lock file left in --out; now exit 143, one line, the pool's workers gone, no lock and no partial file left."""
    out, tag = tmp_path / "out", uuid.uuid4().hex
    with open(tmp_path / "stderr.txt", "w") as stderr:
        proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", *command, "--out", str(out)],
                                stdout=subprocess.DEVNULL, stderr=stderr, env={**os.environ, TAG: tag})
        try:
            deadline = time.time() + 120
            while time.time() < deadline and proc.poll() is None and not list(out.rglob("*.png")):
                time.sleep(0.05)
            assert proc.poll() is None, (tmp_path / "stderr.txt").read_text()[-2000:]
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=60)
            left = left_after(tag, 5.0)
        finally:
            proc.kill()
            kill_all(tagged_pids(tag, TAG))
    err = (tmp_path / "stderr.txt").read_text()
    assert proc.returncode == 128 + signal.SIGTERM and f"pipeline {command[0]}: stopped by SIGTERM" in err, err[-2000:]
    assert "Traceback" not in err and not left, (err[-2000:], left)
    assert not [p for p in out.rglob("*") if p.name == ".stereocal.lock" or ".stereocal-partial-" in p.name]


def test_a_stopped_pool_s_temporary_files_go_and_nothing_else(tmp_path):
    """pipeline/synth/cli.py's pool, stopped early, removes what its workers were writing (their pids'
    temporary files) and nothing else: another writer's, a user's *.tmp and finished files stay."""
    from pipeline.shards.writer import remove_temps
    names = ["a.png.stereocal-partial-101-0123abcd.tmp", "sub/b.npy.stereocal-partial-102-89abcdef.tmp",
             "c.png.stereocal-partial-555-0123abcd.tmp", "mine.tmp", "d.png", "e.stereocal-partial-101.tmp"]
    for name in names:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(b"x")
    remove_temps(tmp_path, {101, 102}.__contains__, recursive=True)
    assert sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*") if p.is_file()) == \
        sorted(names[2:])
