"""The one settings check (model/config.py merge_settings, pipeline/cli.py number_type) over every command's
config keys and numeric options: type from the default, finite, in the interval declared beside it."""

from __future__ import annotations

import argparse
import importlib
import math

import pytest
from hypothesis import given, settings, strategies as st

from model import losses, network, sweep
from model.config import merge_settings, value_error
from model.solver import config as solver_config
from pipeline import augment, calibrate, calibration, demo, experiment, ingest, matching, rig, train, transforms
from pipeline.cli import COMMANDS
from pipeline.sources import cvgl, daimler

# (name, defaults, limits, check): every settings table of the project and the function that checks it
TABLES = [
    ("matching", matching.DEFAULTS, matching.LIMITS, matching.make_config),
    ("solver", solver_config.DEFAULTS, solver_config.LIMITS, solver_config.make_config),
    ("rig", rig.DEFAULTS, rig.LIMITS, rig.make_config),
    ("calibrate", calibrate.DEFAULTS, calibrate.LIMITS, calibrate.make_config),
    ("cloud", calibration.CLOUD_DEFAULTS, calibration.CLOUD_LIMITS,
     lambda o: merge_settings(calibration.CLOUD_DEFAULTS, o, calibration.CLOUD_LIMITS, "cloud")),
    ("sgbm", transforms.SGBM_DEFAULTS, transforms.SGBM_LIMITS,
     lambda o: merge_settings(transforms.SGBM_DEFAULTS, o, transforms.SGBM_LIMITS, "StereoSGBM")),
    ("ingest cvgl", {**ingest.INGEST_DEFAULTS, **cvgl.DEFAULTS}, {**ingest.INGEST_LIMITS, **cvgl.LIMITS},
     lambda o: ingest.make_config(o, "cvgl")),
    ("ingest daimler", {**ingest.INGEST_DEFAULTS, **daimler.DEFAULTS}, {**ingest.INGEST_LIMITS, **daimler.LIMITS},
     lambda o: ingest.make_config(o, "daimler")),
    ("train", train.TRAIN_DEFAULTS, train.TRAIN_LIMITS,
     lambda o: train.make_config({"shards": "-", "out": "-", **o})),
    ("model", network.MODEL_DEFAULTS, network.MODEL_LIMITS, network.model_config),
    ("loss", losses.LOSS_DEFAULTS, losses.LOSS_LIMITS, losses.loss_config),
    ("augment", augment.AUGMENT_DEFAULTS, augment.AUGMENT_LIMITS,
     lambda o: merge_settings(augment.AUGMENT_DEFAULTS, o, augment.AUGMENT_LIMITS, "augment")),
    ("sweep", sweep.SWEEP_DEFAULTS, sweep.SWEEP_LIMITS, lambda o: sweep.RotationSweep(**o)),
] + [(f"demo [{s}]", demo.DEMO_DEFAULTS[s], demo.DEMO_LIMITS[s],
      lambda o, s=s: merge_settings(demo.DEMO_DEFAULTS[s], o, demo.DEMO_LIMITS[s], f"[{s}]"))
     for s in demo.DEMO_LIMITS] + \
    [(f"experiment [{s}]", experiment.EXPERIMENT_DEFAULTS[s], experiment.EXPERIMENT_LIMITS[s],
      lambda o, s=s: merge_settings(experiment.EXPERIMENT_DEFAULTS[s], o, experiment.EXPERIMENT_LIMITS[s], f"[{s}]"))
     for s in experiment.EXPERIMENT_LIMITS]
ERRORS = (ValueError, calibrate.CalibrateError, ingest.IngestError, train.TrainError)


def _numeric(value) -> bool:
    return value is None or (isinstance(value, (int, float)) and not isinstance(value, bool))


def _cases():
    for name, defaults, limits, check in TABLES:
        for key, default in defaults.items():
            if _numeric(default):
                yield pytest.param(name, key, check, id=f"{name}.{key}")


@pytest.mark.parametrize("table", TABLES, ids=[t[0] for t in TABLES])
def test_every_numeric_setting_has_an_interval_and_the_defaults_pass(table):
    name, defaults, limits, check = table
    check({})
    numeric = [k for k, v in defaults.items() if _numeric(v) or (isinstance(v, (list, tuple)) and v
                                                                 and all(_numeric(x) for x in v))]
    assert not sorted(set(numeric) - set(limits)), name
    assert not sorted(set(limits) - set(defaults)), name


@pytest.mark.parametrize("name,key,check", list(_cases()))
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, -1e300, 1e300, "abc", True])
def test_a_bad_number_is_an_error_naming_its_key(name, key, check, bad):
    limits = dict(TABLES[[t[0] for t in TABLES].index(name)][2])
    if bad == 1e300 and limits[key].endswith("inf)"):
        return   # no upper bound: a huge value is allowed
    if bad == -1e300 and limits[key][1] == "-":
        return   # a negative lower bound
    with pytest.raises(ERRORS, match=f"{key}: must be"):
        check({key: bad})


def test_a_float_where_an_integer_belongs_and_a_choice_outside_its_list():
    with pytest.raises(ValueError, match=r"\[matching\] max_features: must be an integer in \[8, inf\), got 4000.5"):
        matching.make_config({"max_features": 4000.5})
    with pytest.raises(ValueError, match=r"\[solver\] loss: must be one of cauchy, huber, got 'l2'"):
        solver_config.make_config({"loss": "l2"})
    with pytest.raises(ValueError, match=r"model config sweep: must be one of auto, True, False, got 1"):
        network.model_config({"sweep": 1})   # 1 is not True
    with pytest.raises(ValueError, match=r"\[solver\] focal_starts: must hold numbers in \(0, inf\)"):
        solver_config.make_config({"focal_starts": [0.5, -1.0]})
    with pytest.raises(ValueError, match=r"did you mean 'ratio'"):
        matching.make_config({"ratoi": 0.7})


def test_config_files_and_options_are_named_in_the_error(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[matching]\nratio = nan\n")
    assert calibrate.main(["--config", str(bad), "--out", str(tmp_path / "o"), "a", "b"]) == 2
    assert f"pipeline calibrate: error: {bad}: [matching] ratio: must be a number in (0, 1], got nan" in \
        capsys.readouterr().err
    broken = tmp_path / "broken.toml"
    broken.write_text("[matching\n")
    assert calibrate.main(["--config", str(broken), "--out", str(tmp_path / "o"), "a", "b"]) == 2
    assert f"error: {broken}: Expected ']'" in capsys.readouterr().err
    (tmp_path / "i.toml").write_text("png_compression = 12\n")
    assert ingest.main(["cvgl", "--root", str(tmp_path), "--out", str(tmp_path / "s"), "--config",
                        str(tmp_path / "i.toml")]) == 2
    assert f"{tmp_path / 'i.toml'}: png_compression: must be an integer in [0, 9], got 12" in capsys.readouterr().err
    (tmp_path / "t.toml").write_text("[train]\nlr = -1.0\n")
    assert train.main(["--config", str(tmp_path / "t.toml"), "--shards", "x", "--out", str(tmp_path / "r")]) == 2
    assert f"{tmp_path / 't.toml'}: training config lr: must be a number in (0, inf), got -1.0" in \
        capsys.readouterr().err


def _parsers():
    """Every (command, parser) of `pipeline`, subcommands included."""
    for name, (module, _) in COMMANDS.items():
        stack = [(name, importlib.import_module(module).build_parser())]
        while stack:
            label, parser = stack.pop()
            yield label, parser
            for action in parser._actions:
                if isinstance(action, argparse._SubParsersAction):
                    stack += [(f"{label} {sub}", p) for sub, p in action.choices.items()]


def test_no_numeric_option_of_any_command_is_unchecked():
    raw = [(label, action.option_strings[0]) for label, parser in _parsers() for action in parser._actions
           if action.type in (int, float)]
    assert not raw   # each goes through number_type: finite and in its interval


def _numeric_options():
    return [(label, parser, action) for label, parser in _parsers() for action in parser._actions
            if action.option_strings and getattr(action.type, "__name__", "") in ("an integer", "a number")]


@settings(max_examples=1000, deadline=None)
@given(st.data())
def test_any_text_given_to_a_numeric_option_is_a_value_in_range_or_a_clean_error(data):
    options = _numeric_options()
    label, parser, action = data.draw(st.sampled_from(options))
    text = data.draw(st.one_of(st.text(max_size=8), st.integers(-10**12, 10**12).map(str),
                               st.floats(allow_nan=True, allow_infinity=True).map(repr),
                               st.sampled_from(["nan", "inf", "-inf", "1e309", "0", "-0", "1.5", "0x10", " 3"])))
    try:
        value = action.type(text)
    except argparse.ArgumentTypeError as err:
        assert str(err).startswith("must be ") and repr(text) in str(err)
        return
    assert isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


@settings(max_examples=1000, deadline=None)
@given(st.data())
def test_any_value_of_any_setting_is_accepted_in_range_or_refused_naming_the_key(data):
    name, defaults, limits, check = data.draw(st.sampled_from([t for t in TABLES if t[0] != "sweep"]))
    key = data.draw(st.sampled_from(sorted(defaults)))
    value = data.draw(st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(), st.text(max_size=4),
                                st.lists(st.floats(), max_size=3), st.dictionaries(st.text(max_size=3), st.floats(),
                                                                                    max_size=2)))
    try:
        config = check({key: value})
    except ERRORS as err:
        assert key in str(err)
        return
    reason = value_error(value, defaults[key], limits.get(key))
    assert not reason, (name, key, value)
