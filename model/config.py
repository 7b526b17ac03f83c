"""The one check of a settings dict against the defaults declared next to the code that uses them."""

from __future__ import annotations

import difflib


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
    return f"unknown {what} key(s) {', '.join(hints)}; known: {sorted(known)}"


def check_keys(given, known, what: str, error=ValueError) -> None:
    """Raise `error` when `given` has a key that `known` (the defaults) has not."""
    message = unknown_keys_message(given, known, what)
    if message:
        raise error(message)
