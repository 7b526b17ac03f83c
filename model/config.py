"""The one check of a settings dict against the defaults declared next to the code that uses them."""

from __future__ import annotations

import difflib
import math
import tomllib
from pathlib import Path


def unknown_keys_message(given, known, what: str) -> str:
    """"" when every key of `given` is in `known`; else a message naming the unknown keys, each with its nearest
    known key (a typo is the usual cause), and the known keys."""
    unknown = sorted(set(given) - set(known))
    if not unknown:
        return ""
    hints = []
    for key in unknown:
        close = difflib.get_close_matches(key, list(known), n=1, cutoff=0.6)
        hints.append(f"{key!r} (did you mean {close[0]!r}?)" if close else repr(key))
    return f"unknown {what + ' ' if what else ''}key(s) {', '.join(hints)}; known: {sorted(known)}"


def check_keys(given, known, what: str, error=ValueError) -> None:
    """Raise `error` when `given` has a key that `known` (the defaults) has not."""
    message = unknown_keys_message(given, known, what)
    if message:
        raise error(message)


# --- values: type from the default, range from the limits declared beside it ----------------------------------

def merge_settings(defaults: dict, overrides: dict | None, limits: dict, what: str, error=ValueError) -> dict:
    """defaults updated by overrides, every value checked: an unknown key (with its did-you-mean), a value of
    another type than its default's (an int default wants an integer, a float one any finite number, a None
    default a number or None), or a number outside its interval in `limits` is `error(message)`:
    "<what> <key>: must be <kind> in <interval>, got <value>". limits: key -> interval text ("[1, inf)",
    "(0, 1]", "[0, 9]") applied to the number, or to every number of a list, tuple or dict value; or a tuple of
    the allowed strings; or None for a table of settings that its own make_config checks. Every numeric default
    needs its interval (a KeyError here names the one missing)."""
    check_keys(overrides or {}, defaults, what, error)
    config = {**defaults, **(overrides or {})}
    for key, default in defaults.items():
        reason = value_error(config[key], default, _limit(limits, key, default))
        if reason:
            raise error(f"{what + ' ' if what else ''}{key}: {reason}, got {config[key]!r}")
    return config


def value_error(value, default, limit) -> str:
    """"" when value suits its default's type and the limit; else the reason ("must be ...")."""
    if isinstance(limit, tuple):   # a choice (1 is not True, nor 1.0 "1")
        return "" if any(type(c) is type(value) and c == value for c in limit) else \
            f"must be one of {', '.join(map(str, limit))}"
    if default is None and value is None:
        return ""
    if isinstance(default, (list, tuple, dict)):
        if not isinstance(value, type(default)) and not (isinstance(default, (list, tuple))
                                                          and isinstance(value, (list, tuple))):
            return f"must be a {type(default).__name__}"
        numbers = list(_numbers(value))
        bad = [n for n in numbers if not _in_interval(n, limit)] if limit else []
        return f"must hold numbers in {limit}" if bad or (limit and None in numbers) else ""
    if isinstance(default, (bool, str)):
        return "" if type(value) is type(default) else f"must be {_KINDS[type(default)]}"
    integer = isinstance(default, int)
    kind = "an integer" if integer else "a number"
    if isinstance(value, bool) or not isinstance(value, int if integer else (int, float)) \
            or not _in_interval(value, limit):
        return f"must be {kind} in {limit}"
    return ""


_KINDS = {bool: "true or false", str: "a string"}


def _limit(limits: dict, key: str, default):
    """key's interval or choices; a setting holding a number (or None: one unset) must have one."""
    if key in limits:
        return limits[key]
    if any(n is None or (isinstance(n, (int, float)) and not isinstance(n, bool)) for n in _numbers(default)):
        raise KeyError(f"setting {key!r} has no interval in its LIMITS")
    return None


def _numbers(value):
    """Every scalar inside nested lists, tuples and dict values."""
    items = value.values() if isinstance(value, dict) else value if isinstance(value, (list, tuple)) else None
    if items is None:
        yield value
        return
    for item in items:
        yield from _numbers(item)


def _in_interval(value, interval: str) -> bool:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return False
    low, high = (float(x) for x in interval[1:-1].split(","))
    return (value >= low if interval[0] == "[" else value > low) and (value <= high if interval[-1] == "]"
                                                                      else value < high)


def read_toml(path) -> dict:
    """A TOML file's tables; a ValueError naming the file (and TOML's line and column) when it cannot be read."""
    try:
        return tomllib.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise ValueError(f"{path}: {getattr(err, 'strerror', None) or err}") from None   # TOML's own names no file
