"""Reader of the Tsinghua-Daimler / Cityscapes layout (docs/raw-layouts.md).

leftImg8bit/<split>/<city>/<stem>_leftImg8bit.png     8- or 16-bit, grey or colour
rightImg8bit/<split>/<city>/<stem>_rightImg8bit.png   optional
disparity/<split>/<city>/<stem>_disparity.png         16-bit, d = (p - 1) / 256, p = 0 invalid
camera/<split>/<city>/<stem>_camera.json              {"extrinsic": {baseline, pitch, roll, yaw, x, y, z},
                                                       "intrinsic": {fx, fy, u0, v0[, dx]}}

The optional intrinsic "dx" is the right camera's principal-point offset
(u0_right - u0, px; Middlebury's doffs, 0 for Cityscapes): the disparity file
holds the matching offset d_map, and the disparity of the geometry is
d = d_map + dx = fx b / depth. Stored disp.png holds that d.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np

from model import camera
from pipeline.decode import RejectError, decode_image, encode_png
from pipeline.shards import schema
from pipeline.sources import Discovery, Item, sanitize
from pipeline.transforms import (Fit, disparity_reference_pixels, fit_disparity, fit_geometry,
                                 fit_image, warp_left_to_right)

# Settings of the Daimler reader; one comment per key.
DEFAULTS = {
    "splits": [],              # raw split folders to read (leftImg8bit/<split>); empty: every one present
    "keep_aspect": False,      # pad to the stored square instead of stretching each axis (the paper stretches)
    "disparity_window": 5,     # px at the stored size: d at a reference pixel is the median of this window
}
CHOICES: dict = {}
EXTRINSICS = ("W is the vehicle frame (Cityscapes: x forward, y left, z up); (tx, ty, tz, pitch) is the left "
              "camera's pose in it and b the rig's baseline; labels, reference pixels and proxies describe the "
              "left camera. Not the CVGL semantics (right camera relative to left): a model trained on one is "
              "not scored on the other's extrinsics as if they meant the same")
LABELLED_CAMERA = "left"
CAMERA_FIELDS = {"extrinsic": ("baseline", "pitch", "roll", "yaw", "x", "y", "z"),
                 "intrinsic": ("fx", "fy", "u0", "v0")}
FOLDERS = {"left": ("leftImg8bit", "leftImg8bit.png"), "right": ("rightImg8bit", "rightImg8bit.png"),
           "disparity": ("disparity", "disparity.png"), "camera": ("camera", "camera.json")}


def raw_convention(config: dict, layout: str) -> str:
    return "Cityscapes camera JSON (vehicle frame, radians, metres)"


def _path(kind: str, split: str, city: str, stem: str) -> str:
    folder, suffix = FOLDERS[kind]
    return f"{folder}/{split}/{city}/{stem}_{suffix}"


def discover(root: Path, config: dict | None = None) -> Discovery:
    if not root.exists():
        raise FileNotFoundError(f"{root}: the raw root does not exist")
    if not (root / "leftImg8bit").is_dir():
        raise ValueError(f"{root}: unknown layout: no leftImg8bit/ folder (see docs/raw-layouts.md, "
                         "'Daimler / Cityscapes layout')")
    wanted = list((config or {}).get("splits") or [])
    present = sorted(p.name for p in (root / "leftImg8bit").iterdir() if p.is_dir())
    missing = sorted(set(wanted) - set(present))
    if missing:
        raise ValueError(f"{root / 'leftImg8bit'}: split(s) {missing} not found (present: {present})")
    found = Discovery("cityscapes", [])
    for split in wanted or present:
        for left in sorted((root / "leftImg8bit" / split).glob("*/*_leftImg8bit.png")):
            city, stem = left.parent.name, left.name[: -len("_leftImg8bit.png")]
            key = sanitize(stem)
            files = [("left", _path("left", split, city, stem))]
            for kind in ("right", "disparity", "camera"):
                rel = _path(kind, split, city, stem)
                if (root / rel).exists():
                    files.append((kind, rel))
            roles = dict(files)
            if "camera" not in roles:
                found.rejects.append([key, files[0][1], "missing_file",
                                      f"{_path('camera', split, city, stem)}: camera JSON is missing"])
                continue
            if "disparity" not in roles:
                found.rejects.append([key, files[0][1], "missing_file",
                                      f"{_path('disparity', split, city, stem)}: disparity map is missing"])
                continue
            parts = stem.split("_")
            sequence = "_".join(parts[:2]) if len(parts) >= 3 else stem
            found.items.append(Item(key, f"{city}/{sequence}", city, sequence, parts[-1], tuple(files), split=split))
    return found


def parse_camera(path: Path, rel: str) -> dict:
    """Camera JSON -> flat {field: float}; raises RejectError naming the file and the field."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise RejectError("camera_unreadable", f"{rel}: not a readable camera JSON ({err})") from err
    values = {}
    for section, names in CAMERA_FIELDS.items():
        block = data.get(section) if isinstance(data, dict) else None
        if not isinstance(block, dict):
            raise RejectError("camera_missing_field", f"{rel}: section '{section}' is missing")
        for name in names + (("dx",) if section == "intrinsic" else ()):
            if name not in block:
                if name == "dx":
                    continue
                raise RejectError("camera_missing_field", f"{rel}: field '{section}.{name}' is missing")
            value = block[name]
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise RejectError("camera_non_numeric", f"{rel}: field '{section}.{name}' is not a finite number: "
                                                        f"{value!r}")
            values[name] = float(value)
    values.setdefault("dx", 0.0)
    if values["fx"] <= 0 or values["fy"] <= 0 or values["baseline"] <= 0:
        raise RejectError("camera_non_numeric", f"{rel}: fx, fy and baseline must be positive")
    return values


def _read(root: Path, rel: str) -> bytes:
    try:
        return (root / rel).read_bytes()
    except OSError as err:
        raise RejectError("missing_file", f"{rel}: cannot read ({err.strerror})") from err


def load_disparity(data: bytes, rel: str, shape: tuple[int, int]) -> np.ndarray:
    """16-bit Cityscapes disparity PNG -> float32 (H,W), NaN invalid; raises RejectError naming the file."""
    values = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if values is None:
        raise RejectError("corrupt_image", f"{rel}: not a decodable disparity image")
    if values.dtype != np.uint16:
        raise RejectError("disparity_not_16bit", f"{rel}: disparity is {values.dtype}, expected 16-bit "
                                                 "(d = (p - 1) / 256)")
    if values.ndim != 2:
        raise RejectError("disparity_not_16bit", f"{rel}: disparity has {values.shape[2]} channels, expected 1")
    if values.shape != shape:
        raise RejectError("size_mismatch", f"{rel}: disparity is {values.shape[1]}x{values.shape[0]}, the image is "
                                           f"{shape[1]}x{shape[0]}")
    disparity = schema.decode_disparity(values)
    if not np.isfinite(disparity).any():
        raise RejectError("disparity_empty", f"{rel}: the disparity map has no valid pixel")
    return disparity


def load(root: Path, item: Item) -> dict:
    """Read one input: left (and right) BGR uint8, raw disparity d_map (NaN invalid), camera values."""
    raw = parse_camera(root / item.file("camera"), item.file("camera"))
    left = decode_image(_read(root, item.file("left")), item.file("left"))
    right = None
    if item.file("right"):
        right = decode_image(_read(root, item.file("right")), item.file("right"))
        if right.shape != left.shape:
            raise RejectError("size_mismatch", f"{item.file('right')}: right image is {right.shape[1]}x"
                                               f"{right.shape[0]}, left {item.file('left')} is {left.shape[1]}x"
                                               f"{left.shape[0]}")
    disparity = load_disparity(_read(root, item.file("disparity")), item.file("disparity"), left.shape[:2])
    sources = {k: item.file(k) for k in ("left", "right", "disparity", "camera") if item.file(k)}
    return {"left": left, "right": right, "disparity": disparity, "raw": raw, "sources": sources}


def prepare(root: Path, item: Item, config: dict) -> dict:
    """Read one input, fit it to the stored size, warp a right view when there is none, choose reference pixels."""
    loaded = load(root, item)
    height0, width0 = loaded["left"].shape[:2]
    fit = fit_geometry(width0, height0, config["size"], config["keep_aspect"])
    members = {}
    if loaded["right"] is not None:
        right, right_source = loaded["right"], "captured"
    else:
        right, valid = warp_left_to_right(loaded["left"], loaded["disparity"])
        right_source = "warped"
        valid_small = fit_image(valid.astype(np.uint8) * 255, fit, fill=0)
        members["right_valid.png"] = encode_png(np.where(valid_small >= 128, 255, 0).astype(np.uint8),
                                                config["png_compression"])
    dx = loaded["raw"]["dx"]
    disparity = fit_disparity(loaded["disparity"] + np.float32(dx) if dx else loaded["disparity"], fit)
    if not np.isfinite(disparity).any():
        raise RejectError("disparity_empty", f"{item.file('disparity')}: no valid disparity after the resize")
    try:
        uv, d = disparity_reference_pixels(config["ref_pixels"], disparity, config["disparity_window"])
    except RejectError as err:
        raise RejectError(err.kind, f"{item.file('disparity')}: {err.reason}") from err
    members[schema.DISP] = cv2.imencode(".png", schema.encode_disparity(disparity),
                                       [cv2.IMWRITE_PNG_COMPRESSION, config["png_compression"]])[1].tobytes()
    valid_pixels = int(np.isfinite(disparity).sum())
    return {"item": item, "sources": loaded["sources"], "raw": loaded["raw"],
            "left": fit_image(loaded["left"], fit), "right": fit_image(right, fit),
            "left_bytes": None, "right_bytes": None, "size0": (width0, height0), "scale": (fit.sx, fit.sy),
            "offset": (fit.ox, fit.oy), "fit": fit, "uv": uv, "depth": np.full(len(d), np.nan), "disparity": d,
            "d_source": "disparity_map", "members": members,
            "calib": {"right_source": right_source, "disparity_valid_pixels": valid_pixels,
                      "disparity_note": "disp.png holds d = d_map + dx = fx b / depth at the stored size"},
            "row": {"right_source": right_source, "disparity_valid_pixels": valid_pixels}}


def cameras(prepared: list[dict], config: dict, layout: str) -> dict:
    return camera_parameters([p["raw"] for p in prepared], [p["fit"] for p in prepared])


def camera_parameters(raws: list[dict], fits: list[Fit]) -> dict[str, np.ndarray]:
    """The nine camera parameters (all but d) from Cityscapes-style calibration, at the stored resolution.

    Daimler: W is the vehicle frame, (x, y, z, pitch) the left camera's pose, b the rig's baseline.
    """
    col = lambda name: camera.as_float64([r[name] for r in raws])
    K0 = camera.intrinsics_matrix(col("fx"), col("fy"), col("u0"), col("v0"))
    sx, sy, ox, oy = camera.as_float64([[f.sx, f.sy, f.ox, f.oy] for f in fits]).T
    K = camera.rescale_intrinsics(K0, sx, sy, ox, oy)
    fx, fy, px, py = camera.matrix_to_intrinsics(K)
    out = {"fx": fx, "fy": fy, "px": px, "py": py, "b": col("baseline"), "tx": col("x"), "ty": col("y"),
           "tz": col("z"), "pitch": col("pitch")}
    return {k: v.numpy() for k, v in out.items()}
