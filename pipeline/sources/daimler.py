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
import os
from pathlib import Path

import cv2
import numpy as np

from model import camera
from pipeline.decode import RejectError, encode_png
from pipeline.shards import schema
from pipeline.sources import (Discovery, Item, check_interval_setting, check_range, file_problem, focal_range,
                              folder_problem, printable, read_file, read_image, sanitize)
from pipeline.transforms import (Fit, disparity_reference_pixels, fit_disparity, fit_geometry,
                                 fit_image, warp_left_to_right)

# Settings of the Daimler reader; one comment per key.
DEFAULTS = {
    "splits": [],              # raw split folders to read (leftImg8bit/<split>); empty: every one present
    "keep_aspect": False,      # pad to the stored square instead of stretching each axis (the paper stretches)
    "disparity_window": 5,     # px at the stored size: d at a reference pixel is the median of this window
    # Plausible camera JSON values: outside them the input is a reject (camera_out_of_range), not a label. Also
    # checked, not settings: |pitch| < pi/2, the principal point (u0, v0) inside the image, |dx| < the width.
    "fov_range_deg": [10.0, 170.0],   # FoV that fx gives over the width and fy over the height, deg (inside the
                                      # open (0, 180)); Cityscapes: about 49 x 25 deg
    "baseline_range_m": [0.01, 5.0],  # the rig's baseline, m; Cityscapes: 0.21 m
    "max_position_m": 10.0,           # largest |x|, |y|, |z| of the camera in the vehicle frame, m: it is on the car
    "max_yaw_roll": 0.05,             # largest |yaw|, |roll|, rad: the labels have pitch only (a larger yaw or roll
                                      # would make them describe another camera); Cityscapes rigs: |yaw| ~ 0.01
}
CHOICES: dict = {}
LIMITS = {"disparity_window": "[1, 101]", "fov_range_deg": "(0, 180)", "baseline_range_m": "(0, inf)",
          "max_position_m": "[0, inf)", "max_yaw_roll": "[0, 1.5707963267948966)"}   # yaw, roll below pi / 2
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
        for left in _left_images(root, split, found):
            city, stem = left.parent.name, left.name[: -len("_leftImg8bit.png")]
            key = sanitize(stem)
            files = [("left", _path("left", split, city, stem))]
            for kind in ("right", "disparity", "camera"):
                rel = _path(kind, split, city, stem)
                if os.path.lexists(root / rel):   # a dangling link is a broken file (rejected when read), not none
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


def _left_images(root: Path, split: str, found: Discovery) -> list[Path]:
    """leftImg8bit/<split>/<city>/*_leftImg8bit.png, sorted; a city folder or an image that cannot be read (a link
    loop, a dangling link, a name that is not UTF-8) is a reject with its reason, never silently skipped."""
    lefts = []
    for city in sorted(p for p in (root / "leftImg8bit" / split).iterdir() if not p.name.startswith(".")):
        rel = f"leftImg8bit/{split}/{city.name}"
        problem = folder_problem(city, rel)
        if problem is None and city.is_dir():
            for left in sorted(city.glob("*_leftImg8bit.png")):
                problem = file_problem(left, f"{rel}/{left.name}")
                if problem is None:
                    lefts.append(left)
                else:
                    key = sanitize(printable(left.name[: -len("_leftImg8bit.png")]))
                    found.rejects.append([key, printable(f"{rel}/{left.name}"), problem.kind, problem.reason])
        elif problem is not None:
            found.rejects.append(["", printable(rel), problem.kind, problem.reason])
    return lefts


def parse_camera(source: Path | bytes, rel: str) -> dict:
    """Camera JSON (its path or its bytes) -> flat {field: float}; raises RejectError naming the file and the field.
    The values' ranges need the image size: check_camera."""
    try:
        data = json.loads((source.read_bytes() if isinstance(source, Path) else source).decode("utf-8"))
    except (OSError, ValueError, RecursionError) as err:   # ValueError: not UTF-8, not JSON
        raise RejectError("camera_unreadable", f"{rel}: not a readable camera JSON ({type(err).__name__}: "
                                               f"{str(err)[:200]})") from err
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
            values[name] = _finite(block[name], rel, f"{section}.{name}")
    values.setdefault("dx", 0.0)
    return values


def _finite(value, rel: str, name: str) -> float:
    try:
        number = float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else math.nan
    except OverflowError:   # an integer beyond the float range
        number = math.nan
    if not math.isfinite(number):
        raise RejectError("camera_non_numeric", f"{rel}: field '{name}' is not a finite number: {str(value)[:40]}")
    return number


def check_camera(values: dict, rel: str, width: int, height: int, config: dict) -> None:
    """The plausible ranges of a camera JSON's values (DEFAULTS) for an image of width x height; raises RejectError
    naming the file and the field."""
    kind, fov = "camera_out_of_range", config["fov_range_deg"]
    check_range(kind, rel, "intrinsic.fx", values["fx"], *focal_range(width, fov), "px", "fov_range_deg")
    check_range(kind, rel, "intrinsic.fy", values["fy"], *focal_range(height, fov), "px", "fov_range_deg")
    check_range(kind, rel, "intrinsic.u0", values["u0"], 0.0, width - 1.0, "px")
    check_range(kind, rel, "intrinsic.v0", values["v0"], 0.0, height - 1.0, "px")
    check_range(kind, rel, "intrinsic.dx", values["dx"], -(width - 1.0), width - 1.0, "px")
    check_range(kind, rel, "extrinsic.baseline", values["baseline"], *config["baseline_range_m"], "m",
                "baseline_range_m")
    for name in ("x", "y", "z"):
        check_range(kind, rel, f"extrinsic.{name}", values[name], -config["max_position_m"], config["max_position_m"],
                    "m", "max_position_m")
    if not abs(values["pitch"]) < math.pi / 2:
        raise RejectError(kind, f"{rel}: field 'extrinsic.pitch' = {values['pitch']:g} rad: |pitch| must be below "
                                "pi/2")
    for name in ("yaw", "roll"):
        if abs(values[name]) > config["max_yaw_roll"]:
            raise RejectError("camera_unsupported", f"{rel}: field 'extrinsic.{name}' = {values[name]:g} rad: the "
                                                    f"labels have pitch only, so |{name}| must be at most "
                                                    f"{config['max_yaw_roll']:g} rad (setting max_yaw_roll)")


def check_config(config: dict) -> None:
    check_interval_setting(config, "fov_range_deg", 0.0, 180.0)
    check_interval_setting(config, "baseline_range_m", 0.0, math.inf)


def load_disparity(data: bytes, rel: str, shape: tuple[int, int]) -> np.ndarray:
    """16-bit Cityscapes disparity PNG -> float32 (H,W), NaN invalid; raises RejectError naming the file."""
    try:
        values = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    except cv2.error:   # OpenCV raises on some malformed headers rather than returning None
        values = None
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


def load(root: Path, item: Item, config: dict) -> dict:
    """Read one input: left (and right) BGR uint8, raw disparity d_map (NaN invalid), camera values."""
    raw = parse_camera(read_file(root, item.file("camera")), item.file("camera"))
    left = read_image(root, item.file("left"))[1]
    check_camera(raw, item.file("camera"), left.shape[1], left.shape[0], config)
    right = None
    if item.file("right"):
        right = read_image(root, item.file("right"))[1]
        if right.shape != left.shape:
            raise RejectError("size_mismatch", f"{item.file('right')}: right image is {right.shape[1]}x"
                                               f"{right.shape[0]}, left {item.file('left')} is {left.shape[1]}x"
                                               f"{left.shape[0]}")
    disparity = load_disparity(read_file(root, item.file("disparity")), item.file("disparity"), left.shape[:2])
    sources = {k: item.file(k) for k in ("left", "right", "disparity", "camera") if item.file(k)}
    return {"left": left, "right": right, "disparity": disparity, "raw": raw, "sources": sources}


def prepare(root: Path, item: Item, config: dict) -> dict:
    """Read one input, fit it to the stored size, warp a right view when there is none, choose reference pixels."""
    loaded = load(root, item, config)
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
    d_file = item.file("disparity") + (f" (+ intrinsic.dx of {item.file('camera')})" if dx else "")
    return {"item": item, "sources": loaded["sources"], "raw": loaded["raw"], "d_file": d_file,
            "label_file": item.file("camera"), "left": fit_image(loaded["left"], fit), "right": fit_image(right, fit),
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
