"""Readers of the two CVGL raw layouts (docs/raw-layouts.md).

Episode layout: <root>/<town>/episode_<n>/params.txt, LeftRGB_<frame>.png, RightRGB_<frame>.png
(and, from our renderer, LeftDepth_/RightDepth_<frame>.npy).
Array release: <root>/left_img.npy, right_img.npy (N,150,150,3) and one array per label, read with mmap.

discover() lists the inputs (cheap: no image is decoded) and the inputs it
rejects outright; load() reads one input in full, in a worker.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import cv2
import numpy as np
import torch

from model import camera
from pipeline.decode import RejectError, decode_image
from pipeline.shards import schema
from pipeline.sources import Discovery, Item, sanitize
from pipeline.transforms import (Fit, dense_disparity, fit_geometry, fit_image,
                                 rectified_block_matching_depth, reference_pixels, resolve_d_source)

# Settings of the CVGL reader; one comment per key.
DEFAULTS = {
    "units": "m",                  # params.txt positions: m (CARLA 0.9, updated CVGL) or cm (CARLA 0.8)
    "npy_convention": "carla",     # array release extrinsics: carla (y right, pitch deg nose-up) or world
    "d_source": "auto",            # auto: depth when present, released in the .npy release, else sgbm
}
CHOICES = {"units": ("m", "cm"), "npy_convention": ("carla", "world"), "d_source": ("auto", "depth", "sgbm", "released")}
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
_FRAME = re.compile(r"^LeftRGB_(.+)\.png$")
_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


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


def parse_params(path: Path) -> dict:
    """params.txt -> {field: float}; raises RejectError naming the file and the field."""
    try:
        text = path.read_text()
    except OSError as err:
        raise RejectError("missing_file", f"{path}: cannot read params.txt ({err.strerror})") from err
    values = {}
    for name in PARAM_FIELDS:
        m = re.search(rf"(?<![A-Za-z_]){name}\s*[:=]\s*(\S*)", text)
        if m is None:
            raise RejectError("params_missing_field", f"{path}: field '{name}' is missing")
        raw = m.group(1).rstrip(",;")
        if not re.fullmatch(_NUMBER, raw) or not math.isfinite(float(raw)):
            raise RejectError("params_non_numeric", f"{path}: field '{name}' is not a finite number: {raw!r}")
        values[name] = float(raw)
    return values


def _frame_key(frame: str) -> tuple:
    return (0, int(frame), "") if frame.isdigit() else (1, 0, frame)


def discover_episodes(root: Path) -> Discovery:
    found = Discovery("episodes", [])
    for ep_dir in sorted(p for p in root.glob("*/episode_*") if p.is_dir()):
        town, episode = ep_dir.parent.name, ep_dir.name
        rel = ep_dir.relative_to(root)
        group = f"{town}/{episode}"
        lefts = {m.group(1): p.name for p in ep_dir.iterdir() if (m := _FRAME.match(p.name))}
        rights = {p.name[len("RightRGB_"):-4]: p.name for p in ep_dir.glob("RightRGB_*.png")}
        frames = sorted(set(lefts) | set(rights), key=_frame_key)
        ep_num = episode[len("episode_"):]
        ep_part = f"ep{int(ep_num):04d}" if ep_num.isdigit() else sanitize(episode)
        keys = {f: f"{sanitize(town)}-{ep_part}-f{int(f):05d}" if f.isdigit() else
                f"{sanitize(town)}-{ep_part}-f{sanitize(f)}" for f in frames}
        if not frames:
            found.rejects.append(("", str(rel), "empty_episode", f"{rel}: episode has no LeftRGB_/RightRGB_ frames"))
            continue
        try:
            params = parse_params(ep_dir / "params.txt")
        except RejectError as err:
            found.rejects += [(keys[f], str(rel / lefts.get(f, rights.get(f, ""))), err.kind, err.reason)
                              for f in frames]
            continue
        for f in frames:
            if f not in lefts or f not in rights:
                missing = "LeftRGB" if f not in lefts else "RightRGB"
                have = rights.get(f) or lefts.get(f)
                found.rejects.append((keys[f], str(rel / have), "missing_file",
                                      f"{rel / have}: no matching {missing}_{f}.png"))
                continue
            files = [("left", str(rel / lefts[f])), ("right", str(rel / rights[f])), ("params", str(rel / "params.txt"))]
            for side in ("Left", "Right"):
                depth = ep_dir / f"{side}Depth_{f}.npy"
                if depth.exists():
                    files.append((f"depth_{side.lower()}", str(rel / depth.name)))
            found.items.append(Item(keys[f], group, town, episode, f, tuple(files), tuple(params.items())))
    return found


def discover_npy(root: Path) -> Discovery:
    found = Discovery("npy", [])
    lengths = {}
    for name in NPY_IMAGES + NPY_LABELS:
        path = root / f"{name}.npy"
        if not path.exists():
            raise FileNotFoundError(f"{path}: array '{name}' of the CVGL array release is missing")
        lengths[name] = np.load(path, mmap_mode="r").shape[0]
    n_min, n_max = min(lengths.values()), max(lengths.values())
    labels = {name: np.load(root / f"{name}.npy", mmap_mode="r") for name in NPY_LABELS}
    groups: dict[tuple, int] = {}
    for i in range(n_max):
        key = f"npy-{i:07d}"
        if i >= n_min:
            short = sorted(name for name, n in lengths.items() if n <= i)
            found.rejects.append((key, f"{root.name}/[{i}]", "array_length",
                                  f"{root}: row {i} is missing from {', '.join(s + '.npy' for s in short)} "
                                  f"(arrays of different lengths: {min(lengths.values())}..{n_max} rows)"))
            continue
        # the release has no episode ids; a rig (same calibration) is an episode
        rig = tuple(round(float(labels[n][i]), 5) for n in ("fx", "fy", "baseline", "x", "y", "z", "pitch"))
        group = groups.setdefault(rig, len(groups))
        found.items.append(Item(key, f"rig{group:05d}", "", f"rig{group:05d}", str(i), index=i))
    return found


def discover(root: Path, config: dict | None = None) -> Discovery:
    layout = detect_layout(root)
    return discover_episodes(root) if layout == "episodes" else discover_npy(root)


def _read(root: Path, rel: str) -> bytes:
    try:
        return (root / rel).read_bytes()
    except OSError as err:
        raise RejectError("missing_file", f"{rel}: cannot read ({err.strerror})") from err


def _load_depth(root: Path, rel: str | None, shape: tuple) -> np.ndarray | None:
    if rel is None:
        return None
    try:
        depth = np.load(root / rel)
    except (OSError, ValueError) as err:
        raise RejectError("corrupt_depth", f"{rel}: unreadable depth array ({err})") from err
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
        left_bytes, right_bytes = _read(root, item.file("left")), _read(root, item.file("right"))
        left = decode_image(left_bytes, item.file("left"))
        right = decode_image(right_bytes, item.file("right"))
        _check_same_size(left, right, item.file("left"), item.file("right"))
        out = {"left": left, "right": right, "left_bytes": left_bytes, "right_bytes": right_bytes,
               "depth_right": _load_depth(root, item.file("depth_right"), right.shape[:2]),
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
    return {"item": item, "sources": loaded["sources"], "raw": loaded["raw"], "left": left, "right": right,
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
