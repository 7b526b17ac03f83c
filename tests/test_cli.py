"""Every command answers --help; unknown commands fail."""

import subprocess
import sys

import pytest

from pipeline import cli


def run(*args):
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *args], capture_output=True, text=True)


def test_top_level_help_lists_commands():
    r = run("--help")
    assert r.returncode == 0
    for name in cli.COMMANDS:
        assert name in r.stdout


@pytest.mark.parametrize("args", [["synth", "--help"], ["synth", "cvgl", "--help"], ["synth", "daimler", "--help"],
                                  ["convert", "middlebury", "--help"], ["ingest", "--help"],
                                  ["ingest", "cvgl", "--help"], ["ingest", "daimler", "--help"], ["train", "--help"],
                                  ["eval", "--help"], ["experiment", "--help"], ["demo", "--help"]])
def test_every_command_has_help(args):
    r = run(*args)
    assert r.returncode == 0, r.stderr
    assert "usage:" in r.stdout and "--" in r.stdout


def test_unknown_command_fails():
    r = run("frobnicate")
    assert r.returncode == 2 and "unknown command" in r.stderr
