"""What a rig's owner knows, as priors of `pipeline calibrate` (docs/calibrate.md, "What you know of your rig").

    --baseline M[+-S]               b, metres
    --focal PX[+-S] | --fov DEG[+-S]   fx in pixels of the original image, or the horizontal field of view over the
                                    image width (fx = W / (2 tan(fov / 2)))
    --aspect A[+-S]                 the pixel aspect fy / fx
    --focal-ratio R[+-S]            the right camera's focal length over the left one's (1: twin cameras)
    --principal-point PX,PY[+-S]    px, py in pixels of the original image (one S for both)
    --prior FILE                    an earlier calibration.json of this tool, or an OpenCV YAML as calibrate writes it
                                    (cv2.FileStorage: K1, R, T, image_size): a rig re-checked for drift

A value without +-S is fixed: a sigma of FIXED_SIGMA of its size, origin "fixed". With +-S it is a prior of that
sigma, origin "user" (S in the value's unit: metres, pixels, degrees, or a plain number for the aspect). A prior
file's values keep their sigma (a calibration.json's own; for the YAML, which has none, YAML_SIGMA), origin
"file". Precedence, highest first: the flags, the prior file, the network's prior (--run), the generic prior
(solver.generic_prior, origin "generic"). compose() layers them into one prior {name: (mu, sigma)} for solver.solve
and says, per name, where it came from.

fy follows fx: where fx or the aspect is stated above fy's own prior (e.g. --focal over a network's fy), fy is fx
times the aspect (1 without one), as the solver's shared focal length has it.
"""

from __future__ import annotations

import argparse
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from model import camera, solver
from pipeline.calibration import PRIOR_ORIGINS, Calibration

FIXED_SIGMA = 1e-6            # relative sigma of a value given without +-S (the solver needs a sigma > 0)
RANK = {"generic": 0, "network": 1, "file": 2, "user": 3, "fixed": 3}   # precedence of PRIOR_ORIGINS
FILE_NAMES = ("fx", "fy", "px", "py", "b", "tx", "ty", "tz", "pitch", "yaw", "roll")   # what a prior file gives: the
                                                         # rig's values; d is the scene's (another pair, another d)
# Sigmas of an OpenCV YAML's values, which the file does not carry; one comment per key.
YAML_SIGMA = {
    "f": 0.01,             # relative: fx, fy (a drift of f by more than about 1 % is the images' to show)
    "principal_point": 0.01,   # of the image width: px, py
    "b": 0.01,             # relative: b = |T| (the images cannot check it: a YAML's T is taken as metric)
    "angle_deg": 0.2,      # degrees: pitch, yaw, roll
    "t": 0.02,             # of b, per axis: tx, ty, tz (their direction)
    "aspect": 1e-3,        # relative: fy / fx of K1
}
FILE_ASPECT_SIGMA = 1e-3   # relative sigma of a calibration.json's fy / fx, where it records an aspect prior
_PLUS_MINUS = re.compile(r"\s*(?:\+-|\+/-|±)\s*")


class PriorFileError(ValueError):
    """A --prior FILE that cannot be read: the message names the file and the field."""


@dataclass(frozen=True)
class Stated:
    """One value a user gave: fixed (sigma None) or a prior with that sigma, in the value's unit."""
    value: float
    sigma: float | None = None

    @property
    def origin(self) -> str:
        return "fixed" if self.sigma is None else "user"


def fixed_sigma(value: float) -> float:
    return FIXED_SIGMA * abs(value) if value != 0 else FIXED_SIGMA


def parse_stated(text: str, what: str, valid=lambda v: v > 0, words: str = "> 0") -> Stated:
    """'V' (fixed) or 'V+-S' (also '+/-' or '±'): V a finite number for which valid(V) holds, S a finite sigma > 0.
    ValueError naming `what` otherwise."""
    parts = _PLUS_MINUS.split(str(text).strip())
    if len(parts) > 2 or not parts[0]:
        raise ValueError(f"{text!r} is not {what} (V or V+-S)")
    try:
        numbers = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"{text!r} is not {what} (V or V+-S, numbers)") from None
    value = numbers[0]
    if not math.isfinite(value) or not valid(value):
        raise ValueError(f"{text!r}: {what} must be {words}")
    if len(numbers) == 2 and not (math.isfinite(numbers[1]) and numbers[1] > 0):
        raise ValueError(f"{text!r}: the sigma after +- must be a finite number > 0 (leave out +-S to fix the value)")
    return Stated(value, numbers[1] if len(numbers) == 2 else None)


def parse_principal_point(text: str) -> tuple[Stated, Stated]:
    """'PX,PY' or 'PX,PY+-S' (one S for both): pixels >= 0."""
    parts = _PLUS_MINUS.split(str(text).strip())
    if len(parts) > 2:
        raise ValueError(f"{text!r} is not a principal point (PX,PY or PX,PY+-S)")
    coords = parts[0].split(",")
    if len(coords) != 2:
        raise ValueError(f"{text!r} is not a principal point (PX,PY or PX,PY+-S: two numbers and a comma)")
    suffix = f"+-{parts[1]}" if len(parts) == 2 else ""
    return tuple(parse_stated(c.strip() + suffix, "a principal point coordinate in pixels", lambda v: v >= 0, ">= 0")
                 for c in coords)


def _argparse_type(parse, name: str):
    def convert(text: str):
        try:
            return parse(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None
    convert.__name__ = name
    return convert


baseline_type = _argparse_type(lambda t: parse_stated(t, "a baseline in metres"), "baseline")
focal_type = _argparse_type(lambda t: parse_stated(t, "a focal length in pixels"), "focal length")
fov_type = _argparse_type(lambda t: parse_stated(t, "a horizontal field of view in degrees", lambda v: 0 < v < 180,
                                                 "in (0, 180)"), "field of view")
aspect_type = _argparse_type(lambda t: parse_stated(t, "a pixel aspect fy / fx"), "aspect")
focal_ratio_type = _argparse_type(lambda t: parse_stated(t, "a focal length ratio f_right / f_left"), "focal ratio")
principal_point_type = _argparse_type(parse_principal_point, "principal point")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """calibrate's options for what the user knows (the module docstring)."""
    group = parser.add_argument_group("what you know of the rig (V: fixed; V+-S: a prior of sigma S)")
    group.add_argument("--baseline", type=baseline_type, metavar="M[+-S]",
                       help="the baseline b in metres (the images cannot show the scale)")
    focal = group.add_mutually_exclusive_group()
    focal.add_argument("--focal", type=focal_type, metavar="PX[+-S]", help="fx in pixels of the original image")
    focal.add_argument("--fov", type=fov_type, metavar="DEG[+-S]",
                       help="the horizontal field of view over the image width, degrees")
    group.add_argument("--aspect", type=aspect_type, metavar="A[+-S]", help="the pixel aspect fy / fx")
    group.add_argument("--focal-ratio", type=focal_ratio_type, metavar="R[+-S]",
                       help="the right camera's focal length over the left one's: each camera then has its own f "
                            "(default: one f for both)")
    group.add_argument("--principal-point", type=principal_point_type, metavar="PX,PY[+-S]",
                       help="the principal point in pixels of the original image")
    group.add_argument("--prior", type=Path, metavar="FILE",
                       help="an earlier calibration.json or OpenCV YAML of this rig: its values become priors "
                            "(a re-check for drift); the flags above win over it")


# --- the prior file --------------------------------------------------------------------------------------------

@dataclass
class PriorFile:
    """A --prior FILE read: values {name: (mu, sigma)} (FILE_NAMES and "aspect", those it gives), its image size,
    what was left out and why (notes)."""
    path: Path
    kind: str                  # "calibration.json" or "OpenCV YAML"
    values: dict
    image_size: tuple
    notes: list = field(default_factory=list)

    def check_size(self, width: int, height: int) -> None:
        if tuple(self.image_size) != (width, height):
            raise ValueError(f"{self.path}: image_size is {self.image_size[0]}x{self.image_size[1]}, the pair is "
                             f"{width}x{height}: a prior file's pixels must be the pair's")


def load_prior_file(path: Path) -> PriorFile:
    """Read an earlier calibration.json (Calibration.from_json) or an OpenCV YAML (K1, R, T, image_size).
    PriorFileError naming the file and the field otherwise."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise PriorFileError(f"{path}: cannot read the prior file ({err.strerror or err})") from err
    head = data.lstrip()[:16]
    if head.startswith(b"{"):
        return _from_calibration_json(path, data)
    if head.startswith(b"%YAML") or path.suffix.lower() in (".yaml", ".yml"):
        return _from_opencv_yaml(path)
    raise PriorFileError(f"{path}: not a calibration.json (a JSON object) or an OpenCV YAML (%YAML:1.0 ...)")


def _from_calibration_json(path: Path, data: bytes) -> PriorFile:
    try:
        text = data.decode("utf-8")
        cal = Calibration.from_json(text)
        record = json.loads(text).get("prior", None)
    except (UnicodeDecodeError, ValueError, TypeError) as err:
        raise PriorFileError(f"{path}: {err}") from err
    if record is not None and not isinstance(record, dict):
        raise PriorFileError(f"{path}: field 'prior' must map parameters to origins, got {record!r}")
    record = record or {}
    sources = {**cal.sources}
    values, notes, skipped = {}, [], []
    given = {**{p: (cal.params[p], cal.sigma[p]) for p in FILE_NAMES if p in cal.params},
             "yaw": (cal.yaw, cal.sigma_yaw), "roll": (cal.roll, cal.sigma_roll)}
    for name in FILE_NAMES:
        # a value the earlier run took from the generic prior alone (b's placeholder, f of a rectified pair, the
        # image centre) says nothing of the rig; without a record of its prior, a value from "prior" is unknown
        if sources.get(name) == "prior" and record.get(name, "generic") == "generic":
            skipped.append(name)
            continue
        mu, sigma = (float(v) for v in given[name])
        values[name] = (mu, sigma if sigma > 0 else fixed_sigma(mu))
    if record.get("aspect", "generic") != "generic":
        aspect = cal.params["fy"] / cal.params["fx"]
        values["aspect"] = (aspect, FILE_ASPECT_SIGMA * aspect)
    if cal.right_focal is not None:   # each camera had its own f: the ratio it measured
        ratio, sigma = cal.right_focal["ratio"], cal.right_focal["sigma_ratio"]
        values["focal_ratio"] = (ratio, sigma if sigma > 0 else fixed_sigma(ratio))
    if skipped:
        notes.append(f"{path}: {', '.join(skipped)} came from the generic prior there: not taken")
    return PriorFile(path, "calibration.json", values, tuple(int(v) for v in cal.image_size), notes)


def _from_opencv_yaml(path: Path) -> PriorFile:
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as err:
        raise PriorFileError(f"{path}: not a readable OpenCV YAML ({str(err).strip().splitlines()[-1]})") from err
    if not fs.isOpened():
        raise PriorFileError(f"{path}: not a readable OpenCV YAML")

    def matrix(name: str, shape: tuple) -> np.ndarray:
        node = fs.getNode(name)
        # a sequence ([width, height], as calibration.yaml writes image_size) or a matrix (as cv2 writes arrays)
        try:
            value = None if node.empty() else [node.at(i).real() for i in range(node.size())] if node.isSeq() \
                else node.mat()
        except cv2.error:   # a number or a text where a matrix belongs: OpenCV asserts rather than returning None
            raise PriorFileError(f"{path}: field '{name}' must be a matrix (!!opencv-matrix) or a sequence") from None
        if value is None:
            raise PriorFileError(f"{path}: field '{name}' is missing (K1, R, T and image_size are needed)")
        value = np.asarray(value, np.float64)
        if value.size != int(np.prod(shape)) or not np.all(np.isfinite(value)):
            raise PriorFileError(f"{path}: field '{name}' must be {'x'.join(map(str, shape))} finite numbers, got "
                                 f"{value.tolist()}")
        return value.reshape(shape)

    try:
        K, R, T = matrix("K1", (3, 3)), matrix("R", (3, 3)), matrix("T", (3,))
        size = matrix("image_size", (2,))
        K2 = None if fs.getNode("K2").empty() else fs.getNode("K2").mat()
        D1 = None if fs.getNode("D1").empty() else fs.getNode("D1").mat()
    finally:
        fs.release()
    fx, fy, px, py = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (fx > 0 and fy > 0) or abs(K[2, 2] - 1) > 1e-9 or abs(K[0, 1]) > 1e-9 * fx:
        raise PriorFileError(f"{path}: field 'K1' must be [[fx,0,px],[0,fy,py],[0,0,1]] with fx, fy > 0, got "
                             f"{K.tolist()}")
    if abs(np.linalg.det(R) - 1) > 1e-6 or np.abs(R @ R.T - np.eye(3)).max() > 1e-6:
        raise PriorFileError(f"{path}: field 'R' is not a rotation (R R^T = I, det R = 1)")
    b = float(np.linalg.norm(T))
    if not b > 0 or not all(v > 0 and v == int(v) for v in size):
        raise PriorFileError(f"{path}: field '{'T' if not b > 0 else 'image_size'}' must be "
                             f"{'a non-zero translation' if not b > 0 else 'two positive integers (width, height)'}")
    roll, pitch, yaw, t = camera.stereo_extrinsics_to_rig(camera.as_float64(R[None]), camera.as_float64(T[None]))
    t = t[0].numpy()
    angle = math.radians(YAML_SIGMA["angle_deg"])
    values = {"fx": (fx, YAML_SIGMA["f"] * fx), "fy": (fy, YAML_SIGMA["f"] * fy),
              "px": (px, YAML_SIGMA["principal_point"] * size[0]), "py": (py, YAML_SIGMA["principal_point"] * size[0]),
              "b": (b, YAML_SIGMA["b"] * b),
              **{n: (float(v), YAML_SIGMA["t"] * b) for n, v in zip(("tx", "ty", "tz"), t)},
              "pitch": (float(pitch[0]), angle), "yaw": (float(yaw[0]), angle), "roll": (float(roll[0]), angle),
              "aspect": (fy / fx, YAML_SIGMA["aspect"] * fy / fx)}
    notes = []
    if K2 is not None and np.shape(K2) == (3, 3) and np.all(np.isfinite(K2)) and K2[0, 0] > 0:
        ratio = float(K2[0, 0] / fx)   # the right camera's own f (its principal point: the solver shares K1's)
        if abs(ratio - 1.0) > 1e-9:   # K2's f is K1's: one f for both, as the file was written
            values["focal_ratio"] = (ratio, YAML_SIGMA["f"] * ratio)
        if not np.allclose(K2[:2, 2], K[:2, 2], rtol=1e-3, atol=1e-6):
            notes.append(f"{path}: K2's principal point differs from K1's: K1's is taken (two views cannot tell "
                         "the principal points apart from the rotation)")
    if D1 is not None and np.any(np.asarray(D1) != 0):
        notes.append(f"{path}: D1 is not zero: the lens is not taken as a prior, it is fitted again (--distortion)")
    return PriorFile(path, "OpenCV YAML", {k: (float(m), float(s)) for k, (m, s) in values.items()},
                     (int(size[0]), int(size[1])), notes)


# --- the layers ------------------------------------------------------------------------------------------------

@dataclass
class UserPriors:
    """The flags' values (Stated, or None where not given) and the prior file (or None)."""
    baseline: Stated | None = None
    focal: Stated | None = None
    fov: Stated | None = None
    aspect: Stated | None = None
    principal_point: tuple | None = None
    file: PriorFile | None = None
    focal_ratio: Stated | None = None

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "UserPriors":
        """From calibrate's parsed options; the prior file is read here (PriorFileError)."""
        try:
            file = load_prior_file(args.prior) if args.prior is not None else None
        except PriorFileError as err:
            raise PriorFileError(f"--prior {err}") from err
        return cls(args.baseline, args.focal, args.fov, args.aspect, args.principal_point, file, args.focal_ratio)

    def flags_layer(self, width: int) -> dict:
        """{name: (mu, sigma, origin)} of the flags, in the pixels of an image `width` wide."""
        layer = {}

        def put(name: str, stated: Stated, sigma: float | None = None, value: float | None = None):
            mu = stated.value if value is None else value
            layer[name] = (mu, fixed_sigma(mu) if stated.sigma is None else (stated.sigma if sigma is None else sigma),
                           stated.origin)

        if self.baseline is not None:
            put("b", self.baseline)
        if self.focal is not None:
            put("fx", self.focal)
        if self.fov is not None:   # fx = W / (2 tan(fov / 2)); d fx / d fov = W / (4 sin^2(fov / 2))
            half = math.radians(self.fov.value) / 2.0
            fx = float(camera.horizontal_fov_to_focal(camera.as_float64([2.0 * half]), camera.as_float64([width]))[0])
            sigma = None if self.fov.sigma is None else width / (4.0 * math.sin(half) ** 2) * math.radians(self.fov.sigma)
            put("fx", self.fov, sigma, fx)
        if self.aspect is not None:
            put("aspect", self.aspect)
        if self.focal_ratio is not None:
            put("focal_ratio", self.focal_ratio)
        if self.principal_point is not None:
            put("px", self.principal_point[0])
            put("py", self.principal_point[1])
        return layer

    def prior(self, network: dict | None, width: int, height: int) -> tuple[dict, dict]:
        """(prior for solver.solve, origins) of the layers: the network's (or None), the file's, the flags'."""
        layers = []
        if network is not None:
            layers.append({k: (*v, "network") for k, v in network.items()})
        if self.file is not None:
            self.file.check_size(width, height)
            layers.append({k: (*v, "file") for k, v in self.file.values.items()})
        layers.append(self.flags_layer(width))
        return compose(layers)

    @property
    def states_baseline(self) -> bool:
        """b comes from the user (the flag, or a prior file that gives it): the outputs are metric."""
        return self.baseline is not None or (self.file is not None and "b" in self.file.values)


def compose(layers: list[dict]) -> tuple[dict, dict]:
    """Layers {name: (mu, sigma, origin)}, lowest precedence first, into (prior {name: (mu, sigma)}, origins
    {name: origin} for every solver.PRIOR_NAMES and "aspect" where given; "generic" where no layer gives it)."""
    merged = {}
    for layer in layers:
        merged.update(layer)
    for name, (mu, sigma, origin) in merged.items():
        if origin not in PRIOR_ORIGINS:
            raise ValueError(f"prior {name!r}: unknown origin {origin!r}")
    level = lambda name: RANK[merged[name][2]] if name in merged else 0
    derived = None
    if max(level("fx"), level("aspect")) > level("fy"):   # fy follows fx at the aspect (solver.merge_prior)
        top = "fx" if level("fx") >= level("aspect") else "aspect"
        derived = merged[top][2]
        merged.pop("fy", None)
        if "aspect" not in merged:
            merged["fy"] = (*merged["fx"][:2], derived)
    prior = {k: (float(mu), float(sigma)) for k, (mu, sigma, _) in merged.items()}
    origins = {name: merged[name][2] if name in merged else "generic" for name in solver.PRIOR_NAMES}
    if derived is not None:
        origins["fy"] = derived
    for name in ("aspect", "focal_ratio"):
        if name in merged:
            origins[name] = merged[name][2]
    return prior, origins
