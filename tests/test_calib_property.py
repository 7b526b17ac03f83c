"""calib.json as the readers take it from a shard sample (pipeline/decode.py), over generated files: each is either
accepted with every label inside the documented ranges (docs/shards.md, "What a reader accepts") or rejected
with a SampleError naming the sample and the field; nothing else ever escapes. The ranges are written out here
as the documentation states them, not imported, so that a reader that drifts from its documentation fails."""

from __future__ import annotations

import json
import math

from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from model.parameters import PARAMS
from pipeline.decode import SampleError, decode_sample
from pipeline.loader import decode_training_sample

# docs/shards.md: open intervals, SI units, pixels of the stored image
DOCUMENTED = {"fx": (0, 1e6), "fy": (0, 1e6), "px": (-1e6, 1e6), "py": (-1e6, 1e6), "b": (0, 1e3), "d": (0, 1e6),
              "tx": (-1e3, 1e3), "ty": (-1e3, 1e3), "tz": (-1e3, 1e3), "pitch": (-math.pi / 2, math.pi / 2)}
KEY = "Town01-ep0007-f00003"
VALID = {"key": KEY, "params": {"fx": 40.0, "fy": 40.0, "px": 23.5, "py": 23.5, "b": 0.5, "d": 3.1, "tx": 0.1,
                                "ty": -0.5, "tz": 0.02, "pitch": 0.05},
         "ref_pixels": [{"u": 14.1, "v": 40.3, "d": 3.1, "X": 6.0, "Y": 1.0, "Z": -1.2}], "image_size": [48, 48],
         "scale": [0.06, 0.08], "dataset": "cvgl"}

anything = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
                        lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner,
                                                                                    max_size=3), max_leaves=8)
# numbers near and beyond every boundary, and the values JSON can spell that are no numbers at all
number = st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from(
    [0.0, -0.0, 1e-300, -1e-9, 1e6, 1e6 - 1, 1e3, 999.9, math.pi / 2, -math.pi / 2, 1.5707963, 1e268, 9e298]) \
    | st.integers(min_value=-10**7, max_value=10**7) | anything


@st.composite
def calib_files(draw) -> bytes:
    """A calib.json: the valid one with fields replaced, dropped or added; any JSON; or damaged bytes."""
    kind = draw(st.sampled_from(["field", "field", "field", "structure", "json", "bytes"]))
    calib = json.loads(json.dumps(VALID))
    if kind == "field":
        for name in draw(st.lists(st.sampled_from(PARAMS), min_size=1, max_size=3)):
            calib["params"][name] = draw(number)
        if draw(st.booleans()):
            calib["ref_pixels"][0][draw(st.sampled_from(["u", "v"]))] = draw(number)
    elif kind == "structure":
        field = draw(st.sampled_from(["params", "ref_pixels", "image_size", "scale", "key"]))
        if draw(st.booleans()):
            del calib[field]
        else:
            calib[field] = draw(anything | st.lists(st.integers(-5, 10**6), max_size=3))
    elif kind == "json":
        calib = draw(anything)
    text = json.dumps(calib, allow_nan=True).encode()
    if kind == "bytes":
        cut = draw(st.integers(0, len(text)))
        text = text[:cut] + draw(st.binary(max_size=6))
    return text


def check_accepted(calib: dict) -> None:
    for name, (low, high) in DOCUMENTED.items():
        value = calib["params"][name]
        assert isinstance(value, (int, float)) and not isinstance(value, bool), (name, value)
        assert math.isfinite(value) and low < value < high, (name, value)
    assert calib["ref_pixels"] and all(math.isfinite(r["u"]) and math.isfinite(r["v"]) for r in calib["ref_pixels"])
    width, height = calib["image_size"]
    assert isinstance(width, int) and isinstance(height, int) and width >= 1 and height >= 1
    assert all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0
               for x in calib["scale"]) and len(calib["scale"]) == 2


@settings(max_examples=1000, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(calib_files())
def test_a_calib_json_is_accepted_in_range_or_rejected_naming_sample_and_field(data):
    sample = {"__key__": KEY, "calib.json": data}
    try:
        decoded = decode_sample(sample, images=False)
    except SampleError as err:   # the only way out: names the sample and the member or field
        assert str(err).startswith(f"{KEY}: calib.json") and err.key == KEY, str(err)
        assert err.field == "calib.json" or err.field.startswith("calib.json field '"), err.field
        # the training loader turns the same sample into a named skip, never an exception
        skipped = decode_training_sample(sample)
        assert skipped["__corrupt__"] == KEY and skipped["error"].startswith(err.field)
        event("rejected")
        return
    check_accepted(decoded["calib"])
    event("accepted")


def test_the_valid_calib_is_accepted():
    assert decode_sample({"__key__": KEY, "calib.json": json.dumps(VALID).encode()},
                         images=False)["calib"]["params"] == VALID["params"]
