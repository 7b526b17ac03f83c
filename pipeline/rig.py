"""Rig mode of `pipeline calibrate` (--rig): ONE calibration of a fixed stereo rig from many of its frames.

A fixed rig has one fundamental matrix for all its frames, so the union of the frames' matches is one two-view
problem: shared intrinsics and extrinsics, each frame's matches with their own noise, the jackknife over whole
frames (errors one frame's matches share count once), the focal profile over the union (model/solver/). Many
frames break what one cannot: a scene dominated by one plane, matches that miss the corners, too few matches.
When the rig moves, each camera's consecutive frames are a two-view pair of their own (its own pose, the rig's
K): rotation between frames makes f visible even where the two cameras are parallel (solver.focal_from_motion),
and that f is the stereo fit's prior.

Frames: a folder of pair folders (each with left/right, im0/im1, cam0/cam1 or L/R images), or a flat folder of
files named so (left_0001.png / right_0001.png, 0001_L.png / 0001_R.png, ...), or --left GLOB --right GLOB, or
two videos (--left-video A --right-video B --every N). Frames picked for spread: near-duplicates and frames with
too few matches are left out, at most max_frames are kept (chosen for coverage of the image and of the
disparities), and frames that disagree with the rig's fit are named and left out with their reason.
"""

from __future__ import annotations

import glob
import hashlib
import multiprocessing as mp
import os
import re
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from model import camera, solver
from model.config import merge_settings
from pipeline import matching
from pipeline.decode import RejectError
from pipeline.processes import pool_initializer
from pipeline.progress import progress_bar

# Settings of rig mode; one comment per key.
DEFAULTS = {
    "max_frames": 60,           # frames kept at most, the ones that cover the image and the disparities best
    "min_frame_inliers": 30,    # a frame with fewer F inliers of its own is left out (too_few_matches)
    "duplicate_grey": 1.0,      # a frame whose left image differs from the last kept one by less than this (mean
                                # absolute grey level at 1/8 size) is a near-duplicate: it adds no spread
    "agreement": 0.5,           # a frame is kept when at least this share of its own F inliers fit the rig within
                                # 3 noise; below, it disagrees (the rig was bumped, a frame from another rig)
    "motion": "auto",           # each camera's consecutive frames join the fit of f: auto (where they moved), off
    "min_motion_px": 2.0,       # median displacement (px) of a motion pair's inliers below which it is static
    "still_share": 0.2,         # a motion pair is a still camera (a board or objects moved in front of a fixed
                                # rig) when at least this share of its inliers moved less than STILL_PX: its other
                                # matches are the scene's motion, not the camera's, and say nothing of f
    "coverage_cells": (8, 6),   # (columns, rows) of the left image for the coverage choice
    "coverage_depths": 4,       # disparity bins (quantiles of the frames' horizontal disparities) for it
    "workers": 2,               # processes that fit the motion pairs side by side (1: this one alone); the result
                                # is the same for any number: each pair is its own problem
}
MOTION_MODES = ("auto", "off")
LIMITS = {"max_frames": "[1, inf)", "min_frame_inliers": "[1, inf)", "duplicate_grey": "[0, 255]",
          "agreement": "[0, 1]", "motion": MOTION_MODES, "min_motion_px": "[0, inf)", "still_share": "[0, 1]",
          "coverage_cells": "[1, 1000]", "coverage_depths": "[1, 1000]", "workers": "[1, 1024]"}
MIN_PARALLEL_PAIRS = 8   # fewer motion pairs are fitted here: each takes ~0.5 s, and the pool's forks and the
                         # pickled fits cost about as much as a couple of them
STILL_PX = 0.5     # a match that moved less than this (px) between a camera's frames: the scene and camera still there
REPEAT_PX = 1.0    # matches of two frames whose four coordinates agree to this (px) are one scene point seen twice
_TOKENS = ((re.compile("left", re.I), "right"), (re.compile(r"(?<![0-9])im0(?![0-9])"), "im1"),
           (re.compile(r"(?<![0-9A-Za-z])cam0(?![0-9])", re.I), "cam1"),
           (re.compile(r"(?<![A-Za-z])L(?![a-z])"), "R"))


@dataclass
class Frame:
    name: str                          # [A-Za-z0-9_.-]; the frame's name in rig.json
    left: Path | None = None           # image files, or
    right: Path | None = None
    images: tuple | None = None        # (left, right) BGR arrays (video frames)


def make_config(overrides: dict | None) -> dict:
    """DEFAULTS updated by `overrides`; unknown keys or bad values are ValueErrors naming them."""
    config = merge_settings(DEFAULTS, overrides, LIMITS, "[rig]")
    if len(config["coverage_cells"]) != 2 or not all(isinstance(n, int) for n in config["coverage_cells"]):
        raise ValueError(f"[rig] coverage_cells: must be two integers (columns, rows), got "
                         f"{config['coverage_cells']!r}")
    return config


# --- finding the frames -----------------------------------------------------------------------------------------

_TOKEN_WORD = re.compile(r"(?i)(?<![a-z])(left|im0|cam0|l)(?![a-z])")   # the left token, left out of a frame's name


def _partner_name(name: str) -> str | None:
    """The right image's file name of a left one's (left -> right, im0 -> im1, cam0 -> cam1, L -> R), or None."""
    for pattern, right in _TOKENS:
        if pattern.search(name):
            word = pattern.search(name).group()
            return pattern.sub(right.upper() if word.isupper() and len(word) > 1 else
                               right.capitalize() if word[0].isupper() and len(word) > 1 else right, name, count=1)
    return None


def safe_name(text: str, fallback: str) -> str:
    """text as a name for a folder or a row: [A-Za-z0-9_.-], runs of anything else one "_" (empty: fallback).
    One rule for calibrate's pairs and rig mode's frames."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_") or fallback


def unique_names(names: list[str], sources: list) -> list[str]:
    """names, each one that several sources share (after safe_name: "x y" and "x_y", "é" and "ü"; or but for
    case) followed by a short hash of its own source: distinct folders and rows, the same on every run."""
    counts = {}
    for n in names:   # case-blind: left_A and left_a are one folder on macOS and Windows
        counts[n.casefold()] = counts.get(n.casefold(), 0) + 1
    digest = lambda source: hashlib.sha1(str(source).encode("utf-8", "surrogateescape")).hexdigest()[:8]
    return [n if counts[n.casefold()] == 1 else f"{n}-{digest(s)}" for n, s in zip(names, sources)]


def casefold_file(root: Path, rel: Path) -> Path | None:
    """root / rel when that file exists, else the one file whose path from root differs from rel only by case
    (right.PNG for right.png, Right/ for right/); None when there is none, or several."""
    here = Path(root)
    for part in rel.parts:
        if (here / part).exists():
            here = here / part
            continue
        try:
            alike = [p for p in here.iterdir() if p.name.casefold() == part.casefold()]
        except OSError:
            return None
        if len(alike) != 1:
            return None
        here = alike[0]
    return here if here.is_file() else None


def _partners(rel: Path) -> list[tuple[int, Path]]:
    """(part index, the right image's relative path) for each part of rel that names a left camera, the file name
    first, then the folders (left/x.png)."""
    parts = list(rel.parts)
    found = [(i, _partner_name(parts[i])) for i in range(len(parts) - 1, -1, -1)]
    return [(i, Path(*parts[:i], other, *parts[i + 1:])) for i, other in found if other is not None]


def find_frames(root: Path) -> list[Frame]:
    """The frames of a rig folder, in name order: pair folders, left/ and right/ folders, or flat files."""
    from pipeline.calibrate import IMAGE_SUFFIXES   # one list of image types
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: not a folder of frames (--rig takes a folder)")
    images = sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    exact = {root / other for left in images for _, other in _partners(left.relative_to(root))} & set(images)
    frames, seen = [], set()
    for left in images:
        parts = list(left.relative_to(root).parts)
        for i, other in _partners(left.relative_to(root)):
            # the exact name, else one that differs by case (right.png beside left.PNG) unless another's exact one
            right = root / other if root / other in exact else casefold_file(root, other)
            if right is None or right == left or right in seen or (right != root / other and right in exact):
                continue
            seen.update((left, right))
            stems = [*parts[:-1], Path(parts[-1]).stem]
            name = "_".join(p for p in (*stems[:i], _TOKEN_WORD.sub("", stems[i]), *stems[i + 1:]) if p)
            frames.append(Frame(safe_name(name, "frame"), left, right))
            break
    if not frames:
        raise FileNotFoundError(f"{root}: no stereo frames found (pair folders with left/right, im0/im1, cam0/cam1 "
                                "or L/R images, or files named so)")
    # a left image without its right one: a frame whose read is its reject (named, in rejects.json), last, so
    # that the frames' order (the rig's motion between consecutive frames) stays that of the pairs
    for left in images:
        partners = _partners(left.relative_to(root))
        if left not in seen and partners:
            frames.append(Frame(safe_name(str(left.relative_to(root).with_suffix("")), "frame"), left,
                                root / partners[0][1]))
    for frame, name in zip(frames, unique_names([f.name for f in frames], [f.left.relative_to(root) for f in frames])):
        frame.name = name
    return frames


def glob_frames(left: str, right: str) -> list[Frame]:
    """Frames from two globs (sorted; the n-th left with the n-th right)."""
    lefts, rights = sorted(glob.glob(left)), sorted(glob.glob(right))
    if not lefts or len(lefts) != len(rights):
        raise FileNotFoundError(f"--left {left!r} matches {len(lefts)} files, --right {right!r} {len(rights)}: "
                                "need the same number, at least one")
    names = unique_names([safe_name(Path(a).stem, "frame") for a in lefts], lefts)
    return [Frame(name, Path(a), Path(b)) for name, a, b in zip(names, lefts, rights)]


def video_frames(left: Path, right: Path, every: int, limit: int) -> list[Frame]:
    """Every `every`-th frame of two synchronised videos (OpenCV), at most `limit`."""
    if every < 1:
        raise ValueError(f"--every must be >= 1, got {every}")
    for path in (left, right):   # OpenCV's FFmpeg opens a PNG as a video of one frame
        if path.is_file() and cv2.haveImageReader(str(path)):
            raise FileNotFoundError(f"{path}: an image, not a video (a rig's image files: --rig, or --left/--right)")
    captures = [cv2.VideoCapture(str(p)) for p in (left, right)]
    try:
        for path, cap in zip((left, right), captures):
            if not cap.isOpened():
                raise FileNotFoundError(f"{path}: cannot be read as a video (OpenCV)")
            if int(cap.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little") == b"ansi":   # FFmpeg draws text as video
                raise FileNotFoundError(f"{path}: a text file, not a video (OpenCV's FFmpeg would draw its text)")
        sizes = [(int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))) for cap in captures]
        if sizes[0] != sizes[1]:   # every frame would be a size_mismatch reject naming frames, not the files
            raise FileNotFoundError(f"{left}: {sizes[0][0]}x{sizes[0][1]} frames, but {right}: {sizes[1][0]}x"
                                    f"{sizes[1][1]}: the two cameras of a rig give frames of one size")
        frames, index = [], 0
        while len(frames) < limit:
            got = [cap.read() for cap in captures]
            if not all(ok for ok, _ in got):
                break
            if index % every == 0:
                frames.append(Frame(f"frame_{index:06d}", images=(got[0][1], got[1][1])))
            index += 1
    finally:
        for cap in captures:
            cap.release()
    if not frames:
        raise FileNotFoundError(f"{left}, {right}: no frame could be read from the videos")
    return frames


# --- choosing the frames ----------------------------------------------------------------------------------------

@dataclass
class _Matched:
    frame: Frame
    index: int                 # position in the input order (consecutive frames: the rig's motion)
    left: np.ndarray
    right: np.ndarray
    matches: matching.Matches
    features: tuple | None = None   # (left, right) sift_features: the motion pairs match the images again


def _thumbnail(image: np.ndarray) -> np.ndarray:
    grey = matching.to_gray(image, "image").astype(np.float32)
    return cv2.resize(grey, (max(1, grey.shape[1] // 8), max(1, grey.shape[0] // 8)), interpolation=cv2.INTER_AREA)


def _features(left: np.ndarray, right: np.ndarray, matching_config: dict) -> tuple:
    """Both images' SIFT keypoints and descriptors (matching.sift_features)."""
    config = matching.make_config(matching_config)
    return tuple(matching.sift_features(matching.to_gray(image, name), config)
                 for image, name in ((left, "left image"), (right, "right image")))


def match_frames(frames: list[Frame], read, check, config: dict, matching_config: dict,
                 progress: bool) -> tuple[list[_Matched], list[dict]]:
    """Read, check and match every frame; (kept, rejects): a frame that cannot be read, is a near-duplicate of the
    last kept one or has too few matches of its own is a reject with its reason, never the run's end."""
    kept, rejects, last = [], [], None
    with progress_bar(total=len(frames), desc="rig: matching", unit="frame", enabled=progress) as bar:
        for index, frame in enumerate(frames):
            try:
                left, right = frame.images if frame.images is not None else (read(frame.left), read(frame.right))
                check(left, right, frame)
                thumb = _thumbnail(left)
                if last is not None and thumb.shape == last.shape and \
                        float(np.abs(thumb - last).mean()) < config["duplicate_grey"]:
                    raise RejectError("near_duplicate", f"{frame.name}: nearly the same as the frame before it")
                features = _features(left, right, matching_config)
                found = matching.match_pair(left, right, matching_config, features)
                if found.inliers_f.sum() < config["min_frame_inliers"]:
                    raise RejectError("too_few_matches", f"{frame.name}: {int(found.inliers_f.sum())} F inliers of "
                                                         f"its own (at least {config['min_frame_inliers']})")
                kept.append(_Matched(frame, index, left, right, found, features))
                last = thumb
            except (RejectError, ValueError) as err:
                kind, reason = (err.kind, err.reason) if isinstance(err, RejectError) else ("unusable_input", str(err))
                rejects.append({"frame": frame.name, "kind": kind, "reason": reason})
            bar.update(1)
    return kept, rejects


def _cells(m: _Matched, edges: np.ndarray, config: dict) -> set:
    """The (column, row, disparity bin) cells that a frame's F inliers reach."""
    cols, rows = config["coverage_cells"]
    w, h = m.matches.size
    x1, x2 = m.matches.x1[m.matches.inliers_f], m.matches.x2[m.matches.inliers_f]
    u = np.clip((x1[:, 0] / w * cols).astype(int), 0, cols - 1)
    v = np.clip((x1[:, 1] / h * rows).astype(int), 0, rows - 1)
    dep = np.searchsorted(edges, x1[:, 0] - x2[:, 0])
    return set(zip(u.tolist(), v.tolist(), dep.tolist()))


def select_frames(matched: list[_Matched], config: dict) -> tuple[list[_Matched], list[dict]]:
    """At most max_frames frames, greedily the one that reaches most cells not yet reached (ties: input order);
    the rest are rejects "not_selected"."""
    if len(matched) <= config["max_frames"]:
        return matched, []
    disparities = np.concatenate([m.matches.x1[m.matches.inliers_f, 0] - m.matches.x2[m.matches.inliers_f, 0]
                                  for m in matched])
    edges = np.quantile(disparities, np.linspace(0, 1, config["coverage_depths"] + 1)[1:-1])
    cells = [_cells(m, edges, config) for m in matched]
    chosen, reached = [], set()
    while len(chosen) < config["max_frames"]:
        gains = [-1 if i in chosen else len(c - reached) for i, c in enumerate(cells)]
        best = int(np.argmax(gains))
        chosen.append(best)
        reached |= cells[best]
    keep = sorted(chosen)
    rejects = [{"frame": m.frame.name, "kind": "not_selected",
                "reason": f"{m.frame.name}: beyond the {config['max_frames']} frames that cover the image best"}
               for i, m in enumerate(matched) if i not in keep]
    return [matched[i] for i in keep], rejects


# --- the joint fit ----------------------------------------------------------------------------------------------

def union(matched: list[_Matched], matching_config: dict) -> tuple[matching.Matches, np.ndarray]:
    """The frames' matches as one set (and each match's frame), repeats across frames once, with the robust F and H
    refitted on them all (a fixed rig has one F; a frame's own MAGSAC inliers are its own F's)."""
    x1 = np.concatenate([m.matches.x1 for m in matched])
    x2 = np.concatenate([m.matches.x2 for m in matched])
    frames = np.concatenate([np.full(len(m.matches), i) for i, m in enumerate(matched)])
    # a static part of the scene (a wall behind a moved board) gives the same match in every frame, with the same
    # error: counted once (its first frame's), or the fit would take it for independent evidence, frames times
    keys = np.round(np.concatenate([x1, x2], 1) / REPEAT_PX).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    first = np.sort(first)
    x1, x2, frames = x1[first], x2[first], frames[first]
    F, inliers_f, H, inliers_h = matching.robust_models(x1, x2, matching.make_config(matching_config))
    keypoints = tuple(int(sum(m.matches.keypoints[k] for m in matched)) for k in (0, 1))
    return matching.Matches(x1, x2, inliers_f, inliers_h, F, H, matched[0].matches.size, keypoints), frames


def frame_agreement(result: solver.SolveResult, matched: list[_Matched]) -> list[dict]:
    """Per frame: how many of its own F inliers fit the rig's calibration within 3 noise, and their RMS (px)."""
    p = result.params
    K = camera.intrinsics_matrix(*camera.as_float64([[p["fx"]], [p["fy"]], [p["px"]], [p["py"]]]))
    if result.model == "general":
        F = camera.fundamental_from_pose(K, K, camera.as_float64(result.R).unsqueeze(0),
                                         camera.as_float64(result.T / np.linalg.norm(result.T)).unsqueeze(0))
    out = []
    for m in matched:
        x1, x2 = (camera.as_float64(x[m.matches.inliers_f]).unsqueeze(0) for x in (m.matches.x1, m.matches.x2))
        if result.model == "general":
            e = camera.sampson_distance(F, x1, x2)[0].abs().numpy()
        else:
            H = camera.rotation_homography(K, camera.as_float64(result.R).unsqueeze(0))
            e = (x2 - camera.homography_transfer(H, x1)).norm(dim=-1)[0].numpy()
        noise = max(result.noise_px, float(1.4826 * np.median(e)) if len(e) else 0.0, 0.1)
        inside = e < 3.0 * max(result.noise_px * 1.7, 0.1)
        out.append({"frame": m.frame.name, "inliers": int(len(e)), "share": float(inside.mean()) if len(e) else 0.0,
                    "rms_px": float(np.sqrt(np.mean(e ** 2))) if len(e) else float("nan"), "noise_px": noise})
    return out


def motion_pairs(matched: list[_Matched], matching_config: dict, config: dict, progress: bool) -> list:
    """Each camera's consecutive kept frames (adjacent in the input order) as Matches, where they moved."""
    pairs = []
    steps = [(a, b) for a, b in zip(matched, matched[1:]) if b.index == a.index + 1]
    with progress_bar(total=len(steps), desc="rig: motion", unit="step", enabled=progress) as bar:
        for a, b in steps:
            for k, side in enumerate(("left", "right")):
                found = matching.match_pair(getattr(a, side), getattr(b, side), matching_config,
                                            (a.features[k], b.features[k]) if a.features and b.features else None)
                if _camera_moved(found, config):
                    pairs.append(found)
            bar.update(1)
    return pairs


def _camera_moved(found: matching.Matches, config: dict) -> bool:
    """A camera's two frames show its own motion: enough inliers, moved by min_motion_px at the median, and not a
    still camera before a moving scene (still_share of them in place)."""
    inl = found.inliers_f
    if inl.sum() < config["min_frame_inliers"]:
        return False
    moved = np.linalg.norm(found.x2[inl] - found.x1[inl], axis=1)
    return bool(np.median(moved) >= config["min_motion_px"] and np.mean(moved < STILL_PX) < config["still_share"])


def _intrinsic_prior(prior: dict | None) -> dict:
    """What a prior says of the camera alone (f, aspect, principal point): the prior of each motion pair."""
    return {k: v for k, v in (prior or {}).items() if k in ("fx", "fy", "px", "py", "aspect")}


@contextmanager
def _pool(workers: int):
    """A process pool of `workers` (None for 1), each worker dying with this process (pipeline/processes.py) and
    set to one thread. Forked, not spawned: a spawned worker imports the caller's main module, and a script that
    calls calibrate without an `if __name__ == "__main__"` guard would run again in it (and the pool restart its
    workers for ever); a forked one starts at once (no torch import) and torch resets its thread pool in it."""
    if workers <= 1:
        yield None
        return
    with mp.get_context("fork").Pool(workers, initializer=pool_initializer,
                                     initargs=(os.getpid(), "pipeline.rig:_one_thread_worker")) as pool:
        yield pool


def _one_thread_worker() -> None:
    torch.set_num_threads(1)   # not cv2.setNumThreads: in a forked child it waits for the parent's threads for ever


def solve_rig(matched: list[_Matched], prior: dict | None, refs, solver_config: dict, matching_config: dict,
              config: dict, progress: bool = False) -> tuple[solver.SolveResult, dict]:
    """The rig's calibration from its matched frames: (result, report). report: "frames" (the names fitted),
    "agreement" (per frame), "rejects" (frames left out, with their reasons), "motion" (solver.focal_from_motion's
    summary, or None)."""
    matched, rejects = select_frames(matched, config)
    for attempt in range(2):   # a frame that disagrees with the rig is left out and the rig fitted again, once
        everything, frames = union(matched, matching_config)
        result = solver.solve(everything, prior, refs, solver_config, frames=frames)
        if result.model == "prior":
            return result, {"frames": [m.frame.name for m in matched], "agreement": [], "rejects": rejects,
                            "motion": None}
        agreement = frame_agreement(result, matched)
        bad = [i for i, a in enumerate(agreement) if a["share"] < config["agreement"]]
        if not bad or attempt == 1 or len(bad) == len(matched):
            break
        rejects += [{"frame": agreement[i]["frame"], "kind": "disagrees_with_rig",
                     "reason": f"{agreement[i]['frame']}: {100 * agreement[i]['share']:.0f} % of its "
                               f"{agreement[i]['inliers']} matches fit the rig (RMS {agreement[i]['rms_px']:.2f} px)"}
                    for i in bad]
        matched = [m for i, m in enumerate(matched) if i not in bad]
    motion = None
    if config["motion"] != "off" and len(matched) >= 2:
        pairs = motion_pairs(matched, matching_config, config, progress)
        if pairs:
            width, height = matched[0].matches.size
            with _pool(config["workers"] if len(pairs) >= MIN_PARALLEL_PAIRS else 1) as pool:
                motion = solver.focal_from_motion(pairs, _intrinsic_prior(prior), width, height, solver_config,
                                                  map_=pool.map if pool is not None else map)
            if motion["pairs"] and motion["closed"]:   # the motion's f (its prior in) is the stereo fit's prior
                aspect = (prior or {}).get("aspect", (1.0, 1.0))[0]
                fused = {**(prior or {}), "fx": (motion["f"], motion["sigma"]),
                         "fy": (aspect * motion["f"], aspect * motion["sigma"])}
                result = solver.solve(everything, fused, refs, solver_config, frames=frames)
                agreement = frame_agreement(result, matched)
    return result, {"frames": [m.frame.name for m in matched], "agreement": agreement, "rejects": rejects,
                    "motion": motion}


def rig_report(report: dict, result: solver.SolveResult) -> dict:
    """rig.json: the frames fitted, each frame's agreement with the rig, the frames left out and why, and the
    motion's f (the summed profile) where the rig moved."""
    motion = report["motion"]
    return {"frames": report["frames"], "agreement": report["agreement"], "rejects": report["rejects"],
            "motion": None if not motion or not motion.get("pairs") else
            {k: motion[k] for k in ("f", "sigma", "sigma_profile", "sigma_jackknife", "interval", "closed",
                                    "pairs")},
            "f_interval_px": list(result.f_interval), "seconds": result.seconds}
