"""The ten calibration parameters: their names, in the paper's column order, and their units, defined once.

Data (shards, indexes, predictions, checkpoints) hold SI units, the pitch in radians; what people read (tables,
review text and plots) shows the pitch in degrees (DISPLAY_UNITS, to_display).
"""

from __future__ import annotations

import math

PARAMS = ("fx", "fy", "px", "py", "b", "d", "tx", "ty", "tz", "pitch")   # the paper's column order
UNITS = {"fx": "px", "fy": "px", "px": "px", "py": "px", "b": "m", "d": "px", "tx": "m", "ty": "m", "tz": "m",
         "pitch": "rad", "X": "m", "Y": "m", "Z": "m"}                    # stored: SI (X, Y, Z: the 3D proxy)
DISPLAY_UNITS = {**{p: UNITS[p] for p in PARAMS}, "pitch": "deg"}         # shown to people
HEADERS = {"pitch": "θp"}                                                 # column headers where not the name


def to_display(name: str, value):
    """A stored value (or array) of parameter `name` in DISPLAY_UNITS: the pitch's radians in degrees."""
    return value * (180.0 / math.pi) if UNITS.get(name) == "rad" else value
