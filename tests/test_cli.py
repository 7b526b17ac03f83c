"""The command line: every command answers --help with help on every option, `python -m pipeline`, --version,
a reader that stops early (`| head`), unknown commands."""

import argparse
import importlib
import os
import subprocess
import sys

import pytest

from model.network import PARAMS
from pipeline import __version__, cli, evaluate


def run(*args):
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *args], capture_output=True, text=True)


def run_module(*args):
    return subprocess.run([sys.executable, "-m", "pipeline", *args], capture_output=True, text=True)


def test_top_level_help_lists_commands():
    r = run("--help")
    assert r.returncode == 0
    for name in cli.COMMANDS:
        assert name in r.stdout


@pytest.mark.parametrize("args", [["synth", "--help"], ["synth", "cvgl", "--help"], ["synth", "daimler", "--help"],
                                  ["convert", "middlebury", "--help"], ["ingest", "--help"],
                                  ["ingest", "cvgl", "--help"], ["ingest", "daimler", "--help"], ["train", "--help"],
                                  ["eval", "--help"], ["experiment", "--help"], ["demo", "--help"]])
def test_every_command_has_help(args, capsys):
    """In-process (cli.main, as the console script calls it): a subprocess each would spend most of its time
    importing torch; the tests above and below run the real executable."""
    with pytest.raises(SystemExit) as exit_:
        cli.main(args)
    out = capsys.readouterr()
    assert exit_.value.code == 0, out.err
    assert "usage:" in out.out and "--" in out.out


def parsers():
    """(name, parser) of every command and subcommand."""
    out = []
    for name, (module, _) in cli.COMMANDS.items():
        todo = [(name, importlib.import_module(module).build_parser())]
        while todo:
            label, parser = todo.pop()
            out.append((label, parser))
            for action in parser._actions:
                if isinstance(action, argparse._SubParsersAction):
                    todo += [(f"{label} {sub}", p) for sub, p in action.choices.items()]
    return out


def test_every_option_and_command_is_described():
    missing = [f"{label} {action.option_strings[0]}" for label, parser in parsers() for action in parser._actions
               if action.option_strings and not action.help]
    assert not missing, f"options without help: {missing}"
    undescribed = [label for label, parser in parsers() if not parser.description]
    assert not undescribed, f"commands without a description: {undescribed}"


def test_demo_help_describes_the_recipe():
    r = run_module("demo", "--help")
    assert r.returncode == 0
    assert "manifests/demo.toml" in r.stdout
    lines = [line.strip() for line in r.stdout.splitlines()]
    for stage in ("synth", "ingest", "train", "eval", "review"):   # one line per stage, with its output folder
        assert any(line.startswith(f"{stage} ") and "OUT/" in line for line in lines), stage
    for table, key in (("synth", "episodes"), ("ingest", "shard_size"), ("train", "batch_size")):
        assert any(line.startswith(f"[{table}]") and key in line for line in lines), table


def test_python_dash_m_pipeline_and_version():
    r = run_module("--help")
    assert r.returncode == 0 and all(name in r.stdout for name in cli.COMMANDS)
    r = run_module("--version")
    assert r.returncode == 0 and r.stdout.split() == ["stereocal", __version__]
    r = run_module()
    assert r.returncode == 2 and "usage:" in r.stderr


def closed_reader(args, buffered: bool) -> tuple[int, str]:
    """Run `python -m pipeline ARGS` with its stdout a pipe whose reader is already gone, like `| head` that has
    stopped reading: every write fails with EPIPE. Returns (exit code, stderr). buffered: stdout block-buffered
    (a user's default: the error comes at the flush, possibly at exit), else PYTHONUNBUFFERED (at the print)."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    if not buffered:
        env["PYTHONUNBUFFERED"] = "1"
    proc = subprocess.Popen([sys.executable, "-m", "pipeline", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    proc.stdout.close()
    err = proc.stderr.read()
    return proc.wait(), err


def predictions_file(path, n: int = 40):
    """A small predictions file (`pipeline eval --score` prints its tables: many lines)."""
    rows = [{"key": f"k{i}", "split": "test", **{f"gt_{p}": 1.0 + i for p in PARAMS},
             **{f"pred_{p}": 1.5 + i for p in PARAMS}} for i in range(n)]
    meta = {"checkpoint": "/nonexistent/best.pt", "checkpoint_sha256": "0" * 64, "epoch": 1, "run": "/nonexistent",
            "run_config": {"loss": "cpl"}, "architecture": {"model": "ugcl"}, "trained_on": "cvgl",
            "dataset": "cvgl", "manifest": "m", "manifest_sha256": "1" * 64,
            "label_stats_train": {p: {"mean": 1.0, "std": 1.0} for p in PARAMS}, "split": "test", "skipped": 0,
            "caveat": "", "selection": {"split": "val", "samples": 1, "rigs": 1, "rule": "lowest validation total"}}
    return evaluate.write_predictions(path, rows, meta)


@pytest.mark.parametrize("args", [["--help"], ["--version"], ["eval", "--score", "{predictions}"]])
def test_output_to_a_closed_pipe_exits_quietly(args, tmp_path):
    args = [a.format(predictions=predictions_file(tmp_path / "predictions.parquet")) if "{" in a else a for a in args]
    for buffered in (True, False):
        code, err = closed_reader(args, buffered)
        assert code != 0, buffered
        assert "Traceback" not in err and "BrokenPipe" not in err and "Exception ignored" not in err, (buffered, err)


def test_unknown_command_fails():
    r = run("frobnicate")
    assert r.returncode == 2 and "unknown command" in r.stderr


def test_an_out_that_is_a_file_is_refused_by_every_command(tmp_path, capsys):
    """On main eval, review, synth and convert ended in a FileExistsError traceback after their work (train and
    calibrate said '[Errno 17] File exists'); the file is left as it was."""
    (tmp_path / "f").write_text("mine")
    commands = [["eval", "--score", "p.parquet"], ["review", "--predictions", "p", "--shards", "s"],
                ["synth", "cvgl"], ["synth", "daimler"], ["synth", "rig"], ["convert", "middlebury"],
                ["train", "--shards", "s"], ["calibrate", "a", "b"], ["experiment", "--config", "c.toml"],
                ["demo"]]
    for n, command in enumerate(commands):
        out = (tmp_path / "f", tmp_path / "f" / "under")[n % 2]   # each command one of the two
        if n == 0:   # one through the installed entry point; the others in this process (a second each)
            result = subprocess.run([sys.executable, "-m", "pipeline.cli", *command, "--out", str(out)],
                                    capture_output=True, text=True, timeout=120)
            code, err = result.returncode, result.stderr
        else:
            with pytest.raises(SystemExit) as stop:
                cli.main([*command, "--out", str(out)])
            code, err = stop.value.code, capsys.readouterr().err
        assert code == 2 and "Traceback" not in err, (command, err)
        assert f"argument --out: {tmp_path / 'f'} exists and is not a folder" in err, (command, err)
    assert (tmp_path / "f").read_text() == "mine"
