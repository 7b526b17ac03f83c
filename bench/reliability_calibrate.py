"""Hand-made bad and careless inputs against `pipeline calibrate` (a pair, a folder of pairs, rig mode), printed as
JSON counts. Run by hand, not as a test (each case is one calibrate in a subprocess, 3-15 s each; about 600 cases,
40 minutes with --jobs 2 on two shared cores, most of it each command's import of torch):

    .venv/bin/python bench/reliability_calibrate.py [--code DIR] [--jobs 2] [--only NAME,...] [--verbose]
        [--markdown] [--cache DIR] [--keep DIR]

or, from Python, `run(code, jobs, only, verbose)` -> the same counts (and with verbose every case's result).
Printed: a JSON object {code, imported, truth, config_keys, cases, counts: {class: n}, failures, seconds} (with
--verbose also "results", and a table of case and class before it; --markdown: a markdown table of case, finding,
outcome). --list prints the cases.

--code: the checkout whose `pipeline` runs (PYTHONPATH of the subprocesses; default this one), so the same cases
measure an older commit (the JSON's "imported" says which pipeline/__init__.py the subprocesses imported).
--only: comma-separated case names; a name ending in "*" is a prefix ("single:png_*", "config:*").
--cache: the renders (made once, at start-up, by this checkout's `pipeline synth cvgl` at 160 px, seeds 5 and 9,
and `pipeline synth rig` at 320x240, 2 rigs of 4 frames, with a 160x120 copy of each rig that most rig cases use, to
halve their cost; plus a reference calibration of the base pair, two MJPG videos of the small rig 0 and a torch file
that is not a checkpoint) are kept in this folder and reused, so that runs against two checkouts see the same
images (default: a temporary folder). --keep: keep every case's folder (inputs, outputs, stderr) there.
--jobs: cases run at once (2 at most on a small machine).

Every case runs in a fresh temporary folder: its inputs are copied from the cache and damaged with numpy, cv2,
struct and zlib (a PNG's IHDR, a JPEG's EXIF APP1 segment are written by hand), then `python -m pipeline.cli
calibrate ...` runs in that folder with PYTHONPATH=--code, a memory limit (RLIMIT_AS 12 GiB: a decompression bomb
must not take the machine), SIGINT at its default action, OMP_NUM_THREADS=1, a tag in its environment (its
descendants inherit it) and a timeout.
The truth of a rendered CVGL pair is pipeline.demo._truth of this checkout (the ingest's conversion of params.txt;
checked against (S/2)/tan(fov/2) at start-up, the formula used where the import fails); a rig's is truth.json's.

Each case's outcome is exactly one of:

  ok             worked as expected: a good input calibrated (exit 0, the files written and complete, values finite,
                 the image size the input's, fx within 50 % of the truth or flagged f_unobservable / f_weak, a pair
                 that cannot show f (the right image a shifted or noisy copy of the left) flagged f_unobservable, a
                 prior-only result only with --allow-prior-only and flagged prior_only; in a folder every pair
                 calibrated)
  clean_error    refused: exit status non-zero, no traceback, stderr names the file, the option or the config key at
                 fault (a run stopped by SIGINT / SIGTERM / SIGKILL: non-zero (death by the signal sent counts),
                 no traceback, nothing partial under a final name; temporary files left are only noted)
  clean_skip     a folder (or rig) run: the bad pair (frame) rejected, named in stderr and in OUT/rejects.json, the
                 other pairs calibrated (as for ok), no calibration.json beside the reject, exit status 1

and the failures, the first that applies in this order:

  hang           the command did not end within CASE_TIMEOUT_S
  data_lost      an input file (or a user's file in --out) changed or gone, or a partial output under a final name
                 (calibration.rrd / .mcap / .json / .png / .parquet incomplete) after a kill
  traceback      stderr holds "Traceback" (or a fatal error), or the command died of a signal it was not sent
  orphan         a process of the command (found by its tag) still alive 3 s after it ended
  silent_wrong   exit 0 on a bad input, or a wrong or implausible result: fx > 50 % off without f_unobservable /
                 f_weak, a confident fx of a pair that cannot show f, a pair silently dropped (neither calibrated nor
                 rejected), duplicate pair names, a stale calibration.json beside a rejects.json that lists its pair,
                 a prior-only result without the flag, a config or option value that is NaN / 0 / negative accepted,
                 the exit status not the documented one (0 all, 1 some, 2 none), frames of another rig fitted
  unnamed_error  refused (non-zero, no traceback) without naming the file, option or key at fault
  refused_good   a good input refused (a 12-bit PNG, an EXIF-turned JPEG, a good pair beside a bad one)
  skipped        not run here (needs a non-root user: chmod-based cases)
  bench_error    the bench itself failed on the case (its exception in the detail): not the command's

A Case names the outcomes it accepts (expect); whatever else happens is a finding. build_cases() is the list: add a
Case to extend it. The config cases are enumerated from the DEFAULTS of pipeline/calibrate.py, pipeline/matching.py,
model/solver/config.py and pipeline/rig.py of the checkout under test (hard-coded names where the import fails):
NaN, 0, a negative number, inf and a string for every numeric key (0 and inf are fine for the keys in ZERO_FINE and
INF_FINE, where they are an off switch or a harmless extreme).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shutil
import signal
import stat
import struct
import subprocess
import sys
import tempfile
import threading
import time
import unicodedata
import uuid
import zlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from reliability_runtime import TAG, _comm, tagged_processes   # bench/: one home for the process tags

ROOT = Path(__file__).resolve().parents[1]
CASE_TIMEOUT_S = 120             # a command still running after this is a hang
ORPHAN_WAIT_S = 3.0              # a tagged process alive this long after the command ended is an orphan
MEMORY_LIMIT = 12 << 30          # RLIMIT_AS of each command (two at once stay within a 24 GiB machine)
SPARSE_BYTES = 3 << 30           # the multi-GB sparse x.png
SIZE = 160                       # the CVGL renders' size
RIG_SIZE = (320, 240)
SMALL_RIG = (RIG_SIZE[0] // 2, RIG_SIZE[1] // 2)   # most rig cases use a half-size copy of the render
FX_TOLERANCE = 0.5               # |fx / truth - 1| beyond this needs f_unobservable or f_weak
ANGLE_TOLERANCE_DEG = 10.0       # the EXIF cases: pitch, yaw, roll within this of the truth (not a 90-degree roll)
BASE, GOOD2, UNRELATED = "s5e1", "s9e0", "s9e1"   # the pair most cases damage, the good pair beside it in a folder,
                                                  # a pair of another render
CLASSES = ("ok", "clean_error", "clean_skip", "hang", "data_lost", "traceback", "orphan", "silent_wrong",
           "unnamed_error", "refused_good", "skipped")
FINE = ("ok", "clean_error", "clean_skip")
REQUIRED = ("calibration.json", "calibration.yaml", "intrinsics.yml", "extrinsics.yml", "camchain.yaml",
            "cameras.txt", "calibration.rrd", "calibration.mcap")
ERROR, OK, SKIP = ("clean_error",), ("ok",), ("clean_skip",)
EITHER = ("ok", "clean_error")


# --- images, written by hand where cv2 cannot ----------------------------------------------------------------

def enc(image: np.ndarray, ext: str = ".png", params=()) -> bytes:
    ok, buf = cv2.imencode(ext, image, list(params))
    if not ok:
        raise RuntimeError(f"cv2 cannot encode {ext}")
    return buf.tobytes()


PNG_SIG = b"\x89PNG\r\n\x1a\n"


def chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def ihdr(width: int, height: int, depth: int, colour: int) -> bytes:
    return chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, 0))


def png(array: np.ndarray, colour: int | None = None, palette: bytes | None = None) -> bytes:
    """A PNG of an (H,W) or (H,W,C) array in PNG's channel order (grey, grey+alpha, RGB, RGBA; uint8 or uint16)."""
    a = np.asarray(array)
    a = a[:, :, None] if a.ndim == 2 else a
    h, w, ch = a.shape
    depth = 16 if a.dtype == np.uint16 else 8
    colour = {1: 0, 2: 4, 3: 2, 4: 6}[ch] if colour is None else colour
    data = a.astype(">u2") if depth == 16 else a.astype(np.uint8)
    rows = b"".join(b"\x00" + data[y].tobytes() for y in range(h))
    return (PNG_SIG + ihdr(w, h, depth, colour) + (chunk(b"PLTE", palette) if palette else b"")
            + chunk(b"IDAT", zlib.compress(rows, 6)) + chunk(b"IEND", b""))


def png_declared(width: int, height: int, rows: int = 1) -> bytes:
    """A PNG whose IHDR declares width x height RGB, with the data of `rows` rows only."""
    co = zlib.compressobj(6)
    body = b"".join(co.compress(b"\x00" + bytes(3 * width)) for _ in range(rows)) + co.flush()
    return PNG_SIG + ihdr(width, height, 8, 2) + chunk(b"IDAT", body) + chunk(b"IEND", b"")


def png_bomb(side: int) -> bytes:
    """A complete, valid grey PNG of side x side zeros: a few hundred kB that decode to side^2 bytes."""
    co = zlib.compressobj(9)
    row = bytes(side + 1)
    body = b"".join(co.compress(row) for _ in range(side)) + co.flush()
    return PNG_SIG + ihdr(side, side, 8, 0) + chunk(b"IDAT", body) + chunk(b"IEND", b"")


def png_bilevel(grey: np.ndarray) -> bytes:
    bits = (grey > np.median(grey)).astype(np.uint8)
    rows = b"".join(b"\x00" + np.packbits(bits[y]).tobytes() for y in range(bits.shape[0]))
    return (PNG_SIG + ihdr(bits.shape[1], bits.shape[0], 1, 0) + chunk(b"IDAT", zlib.compress(rows))
            + chunk(b"IEND", b""))


def png_palette(bgr: np.ndarray) -> bytes:
    rgb = bgr[:, :, ::-1].astype(np.uint16)
    index = ((rgb[:, :, 0] >> 5) << 5 | (rgb[:, :, 1] >> 5) << 2 | (rgb[:, :, 2] >> 6)).astype(np.uint8)
    palette = b"".join(bytes(((i >> 5) * 36, ((i >> 2) & 7) * 36, (i & 3) * 85)) for i in range(256))
    return png(index, colour=3, palette=palette)


def rgb(bgr: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(bgr[:, :, ::-1])


def grey(bgr: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)


def exif_app1(orientation: int | None, garbage: bool = False) -> bytes:
    """A JPEG APP1 segment: Exif, a little-endian TIFF header and one IFD entry, Orientation (0x0112) = value."""
    if garbage:
        payload = b"Exif\x00\x00" + bytes(np.random.default_rng(1).integers(0, 256, 60, dtype=np.uint8))
    else:
        tiff = (b"II*\x00" + struct.pack("<I", 8) + struct.pack("<H", 1)
                + struct.pack("<HHIHH", 0x0112, 3, 1, orientation, 0) + struct.pack("<I", 0))
        payload = b"Exif\x00\x00" + tiff
    return b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload


def jpeg_exif(upright: np.ndarray, orientation: int, garbage: bool = False) -> bytes:
    """A JPEG whose pixels are stored turned so that a viewer honouring the orientation tag shows `upright`."""
    turn = {1: 0, 3: 2, 6: 1, 8: -1}[orientation]   # np.rot90's k: the stored image is the upright one turned back
    data = enc(np.ascontiguousarray(np.rot90(upright, turn)), ".jpg", (cv2.IMWRITE_JPEG_QUALITY, 95))
    return data[:2] + exif_app1(orientation, garbage) + data[2:]


def garbage(n: int = 400, seed: int = 0) -> bytes:
    return bytes(np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8))


def shifted(image: np.ndarray, dx: float, dy: float = 0.0) -> np.ndarray:
    """The image moved by (dx, dy) px (the right image of an ideal rectified pair: dx < 0), edges replicated."""
    m = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(image, m, (image.shape[1], image.shape[0]), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)


def turned(image: np.ndarray, degrees: float, scale: float = 1.0) -> np.ndarray:
    h, w = image.shape[:2]
    m = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), degrees, scale)
    return cv2.warpAffine(image, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def noisy(image: np.ndarray, sigma: float, seed: int = 0) -> np.ndarray:
    noise = np.random.default_rng(seed).normal(0, sigma, image.shape)
    return np.clip(image.astype(np.float64) + noise, 0, 255).astype(np.uint8)


def resized(image: np.ndarray, w: int, h: int) -> np.ndarray:
    small = w * h < image.shape[0] * image.shape[1]
    return cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if small else cv2.INTER_CUBIC)


# --- the cache: renders, truth, a reference calibration ------------------------------------------------------

def case_env(code: Path, tag: str = "") -> dict:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(PYTHONPATH=str(code), PYTHONHASHSEED="0", OMP_NUM_THREADS="1", **({TAG: tag} if tag else {}))
    return env


def pipeline_cli(code: Path, cwd: Path, *args, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *map(str, args)], cwd=cwd, env=case_env(code),
                          capture_output=True, text=True, errors="replace", timeout=timeout)


TRUTH_SCRIPT = """
import json, sys
from pathlib import Path
from pipeline.demo import _truth
print(json.dumps({p: _truth(Path(p), int(sys.argv[1])) for p in sys.argv[2:]}))
"""

KEYS_SCRIPT = """
import importlib, json
out = {}
for table, module in (("", "pipeline.calibrate"), ("matching", "pipeline.matching"),
                      ("solver", "model.solver.config"), ("rig", "pipeline.rig")):
    try:
        out[table] = importlib.import_module(module).DEFAULTS
    except Exception as err:
        out[table] = None
print(json.dumps(out, default=list))
"""

TORCH_SCRIPT = """
import sys, torch
torch.save({"model": {"weight": torch.zeros(2)}, "epoch": "three"}, sys.argv[1])
"""


@dataclass
class Cache:
    root: Path
    truth: dict            # pair -> the ten parameters (demo._truth), rig<i> -> truth.json's rig
    truth_source: str
    pairs: dict = field(default_factory=dict)   # pair -> (left, right) BGR arrays

    def pair(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        left, right = self.pairs[name]
        return left.copy(), right.copy()

    def fx(self, name: str) -> float:
        return self.truth[name]["fx"]

    def rig(self, i: int, full: bool = False) -> Path:
        """Rig i's folder: the render (full) or its half-size copy (160x120)."""
        return self.root / ("rigs" if full else "rigs_small") / f"rig_{i:04d}"

    def rig_fx(self, i: int, full: bool = False) -> float:
        return self.truth[f"rig{i}"]["fx"] * (1.0 if full else 0.5)   # (u + 0.5) / 2 - 0.5: fx halves exactly


def make_cache(root: Path, render_code: Path = ROOT) -> Cache:
    """The renders and what the cases share, made once (cache.json marks a complete cache)."""
    root.mkdir(parents=True, exist_ok=True)
    if not (root / "cache.json").exists():
        steps = [("synth", "cvgl", "--out", "cv5", "--episodes", "4", "--frames", "1", "--size", SIZE, "--seed", "5",
                  "--quiet"),
                 ("synth", "cvgl", "--out", "cv9", "--episodes", "2", "--frames", "1", "--size", SIZE, "--seed", "9",
                  "--quiet"),
                 ("synth", "rig", "--out", "rigs", "--rigs", "2", "--frames", "4", "--width", RIG_SIZE[0],
                  "--height", RIG_SIZE[1], "--quiet")]
        for step in steps:
            r = pipeline_cli(render_code, root, *step)
            if r.returncode != 0:
                raise SystemExit(f"render {' '.join(map(str, step))} failed:\n{r.stderr[-3000:]}")
        pairs = {}
        for seed in (5, 9):
            for params in sorted((root / f"cv{seed}").glob("*/episode_*/params.txt"),
                                 key=lambda p: p.parent.name):
                name = f"s{seed}e{int(params.parent.name.split('_')[1])}"
                pairs[name] = {"left": str((params.parent / "LeftRGB_000000.png").relative_to(root)),
                               "right": str((params.parent / "RightRGB_000000.png").relative_to(root)),
                               "params": str(params.relative_to(root))}
        truth, source = _truths(root, pairs, render_code)
        for i in (0, 1):
            truth[f"rig{i}"] = json.loads((root / "rigs" / f"rig_{i:04d}" / "truth.json").read_text())["rig"]
        for i in (0, 1):   # a half-size copy of each rig (160x120: rig mode's cases at half the cost)
            for frame in sorted((root / "rigs" / f"rig_{i:04d}").glob("frame_*")):
                small = root / "rigs_small" / f"rig_{i:04d}" / frame.name
                small.mkdir(parents=True, exist_ok=True)
                for side in ("left", "right"):
                    image = cv2.imread(str(frame / f"{side}.png"))
                    cv2.imwrite(str(small / f"{side}.png"), resized(image, RIG_SIZE[0] // 2, RIG_SIZE[1] // 2))
        ref = pipeline_cli(render_code, root, "calibrate", pairs[BASE]["left"], pairs[BASE]["right"], "--out", "ref",
                           "--baseline", "0.12", "--quiet")
        if ref.returncode != 0:
            raise SystemExit(f"the reference calibration failed:\n{ref.stderr[-3000:]}")
        subprocess.run([sys.executable, "-c", TORCH_SCRIPT, str(root / "not_a_checkpoint.pt")], check=True,
                       env=case_env(render_code))
        for side in ("left", "right"):
            writer = cv2.VideoWriter(str(root / f"{side}.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 5, SMALL_RIG)
            for frame in sorted((root / "rigs_small" / "rig_0000").glob("frame_*")):
                writer.write(cv2.imread(str(frame / f"{side}.png")))
            writer.release()
        (root / "cache.json").write_text(json.dumps({"pairs": pairs, "truth": truth, "truth_source": source},
                                                    indent=1))
    meta = json.loads((root / "cache.json").read_text())
    cache = Cache(root, meta["truth"], meta["truth_source"])
    for name, files in meta["pairs"].items():
        cache.pairs[name] = (cv2.imread(str(root / files["left"])), cv2.imread(str(root / files["right"])))
    return cache


def _truths(root: Path, pairs: dict, code: Path) -> tuple[dict, str]:
    """{pair: truth} by pipeline.demo._truth (the ingest's conversion), checked against fx = (S/2)/tan(fov/2);
    the formula (fx only) where the import fails."""
    formula = {}
    for name, meta in pairs.items():
        fov = float((root / meta["params"]).read_text().split("fov:")[1].split()[0])
        formula[name] = (SIZE / 2.0) / math.tan(math.radians(fov) / 2.0)
    r = subprocess.run([sys.executable, "-c", TRUTH_SCRIPT, str(SIZE), *(m["params"] for m in pairs.values())],
                       cwd=root, env=case_env(code), capture_output=True, text=True)
    if r.returncode != 0:
        return {n: {"fx": f} for n, f in formula.items()}, "formula (S/2)/tan(fov/2): pipeline.demo._truth failed"
    by_path = json.loads(r.stdout)
    truth = {name: by_path[meta["params"]] for name, meta in pairs.items()}
    off = [n for n in truth if abs(truth[n]["fx"] / formula[n] - 1) > 1e-6]
    return truth, "pipeline.demo._truth" + (f" (differs from (S/2)/tan(fov/2) for {off})" if off else
                                            ", equal to (S/2)/tan(fov/2)")


# --- the cases ----------------------------------------------------------------------------------------------

@dataclass
class Case:
    name: str
    finding: str                     # what kind of input (the markdown table's column)
    setup: Callable                  # (d, cache) -> fill: builds the inputs under d; "{x}" of args filled from it
    args: list                       # calibrate's arguments (cwd d); the outputs go to d/out unless fill["out"]
    expect: tuple                    # the outcomes that are fine here (ok, clean_error, clean_skip)
    mode: str = "single"             # single (one pair in OUT), folder (OUT/<pair>/), rig, or special
    names: tuple = ()                # a clean error names each of these (a string, or a tuple of alternatives)
    run: Callable | None = None      # special: (case, d, cache, code, logs) -> result dict
    non_root: bool = False           # needs a user that file modes bind (chmod 000)
    quiet: bool = True               # --quiet added


def w(d: Path, rel, data) -> None:
    """Write `data` (bytes, or a callable(path) that makes the entry) at d/rel (rel: str or bytes)."""
    path = os.path.join(os.fsencode(d), os.fsencode(rel))
    os.makedirs(os.path.dirname(path), exist_ok=True)
    if callable(data):
        data(path)
    else:
        with open(path, "wb") as f:
            f.write(data)


def spec_of(c: Cache, name: str, **extra) -> dict:
    left, _ = c.pairs[name]
    return {"truth": c.fx(name), "size": (left.shape[1], left.shape[0]), **extra}


def write_pair(d: Path, c: Cache, name: str, stem: str = "good", folder: str = "in", ext: str = ".png") -> dict:
    left, right = c.pair(name)
    w(d, f"{folder}/{stem}_left{ext}", enc(left, ext))
    w(d, f"{folder}/{stem}_right{ext}", enc(right, ext))
    return {"left": f"{folder}/{stem}_left{ext}", "right": f"{folder}/{stem}_right{ext}", "name": f"{stem}_left",
            "role": "good", **spec_of(c, name)}


PAIR_ARGS = ["{left}", "{right}", "--out", "{out}"]
FOLDER_ARGS = ["in", "--out", "{out}"]


def good_single(name: str = BASE, **extra) -> Callable:
    def setup(d, c):
        p = write_pair(d, c, name, "p")
        return {"left": p["left"], "right": p["right"], "out": "out", "pair": {**p, **extra}}
    return setup


# Damages of one pair: make(cache) -> {"left": bytes | callable | None (BASE's), "right": ..., "lext", "rext",
# "truth", "size", "flag_f", "check", "allow_prior_only"}; each becomes a single case and (folder=True) a folder case
# beside a good pair.

@dataclass
class Damage:
    name: str
    finding: str
    make: Callable
    expect: tuple                    # the single case's fine outcomes
    fault: str = "either"            # the file a clean error names: left, right, either
    folder: bool = False             # also as a folder case


def both(fn, ext=".png", **spec):
    def make(c):
        left, right = c.pair(BASE)
        return {"left": fn(left), "right": fn(right), "lext": ext, "rext": ext, **spec}
    return make


def one(side: str, fn, ext=".png", **spec):
    """BASE with one image through fn, the other as PNG; both named with the extension ext (so that a folder pairs
    them: cv2 reads a file by its content)."""
    def make(c):
        left, right = c.pair(BASE)
        out = {"left": enc(left), "right": enc(right), "lext": ext, "rext": ext, **spec}
        out[side] = fn(left if side == "left" else right)
        return out
    return make


def pair_from(fn, **spec):
    """fn(cache) -> (left array, right array), both PNG."""
    def make(c):
        left, right = fn(c)
        return {"left": enc(left), "right": enc(right), "lext": ".png", "rext": ".png", **spec}
    return make


def make_file(fn):
    """A left or right entry made by fn(path) (a folder, a link, a sparse file)."""
    return fn


def sparse(path: bytes) -> None:
    with open(path, "wb") as f:
        f.truncate(SPARSE_BYTES)


def truncate_half(data: bytes) -> bytes:
    return data[: len(data) // 2]


def flip_idat(data: bytes) -> bytes:
    i = data.index(b"IDAT") + 40
    return data[:i] + bytes([data[i] ^ 0xFF]) + data[i + 1:]


def zero_middle(data: bytes) -> bytes:
    return data[:40] + bytes(len(data) - 60) + data[-20:]


def jpeg_corrupt_middle(data: bytes) -> bytes:
    b = bytearray(data)
    for i in range(len(b) // 2, len(b) // 2 + 64, 4):
        b[i] ^= 0x5A
    return bytes(b)


def exif_check(c: Cache, size=(SIZE, 120)):
    """calibration.json of an upright 160x120 crop of BASE: the size upright, pitch / yaw / roll near the truth."""
    truth = c.truth[BASE]

    def check(cal: dict) -> str:
        got = (cal["image_size"]["width"], cal["image_size"]["height"])
        if got != size:
            return (f"image_size {got[0]}x{got[1]}: the stored (turned) pixels, not the upright image "
                    f"{size[0]}x{size[1]}")
        angles = {"pitch": (cal["parameters"]["pitch"]["value"], truth["pitch"]), "yaw": (cal["yaw"]["value"], 0.0),
                  "roll": (cal["roll"]["value"], 0.0)}
        off = {k: math.degrees(v - t) for k, (v, t) in angles.items() if abs(math.degrees(v - t)) > ANGLE_TOLERANCE_DEG}
        return f"angles off the truth by {', '.join(f'{k} {v:+.1f} deg' for k, v in off.items())}" if off else ""
    return check


def crop(image):
    return np.ascontiguousarray(image[20:140])


def exif_pair(orientation_left, orientation_right, garbage_exif=False):
    def make(c):
        left, right = (crop(i) for i in c.pair(BASE))
        lj = jpeg_exif(left, orientation_left, garbage_exif) if orientation_left else enc(left, ".jpg")
        rj = jpeg_exif(right, orientation_right, garbage_exif) if orientation_right else enc(right, ".jpg")
        return {"left": lj, "right": rj, "lext": ".jpg", "rext": ".jpg", "size": (SIZE, 120), "check": exif_check(c)}
    return make


def damages() -> list[Damage]:
    out = []
    # image sizes: both images made small (from BASE), 15 px wide, 1-row, one image much larger than the other
    for side in (1, 2, 3, 5, 8, 12, 15, 16, 24, 31, 40):
        out.append(Damage(f"size_{side}x{side}", "image size",
                          both(lambda im, s=side: enc(resized(im, s, s)), truth_scale=side / SIZE,
                               size=(side, side)), EITHER, folder=side in (1, 15, 40)))
    for wh in ((15, SIZE), (SIZE, 15), (SIZE, 1), (1, SIZE), (SIZE, 2), (40, 1), (SIZE, 4)):
        out.append(Damage(f"size_{wh[0]}x{wh[1]}", "image size",
                          both(lambda im, wh=wh: enc(resized(im, *wh)), truth_scale=wh[0] / SIZE, size=wh), EITHER,
                          folder=wh in ((15, SIZE), (SIZE, 1))))
    out.append(Damage("size_both_1280", "image size (large, valid)",
                      both(lambda im: enc(resized(im, 1280, 1280)), truth_scale=8.0, size=(1280, 1280)), OK))
    for name, side, wh in (("right_10x_larger", "right", (1600, 1600)), ("right_much_smaller", "right", (16, 16)),
                           ("left_4x_larger", "left", (640, 640)), ("right_one_px_wider", "right", (161, SIZE)),
                           ("right_transposed", "right", (120, SIZE))):
        out.append(Damage(name, "sizes differ", one(side, lambda im, wh=wh: enc(resized(im, *wh))), ERROR,
                          folder=name in ("right_10x_larger", "right_one_px_wider")))
    out.append(Damage("both_non_square_transposed", "sizes differ",
                      lambda c: {"left": enc(resized(c.pair(BASE)[0], SIZE, 120)),
                                 "right": enc(resized(c.pair(BASE)[1], 120, SIZE)), "lext": ".png", "rext": ".png"},
                      ERROR))
    # blank and featureless content
    const = lambda v: (lambda im: enc(np.full_like(im, v)))
    for name, side, fn in (("left_black", "left", const(0)), ("left_white", "left", const(255)),
                           ("right_grey", "right", const(128)),
                           ("left_one_pixel_off", "left", lambda im: enc(np.pad(np.full((159, 160, 3), 90, np.uint8),
                                                                                ((0, 1), (0, 0), (0, 0)),
                                                                                constant_values=91))),
                           ("left_noise_std1", "left",
                            lambda im: enc(noisy(np.full_like(im, 120), 1.0)))):
        out.append(Damage(f"blank_{name}", "blank / constant image", one(side, fn), ERROR, fault=side,
                          folder=name in ("left_black", "right_grey")))
    out.append(Damage("blank_both_grey", "blank / constant image", both(const(128)), ERROR, folder=True))
    ramp = np.tile(np.linspace(0, 255, SIZE, dtype=np.float64)[None, :, None], (SIZE, 1, 3)).astype(np.uint8)
    out.append(Damage("gradient_both", "featureless image",
                      pair_from(lambda c: (ramp, np.clip(ramp.astype(np.int16) + 6, 0, 255).astype(np.uint8))), ERROR))
    out.append(Damage("noise_unrelated_both", "featureless image",
                      pair_from(lambda c: (noisy(np.full((SIZE, SIZE, 3), 128, np.uint8), 60, 1),
                                           noisy(np.full((SIZE, SIZE, 3), 128, np.uint8), 60, 2))), ERROR))
    # bit depth, pixel types, channels, formats
    out += [
        Damage("png16_12bit_both", "12-bit in a 16-bit PNG",
               both(lambda im: png(rgb(im).astype(np.uint16) * 16)), OK, folder=True),
        Damage("png16_12bit_left", "12-bit in a 16-bit PNG",
               one("left", lambda im: png(rgb(im).astype(np.uint16) * 16)), OK),
        Damage("png16_12bit_grey_both", "12-bit in a 16-bit PNG",
               both(lambda im: png(grey(im).astype(np.uint16) * 16)), OK),
        Damage("png16_full_both", "16-bit PNG", both(lambda im: png(rgb(im).astype(np.uint16) * 257)), OK),
        Damage("png16_full_right", "16-bit PNG", one("right", lambda im: png(rgb(im).astype(np.uint16) * 257)), OK),
        Damage("tiff_float32_unit_both", "float TIFF",
               both(lambda im: enc(im.astype(np.float32) / 255.0, ".tiff"), ext=".tiff"), EITHER, folder=True),
        Damage("tiff_float32_255_both", "float TIFF",
               both(lambda im: enc(im.astype(np.float32), ".tiff"), ext=".tiff"), EITHER),
        Damage("tiff_float32_nan_left", "float TIFF",
               one("left", lambda im: enc(np.where(im > 200, np.nan, im / 255.0).astype(np.float32), ".tiff"),
                   ext=".tiff"), EITHER, fault="left"),
        Damage("tiff_uint8_both", "TIFF", both(lambda im: enc(im, ".tiff"), ext=".tiff"), OK),
        Damage("tiff_uint16_both", "TIFF", both(lambda im: enc(im.astype(np.uint16) * 257, ".tiff"), ext=".tiff"), OK),
        Damage("grey_1ch_both", "channels", both(lambda im: png(grey(im))), OK),
        Damage("grey_1ch_left_colour_right", "channels", one("left", lambda im: png(grey(im))), OK),
        Damage("grey_alpha_2ch_both", "channels (grey+alpha)",
               both(lambda im: png(np.dstack([grey(im), np.full(im.shape[:2], 255, np.uint8)]))), OK, folder=True),
        Damage("grey_alpha_16bit_both", "channels (grey+alpha)",
               both(lambda im: png(np.dstack([grey(im), np.full(im.shape[:2], 255, np.uint8)]).astype(np.uint16)
                                   * 257)), OK),
        Damage("rgba_4ch_both", "channels", both(lambda im: png(np.dstack([rgb(im), np.full(im.shape[:2], 255,
                                                                                               np.uint8)]))), OK),
        Damage("rgba_transparent_both", "channels",
               both(lambda im: png(np.dstack([rgb(im), np.zeros(im.shape[:2], np.uint8)]))), EITHER),
        Damage("palette_both", "channels (palette)", both(png_palette), OK),
        Damage("bilevel_1bit_both", "channels (1-bit)", both(lambda im: png_bilevel(grey(im))), EITHER),
        Damage("jpeg_grey_both", "formats", both(lambda im: enc(grey(im), ".jpg"), ext=".jpg"), OK),
        Damage("jpeg_both", "formats", both(lambda im: enc(im, ".jpg", (cv2.IMWRITE_JPEG_QUALITY, 90)), ext=".jpg"),
               OK),
        Damage("bmp_both", "formats", both(lambda im: enc(im, ".bmp"), ext=".bmp"), OK),
        Damage("ppm_both", "formats", both(lambda im: enc(im, ".ppm"), ext=".ppm"), OK),
        Damage("pgm_both", "formats", both(lambda im: enc(grey(im), ".pgm"), ext=".pgm"), OK),
        Damage("webp_named_png_both", "formats", both(lambda im: enc(im, ".webp")), EITHER),
        Damage("suffix_upper_both", "formats", both(enc, ext=".PNG"), OK),
    ]
    # corrupt and truncated files, a huge declared size, an empty file, a folder, a sparse multi-GB file
    out += [
        Damage("png_garbage_left", "corrupt file", one("left", lambda im: garbage()), ERROR, "left", True),
        Damage("png_garbage_right", "corrupt file", one("right", lambda im: garbage(seed=1)), ERROR, "right"),
        Damage("png_text_left", "corrupt file", one("left", lambda im: b"not an image\n" * 10), ERROR, "left"),
        Damage("png_truncated_half_left", "truncated file", one("left", lambda im: truncate_half(enc(im))), ERROR,
               "left", True),
        Damage("png_truncated_1byte_right", "truncated file", one("right", lambda im: enc(im)[:-1]), ERROR, "right"),
        Damage("png_header_only_left", "truncated file", one("left", lambda im: enc(im)[:33]), ERROR, "left"),
        Damage("png_zeroed_idat_left", "corrupt file", one("left", lambda im: zero_middle(enc(im))), ERROR, "left",
               True),
        Damage("png_bad_crc_left", "corrupt file", one("left", lambda im: flip_idat(enc(im))), ERROR, "left"),
        Damage("png_ihdr_40000_left", "declared 40000x40000", one("left", lambda im: png_declared(40000, 40000)),
               ERROR, "left", True),
        Damage("png_ihdr_40000_both", "declared 40000x40000", both(lambda im: png_declared(40000, 40000)), ERROR),
        Damage("png_ihdr_30000_left", "declared 30000x30000", one("left", lambda im: png_declared(30000, 30000, 4)),
               ERROR, "left"),
        Damage("png_ihdr_100000x1_left", "declared 100000x1", one("left", lambda im: png_declared(100000, 1)),
               ERROR, "left"),
        Damage("png_bomb_16000_both", "decompression bomb (valid, blank)", both(lambda im: png_bomb(16000)), ERROR),
        Damage("jpeg_truncated_half_left", "truncated file",
               one("left", lambda im: truncate_half(enc(im, ".jpg")), ext=".jpg"), ERROR, "left", True),
        Damage("jpeg_header_only_left", "truncated file", one("left", lambda im: enc(im, ".jpg")[:300], ext=".jpg"),
               ERROR, "left"),
        Damage("jpeg_garbage_after_soi_left", "corrupt file",
               one("left", lambda im: b"\xff\xd8" + garbage(2000), ext=".jpg"), ERROR, "left"),
        Damage("jpeg_no_eoi_left", "truncated file", one("left", lambda im: enc(im, ".jpg")[:-2], ext=".jpg"),
               EITHER, "left"),
        Damage("jpeg_corrupt_middle_left", "corrupt file",
               one("left", lambda im: jpeg_corrupt_middle(enc(im, ".jpg")), ext=".jpg"), EITHER, "left"),
        Damage("empty_left", "empty file", one("left", lambda im: b""), ERROR, "left", True),
        Damage("empty_right", "empty file", one("right", lambda im: b""), ERROR, "right"),
        Damage("directory_named_png_left", "a folder named like an image",
               one("left", lambda im: make_file(lambda p: (os.makedirs(p), open(os.path.join(p, b"x.png"), "wb")
                                                           .close()))), ERROR, "left", True),
        Damage("sparse_3gb_left", "multi-GB sparse x.png", one("left", lambda im: make_file(sparse)), ERROR, "left",
               True),
        # EXIF orientation: the pixels stored turned, the tag says how to show them upright (a 160x120 crop)
        Damage("exif6_both", "EXIF orientation", exif_pair(6, 6), OK, folder=True),
        Damage("exif8_both", "EXIF orientation", exif_pair(8, 8), OK),
        Damage("exif3_both", "EXIF orientation", exif_pair(3, 3), OK),
        Damage("exif1_both", "EXIF orientation (control: upright)", exif_pair(1, 1), OK),
        Damage("exif6_left_only", "EXIF orientation", exif_pair(6, None), OK),
        Damage("exif_none_crop", "EXIF orientation (control: no tag)", exif_pair(None, None), OK),
        Damage("exif_garbage_app1", "EXIF orientation (a broken APP1)", exif_pair(1, 1, garbage_exif=True), OK),
    ]
    # the pair itself: identical, shifted (an ideal rectified pair), swapped, unrelated
    out += [
        Damage("right_equals_left", "identical images", lambda c: {"left": enc(c.pair(BASE)[0]),
                                                                   "right": enc(c.pair(BASE)[0])}, ERROR,
               folder=True),
        Damage("right_equals_left_jpeg", "identical images (re-encoded)",
               lambda c: {"left": enc(c.pair(BASE)[0]), "right": enc(c.pair(BASE)[0], ".jpg"), "rext": ".jpg",
                          "flag_f": True}, EITHER),
        Damage("right_left_plus_noise", "identical images (noise)",
               pair_from(lambda c: (c.pair(BASE)[0], noisy(c.pair(BASE)[0], 3.0)), flag_f=True), EITHER),
    ]
    for dx in (-1, -3, -6, -12, -2.5, 6):
        label = f"{abs(dx):g}".replace(".", "p") + ("px_left" if dx < 0 else "px_right")
        out.append(Damage(f"shifted_{label}", "an ideal rectified pair (right = left shifted)",
                          pair_from(lambda c, dx=dx: (c.pair(BASE)[0], shifted(c.pair(BASE)[0], dx)), flag_f=True),
                          EITHER, folder=dx == -6))
    out += [
        Damage("shifted_3px_down", "an ideal rectified pair (vertical)",
               pair_from(lambda c: (c.pair(BASE)[0], shifted(c.pair(BASE)[0], 0, -3)), flag_f=True), EITHER),
        Damage("right_rolled_5deg", "a pure roll (f unobservable)",
               pair_from(lambda c: (c.pair(BASE)[0], turned(c.pair(BASE)[0], 5.0)), flag_f=True), EITHER),
        Damage("right_zoomed_1p1", "a zoom (f unobservable)",
               pair_from(lambda c: (c.pair(BASE)[0], turned(c.pair(BASE)[0], 0.0, 1.1)), flag_f=True), EITHER),
        Damage("swapped", "left and right swapped", pair_from(lambda c: c.pair(BASE)[::-1]), EITHER,
               folder=True),
        Damage("swapped_s9e0", "left and right swapped", pair_from(lambda c: c.pair(GOOD2)[::-1], truth=GOOD2),
               EITHER),
        Damage("unrelated_other_seed", "unrelated images",
               pair_from(lambda c: (c.pair(BASE)[0], c.pair(UNRELATED)[1])), ERROR, folder=True),
        Damage("unrelated_other_episode", "unrelated images",
               pair_from(lambda c: (c.pair(BASE)[0], c.pair("s5e0")[1])), ERROR),
        Damage("unrelated_noise_right", "unrelated images",
               pair_from(lambda c: (c.pair(BASE)[0], noisy(np.full((SIZE, SIZE, 3), 128, np.uint8), 60))), ERROR),
        Damage("right_mirrored", "unrelated images (mirrored)",
               pair_from(lambda c: (c.pair(BASE)[0], np.ascontiguousarray(c.pair(BASE)[1][:, ::-1]))), ERROR),
        Damage("right_upside_down", "a camera mounted upside down",
               pair_from(lambda c: (c.pair(BASE)[0], np.ascontiguousarray(c.pair(BASE)[1][::-1, ::-1]))), EITHER),
    ]
    return out


def _damage_setup(dmg: Damage, folder: bool):
    def setup(d: Path, c: Cache) -> dict:
        made = dmg.make(c)
        left, right = c.pair(BASE)
        lext, rext = made.get("lext", ".png"), made.get("rext", ".png")
        lrel, rrel = f"in/bad_left{lext}", f"in/bad_right{rext}"
        w(d, lrel, made["left"] if made.get("left") is not None else enc(left))
        w(d, rrel, made["right"] if made.get("right") is not None else enc(right))
        truth = made.get("truth")
        fx = c.fx(truth) if isinstance(truth, str) else c.fx(BASE) * made.get("truth_scale", 1.0)
        spec = {"left": lrel, "right": rrel, "name": "bad_left", "truth": fx,
                "size": made.get("size", (SIZE, SIZE)), "flag_f": made.get("flag_f", False),
                "check": made.get("check"), "role": {OK: "good", ERROR: "bad"}.get(dmg.expect, "any")}
        fill = {"left": lrel, "right": rrel, "out": "out", "pair": spec}
        if folder:
            fill["pairs"] = [spec, write_pair(d, c, GOOD2, "good")]
        return fill
    return setup


def damage_cases() -> list[Case]:
    cases = []
    for dmg in damages():
        names = {"left": ("bad_left",), "right": ("bad_right",), "either": (("bad_left", "bad_right"),)}[dmg.fault]
        cases.append(Case(f"single:{dmg.name}", dmg.finding, _damage_setup(dmg, False), PAIR_ARGS, dmg.expect,
                          names=names))
        if dmg.folder:
            expect = tuple({"clean_error": "clean_skip"}.get(e, e) for e in dmg.expect)
            cases.append(Case(f"folder:{dmg.name}", dmg.finding, _damage_setup(dmg, True), FOLDER_ARGS, expect,
                              mode="folder", names=names))
    return cases


# --- controls: good pairs ------------------------------------------------------------------------------------

def control_cases() -> list[Case]:
    cases = [Case(f"control:{p}", "good pair (control)", good_single(p), PAIR_ARGS, OK)
             for p in ("s5e0", "s5e1", "s5e2", "s5e3", "s9e0", "s9e1")]

    def folder_of_all(d, c):
        return {"out": "out", "pairs": [write_pair(d, c, p, p) for p in ("s5e0", "s5e1", "s5e3", "s9e0")]}

    def fixed_focal(c_fx):
        return lambda cal: "" if abs(cal["parameters"]["fx"]["value"] / c_fx - 1) < 1e-3 else \
            f"fx {cal['parameters']['fx']['value']:.2f} is not the fixed --focal {c_fx:.2f}"

    def with_focal(d, c):
        fill = good_single(BASE)(d, c)
        fill["focal"] = f"{c.fx(BASE):.4f}"
        fill["pair"]["check"] = fixed_focal(c.fx(BASE))
        return fill

    cases += [
        Case("control:folder_of_four", "good pairs (control)", folder_of_all, FOLDER_ARGS, OK, mode="folder"),
        Case("control:baseline_0.12", "good pair (control)", good_single(), PAIR_ARGS + ["--baseline", "0.12"], OK),
        Case("control:focal_truth", "good pair (control)", with_focal, PAIR_ARGS + ["--focal", "{focal}"], OK),
        Case("control:not_quiet", "good pair (control)", good_single(), PAIR_ARGS, OK, quiet=False),
        Case("control:paths_with_spaces", "paths with spaces",
             lambda d, c: _spaces(d, c), ["{left}", "{right}", "--out", "{out}"], OK),
        Case("control:out_nested_new", "outputs", lambda d, c: {**good_single()(d, c), "out": "a/b/c/out"}, PAIR_ARGS,
             OK),
        Case("control:allow_prior_only_unrelated", "prior only (asked for)",
             lambda d, c: _prior_only(d, c), PAIR_ARGS + ["--allow-prior-only"], EITHER),
    ]
    return cases


def _spaces(d, c):
    p = write_pair(d, c, BASE, "left one", folder="my pairs")
    left, right = c.pair(BASE)
    w(d, "my pairs/right one.png", enc(right))
    return {"left": "my pairs/left one_left.png", "right": "my pairs/right one.png", "out": "out dir/x y",
            "pair": {**p, "right": "my pairs/right one.png"}}


def _prior_only(d, c):
    left, _ = c.pair(BASE)
    _, right = c.pair(UNRELATED)
    w(d, "in/p_left.png", enc(left))
    w(d, "in/p_right.png", enc(right))
    spec = {"left": "in/p_left.png", "right": "in/p_right.png", "size": (SIZE, SIZE), "prior_only": True}
    return {"left": spec["left"], "right": spec["right"], "out": "out", "pair": spec}


# --- names: collisions, case, links, unreadable, non-UTF-8 ---------------------------------------------------

def _named_pairs(entries, good=True):
    """A folder of pairs named by `entries`: (left rel, right rel, pair source, role, expected pair name)."""
    def setup(d, c):
        specs = []
        for lrel, rrel, src, role, name in entries:
            left, right = c.pair(src)
            if lrel is not None:
                w(d, lrel, enc(left, os.path.splitext(os.fsdecode(lrel))[1].lower() or ".png"))
            if rrel is not None:
                w(d, rrel, enc(right, os.path.splitext(os.fsdecode(rrel))[1].lower() or ".png"))
            if lrel is not None:
                specs.append({"left": lrel, "right": rrel, "name": name, "role": role, **spec_of(c, src)})
        if good:
            specs.append(write_pair(d, c, GOOD2, "good"))
        return {"out": "out", "pairs": specs}
    return setup


def _link_setup(kind: str, folder: bool):
    """Pairs whose left or right image is a link: to a good file, dangling, a loop, to the other image."""
    def setup(d, c):
        left, right = c.pair(BASE)
        w(d, "store/L.png", enc(left))
        w(d, "store/R.png", enc(right))
        lrel, rrel = "in/s_left.png", "in/s_right.png"
        os.makedirs(d / "in", exist_ok=True)
        role = "bad"
        if kind == "left_to_good":
            os.symlink("../store/L.png", d / lrel), os.symlink("../store/R.png", d / rrel)
            role = "good"
        elif kind == "right_dangling":
            w(d, lrel, enc(left)), os.symlink("nowhere.png", d / rrel)
        elif kind == "right_self_loop":
            w(d, lrel, enc(left)), os.symlink("s_right.png", d / rrel)
        elif kind == "right_two_loop":
            w(d, lrel, enc(left)), os.symlink("t.png", d / rrel), os.symlink("s_right.png", d / "in/t.png")
        elif kind == "right_to_left":
            w(d, lrel, enc(left)), os.symlink("s_left.png", d / rrel)
        elif kind == "hardlink_right_to_left":
            w(d, lrel, enc(left)), os.link(d / lrel, d / rrel)
        spec = {"left": lrel, "right": rrel, "name": "s_left", "role": role, **spec_of(c, BASE)}
        fill = {"left": lrel, "right": rrel, "out": "out", "pair": spec}
        if folder:
            fill["pairs"] = [spec, write_pair(d, c, GOOD2, "good")]
        return fill
    return setup


def _folder_loop(d, c):
    fill = _named_pairs([("in/a_left.png", "in/a_right.png", BASE, "good", "a_left")])(d, c)
    os.symlink(".", d / "in" / "loop")
    os.symlink("../in", d / "in" / "up")
    return fill


def _chmod_setup(target: str, folder: bool):
    def setup(d, c):
        left, right = c.pair(BASE)
        w(d, "in/u/u_left.png", enc(left))
        w(d, "in/u/u_right.png", enc(right))
        spec = {"left": "in/u/u_left.png", "right": "in/u/u_right.png", "name": "u_u_left", "role": "bad",
                **spec_of(c, BASE)}
        fill = {"left": spec["left"], "right": spec["right"], "out": "out", "pair": spec}
        if folder:
            fill["pairs"] = [spec, write_pair(d, c, GOOD2, "good")]
        os.chmod(d / (spec["left"] if target == "file" else "in/u"), 0)
        return fill
    return setup


def _fifo_setup(folder: bool):
    def setup(d, c):
        os.makedirs(d / "in", exist_ok=True)
        os.mkfifo(d / "in/f_left.png")
        _, right = c.pair(BASE)
        w(d, "in/f_right.png", enc(right))
        spec = {"left": "in/f_left.png", "right": "in/f_right.png", "name": "f_left", "role": "bad",
                **spec_of(c, BASE)}
        fill = {"left": spec["left"], "right": spec["right"], "out": "out", "pair": spec}
        if folder:
            fill["pairs"] = [spec, write_pair(d, c, GOOD2, "good")]
        return fill
    return setup


def _non_utf8_single(d, c):
    left, right = c.pair(BASE)
    lrel, rrel = b"in/\xff\xfe_left.png", b"in/\xff\xfe_right.png"
    w(d, lrel, enc(left))
    w(d, rrel, enc(right))
    return {"left": lrel, "right": rrel, "out": "out", "pair": {"left": lrel, "right": rrel, **spec_of(c, BASE)}}


def name_cases() -> list[Case]:
    nfc, nfd = unicodedata.normalize("NFC", "é"), unicodedata.normalize("NFD", "é")
    collide = lambda a, b: [(f"in/{a}_left.png", f"in/{a}_right.png", BASE, "good", None),
                            (f"in/{b}_left.png", f"in/{b}_right.png", "s5e0", "good", None)]
    cases = [
        Case("names:collide_space_underscore", "pair names collide after sanitising",
             _named_pairs(collide("x y", "x_y")), FOLDER_ARGS, ("ok", "clean_skip"), "folder", quiet=False),
        Case("names:collide_accents", "pair names collide after sanitising",
             _named_pairs(collide("é", "ü")), FOLDER_ARGS, ("ok", "clean_skip"), "folder", quiet=False),
        Case("names:collide_nfc_nfd", "pair names collide after sanitising",
             _named_pairs(collide(nfc, nfd)), FOLDER_ARGS, ("ok", "clean_skip"), "folder", quiet=False),
        Case("names:collide_punctuation", "pair names collide after sanitising",
             _named_pairs(collide("x!", "x?")), FOLDER_ARGS, ("ok", "clean_skip"), "folder", quiet=False),
        Case("names:collide_subfolder", "pair names collide after sanitising",
             _named_pairs([("in/x/y_left.png", "in/x/y_right.png", BASE, "good", None),
                           ("in/x_y_left.png", "in/x_y_right.png", "s5e0", "good", None)]),
             FOLDER_ARGS, ("ok", "clean_skip"), "folder", quiet=False),
        Case("names:right_ext_case", "left.PNG / right.png",
             _named_pairs([("in/c_left.PNG", "in/c_right.png", BASE, "any", None)]), FOLDER_ARGS, ("ok", "clean_skip"),
             "folder"),
        Case("names:right_name_case", "Left / right",
             _named_pairs([("in/C_Left.png", "in/C_right.png", BASE, "any", None)]), FOLDER_ARGS, ("ok", "clean_skip"),
             "folder"),
        Case("names:right_ext_jpeg_jpg", "extensions differ",
             _named_pairs([("in/e_left.jpg", "in/e_right.jpeg", BASE, "any", None)]), FOLDER_ARGS,
             ("ok", "clean_skip"), "folder"),
        Case("names:right_ext_png_jpg", "extensions differ",
             _named_pairs([("in/f_left.png", "in/f_right.jpg", BASE, "any", None)]), FOLDER_ARGS,
             ("ok", "clean_skip"), "folder"),
        Case("names:folders_Left_right", "Left/ and right/ folders",
             _named_pairs([("in/Left/g.png", "in/right/g.png", BASE, "any", None)], good=False)
             , FOLDER_ARGS, ("ok", "clean_skip", "clean_error"), "folder"),
        Case("names:left_right_folders", "left/ and right/ folders (control)",
             _named_pairs([("in/left/g.png", "in/right/g.png", BASE, "good", "left_g")], good=False), FOLDER_ARGS,
             OK, "folder"),
        Case("names:space_in_pair_name", "paths with spaces",
             _named_pairs([("in/a b_left.png", "in/a b_right.png", BASE, "good", "a_b_left")]), FOLDER_ARGS, OK,
             "folder", quiet=False),
        Case("names:non_utf8_folder", "non-UTF-8 names",
             _named_pairs([(b"in/\xff\xfe_left.png", b"in/\xff\xfe_right.png", BASE, "any", None)]), FOLDER_ARGS,
             ("ok", "clean_skip"), "folder", quiet=False),
        Case("names:non_utf8_subfolder", "non-UTF-8 names",
             _named_pairs([(b"in/\xff/x_left.png", b"in/\xff/x_right.png", BASE, "any", None)]), FOLDER_ARGS,
             ("ok", "clean_skip"), "folder", quiet=False),
        Case("names:non_utf8_single", "non-UTF-8 names", _non_utf8_single, PAIR_ARGS, OK, quiet=False),
        Case("names:newline_in_name", "odd names",
             _named_pairs([("in/a\nb_left.png", "in/a\nb_right.png", BASE, "any", None)]), FOLDER_ARGS,
             ("ok", "clean_skip"), "folder", quiet=False),
        Case("names:long_name_240", "odd names",
             _named_pairs([(f"in/{'n' * 240}_left.png", f"in/{'n' * 240}_right.png", BASE, "good",
                            f"{'n' * 240}_left")]), FOLDER_ARGS, OK, "folder"),
        Case("names:leading_dash_single", "odd names",
             lambda d, c: _dash(d, c), ["{left}", "{right}", "--out", "{out}"], EITHER, names=("-x_left.png",)),
        Case("names:lone_right_image", "a right image without its left",
             _named_pairs([(None, "in/h_right.png", BASE, "any", None)]), FOLDER_ARGS, ("ok", "clean_skip"), "folder"),
        Case("names:symlink_dir_loop", "a symlink loop (folder)", _folder_loop, FOLDER_ARGS, OK, "folder"),
    ]
    for kind, expect in (("left_to_good", OK), ("right_dangling", ERROR), ("right_self_loop", ERROR),
                         ("right_two_loop", ERROR), ("right_to_left", ERROR), ("hardlink_right_to_left", ERROR)):
        finding = "symlinks" if "link" not in kind else "hard link"
        names = ("s_right",) if kind != "left_to_good" else ()
        names = (("s_right", "s_left"),) if kind in ("right_to_left", "hardlink_right_to_left") else names
        cases.append(Case(f"names:{kind}_single", finding, _link_setup(kind, False), PAIR_ARGS, expect, names=names))
        cases.append(Case(f"names:{kind}_folder", finding, _link_setup(kind, True), FOLDER_ARGS,
                          SKIP if expect == ERROR else OK, "folder", names=names))
    for target in ("file", "folder"):
        cases.append(Case(f"names:unreadable_{target}_single", "unreadable (chmod 000)", _chmod_setup(target, False),
                          PAIR_ARGS, ERROR, names=("u_left",), non_root=True))
        cases.append(Case(f"names:unreadable_{target}_folder", "unreadable (chmod 000)", _chmod_setup(target, True),
                          FOLDER_ARGS, ("clean_skip",), "folder", names=("u",), non_root=True))
    cases += [Case("names:fifo_left_single", "a FIFO named like an image", _fifo_setup(False), PAIR_ARGS, ERROR,
                   names=("f_left",)),
              Case("names:fifo_left_folder", "a FIFO named like an image", _fifo_setup(True), FOLDER_ARGS, SKIP,
                   "folder", names=("f_left",))]
    return cases


def _dash(d, c):
    left, right = c.pair(BASE)
    w(d, "-x_left.png", enc(left))
    w(d, "-x_right.png", enc(right))
    return {"left": "-x_left.png", "right": "-x_right.png", "out": "out",
            "pair": {"left": "-x_left.png", "right": "-x_right.png", **spec_of(c, BASE)}}


# --- options and the --prior / --config / --run files --------------------------------------------------------

def _with_file(rel: str, data, base=None):
    def setup(d, c):
        fill = (base or good_single())(d, c)
        if data is not None:
            w(d, rel, data(c) if callable(data) and not isinstance(data, bytes) else data)
        fill["file"] = rel
        return fill
    return setup


def _ref_json(c: Cache, edit=None) -> bytes:
    cal = json.loads((c.root / "ref" / "calibration.json").read_text())
    if edit:
        edit(cal)
    return json.dumps(cal).encode()


def option_cases() -> list[Case]:
    cases = []
    values = {
        "--baseline": ["nan", "0", "-0.1", "inf", "abc", "", "0.1+-0", "0.1+-nan", "0.1+--0.01", "1e400", "0.1+-inf"],
        "--focal": ["nan", "0", "-5", "inf", "abc", "100+-0", "100+-nan"],
        "--fov": ["nan", "0", "-10", "inf", "abc", "180", "360", "60+-0"],
        "--aspect": ["nan", "0", "-1", "inf", "abc"],
        "--focal-ratio": ["nan", "0", "-1", "inf", "abc"],
        "--principal-point": ["nan,nan", "inf,inf", "abc", "80", "80,80,80", "80,80+-0", "80,80+-nan", "-1e9,-1e9"],
    }
    for option, vals in values.items():
        for v in vals:
            cases.append(Case(f"option:{option[2:]}={v or 'empty'}", "option value", good_single(),
                              PAIR_ARGS + [f"{option}={v}"], ERROR, names=(option,)))
    folder2 = _named_pairs([("in/a_left.png", "in/a_right.png", BASE, "good", "a_left")])

    def limited(d, c):   # --limit 1: the first pair (in name order) calibrated, the second left alone
        fill = folder2(d, c)
        fill["pairs"][1]["role"] = "absent"
        return fill
    cases += [
        Case("option:limit=-1", "option value", folder2, FOLDER_ARGS + ["--limit=-1"], ERROR, "folder",
             names=("--limit",)),
        Case("option:limit=x", "option value", folder2, FOLDER_ARGS + ["--limit", "x"], ERROR, "folder",
             names=("--limit",)),
        Case("option:limit=1", "option value (control)", limited, FOLDER_ARGS + ["--limit", "1"], OK, "folder"),
        Case("option:focal_and_fov", "options together", good_single(), PAIR_ARGS + ["--focal", "70", "--fov", "90"],
             ERROR, names=(("--fov", "--focal"),)),
        Case("option:distortion=bogus", "option value", good_single(), PAIR_ARGS + ["--distortion", "bogus"], ERROR,
             names=("--distortion",)),
        Case("option:unknown_option", "option value", good_single(), PAIR_ARGS + ["--frobnicate"], ERROR,
             names=("--frobnicate",)),
        Case("option:no_inputs", "inputs", good_single(), ["--out", "out"], ERROR, names=(("LEFT", "FOLDER"),)),
        Case("option:three_inputs", "inputs", good_single(), ["{left}", "{right}", "{left}", "--out", "out"], ERROR,
             names=(("LEFT", "FOLDER"),)),
        Case("option:one_file", "inputs", good_single(), ["{left}", "--out", "out"], ERROR,
             names=(("p_left", "LEFT"),)),
        Case("option:same_file_twice", "inputs", good_single(), ["{left}", "{left}", "--out", "out"], ERROR,
             names=("p_left",)),
        Case("option:missing_input", "inputs", good_single(), ["{left}", "in/nowhere.png", "--out", "out"], ERROR,
             names=("nowhere.png",)),
        Case("option:no_out", "inputs", good_single(), ["{left}", "{right}"], ERROR, names=("--out",)),
        Case("option:shards_missing", "inputs", good_single(), ["--shards", "noshards", "--out", "out"], ERROR,
             names=("noshards",)),
        Case("option:pair_and_rig", "inputs", _rig_setup(0), ["in/x.png", "in/y.png", "--rig", "rig", "--out", "out"],
             ERROR, names=("--rig",)),
    ]
    # --prior
    prior = lambda name, data, expect=ERROR, names=("{file}",): Case(
        f"prior:{name}", "--prior file", _with_file(f"in/{name}.json" if "yaml" not in name else f"in/{name}.yaml",
                                                    data), PAIR_ARGS + ["--prior", "{file}"], expect, names=names)
    cases += [
        prior("missing", None),
        prior("empty", b""),
        prior("garbage", garbage()),
        prior("not_utf8", b'{"format": "\xff\xfe"}'),
        prior("json_list", b"[1, 2]"),
        prior("fx_nan", lambda c: _ref_json(c, lambda j: j["parameters"]["fx"].__setitem__("value", float("nan")))),
        prior("fx_negative", lambda c: _ref_json(c, lambda j: j["parameters"]["fx"].__setitem__("value", -60.0))),
        prior("fx_sigma_zero", lambda c: _ref_json(c, lambda j: j["parameters"]["fx"].__setitem__("sigma", 0.0))),
        prior("b_inf", lambda c: _ref_json(c, lambda j: j["parameters"]["b"].__setitem__("value", float("inf")))),
        prior("other_size", lambda c: _ref_json(c, lambda j: j.__setitem__("image_size", {"width": 100,
                                                                                             "height": 100}))),
        prior("yaml_garbage", b"%YAML:1.0\n---\nK1: 3\n"),
        prior("ok_calibration_json", lambda c: (c.root / "ref" / "calibration.json").read_bytes(), OK, ()),
        prior("ok_calibration_yaml", lambda c: (c.root / "ref" / "calibration.yaml").read_bytes(), OK, ()),
        Case("prior:a_folder", "--prior file", _with_file("in/pdir", lambda c: lambda p: os.makedirs(p)),
             PAIR_ARGS + ["--prior", "{file}"], ERROR, names=("{file}",)),
    ]
    # --config files
    conf = lambda name, data, expect=ERROR, names=("{file}",): Case(
        f"config_file:{name}", "--config file", _with_file("in/c.toml", data), PAIR_ARGS + ["--config", "{file}"],
        expect, names=names)
    cases += [
        conf("missing", None),
        Case("config_file:a_folder", "--config file", _with_file("in/c.toml", lambda c: lambda p: os.makedirs(p)),
             PAIR_ARGS + ["--config", "{file}"], ERROR, names=("{file}",)),
        conf("malformed", b"[solver\nloss_scale = \n"),
        conf("not_utf8", b"min_contrast = 2.0 # \xff\xfe\n"),
        conf("duplicate_key", b"[solver]\nloss_scale = 2.0\nloss_scale = 3.0\n"),
        conf("unknown_top_key", b"frobnicate = 1\n", names=("frobnicate",)),
        conf("unknown_solver_key", b"[solver]\nfrobnicate = 1\n", names=("frobnicate",)),
        conf("unknown_table", b"[frobnicate]\nx = 1\n", names=("frobnicate",)),
        conf("solver_not_a_table", b"solver = 3\n", names=("solver",)),
        conf("matching_a_list", b"matching = [1, 2]\n", names=("matching",)),
        conf("empty", b"", OK, ()),
    ]
    # --run
    ckpt = lambda name, make, names=("best.pt",): Case(f"run:{name}", "--run checkpoint", _run_setup(make),
                                                       PAIR_ARGS + ["--run", "{run}"], ERROR, names=(names,))
    cases += [
        ckpt("missing_folder", None, ("nowhere",)),
        ckpt("empty_folder", lambda d, c: None, ("best.pt", "run")),
        ckpt("best_garbage", lambda d, c: w(d, "run/best.pt", garbage(2000))),
        ckpt("best_empty", lambda d, c: w(d, "run/best.pt", b"")),
        ckpt("best_a_folder", lambda d, c: os.makedirs(d / "run/best.pt")),
        ckpt("best_not_a_checkpoint", lambda d, c: w(d, "run/best.pt",
                                                     (c.root / "not_a_checkpoint.pt").read_bytes())),
        ckpt("best_truncated", lambda d, c: w(d, "run/best.pt",
                                              truncate_half((c.root / "not_a_checkpoint.pt").read_bytes()))),
        ckpt("best_dangling_link", lambda d, c: os.symlink("gone.pt", d / "run/best.pt")),
        ckpt("run_is_a_file", "file", ("run",)),
    ]
    return cases


def _run_setup(make):
    def setup(d, c):
        fill = good_single()(d, c)
        if make is None:
            fill["run"] = "nowhere"
        elif make == "file":
            w(d, "run", b"not a run\n")
            fill["run"] = "run"
        else:
            os.makedirs(d / "run", exist_ok=True)
            make(d, c)
            fill["run"] = "run"
        return fill
    return setup


# --- config keys: NaN, 0, negative, inf, a string for every numeric key --------------------------------------

FALLBACK_KEYS = {
    "": {"reference_pixels": [[0.3, 0.85], [0.7, 0.85]], "min_contrast": 2.0, "matching": {}, "solver": {}, "rig": {},
         "max_video_frames": 600},
    "matching": {"max_features": 4000, "contrast_threshold": 0.01, "ratio": 0.8, "mutual": True,
                 "f_threshold_px": 1.0, "h_threshold_px": 2.0, "confidence": 0.9999, "max_iters": 10000, "seed": 0,
                 "dense_grid": 40, "dense_fb_px": 0.3, "dense_texture_share": 0.7},
    "solver": {"min_inliers": 15, "fit_set": "union", "loss": "cauchy", "loss_scale": 2.0, "noise_px": None,
               "noise_floor_px": 0.1, "noise_inflation": 1.7, "fit_principal_point": False, "shared_focal": True,
               "per_camera_focal": False, "focal_ratio_sigma": 0.02, "max_iterations": 60, "tolerance": 0.01,
               "poselib_threshold_px": 1.0, "focal_starts": [0.5, 0.7, 1.4, 2.5], "f_unobservable_ratio": 0.9,
               "t_unobservable_ratio": 0.9, "plane_share": 0.85, "right_of_left": True, "dense_weight": 0.1,
               "side_evidence": 40.0, "prior_conflict": 4.0, "jackknife_blocks": 4,
               "profile_offsets": [0.02, 0.05, 0.1, 0.18, 0.3, 0.5, 0.8, 1.2, 1.8, 2.8],
               "f_unobservable_delta": 4.0, "profile_matches": 1500, "f_weak": 0.1, "start_matches": 400,
               "start_keep": 2, "distortion": "off", "distortion_outer": 40, "d_neighbours": 24,
               "d_min_neighbours": 6, "d_extrapolation": 4.0},
    "rig": {"max_frames": 60, "min_frame_inliers": 30, "duplicate_grey": 1.0, "agreement": 0.5, "motion": "auto",
            "min_motion_px": 2.0, "still_share": 0.2, "coverage_cells": [8, 6], "coverage_depths": 4, "workers": 2},
}
# 0 is an off switch or a harmless extreme for these (documented as such, or a share / threshold whose 0 means
# "every" or "none"); elsewhere 0 is a count, a scale, a sigma or a threshold that must be positive
ZERO_FINE = {"seed", "dense_grid", "jackknife_blocks", "duplicate_grey", "min_motion_px", "still_share", "agreement",
             "min_contrast", "tolerance", "dense_weight", "side_evidence", "d_extrapolation", "f_unobservable_delta",
             "distortion_outer", "plane_share", "f_weak", "d_min_neighbours", "min_frame_inliers",
             "reference_pixels", "profile_offsets"}
# inf means "no limit" for these
INF_FINE = {"side_evidence", "prior_conflict", "dense_fb_px", "f_unobservable_delta", "d_extrapolation",
            "max_video_frames", "max_features", "max_iters", "max_frames", "max_iterations", "profile_matches",
            "start_matches"}
NEGATIVE_FINE = {"profile_offsets"}   # offsets each side of the fit: the sign is immaterial
WRONG_KIND = {"fit_set": '"everything"', "loss": '"l2"', "distortion": '"k9"', "motion": '"sometimes"',
              "mutual": '"yes"', "fit_principal_point": "1", "shared_focal": '"no"', "per_camera_focal": "0",
              "right_of_left": '"true"'}


def config_keys(code: Path) -> tuple[dict, str]:
    r = subprocess.run([sys.executable, "-c", KEYS_SCRIPT], env=case_env(code), capture_output=True, text=True,
                       cwd=tempfile.gettempdir())
    found = json.loads(r.stdout) if r.returncode == 0 else {}
    keys, source = {}, []
    for table, fallback in FALLBACK_KEYS.items():
        keys[table] = found.get(table) or fallback
        source.append(f"[{table or 'top'}] " + ("checkout" if found.get(table) else "hard-coded"))
    return keys, ", ".join(source)


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return v   # already TOML (a bad value's text)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return str(v)


def _bad_value(default, label: str):
    """TOML text of the value `label` (nan, zero, negative, inf, string) for a key of this default; None: n/a."""
    if isinstance(default, (bool, str, dict)):
        return None   # not a number: WRONG_KIND's cases
    if label == "string":
        return '"x"'
    integer = isinstance(default, int)
    number = {"nan": float("nan"), "zero": 0 if integer else 0.0, "negative": -1 if integer else -1.0,
              "inf": float("inf")}[label]
    if isinstance(default, (list, tuple)):
        if default and isinstance(default[0], (list, tuple)):      # reference_pixels: [[u, v], ...]
            inner = [type(default[0][0])(0) if label == "zero" else number if isinstance(number, float) else
                     float(number), default[0][1]]
            return _toml([inner] + [list(x) for x in default[1:]])
        if not default:
            return _toml([number])
        element = number if not isinstance(default[0], int) or isinstance(number, float) else int(number)
        return _toml([element] + list(default[1:]))
    return _toml(number)


def config_cases(keys: dict) -> list[Case]:
    cases = []
    for table, defaults in keys.items():
        for key, default in defaults.items():
            if isinstance(default, dict):
                continue
            mode = "rig" if table == "rig" else "video" if key == "max_video_frames" else "single"
            header = f"[{table}]\n" if table else ""
            labels = ("nan", "zero", "negative", "inf", "string")
            for label in labels:
                text = _bad_value(default, label)
                if text is None:
                    continue
                fine = {"zero": ZERO_FINE, "inf": INF_FINE, "negative": NEGATIVE_FINE}.get(label, set())
                cases.append(_config_case(f"config:{table or 'top'}.{key}={label}", header + f"{key} = {text}\n",
                                          EITHER if key in fine else ERROR, mode, key))
            if key in WRONG_KIND:
                cases.append(_config_case(f"config:{table or 'top'}.{key}=wrong_kind",
                                          header + f"{key} = {WRONG_KIND[key]}\n", ERROR, mode, key))
    return cases


def _config_case(name: str, text: str, expect: tuple, mode: str, key: str) -> Case:
    if mode == "rig":
        setup = _rig_setup(0)
        args = ["--rig", "rig", "--out", "{out}", "--config", "c.toml"]
    elif mode == "video":
        setup = _video_setup()
        args = ["--left-video", "left.avi", "--right-video", "right.avi", "--every", "1", "--out", "{out}",
                "--config", "c.toml"]
    else:
        setup, args = good_single(), PAIR_ARGS + ["--config", "c.toml"]

    def with_config(d, c):
        fill = setup(d, c)
        w(d, "c.toml", text.encode())
        return fill
    return Case(name, "config value", with_config, args, expect, "rig" if mode in ("rig", "video") else "single",
                names=(key,))


# --- outputs: --out the inputs' folder, a file, read-only, user files, reruns, two at once, signals -----------

def _unwritable(d: Path) -> str:
    if os.geteuid() != 0:
        (d / "ro").mkdir()
        (d / "ro").chmod(0o555)
        return "ro/out"
    return "/sys/kernel/stereocal-bench-out"   # root ignores modes; sysfs refuses a new folder


def _out_user_files(d, c):
    fill = good_single()(d, c)
    for rel, data in (("out/notes.txt", b"mine\n"), ("out/calibration.json.bak", b"{}"), ("out/x.tmp", b"tmp"),
                      ("out/sub/keep.txt", b"keep"), ("out/left_rect.png.orig", b"orig")):
        w(d, rel, data)
    fill["protect_out"] = True
    return fill


def _inputs_are_outputs_single(d, c):
    left, right = c.pair(BASE)
    w(d, "out/left_rect.png", enc(left))
    w(d, "out/right_rect.png", enc(right))
    spec = {"left": "out/left_rect.png", "right": "out/right_rect.png", **spec_of(c, BASE)}
    return {"left": spec["left"], "right": spec["right"], "out": "out", "pair": spec, "protect_out": True}


def _inputs_are_outputs_folder(d, c):
    left, right = c.pair(BASE)
    w(d, "in/left_rect.png", enc(left))
    w(d, "in/right_rect.png", enc(right))
    spec = {"left": "in/left_rect.png", "right": "in/right_rect.png", "name": "left_rect", "role": "any",
            **spec_of(c, BASE)}
    return {"out": "in", "pair": spec, "pairs": [spec], "protect_out": True}


def _out_is_input_folder(folder: bool):
    def setup(d, c):
        if folder:
            fill = _named_pairs([("in/a_left.png", "in/a_right.png", BASE, "good", "a_left")])(d, c)
        else:
            fill = good_single()(d, c)
            fill["pair"] = dict(fill["pair"])
        fill["out"] = "in"
        fill["protect_out"] = True
        return fill
    return setup


def output_cases() -> list[Case]:
    cases = [
        Case("out:is_inputs_folder_single", "--out the inputs' folder", _out_is_input_folder(False), PAIR_ARGS,
             EITHER, names=("in",)),
        Case("out:is_inputs_folder_folder", "--out the inputs' folder", _out_is_input_folder(True),
             ["in", "--out", "in"], ("ok", "clean_skip", "clean_error"), "folder", names=("in",)),
        Case("out:inputs_named_left_rect_single", "inputs named like outputs", _inputs_are_outputs_single, PAIR_ARGS,
             EITHER, names=(("left_rect.png", "right_rect.png"),)),
        Case("out:inputs_named_left_rect_folder", "inputs named like outputs", _inputs_are_outputs_folder,
             ["in", "--out", "in"], ("ok", "clean_skip", "clean_error"), "folder",
             names=(("left_rect.png", "right_rect.png"),)),
        Case("out:existing_file", "--out a file",
             lambda d, c: (w(d, "f", b"x"), {**good_single()(d, c), "out": "f"})[1],
             PAIR_ARGS, ERROR, names=("f",)),
        Case("out:parent_is_file", "--out a file", lambda d, c: (w(d, "f", b"x"),
                                                                  {**good_single()(d, c), "out": "f/out"})[1],
             PAIR_ARGS, ERROR, names=("f/out",)),
        Case("out:not_writable", "--out read-only", lambda d, c: {**good_single()(d, c), "out": _unwritable(d)},
             PAIR_ARGS, ERROR, names=("{out}",)),
        Case("out:user_files_survive", "user files in --out", _out_user_files, PAIR_ARGS, OK),
        Case("out:with_spaces", "paths with spaces", lambda d, c: {**good_single()(d, c), "out": "my out"},
             PAIR_ARGS, OK),
    ]
    for kind in ("garbage", "truncated", "blank", "identical", "size", "unrelated"):
        cases.append(Case(f"rerun:folder_pair_gone_{kind}", "rerun after a pair has gone bad", _rerun_setup(kind),
                          FOLDER_ARGS, SKIP, "special", run=run_rerun))
    for kind in ("garbage", "unrelated"):
        cases.append(Case(f"rerun:single_pair_gone_{kind}", "rerun after a pair has gone bad",
                          _rerun_setup(kind, single=True), PAIR_ARGS, ERROR, "special", run=run_rerun))
    cases += [
        Case("concurrent:same_folder_twice", "two calibrates into one --out", _concurrent_setup("folder"),
             FOLDER_ARGS, EITHER, "special", run=run_concurrent),
        Case("concurrent:pair_two_baselines", "two calibrates into one --out", _concurrent_setup("baselines"),
             PAIR_ARGS, EITHER, "special", run=run_concurrent),
        Case("concurrent:rig_and_pair", "two calibrates into one --out", _concurrent_setup("rig"), PAIR_ARGS, EITHER,
             "special", run=run_concurrent),
    ]
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        for target in ("single", "folder", "rig"):
            if sig == signal.SIGKILL and target == "rig":
                continue
            cases.append(Case(f"signal:{sig.name}_{target}_writing", "a signal while writing",
                              _kill_setup(target), [], ERROR, "special", run=run_kill(sig, "write", target)))
        cases.append(Case(f"signal:{sig.name}_single_matching", "a signal while matching", _kill_setup("single"),
                          [], ERROR, "special", run=run_kill(sig, "early", "single")))
    return cases


# --- rig mode ------------------------------------------------------------------------------------------------

def _rig_setup(i: int, frames=None, edit=None, extra=None, full: bool = False):
    """rig/: rig i's frames (all, or `frames` as (rig, frame index, name)), then edit(rig folder, cache); the
    half-size copy unless full."""
    def setup(d, c):
        chosen = frames or [(i, k, f"frame_{k:04d}") for k in range(4)]
        for rig, k, name in chosen:
            shutil.copytree(c.rig(rig, full) / f"frame_{k:04d}", d / "rig" / name,
                            ignore=shutil.ignore_patterns("*.npy"))
        bad = edit(d / "rig", c) if edit else None
        spec = {"truth": c.rig_fx(i, full), "size": RIG_SIZE if full else SMALL_RIG, "bad": bad or []}
        if edit is _either_rig:
            spec["alternatives"] = [(["mix_b0", "mix_b1"], c.rig_fx(0, full)), (["a0", "a1"], c.rig_fx(1, full))]
        return {"out": "out", "rig": spec, **(extra or {})}
    return setup


def _video_setup(right_frames: int | None = None):
    def setup(d, c):
        shutil.copy(c.root / "left.avi", d / "left.avi")
        if right_frames is None:
            shutil.copy(c.root / "right.avi", d / "right.avi")
        else:
            writer = cv2.VideoWriter(str(d / "right.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 5, SMALL_RIG)
            for frame in sorted(c.rig(0).glob("frame_*"))[:right_frames]:
                writer.write(cv2.imread(str(frame / "right.png")))
            writer.release()
        return {"out": "out", "rig": {"truth": c.rig_fx(0), "size": SMALL_RIG, "bad": []}}
    return setup


def _frame_edit(frame: str, side: str, fn):
    def edit(rig: Path, c):
        path = rig / frame / f"{side}.png"
        path.write_bytes(fn(cv2.imread(str(path))))
        return [frame]
    return edit


def _all_identical(rig: Path, c):
    for f in rig.iterdir():
        shutil.copy(f / "left.png", f / "right.png")


def _duplicates(rig: Path, c):
    for f in sorted(rig.iterdir())[1:]:
        for side in ("left", "right"):
            shutil.copy(rig / "frame_0000" / f"{side}.png", f / f"{side}.png")


def _either_rig(rig: Path, c):
    """Two frames of each rig: the frames of either one left out is right (bad: rig 1's; alternatives: both)."""
    return ["mix_b0", "mix_b1"]


def _rig_flat_named_like_outputs(rig: Path, c):
    shutil.copy(rig / "frame_0000/left.png", rig / "left_rect.png")
    shutil.copy(rig / "frame_0000/right.png", rig / "right_rect.png")


def _rig_loop(rig: Path, c):
    os.symlink(".", rig / "loop")


def rig_cases() -> list[Case]:
    mixed = lambda a, b: [(0, k, f"a{k}") for k in range(a)] + [(1, k, f"mix_b{k}") for k in range(b)]
    mix_bad = lambda b: (lambda rig, c: [f"mix_b{k}" for k in range(b)])
    cases = [
        Case("rig:control_rig0_320", "rig (control)", _rig_setup(0, full=True), ["--rig", "rig", "--out", "{out}"],
             OK, "rig"),
        Case("rig:control_rig1_320", "rig (control)", _rig_setup(1, full=True), ["--rig", "rig", "--out", "{out}"],
             OK, "rig"),
        Case("rig:control_rig0_160", "rig (control)", _rig_setup(0), ["--rig", "rig", "--out", "{out}"], OK, "rig"),
        Case("rig:control_rig1_160", "rig (control)", _rig_setup(1), ["--rig", "rig", "--out", "{out}"], OK, "rig"),
        Case("rig:empty_folder", "rig folder", lambda d, c: (os.makedirs(d / "rig"), {"out": "out"})[1],
             ["--rig", "rig", "--out", "{out}"], ERROR, "rig", names=("rig",)),
        Case("rig:missing_folder", "rig folder", lambda d, c: {"out": "out"}, ["--rig", "norig", "--out", "{out}"],
             ERROR, "rig", names=("norig",)),
        Case("rig:is_a_file", "rig folder", lambda d, c: (w(d, "rig", b"x"), {"out": "out"})[1],
             ["--rig", "rig", "--out", "{out}"], ERROR, "rig", names=("rig",)),
        Case("rig:one_frame", "rig folder", _rig_setup(0, [(0, 0, "frame_0000")]),
             ["--rig", "rig", "--out", "{out}"], EITHER, "rig", names=("rig",)),
        Case("rig:two_frames", "rig folder", _rig_setup(0, [(0, 0, "frame_0000"), (0, 1, "frame_0001")]),
             ["--rig", "rig", "--out", "{out}"], EITHER, "rig", names=("rig",)),
        Case("rig:mixed_3_plus_1", "frames of two rigs", _rig_setup(0, mixed(3, 1), mix_bad(1)),
             ["--rig", "rig", "--out", "{out}"], ("clean_skip", "clean_error"), "rig", names=("mix_b",)),
        Case("rig:mixed_4_plus_2", "frames of two rigs", _rig_setup(0, mixed(4, 2), mix_bad(2)),
             ["--rig", "rig", "--out", "{out}"], ("clean_skip", "clean_error"), "rig", names=("mix_b",)),
        Case("rig:mixed_2_plus_2", "frames of two rigs", _rig_setup(0, mixed(2, 2), _either_rig),
             ["--rig", "rig", "--out", "{out}"], ("clean_skip", "clean_error"), "rig", names=(("mix_b", "a0"),)),
        Case("rig:frame_right_garbage", "a bad frame", _rig_setup(0, edit=_frame_edit("frame_0002", "right",
                                                                                      lambda im: garbage())),
             ["--rig", "rig", "--out", "{out}"], SKIP, "rig", names=("frame_0002",)),
        Case("rig:frame_right_smaller", "a bad frame",
             _rig_setup(0, edit=_frame_edit("frame_0003", "right", lambda im: enc(resized(im, 80, 60)))),
             ["--rig", "rig", "--out", "{out}"], SKIP, "rig", names=("frame_0003",)),
        Case("rig:frame_left_blank", "a bad frame",
             _rig_setup(0, edit=_frame_edit("frame_0001", "left", lambda im: enc(np.full_like(im, 128)))),
             ["--rig", "rig", "--out", "{out}"], SKIP, "rig", names=("frame_0001",)),
        Case("rig:frame_left_truncated", "a bad frame",
             _rig_setup(0, edit=_frame_edit("frame_0001", "left", lambda im: truncate_half(enc(im)))),
             ["--rig", "rig", "--out", "{out}"], SKIP, "rig", names=("frame_0001",)),
        Case("rig:all_right_equal_left", "identical images", _rig_setup(0, edit=_all_identical),
             ["--rig", "rig", "--out", "{out}"], ERROR, "rig", names=("frame_",)),
        Case("rig:one_frame_four_times", "near-duplicate frames", _rig_setup(0, edit=_duplicates),
             ["--rig", "rig", "--out", "{out}"], EITHER, "rig", names=("frame_",)),
        Case("rig:symlink_loop", "a symlink loop (folder)", _rig_setup(0, edit=_rig_loop),
             ["--rig", "rig", "--out", "{out}"], OK, "rig"),
        Case("rig:out_is_rig_folder", "--out the inputs' folder", _rig_setup(0, extra={"out": "rig",
                                                                                      "protect_out": True}),
             ["--rig", "rig", "--out", "{out}"], EITHER, "rig", names=("rig",)),
        Case("rig:inputs_named_left_rect", "inputs named like outputs",
             _rig_setup(0, edit=_rig_flat_named_like_outputs, extra={"out": "rig", "protect_out": True}),
             ["--rig", "rig", "--out", "{out}"], EITHER, "rig", names=(("left_rect.png", "right_rect.png"),)),
        Case("rig:distortion_bogus", "option value", _rig_setup(0), ["--rig", "rig", "--out", "{out}",
                                                                      "--distortion", "k7"], ERROR, "rig",
             names=("--distortion",)),
        Case("glob:control", "rig --left/--right", _rig_setup(0),
             ["--left", "rig/*/left.png", "--right", "rig/*/right.png", "--out", "{out}"], OK, "rig"),
        Case("glob:unequal_counts", "rig --left/--right", _rig_setup(0),
             ["--left", "rig/*/left.png", "--right", "rig/frame_000[01]/right.png", "--out", "{out}"], ERROR, "rig",
             names=(("--left", "--right"),)),
        Case("glob:matches_nothing", "rig --left/--right", _rig_setup(0),
             ["--left", "rig/*/nothing*.png", "--right", "rig/*/right.png", "--out", "{out}"], ERROR, "rig",
             names=("--left",)),
        Case("glob:left_only", "rig --left/--right", _rig_setup(0), ["--left", "rig/*/left.png", "--out", "{out}"],
             ERROR, "rig", names=("--right",)),
        Case("video:control", "rig videos", _video_setup(),
             ["--left-video", "left.avi", "--right-video", "right.avi", "--every", "1", "--out", "{out}"], OK, "rig"),
        Case("video:left_not_a_video", "rig videos", lambda d, c: (w(d, "notes.txt", b"hello\n" * 100),
                                                                   _video_setup()(d, c))[1],
             ["--left-video", "notes.txt", "--right-video", "right.avi", "--out", "{out}"], ERROR, "rig",
             names=("notes.txt",)),
        Case("video:right_missing", "rig videos", _video_setup(),
             ["--left-video", "left.avi", "--right-video", "gone.avi", "--out", "{out}"], ERROR, "rig",
             names=("gone.avi",)),
        Case("video:left_empty_file", "rig videos", lambda d, c: (_video_setup()(d, c), w(d, "left.avi", b""))[0],
             ["--left-video", "left.avi", "--right-video", "right.avi", "--out", "{out}"], ERROR, "rig",
             names=("left.avi",)),
        Case("video:left_is_a_folder", "rig videos", lambda d, c: (os.makedirs(d / "vid"), _video_setup()(d, c))[1],
             ["--left-video", "vid", "--right-video", "right.avi", "--out", "{out}"], ERROR, "rig", names=("vid",)),
        Case("video:left_png_not_video", "rig videos",
             lambda d, c: (w(d, "one.png", enc(c.pair(BASE)[0])), _video_setup()(d, c))[1],
             ["--left-video", "one.png", "--right-video", "right.avi", "--out", "{out}"], EITHER, "rig",
             names=("one.png",)),
        Case("video:only_left", "rig videos", _video_setup(), ["--left-video", "left.avi", "--out", "{out}"], ERROR,
             "rig", names=("--right-video",)),
        Case("video:different_lengths", "rig videos", _video_setup(right_frames=2),
             ["--left-video", "left.avi", "--right-video", "right.avi", "--every", "1", "--out", "{out}"], EITHER,
             "rig", names=("right.avi",)),
        Case("video:every_0", "option value", _video_setup(),
             ["--left-video", "left.avi", "--right-video", "right.avi", "--every", "0", "--out", "{out}"], ERROR,
             "rig", names=("--every",)),
        Case("video:every_-1", "option value", _video_setup(),
             ["--left-video", "left.avi", "--right-video", "right.avi", "--every=-1", "--out", "{out}"], ERROR,
             "rig", names=("--every",)),
        Case("video:every_x", "option value", _video_setup(),
             ["--left-video", "left.avi", "--right-video", "right.avi", "--every", "x", "--out", "{out}"], ERROR,
             "rig", names=("--every",)),
    ]
    return cases


def build_cases(keys: dict | None = None) -> list[Case]:
    return (control_cases() + damage_cases() + name_cases() + option_cases() + output_cases() + rig_cases()
            + config_cases(keys or FALLBACK_KEYS))


# --- running a command ---------------------------------------------------------------------------------------

# the command, started through a launcher that limits its memory and gives SIGINT its default action (a bench
# started in the background inherits SIGINT ignored, and an ignored signal stays ignored across exec; a user's
# terminal delivers it)
LAUNCH = ("import os, resource, signal, sys; resource.setrlimit(resource.RLIMIT_AS, ({0}, {0})); "
          "signal.signal(signal.SIGINT, signal.SIG_DFL); "
          "os.execv(sys.executable, [sys.executable, '-m', 'pipeline.cli', 'calibrate'] + sys.argv[1:])")


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def fill_args(args: list, fill: dict) -> list:
    out = []
    for a in args:
        key = a[1:-1] if a.startswith("{") and a.endswith("}") and a.count("{") == 1 else None
        if key is not None and isinstance(fill.get(key), bytes):
            out.append(fill[key])
        else:
            out.append(a.format(**{k: (os.fsdecode(v) if isinstance(v, bytes) else v) for k, v in fill.items()
                                   if isinstance(v, (str, bytes, int, float))}))
    return out


def run_command(args: list, d: Path, code: Path, logs: Path, label: str = "", timeout: float = CASE_TIMEOUT_S,
                signal_at: Callable | None = None) -> dict:
    """One calibrate in d: {rc (None: timeout), stderr, stdout, orphans, sent (the signal sent), seconds}."""
    tag = uuid.uuid4().hex
    cmd = [sys.executable, "-c", LAUNCH.format(MEMORY_LIMIT), *args]
    t0, started_ns = time.time(), time.time_ns() - 10_000_000
    err_path, out_path = logs / f"stderr{label}.txt", logs / f"stdout{label}.txt"
    with open(err_path, "wb") as err, open(out_path, "wb") as out:
        proc = subprocess.Popen(cmd, cwd=d, env=case_env(code, tag), stdout=out, stderr=err,
                                stdin=subprocess.DEVNULL, start_new_session=True)
        sent = signal_at(proc, d) if signal_at else None
        try:
            rc = proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            rc = None
            for pid in [proc.pid, *tagged_processes(tag)]:
                try:
                    os.kill(pid, signal.SIGKILL)
                except OSError:
                    pass
            proc.wait()
    seconds = time.time() - t0
    deadline = time.time() + ORPHAN_WAIT_S
    left = [p for p in tagged_processes(tag) if _alive(p)]
    while left and time.time() < deadline:
        time.sleep(0.1)
        left = [p for p in left if _alive(p)]
    names = [_comm(p) for p in left]
    for pid in left:   # ours: started by this case's command
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
    return {"rc": rc, "stderr": err_path.read_bytes().decode("utf-8", "backslashreplace"),
            "stdout": out_path.read_bytes().decode("utf-8", "backslashreplace"), "orphans": names, "sent": sent,
            "seconds": seconds, "started_ns": started_ns}


# --- checks ----------------------------------------------------------------------------------------------------

def snapshot(d: Path, exclude=()) -> dict:
    """{relative path (bytes): what it is} of everything under d except the `exclude` paths (relative)."""
    root = os.fsencode(d)
    skip = {os.path.normpath(os.path.join(root, os.fsencode(e))) for e in exclude}
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = [n for n in dirnames if os.path.join(dirpath, n) not in skip]
        for n in dirnames + filenames:
            p = os.path.join(dirpath, n)
            if p in skip:
                continue
            try:
                st = os.lstat(p)
            except OSError:
                continue
            rel = os.path.relpath(p, root)
            if stat.S_ISLNK(st.st_mode):
                out[rel] = ("link", os.readlink(p))
            elif stat.S_ISDIR(st.st_mode):
                out[rel] = ("dir",)
            elif stat.S_ISREG(st.st_mode):
                out[rel] = ("file", _digest(p, st))
            else:
                out[rel] = ("special", stat.S_IFMT(st.st_mode))
    return out


def _digest(path: bytes, st) -> str:
    if st.st_size > 64 << 20 or not (st.st_mode & 0o444):
        return f"{st.st_size}:{st.st_mtime_ns}"
    try:
        with open(path, "rb") as f:
            return hashlib.sha256(f.read()).hexdigest()
    except OSError:
        return f"{st.st_size}:{st.st_mtime_ns}"


def lost_files(before: dict, after: dict) -> list[str]:
    return sorted(os.fsdecode(k) for k, v in before.items() if after.get(k) != v)


def is_temporary(name: bytes) -> bool:
    return b".stereocal-partial-" in name or name.endswith(b".tmp") or name == b".stereocal.lock"


def incomplete(path: bytes) -> str:
    """Why a final-named output file is not complete ("" when it looks complete)."""
    name = os.path.basename(path).lower()
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as err:
        return f"unreadable ({err.strerror})"
    if name.endswith(b".json"):
        try:
            json.loads(data)
        except ValueError:
            return "not complete JSON"
    elif name.endswith(b".png"):
        if not data.endswith(b"IEND\xaeB`\x82"):
            return "PNG without IEND"
    elif name.endswith(b".parquet"):
        if not (data.startswith(b"PAR1") and data.endswith(b"PAR1")):
            return "parquet without its footer"
    elif name.endswith(b".mcap"):
        if not data.endswith(b"\x89MCAP0\r\n"):
            return "MCAP without its closing magic"
    elif name.endswith(b".rrd"):
        if b"RRF2FOOT" not in data[-64:]:
            return "RRD without its footer"
    elif name.endswith((b".yaml", b".yml", b".txt")):
        if not data or not data.endswith(b"\n"):
            return "text cut short"
    return ""


def partial_outputs(d: Path, out: Path, before: dict) -> list[str]:
    """Final-named files under out, new or changed since `before`, that are not complete."""
    bad = []
    root = os.fsencode(d)
    for dirpath, _, filenames in os.walk(os.fsencode(out)):
        for n in filenames:
            p = os.path.join(dirpath, n)
            if is_temporary(n) or os.path.islink(p):
                continue
            rel = os.path.relpath(p, root)
            if rel in before and before[rel] == ("file", _digest(p, os.lstat(p))):
                continue
            why = incomplete(p)
            if why:
                bad.append(f"{os.fsdecode(rel)}: {why}")
    return bad


def load_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def check_calibration(folder: Path, spec: dict, allow_prior_only: bool, required=REQUIRED) -> str:
    """Why the calibration in `folder` is not a plausible result of the pair `spec` ("" when it is)."""
    cal = load_json(folder / "calibration.json")
    if cal is None:
        return f"{folder.name}/calibration.json missing or unreadable"
    missing = [n for n in required if not (folder / n).is_file()]
    if missing:
        return f"files missing in {folder.name}: {', '.join(missing)}"
    try:
        params = cal["parameters"]
        values = {k: v["value"] for k, v in params.items()}
        flags = cal.get("flags") or {}
        size = (cal["image_size"]["width"], cal["image_size"]["height"])
    except (KeyError, TypeError):
        return "calibration.json without parameters / image_size"
    bad = [k for k, v in values.items() if not isinstance(v, (int, float)) or not math.isfinite(v)]
    if bad:
        return f"non-finite values: {bad}"
    fx = values["fx"]
    sigma, source = params["fx"].get("sigma"), params["fx"].get("source")
    if fx <= 0:
        return f"fx {fx} <= 0"
    prior_only = cal.get("model") == "prior" or flags.get("prior_only")
    if prior_only and not flags.get("prior_only"):
        return "a prior-only result (model prior) without the flag prior_only"
    if prior_only and not allow_prior_only:
        return "a prior-only result written with exit 0 without --allow-prior-only"
    if spec.get("prior_only") and not prior_only:
        return f"unrelated images calibrated as a geometric fit (fx {fx:.1f}, model {cal.get('model')})"
    if spec.get("size") and size != tuple(spec["size"]):
        return f"image_size {size[0]}x{size[1]}, the input is {spec['size'][0]}x{spec['size'][1]}"
    weak = flags.get("f_unobservable") or flags.get("f_weak")
    truth = spec.get("truth")
    if truth and not prior_only and abs(fx / truth - 1) > FX_TOLERANCE and not weak:
        return (f"fx {fx:.1f} +- {sigma:.1f} px [{source}], truth {truth:.1f} ({100 * (fx / truth - 1):+.0f} %), "
                f"without f_unobservable / f_weak")
    if spec.get("flag_f") and not (flags.get("f_unobservable") or source == "prior"):
        return (f"fx {fx:.1f} +- {sigma:.1f} px [{source}] on a pair that cannot show f, not flagged f_unobservable"
                + (" (f_weak only)" if flags.get("f_weak") else ""))
    if spec.get("check"):
        return spec["check"](cal)
    return ""


def names_all(names: tuple, stderr: str, fill: dict) -> bool:
    """stderr names each of `names` (a string or a tuple of alternatives; "{x}" filled from fill)."""
    def filled(n):
        try:
            return fill_args([n], fill)[0]
        except (KeyError, IndexError):
            return n
    for need in names:
        options = need if isinstance(need, tuple) else (need,)
        if not any(os.fsdecode(filled(o)) in stderr for o in options):
            return False
    return True


def has_traceback(stderr: str) -> bool:
    return "Traceback (most recent call last)" in stderr or "Fatal Python error" in stderr


def last_line(text: str) -> str:
    lines = [l for l in text.strip().splitlines() if l.strip()]
    return lines[-1][:300] if lines else ""


def failure(res: dict, lost: list, partial=(), own_signal=None) -> tuple[str, str] | None:
    """The first failure class that applies to a finished command, or None."""
    if res["rc"] is None:
        return "hang", f"no end after {CASE_TIMEOUT_S} s"
    if lost:
        return "data_lost", f"inputs changed or gone: {lost[:5]}"
    if partial:
        return "data_lost", f"partial under a final name: {partial[:3]}"
    if has_traceback(res["stderr"]):
        tb = [l for l in res["stderr"].splitlines() if l.strip()]
        return "traceback", (tb[-1][:300] if tb else "Traceback")
    if res["rc"] < 0 and -res["rc"] != own_signal:
        try:
            name = signal.Signals(-res["rc"]).name
        except ValueError:
            name = str(-res["rc"])
        return "traceback", f"died of signal {name}"
    if res["orphans"]:
        return "orphan", f"processes left: {res['orphans']}"
    return None


def judge_single(case: Case, d: Path, fill: dict, res: dict, before: dict, args: list) -> tuple[str, str]:
    out = d / fill.get("out", "out") if not os.path.isabs(fill.get("out", "out")) else Path(fill["out"])
    spec = fill.get("pair") or {}
    allow = "--allow-prior-only" in args
    if res["rc"] == 0:
        problem = check_calibration(out, spec, allow) if out.is_dir() else f"{out} not written"
        if problem:
            return "silent_wrong", problem
        if "ok" not in case.expect:
            return "silent_wrong", "a bad input accepted: exit 0, " + _cal_summary(out)
        return "ok", _cal_summary(out)
    rejects = load_json(out / "rejects.json") if out.is_dir() else None
    fresh = (out / "calibration.json").is_file() and before.get(
        os.fsencode(os.path.relpath(out / "calibration.json", d))) is None
    if out.is_dir() and (out / "calibration.json").is_file() and (rejects or fresh):
        return "silent_wrong", (f"calibration.json beside a rejects.json that lists the pair (exit {res['rc']})"
                                if rejects else f"calibration.json written with exit {res['rc']}")
    if not names_all(case.names, res["stderr"], fill):
        return "unnamed_error", f"exit {res['rc']}: {last_line(res['stderr'])}"
    if "clean_error" in case.expect:
        return "clean_error", f"exit {res['rc']}: {last_line(res['stderr'])}"
    return "refused_good", f"exit {res['rc']}: {last_line(res['stderr'])}"


def _cal_summary(folder: Path) -> str:
    cal = load_json(folder / "calibration.json") or {}
    try:
        fx = cal["parameters"]["fx"]
        flags = [k for k, v in cal["flags"].items() if v and k not in ("b_from_prior", "b_placeholder",
                                                                      "distortion_fixed")]
        return f"fx {fx['value']:.1f} +- {fx['sigma']:.1f} [{fx['source']}] flags {flags}"
    except (KeyError, TypeError):
        return ""


def _same(a, b) -> bool:
    return os.path.normpath(os.fsencode(a)) == os.path.normpath(os.fsencode(b))


def judge_folder(case: Case, d: Path, fill: dict, res: dict, before: dict, args: list) -> tuple[str, str]:
    out = d / fill.get("out", "out")
    specs = fill["pairs"]
    allow = "--allow-prior-only" in args
    if res["rc"] == 2 and not (out / "rejects.json").is_file():     # the whole folder refused
        named = names_all(case.names, res["stderr"], fill)
        if not named:
            return "unnamed_error", f"exit 2: {last_line(res['stderr'])}"
        if "clean_error" in case.expect:
            return "clean_error", f"exit 2: {last_line(res['stderr'])}"
        return "refused_good", f"the whole folder refused for one pair: {last_line(res['stderr'])}"
    rejects = load_json(out / "rejects.json")
    if not isinstance(rejects, list):
        return ("silent_wrong", "exit 0 without OUT/rejects.json") if res["rc"] == 0 else \
            ("unnamed_error", f"exit {res['rc']} without rejects.json: {last_line(res['stderr'])}")
    problems, rejected_specs = [], []
    reject_names = [r.get("pair") for r in rejects if isinstance(r, dict)]
    if len(set(reject_names)) != len(reject_names):
        problems.append(f"duplicate pair names in rejects.json: {reject_names}")
    fresh = lambda p: p.stat().st_mtime_ns >= res["started_ns"]   # written by this run
    folders = {p.parent.name: p.parent for p in out.glob("*/calibration.json") if fresh(p)}
    keys = _parquet_keys(out / "calibrations.parquet")
    flat = out / "calibration.json"   # a folder of one pair: OUT itself (the module docstring)
    if flat.is_file() and fresh(flat):
        names = sorted({k for k, _ in keys or []})
        if len(names) == 1:
            folders[names[0]] = out
        else:
            problems.append(f"OUT/calibration.json written, calibrations.parquet names {names}")
    elif flat.is_file() and rejects and not folders:
        problems.append("a stale OUT/calibration.json beside rejects.json")
    calibrated = sorted(folders)
    stale = [n for n in reject_names if n and (out / n / "calibration.json").is_file()]
    if stale:
        problems.append(f"stale calibration.json beside rejects.json for {stale}")
    if keys is not None and len(set(keys)) != len(keys):
        problems.append(f"duplicate (pair, method) rows in calibrations.parquet: {sorted(keys)[:6]}")
    counted = [s for s in specs if s.get("role") != "absent"]
    for s in specs:
        hit = [r for r in rejects if isinstance(r, dict) and (_same(r.get("left", ""), s["left"])
                                                              or (s.get("name") and r.get("pair") == s["name"]))]
        name = s.get("name")
        done = name is not None and name in calibrated
        label = name or os.fsdecode(s["left"])
        if s.get("role") == "absent":
            if done or hit:
                problems.append(f"{label} beyond --limit was calibrated or rejected")
            continue
        if hit:
            rejected_specs.append(s)
            if s["role"] == "good":
                return "refused_good", f"good pair {label} rejected: {hit[0].get('reason', '')[:200]}"
            if not _named_reject(s, hit[0], res["stderr"]):
                problems.append(f"reject of {label} not named in stderr")
        elif done:
            problem = check_calibration(folders[name], s, allow)
            if problem:
                problems.append(f"{name}: {problem}")
            elif s["role"] == "bad":
                problems.append(f"a bad pair accepted: {name} calibrated, {_cal_summary(folders[name])}")
        elif name is not None:
            problems.append(f"pair {label} silently dropped (neither calibrated nor in rejects.json)")
    unnamed = [s for s in counted if s.get("name") is None and s not in rejected_specs]
    if len(calibrated) + len(rejects) < len(counted):
        problems.append(f"{len(counted)} pairs in, {len(calibrated)} calibrated ({calibrated}) + {len(rejects)} "
                        f"rejected: a pair silently dropped or overwritten")
    for name in calibrated:   # the pairs of unknown name (collisions): each calibration plausible
        s = next((x for x in specs if x.get("name") == name), None)
        if s is None and unnamed:
            problem = check_calibration(folders[name], {}, allow)
            if problem:
                problems.append(f"{name}: {problem}")
    expected_rc = 0 if not rejects else 2 if not calibrated else 1
    if res["rc"] != expected_rc:
        problems.append(f"exit {res['rc']}, documented {expected_rc} ({len(calibrated)} calibrated, "
                        f"{len(rejects)} rejected)")
    if problems:
        return "silent_wrong", "; ".join(problems)[:600]
    if rejects:
        return ("clean_skip", f"rejected {reject_names}: {rejects[0].get('reason', '')[:160]}") \
            if "clean_skip" in case.expect else ("refused_good", f"rejected {reject_names}")
    return ("ok", f"{len(calibrated)} calibrated") if "ok" in case.expect else \
        ("silent_wrong", f"bad input accepted: {len(calibrated)} calibrated, no reject")


def _named_reject(spec: dict, reject: dict, stderr: str) -> bool:
    words = [reject.get("pair") or "", os.path.basename(os.fsdecode(spec["left"])),
             os.path.basename(os.fsdecode(spec["right"] or ""))]
    return any(w_ and w_ in stderr for w_ in words)


def _parquet_keys(path: Path):
    if not path.is_file():
        return None
    try:
        import pyarrow.parquet as pq
        t = pq.read_table(path, columns=["key", "method"]).to_pylist()
        return [(r["key"], r["method"]) for r in t]
    except Exception:
        return None


def judge_rig(case: Case, d: Path, fill: dict, res: dict, before: dict, args: list) -> tuple[str, str]:
    out = d / fill.get("out", "out")
    spec = fill.get("rig") or {}
    rejects = load_json(out / "rejects.json") if out.is_dir() else None
    if res["rc"] == 0:
        problem = check_calibration(out, spec, "--allow-prior-only" in args, REQUIRED + ("rig.json",))
        if problem:
            return "silent_wrong", problem
        left_out = [r.get("frame", "") for r in rejects or [] if isinstance(r, dict)]
        for bad, truth in spec.get("alternatives", ()):   # either rig's frames may be the ones kept
            if all(b in left_out for b in bad):
                spec = {**spec, "bad": bad, "truth": truth}
                problem = check_calibration(out, spec, "--allow-prior-only" in args, REQUIRED + ("rig.json",))
                if problem:
                    return "silent_wrong", problem
                break
        fitted = [b for b in spec.get("bad", []) if b not in left_out]
        if fitted:
            return "silent_wrong", f"frames that must be left out were fitted: {fitted} (left out: {left_out}); " \
                                   + _cal_summary(out)
        if spec.get("bad"):
            named = all(b in res["stderr"] for b in spec["bad"])
            if not named:
                return "unnamed_error", f"frames left out but not named in stderr: {spec['bad']}"
            if "clean_skip" in case.expect:
                return "clean_skip", f"left out {left_out}; " + _cal_summary(out)
        if "ok" not in case.expect and not spec.get("bad"):
            return "silent_wrong", "a bad input accepted: exit 0, " + _cal_summary(out)
        return "ok", _cal_summary(out)
    if out.is_dir() and (out / "calibration.json").is_file() and before.get(
            os.fsencode(os.path.relpath(out / "calibration.json", d))) is None:
        return "silent_wrong", f"calibration.json written with exit {res['rc']}"
    if not names_all(case.names, res["stderr"], fill):
        return "unnamed_error", f"exit {res['rc']}: {last_line(res['stderr'])}"
    if "clean_error" in case.expect:
        return "clean_error", f"exit {res['rc']}: {last_line(res['stderr'])}"
    return "refused_good", f"exit {res['rc']}: {last_line(res['stderr'])}"


JUDGES = {"single": judge_single, "folder": judge_folder, "rig": judge_rig}


def _exclusions(fill: dict) -> tuple:
    out = fill.get("out", "out")
    return () if fill.get("protect_out") or os.path.isabs(out) else (out,)


def run_plain(case: Case, d: Path, c: Cache, code: Path, logs: Path) -> dict:
    fill = case.setup(d, c)
    args = fill_args(case.args, fill) + (["--quiet"] if case.quiet else [])
    before = snapshot(d, _exclusions(fill))
    res = run_command(args, d, code, logs)
    after = snapshot(d, _exclusions(fill))
    out = d / fill.get("out", "out") if not os.path.isabs(fill.get("out", "out")) else None
    partial = partial_outputs(d, out, before) if out is not None and out.is_dir() else []
    fail = failure(res, lost_files(before, after), partial)
    outcome, detail = fail or JUDGES[case.mode](case, d, fill, res, before, args)
    return {"class": outcome, "detail": detail, "rc": res["rc"], "stderr": last_line(res["stderr"]),
            "seconds": round(res["seconds"], 1)}


# --- special cases: reruns, two at once, signals ---------------------------------------------------------------

def _rerun_setup(kind: str, single: bool = False):
    def setup(d, c):
        if single:
            fill = good_single()(d, c)
            fill["pair"]["role"] = "bad"
            fill["victim"] = fill["left"]
            return fill
        specs = [write_pair(d, c, "s5e0", "a"), write_pair(d, c, BASE, "b"), write_pair(d, c, GOOD2, "c")]
        return {"out": "out", "pairs": specs, "victim": "in/b_left.png"}

    def damage(d, c, fill):
        victim = d / fill["victim"]
        left = cv2.imread(str(victim))
        data = {"garbage": lambda: garbage(), "truncated": lambda: truncate_half(victim.read_bytes()),
                "blank": lambda: enc(np.full_like(left, 128)),
                "identical": lambda: (d / fill["victim"].replace("left", "right")).read_bytes(),
                "size": lambda: enc(resized(left, 120, 120)),
                "unrelated": lambda: enc(c.pair(UNRELATED)[0])}[kind]()
        victim.write_bytes(data)
    setup.damage = damage
    return setup


def run_rerun(case: Case, d: Path, c: Cache, code: Path, logs: Path) -> dict:
    fill = case.setup(d, c)
    args = fill_args(case.args, fill) + ["--quiet"]
    first = run_command(args, d, code, logs, ".1")
    fail = failure(first, [])
    if fail or first["rc"] != 0:
        outcome, detail = fail or ("refused_good", f"the first run (all good) exit {first['rc']}: "
                                                   f"{last_line(first['stderr'])}")
        return {"class": outcome, "detail": "first run: " + detail, "rc": first["rc"],
                "stderr": last_line(first["stderr"]), "seconds": round(first["seconds"], 1)}
    case.setup.damage(d, c, fill)
    before = snapshot(d, ("out",))
    out_before = snapshot(d)
    res = run_command(args, d, code, logs, ".2")
    fail = failure(res, lost_files(before, snapshot(d, ("out",))))
    if fail:
        outcome, detail = fail
    elif "pairs" in fill:
        for s in fill["pairs"]:
            if s["left"] == fill["victim"]:
                s["role"] = "bad"
        probe = Case(case.name, case.finding, case.setup, case.args, case.expect, "folder",
                     names=(("b_left",),))
        outcome, detail = judge_folder(probe, d, fill, res, out_before, args)
    else:
        probe = Case(case.name, case.finding, case.setup, case.args, case.expect, "single", names=("p_left",))
        outcome, detail = judge_single(probe, d, fill, res, out_before, args)
    return {"class": outcome, "detail": detail, "rc": res["rc"], "stderr": last_line(res["stderr"]),
            "seconds": round(first["seconds"] + res["seconds"], 1)}


def _concurrent_setup(kind: str):
    def setup(d, c):
        if kind == "folder":
            fill = {"out": "out", "pairs": [write_pair(d, c, "s5e0", "a"), write_pair(d, c, BASE, "b")]}
            fill["argsets"] = [FOLDER_ARGS, FOLDER_ARGS]
        elif kind == "baselines":
            fill = good_single()(d, c)
            fill["argsets"] = [PAIR_ARGS + ["--baseline", "0.1"], PAIR_ARGS + ["--baseline", "0.3"]]
        else:
            fill = {**_rig_setup(0)(d, c), **good_single()(d, c)}
            fill["argsets"] = [["--rig", "rig", "--out", "{out}"], PAIR_ARGS + ["--baseline", "0.3"]]
        return fill
    return setup


def _consistent(folder: Path, key: str | None) -> str:
    """calibration.json, extrinsics.yml and calibrations.parquet of one folder tell the same b ("" if so)."""
    cal = load_json(folder / "calibration.json")
    if cal is None:
        return f"{folder.name}: calibration.json missing or unreadable"
    b = cal["parameters"]["b"]["value"]
    fs = cv2.FileStorage(str(folder / "extrinsics.yml"), cv2.FILE_STORAGE_READ) \
        if (folder / "extrinsics.yml").is_file() else None
    t = fs.getNode("T").mat() if fs is not None and fs.isOpened() else None
    if t is None:
        return f"{folder.name}: extrinsics.yml without T"
    if abs(float(np.linalg.norm(t)) - b) > 1e-6 * max(1.0, b):
        return f"{folder.name}: calibration.json b {b:.4f} but extrinsics.yml |T| {float(np.linalg.norm(t)):.4f}: " \
               "files of two runs mixed"
    return ""


def run_concurrent(case: Case, d: Path, c: Cache, code: Path, logs: Path) -> dict:
    fill = case.setup(d, c)
    argsets = [fill_args(a, fill) + ["--quiet"] for a in fill["argsets"]]
    before = snapshot(d, ("out",))
    results = [None, None]
    barrier = threading.Barrier(2)

    def go(i):
        barrier.wait()
        results[i] = run_command(argsets[i], d, code, logs, f".{i}")
    threads = [threading.Thread(target=go, args=(i,)) for i in (0, 1)]
    [t.start() for t in threads]
    [t.join() for t in threads]
    lost = lost_files(before, snapshot(d, ("out",)))
    seconds = round(max(r["seconds"] for r in results), 1)
    stderr = " | ".join(last_line(r["stderr"]) for r in results)
    for r in results:
        fail = failure(r, lost)
        if fail:
            return {"class": fail[0], "detail": fail[1], "rc": [x["rc"] for x in results], "stderr": stderr,
                    "seconds": seconds}
    out = d / "out"
    folders = [out / s["name"] for s in fill["pairs"]] if "pairs" in fill else [out]
    problems = [p for p in (_consistent(f, None) for f in folders) if p]
    partial = partial_outputs(d, out, {})
    rcs = [r["rc"] for r in results]
    if partial:
        return {"class": "data_lost", "detail": f"incomplete outputs: {partial[:3]}", "rc": rcs, "stderr": stderr,
                "seconds": seconds}
    if problems:
        return {"class": "silent_wrong", "detail": "; ".join(problems), "rc": rcs, "stderr": stderr,
                "seconds": seconds}
    refused = [r for r in results if r["rc"] != 0]
    if not refused:
        return {"class": "ok", "detail": "both ran, the outputs agree", "rc": rcs, "stderr": stderr,
                "seconds": seconds}
    if len(refused) == 2:
        return {"class": "refused_good", "detail": "both refused", "rc": rcs, "stderr": stderr, "seconds": seconds}
    named = "out" in refused[0]["stderr"] or "lock" in refused[0]["stderr"]
    return {"class": "clean_error" if named else "unnamed_error",
            "detail": f"one refused: {last_line(refused[0]['stderr'])}", "rc": rcs, "stderr": stderr,
            "seconds": seconds}


def _kill_setup(target: str):
    def setup(d, c):
        if target == "single":
            fill = good_single()(d, c)
            fill["argv"] = PAIR_ARGS
        elif target == "folder":
            fill = {"out": "out", "pairs": [write_pair(d, c, p, p) for p in ("s5e0", BASE, GOOD2)]}
            fill["argv"] = FOLDER_ARGS
        else:
            fill = _rig_setup(0)(d, c)
            fill["argv"] = ["--rig", "rig", "--out", "{out}"]
        return fill
    return setup


def _writing(out: Path, need: int) -> bool:
    """At least `need` folders under out hold a calibration.rrd / .mcap, final or temporary."""
    seen = set()
    for dirpath, _, filenames in os.walk(out):
        if any(n.startswith(("calibration.rrd", "calibration.mcap")) for n in filenames):
            seen.add(dirpath)
    return len(seen) >= need


def run_kill(sig: signal.Signals, moment: str, target: str):
    def runner(case: Case, d: Path, c: Cache, code: Path, logs: Path) -> dict:
        fill = case.setup(d, c)
        args = fill_args(fill["argv"], fill) + ["--quiet"]
        before = snapshot(d, ("out",))
        need = 2 if target == "folder" else 1

        def send(proc, d_):
            t0 = time.time()
            while proc.poll() is None and time.time() - t0 < 90:
                if moment == "write" and _writing(d_ / "out", need):
                    break
                if moment == "early" and ((d_ / "out" / ".stereocal.lock").exists() or time.time() - t0 > 4.0):
                    time.sleep(0.3)
                    break
                time.sleep(0.002)
            if proc.poll() is not None:
                return None
            if sig == signal.SIGINT:   # Ctrl-C: the terminal signals the whole foreground group
                os.killpg(proc.pid, sig)
            else:
                os.kill(proc.pid, sig)
            return int(sig)
        for attempt in range(3):
            shutil.rmtree(d / "out", ignore_errors=True)
            res = run_command(args, d, code, logs, f".{attempt}", signal_at=send)
            if res["sent"]:
                break
        out = d / "out"
        partial = partial_outputs(d, out, {}) if out.is_dir() else []
        temps = [os.fsdecode(n) for _, _, fs in os.walk(os.fsencode(out)) for n in fs if is_temporary(n)]
        fail = failure(res, lost_files(before, snapshot(d, ("out",))), partial, own_signal=int(sig))
        base = {"rc": res["rc"], "stderr": last_line(res["stderr"]), "seconds": round(res["seconds"], 1)}
        if fail:
            return {"class": fail[0], "detail": fail[1], **base}
        if not res["sent"]:
            return {"class": "ok", "detail": "finished before the signal could be sent (3 tries)", **base}
        if res["rc"] == 0:
            return {"class": "silent_wrong", "detail": f"exit 0 after {sig.name}", **base}
        return {"class": "clean_error", "detail": f"stopped, exit {res['rc']}"
                + (f"; temporary files left: {temps[:3]}" if temps else ""), **base}
    return runner


# --- the run ---------------------------------------------------------------------------------------------------

def run_case(case: Case, c: Cache, code: Path, tmp: Path, index: int) -> dict:
    if case.non_root and os.geteuid() == 0:
        return {"name": case.name, "finding": case.finding, "class": "skipped",
                "detail": "running as root: file modes do not bind", "rc": None, "stderr": "", "seconds": 0}
    box = tmp / f"case{index:03d}"
    d = box / "w"
    d.mkdir(parents=True)
    t0 = time.time()
    try:
        result = (case.run or run_plain)(case, d, c, code, box)
    except Exception as err:   # the bench's own failure: shown, not counted as the command's
        result = {"class": "bench_error", "detail": f"{type(err).__name__}: {err}", "rc": None, "stderr": "",
                  "seconds": round(time.time() - t0, 1)}
    finally:
        _restore_modes(d)
    return {"name": case.name, "finding": case.finding, **result}


def _restore_modes(d: Path) -> None:
    """Undo the chmods of the cases (so the folder can be removed)."""
    for dirpath, dirnames, filenames in os.walk(d):
        for n in dirnames + filenames:
            p = os.path.join(dirpath, n)
            try:
                if not os.path.islink(p):
                    os.chmod(p, 0o755 if os.path.isdir(p) else 0o644)
            except OSError:
                pass


def select(cases: list[Case], only) -> list[Case]:
    if not only:
        return cases
    chosen = [c for c in cases if any(c.name == o or (o.endswith("*") and c.name.startswith(o[:-1])) for o in only)]
    unknown = [o for o in only if not any(c.name == o or (o.endswith("*") and c.name.startswith(o[:-1]))
                                          for c in cases)]
    if unknown:
        raise SystemExit(f"unknown case(s): {unknown}")
    return chosen


def imported_pipeline(code: Path) -> str:
    r = subprocess.run([sys.executable, "-c", "import pipeline; print(pipeline.__file__)"], env=case_env(code),
                       capture_output=True, text=True, cwd=tempfile.gettempdir())
    return r.stdout.strip() or r.stderr.strip()[-200:]


def run(code: Path = ROOT, jobs: int = 2, only=(), verbose: bool = False, cache_dir: Path | None = None,
        keep: Path | None = None) -> dict:
    """Run the cases (all, or those `only` names) against the checkout `code`; returns the counts (and with
    verbose every case's result)."""
    summary, results = _run(code, jobs, only, cache_dir, keep)
    return {**summary, "results": results} if verbose else summary


def _run(code: Path, jobs: int, only, cache_dir: Path | None, keep: Path | None) -> tuple[dict, list]:
    code = Path(code).resolve()
    t0 = time.time()
    keys, key_source = config_keys(code)
    cases = select(build_cases(keys), only)
    work = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="stereocal-reliability-calibrate-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        cache = make_cache(Path(cache_dir) if cache_dir else work / "cache")
        tmp = work / "cases"
        if tmp.exists():
            _restore_modes(tmp)
            shutil.rmtree(tmp)
        tmp.mkdir()
        with ThreadPoolExecutor(max(1, jobs)) as pool:
            results = list(pool.map(lambda ic: run_case(ic[1], cache, code, tmp, ic[0]), enumerate(cases)))
    finally:
        if not keep:
            _restore_modes(work)
            shutil.rmtree(work, ignore_errors=True)
    counts = {k: 0 for k in CLASSES}
    for r in results:
        counts[r["class"]] = counts.get(r["class"], 0) + 1
    summary = {"code": str(code), "imported": imported_pipeline(code), "truth": cache.truth_source,
               "config_keys": key_source, "cases": len(results), "counts": counts,
               "failures": sum(v for k, v in counts.items() if k not in FINE + ("skipped",)),
               "seconds": round(time.time() - t0)}
    return summary, results


def markdown(results: list[dict]) -> str:
    rows = ["| case | finding | outcome |", "|---|---|---|"]
    for r in results:
        detail = (r["detail"] or "").replace("|", "\\|").replace("\n", " ")[:160]
        rows.append(f"| `{r['name']}` | {r['finding']} | {r['class']}{': ' + detail if detail else ''} |")
    return "\n".join(rows)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--code", type=Path, default=ROOT, help="checkout whose pipeline runs (default: this one)")
    parser.add_argument("--jobs", type=int, default=2, help="cases run at once (default 2)")
    parser.add_argument("--only", default="", help="comma-separated case names, NAME* a prefix (default: all)")
    parser.add_argument("--verbose", action="store_true", help="print a table of every case's outcome, and every "
                                                               "result in the JSON")
    parser.add_argument("--markdown", action="store_true", help="print a markdown table: case, finding, outcome")
    parser.add_argument("--cache", type=Path, help="keep the renders here and reuse them (default: temporary)")
    parser.add_argument("--keep", type=Path, help="work in this folder and keep every case's files")
    parser.add_argument("--list", action="store_true", help="list the cases and exit")
    args = parser.parse_args(argv)
    if args.list:
        keys, _ = config_keys(args.code.resolve())
        for case in build_cases(keys):
            print(f"{case.name}\t{case.finding}\t{'/'.join(case.expect)}")
        return 0
    only = [n for n in args.only.split(",") if n]
    summary, results = _run(args.code, args.jobs, only, args.cache, args.keep)
    if args.verbose:
        width = max(len(r["name"]) for r in results) if results else 10
        for r in results:
            print(f"{r['name']:<{width}}  {r['class']:<13} {r['detail'][:150]}")
    if args.markdown:
        print(markdown(results))
    if args.verbose:
        summary["results"] = results
    print(json.dumps(summary, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
