"""Readers of raw dataset layouts. Each module (cvgl, daimler) provides, for pipeline/ingest.py:

- DEFAULTS: its settings, one comment per key;
- discover(root, config) -> Discovery: the inputs, cheaply (no image decoded), and those rejected outright;
- prepare(root, item, config) -> dict: one input read, resized and given its reference pixels (in a worker);
- cameras(prepared, config, layout) -> {param: (B,) array}: the nine camera parameters of a batch (all but d);
- EXTRINSICS, LABELLED_CAMERA and raw_convention(config, layout): what the labels mean, for the manifest.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Item:
    """One stereo pair to ingest; paths relative to the root."""
    key: str
    group: str                     # the episode: splits never cut a group
    town: str
    episode: str
    frame: str
    files: tuple = ()              # ((role, relative path), ...)
    params: tuple = ()             # ((field, value), ...) raw values read at discovery
    index: int = -1                # row of an array release
    split: str = ""                # the raw dataset's own split, when it has one

    def file(self, role: str) -> str | None:
        return dict(self.files).get(role)

    @property
    def source(self) -> str:
        return self.file("left") or f"[{self.index}]"


@dataclass
class Discovery:
    layout: str
    items: list
    rejects: list = field(default_factory=list)   # [key, source, kind, reason]


def hold_out(rigs: list, fraction: float, seed: int) -> set:
    """A seeded choice of whole rigs to hold out for selection: round(fraction x count), at least one, and never
    all of them (training keeps at least one); none when there are fewer than two or fraction <= 0."""
    n = min(len(rigs) - 1, max(1, round(fraction * len(rigs)))) if fraction > 0 else 0
    order = np.random.default_rng(seed).permutation(len(rigs))
    return {rigs[i] for i in order[:n]} if n >= 1 else set()


def sanitize(text: str) -> str:
    """A key part made of [A-Za-z0-9_-] only (webdataset cuts keys at the first dot)."""
    return re.sub(r"[^A-Za-z0-9_-]", "_", text)
