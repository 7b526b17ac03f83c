"""`pipeline calibrate`: the calibration of your own stereo pair(s), in the original images' pixels.

    pipeline calibrate LEFT RIGHT --out OUT [--run RUN]      one pair
    pipeline calibrate FOLDER --out OUT [--run RUN]          every pair found in a folder
    pipeline calibrate --shards SHARDS --split test --out OUT --run RUN    the raw pairs a split's index points to
    ... [--baseline M[+-S]] [--focal PX[+-S] | --fov DEG[+-S]] [--aspect A[+-S]] [--focal-ratio R[+-S]]
        [--principal-point PX,PY[+-S]] [--prior FILE] [--allow-prior-only]

Per pair: SIFT matches and MAGSAC++ two-view models (pipeline/matching.py) on the full-resolution images, then
the MAP solver (model/solver/): Levenberg-Marquardt on a robust Sampson error plus a prior on every parameter.
Without --run the prior is weak and generic; with a trained run the network's prediction and its sigma are the
prior (the resize to the network's input undone exactly), and the prior's fit adds dense flow matches, the right
image derotated by the prior's rotation (matching.densify). What two views cannot give (b and |t|: metric scale;
f of a rectified pair; t of a pure rotation) comes from the prior and calibration.json says so.

What you know of the rig (pipeline/user_priors.py): --baseline, --focal or --fov, --aspect, --focal-ratio (each
camera its own f), --principal-point: a value V is fixed, V+-S a prior of sigma S; --prior FILE takes an earlier
calibration.json or OpenCV YAML of the rig as priors (a re-check for drift). The flags win over the file, the file
over the network, the network over the generic prior, for every method; with --run, what of the network's prior
the matches contradict is left out (network_conflict). Without a baseline b is a placeholder (0.5 m) and the
outputs are not metric: one note says so. A pair with no geometric fit (too few matches: unrelated or featureless images) is rejected
(no_geometric_fit): a calibration is never the prior alone, unless --allow-prior-only.

A folder's pairs: LEFT/RIGHT subfolders (left/ and right/, any case) with the same file names, or files whose
names differ only in left <-> right (LeftRGB_0001.png / RightRGB_0001.png, x_leftImg8bit.png / x_rightImg8bit.png)
or im0 <-> im1 (Middlebury). Each pair's files go to OUT/<pair>/ (OUT itself for one pair): calibration.json,
calibration.yaml, intrinsics.yml, extrinsics.yml (OpenCV), left.yaml / right.yaml (ROS camera_info),
camchain.yaml (Kalibr), cameras.txt / rig_config.json (COLMAP), camera.json (Cityscapes), calib.txt and
calib_cam_to_cam.txt (KITTI), left_rect.png / right_rect.png, calibration.rrd / calibration.mcap
(docs/calibration-outputs.md). OUT/calibrations.parquet has a row per pair and
method (geometry, and with --run also network and hybrid), with the ground truth when --shards gives it; `pipeline
eval --calibrations OUT/calibrations.parquet` scores it. A pair that cannot be used (a left image without its right one
too) is listed in OUT/rejects.json with the reason and the others go on; the exit status is 0 when every pair was
calibrated, 1 when some were rejected, 2 when none was (or the inputs are unusable).
"""

from __future__ import annotations

import json
import math
import os
import re
import stat
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import torch
from tqdm import tqdm

from model import camera, solver
from model.config import merge_settings, read_toml
from model.parameters import PARAMS
from pipeline import matching, rig
from pipeline.formats import text
from pipeline.calibration import ANGLES, COVARIANCE_NAMES, FILES, FORMAT, Calibration, write_all
from pipeline.cli import command_parser, non_negative_int, out_folder, positive_int, report_error
from pipeline.decode import RejectError, decode_image
from pipeline.evaluate import EvalError, load_model
from pipeline.loader import ShardError, resolve_shards
from pipeline.locks import out_lock
from pipeline.progress import plural_count, progress_bar
from pipeline.shards.writer import remove_temps, write_json_atomic, write_parquet_atomic, writer_gone
from pipeline.transforms import resize_image
from pipeline.user_priors import PriorFileError, UserPriors, add_arguments

MAX_IMAGE_BYTES = 1 << 30   # a larger file is no camera's image (a 100 MP 16-bit TIFF: 600 MB); reading it would
                            # take as much memory
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm")
METHODS = ("network", "geometry", "hybrid")   # rows of calibrations.parquet: the prior alone, geometry with the
                                              # generic prior, geometry with the network's prior
# Settings of calibrate; one comment per key. Unknown keys are errors.
DEFAULTS = {
    "reference_pixels": [[0.3, 0.85], [0.7, 0.85]],   # d's pixels as (u, v) fractions of the right image (the
                                                      # ingest's targets: low in the image, where the road is)
    "min_contrast": 2.0,                              # grey-level std below which an image counts as blank
    "matching": {},                                   # overrides of pipeline/matching.py's DEFAULTS
    "solver": {},                                     # overrides of model/solver/config.py's DEFAULTS
    "rig": {},                                        # overrides of pipeline/rig.py's DEFAULTS (rig mode)
    "max_video_frames": 600,                          # rig mode: frames read at most from two videos
}
LIMITS = {"reference_pixels": "[0, 1]", "min_contrast": "[0, 255]", "max_video_frames": "[1, inf)"}


class CalibrateError(Exception):
    """Inputs that cannot be calibrated at all: reported and exit code 2."""


@dataclass
class Pair:
    name: str                 # OUT/<name>/ for this pair; [A-Za-z0-9_-.]
    left: Path
    right: Path               # in a folder, where the right image should be: not there, the pair is a reject
    truth: dict | None = None  # the ten parameters (original pixels) when the pair comes from shards
    refs: list | None = None   # d's reference pixels (original pixels of the right image); None: the defaults


# --- finding the pairs ------------------------------------------------------------------------------------------

_LEFT, _IM0 = re.compile("left", re.I), re.compile(r"(?<![0-9])im0(?![0-9])")


def _to_right(match: re.Match) -> str:
    word = match.group()
    return "RIGHT" if word.isupper() else "Right" if word[0].isupper() else "right"


def partner(rel: Path) -> Path | None:
    """The right image's relative path of a left image's, or None: "left" -> "right" in every part (case kept:
    left/x.png, LeftRGB_01.png, leftImg8bit/.../x_leftImg8bit.png), else im0 -> im1 in the file name (Middlebury)."""
    parts = [_LEFT.sub(_to_right, part) for part in rel.parts]
    if parts == list(rel.parts):
        parts[-1] = _IM0.sub("im1", parts[-1])
    return Path(*parts) if parts != list(rel.parts) else None


def _safe(text: str) -> str:
    return rig.safe_name(text, "pair")


def find_pairs(inputs: list[str]) -> list[Pair]:
    """LEFT RIGHT, or one FOLDER of pairs (see the module docstring); CalibrateError when nothing is found."""
    paths = [Path(p) for p in inputs]
    if len(paths) == 2 and all(p.is_file() for p in paths):
        return [Pair(_safe(paths[0].stem), paths[0], paths[1])]
    if len(paths) != 1 or not paths[0].is_dir():
        usage = "give LEFT RIGHT image files or one folder of pairs"
        for path in paths:   # the system's own word: not found, a link loop, no permission
            try:
                mode = path.stat().st_mode
            except OSError as err:
                raise CalibrateError(f"{path}: {err.strerror} ({usage})") from None
            if not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):   # a FIFO or a device: reading it could block
                raise CalibrateError(f"{path}: not a regular file ({usage})")
        raise CalibrateError(f"{' '.join(inputs)}: {usage}")
    root = paths[0]
    entries = sorted(p for p in root.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
    lefts = {left: partner(left.relative_to(root)) for left in entries}
    lefts = {left: other for left, other in lefts.items() if other is not None}   # a FIFO or a link too: its reject
    exact = {left: root / other for left, other in lefts.items() if os.path.lexists(root / other)}
    taken = set(exact.values())
    pairs = []
    for left, other in lefts.items():
        right = exact.get(left) or _near_partner(root, other, taken)
        if right is not None:
            taken.add(right)
        pairs.append(Pair(_safe(str(left.relative_to(root).with_suffix(""))), left, right or root / other))
    if not any(os.path.lexists(p.right) for p in pairs):
        alone = [f"{p.left} (no {p.right})" for p in pairs]
        raise CalibrateError(f"{root}: no stereo pair found (left/ and right/ folders, or names with left/right or "
                             "im0/im1)" + (f"; unpaired: {', '.join(alone[:3])}" if alone else ""))
    names = rig.unique_names([p.name for p in pairs], [p.left.relative_to(root) for p in pairs])
    return [Pair(name, p.left, p.right) for name, p in zip(names, pairs)]


def _near_partner(root: Path, other: Path, taken: set) -> Path | None:
    """The one image file that is other but for the case of its name (right.png beside left.PNG) or its image
    extension (right.jpeg beside left.jpg), and not another left image's exact partner; else None."""
    found = {rig.casefold_file(root, other.with_suffix(suffix)) for suffix in (other.suffix, *IMAGE_SUFFIXES)}
    found = {path for path in found if path is not None and path not in taken}
    return found.pop() if len(found) == 1 else None


def shard_pairs(spec: str, split: str) -> list[Pair]:
    """The raw pairs a split of ingested shards points to (index source_left / source_right under the ingest's
    root), each with its ground truth in the raw images' pixels."""
    try:
        shards = resolve_shards(spec)
        rows = shards.index(split)
    except (ShardError, KeyError, OSError) as err:
        raise CalibrateError(f"{spec}: {err!r} (split {split!r})") from err
    root = Path(shards.manifest["config"]["root"])
    if shards.manifest.get("labelled_camera") != "right":
        raise CalibrateError(f"{shards.manifest_path}: calibrate scores rigs labelled as the right camera relative "
                             f"to the left (CVGL), these are {shards.manifest.get('labelled_camera')!r}")
    pairs = []
    for r in rows.to_dict("records"):
        sx, sy, ox, oy = r["scale_x"], r["scale_y"], r["offset_x"], r["offset_y"]
        truth = stored_to_original({p: r[p] for p in PARAMS}, sx, sy, ox, oy)
        refs = [((u + 0.5 - ox) / sx - 0.5, (v + 0.5 - oy) / sy - 0.5) for u, v in zip(r["ref_u"], r["ref_v"])]
        pairs.append(Pair(_safe(r["key"]), root / r["source_left"], root / r["source_right"], truth, refs))
    return pairs


# --- the network's prior ----------------------------------------------------------------------------------------

def stored_to_original(values: dict, sx: float, sy: float, ox: float = 0.0, oy: float = 0.0,
                       sigma: bool = False) -> dict:
    """Parameters (or, sigma=True, their sigmas) at a stored size back in the original image's pixels: the resize
    u' = (u + 0.5) s - 0.5 + o undone (camera.rescale_intrinsics with the inverse factors); d scales with fx."""
    out = dict(values)
    if sigma:
        for p, s in (("fx", sx), ("fy", sy), ("px", sx), ("py", sy), ("d", sx)):
            out[p] = values[p] / s
        return out
    K = camera.intrinsics_matrix(*camera.as_float64([[values[p]] for p in ("fx", "fy", "px", "py")]))
    inverse = camera.as_float64([[1.0 / sx], [1.0 / sy], [-ox / sx], [-oy / sy]])
    fx, fy, px, py = (float(v[0]) for v in camera.matrix_to_intrinsics(camera.rescale_intrinsics(K, *inverse)))
    out.update(fx=fx, fy=fy, px=px, py=py, d=values["d"] / sx)
    return out


class NetworkPrior:
    """A trained run's predictions, with sigma, as a prior {name: (mu, sigma)} in the original image's pixels."""

    def __init__(self, run: Path, ckpt: str = "best"):
        try:
            self.model, state = load_model(run, ckpt)
        except EvalError as err:
            raise CalibrateError(str(err)) from err
        self.size = state["trained_on"]["image_size"]
        self.relative = state["trained_on"].get("labelled_camera") == "right"

    @torch.no_grad()
    def __call__(self, left: np.ndarray, right: np.ndarray) -> dict:
        height0, width0 = left.shape[:2]
        w, h = self.size
        batch = {name: torch.from_numpy(np.ascontiguousarray(resize_image(image, w, h)[:, :, ::-1]
                                                                .transpose(2, 0, 1))).float()[None] / 255.0
                 for name, image in (("left", left), ("right", right))}
        sx, sy = w / width0, h / height0
        batch["scale"] = torch.tensor([[sx, sy]])
        out = self.model.predict_with_sigma(batch)
        mu = {p: float(v) for p, v in zip(PARAMS, out["params"][0].double())}
        sd = {p: float(v) for p, v in zip(PARAMS, out["sigma"][0].double())}
        mu, sd = stored_to_original(mu, sx, sy), stored_to_original(sd, sx, sy, sigma=True)
        names = PARAMS if self.relative else ("fx", "fy", "px", "py", "b", "d")   # an absolute pose says nothing of
        return {p: (mu[p], max(sd[p], 1e-9)) for p in names}                       # the right camera's relative one


# --- one pair ---------------------------------------------------------------------------------------------------

def read_image(path: Path) -> np.ndarray:
    """The image at path as 8-bit BGR (decode_image); a RejectError naming the file when it is not a regular file
    (a FIFO would block the read), larger than MAX_IMAGE_BYTES, or not an image."""
    try:
        info = path.stat()
        if not stat.S_ISREG(info.st_mode):
            raise RejectError("unreadable_image", f"{path}: not a regular file")
        if info.st_size > MAX_IMAGE_BYTES:
            raise RejectError("image_too_large", f"{path}: {info.st_size / 2**30:.1f} GiB, more than a camera's "
                                                 f"image ({MAX_IMAGE_BYTES / 2**30:.0f} GiB at most)")
        return decode_image(path.read_bytes(), str(path))
    except OSError as err:
        raise RejectError("unreadable_image", f"{path}: {err.strerror or err}") from err


def check_pair(left: np.ndarray, right: np.ndarray, pair: Pair, config: dict) -> None:
    """Reject what no calibration can come from: different sizes, a blank image, the same image twice."""
    if left.shape != right.shape:
        raise RejectError("size_mismatch", f"{pair.right}: {right.shape[1]}x{right.shape[0]}, but {pair.left} is "
                                           f"{left.shape[1]}x{left.shape[0]}: a stereo pair shares one image size")
    for path, image in ((pair.left, left), (pair.right, right)):
        spread = float(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).std())   # of the grey levels: one colour is blank
        if spread < config["min_contrast"]:
            raise RejectError("blank_image", f"{path}: blank image (grey-level std {spread:.2f})")
    if np.array_equal(left, right):
        raise RejectError("identical_images", f"{pair.left} and {pair.right} are the same image: no stereo")


PLANE_NOTE = ("most matches lie on one plane: f and the direction of t may be off by more than their sigma; "
              "a pair with more depth in view (near and far objects) constrains them")
CONFLICT_NOTE = ("the matches pulled f far outside the prior (a wrong solution, e.g. a plane seen with a long focal "
                 "length): f is the prior's and R, t are fitted at it; check f against a second pair")
NETWORK_CONFLICT_NOTE = ("the network's prior on {names} contradicts the matches by more than 4 sigma (images unlike "
                         "its training data): left out of the fit, the matches decide")
SIDE_NOTE = ("the matches fit the right camera on either side of the left one about equally well; the order "
             "LEFT RIGHT decided: check that the images are not swapped")


PLACEHOLDER_NOTE = (f"b = {solver.generic_prior(1, 1)['b'][0]:g} m is a placeholder (the images cannot show the "
                    "scale): give --baseline M")
F_WEAK_NOTE = ("the 68 % interval of f is {lo:.0f}-{hi:.0f} px: the images hardly constrain f (a nearly parallel rig, "
               "a narrow lens, one plane): give --focal or --fov, or use more frames")
F_WEAK_FILE_NOTE = ("the 68 % interval of f is {lo:.0f}-{hi:.0f} px: the images hardly constrain f (a nearly parallel "
                    "rig, a narrow lens, one plane): f stays near the prior file's, they cannot show whether it "
                    "drifted")
PRIOR_ONLY_NOTE = ("no geometric fit (too few matches): every value is the prior's, written as asked "
                   "(--allow-prior-only)")
# where a value is the prior's, the source names the prior (calibration.SOURCES by the origin of user_priors)
PRIOR_WORDS = {"generic": "prior", "network": "prior", "file": "prior file", "user": "user", "fixed": "fixed"}


def result_flags(result: solver.SolveResult, origins: dict | None, conflicts=()) -> dict:
    """The solver's flags plus calibrate's own, the same keys for every result: b_placeholder (b is the generic
    prior's, the outputs are not metric), prior_only (no geometric fit: every value is the prior's),
    network_conflict (the matches contradicted the network's prior on `conflicts`: left out of the fit)."""
    return {**{k: bool(v) for k, v in result.flags.items()},
            "b_placeholder": (origins or {}).get("b", "generic") == "generic", "prior_only": result.model == "prior",
            "network_conflict": bool(conflicts)}


def _finite_or_none(values) -> list:
    return [float(v) if v is not None and math.isfinite(v) else None for v in values]


def to_calibration(result: solver.SolveResult, size: tuple[int, int], refs: list,
                   origins: dict | None = None, conflicts=()) -> Calibration:
    """calibration.json's Calibration of a solver result; origins: user_priors.compose's {name: origin} of the
    prior the solver saw (None: the generic prior alone); conflicts: what of the network's prior was left out."""
    origins = origins or {name: "generic" for name in solver.PRIOR_NAMES}
    flags = result_flags(result, origins, conflicts)
    # the solver's words to calibration.json's SOURCES: a fitted value has the prior fused in; d is triangulated;
    # t's direction may be fitted while its length (b) is the prior's
    words = {"geometry": "geometry+prior", "triangulation": "geometry", "prior": "prior",
             "direction: geometry, length: prior": "geometry+prior", "direction: prior, length: prior": "prior"}
    sources = {k: words[v] for k, v in result.sources.items()}
    # f of an open profile (the cost never rises by 1 on one side) is the prior's, whatever the fit says
    open_profile = flags["f_weak"] and result.profile is not None and not result.profile["closed"]
    shared = sources.get("fx") == sources.get("fy")   # one focal length (the solver's shared_focal)
    for name, source in sources.items():
        origin = origins.get(name, "generic")
        if origin == "fixed":   # held at the stated value (a sigma of FIXED_SIGMA), whatever the fit says
            sources[name] = "fixed"
        elif source == "prior" or (open_profile and name in ("fx", "fy")):
            sources[name] = PRIOR_WORDS[origin]
    if shared and "fx" in sources:   # fy is fx times the aspect: fixed only where both are
        aspect = origins.get("aspect", "fixed")
        sources["fy"] = sources["fx"] if sources["fx"] != "fixed" or aspect == "fixed" else PRIOR_WORDS[aspect]
    notes = [note for flag, note in (("plane_dominant", PLANE_NOTE), ("side_from_order", SIDE_NOTE),
                                     ("prior_conflict", CONFLICT_NOTE)) if flags.get(flag)]
    if conflicts:
        notes.append(NETWORK_CONFLICT_NOTE.format(names=", ".join(c.replace("_", " ") for c in conflicts)))
    interval = tuple(result.f_interval) if len(result.f_interval) == 2 and all(
        math.isfinite(v) for v in result.f_interval) and 0 < result.f_interval[0] <= result.f_interval[1] else None
    if flags["f_weak"] and result.model != "prior" and interval and origins.get("fx") in ("generic", "network", "file"):
        note = F_WEAK_FILE_NOTE if origins["fx"] == "file" else F_WEAK_NOTE
        notes.append(note.format(lo=interval[0], hi=interval[1]))
    profile = None if result.profile is None else {
        "f": _finite_or_none(result.profile["f"]), "delta_cost": _finite_or_none(result.profile["delta_cost"]),
        "closed": bool(result.profile["closed"])}
    # the solver's OpenCV (k1, k2) per camera as cv2's 5-vector (p1 = p2 = k3 = 0: only radial terms are fitted),
    # with their sigmas; none where nothing was fitted (flag distortion_fixed: held at 0)
    fitted = getattr(result, "distortion", None) or {}
    distortion = {key: [float(fitted[key][0]), float(fitted[key][1]), 0.0, 0.0, 0.0]
                  for key in ("left", "right", "sigma_left", "sigma_right") if key in fitted} \
        if fitted.get("fitted") else None
    return Calibration(params=dict(result.params), sigma=dict(result.sigma), image_size=size, model=result.model,
                       yaw=result.yaw, roll=result.roll, sigma_yaw=result.sigma_yaw, sigma_roll=result.sigma_roll,
                       inliers=int(result.inliers),
                       sampson_rms_px=None if result.model == "prior" or not math.isfinite(result.sampson_rms_px)
                       else float(result.sampson_rms_px),
                       flags=flags, reference_pixels=[tuple(map(float, r)) for r in refs], sources=sources,
                       notes=notes, f_interval=interval, focal_profile=profile, prior=dict(origins),
                       distortion=distortion,
                       right_focal=getattr(result, "right_focal", None), covariance=_covariance(result))


def _covariance(result: solver.SolveResult) -> list | None:
    """The solver's covariance over calibration.json's COVARIANCE_NAMES as the correlations of the fit's posterior
    scaled by the reported sigmas (which the jackknife and the profile may have widened beyond its diagonal)."""
    names = list(result.covariance_names)
    if sorted(names) != sorted(COVARIANCE_NAMES):
        return None
    order = [names.index(n) for n in COVARIANCE_NAMES]
    C = np.asarray(result.covariance, np.float64)[np.ix_(order, order)]
    scale = np.sqrt(np.clip(np.diag(C), 0.0, None))
    correlation = C / np.where(scale > 0, np.outer(scale, scale), np.inf)
    np.fill_diagonal(correlation, 1.0)
    sigma = np.array([result.sigma[p] for p in PARAMS] + [result.sigma_yaw, result.sigma_roll])
    return (correlation * np.outer(sigma, sigma)).tolist()


def no_fit_reason(pair: Pair, matches, config: dict) -> str:
    found = int(np.sum(np.asarray(matches.inliers_f, bool)))
    need = solver.make_config(config["solver"])["min_inliers"]
    return (f"{pair.left} / {pair.right}: no geometric fit: {found} of {len(matches.x1)} matches fit one fundamental "
            f"matrix, {need} needed (unrelated or featureless images, or too little overlap); nothing written "
            "(--allow-prior-only writes the prior alone)")


def _overwritten_input(inputs, out: Path) -> str | None:
    """The first input (paths; None for a video's frames) that one of the files calibrate writes into `out` would
    overwrite (--out their folder, an input named left_rect.png), as an error message; None: none would."""
    resolved = {os.path.realpath(p) for p in inputs if p is not None}   # realpath: a link loop is no error
    clash = sorted(str(out / name) for name in (*FILES.values(), *RIG_FILES)
                   if os.path.realpath(Path(out) / name) in resolved)
    return f"{clash[0]}: an input would be overwritten by an output of the same name: give --out another folder" \
        if clash else None


def calibrate_pair(pair: Pair, prior: NetworkPrior | None, config: dict, out: Path, user: UserPriors | None = None,
                   allow_prior_only: bool = False, inputs: tuple = ()) -> list[dict]:
    """Calibrate one pair, write its files to `out`; returns its rows of calibrations.parquet. user: what the user
    stated (flags, prior file), over the network's prior and the generic one. A pair with no geometric fit is a
    RejectError (no_geometric_fit) unless allow_prior_only. inputs: every input of the run (a folder's other
    pairs), which no output may overwrite either."""
    user = user or UserPriors()
    clash = _overwritten_input((pair.left, pair.right, *inputs), out)
    if clash:
        raise RejectError("output_is_input", clash)
    if not os.path.lexists(pair.right):   # a folder's left image alone (a link that leads nowhere is unreadable)
        raise RejectError("no_right_image", f"{pair.left}: no right image ({pair.right}, nor that name in another "
                                            "case or with another image extension)")
    left, right = read_image(pair.left), read_image(pair.right)
    check_pair(left, right, pair, config)
    height, width = left.shape[:2]
    refs = pair.refs or [((width - 1) * u, (height - 1) * v) for u, v in config["reference_pixels"]]
    try:
        stated = {"geometry": user.prior(None, width, height)}
    except ValueError as err:   # a prior file of another image size
        raise RejectError("prior_file_size", str(err)) from err
    matches = {"geometry": matching.match_pair(left, right, config["matching"])}
    network = prior(left, right) if prior is not None else None
    results = {"geometry": solver.solve(matches["geometry"], stated["geometry"][0] or None, refs, config["solver"])}
    conflicts = []
    if network is not None:   # plus dense matches, the right image derotated by the prior's K R K^-1
        kept, conflicts = _without_conflicts(network, results["geometry"], config)
        stated["hybrid"] = user.prior(kept, width, height)
        matches["hybrid"] = matching.densify(left, right, matches["geometry"], config["matching"],
                                             solver.prior_rotation_homography(stated["hybrid"][0], width, height))
        results["hybrid"] = solver.solve(matches["hybrid"], stated["hybrid"][0], refs, config["solver"])
    method = "hybrid" if "hybrid" in results else "geometry"
    chosen = results[method]
    if chosen.model == "prior" and not allow_prior_only:
        raise RejectError("no_geometric_fit", no_fit_reason(pair, matches[method], config))
    conflicts = conflicts if method == "hybrid" else []
    calibration = to_calibration(chosen, (width, height), refs, stated[method][1], conflicts)
    if chosen.model == "prior":
        calibration.notes.append(PRIOR_ONLY_NOTE)
    with warnings.catch_warnings(record=True) as notes:   # e.g. a vertical rig: no Cityscapes / KITTI file
        warnings.simplefilter("always")
        write_all(calibration, left, right, out)
    for note in [str(n.message) for n in notes] + calibration.notes:
        print(f"pipeline calibrate: note: {pair.name}: {note}", file=sys.stderr)
    rows = [_row(pair, m, r.params, r.sigma, r.model, result_flags(r, stated[m][1], conflicts if m == method else []),
                 r.inliers, r.seconds, _angles(r)) for m, r in results.items()]
    if network is not None:
        filled = solver.merge_prior(network, width, height)
        rows.append(_row(pair, "network", {p: filled[p][0] for p in PARAMS}, {p: filled[p][1] for p in PARAMS},
                         "prior", {}, 0, 0.0, {a: filled[a] for a in ANGLES}))
    return rows


def _angles(result: solver.SolveResult) -> dict:
    return {"yaw": (result.yaw, result.sigma_yaw), "roll": (result.roll, result.sigma_roll)}


def _without_conflicts(network: dict, geometry: solver.SolveResult, config: dict) -> tuple[dict, list]:
    """(the network's prior without what the matches contradict, the contradicted solver.CONFLICT_GROUPS): out of
    its training domain a network is confidently wrong (a real indoor pair: its t direction 90 deg off), and its
    prior would pull the fit there."""
    conflicts = solver.prior_conflicts(geometry, network, solver.make_config(config["solver"])["prior_conflict"])
    dropped = {name for group in conflicts for name in solver.CONFLICT_GROUPS[group]}
    return {k: v for k, v in network.items() if k not in dropped}, conflicts


def _row(pair: Pair, method: str, params: dict, sigma: dict, model: str, flags: dict, inliers: int,
         seconds: float, angles: dict) -> dict:
    """One row of calibrations.parquet; angles: {"yaw": (value, sigma), "roll": (value, sigma)} (rad)."""
    row = {"key": pair.name, "method": method, "model": model, "inliers": int(inliers), "seconds": float(seconds),
           **{f"pred_{p}": float(params[p]) for p in PARAMS}, **{f"sigma_{p}": float(sigma[p]) for p in PARAMS},
           **{f"pred_{a}": float(angles[a][0]) for a in ANGLES}, **{f"sigma_{a}": float(angles[a][1]) for a in ANGLES},
           **{f"flag_{k}": bool(v) for k, v in flags.items()}}
    if pair.truth is not None:
        row.update({f"gt_{p}": float(pair.truth[p]) for p in PARAMS})
    return row


# --- a rig from many frames -------------------------------------------------------------------------------------

RIG_FILES = ("rig.json", "rejects.json", "calibrations.parquet")   # rig mode's own files beside write_all's


def _frame_check(config: dict):
    """check_pair for rig.match_frames: a frame's images checked as a pair's (video frames: named by the frame)."""
    def check(left: np.ndarray, right: np.ndarray, frame: rig.Frame) -> None:
        check_pair(left, right, Pair(frame.name, frame.left or Path(f"{frame.name} of the left video"),
                                     frame.right or Path(f"{frame.name} of the right video")), config)
    return check


def rig_solver_config(config: dict, distortion: str | None) -> dict:
    """Rig mode's solver settings: [solver]'s, then --distortion. auto is not the default: on 6 of 12 rendered
    undistorted rigs it fitted a pincushion lens (k1 up to +0.44) that took f 17-45 % off (docs/rig.md)."""
    return {**config["solver"], **({"distortion": distortion} if distortion else {})}


def calibrate_rig(frames: list, out: Path, run: Path | None, config: dict, progress: bool = True,
                  user: UserPriors | None = None, allow_prior_only: bool = False,
                  distortion: str | None = None) -> dict:
    """ONE calibration of a fixed rig from its frames (pipeline/rig.py): the files of one pair written from the
    first frame kept, plus rig.json (frames fitted, their agreement, the motion's f), rejects.json (frames left
    out and why) and calibrations.parquet (one row, method "rig"). Returns {"calibrated": 0 or 1, "frames": n,
    "rejects": [...]}; no geometric fit (and not allow_prior_only): nothing but rejects.json is written."""
    user, stages = user or UserPriors(), rig.make_config(config["rig"])
    clash = _overwritten_input([p for f in frames for p in (f.left, f.right)], out)
    if clash:
        raise CalibrateError(clash)
    matched, rejects = rig.match_frames(frames, read_image, _frame_check(config), stages, config["matching"],
                                        progress)
    out.mkdir(parents=True, exist_ok=True)
    remove_temps(out, writer_gone, lambda name: name in RIG_FILES)   # an earlier calibrate's, SIGKILLed
    if not matched:
        write_json_atomic(out / "rejects.json", rejects)
        return {"calibrated": 0, "frames": 0, "rejects": rejects}
    first = matched[0]
    height, width = first.left.shape[:2]
    network = NetworkPrior(run)(first.left, first.right) if run is not None else None
    prior, origins = user.prior(network, width, height)
    refs = [((width - 1) * u, (height - 1) * v) for u, v in config["reference_pixels"]]
    # one line per stage, in a log too (the progress bars are the terminal's alone)
    print(f"pipeline calibrate: rig: {len(matched)} of {plural_count(len(frames), 'frame')} matched; fitting the rig",
          file=sys.stderr)
    result, report = rig.solve_rig(matched, prior or None, refs, rig_solver_config(config, distortion),
                                   config["matching"], stages, progress)
    rejects = rejects + report["rejects"]
    if result.model == "prior" and not allow_prior_only:
        rejects.append({"frame": "(rig)", "kind": "no_geometric_fit",
                        "reason": f"{len(matched)} frames: no geometric fit of the rig (too few matches over all "
                                  "frames); nothing written (--allow-prior-only writes the prior alone)"})
        write_json_atomic(out / "rejects.json", rejects)
        return {"calibrated": 0, "frames": len(matched), "rejects": rejects}
    shown = next(m for m in matched if m.frame.name == report["frames"][0])
    calibration = to_calibration(result, (width, height), refs, origins)
    calibration.notes.append(f"rig mode: {len(report['frames'])} frames fitted jointly (rig.json); the rectified "
                             f"pair and the cloud are frame {shown.frame.name}'s")
    with warnings.catch_warnings(record=True) as notes:
        warnings.simplefilter("always")
        write_all(calibration, shown.left, shown.right, out)
    for note in [str(n.message) for n in notes] + calibration.notes:
        print(f"pipeline calibrate: note: {note}", file=sys.stderr)
    if network is None and not user.states_baseline:
        print(f"pipeline calibrate: note: {PLACEHOLDER_NOTE}", file=sys.stderr)
    write_json_atomic(out / "rig.json", rig.rig_report(report, result))
    row = _row(Pair("rig", shown.frame.left or Path(shown.frame.name), shown.frame.right or Path(shown.frame.name)),
               "rig", result.params, result.sigma, result.model, result_flags(result, origins), result.inliers,
               result.seconds, _angles(result))
    write_parquet_atomic(out / "calibrations.parquet", pa.Table.from_pylist([row]))
    write_json_atomic(out / "rejects.json", rejects)
    return {"calibrated": 1, "frames": len(report["frames"]), "rejects": rejects}


def rig_frames(args, config: dict) -> list:
    """The frames that --rig, --left/--right or --left-video/--right-video name."""
    if args.rig:
        return rig.find_frames(args.rig)
    if args.left_video or args.right_video:
        if not (args.left_video and args.right_video):
            raise CalibrateError("give both --left-video and --right-video")
        return rig.video_frames(args.left_video, args.right_video, args.every, config["max_video_frames"])
    if not (args.left and args.right):
        raise CalibrateError("give both --left GLOB and --right GLOB")
    return rig.glob_frames(args.left, args.right)


# --- the command ------------------------------------------------------------------------------------------------

def make_config(overrides: dict) -> dict:
    """DEFAULTS updated by overrides (a --config's tables); the [matching], [solver] and [rig] tables are checked
    by their own make_config. A CalibrateError names the table, the key and the reason."""
    config = json.loads(json.dumps(merge_settings(DEFAULTS, overrides, LIMITS, "", CalibrateError)))
    refs = config["reference_pixels"]
    if not refs or not all(isinstance(p, list) and len(p) == 2 for p in refs):
        raise CalibrateError(f"reference_pixels: must be a list of (u, v) fractions, got {refs!r}")
    try:
        matching.make_config(config["matching"])
        solver.make_config(config["solver"])
        rig.make_config(config["rig"])
    except ValueError as err:
        raise CalibrateError(str(err)) from err
    return config


def _config(path: Path | None) -> dict:
    """The settings of --config (its file named in any error), or the defaults."""
    if path is None:
        return make_config({})
    overrides = read_toml(path)   # its errors name the file
    try:
        return make_config(overrides)
    except CalibrateError as err:
        raise CalibrateError(f"{path}: {err}") from None


def calibrate(pairs: list[Pair], out: Path, run: Path | None, config: dict, progress: bool = True,
              user: UserPriors | None = None, allow_prior_only: bool = False) -> dict:
    """Calibrate every pair; returns {"rows": n, "calibrated": n, "rejects": [...]}. user, allow_prior_only: as for
    calibrate_pair. Without a stated baseline (or a network's), one note says that b is a placeholder."""
    user = user or UserPriors()
    prior = NetworkPrior(run) if run is not None else None
    placeholder = prior is None and not user.states_baseline   # b is the generic prior's for every pair
    out.mkdir(parents=True, exist_ok=True)
    remove_temps(out, writer_gone, lambda name: name in RIG_FILES)   # an earlier calibrate's, SIGKILLed
    rows, rejects, shown = [], [], []
    inputs = tuple(path for pair in pairs for path in (pair.left, pair.right))   # no output may overwrite one
    with progress_bar(total=len(pairs), desc="calibrate", unit="pair", enabled=progress) as bar:
        for pair in pairs:
            pair_out = out if len(pairs) == 1 else out / pair.name
            try:
                rows += calibrate_pair(pair, prior, config, pair_out, user, allow_prior_only, inputs)
                if placeholder:   # once per run, at the first calibration written
                    print(f"pipeline calibrate: note: {PLACEHOLDER_NOTE}", file=sys.stderr)
                    placeholder = False
                shown.append((pair.name, _said(bar, pair.name, pair_out, progress)))
            except (RejectError, ValueError) as err:   # ValueError: the matcher's or the writers' word on an input
                kind, reason = (err.kind, err.reason) if isinstance(err, RejectError) else \
                    ("unusable_input", f"{pair.left}: {err}")
                rejects.append({"pair": pair.name, "left": str(pair.left), "right": str(pair.right),
                                "kind": kind, "reason": reason})
                if kind != "output_is_input":
                    _drop_stale(pair, pair_out, inputs)
            bar.update(1)
    if rows:
        write_parquet_atomic(out / "calibrations.parquet", pa.Table.from_pylist(rows))
    else:   # an earlier run's table would list calibrations this run did not make
        (out / "calibrations.parquet").unlink(missing_ok=True)
    write_json_atomic(out / "rejects.json", rejects)
    if progress and len(pairs) > 1:
        print(text.summary_table(shown, rejects))
    return {"rows": len(rows), "calibrated": len({r["key"] for r in rows}), "rejects": rejects}


def _drop_stale(pair: Pair, folder: Path, inputs: tuple) -> None:
    """A rejected pair's calibration files in its folder (FILES' names: an earlier run's, or this run's partial
    write), never one of the run's inputs: beside rejects.json they would say the pair is calibrated. Only where the
    folder's calibration.json is calibrate's own (its "format"): then the set of files is ours to remove."""
    try:
        ours = json.loads((folder / FILES["json"]).read_text()).get("format") == FORMAT
    except (OSError, ValueError, AttributeError):
        ours = False
    if not ours:
        return
    kept = {os.path.realpath(p) for p in inputs}
    stale = [folder / name for name in FILES.values() if (folder / name).is_file()
             and os.path.realpath(folder / name) not in kept]
    for path in stale:
        path.unlink()
    if stale:
        print(f"pipeline calibrate: note: {pair.name}: removed {plural_count(len(stale), 'file')} of an earlier "
              f"calibration from {folder} (the pair is rejected now)", file=sys.stderr)


def _said(bar, name: str, folder: Path, show: bool) -> Calibration:
    """The calibration just written to folder/calibration.json, its block printed on stdout (unless not show)
    above the progress bar: what the terminal says is what the file says."""
    cal = Calibration.from_json((folder / FILES["json"]).read_text())
    if show:
        block = text.result_block(cal, name, folder, sum(1 for f in FILES.values() if (folder / f).exists()))
        tqdm.write(block, file=sys.stdout) if isinstance(bar, tqdm) else print(block, flush=True)
    return cal


def build_parser():
    parser = command_parser("calibrate", __doc__)
    parser.add_argument("inputs", nargs="*", help="LEFT RIGHT image files, or one folder of pairs")
    parser.add_argument("--shards", help="calibrate the raw pairs of a split of these shards instead")
    parser.add_argument("--split", default="test", help="with --shards: the split (default test)")
    parser.add_argument("--out", type=out_folder, required=True, help="output folder")
    parser.add_argument("--run", type=Path, help="a trained run (pipeline train): its network is the prior")
    parser.add_argument("--config", type=Path, help="TOML of settings (DEFAULTS' keys; [matching], [solver])")
    parser.add_argument("--limit", type=non_negative_int, default=0, help="at most this many pairs (0: all)")
    modes = parser.add_argument_group("rig mode: ONE calibration of a fixed rig from many frames (docs/rig.md)")
    modes.add_argument("--rig", type=Path, help="a folder of frames: pair folders, left/ and right/, or files named "
                                                 "left/right, im0/im1, cam0/cam1, L/R")
    modes.add_argument("--left", help="a glob of the left images (with --right; the n-th left with the n-th right)")
    modes.add_argument("--right", help="a glob of the right images")
    modes.add_argument("--left-video", type=Path, help="the left camera's video (with --right-video), read by OpenCV")
    modes.add_argument("--right-video", type=Path, help="the right camera's video, frame-synchronised")
    modes.add_argument("--every", type=positive_int, default=10, help="videos: every N-th frame (default 10)")
    parser.add_argument("--distortion", choices=("auto", *solver.DISTORTION_MODES),
                        help="radial lens distortion per camera: off (held at 0), k1, k1k2, or auto (k1 where the "
                             "matches reach the outer image and it pays: check the result, docs/rig.md); default off")
    parser.add_argument("--allow-prior-only", action="store_true",
                        help="write a pair with no geometric fit as its prior alone, flagged prior_only (otherwise "
                             "it is rejected: no_geometric_fit)")
    add_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config = _config(args.config)
        rig_mode = any((args.rig, args.left, args.right, args.left_video, args.right_video))
        if sum((bool(args.shards), bool(args.inputs), rig_mode)) != 1:
            raise CalibrateError("give LEFT RIGHT, a FOLDER, --shards, or a rig (--rig, --left/--right, "
                                 "--left-video/--right-video): one of them")
        user = UserPriors.from_args(args)
        for note in user.file.notes if user.file is not None else []:
            print(f"pipeline calibrate: note: --prior: {note}", file=sys.stderr)
        if rig_mode:
            frames = rig_frames(args, config)
            with out_lock(args.out, "calibrate"):
                summary = calibrate_rig(frames, args.out, args.run, config, not args.quiet, user,
                                        args.allow_prior_only, args.distortion)
            return _report_rig(summary, args.out, not args.quiet)
        if args.distortion:
            config["solver"]["distortion"] = args.distortion
        pairs = shard_pairs(args.shards, args.split) if args.shards else find_pairs(args.inputs)
        pairs = pairs[:args.limit] if args.limit else pairs
        with out_lock(args.out, "calibrate"):   # one command at a time writes a folder
            summary = calibrate(pairs, args.out, args.run, config, progress=not args.quiet, user=user,
                                allow_prior_only=args.allow_prior_only)
    except (CalibrateError, PriorFileError, OSError, ValueError) as err:
        return report_error("calibrate", err)
    for reject in summary["rejects"]:
        print(f"pipeline calibrate: rejected {reject['pair']}: {reject['reason']}", file=sys.stderr)
    print(f"{args.out}: {summary['calibrated']} of {plural_count(len(pairs), 'pair')} calibrated"
          + (f", {len(summary['rejects'])} rejected (rejects.json)" if summary["rejects"] else ""))
    if not summary["calibrated"]:
        return 2
    return 1 if summary["rejects"] else 0


def _report_rig(summary: dict, out: Path, show: bool) -> int:
    """The rig's last lines: frames left out (rejects.json), the result's block (unless not show), the
    calibration's place; exit 0 calibrated, 2 not."""
    for reject in summary["rejects"]:
        print(f"pipeline calibrate: left out {reject['frame']}: {reject['reason']}", file=sys.stderr)
    if not summary["calibrated"]:
        print(f"{out}: the rig could not be calibrated ({len(summary['rejects'])} rejects, rejects.json)")
        return 2
    _said(None, f"rig ({plural_count(summary['frames'], 'frame')})", out, show)
    print(f"{out}: the rig calibrated from {plural_count(summary['frames'], 'frame')}"
          + (f", {len(summary['rejects'])} left out (rejects.json)" if summary["rejects"] else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
