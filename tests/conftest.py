"""Shared fixtures: small rendered CVGL trees and their ingests, made once per session."""

from __future__ import annotations

import contextlib
import io
import json
import shutil
import signal
import subprocess
import warnings
from pathlib import Path

import jsonschema
import pytest

from pipeline import ingest
from pipeline.synth import cvgl

RECTIFIED = {"right_x": 0.0, "right_z": 0.0, "right_pitch_deg": 0.0}
SCHEMA = Path(__file__).resolve().parents[1] / "docs" / "calibration.schema.json"


def validate_calibration_json(data: dict) -> None:
    """jsonschema's verdict on a written calibration.json against docs/calibration.schema.json (raises)."""
    jsonschema.validate(data, json.loads(SCHEMA.read_text()), cls=jsonschema.Draft202012Validator)


def pipeline_in_process(*args) -> subprocess.CompletedProcess:
    """`pipeline ARGS` through pipeline.cli.main in this process, its exit status, stdout and stderr as a
    subprocess's (a torch import less per call); argparse's errors are its exit 2. Tests of the installed entry
    point itself (signals, the interpreter's exit) run a process of their own."""
    from pipeline import cli
    out, err = io.StringIO(), io.StringIO()
    sigterm = signal.getsignal(signal.SIGTERM)   # a command's exit_on_sigterm is its own process's
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), warnings.catch_warnings():
        warnings.simplefilter("default")   # shown on stderr, as in a process of its own
        try:
            code = cli.main([str(arg) for arg in args])
        except SystemExit as stop:
            code = stop.code
        finally:
            signal.signal(signal.SIGTERM, sigterm)
    return subprocess.CompletedProcess(args, code, out.getvalue(), err.getvalue())


def render_tree(root: Path, episodes: int, frames: int, size: int = 150, seed: int = 7, overrides=None,
                towns=("Town01", "Town02", "Town03")) -> Path:
    for e in range(episodes):
        cvgl.write_episode(root, towns[e % len(towns)], e, frames, size, seed, overrides=overrides)
    return root


@pytest.fixture(scope="session")
def raw_cvgl(tmp_path_factory) -> Path:
    """6 episodes x 3 frames, two per town, general CVGL offsets."""
    return render_tree(tmp_path_factory.mktemp("raw_cvgl"), 6, 3)


@pytest.fixture(scope="session")
def raw_rectified(tmp_path_factory) -> Path:
    """3 episodes x 2 frames with zero relative pitch and a pure lateral offset."""
    return render_tree(tmp_path_factory.mktemp("raw_rect"), 3, 2, seed=11, overrides=RECTIFIED)


@pytest.fixture(scope="session")
def shards_cvgl(raw_cvgl, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("shards_cvgl")
    ingest.ingest("cvgl", raw_cvgl, out, ingest.make_config({"shard_size": 4}), progress=False)
    return out


def copy_tree(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst
