"""Hand-made bad inputs against `pipeline ingest`, one case per reliability finding, printed as JSON counts.
Run by hand, not as a test (each case is one ingest in a subprocess, a few seconds each):

    .venv/bin/python bench/reliability_ingest.py [--code DIR] [--jobs 2] [--only NAME,...] [--verbose]

or, from Python, `run(code, jobs, only, verbose)` -> the same counts as a dict.

--code: the checkout whose `pipeline` runs (PYTHONPATH of the subprocesses; default this one), so the same cases
measure an older commit. Counts:
- cases; tracebacks: stderr holds 'Traceback';
- clean_rejects: a bad input rejected in rejects.parquet with its file (and field) in the reason, or a bad
  --out refused with exit 2 and the path named;
- wrong_labels: a bad input accepted, an accepted sample whose labels leave the documented ranges
  (docs/raw-layouts.md: fov 10..170 deg, b 0.01..5 m, |pitch| < 90 deg, finite, principal point inside the
  image), labels that are not the input's (a comment or a duplicate line read as the value), or a manifest
  left beside shards that no longer match it;
- data_lost: a good input missing from the output, or a file of the user's in --out gone or changed;
- processes_left: a process of a killed ingest still alive seconds later; hangs: an ingest that never ends;
- ok: cases handled as expected (clean reject, clean error or correct accept, and nothing lost).

CASES is a list of Case records: add one to extend the table.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
SIZE = 48                        # raw and stored size of the CVGL base render (no resize: the raw bytes are kept)
FOV_RANGE = (10.0, 170.0)        # the documented plausible ranges (docs/raw-layouts.md)
B_RANGE = (0.01, 5.0)
EP0 = "Town01/episode_0000"      # the episode most cases damage
K0, K1 = "Town01-ep0000-f00000", "Town01-ep0000-f00001"
DAIMLER_STEM = "town01_000000_000000"
DK = DAIMLER_STEM
CASE_SECONDS = 180               # an ingest still running after this is a hang


@dataclass
class Case:
    name: str
    finding: str
    dataset: str                                   # cvgl or daimler
    setup: Callable = lambda raw, out: None        # mutates the copied raw tree and/or prepares --out
    expect: str = "reject"                         # reject, accept, error, or special (run replaces the run)
    bad_keys: tuple = ()                           # keys that must be rejected (reject) or accepted (accept)
    bad_source: str = ""                           # reject: some reject row's source or reason holds this
    file: str | tuple = ""                         # reject: each bad key's reason names this file (all these) ...
    field: str = ""                                # ... and this field
    extra_good: tuple = ()                         # keys the case adds that must be written
    args: tuple = ()                               # extra ingest options
    out_arg: Callable | None = None                # error: the --out path (from the case folder)
    check: Callable | None = None                  # accept: (rows, raw) -> problem or ""
    run: Callable | None = None                    # special: (case, work, code) -> result dict
    collision: bool = False                        # reject: colliding keys; both written under distinct keys is
                                                   # fine too


# --- helpers to damage a tree ----------------------------------------------------

def params_edit(fn):
    def setup(raw, out):
        p = raw / EP0 / "params.txt"
        p.write_text(fn(p.read_text()))
    return setup


def set_param(name, value):
    return params_edit(lambda t: "\n".join(f"{name}: {value}" if line.startswith(f"{name}:") else line
                                           for line in t.splitlines()) + "\n")


def write_bytes(rel, data):
    def setup(raw, out):
        (raw / rel).write_bytes(data(raw / rel) if callable(data) else data)
    return setup


def garbage(path: Path) -> bytes:
    return bytes(np.random.default_rng(0).integers(0, 256, 400, dtype=np.uint8))


def truncated(path: Path) -> bytes:
    data = path.read_bytes()
    return data[: len(data) // 2]


def npy(array):
    def make(path: Path) -> bytes:
        shape = np.load(path).shape
        import io
        buf = io.BytesIO()
        np.save(buf, array(shape))
        return buf.getvalue()
    return make


def symlink(rel, target):
    def setup(raw, out):
        (raw / rel).symlink_to(target)
    return setup


def both(*setups):
    def setup(raw, out):
        for s in setups:
            s(raw, out)
    return setup


def copy_frame(src_ep, dst_ep, frame_from, frame_to, depth=True):
    """A copy of a good frame under another episode folder and/or frame name (bytes are file names)."""
    def setup(raw, out):
        src, dst = os.fsencode(raw / src_ep), os.fsencode(raw) + b"/" + dst_ep
        os.makedirs(dst, exist_ok=True)
        if not os.path.exists(os.path.join(dst, b"params.txt")):
            shutil.copy(os.path.join(src, b"params.txt"), os.path.join(dst, b"params.txt"))
        kinds = (b"LeftRGB_", b"RightRGB_") + ((b"LeftDepth_", b"RightDepth_") if depth else ())
        for kind in kinds:
            ext = b".npy" if b"Depth" in kind else b".png"
            shutil.copy(os.path.join(src, kind + frame_from + ext), os.path.join(dst, kind + frame_to + ext))
    return setup


def user_file(rel, data=b"mine"):
    def setup(raw, out):
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        (out / rel).write_bytes(data)
    return setup


def camera_edit(fn, stem=DAIMLER_STEM):
    def setup(raw, out):
        p = raw / "camera" / "test" / stem.split("_")[0] / f"{stem}_camera.json"
        data = json.loads(p.read_text())
        result = fn(data)
        p.write_text(result if isinstance(result, str) else json.dumps(data))
    return setup


def camera_set(section, name, value):
    return camera_edit(lambda d: d[section].__setitem__(name, value))


def daimler_file(kind, stem=DAIMLER_STEM):
    folder, suffix = {"left": ("leftImg8bit", "leftImg8bit.png"), "right": ("rightImg8bit", "rightImg8bit.png"),
                      "disparity": ("disparity", "disparity.png"), "camera": ("camera", "camera.json")}[kind]
    return f"{folder}/test/{stem.split('_')[0]}/{stem}_{suffix}"


def daimler_copy(stem_to):
    def setup(raw, out):
        for kind in ("left", "right", "disparity", "camera"):
            shutil.copy(raw / daimler_file(kind), raw / daimler_file(kind, stem_to))
    return setup


def fov_is(fov_deg):
    """accept check: fx of the episode's samples comes from this fov (the stored size is the raw size)."""
    def check(rows, raw):
        expected = (SIZE / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
        got = rows[rows.key.str.startswith("Town01-ep0000-")].fx
        return "" if len(got) and np.allclose(got, expected, rtol=1e-9) else f"fx {list(got)} != {expected}"
    return check


def both_or_neither(a_src: str, b_src: str):
    """accept check for colliding keys: both inputs written under distinct keys (none overwrote the other)."""
    def check(rows, raw):
        sources = set(rows.source_left)
        have = [any(a_src in s for s in sources), any(b_src in s for s in sources)]
        return "" if all(have) else f"written: {a_src}: {have[0]}, {b_src}: {have[1]}"
    return check


# --- special cases: processes and manifests --------------------------------------

def _children(pid: int) -> list[int]:
    kids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                kids.append(int(entry.name))
    return kids


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _busy_workers(pid: int) -> list[int]:
    """The pool workers of `pid` that have started a task (torch is mapped: build_shard's module is loaded)."""
    return [k for k in _children(pid) if b"multiprocessing.spawn" in _cmdline(k) and _maps_torch(k)]


def _maps_torch(pid: int) -> bool:
    try:
        return b"libtorch" in Path(f"/proc/{pid}/maps").read_bytes()
    except OSError:
        return False


def run_sigkill_workers(case, work, code):
    """SIGKILL an ingest with --workers 2 while both workers are in a task. The workers are stopped (SIGSTOP)
    first, so that none can end on its own: only the kernel's parent-death signal can end them in time."""
    raw, out = work / "raw", work / "out"
    with open(work / "stderr", "wb") as err:   # a file, not a pipe: a worker left alive would hold a pipe open
        proc = subprocess.Popen(ingest_cmd(case, raw, out, ("--workers", "2", "--shard-size", "1")),
                                env=env(code), cwd=work, stdout=subprocess.DEVNULL, stderr=err)
    deadline, workers = time.time() + 120, []
    while time.time() < deadline and proc.poll() is None and len(workers) < 2:
        workers = _busy_workers(proc.pid)
        time.sleep(0.01)
    for k in workers:
        os.kill(k, signal.SIGSTOP)
    kids = _children(proc.pid)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 5
    while time.time() < deadline and any(_alive(k) for k in kids):
        time.sleep(0.1)
    left = [k for k in kids if _alive(k)]
    for k in left:            # ours: started by this case's ingest
        os.kill(k, signal.SIGKILL)
    stderr = (work / "stderr").read_text(errors="replace")
    return {"traceback": "Traceback" in stderr, "processes_left": bool(left),
            "clean": len(workers) >= 2 and not left,
            "detail": f"busy workers seen {len(workers)}, children {len(kids)}, left alive {len(left)}"}


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def _manifest_consistent(out: Path) -> str:
    path = out / "manifest.json"
    if not path.exists():
        return ""
    manifest = json.loads(path.read_text())
    for split in manifest["splits"].values():
        for shard in split["shards"]:
            p = out / shard["path"]
            if not p.exists() or hashlib.sha256(p.read_bytes()).hexdigest() != shard["sha256"]:
                return f"manifest.json lists {shard['path']} but the file differs"
    return ""


def run_interrupted_rerun(case, work, code):
    raw, out = work / "raw", work / "out"
    first = subprocess.run(ingest_cmd(case, raw, out, ("--shard-size", "1")), env=env(code), cwd=work,
                           capture_output=True, text=True)
    for attempt in range(3):
        start = time.time()
        with open(work / "stderr", "wb") as err:
            proc = subprocess.Popen(ingest_cmd(case, raw, out, ("--shard-size", "1", "--size", "32")), env=env(code),
                                    cwd=work, stdout=subprocess.DEVNULL, stderr=err)
        while proc.poll() is None and not any(p.stat().st_mtime > start for p in (out / "_parts").glob("*.json")):
            time.sleep(0.005)
        killed = proc.poll() is None
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        stderr = (work / "stderr").read_text(errors="replace")
        if killed:
            break
    problem = _manifest_consistent(out)
    return {"traceback": "Traceback" in first.stderr + stderr, "wrong_label": bool(problem),
            "clean": killed and not problem and first.returncode == 0,
            "detail": problem or ("killed mid-way" if killed else "finished before the kill")}


# --- the cases --------------------------------------------------------------------

def a_file(path: Path) -> Path:
    path.write_text("x")
    return path


def _unwritable(work: Path) -> Path:
    if os.geteuid() != 0:
        ro = work / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        return ro / "out"
    return Path("/sys/kernel/stereocal-bench-out")   # root ignores modes; sysfs refuses a new folder


CASES = [
    # a read or decode error of one input is that input's reject, naming the file
    Case("params_not_utf8", "read error", "cvgl", write_bytes(f"{EP0}/params.txt", b"fov: 90\xff\xfe\n"),
         bad_keys=(K0, K1), file="params.txt"),
    Case("params_binary", "read error", "cvgl", write_bytes(f"{EP0}/params.txt", garbage),
         bad_keys=(K0, K1), file="params.txt"),
    Case("params_unreadable_dir", "read error", "cvgl",
         both(lambda raw, out: (raw / EP0 / "params.txt").unlink(),
              lambda raw, out: (raw / EP0 / "params.txt").mkdir()),
         bad_keys=(K0, K1), file="params.txt"),
    Case("left_png_garbage", "decode error", "cvgl", write_bytes(f"{EP0}/LeftRGB_000000.png", garbage),
         bad_keys=(K0,), file="LeftRGB_000000.png"),
    Case("right_png_truncated", "decode error", "cvgl", write_bytes(f"{EP0}/RightRGB_000000.png", truncated),
         bad_keys=(K0,), file="RightRGB_000000.png"),
    Case("right_png_empty", "decode error", "cvgl", write_bytes(f"{EP0}/RightRGB_000000.png", b""),
         bad_keys=(K0,), file="RightRGB_000000.png"),
    Case("depth_garbage", "decode error", "cvgl", write_bytes(f"{EP0}/RightDepth_000000.npy", garbage),
         bad_keys=(K0,), file="RightDepth_000000.npy"),
    Case("depth_all_inf", "wrong file named", "cvgl",
         write_bytes(f"{EP0}/RightDepth_000000.npy", npy(lambda s: np.full(s, np.inf, np.float32))),
         bad_keys=(K0,), file="RightDepth_000000.npy"),
    Case("depth_all_nan", "wrong file named", "cvgl",
         write_bytes(f"{EP0}/RightDepth_000000.npy", npy(lambda s: np.full(s, np.nan, np.float32))),
         bad_keys=(K0,), file="RightDepth_000000.npy"),
    Case("depth_negative", "wrong file named", "cvgl",
         write_bytes(f"{EP0}/RightDepth_000000.npy", npy(lambda s: np.full(s, -5.0, np.float32))),
         bad_keys=(K0,), file="RightDepth_000000.npy"),
    Case("depth_wrong_shape", "decode error", "cvgl",
         write_bytes(f"{EP0}/RightDepth_000000.npy", npy(lambda s: np.ones((4, 4), np.float32))),
         bad_keys=(K0,), file="RightDepth_000000.npy"),
    # label ranges and consistency
    Case("fov_180", "range", "cvgl", set_param("fov", "180"), bad_keys=(K0, K1), file="params.txt", field="fov"),
    Case("fov_1e-6", "range", "cvgl", set_param("fov", "1e-6"), bad_keys=(K0, K1), file="params.txt", field="fov"),
    Case("fov_0", "range", "cvgl", set_param("fov", "0"), bad_keys=(K0, K1), file="params.txt", field="fov"),
    Case("fov_negative", "range", "cvgl", set_param("fov", "-40"), bad_keys=(K0, K1), file="params.txt", field="fov"),
    Case("fov_5_implausible", "range", "cvgl", set_param("fov", "5"), bad_keys=(K0, K1), file="params.txt",
         field="fov"),
    Case("fov_175_implausible", "range", "cvgl", set_param("fov", "175"), bad_keys=(K0, K1), file="params.txt",
         field="fov"),
    Case("pitch_1e5", "range", "cvgl", set_param("pitch", "1e5"), bad_keys=(K0, K1), file="params.txt",
         field="pitch"),
    Case("pitch_90", "range", "cvgl", set_param("pitch", "90"), bad_keys=(K0, K1), file="params.txt", field="pitch"),
    Case("yaw_nonzero", "unsupported", "cvgl", set_param("yaw", "5"), bad_keys=(K0, K1), file="params.txt",
         field="yaw"),
    Case("roll_nonzero", "unsupported", "cvgl", set_param("roll", "-3"), bad_keys=(K0, K1), file="params.txt",
         field="roll"),
    Case("position_1e300", "range", "cvgl", set_param("x", "1e300"), bad_keys=(K0, K1), file="params.txt",
         field="b"),
    Case("zero_baseline", "range", "cvgl",
         both(set_param("x", "0"), set_param("y", "0"), set_param("z", "0")), bad_keys=(K0, K1), file="params.txt",
         field="b"),
    Case("comment_line_before", "consistency", "cvgl", params_edit(lambda t: "# fov: 10\n" + t), expect="accept",
         bad_keys=(K0, K1), check=None),   # check filled in below: fx from the real fov
    Case("comment_only_fov", "consistency", "cvgl",
         params_edit(lambda t: "\n".join("# " + line if line.startswith("fov:") else line for line in t.splitlines())),
         bad_keys=(K0, K1), file="params.txt", field="fov"),
    Case("duplicate_fov", "consistency", "cvgl", params_edit(lambda t: t + "fov: 60\n"), bad_keys=(K0, K1),
         file="params.txt", field="fov"),
    # the file system: links and names
    Case("fifo_pair", "hang", "cvgl",
         both(lambda raw, out: os.mkfifo(raw / EP0 / "LeftRGB_000009.png"),
              lambda raw, out: os.mkfifo(raw / EP0 / "RightRGB_000009.png")),
         bad_keys=("Town01-ep0000-f00009",), file="LeftRGB_000009.png"),
    Case("dangling_symlink_pair", "traceback", "cvgl",
         both(symlink(f"{EP0}/LeftRGB_000009.png", "nowhere.png"), symlink(f"{EP0}/RightRGB_000009.png", "gone.png")),
         bad_keys=("Town01-ep0000-f00009",), file="LeftRGB_000009.png"),
    Case("dangling_symlink_depth", "traceback", "cvgl",
         both(lambda raw, out: (raw / EP0 / "RightDepth_000000.npy").unlink(),
              symlink(f"{EP0}/RightDepth_000000.npy", "gone.npy")),
         bad_keys=(K0,), file="RightDepth_000000.npy"),
    Case("symlink_loop_pair", "traceback", "cvgl",
         both(symlink(f"{EP0}/LeftRGB_000009.png", "LeftRGB_000009.png"),
              symlink(f"{EP0}/RightRGB_000009.png", "RightRGB_000009.png")),
         bad_keys=("Town01-ep0000-f00009",), file="LeftRGB_000009.png"),
    Case("symlink_loop_episode", "traceback", "cvgl", symlink("Town01/episode_0009", "episode_0009"),
         bad_source="episode_0009"),
    Case("symlink_loop_town", "traceback", "cvgl", symlink("Town09", "Town09"), bad_source="Town09"),
    Case("non_utf8_frame_name", "traceback", "cvgl", copy_frame(EP0, b"Town01/episode_0000", b"000000", b"\xff"),
         bad_source="LeftRGB_"),
    Case("non_utf8_town_name", "traceback", "cvgl", copy_frame(EP0, b"Town\xff/episode_0007", b"000000", b"000000"),
         bad_source="Town\\xff"),
    Case("out_is_a_file", "traceback", "cvgl", expect="error", out_arg=lambda w: a_file(w / "f")),
    Case("out_parent_is_a_file", "traceback", "cvgl", expect="error", out_arg=lambda w: a_file(w / "f") / "out"),
    Case("out_not_writable", "traceback", "cvgl", expect="error", out_arg=_unwritable),
    # good data never lost
    # colliding keys: both rejected, each reason naming both files (docs/shards.md), or both written
    Case("key_collision_town", "data lost", "cvgl",
         both(copy_frame(EP0, b"Town 7/episode_0007", b"000000", b"000000"),
              copy_frame(EP0, b"Town_7/episode_0007", b"000001", b"000000")),
         bad_keys=("Town_7-ep0007-f00000",), file=("Town 7/", "Town_7/"), collision=True),
    Case("key_collision_frame", "data lost", "cvgl", copy_frame(EP0, b"Town01/episode_0000", b"000000", b"1"),
         bad_keys=(K1,), file=(f"{EP0}/LeftRGB_1.png", f"{EP0}/LeftRGB_000001.png"), collision=True),
    Case("empty_frame_suffix", "data lost", "cvgl", copy_frame(EP0, b"Town01/episode_0000", b"000000", b""),
         expect="accept", check=both_or_neither(f"{EP0}/LeftRGB_.png", f"{EP0}/LeftRGB_000000.png")),
    Case("user_tmp_in_out", "data lost", "cvgl", both(user_file("notes.tmp"), user_file("_parts/mine.tmp")),
         expect="accept"),
    Case("user_tar_in_out", "data lost", "cvgl", both(user_file("cvgl-mine-1.tar"), user_file("cvgl-train-000099.tar")),
         expect="accept"),
    Case("user_shard_tmp_in_out", "data lost", "cvgl", user_file("cvgl-train-000000.tar.tmp"), expect="accept"),
    Case("workers_sigkill", "process left", "cvgl", expect="special", run=run_sigkill_workers),
    Case("interrupted_rerun_changed_option", "stale manifest", "cvgl", expect="special", run=run_interrupted_rerun),
    # Daimler camera JSON and files
    Case("camera_bad_json", "read error", "daimler", write_bytes(daimler_file("camera"), b"{\"extrinsic\": "),
         bad_keys=(DK,), file="camera.json"),
    Case("camera_not_utf8", "read error", "daimler", write_bytes(daimler_file("camera"), b"{\xff\xfe}"),
         bad_keys=(DK,), file="camera.json"),
    Case("camera_list", "read error", "daimler", write_bytes(daimler_file("camera"), b"[1, 2]"),
         bad_keys=(DK,), file="camera.json"),
    Case("baseline_1e268", "range", "daimler", camera_set("extrinsic", "baseline", 1e268), bad_keys=(DK,),
         file="camera.json", field="baseline"),
    Case("u0_9e298", "range", "daimler", camera_set("intrinsic", "u0", 9e298), bad_keys=(DK,), file="camera.json",
         field="u0"),
    Case("v0_negative", "range", "daimler", camera_set("intrinsic", "v0", -50.0), bad_keys=(DK,), file="camera.json",
         field="v0"),
    Case("fx_tiny", "range", "daimler", camera_set("intrinsic", "fx", 1e-9), bad_keys=(DK,), file="camera.json",
         field="fx"),
    Case("fy_huge", "range", "daimler", camera_set("intrinsic", "fy", 1e9), bad_keys=(DK,), file="camera.json",
         field="fy"),
    Case("pitch_100_rad", "range", "daimler", camera_set("extrinsic", "pitch", 100.0), bad_keys=(DK,),
         file="camera.json", field="pitch"),
    Case("dx_huge", "range", "daimler", camera_set("intrinsic", "dx", -1e6), bad_keys=(DK,), file="camera.json",
         field="dx"),
    Case("camera_x_1e300", "range", "daimler", camera_set("extrinsic", "x", 1e300), bad_keys=(DK,),
         file="camera.json", field="x"),
    Case("disparity_garbage", "wrong file named", "daimler", write_bytes(daimler_file("disparity"), garbage),
         bad_keys=(DK,), file="disparity.png"),
    Case("right_garbage", "wrong file named", "daimler", write_bytes(daimler_file("right"), garbage),
         bad_keys=(DK,), file="rightImg8bit.png"),
    Case("left_truncated", "decode error", "daimler", write_bytes(daimler_file("left"), truncated),
         bad_keys=(DK,), file="leftImg8bit.png"),
    Case("daimler_key_collision", "data lost", "daimler",
         both(daimler_copy("town01_a b_000009"), daimler_copy("town01_a_b_000009")),
         bad_keys=("town01_a_b_000009",), file=("a b_000009", "a_b_000009"), collision=True),
]
CASES[[c.name for c in CASES].index("comment_line_before")].check = None  # set in main (needs the raw fov)


# --- running a case ------------------------------------------------------------------

def env(code: Path) -> dict:
    return {**os.environ, "PYTHONPATH": str(code), "PYTHONHASHSEED": "0"}


def ingest_cmd(case: Case, raw: Path, out: Path, extra=()) -> list[str]:
    size = ("--size", str(SIZE)) if case.dataset == "cvgl" else ("--size", "48")
    return [sys.executable, "-m", "pipeline.cli", "ingest", case.dataset, "--root", str(raw), "--out", str(out),
            *size, "--quiet", *case.args, *extra]


def read_rows(out: Path) -> pd.DataFrame:
    files = sorted(out.glob("*-*.parquet"))
    return pd.concat([pd.read_parquet(p) for p in files], ignore_index=True) if files else pd.DataFrame(
        columns=["key", "source_left", "fx", "fy", "px", "py", "b", "pitch", "width"])


def labels_out_of_range(rows: pd.DataFrame) -> list[str]:
    bad = []
    for r in rows.itertuples():
        values = [r.fx, r.fy, r.px, r.py, r.b, r.tx, r.ty, r.tz, r.pitch, r.d]
        fov = 2 * math.degrees(math.atan(r.width / 2.0 / r.fx)) if r.fx > 0 else float("nan")
        if not (all(map(math.isfinite, values)) and FOV_RANGE[0] <= fov <= FOV_RANGE[1] and r.fy > 0
                and B_RANGE[0] <= r.b <= B_RANGE[1] and abs(r.pitch) < math.pi / 2
                and 0 <= r.px <= r.width - 1 and 0 <= r.py <= r.height - 1):
            bad.append(r.key)
    return bad


def judge(case: Case, work: Path, proc, base_keys: set, user: dict) -> dict:
    res = {"traceback": "Traceback" in proc.stderr, "clean": False, "wrong_label": False, "data_lost": False,
           "processes_left": False, "detail": ""}
    out = work / "out"
    if case.expect == "error":
        path = str(case.out_arg_path)
        res["clean"] = proc.returncode == 2 and path in proc.stderr and not res["traceback"]
        res["detail"] = proc.stderr.strip().splitlines()[-1][:200] if proc.stderr.strip() else f"rc {proc.returncode}"
        return res
    if proc.returncode != 0:
        res["data_lost"] = True
        res["detail"] = f"rc {proc.returncode}: " + (proc.stderr.strip().splitlines() or [""])[-1][:200]
        return res
    rows = read_rows(out)
    rejects = pd.read_parquet(out / "rejects.parquet")
    written = set(rows.key)
    lost = sorted((base_keys - set(case.bad_keys if case.expect == "reject" else ())) - written)
    gone = [rel for rel, data in user.items() if not (out / rel).is_file() or (out / rel).read_bytes() != data]
    res["data_lost"] = bool(lost or gone)
    out_of_range = labels_out_of_range(rows)
    problems = [f"lost {lost}"] * bool(lost) + [f"user files gone {gone}"] * bool(gone)
    problems += [f"labels out of range {out_of_range}"] * bool(out_of_range)
    files, collision = (case.file,) if isinstance(case.file, str) else case.file, case.collision
    if case.collision and both_or_neither(*files)(rows, work / "raw") == "":
        case = Case(case.name, case.finding, case.dataset, expect="accept")   # both written: nothing overwritten
    if case.expect == "reject":
        accepted = sorted(set(case.bad_keys) & written)
        named = all(any(all(f in why for f in files) and case.field in why for why in rejects[rejects.key == k].reason)
                    for k in case.bad_keys)
        if case.bad_source:
            named = named and any(case.bad_source in s + " " + why for s, why in zip(rejects.source, rejects.reason))
        res["wrong_label"] = bool(accepted or out_of_range)
        res["clean"] = named and not accepted and not res["traceback"]
        problems += [f"accepted {accepted}"] * bool(accepted) + ["reason does not name the file/field"] * (not named)
        if not named:
            problems.append(" | ".join(rejects.reason.tolist())[:300])
    else:
        problem = case.check(rows, work / "raw") if case.check else ""
        res["wrong_label"] = bool(out_of_range) or (bool(problem) and "written" not in problem)
        res["data_lost"] = res["data_lost"] or "written" in problem
        res["clean"] = not problem and not res["traceback"]
        problems += [problem] * bool(problem)
    if collision:   # one of the two written under the shared key: the other input is lost, not mislabelled
        res["data_lost"], res["wrong_label"] = res["data_lost"] or res["wrong_label"], False
    res["clean"] = res["clean"] and not res["data_lost"] and not res["wrong_label"]
    res["detail"] = "; ".join(problems)[:600]
    return res


def run_case(case: Case, bases: dict, code: Path, tmp: Path) -> dict:
    work = tmp / case.name
    work.mkdir()
    raw, out = work / "raw", work / "out"
    shutil.copytree(bases[case.dataset], raw, symlinks=True)
    out.mkdir()
    if case.expect == "special":
        res = case.run(case, work, code)
        return {"name": case.name, "finding": case.finding, **{"wrong_label": False, "data_lost": False,
                                                               "processes_left": False, **res}}
    case.setup(raw, out)
    user = {p.relative_to(out).as_posix(): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    if case.expect == "error":
        shutil.rmtree(out)
        case.out_arg_path = case.out_arg(work)
        target = case.out_arg_path
    else:
        target = out
    try:
        proc = subprocess.run(ingest_cmd(case, raw, target), env=env(code), cwd=work, capture_output=True, text=True,
                              errors="replace", timeout=CASE_SECONDS)
    except subprocess.TimeoutExpired:   # a read that blocks (a FIFO): the ingest never ends
        return {"name": case.name, "finding": case.finding, "traceback": False, "clean": False, "wrong_label": False,
                "data_lost": True, "processes_left": False, "hang": True, "detail": f"no end after {CASE_SECONDS} s"}
    res = judge(case, work, proc, bases[case.dataset + "_keys"], user)
    return {"name": case.name, "finding": case.finding, **res}


def make_bases(tmp: Path, code: Path) -> dict:
    run = lambda *a: subprocess.run([sys.executable, "-m", "pipeline.cli", *a], env=env(code), cwd=tmp, check=True,
                                    capture_output=True)
    run("synth", "cvgl", "--out", str(tmp / "base_cvgl"), "--episodes", "4", "--frames", "2", "--size", str(SIZE),
        "--seed", "3", "--quiet")
    run("synth", "daimler", "--out", str(tmp / "base_daimler"), "--frames", "3", "--width", "256", "--height", "128",
        "--quiet")
    keys = {}
    for dataset in ("cvgl", "daimler"):
        run("ingest", dataset, "--root", str(tmp / f"base_{dataset}"), "--out", str(tmp / f"ref_{dataset}"),
            "--size", str(SIZE), "--quiet")
        keys[f"{dataset}_keys"] = set(read_rows(tmp / f"ref_{dataset}").key)
    fov = float((tmp / "base_cvgl" / EP0 / "params.txt").read_text().split("fov:")[1].split()[0])
    CASES[[c.name for c in CASES].index("comment_line_before")].check = fov_is(fov)
    return {"cvgl": tmp / "base_cvgl", "daimler": tmp / "base_daimler", **keys}


def summarise(results: list[dict]) -> dict:
    return {"cases": len(results), "tracebacks": sum(r["traceback"] for r in results),
            "clean_rejects": sum(r["clean"] for r in results if r["expect"] in ("reject", "error")),
            "wrong_labels": sum(r["wrong_label"] for r in results), "data_lost": sum(r["data_lost"] for r in results),
            "processes_left": sum(r["processes_left"] for r in results),
            "hangs": sum(r.get("hang", False) for r in results),
            "ok": sum(r["clean"] for r in results)}


def run(code: Path = ROOT, jobs: int = 2, only=(), verbose: bool = False) -> dict:
    """Run the cases (all, or those named in `only`) against the checkout `code`; returns the counts (and each
    case's result with verbose)."""
    chosen = [c for c in CASES if not only or c.name in only]
    with tempfile.TemporaryDirectory(prefix="stereocal-reliability-") as tmp:
        bases = make_bases(Path(tmp), Path(code).resolve())
        with ThreadPoolExecutor(jobs) as pool:
            results = list(pool.map(lambda c: {**run_case(c, bases, Path(code).resolve(), Path(tmp)),
                                               "expect": c.expect}, chosen))
    summary = summarise(results)
    if verbose:
        summary["results"] = results
    return summary


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--code", type=Path, default=ROOT, help="checkout whose pipeline runs (default: this one)")
    parser.add_argument("--jobs", type=int, default=2, help="cases run at once (default 2)")
    parser.add_argument("--only", default="", help="comma-separated case names (default: all)")
    parser.add_argument("--verbose", action="store_true", help="print every case's result too")
    args = parser.parse_args(argv)
    only = [n for n in args.only.split(",") if n]
    print(json.dumps(run(args.code, args.jobs, only, args.verbose), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
