"""A user's stereo calibration and the files `pipeline calibrate` writes from it (docs/calibration-outputs.md).

Calibration is the solver's result, the input of every writer here:
    calibration.json   Calibration.to_json / from_json: the ten parameters with sigma and unit, yaw, roll, the model,
                       the fit's quality and flags
    calibration.yaml   write_opencv_yaml: cv2.FileStorage, stereoCalibrate's K1 D1 K2 D2 R T plus stereoRectify's
    camera.json        write_cityscapes_json: the rectified rig as a Cityscapes camera JSON (`pipeline ingest daimler`)
    calib.txt          write_kitti_calib: the rectified rig as KITTI's P0..P3 (and R0_rect)
    left_rect.png, right_rect.png   rectify_pair: the pair remapped by the rectification
    calibration.rrd, calibration.mcap   write_review: both cameras and the block-matching cloud (rectified_cloud)
write_all writes them all.

Convention: the left camera is the reference and W is its FLU frame (x forward, y left, z up). The right camera
has world_from_flu = camera.euler_to_rotation(roll, pitch, yaw) = R_z(yaw) R_y(pitch) R_x(roll) (R_y(pitch) when
yaw = roll = 0; pitch positive looks down) and centre t = (tx, ty, tz) in W, metres, b = |t|. Both share
K = [[fx,0,px],[0,fy,py],[0,0,1]] in pixels of the original image, pixel centres at integers; each camera's lens
distortion is OpenCV's (k1, k2, p1, p2, k3) (Calibration.distortion; None: distortion-free).
The rectification is cv2.stereoRectify's with transforms.RECTIFY_FLAGS and RECTIFY_ALPHA (transforms.stereo_rectify),
distortion included (the rectified images are distortion-free).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import uuid
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from matplotlib.path import Path as MplPath

from model import camera
from model.config import merge_settings
from model.parameters import PARAMS, UNITS
from pipeline.shards.writer import remove_temps, write_atomic, writer_gone
from pipeline.transforms import block_matching_disparity, stereo_rectify

FORMAT, VERSION = "stereocal.calibration", 1
MODELS = ("general", "rotation", "prior")   # two-view model the solver kept; "prior": no geometric fit
SOURCES = ("geometry", "prior", "geometry+prior", "fixed", "user", "prior file")   # "user": a flag's value with
                                            # its sigma; "prior file": --prior FILE's; "fixed": held (a flag without
                                            # a sigma, or px, py at the image centre)
PRIOR_ORIGINS = ("generic", "network", "file", "user", "fixed")   # where the prior on a parameter came from
ANGLES = ("yaw", "roll")                    # the right camera's other two angles, beside the ten parameters
COVARIANCE_NAMES = PARAMS + ANGLES          # the order of calibration.json's covariance
B_TOLERANCE = 1e-4                          # relative: b must be |t| (the solver gives both)
CONVENTION = ("W is the left camera's FLU frame (x forward, y left, z up, metres); the right camera has "
              "world_from_flu = R_z(yaw) R_y(pitch) R_x(roll) (pitch positive looks down) and centre (tx, ty, tz) in "
              "W, b = |t|; shared K = [[fx,0,px],[0,fy,py],[0,0,1]] in pixels of the original image (pixel centres "
              "at integers), each camera's lens distortion OpenCV's (k1, k2, p1, p2, k3) ('distortion'); d = fx b / "
              "depth of the reference pixel")
DISTORTION_MODEL = "opencv_radial"          # calibration.json's distortion: OpenCV's 5-vector, radial terms fitted
DISTORTION_COEFFICIENTS = ("k1", "k2", "p1", "p2", "k3")   # cv2's order (D1, D2)
DISTORTION_KEYS = ("left", "right", "sigma_left", "sigma_right")   # Calibration.distortion's; the sigmas optional
RIGHT_FOCAL_KEYS = ("fx", "fy", "sigma_fx", "sigma_fy", "ratio", "sigma_ratio")   # Calibration.right_focal's
# Settings of rectified_cloud; one comment per key.
CLOUD_DEFAULTS = {
    "sgbm": {"width_fraction": 0.25},   # overrides of transforms.SGBM_DEFAULTS: numDisparities = width / 4 (in steps
                                        # of 16, at most 256): a user's full-resolution pair needs more than the
                                        # ingest's small images, whose width / 2 would blind half of a large image
    "min_disparity_px": 1.0,            # px: farther points (one pixel of disparity or less) are too uncertain to show
    "min_texture": 2.0,                 # grey levels: pixels whose window varies less are dropped; SGBM's costs tie
                                        # on a uniform patch and its uniqueness test then passes any disparity
    "texture_window": 7,                # px, the window of that standard deviation
    "max_points": 1_000_000,            # a regular subsample beyond this, so the viewers' files stay small
    "max_pixels": 2_000_000,            # block matching runs on a copy of a larger rectified pair resized to this
                                        # many pixels: the cloud is for looking at (a 24 MP pair took 6 GB)
}
CLOUD_LIMITS = {"sgbm": None,   # a table of its own: transforms.SGBM_LIMITS
                "min_disparity_px": "[0, inf)", "min_texture": "[0, inf)", "texture_window": "[1, 101]",
                "max_points": "[1, inf)", "max_pixels": "[1000, inf)"}
REVIEW_PIXELS = 2_000_000   # calibration.rrd / .mcap show the images resized to at most this many pixels (a 24 MP
                            # pair wrote 200 MB of review files); calibration.json and left_rect.png are full size
KEPT_GAIN = 0.05          # share of the image the refitted rectified camera must keep beyond stereoRectify's
KEPT_WARN = 0.5           # a rectified pair that keeps less of the image than this is warned about
FRONT = 0.1               # least z of a unit-depth ray (cos of ~84 deg) that a rectified pinhole camera can frame
KEPT_SAMPLES = 64         # grid points along the image's longer side that measure the kept share
FILES = {"json": "calibration.json", "yaml": "calibration.yaml", "intrinsics": "intrinsics.yml",
         "extrinsics": "extrinsics.yml", "ros_left": "left.yaml", "ros_right": "right.yaml",
         "kalibr": "camchain.yaml", "colmap_cameras": "cameras.txt", "colmap_rig": "rig_config.json",
         "cityscapes": "camera.json", "kitti": "calib.txt", "kitti_raw": "calib_cam_to_cam.txt",
         "left_rect": "left_rect.png", "right_rect": "right_rect.png", "rrd": "calibration.rrd",
         "mcap": "calibration.mcap"}
HORIZONTAL_ONLY = ("ros_left", "ros_right", "cityscapes", "kitti", "kitti_raw")   # formats of a horizontal rig


def _finite(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
            or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return float(value)


@dataclass
class Calibration:
    """The calibration of one stereo pair (the solver's result): see the module docstring for the convention.

    params: the ten parameters (model.parameters.PARAMS), SI units, pitch in rad, pixels of the original image.
    sigma: their standard deviations, same keys and units. yaw, roll (rad) and sigma_yaw, sigma_roll: the right
    camera's other angles. image_size: (width, height) of the original images. model: MODELS. inliers: matches kept
    by the two-view model; sampson_rms_px: their Sampson RMS (None without a geometric fit). flags: e.g.
    f_unobservable, t_unobservable, b_from_prior, principal_point_fitted (default_sources reads them).
    reference_pixels: [(u, v)] of the right image (d's pixel first; d = fx b / depth along the right camera's axis).
    sources: per parameter (and yaw, roll), where it came from (SOURCES); missing keys follow default_sources.
    notes: what a user should know of the result. f_interval: f's 68 % interval (lo, hi) in px, or None;
    focal_profile: {"f": [...], "delta_cost": [...], "closed": bool} (the cost over f above its least), or None;
    prior: {name: origin} (PRIOR_ORIGINS) of every prior the solver saw (the ten parameters, yaw, roll, "aspect").
    distortion: each camera's lens distortion, {"left": [k1, k2, p1, p2, k3], "right": [...]} in OpenCV's model
    (cv2's D, of the original pixels), optionally "sigma_left", "sigma_right" (five each); None: distortion-free.
    right_focal: the right camera's own focal lengths, {"fx", "fy", "sigma_fx", "sigma_fy" (px), "ratio",
    "sigma_ratio" (f_right / f_left)}; None: both cameras have params' fx, fy (the principal point is shared).
    covariance: (12,12) nested lists over COVARIANCE_NAMES (the ten parameters, yaw, roll; their units), whose
    diagonal is sigma^2 of the reported sigmas; None: not known (an older file).
    """
    params: dict
    sigma: dict
    image_size: tuple
    model: str = "general"
    yaw: float = 0.0
    roll: float = 0.0
    sigma_yaw: float = 0.0
    sigma_roll: float = 0.0
    inliers: int = 0
    sampson_rms_px: float | None = None
    flags: dict = field(default_factory=dict)
    reference_pixels: list = field(default_factory=list)
    sources: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)
    f_interval: tuple | None = None
    focal_profile: dict | None = None
    prior: dict = field(default_factory=dict)
    distortion: dict | None = None
    right_focal: dict | None = None
    covariance: list | None = None

    def validate(self) -> "Calibration":
        """Raise ValueError naming the field at fault; returns self."""
        for name, values in (("params", self.params), ("sigma", self.sigma)):
            if not isinstance(values, dict):
                raise ValueError(f"{name} must be a dict of the ten parameters, got {type(values).__name__}")
            missing, extra = [p for p in PARAMS if p not in values], sorted(set(values) - set(PARAMS))
            if missing or extra:
                raise ValueError(f"{name}: missing {missing}, unknown {extra} (expected {list(PARAMS)})")
            for p in PARAMS:
                v = _finite(values[p], f"{name}['{p}']")
                if name == "sigma" and v < 0:
                    raise ValueError(f"sigma['{p}'] must be >= 0, got {v}")
        for name in ("yaw", "roll", "sigma_yaw", "sigma_roll"):
            if _finite(getattr(self, name), name) < 0 and name.startswith("sigma"):
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for p in ("fx", "fy", "b"):
            if self.params[p] <= 0:
                raise ValueError(f"params['{p}'] must be positive, got {self.params[p]}")
        size = tuple(self.image_size) if isinstance(self.image_size, (tuple, list)) else ()
        if len(size) != 2 or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v > 0
                                     for v in size):
            raise ValueError(f"image_size must be (width, height), two positive integers, got {self.image_size!r}")
        if self.model not in MODELS:
            raise ValueError(f"model must be one of {MODELS}, got {self.model!r}")
        if isinstance(self.inliers, bool) or not isinstance(self.inliers, (int, np.integer)) or self.inliers < 0:
            raise ValueError(f"inliers must be an integer >= 0, got {self.inliers!r}")
        if self.sampson_rms_px is not None and _finite(self.sampson_rms_px, "sampson_rms_px") < 0:
            raise ValueError(f"sampson_rms_px must be >= 0, got {self.sampson_rms_px}")
        for name in ("flags", "sources"):
            if not isinstance(getattr(self, name), dict):
                raise ValueError(f"{name} must be a dict, got {type(getattr(self, name)).__name__}")
        bad = {k: v for k, v in self.flags.items() if not isinstance(k, str) or not isinstance(v, (bool, np.bool_))}
        if bad:
            raise ValueError(f"flags must map names to booleans, got {bad}")
        for i, uv in enumerate(self.reference_pixels):
            if len(uv) != 2:
                raise ValueError(f"reference_pixels[{i}] must be (u, v), got {uv!r}")
            _finite(uv[0], f"reference_pixels[{i}][0]"), _finite(uv[1], f"reference_pixels[{i}][1]")
        bad = {k: v for k, v in self.sources.items() if k not in PARAMS + ANGLES or v not in SOURCES}
        if bad:
            raise ValueError(f"sources: {bad}: keys must be parameters or {ANGLES}, values one of {SOURCES}")
        if self.f_interval is not None:
            if not isinstance(self.f_interval, (tuple, list)) or len(self.f_interval) != 2:
                raise ValueError(f"f_interval must be (lo, hi) px or None, got {self.f_interval!r}")
            lo, hi = (_finite(v, f"f_interval[{i}]") for i, v in enumerate(self.f_interval))
            if not 0 < lo <= hi:
                raise ValueError(f"f_interval must be 0 < lo <= hi, got {self.f_interval!r}")
        if self.focal_profile is not None:
            profile = self.focal_profile
            if not isinstance(profile, dict) or set(profile) != {"f", "delta_cost", "closed"} \
                    or not all(isinstance(profile[k], (list, tuple)) for k in ("f", "delta_cost")) \
                    or len(profile["f"]) != len(profile["delta_cost"]) or not isinstance(profile["closed"], bool):
                raise ValueError("focal_profile must be {'f': [...], 'delta_cost': [...] (as long), 'closed': bool} "
                                 "or None")
            for key in ("f", "delta_cost"):
                for i, v in enumerate(profile[key]):
                    if v is not None:
                        _finite(v, f"focal_profile['{key}'][{i}]")
        if not isinstance(self.prior, dict):
            raise ValueError(f"prior must be a dict {{name: origin}}, got {type(self.prior).__name__}")
        bad = {k: v for k, v in self.prior.items()
               if k not in PARAMS + ANGLES + ("aspect", "focal_ratio") or v not in PRIOR_ORIGINS}
        if bad:
            raise ValueError(f"prior: {bad}: keys must be parameters, {ANGLES}, 'aspect' or 'focal_ratio', values one "
                             f"of {PRIOR_ORIGINS}")
        self._validate_distortion()
        self._validate_right_focal()
        self._validate_covariance()
        length = math.sqrt(sum(self.params[n] ** 2 for n in ("tx", "ty", "tz")))
        if abs(length - self.params["b"]) > B_TOLERANCE * self.params["b"]:
            raise ValueError(f"params['b'] = {self.params['b']} m must equal |t| = |(tx, ty, tz)| = {length} m "
                             f"(relative tolerance {B_TOLERANCE})")
        return self

    def _validate_distortion(self) -> None:
        if self.distortion is None:
            return
        if not isinstance(self.distortion, dict) or not {"left", "right"} <= set(self.distortion) \
                or set(self.distortion) - set(DISTORTION_KEYS):
            raise ValueError(f"distortion must be None or {{'left': [5], 'right': [5]}} (optionally "
                             f"'sigma_left', 'sigma_right'), got {self.distortion!r}")
        for key, values in self.distortion.items():
            if not isinstance(values, (list, tuple, np.ndarray)) or len(values) != len(DISTORTION_COEFFICIENTS):
                raise ValueError(f"distortion['{key}'] must be five numbers {DISTORTION_COEFFICIENTS}, got {values!r}")
            for name, v in zip(DISTORTION_COEFFICIENTS, values):
                if _finite(v, f"distortion['{key}'] {name}") < 0 and key.startswith("sigma"):
                    raise ValueError(f"distortion['{key}'] {name} must be >= 0, got {v}")

    def _validate_right_focal(self) -> None:
        if self.right_focal is None:
            return
        if not isinstance(self.right_focal, dict) or set(self.right_focal) != set(RIGHT_FOCAL_KEYS):
            raise ValueError(f"right_focal must be None or {{{', '.join(RIGHT_FOCAL_KEYS)}}}, got {self.right_focal!r}")
        for key in RIGHT_FOCAL_KEYS:
            v = _finite(self.right_focal[key], f"right_focal['{key}']")
            sigma = key.startswith("sigma")
            if v < 0 or (v == 0 and not sigma):
                raise ValueError(f"right_focal['{key}'] must be {'>= 0' if sigma else '> 0'}, got {v}")

    def _validate_covariance(self) -> None:
        if self.covariance is None:
            return
        C = np.asarray(self.covariance, np.float64) if isinstance(self.covariance, (list, tuple, np.ndarray)) else None
        n = len(COVARIANCE_NAMES)
        if C is None or C.shape != (n, n) or not np.all(np.isfinite(C)) or np.abs(C - C.T).max() > 1e-9 * (
                np.abs(C).max() + 1e-300):
            raise ValueError(f"covariance must be a finite symmetric {n}x{n} matrix over {list(COVARIANCE_NAMES)}")
        sigma = np.array([self.sigma[p] for p in PARAMS] + [self.sigma_yaw, self.sigma_roll])
        if np.abs(np.sqrt(np.clip(np.diag(C), 0.0, None)) - sigma).max() > 1e-6 * (sigma.max() + 1e-300):
            raise ValueError("covariance: its diagonal must be the sigmas squared (sigma, sigma_yaw, sigma_roll)")

    def D(self, eye: str) -> np.ndarray:
        """cv2's distortion coefficients (5,) of camera `eye` ("left", "right"): zeros without a distortion."""
        return np.zeros(5) if self.distortion is None else np.asarray(self.distortion[eye], np.float64).reshape(5)

    def _distortion_json(self) -> dict:
        """calibration.json's "distortion": the same block for every calibration (zeros, fitted false: none)."""
        d = self.distortion or {}
        coeffs = lambda key: None if key not in d and key.startswith("sigma") else [
            float(v) for v in d.get(key, np.zeros(5))]
        return {"model": DISTORTION_MODEL, "coefficients": list(DISTORTION_COEFFICIENTS),
                **{key: coeffs(key) for key in DISTORTION_KEYS}, "fitted": self.distortion is not None}

    def to_json(self) -> str:
        """calibration.json's text (docs/calibration-outputs.md#calibrationjson)."""
        self.validate()
        sources = {**default_sources(self.model, self.flags), **self.sources}
        entry = lambda name, value, sigma: {"value": float(value), "sigma": float(sigma),
                                            "unit": UNITS.get(name, "rad"), "source": sources[name]}   # yaw, roll: rad
        data = {"format": FORMAT, "version": VERSION, "convention": CONVENTION,
                "image_size": {"width": int(self.image_size[0]), "height": int(self.image_size[1])},
                "parameters": {p: entry(p, self.params[p], self.sigma[p]) for p in PARAMS},
                "yaw": entry("yaw", self.yaw, self.sigma_yaw), "roll": entry("roll", self.roll, self.sigma_roll),
                "model": self.model, "inliers": int(self.inliers),
                "sampson_rms_px": None if self.sampson_rms_px is None else float(self.sampson_rms_px),
                "flags": {k: bool(v) for k, v in sorted(self.flags.items())},
                "reference_pixels": [[float(u), float(v)] for u, v in self.reference_pixels],
                "reference_depth_m": self.reference_depth,
                "f_interval_px": None if self.f_interval is None else [float(v) for v in self.f_interval],
                "focal_profile": None if self.focal_profile is None else {
                    "f": [None if v is None else float(v) for v in self.focal_profile["f"]],
                    "delta_cost": [None if v is None else float(v) for v in self.focal_profile["delta_cost"]],
                    "closed": bool(self.focal_profile["closed"])},
                "prior": {k: str(v) for k, v in self.prior.items()},
                "distortion": self._distortion_json(),
                "right_camera": None if self.right_focal is None else {
                    "fx": {"value": float(self.right_focal["fx"]), "sigma": float(self.right_focal["sigma_fx"]),
                           "unit": "px"},
                    "fy": {"value": float(self.right_focal["fy"]), "sigma": float(self.right_focal["sigma_fy"]),
                           "unit": "px"},
                    "focal_ratio": {"value": float(self.right_focal["ratio"]),
                                    "sigma": float(self.right_focal["sigma_ratio"]), "unit": "1"}},
                "covariance": None if self.covariance is None else {
                    "names": list(COVARIANCE_NAMES), "units": [UNITS.get(n, "rad") for n in COVARIANCE_NAMES],
                    "matrix": [[float(v) for v in row] for row in self.covariance]},
                "stereo_extrinsics": self._stereo_extrinsics_json(),
                "rectification": rectification_summary(self),
                "notes": [str(n) for n in self.notes]}
        return json.dumps(data, indent=1) + "\n"

    def _stereo_extrinsics_json(self) -> dict:
        R, T = stereo_extrinsics(self)
        return {"convention": "x_right_opt = R x_left_opt + T (OpenCV's stereoCalibrate, optical frames, metres)",
                "R": [[float(v) for v in row] for row in R], "T": [float(v) for v in T]}

    @property
    def reference_depth(self) -> float | None:
        """Metres: the depth of the first reference pixel along the right camera's axis, fx b / d (None when d <= 0)."""
        d = self.params["d"]
        return float(self.params["fx"] * self.params["b"] / d) if d > 0 else None

    @classmethod
    def from_json(cls, text: str) -> "Calibration":
        """Inverse of to_json; raises ValueError naming the field at fault."""
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise ValueError(f"calibration.json is not JSON: {err}") from err
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise ValueError(f"calibration.json: 'format' must be {FORMAT!r}")
        if data.get("version") != VERSION:
            raise ValueError(f"calibration.json: version {data.get('version')!r} is not {VERSION}")

        def get(*keys):
            node = data
            for k in keys:
                if not isinstance(node, dict) or k not in node:
                    raise ValueError(f"calibration.json: field '{'.'.join(keys)}' is missing")
                node = node[k]
            return node

        params = {p: get("parameters", p, "value") for p in PARAMS}
        sigma = {p: get("parameters", p, "sigma") for p in PARAMS}
        sources = {p: get("parameters", p, "source") for p in PARAMS}
        sources.update({a: get(a, "source") for a in ANGLES})
        interval = data.get("f_interval_px")   # the last three: not in files written before they were added
        return cls(params=params, sigma=sigma, image_size=(get("image_size", "width"), get("image_size", "height")),
                   model=get("model"), yaw=get("yaw", "value"), roll=get("roll", "value"),
                   sigma_yaw=get("yaw", "sigma"), sigma_roll=get("roll", "sigma"), inliers=get("inliers"),
                   sampson_rms_px=get("sampson_rms_px"), flags=get("flags"),
                   reference_pixels=[tuple(uv) for uv in get("reference_pixels")], sources=sources,
                   notes=list(data.get("notes", [])),
                   f_interval=None if interval is None else tuple(interval) if isinstance(interval, list) else interval,
                   focal_profile=data.get("focal_profile"), prior=data.get("prior") or {},
                   distortion=_distortion_from_json(data.get("distortion")),
                   right_focal=_right_focal_from_json(data.get("right_camera")),
                   covariance=(data.get("covariance") or {}).get("matrix")).validate()


def _right_focal_from_json(block) -> dict | None:
    """Calibration.right_focal of calibration.json's "right_camera" (None: one focal length, or an older file)."""
    if block is None:
        return None
    try:
        return {"fx": block["fx"]["value"], "sigma_fx": block["fx"]["sigma"], "fy": block["fy"]["value"],
                "sigma_fy": block["fy"]["sigma"], "ratio": block["focal_ratio"]["value"],
                "sigma_ratio": block["focal_ratio"]["sigma"]}
    except (KeyError, TypeError) as err:
        raise ValueError(f"calibration.json: 'right_camera' needs fx, fy and focal_ratio, each with value and "
                         f"sigma (missing {err})") from err


def _distortion_from_json(block) -> dict | None:
    """Calibration.distortion of calibration.json's "distortion" (None: not written, before it was, or not fitted)."""
    if block is None or (isinstance(block, dict) and block.get("fitted") is False):
        return None
    if not isinstance(block, dict) or block.get("model") != DISTORTION_MODEL:
        raise ValueError(f"calibration.json: 'distortion.model' must be {DISTORTION_MODEL!r}")
    return {key: list(block[key]) for key in DISTORTION_KEYS if block.get(key) is not None}


def default_sources(model: str, flags: dict) -> dict:
    """Where each parameter came from when the solver does not say: the prior carries what two views cannot see
    (b always; f for a rectified pair; t and d for a pure rotation), px, py stay at the prior's image centre unless
    flags["principal_point_fitted"]."""
    if model == "prior":
        out = {p: "prior" for p in PARAMS + ANGLES}
    else:
        no_t = model == "rotation" or bool(flags.get("t_unobservable"))
        out = {"fx": "prior" if flags.get("f_unobservable") else "geometry", "b": "prior",
               "d": "prior" if no_t else "geometry", "pitch": "geometry", "yaw": "geometry", "roll": "geometry",
               # the direction of t from the geometry, its length b from the prior
               **{n: "prior" if no_t else "geometry+prior" for n in ("tx", "ty", "tz")}}
        out["fy"] = out["fx"]
    fitted = bool(flags.get("principal_point_fitted"))
    out.update({p: ("geometry" if fitted and model != "prior" else "fixed") for p in ("px", "py")})
    return out


# --- the rig, through model/camera.py (numpy wrappers) ------------------------------------------------------------

def intrinsics(cal: Calibration, eye: str = "left") -> np.ndarray:
    """K (3,3) of camera `eye` ("left", "right"): the right one has its own focal lengths where right_focal says."""
    focal = cal.right_focal if eye == "right" and cal.right_focal is not None else cal.params
    values = (focal["fx"], focal["fy"], cal.params["px"], cal.params["py"])
    return camera.intrinsics_matrix(*camera.as_float64([[v] for v in values]))[0].numpy()


def right_orientation(cal: Calibration) -> np.ndarray:
    """world_from_flu (3,3) of the right camera: R_z(yaw) R_y(pitch) R_x(roll)."""
    roll, pitch, yaw = camera.as_float64([[cal.roll], [cal.params["pitch"]], [cal.yaw]])
    return camera.euler_to_rotation(roll, pitch, yaw)[0].numpy()


def right_centre(cal: Calibration) -> np.ndarray:
    return np.array([cal.params[n] for n in ("tx", "ty", "tz")], np.float64)


def stereo_extrinsics(cal: Calibration) -> tuple[np.ndarray, np.ndarray]:
    """stereoCalibrate's R (3,3) and T (3,) metres: x_right_opt = R x_left_opt + T."""
    R, T = camera.rig_stereo_extrinsics(camera.as_float64(right_orientation(cal)[None]),
                                        camera.as_float64(right_centre(cal)[None]))
    return R[0].numpy(), T[0].numpy()


def rig_cameras(cal: Calibration) -> dict:
    """{"left", "right": (K, world_from_optical (3,3), centre (3,))} in W, as the viewers place cameras."""
    level = camera.optical_to_world_rotation(camera.as_float64(np.eye(3)[None]))[0].numpy()
    posed = camera.optical_to_world_rotation(camera.as_float64(right_orientation(cal)[None]))[0].numpy()
    return {"left": (intrinsics(cal), level, np.zeros(3)),
            "right": (intrinsics(cal, "right"), posed, right_centre(cal))}


@dataclass
class Rectification:
    """cv2.stereoRectify's result for a calibration: x_rect = R1 x_left_opt (R2 for the right camera); P1, P2
    project points given in the left rectified frame; Q maps (u, v, disparity, 1) of the left rectified view to
    that frame. K: the original left camera's intrinsics (K2 the right one's); size: (width, height) of the
    rectified images (the original size)."""
    K: np.ndarray
    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    size: tuple
    D1: np.ndarray = field(default_factory=lambda: np.zeros(5))   # cv2's distortion of the left original camera
    D2: np.ndarray = field(default_factory=lambda: np.zeros(5))   # ... and of the right one
    K2: np.ndarray | None = None                                  # the right camera's K (None: K)
    refitted: bool = False                                        # P1, P2, Q refitted to keep the images

    @property
    def horizontal(self) -> bool:
        """stereoRectify aligns rows (horizontal baseline) or, for a mostly vertical baseline, columns."""
        return abs(self.P2[0, 3]) >= abs(self.P2[1, 3])

    def maps(self, eye: str) -> tuple[np.ndarray, np.ndarray]:
        """cv2.remap's maps (float32 x, y) from the rectified view of `eye` ("left", "right") to its original image."""
        R, P, D = (self.R1, self.P1, self.D1) if eye == "left" else (self.R2, self.P2, self.D2)
        K = self.K if eye == "left" or self.K2 is None else self.K2
        return cv2.initUndistortRectifyMap(K, D, R, P, self.size, cv2.CV_32FC1)

    def valid(self, eye: str) -> np.ndarray:
        """(H,W) bool: rectified pixels of `eye` interpolated from its original image alone (all four bilinear
        neighbours inside it; the others blend in the black border)."""
        mapx, mapy = self.maps(eye)
        return (mapx >= 0) & (mapx <= self.size[0] - 1) & (mapy >= 0) & (mapy <= self.size[1] - 1)

    @property
    def baseline(self) -> float:
        """Metres between the rectified centres along the rectified x axis (b for a horizontal rig)."""
        return float(-self.P2[0, 3] / self.P2[0, 0])

    def kept_share(self, samples: int = KEPT_SAMPLES) -> float:
        """The share of the original left image that the rectified pair keeps: of a grid of its pixels, those that
        land inside the rectified left frame where the rectified right view has content too (that pixel of it
        comes from inside the right original). What a stereo matcher of the rectified pair can use."""
        rect = cv2.undistortPoints(_grid(self.size, samples)[:, None], self.K, self.D1, R=self.R1, P=self.P1)[:, 0]
        inside = lambda uv, size: (uv[:, 0] >= 0) & (uv[:, 0] <= size[0] - 1) & (uv[:, 1] >= 0) & (
            uv[:, 1] <= size[1] - 1)
        # the right view at those rectified pixels: its rays (P2's K' inverted, R2 undone) into the right original
        K_rect = self.P2[:, :3]
        rays = np.c_[rect, np.ones(len(rect))] @ np.linalg.inv(K_rect).T @ self.R2
        seen = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), self.K if self.K2 is None else self.K2,
                                 self.D2)[0][:, 0]
        return float(np.mean(inside(rect, self.size) & inside(seen, self.size) & (rays[:, 2] > 0)))


def rectification(cal: Calibration) -> Rectification:
    """The rectification of the calibration's pair: stereoRectify's (zero disparity, RECTIFY_ALPHA), or where
    another rectified camera keeps KEPT_GAIN more of the images (Rectification.kept_share), the same rotations R1,
    R2 with the shared rectified camera fitted to what both views see (_refitted): a converged or strongly rotated
    pair (a CVGL rig pitched 15 deg, its right camera 0.2 m ahead) otherwise has its principal point pushed off
    the frame and keeps a fifth of the image; OpenCV's alpha > -1 does not help there (its focal length even turns
    negative)."""
    cal.validate()
    key = json.dumps([cal.params, cal.yaw, cal.roll, list(cal.image_size), cal.distortion, cal.right_focal],
                     sort_keys=True, default=float)
    cached = getattr(cal, "_rectification", None)   # every writer asks; the choice costs ~10 ms
    if cached is not None and cached[0] == key:
        rect = cached[1]
    else:
        rect = _chosen_rectification(cal)
        cal._rectification = (key, rect)
    if rect.horizontal and rect.baseline < 0:
        raise ValueError(f"params['ty'] = {cal.params['ty']} m: the right camera sits to the left of the left one "
                         "(W's y points left): the images are swapped; give LEFT first")
    return rect


def _chosen_rectification(cal: Calibration) -> Rectification:
    R, T = stereo_extrinsics(cal)
    D1, D2 = cal.D("left"), cal.D("right")
    K1, K2 = intrinsics(cal), intrinsics(cal, "right")
    size = tuple(int(v) for v in cal.image_size)
    rect = Rectification(K1, *stereo_rectify(K1, R, T, size, D1, D2, K2)[:5], size, D1, D2, K2)
    refitted = _refitted(rect)
    return refitted if refitted is not None and refitted.kept_share() > rect.kept_share() + KEPT_GAIN else rect


def _grid(size: tuple, samples: int) -> np.ndarray:
    """(N,2) pixel centres of a regular grid over an image of `size`, `samples` along its longer side."""
    w, h = size
    step = max(w, h) / samples
    xs, ys = np.meshgrid(np.arange(step / 2, w, step), np.arange(step / 2, h, step))
    return np.stack([xs.ravel(), ys.ravel()], -1)


def _rays(rect: Rectification, eye: str, pixels: np.ndarray) -> np.ndarray:
    """(N,3) rays of an original camera's pixels in its rectified frame (undistorted, rotated by R1 or R2)."""
    K, D, R = (rect.K, rect.D1, rect.R1) if eye == "left" else (rect.K if rect.K2 is None else rect.K2, rect.D2,
                                                               rect.R2)
    normalised = cv2.undistortPoints(pixels[:, None].astype(np.float64), K, D)[:, 0]
    return np.c_[normalised, np.ones(len(normalised))] @ R.T


def _refitted(rect: Rectification, samples: int = KEPT_SAMPLES) -> Rectification | None:
    """rect with the shared rectified camera (f', cx, cy of both P, zero disparity kept) chosen to frame what both
    views see: the left image's samples whose rays fall inside the right image's outline (at infinity, where zero
    disparity puts both at one pixel), their box fitted to the frame, f' at most stereoRectify's. None where the
    views share nothing in front of both cameras."""
    w, h = rect.size
    grid = _grid(rect.size, samples)
    left = _rays(rect, "left", grid)
    edge = np.linspace(0.0, 1.0, samples)
    outline = np.concatenate([np.c_[edge * (w - 1), np.zeros(samples)],
                              np.c_[np.full(samples, w - 1.0), edge * (h - 1)],
                              np.c_[edge[::-1] * (w - 1), np.full(samples, h - 1.0)],
                              np.c_[np.zeros(samples), edge[::-1] * (h - 1)]])
    right = _rays(rect, "right", outline)
    right, left = right[right[:, 2] > FRONT], left[left[:, 2] > FRONT]   # rays beyond ~84 deg: no pinhole image
    if len(right) < 3 or len(left) == 0:
        return None
    points = left[:, :2] / left[:, 2:]
    both = points[MplPath(right[:, :2] / right[:, 2:]).contains_points(points)]
    if len(both) < 0.01 * len(grid):
        return None
    lo, hi = both.min(0), both.max(0)
    f_old, cx_old, cy_old = rect.P1[0, 0], rect.P1[0, 2], rect.P1[1, 2]
    f = min((w - 1) / max(hi[0] - lo[0], 1e-12), (h - 1) / max(hi[1] - lo[1], 1e-12), f_old)
    cx, cy = (w - 1) / 2 - f * (lo[0] + hi[0]) / 2, (h - 1) / 2 - f * (lo[1] + hi[1]) / 2
    s = f / f_old
    A = np.array([[s, 0, cx - s * cx_old], [0, s, cy - s * cy_old], [0, 0, 1]])   # old rectified pixel -> new
    B = np.array([[s, 0, 0, cx - s * cx_old], [0, s, 0, cy - s * cy_old], [0, 0, s, 0], [0, 0, 0, 1]])   # (u,v,d,1)
    # Q of the new pixels, scaled back to OpenCV's form ([0,0] = 1, [2,3] = f', [3,2] = -1/Tx)
    return replace(rect, P1=A @ rect.P1, P2=A @ rect.P2, Q=s * rect.Q @ np.linalg.inv(B), refitted=True)


def rectification_summary(cal: Calibration) -> dict | None:
    """calibration.json's "rectification": how the rectified camera was chosen, the share of the left image the
    rectified pair keeps, its focal length and its ratio to the original's (None: no rectification, a swapped
    pair)."""
    try:
        rect = rectification(cal)
    except ValueError:
        return None
    return {"method": "refitted" if rect.refitted else "stereoRectify", "kept_share": round(rect.kept_share(), 4),
            "focal_px": float(rect.P1[0, 0]), "focal_scale": float(rect.P1[0, 0] / rect.K[0, 0]),
            "axis": "rows" if rect.horizontal else "columns"}


def placeholder_note(cal: Calibration) -> str:
    """The files' words where b is the generic prior's (flag b_placeholder; b_from_prior is set on every
    calibration, a stated baseline's too), else ""."""
    return ("lengths (T, the P's last column) have the placeholder baseline's scale (no --baseline given): scale "
            "them by your b" if cal.flags.get("b_placeholder") else "")


def require_horizontal(rect: Rectification, what: str) -> None:
    if not rect.horizontal:
        raise ValueError(f"{what} describes a horizontal rig; this baseline is mostly vertical (|ty| < |tz|), which "
                         "stereoRectify rectifies by columns")


# --- the files --------------------------------------------------------------------------------------------------

def replace_from_tmp(path: Path, write) -> Path:
    """write(tmp) then rename: readers never see a partial file; the temporary name keeps the suffix (cv2 reads
    the format from it)."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    write(tmp)
    os.replace(tmp, path)
    return path


def write_calibration_json(cal: Calibration, path: Path) -> Path:
    write_atomic(Path(path), cal.to_json().encode())
    return Path(path)


def check_images(cal: Calibration, left: np.ndarray, right: np.ndarray) -> None:
    """8-bit BGR (H,W,3) or grey (H,W) images of the calibration's size; ValueError naming the one at fault."""
    for name, image in (("left image", left), ("right image", right)):
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or not (
                image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
            raise ValueError(f"{name} must be an 8-bit BGR (H,W,3) or grey (H,W) array, got "
                             f"{getattr(image, 'dtype', type(image).__name__)} {getattr(image, 'shape', '')}")
    if left.shape[:2] != right.shape[:2]:
        raise ValueError(f"right image is {right.shape[1]}x{right.shape[0]}, left image is "
                         f"{left.shape[1]}x{left.shape[0]}: the images must have the same size")
    if (left.shape[1], left.shape[0]) != tuple(cal.image_size):
        raise ValueError(f"left image is {left.shape[1]}x{left.shape[0]}, image_size is {tuple(cal.image_size)}")


def _bgr(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image


def rectify_pair(cal: Calibration, left: np.ndarray, right: np.ndarray,
                 rect: Rectification | None = None) -> tuple[np.ndarray, np.ndarray, Rectification]:
    """The pair remapped by the rectification (bilinear, black outside the original image): (left_rect, right_rect,
    rect), the images BGR of the original size."""
    cal.validate()
    check_images(cal, left, right)
    rect = rect or rectification(cal)
    views = [cv2.remap(_bgr(image), *rect.maps(eye), cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
             for eye, image in (("left", left), ("right", right))]
    return views[0], views[1], rect


def rectified_cloud(left_rect: np.ndarray, right_rect: np.ndarray, rect: Rectification,
                    settings: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Coloured points of the rectified pair: StereoSGBM (transforms.block_matching_disparity with
    CLOUD_DEFAULTS["sgbm"]) on the left rectified view, cv2.reprojectImageTo3D with Q, moved into W
    (camera.rectified_points_to_world). Returns (points (N,3) float32 in W, colors (N,3) uint8 RGB of the left
    rectified view); empty for a vertical rig (rows are not aligned) or when nothing matches."""
    s = merge_settings(CLOUD_DEFAULTS, settings, CLOUD_LIMITS, "cloud")
    empty = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
    if not rect.horizontal:
        return empty
    scale = min(1.0, math.sqrt(s["max_pixels"] / (left_rect.shape[0] * left_rect.shape[1])))
    if scale < 1.0:
        left_rect, right_rect = (_resized(image, scale) for image in (left_rect, right_rect))
    disparity = block_matching_disparity(left_rect, right_rect, "right", s["sgbm"])
    # only pixels that saw the scene (the rectified view's black border is no surface) and have texture
    window = (int(s["texture_window"]),) * 2
    valid = rect.valid("left").astype(np.uint8)
    valid = valid if scale == 1.0 else cv2.resize(valid, left_rect.shape[1::-1], interpolation=cv2.INTER_NEAREST)
    inside = cv2.erode(valid, np.ones(window, np.uint8)) > 0   # the border: no texture
    grey = cv2.cvtColor(left_rect, cv2.COLOR_BGR2GRAY).astype(np.float32)
    variance = cv2.boxFilter(grey * grey, -1, window) - cv2.boxFilter(grey, -1, window) ** 2
    textured = variance >= s["min_texture"] ** 2
    vs, us = np.nonzero(np.isfinite(disparity) & (disparity >= s["min_disparity_px"]) & inside & textured)
    if s["max_points"] and len(vs) > s["max_points"]:
        keep = np.linspace(0, len(vs) - 1, int(s["max_points"])).astype(np.int64)   # regular, deterministic
        vs, us = vs[keep], us[keep]
    if not len(vs):
        return empty
    if scale == 1.0:
        rect_points = cv2.reprojectImageTo3D(np.nan_to_num(disparity, nan=0.0), rect.Q)[vs, us].astype(np.float64)
    else:   # Q of the full-size pair on each pixel's full-size (u, v, d): pixel centres at integers
        sx, sy = (full / small for full, small in zip(rect.size, left_rect.shape[1::-1]))
        uvd1 = np.stack([(us + 0.5) * sx - 0.5, (vs + 0.5) * sy - 0.5, disparity[vs, us] * sx, np.ones(len(us))], -1)
        homogeneous = uvd1 @ rect.Q.T
        rect_points = homogeneous[:, :3] / homogeneous[:, 3:]
    world = camera.rectified_points_to_world(camera.as_float64(rect_points[None]), camera.as_float64(rect.R1[None]),
                                             camera.as_float64(np.eye(3)[None]),
                                             camera.as_float64(np.zeros((1, 3))))[0].numpy()
    return world.astype(np.float32), np.ascontiguousarray(left_rect[vs, us, ::-1])


def _resized(image: np.ndarray, scale: float) -> np.ndarray:
    """image resized by about `scale` (a whole number of pixels each way), INTER_AREA."""
    size = (max(1, round(image.shape[1] * scale)), max(1, round(image.shape[0] * scale)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def _png(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()


def write_review(cal: Calibration, left: np.ndarray, right: np.ndarray, out: Path,
                 cloud: tuple | None = None) -> dict:
    """calibration.rrd (rerun) and calibration.mcap (Foxglove) in folder `out`: both cameras at their poses in W
    with their images, and the coloured cloud (rectified_cloud's, or `cloud` = (points, colors) when given).
    Returns {"rrd": path, "mcap": path}."""
    from viz.mcap_writer import McapCalibration
    from viz.rerun_writer import RerunCalibration
    cal.validate()
    check_images(cal, left, right)
    rect = rectification(cal)
    if cloud is None:
        cloud = rectified_cloud(*rectify_pair(cal, left, right, rect)[:2], rect)
    text = cal.to_json()
    # the viewers' images at most REVIEW_PIXELS, each camera's K and P for the image it is shown with
    scale = min(1.0, math.sqrt(REVIEW_PIXELS / (left.shape[0] * left.shape[1])))
    shown = {eye: image if scale == 1.0 else _resized(image, scale)
             for eye, image in (("left", left), ("right", right))}
    size = shown["left"].shape[1::-1]
    S = np.diag([size[0] / left.shape[1], size[1] / left.shape[0], 1.0])
    S[:2, 2] = (S[0, 0] - 1) / 2, (S[1, 1] - 1) / 2    # pixel centres at integers: u' = sx (u + 0.5) - 0.5
    cameras = {eye: (S @ K, *pose) for eye, (K, *pose) in rig_cameras(cal).items()}
    rig = {"size": tuple(size), "cameras": cameras, "points": cloud[0], "colors": cloud[1],
           "images": {eye: _png(image) for eye, image in shown.items()}, "text": text,
           "rectified": {"left": (rect.R1, S @ rect.P1), "right": (rect.R2, S @ rect.P2)},
           "distortion": {"left": rect.D1, "right": rect.D2}}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    recording_id = str(uuid.uuid4())
    summary = json.loads(text)
    metadata = {"recording_id": recording_id, "model": cal.model, "inliers": cal.inliers,
                "sampson_rms_px": cal.sampson_rms_px, "image_size": list(cal.image_size), "points": len(cloud[0]),
                **{p: summary["parameters"][p]["value"] for p in PARAMS}, "yaw": cal.yaw, "roll": cal.roll}
    for opened in (lambda: RerunCalibration(out / FILES["rrd"], recording_id),
                   lambda: McapCalibration(out / FILES["mcap"], metadata)):
        writer = None
        try:
            writer = opened()
            writer.write(rig)
            writer.close()
        except BaseException:   # SIGTERM's SystemExit too, at any point (the writer's own set-up or close
            # included): nothing stands under the final name and the partial file goes
            if writer is not None:
                with contextlib.suppress(Exception):
                    writer.close(commit=False)
            remove_temps(out, {os.getpid()}.__contains__)   # also one opened before the writer was returned
            raise
    return {"rrd": out / FILES["rrd"], "mcap": out / FILES["mcap"]}


def write_all(cal: Calibration, left: np.ndarray, right: np.ndarray, out_dir: Path) -> dict:
    """Every file of docs/calibration-outputs.md into out_dir (FILES); returns {key of FILES: path}. A rig whose
    baseline is mostly vertical gets none of HORIZONTAL_ONLY's files (those formats are horizontal) and no cloud: a
    warning says so. Bad input (images of different sizes, non-finite parameters, ...) raises ValueError naming
    the field before anything is written."""
    from pipeline.formats import cityscapes, colmap, kalibr, kitti, opencv, ros   # they import this module

    cal.validate()
    check_images(cal, left, right)
    rect = rectification(cal)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    remove_temps(out, writer_gone, lambda name: name in FILES.values())   # an earlier calibrate's, SIGKILLed
    writers = {"json": write_calibration_json, "yaml": opencv.write_opencv_yaml,
               "intrinsics": opencv.write_intrinsics, "extrinsics": opencv.write_extrinsics,
               "kalibr": kalibr.write_camchain, "colmap_cameras": colmap.write_cameras,
               "colmap_rig": colmap.write_rig_config,
               "ros_left": lambda c, p: ros.write_camera_info(c, p, "left"),
               "ros_right": lambda c, p: ros.write_camera_info(c, p, "right"),
               "cityscapes": cityscapes.write_cityscapes_json, "kitti": kitti.write_kitti_calib,
               "kitti_raw": kitti.write_kitti_raw_calib}
    if not rect.horizontal:
        warnings.warn(f"{out}: vertical baseline: no {', '.join(FILES[k] for k in HORIZONTAL_ONLY)} or point "
                      "cloud (those describe horizontal rigs)", stacklevel=2)
    kept, scale = rect.kept_share(), rect.P1[0, 0] / rect.K[0, 0]
    if kept < KEPT_WARN or scale < KEPT_WARN:
        warnings.warn(f"the rectified pair keeps {100 * kept:.0f} % of the left image at {scale:.2f} x its focal "
                      "length: the baseline is far from square to the cameras' axes (one camera ahead of the other, "
                      "or turned), which a planar rectification cannot keep; the calibration itself is not "
                      "affected", stacklevel=2)
    paths = {key: write(cal, out / FILES[key]) for key, write in writers.items()
             if rect.horizontal or key not in HORIZONTAL_ONLY}
    left_rect, right_rect, _ = rectify_pair(cal, left, right, rect)
    for key, image in (("left_rect", left_rect), ("right_rect", right_rect)):
        write_atomic(out / FILES[key], _png(image))
        paths[key] = out / FILES[key]
    paths.update(write_review(cal, left, right, out, cloud=rectified_cloud(left_rect, right_rect, rect)))
    return paths
