"""Readers of raw dataset layouts. Each module (cvgl, daimler) provides, for pipeline/ingest.py:

- DEFAULTS: its settings, one comment per key;
- discover(root, config) -> Discovery: the inputs, cheaply (no image decoded), and those rejected outright;
- prepare(root, item, config) -> dict: one input read, resized and given its reference pixels (in a worker);
- cameras(prepared, config, layout) -> {param: (B,) array}: the nine camera parameters of a batch (all but d);
- check_config(config): its settings' values (raises ValueError);
- EXTRINSICS, LABELLED_CAMERA and raw_convention(config, layout): what the labels mean, for the manifest.

Below: what both readers share, so that every read, decode and range error becomes a RejectError naming the file
(and the field) that caused it.
"""

from __future__ import annotations

import errno
import os
import re
import stat
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from model import camera
from pipeline.decode import RejectError, decode_image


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


def printable(name: str) -> str:
    """A file name as text that UTF-8 can hold: undecodable bytes (surrogate escapes) shown as \\xNN."""
    return os.fsencode(name).decode("utf-8", "backslashreplace")


def file_problem(path: Path, rel: str) -> RejectError | None:
    """Why `path` cannot be read as a plain file (a non-UTF-8 name, a dangling link, a link loop, a folder, a
    FIFO, which would block the read), or None when it can."""
    if printable(rel) != rel:
        return RejectError("bad_file_name", f"{printable(rel)}: the file name is not UTF-8")
    try:
        mode = path.stat().st_mode
    except OSError as err:
        if err.errno == errno.ELOOP:
            return RejectError("broken_link", f"{rel}: a loop of symbolic links")
        if path.is_symlink():
            return RejectError("broken_link", f"{rel}: a symbolic link to {printable(os.readlink(path))}, which "
                                              "does not exist")
        return RejectError("missing_file", f"{rel}: cannot read ({err.strerror})")
    if not stat.S_ISREG(mode):
        return RejectError("missing_file", f"{rel}: not a regular file")
    return None


def folder_problem(path: Path, rel: str) -> RejectError | None:
    """Why `path` (a town or episode folder) cannot be walked, or None when it can; a non-folder gives None."""
    if printable(rel) != rel:
        return RejectError("bad_file_name", f"{printable(rel)}: the folder name is not UTF-8")
    try:
        path.stat()
    except OSError as err:
        reason = "a loop of symbolic links" if err.errno == errno.ELOOP else f"cannot read ({err.strerror})"
        return RejectError("broken_link", f"{rel}: {reason}")
    return None


def read_file(root: Path, rel: str) -> bytes:
    """A raw file's bytes; any read error is a RejectError naming the file."""
    problem = file_problem(root / rel, rel)
    if problem is not None:
        raise problem
    try:
        return (root / rel).read_bytes()
    except OSError as err:
        raise RejectError("missing_file", f"{rel}: cannot read ({err.strerror})") from err


def read_image(root: Path, rel: str) -> tuple[bytes, np.ndarray]:
    """(bytes, 8-bit BGR image) of a raw image file; any read or decode error is a RejectError naming the file."""
    data = read_file(root, rel)
    try:
        return data, decode_image(data, rel)
    except RejectError:
        raise
    except Exception as err:  # OpenCV raises on some malformed headers rather than returning None
        raise RejectError("corrupt_image", f"{rel}: not a decodable image ({type(err).__name__}: {err})") from err


def check_range(kind: str, rel: str, name: str, value: float, low: float, high: float, unit: str,
                setting: str = "") -> None:
    """Raise RejectError(kind) naming the file and the field unless low <= value <= high (value finite)."""
    if not (np.isfinite(value) and low <= value <= high):
        where = f" (setting {setting})" if setting else ""
        raise RejectError(kind, f"{rel}: field '{name}' = {value:g} {unit} is outside the plausible range "
                                f"{low:g}..{high:g} {unit}{where}".replace("  ", " "))


def check_interval_setting(config: dict, key: str, low: float, high: float) -> None:
    """A [min, max] setting with low < min < max < high; raises ValueError naming the key."""
    value = config[key]
    if (not isinstance(value, (list, tuple)) or len(value) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
            or not low < value[0] < value[1] < high):
        raise ValueError(f"{key} must be [min, max] with {low:g} < min < max < {high:g}, got {value!r}")


def focal_range(size_px: float, fov_range_deg) -> tuple[float, float]:
    """(min, max) focal length in pixels over an image side of size_px whose field of view lies in fov_range_deg."""
    fov = torch.deg2rad(camera.as_float64([fov_range_deg[1], fov_range_deg[0]]))
    low, high = camera.horizontal_fov_to_focal(fov, camera.as_float64([size_px, size_px])).tolist()
    return low, high
