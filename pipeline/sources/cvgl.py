"""Readers of the two CVGL raw layouts (docs/raw-layouts.md).

Episode layout: <root>/<town>/episode_<n>/params.txt, LeftRGB_<frame>.png, RightRGB_<frame>.png
(and, from our renderer, LeftDepth_/RightDepth_<frame>.npy).
Array release: <root>/left_img.npy, right_img.npy (N,150,150,3) and one array per label, read with mmap.

discover() lists the inputs (cheap: no image is decoded) and the inputs it
rejects outright; load() reads one input in full, in a worker.
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

import cv2
import numpy as np
import torch

from model import camera
from pipeline.decode import RejectError
from pipeline.shards import schema
from pipeline.sources import (Discovery, Item, check_interval_setting, check_range, file_problem, focal_range,
                              folder_problem, printable, read_image, sanitize)
from pipeline.transforms import (Fit, dense_disparity, fit_geometry, fit_image,
                                 rectified_block_matching_depth, reference_pixels, resolve_d_source)

# Settings of the CVGL reader; one comment per key.
DEFAULTS = {
    "units": "m",                  # params.txt positions: m (CARLA 0.9, updated CVGL) or cm (CARLA 0.8)
    "npy_convention": "carla",     # array release extrinsics: carla (y right, pitch deg nose-up) or world
    "d_source": "auto",            # auto: depth when present, released in the .npy release, else sgbm
    # Plausible label ranges: an input outside them is a reject (params_out_of_range, array_out_of_range), not
    # a label. Not a setting either: the right camera lies right of the left one (CARLA's y >= 0), as calibrate
    # imposes for the order LEFT RIGHT; a rig described from its other camera has the images swapped.
    "fov_range_deg": [10.0, 170.0],   # horizontal FoV, deg (inside the open (0, 180)); CVGL's rigs: 50-110
                                      # deg. The array release's fx, fy must give a FoV in this range over its
                                      # width, height
    "baseline_range_m": [0.01, 5.0],  # b = |(x, y, z)| of params.txt (after --units) or the release's baseline, m;
                                      # CVGL's rigs: 0.2-1.2 m
    "max_yaw_roll_deg": 0.0,          # largest |yaw|, |roll| of params.txt, deg: the labels have pitch only, so
                                      # any yaw or roll would make them describe another camera
    "max_pitch_deg": 60.0,            # largest |pitch| (the relative pitch), deg: CVGL's rigs within 30; at 60 the
                                      # two views of a street share little, near 90 the right camera looks at
                                      # the sky or the road (a sign or unit slip, not a rig)
}
CHOICES = {"units": ("m", "cm"), "npy_convention": ("carla", "world"), "d_source": ("auto", "depth", "sgbm", "released")}
LIMITS = {**CHOICES, "fov_range_deg": "(0, 180)", "baseline_range_m": "(0, inf)",
          "max_yaw_roll_deg": "[0, 90)", "max_pitch_deg": "(0, 90)"}
EXTRINSICS = ("W is the left camera's FLU frame (x forward, y left, z up); (tx, ty, tz, pitch) is the right camera's "
              "pose relative to the left; b = |t|; labels, reference pixels and proxies describe the right camera")
LABELLED_CAMERA = "right"
PARAM_FIELDS = ("fov", "x", "y", "z", "pitch", "yaw", "roll")
NPY_IMAGES = ("left_img", "right_img")
NPY_LABELS = ("fx", "fy", "U0", "V0", "baseline", "disparity", "x", "y", "z", "pitch", "xworld", "yworld", "zworld")
DISPARITY_NOTES = {  # calib.json's word on disp.png, by its source
    "depth": "disp.png holds d = fx b / depth of the right camera's pixels at the stored size, depth along its "
             "optical axis from RightDepth_ (renderer); sky is invalid (0), and so are depth edges when resized",
    "sgbm": "disp.png holds d = fx b / depth of the right camera's pixels at the stored size, depth along its "
            "original optical axis from StereoSGBM on the pair rectified with the ground-truth calibration; "
            "unmatched pixels are invalid (0)",
}
UNIT_SCALE = {"m": 1.0, "cm": 0.01}  # params.txt positions: metres (CARLA 0.9) or centimetres (CARLA 0.8)
_FRAME = re.compile(r"^(Left|Right)RGB_(.*)\.png$")   # the frame may be empty: LeftRGB_.png is frame ""
_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_FIELD = re.compile(rf"(?<![A-Za-z_])({'|'.join(PARAM_FIELDS)})\s*[:=]\s*(\S*)")


def detect_layout(root: Path) -> str:
    if not root.exists():
        raise FileNotFoundError(f"{root}: the raw root does not exist")
    if not root.is_dir():
        raise NotADirectoryError(f"{root}: the raw root is not a folder")
    if (root / "left_img.npy").exists():
        return "npy"
    if any(root.glob("*/episode_*")):
        return "episodes"
    raise ValueError(f"{root}: unknown layout: neither <town>/episode_<n>/ folders nor left_img.npy "
                     "(see docs/raw-layouts.md)")


def parse_params(source: Path | bytes, rel: str | None = None, config: dict | None = None) -> dict:
    """params.txt (its path or its bytes) -> {field: float}, range-checked (check_params); raises RejectError
    naming the file and the field. A '#' starts a comment; a field given twice is ambiguous, so rejected."""
    rel = rel or str(source)
    if isinstance(source, Path):
        problem = file_problem(source, rel)
        if problem is not None:
            raise problem
        try:
            source = source.read_bytes()
        except OSError as err:
            raise RejectError("missing_file", f"{rel}: cannot read params.txt ({err.strerror})") from err
    try:
        text = source.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise RejectError("params_unreadable", f"{rel}: not UTF-8 text (byte {err.start}: "
                                               f"{source[err.start:err.start + 1]!r})") from err
    found: dict[str, list] = {}
    for number, line in enumerate(text.splitlines(), 1):
        for m in _FIELD.finditer(line.split("#", 1)[0]):
            found.setdefault(m.group(1), []).append((number, m.group(2).rstrip(",;")))
    values = {}
    for name in PARAM_FIELDS:
        hits = found.get(name, [])
        if not hits:
            raise RejectError("params_missing_field", f"{rel}: field '{name}' is missing")
        if len(hits) > 1:
            raise RejectError("params_duplicate_field", f"{rel}: field '{name}' is given {len(hits)} times (lines "
                                                        f"{', '.join(str(n) for n, _ in hits)}): ambiguous")
        raw = hits[0][1]
        if not re.fullmatch(_NUMBER, raw) or not math.isfinite(float(raw)):
            raise RejectError("params_non_numeric", f"{rel}: field '{name}' is not a finite number: {raw!r}")
        values[name] = float(raw)
    check_params(values, rel, config or DEFAULTS)
    return values


def check_params(values: dict, rel: str, config: dict) -> None:
    """The plausible ranges of params.txt's values (DEFAULTS); raises RejectError naming the file and the field."""
    check_range("params_out_of_range", rel, "fov", values["fov"], *config["fov_range_deg"], "deg", "fov_range_deg")
    if not abs(values["pitch"]) <= config["max_pitch_deg"]:
        raise RejectError("params_out_of_range", f"{rel}: field 'pitch' = {values['pitch']:g} deg: |pitch| must be "
                                                 f"at most {config['max_pitch_deg']:g} deg (setting max_pitch_deg)")
    if values["y"] < 0:
        raise RejectError("params_out_of_range", f"{rel}: field 'y' = {values['y']:g}: the right camera lies left of "
                                                 "the left one (CARLA's y points right): the images are swapped or "
                                                 "the rig is described from its other camera")
    for name in ("yaw", "roll"):
        if abs(values[name]) > config["max_yaw_roll_deg"]:
            raise RejectError("params_unsupported", f"{rel}: field '{name}' = {values[name]:g} deg: the labels have "
                                                    f"pitch only, so |{name}| must be at most "
                                                    f"{config['max_yaw_roll_deg']:g} deg (setting max_yaw_roll_deg)")
    b = math.hypot(values["x"], values["y"], values["z"]) * UNIT_SCALE[config["units"]]
    check_range("params_out_of_range", rel, "b = |(x, y, z)|", b, *config["baseline_range_m"], "m",
                "baseline_range_m")


def check_config(config: dict) -> None:
    check_interval_setting(config, "fov_range_deg", 0.0, 180.0)
    check_interval_setting(config, "baseline_range_m", 0.0, math.inf)


def _is_number(text: str) -> bool:
    return text.isascii() and text.isdigit()


def _frame_key(frame: str) -> tuple:
    return (0, int(frame), "") if _is_number(frame) else (1, 0, frame)


def _listdir(path: Path, rel: str, found: Discovery) -> list[Path]:
    try:
        return sorted(p for p in path.iterdir() if not p.name.startswith("."))
    except OSError as err:
        found.rejects.append(("", printable(rel), "missing_file", f"{printable(rel)}: cannot list ({err.strerror})"))
        return []


def episode_folders(root: Path, found: Discovery) -> list[Path]:
    """The <town>/episode_<n>/ folders, sorted. A town or episode that cannot be walked (a link loop, a dangling
    link, a name that is not UTF-8) is a reject with its reason, never silently skipped."""
    folders = []
    for town in _listdir(root, ".", found):
        if not _walkable(town, town.name, found):
            continue
        for ep in _listdir(town, town.name, found):
            if ep.name.startswith("episode_") and _walkable(ep, f"{town.name}/{ep.name}", found):
                folders.append(ep)
    return folders


def _walkable(path: Path, rel: str, found: Discovery) -> bool:
    """True for a folder to walk; False (and a reject when it is broken) otherwise."""
    problem = folder_problem(path, rel)
    if problem is None and not path.is_dir():
        return False
    if problem is not None:
        found.rejects.append(("", printable(rel), problem.kind, problem.reason))
    return problem is None


def _frames(ep_dir: Path, rel: Path, found: Discovery) -> tuple[dict, dict]:
    """{frame: file name} of the LeftRGB_ and of the RightRGB_ PNGs; a name that is not UTF-8 is a reject."""
    sides: dict = {"Left": {}, "Right": {}}
    for p in _listdir(ep_dir, str(rel), found):
        m = _FRAME.match(p.name)
        if m is None:
            continue
        if printable(p.name) != p.name:
            source = printable(str(rel / p.name))
            found.rejects.append((_key(ep_dir, printable(m.group(2))), source, "bad_file_name",
                                  f"{source}: the file name is not UTF-8"))
            continue
        sides[m.group(1)][m.group(2)] = p.name
    return sides["Left"], sides["Right"]


def _key(ep_dir: Path, frame: str) -> str:
    town, episode = sanitize(printable(ep_dir.parent.name)), ep_dir.name
    ep_num = episode[len("episode_"):]
    ep_part = f"ep{int(ep_num):04d}" if _is_number(ep_num) else sanitize(episode)
    return f"{town}-{ep_part}-f{int(frame):05d}" if _is_number(frame) else f"{town}-{ep_part}-f{sanitize(frame)}"


def discover_episodes(root: Path, config: dict | None = None) -> Discovery:
    found = Discovery("episodes", [])
    for ep_dir in episode_folders(root, found):
        town, episode = ep_dir.parent.name, ep_dir.name
        rel = ep_dir.relative_to(root)
        lefts, rights = _frames(ep_dir, rel, found)
        frames = sorted(set(lefts) | set(rights), key=_frame_key)
        keys = {f: _key(ep_dir, f) for f in frames}
        if not frames:
            found.rejects.append(("", str(rel), "empty_episode", f"{rel}: episode has no LeftRGB_/RightRGB_ frames"))
            continue
        try:
            params = parse_params(ep_dir / "params.txt", str(rel / "params.txt"), config)
        except RejectError as err:
            found.rejects += [(keys[f], str(rel / lefts.get(f, rights.get(f, ""))), err.kind, err.reason)
                              for f in frames]
            continue
        for f in frames:
            try:
                files = _frame_files(root, rel, f, lefts, rights)
            except RejectError as err:
                found.rejects.append((keys[f], str(rel / lefts.get(f, rights.get(f, ""))), err.kind, err.reason))
                continue
            found.items.append(Item(keys[f], f"{town}/{episode}", town, episode, f, files, tuple(params.items())))
    return found


def _frame_files(root: Path, rel: Path, f: str, lefts: dict, rights: dict) -> tuple:
    """((role, relative path), ...) of one frame; raises RejectError for a missing partner or an unreadable file."""
    if f not in lefts or f not in rights:
        missing = "LeftRGB" if f not in lefts else "RightRGB"
        have = rights.get(f) or lefts.get(f)
        raise RejectError("missing_file", f"{rel / have}: no matching {missing}_{f}.png")
    files = [("left", str(rel / lefts[f])), ("right", str(rel / rights[f])), ("params", str(rel / "params.txt"))]
    for side in ("Left", "Right"):
        depth = rel / f"{side}Depth_{f}.npy"
        if os.path.lexists(root / depth):      # a dangling link is a broken depth file, not a frame without depth
            files.append((f"depth_{side.lower()}", str(depth)))
    for role, path in files:
        problem = file_problem(root / path, path) if role != "params" else None   # params.txt: read already
        if problem is not None:
            raise problem
    return tuple(files)


def discover_npy(root: Path, config: dict | None = None) -> Discovery:
    found = Discovery("npy", [])
    lengths, arrays = {}, {}
    for name in NPY_IMAGES + NPY_LABELS:
        path = root / f"{name}.npy"
        if not path.exists():
            raise FileNotFoundError(f"{path}: array '{name}' of the CVGL array release is missing")
        try:
            arrays[name] = np.load(path, mmap_mode="r")
            lengths[name] = arrays[name].shape[0]
        except Exception as err:  # a corrupt header: the whole release is unreadable, so a whole-run error
            raise ValueError(f"{path}: not a readable .npy array ({type(err).__name__}: {err})") from err
    n_min, n_max = min(lengths.values()), max(lengths.values())
    groups: dict[tuple, int] = {}
    problems = npy_row_problems(arrays, n_min, config or DEFAULTS)
    for i in range(n_max):
        key = f"npy-{i:07d}"
        if i >= n_min:
            short = sorted(name for name, n in lengths.items() if n <= i)
            found.rejects.append((key, f"{root.name}/[{i}]", "array_length",
                                  f"{root}: row {i} is missing from {', '.join(s + '.npy' for s in short)} "
                                  f"(arrays of different lengths: {min(lengths.values())}..{n_max} rows)"))
            continue
        if i in problems:
            found.rejects.append((key, f"{root.name}/[{i}]", problems[i].kind, problems[i].reason))
            continue
        # the release has no episode ids; a rig (same calibration) is an episode
        rig = tuple(round(float(arrays[n][i]), 5) for n in ("fx", "fy", "baseline", "x", "y", "z", "pitch"))
        group = groups.setdefault(rig, len(groups))
        found.items.append(Item(key, f"rig{group:05d}", "", f"rig{group:05d}", str(i), index=i))
    return found


def npy_row_problems(arrays: dict, n: int, config: dict) -> dict[int, RejectError]:
    """The rows (< n) of the array release whose labels are not finite or leave their plausible ranges
    (DEFAULTS), each with a RejectError naming the array, the row and the field (the first problem of the row)."""
    images = arrays["left_img"]
    if images.ndim != 4 or min(images.shape[1:3]) < 1:
        raise ValueError(f"left_img.npy: expected (N, H, W, 3) images, got {images.shape}")
    height, width = images.shape[1:3]
    carla = config["npy_convention"] == "carla"
    fov = config["fov_range_deg"]
    pitch_limit = config["max_pitch_deg"] if carla else math.radians(config["max_pitch_deg"])
    checks = [("fx", *focal_range(width, fov), "px", "fov_range_deg"),
              ("fy", *focal_range(height, fov), "px", "fov_range_deg"),
              ("U0", 0.0, width - 1.0, "px", ""), ("V0", 0.0, height - 1.0, "px", ""),
              ("baseline", *config["baseline_range_m"], "m", "baseline_range_m")]
    columns = {name: np.asarray(arrays[name][:n], np.float64) for name in NPY_LABELS}
    problems: dict[int, RejectError] = {}
    for name, v in columns.items():
        for i in np.flatnonzero(~np.isfinite(v)).tolist():
            problems.setdefault(i, RejectError("array_non_numeric", f"{name}.npy[{i}]: field '{name}' is not a "
                                                                    f"finite number: {v[i]}"))
    for name, low, high, unit, setting in checks:
        v = columns[name]
        for i in np.flatnonzero(~((v >= low) & (v <= high))).tolist():
            try:
                check_range("array_out_of_range", f"{name}.npy[{i}]", name, float(v[i]), low, high, unit, setting)
            except RejectError as err:
                problems.setdefault(i, err)
    unit = "deg" if config["npy_convention"] == "carla" else "rad"
    for i in np.flatnonzero(~(np.abs(columns["pitch"]) <= pitch_limit)).tolist():
        problems.setdefault(i, RejectError("array_out_of_range", f"pitch.npy[{i}]: field 'pitch' = "
                                                                 f"{columns['pitch'][i]:g} {unit}: |pitch| must be "
                                                                 f"at most {pitch_limit:g} {unit} (setting "
                                                                 "max_pitch_deg)"))
    left_side = columns["y"] < 0 if carla else columns["y"] > 0   # carla: y right; world: the left camera's FLU
    for i in np.flatnonzero(left_side).tolist():
        problems.setdefault(i, RejectError("array_out_of_range", f"y.npy[{i}]: field 'y' = {columns['y'][i]:g}: the "
                                                                 "right camera lies left of the left one: the images "
                                                                 "are swapped or the rig is described from its other "
                                                                 "camera"))
    return problems


def discover(root: Path, config: dict | None = None) -> Discovery:
    layout = detect_layout(root)
    return discover_episodes(root, config) if layout == "episodes" else discover_npy(root, config)


def _load_depth(root: Path, rel: str | None, shape: tuple) -> np.ndarray | None:
    if rel is None:
        return None
    problem = file_problem(root / rel, rel)
    if problem is not None:
        raise problem
    try:
        depth = np.load(root / rel)
    except Exception as err:  # numpy raises OSError, ValueError, EOFError, ... for a damaged file
        raise RejectError("corrupt_depth", f"{rel}: unreadable depth array ({type(err).__name__}: {err})") from err
    if not isinstance(depth, np.ndarray) or depth.dtype.kind not in "fiu":   # an .npz, complex or object values
        raise RejectError("corrupt_depth", f"{rel}: depth must be a real-valued array, got "
                                           f"{getattr(depth, 'dtype', type(depth).__name__)}")
    if depth.shape != shape:
        raise RejectError("size_mismatch", f"{rel}: depth is {depth.shape}, image is {shape}")
    return depth.astype(np.float64)


_NPY_CACHE: dict = {}


def _npy(root: Path, name: str) -> np.ndarray:
    key = (str(root), name)
    if key not in _NPY_CACHE:
        _NPY_CACHE[key] = np.load(root / f"{name}.npy", mmap_mode="r")
    return _NPY_CACHE[key]


def load(root: Path, item: Item) -> dict:
    """Read one input: left/right BGR uint8, their source bytes, right-camera depth (or None), raw values."""
    if item.index >= 0:
        left = np.ascontiguousarray(_npy(root, "left_img")[item.index][..., ::-1])
        right = np.ascontiguousarray(_npy(root, "right_img")[item.index][..., ::-1])
        if left.dtype != np.uint8 or left.ndim != 3:
            raise RejectError("corrupt_image", f"left_img.npy[{item.index}]: expected uint8 (H,W,3), got "
                                               f"{left.dtype} {left.shape}")
        raw = {name: float(_npy(root, name)[item.index]) for name in NPY_LABELS}
        out = {"left": left, "right": right, "left_bytes": None, "right_bytes": None, "depth_right": None,
               "raw": raw, "sources": {"left": f"left_img.npy[{item.index}]", "right": f"right_img.npy[{item.index}]"}}
    else:
        left_bytes, left = read_image(root, item.file("left"))
        right_bytes, right = read_image(root, item.file("right"))
        _check_same_size(left, right, item.file("left"), item.file("right"))
        depth_file = item.file("depth_right") or str(Path(item.file("left")).parent / f"RightDepth_{item.frame}.npy")
        out = {"left": left, "right": right, "left_bytes": left_bytes, "right_bytes": right_bytes,
               "depth_right": _load_depth(root, item.file("depth_right"), right.shape[:2]), "depth_file": depth_file,
               "raw": dict(item.params), "sources": {"left": item.file("left"), "right": item.file("right"),
                                                     "params": item.file("params")}}
    _check_same_size(out["left"], out["right"], out["sources"]["left"], out["sources"]["right"])
    return out


def _check_same_size(left: np.ndarray, right: np.ndarray, left_name: str, right_name: str) -> None:
    if left.shape != right.shape:
        raise RejectError("size_mismatch", f"{right_name}: right image is {right.shape[1]}x{right.shape[0]}, "
                                           f"left {left_name} is {left.shape[1]}x{left.shape[0]}")


def raw_convention(config: dict, layout: str) -> str:
    return (f"CARLA (y right, pitch deg nose-up, positions in {config['units']})" if layout == "episodes"
            else f"array release ({config['npy_convention']})")


def _raw_rig(loaded: dict, item: Item, config: dict) -> dict:
    """The right camera's nine parameters at the raw image size (camera_parameters without the resize)."""
    height0, width0 = loaded["left"].shape[:2]
    cams = camera_parameters([loaded["raw"]], "npy" if item.index >= 0 else "episodes", UNIT_SCALE[config["units"]],
                             config["npy_convention"], np.array([[width0, height0]], np.float64), np.ones((1, 2)))
    return {k: float(v[0]) for k, v in cams.items()}


def dense_map(loaded: dict, item: Item, config: dict, fit: Fit, source: str) -> np.ndarray:
    """The stored disparity map (NaN invalid) of the labelled (right) camera, d = fx b / depth along its axis:
    from the renderer's depth (source "depth") or block matching on the rectified pair ("sgbm")."""
    rig = _raw_rig(loaded, item, config)
    if source == "depth":
        depth = loaded["depth_right"]
    else:
        K = camera.intrinsics_matrix(*(camera.as_float64([rig[n]]) for n in ("fx", "fy", "px", "py")))[0].numpy()
        depth = rectified_block_matching_depth(loaded["left"], loaded["right"], K, rig["pitch"],
                                               np.array([rig["tx"], rig["ty"], rig["tz"]]))
    # block matching's map is a smoothed estimate already: its edges are as soft as its matching window
    return dense_disparity(depth, rig["fx"], rig["b"], fit, edges=source == "depth")


def prepare(root: Path, item: Item, config: dict) -> dict:
    """Read one input, resize it to the stored size, make its disparity map and choose its reference pixels.
    Raises RejectError."""
    loaded = load(root, item)
    height0, width0 = loaded["left"].shape[:2]
    size = config["size"]
    fit = fit_geometry(width0, height0, size)
    left, right = fit_image(loaded["left"], fit), fit_image(loaded["right"], fit)
    d_source = resolve_d_source(config["d_source"], loaded)
    map_source = "depth" if d_source == "depth" else "sgbm"   # the .npy release's d stays the released value
    disparity = dense_map(loaded, item, config, fit, map_source)
    uv, depth, d = reference_pixels(config["ref_pixels"], loaded, (size, size), fit.sx, fit.sy, d_source, disparity)
    valid_pixels = int(np.isfinite(disparity).sum())
    passthrough = (width0, height0) == (size, size)
    members = {schema.DISP: cv2.imencode(".png", schema.encode_disparity(disparity),
                                        [cv2.IMWRITE_PNG_COMPRESSION, config["png_compression"]])[1].tobytes()}
    d_file = {"depth": loaded.get("depth_file"), "sgbm": loaded["sources"]["right"],
              "released": f"disparity.npy[{item.index}]"}[d_source]
    return {"item": item, "sources": loaded["sources"], "raw": loaded["raw"], "left": left, "right": right,
            "d_file": d_file, "label_file": item.file("params") or f"*.npy[{item.index}]",
            "left_bytes": loaded["left_bytes"] if passthrough else None,
            "right_bytes": loaded["right_bytes"] if passthrough else None,
            "size0": (width0, height0), "scale": (fit.sx, fit.sy), "offset": (0, 0), "uv": uv, "depth": depth,
            "disparity": d, "d_source": d_source, "members": members,
            "calib": {"disparity_source": map_source, "disparity_valid_pixels": valid_pixels,
                      "disparity_note": DISPARITY_NOTES[map_source]},
            "row": {"disparity_source": map_source, "disparity_valid_pixels": valid_pixels}}


def cameras(prepared: list[dict], config: dict, layout: str) -> dict:
    return camera_parameters([p["raw"] for p in prepared], layout, UNIT_SCALE[config["units"]],
                             config["npy_convention"], np.array([p["size0"] for p in prepared], np.float64),
                             np.array([p["scale"] for p in prepared], np.float64))


def camera_parameters(raws: list[dict], layout: str, unit_scale: float, npy_convention: str, sizes0: np.ndarray,
                 scales: np.ndarray) -> dict[str, np.ndarray]:
    """The nine camera parameters (all but d) of the right cameras of a batch, at the stored resolution.

    CVGL: W is the left camera's FLU frame, (tx, ty, tz, pitch) the right camera relative to it, b = |t|.

    Args:
        raws: B dicts of raw values (params.txt fields, or the array release's columns);
        unit_scale: metres per params.txt position unit;
        sizes0: (B,2) original (width, height); scales: (B,2) resize factors (sx, sy).
    Returns:
        {name: (B,) float64} for fx, fy, px, py, b, tx, ty, tz, pitch.
    """
    col = lambda name: camera.as_float64([r[name] for r in raws])
    position = torch.stack([col("x"), col("y"), col("z")], -1)
    if layout == "episodes":
        t, pitch = camera.carla_to_world(position * unit_scale, col("pitch"))
        width0, height0 = camera.as_float64(sizes0[:, 0]), camera.as_float64(sizes0[:, 1])
        f0 = camera.horizontal_fov_to_focal(torch.deg2rad(col("fov")), width0)
        K0 = camera.intrinsics_matrix(f0, f0, (width0 - 1) / 2.0, (height0 - 1) / 2.0)
        b = torch.linalg.norm(t, dim=-1)
    else:
        t, pitch = camera.carla_to_world(position, col("pitch")) if npy_convention == "carla" else (position,
                                                                                                     col("pitch"))
        K0 = camera.intrinsics_matrix(col("fx"), col("fy"), col("U0"), col("V0"))
        b = col("baseline")
    K = camera.rescale_intrinsics(K0, camera.as_float64(scales[:, 0]), camera.as_float64(scales[:, 1]))
    fx, fy, px, py = camera.matrix_to_intrinsics(K)
    out = {"fx": fx, "fy": fy, "px": px, "py": py, "b": b, "tx": t[:, 0], "ty": t[:, 1], "tz": t[:, 2],
           "pitch": pitch}
    return {k: v.numpy() for k, v in out.items()}
