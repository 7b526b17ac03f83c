"""Progress on stderr: a tqdm bar on a terminal (a pty here), whole lines in a pipe or a file, nothing with --quiet."""

import fcntl
import io
import os
import pty
import struct
import subprocess
import sys
import termios

import pytest

from pipeline import progress

SYNTH = ["synth", "cvgl", "--episodes", "3", "--frames", "2", "--size", "16", "--supersample", "1"]


def pipeline(args, tmp_path, stderr=subprocess.PIPE):
    return subprocess.run([sys.executable, "-m", "pipeline", *args, "--out", str(tmp_path / "out")],
                          stdout=subprocess.PIPE, stderr=stderr, text=True, timeout=300)


def test_synth_to_a_pipe_writes_one_plain_line(tmp_path):
    r = pipeline(SYNTH, tmp_path)
    assert r.returncode == 0, r.stderr
    assert "\r" not in r.stderr
    assert r.stderr.splitlines() == [r.stderr.splitlines()[0]] and r.stderr.startswith("synth cvgl: 6 pairs, ")


def test_quiet_writes_nothing(tmp_path):
    r = pipeline(SYNTH + ["--quiet"], tmp_path)
    assert r.returncode == 0 and r.stderr == ""


def test_synth_on_a_terminal_draws_a_bar(tmp_path):
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))   # 24 x 100: a new pty is 0 x 0
    proc = subprocess.Popen([sys.executable, "-m", "pipeline", *SYNTH, "--out", str(tmp_path / "out")],
                            stdout=subprocess.DEVNULL, stderr=slave)
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 4096)
        except OSError:   # EIO: the child closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    assert proc.wait(timeout=300) == 0
    text = b"".join(chunks).decode(errors="replace")
    assert "\r" in text and "synth cvgl" in text and "100%" in text and "6/6" in text, text


@pytest.mark.slow   # minutes on 2 cores: the suite exceeded 10 minutes (1075 s at 12cc925); run by hand (make test-slow)
def test_training_epochs_in_a_log_file(shards_cvgl, tmp_path):
    """stderr to a file: one line per epoch (with its throughput), no carriage returns."""
    log = tmp_path / "train.log"
    with open(log, "w") as f:
        r = pipeline(["train", "--shards", str(shards_cvgl), "--epochs", "2", "--batch-size", "4", "--max-batches",
                      "2", "--workers", "0", "--loss", "baseline"], tmp_path, stderr=f)
    text = log.read_text()
    assert r.returncode == 0, text
    assert "\r" not in text
    epochs = [line for line in text.splitlines() if line.startswith("epoch ")]
    assert [e.split(":")[0] for e in epochs] == ["epoch 1/2", "epoch 2/2"] and "samples/s" in epochs[0], text
    assert "train loss " in epochs[0] and "val loss " in epochs[0] and "val error " in epochs[0], text
    assert len(text.splitlines()) <= 4, text


def test_line_progress_heartbeat_and_stop():
    stream = io.StringIO()
    bar = progress.LineProgress(10, "stage", "batch", stream, heartbeat=0.0)   # a line at every update
    bar.update(4)
    bar.set_postfix_str("12 samples/s")
    bar.close()
    assert stream.getvalue().splitlines()[0].startswith("stage: 4/10 batches, ")
    assert stream.getvalue().splitlines()[1].startswith("stage: 4 batches, ") and "12 samples/s" in stream.getvalue()
    stream = io.StringIO()
    with pytest.raises(KeyError):
        with progress.LineProgress(10, "stage", "pair", stream) as bar:
            bar.update(3)
            raise KeyError
    assert stream.getvalue().startswith("stage: stopped at 3/10 pairs, ") and stream.getvalue().count("\n") == 1


def test_counts_take_the_number_of_their_unit():
    assert [progress.plural_count(n, u) for n, u in ((1, "sample"), (2, "sample"), (0, "epoch"), (1, "batch"),
                                                     (3, "batch"))] == ["1 sample", "2 samples", "0 epochs",
                                                                        "1 batch", "3 batches"]
