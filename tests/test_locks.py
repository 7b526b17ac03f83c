"""One command at a time per output folder (pipeline/locks.py): ingest, train and calibrate refuse an --out whose
lock another process holds, naming it, exit 2, writing nothing there; the lock goes with its process."""

import subprocess
import sys
import time

import pytest

from pipeline import cli as pipeline_cli, locks


def cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *args], capture_output=True, text=True, cwd=cwd)


@pytest.fixture
def held(tmp_path):
    """An output folder whose lock another process holds (a python child, like a running command)."""
    out = tmp_path / "out"
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from pipeline import locks\n"
                               f"with locks.out_lock({str(out)!r}, 'ingest'):\n"
                               "    print('held', flush=True); time.sleep(120)"], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    yield out
    holder.kill()
    holder.wait()


def test_commands_refuse_a_folder_another_one_is_writing(held, raw_cvgl, shards_cvgl, tmp_path, capsys):
    before = sorted(p.name for p in held.iterdir())
    for n, args in enumerate((("ingest", "cvgl", "--root", str(raw_cvgl), "--out", str(held), "--quiet"),
                 ("train", "--shards", str(shards_cvgl), "--out", str(held), "--epochs", "1", "--quiet"),
                 ("calibrate", str(raw_cvgl), "--out", str(held), "--quiet", "--limit", "1"),
                 ("synth", "cvgl", "--out", str(held), "--episodes", "1", "--frames", "1", "--size", "16", "--quiet"),
                 ("synth", "rig", "--out", str(held), "--rigs", "1", "--frames", "1", "--width", "16", "--height", "16",
                  "--quiet"),
                 ("convert", "middlebury", "--out", str(held)),
                 ("eval", "--score", str(tmp_path / "p.parquet"), "--out", str(held)),
                 ("review", "--predictions", str(tmp_path / "p.parquet"), "--shards", str(shards_cvgl), "--out",
                  str(held)))):
        if n == 0:   # one through the entry point; the others in this process (the lock is another process's)
            r = cli(*args)
            code, err = r.returncode, r.stderr
        else:
            code, err = pipeline_cli.main(list(args)), capsys.readouterr().err
        assert code == 2 and "Traceback" not in err, (args[0], err)
        assert "in use by pipeline ingest (pid" in err and str(held) in err, (args[0], err)
    assert sorted(p.name for p in held.iterdir()) == before                      # nothing written there


def test_the_lock_goes_with_its_process(tmp_path):
    out = tmp_path / "out"
    holder = subprocess.Popen([sys.executable, "-c", "import time; from pipeline import locks\n"
                               f"with locks.out_lock({str(out)!r}, 'train'):\n    time.sleep(120)"])
    deadline = time.time() + 60
    while not (out / locks.LOCK_NAME).exists() or not (out / locks.LOCK_NAME).read_text():
        assert time.time() < deadline
        time.sleep(0.05)
    with pytest.raises(locks.LockError, match=r"in use by pipeline train \(pid"):
        with locks.out_lock(out, "calibrate"):
            pass
    holder.kill()   # SIGKILL: no cleanup ran, and still no stale lock
    holder.wait()
    with locks.out_lock(out, "calibrate") as path:
        assert "pipeline calibrate" in path.read_text()
