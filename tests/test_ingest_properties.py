"""Property-based tests of the two label readers (issue 13): over generated params.txt files (CVGL) and camera
JSONs (Daimler), every case is either accepted with labels inside the documented ranges (docs/raw-layouts.md)
or rejected with a reason that names its file; no other exception escapes. Cases near the valid region carry an
oracle: accepted exactly when every value is inside its range. The readers' parse and label functions are called
directly (1000 cases each); a handful of cases also go through `pipeline ingest`."""

import json
import math
import shutil

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from pipeline import ingest
from pipeline.decode import RejectError
from pipeline.sources import cvgl, daimler, focal_range
from pipeline.transforms import fit_geometry

from conftest import render_tree

PROPERTY = settings(max_examples=1000, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
CVGL = ingest.make_config({}, "cvgl")
DAIMLER = ingest.make_config({}, "daimler")
PARAMS_REL = "Town01/episode_0000/params.txt"
REJECT = "reject"   # an oracle's verdict: the case must be rejected
CAMERA_REL = "camera/test/town01/town01_000000_000000_camera.json"
REJECT_KINDS = {"missing_file", "params_unreadable", "params_missing_field", "params_duplicate_field",
                "params_non_numeric", "params_out_of_range", "params_unsupported", "camera_unreadable",
                "camera_missing_field", "camera_non_numeric", "camera_out_of_range", "camera_unsupported"}


def assert_named_reject(err: RejectError, rel: str) -> None:
    assert err.kind in REJECT_KINDS, err.kind
    assert err.reason.startswith(f"{rel}: "), err.reason


def assert_in_range(labels: dict, width: int, height: int, fov_range, b_range, max_position) -> None:
    """The documented label ranges, at a stored image of width x height."""
    values = {k: float(v[0]) for k, v in labels.items()}
    assert all(map(math.isfinite, values.values())), values
    for name, size in (("fx", width), ("fy", height)):
        low, high = focal_range(size, fov_range)
        assert low * (1 - 1e-9) <= values[name] <= high * (1 + 1e-9), (name, values[name], low, high)
    assert -0.5 <= values["px"] <= width - 0.5 and -0.5 <= values["py"] <= height - 0.5, values
    assert b_range[0] <= values["b"] <= b_range[1] and abs(values["pitch"]) < math.pi / 2, values
    assert max(abs(values[t]) for t in ("tx", "ty", "tz")) <= max_position, values


# --- CVGL params.txt ----------------------------------------------------------------------------------------

NUMBERS = st.one_of(
    st.floats(-200, 200).map(lambda v: f"{v:.6f}"),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-10 ** 6, 10 ** 6).map(str),
    st.sampled_from(["", "abc", "1e999", "-0", "0x10", "1,5", "1.5.2", "+.5", "\u0663", "90;", "1e-6", "180"]),
)
PLAUSIBLE = {"fov": st.floats(5.0, 175.0), "x": st.floats(-2.0, 2.0), "y": st.floats(-0.3, 2.0),
             "z": st.floats(-2.0, 2.0), "pitch": st.floats(-70.0, 70.0),
             "yaw": st.sampled_from([0.0] * 8 + [-0.0, 1e-7, 5.0]), "roll": st.sampled_from([0.0] * 8 + [-3.0])}


def cvgl_expected(values: dict) -> bool:
    """The oracle: every value inside the documented CVGL ranges (DEFAULTS)."""
    b = math.hypot(values["x"], values["y"], values["z"])
    return (10.0 <= values["fov"] <= 170.0 and abs(values["pitch"]) <= 60.0 and values["y"] >= 0 and values["yaw"] == 0.0
            and values["roll"] == 0.0 and 0.01 <= b <= 5.0)


@st.composite
def near_valid_params(draw):
    """(params.txt bytes, the values when each field is given once, else REJECT): every field, in any order, with
    plausible values, sometimes a comment line, a repeated field, a missing one, a separator or a number format."""
    values = {name: draw(s) for name, s in PLAUSIBLE.items()}
    text = {name: draw(st.sampled_from([f"{v:.6f}", repr(v), f"{v:g}"])) for name, v in values.items()}
    drop = draw(st.sampled_from([None] * 9 + list(cvgl.PARAM_FIELDS)))     # a field left out
    twice = draw(st.sampled_from([None] * 9 + list(cvgl.PARAM_FIELDS)))    # a field given twice
    lines = [f"{name}{draw(st.sampled_from([': ', ':', ' = ', '=']))}{text[name]}" for name in values if name != drop]
    if twice is not None:
        lines.append(f"{twice}: {draw(NUMBERS)}")
    if draw(st.booleans()):
        lines.append(f"# {draw(st.sampled_from(cvgl.PARAM_FIELDS))}: {draw(NUMBERS)}")   # a comment: no value
    order = draw(st.permutations(lines))
    newline = draw(st.sampled_from(["\n", "\r\n"]))
    parsed = {name: float(text[name]) for name in values}
    expected = parsed if drop is twice is None else None if drop == twice else REJECT
    return newline.join(order).encode(), expected


@st.composite
def any_params(draw):
    """Anything: random lines of fields, comments and text, random bytes, a broken encoding."""
    line = st.one_of(
        st.tuples(st.sampled_from(cvgl.PARAM_FIELDS + ("fovx", "xworld", "Fov", "pitch_deg")),
                  st.sampled_from([":", "=", " : ", "\t"]), NUMBERS).map("".join),
        NUMBERS.map(lambda v: f"# fov: {v}"), st.text(max_size=30))
    data = "\n".join(draw(st.lists(line, max_size=12))).encode("utf-8", "surrogatepass")
    damage = draw(st.sampled_from(["none", "none", "bytes", "latin1", "truncate"]))
    if damage == "bytes":
        return draw(st.binary(max_size=300))
    if damage == "latin1":
        return data + "fov: 90 \u00b0".encode("latin-1")
    return data[: draw(st.integers(0, len(data)))] if damage == "truncate" else data


def cvgl_labels(values: dict, width: int) -> dict:
    size = np.array([[width, width]], np.float64)
    return cvgl.camera_parameters([values], "episodes", cvgl.UNIT_SCALE["m"], "carla", size, np.ones((1, 2)))


def check_params_case(data: bytes, expected=None, width: int = 150) -> bool:
    """expected: None (no oracle), REJECT (a field missing or given twice) or the values as written."""
    try:
        values = cvgl.parse_params(data, PARAMS_REL, CVGL)
    except RejectError as err:
        assert_named_reject(err, PARAMS_REL)
        assert expected in (None, REJECT) or not cvgl_expected(expected), (err.reason, expected)
        return False
    assert expected is not REJECT, (values, data)
    assert expected is None or (cvgl_expected(expected) and values == expected), (values, expected)
    assert_in_range(cvgl_labels(values, width), width, width, CVGL["fov_range_deg"], CVGL["baseline_range_m"], 5.0)
    return True


@PROPERTY
@given(near_valid_params(), st.sampled_from([48, 150, 2048]))
def test_params_txt_near_the_valid_region(case, width):
    data, expected = case
    check_params_case(data, expected, width)


@PROPERTY
@given(any_params())
def test_params_txt_anything(data):
    check_params_case(data)


# --- Daimler camera JSON --------------------------------------------------------------------------------------

SIZES = [(2048, 1024), (256, 128), (741, 497)]
ODD_VALUES = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10 ** 400, 10 ** 400),
                       st.text(max_size=5), st.booleans(), st.none(), st.lists(st.integers(), max_size=2))
ANY_FLOAT = st.floats(-1e300, 1e300)


def near(size: tuple) -> dict:
    """Per field, a value inside its documented range for an image of this size (the oracle still decides)."""
    width, height = size
    focal = lambda n: st.floats(9.0, 171.0).map(lambda fov: n / (2 * math.tan(math.radians(fov) / 2)))
    return {"baseline": st.floats(0.005, 5.2), "pitch": st.floats(-1.58, 1.58), "roll": st.floats(-0.055, 0.055),
            "yaw": st.floats(-0.055, 0.055), "x": st.floats(-10.5, 10.5), "y": st.floats(-1.0, 1.0),
            "z": st.floats(-1.0, 3.0), "fx": focal(width), "fy": focal(height), "u0": st.floats(-1.0, width),
            "v0": st.floats(-1.0, height), "dx": st.floats(-width, width)}


def daimler_expected(v: dict, width: int, height: int) -> bool:
    """The oracle: every value inside the documented Daimler ranges (DEFAULTS) for a width x height image."""
    def fov_ok(f, size):
        return f > 0 and 10.0 <= math.degrees(2 * math.atan(size / (2 * f))) <= 170.0
    return (fov_ok(v["fx"], width) and fov_ok(v["fy"], height) and 0 <= v["u0"] <= width - 1
            and 0 <= v["v0"] <= height - 1 and abs(v["dx"]) <= width - 1 and 0.01 <= v["baseline"] <= 5.0
            and max(abs(v["x"]), abs(v["y"]), abs(v["z"])) <= 10.0 and abs(v["pitch"]) < math.pi / 2
            and abs(v["yaw"]) <= 0.05 and abs(v["roll"]) <= 0.05)


@st.composite
def near_valid_camera(draw, size: tuple):
    """(JSON bytes, the oracle's values or None when a field is missing or not a number): values mostly near or
    inside their ranges, one in forty anything."""
    values = {name: draw(s if draw(st.integers(0, 39)) else ANY_FLOAT) for name, s in near(size).items()}
    if draw(st.booleans()):
        del values["dx"]                                   # optional
    sections = {s: {n: values[n] for n in names + (("dx",) if s == "intrinsic" else ()) if n in values}
                for s, names in daimler.CAMERA_FIELDS.items()}
    if draw(st.integers(0, 9)) == 0:                       # one field missing or odd
        section = draw(st.sampled_from(sorted(sections)))
        name = draw(st.sampled_from(sorted(sections[section])))
        if draw(st.booleans()):
            del sections[section][name]
        else:
            sections[section][name] = draw(ODD_VALUES)
    return json.dumps(sections).encode(), camera_values(sections)


def camera_values(sections: dict) -> dict | None:
    """The oracle's reading of the JSON: every field a finite number (dx optional), else None."""
    flat = {"dx": 0.0}
    for section, names in daimler.CAMERA_FIELDS.items():
        for name in names + (("dx",) if section == "intrinsic" else ()):
            value = sections[section].get(name)
            if value is None and name == "dx":
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or abs(value) > 1e308:
                return None
            if not math.isfinite(value):
                return None
            flat[name] = float(value)
    return flat


@st.composite
def any_camera(draw):
    """Anything: random JSON shapes and values, random bytes, a broken encoding."""
    block = st.dictionaries(st.sampled_from(sorted(near((1, 1))) + ["k"]), ODD_VALUES, max_size=12)
    doc = draw(st.one_of(st.fixed_dictionaries({"extrinsic": block, "intrinsic": block}),
                         st.dictionaries(st.sampled_from(["extrinsic", "intrinsic", "x"]), block | ODD_VALUES),
                         ODD_VALUES))
    data = json.dumps(doc, default=str).encode()
    damage = draw(st.sampled_from(["none", "none", "bytes", "truncate", "utf16", "nested"]))
    if damage == "bytes":
        return draw(st.binary(max_size=300))
    if damage == "utf16":
        return json.dumps(doc, default=str).encode("utf-16")
    if damage == "nested":
        return b"[" * draw(st.integers(1, 100000))
    return data[: draw(st.integers(0, len(data)))] if damage == "truncate" else data


def check_camera_case(data: bytes, size: tuple, keep_aspect: bool, expected=None) -> bool:
    width, height = size
    try:
        values = daimler.parse_camera(data, CAMERA_REL)
        daimler.check_camera(values, CAMERA_REL, width, height, DAIMLER)
    except RejectError as err:
        assert_named_reject(err, CAMERA_REL)
        assert expected is None or not daimler_expected(expected, width, height), (err.reason, expected)
        return False
    assert expected is None or (daimler_expected(expected, width, height) and values == expected), (values, expected)
    fit = fit_geometry(width, height, 150, keep_aspect)
    # the stored image: 150 x 150, the raw image inside it (padding) when the aspect is kept
    stored_w, stored_h = (fit.resized if keep_aspect else (150, 150))
    labels = daimler.camera_parameters([values], [fit])
    labels["px"] = labels["px"] - fit.ox
    labels["py"] = labels["py"] - fit.oy
    assert_in_range(labels, stored_w, stored_h, DAIMLER["fov_range_deg"], DAIMLER["baseline_range_m"],
                    DAIMLER["max_position_m"])
    return True


@PROPERTY
@given(st.sampled_from(SIZES).flatmap(lambda size: st.tuples(st.just(size), near_valid_camera(size))), st.booleans())
def test_camera_json_near_the_valid_region(case, keep_aspect):
    size, (data, expected) = case
    check_camera_case(data, size, keep_aspect, expected)


@PROPERTY
@given(any_camera(), st.sampled_from(SIZES))
def test_camera_json_anything(data, size):
    check_camera_case(data, size, False)


def test_the_generators_reach_both_outcomes():
    """The properties mean something only if both outcomes occur: count them over a fixed sample."""
    outcomes = {"params": [], "camera": []}

    @settings(max_examples=300, deadline=None, derandomize=True, database=None)
    @given(near_valid_params(), near_valid_camera((2048, 1024)))
    def sample(params, camera):
        outcomes["params"].append(check_params_case(*params))
        outcomes["camera"].append(check_camera_case(camera[0], (2048, 1024), False, camera[1]))

    sample()
    for name, results in outcomes.items():
        assert 0.1 < np.mean(results) < 0.9, (name, np.mean(results))


# --- a handful through `pipeline ingest` ----------------------------------------------------------------------

END_TO_END = {   # episode -> params.txt: accepted with these values (fov, pitch), or None: rejected
    1: ("\ufefffov: 70\r\nx: 0.1\r\ny: 0.5\r\nz: 0\r\npitch: 3\r\nyaw: 0\r\nroll: 0\r\n", (70.0, 3.0)),
    2: ("fov=80 x=0 y=0.4 z=0.1 pitch=-2 yaw=0 roll=0\n", (80.0, -2.0)),
    3: ("fov: 60, x: 0.2, y: 0.3, z: 0.0, pitch: 1.5, yaw: -0.0, roll: 0.0  # deg and m\n", (60.0, 1.5)),
    4: ("# fov: 170\nfov: 90\nx: 0\ny: 0.5\nz: 0\npitch: 0\nyaw: 0\nroll: 0\n", (90.0, 0.0)),
    5: ("fov: 90\nx: 0\ny: 0.5\nz: 0\npitch: 0\nyaw: 0\nroll: 0\nFOV: 12\nfov: 91\n", None),
    6: ("fov: 170.0001\nx: 0\ny: 0.5\nz: 0\npitch: 0\nyaw: 0\nroll: 0\n", None),
    7: ("fov: 90\nx: 0\ny: 5.5\nz: 0\npitch: 0\nyaw: 0\nroll: 0\n", None),
}


def test_a_handful_of_params_through_pipeline_ingest(tmp_path, capsys):
    source = render_tree(tmp_path / "good", 1, 1, size=48, seed=3)
    root = tmp_path / "raw"
    for n, (text, _) in END_TO_END.items():
        ep = root / "Town01" / f"episode_{n:04d}"
        shutil.copytree(source / "Town01" / "episode_0000", ep)
        (ep / "params.txt").write_bytes(text.encode())
    out = tmp_path / "out"
    assert ingest.main(["cvgl", "--root", str(root), "--out", str(out), "--size", "48", "--quiet"]) == 0
    rows = pd.concat([pd.read_parquet(p) for p in out.glob("cvgl-*.parquet")]).set_index("key")
    rejects = pd.read_parquet(out / "rejects.parquet").set_index("key")
    for n, (text, expected) in END_TO_END.items():
        key = f"Town01-ep{n:04d}-f00000"
        if expected is None:
            assert rejects.reason[key].startswith(f"Town01/episode_{n:04d}/params.txt: "), rejects.reason[key]
            continue
        fov, pitch = expected
        assert rows.fx[key] == pytest.approx(24 / math.tan(math.radians(fov) / 2), rel=1e-12), text
        assert rows.pitch[key] == pytest.approx(-math.radians(pitch), abs=1e-12), text
