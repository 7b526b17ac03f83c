"""Hand-made bad inputs against pipeline train / eval / review / calibrate / verify, printed as JSON. By hand:

    .venv/bin/python bench/reliability_runtime.py [--keep DIR] [--only SUBSTRING] [--verbose]

Builds a tiny synthetic CVGL set (24 rigs, 48 px, shards of 4 samples), trains one epoch and predicts the test
split, all in a temporary folder, then runs every case of build_cases() against the real command in a subprocess
(`python -m pipeline.cli ...`: the code on PYTHONPATH, or this checkout's when unset) and counts:

  cases           how many
  tracebacks      stderr holds a Python traceback
  clean_errors    a bad input refused: exit status non-zero, stderr names the file (or the option) at fault
  clean_skips     a bad sample skipped: exit 0, the rest done, stderr names the sample
  unnamed_errors  non-zero exit without naming what is at fault (e.g. a command or option that does not exist)
  silent          exit 0 on a bad input with no word about it
  data_lost       an input file changed or disappeared
  processes_left  processes of the command (found by a tag in their environment) alive 2 s after it ended
  ok              control cases that must succeed and did

Each case runs in a fresh copy of what it breaks, so the cases are independent.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tarfile
import tempfile
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
TAG = "STEREOCAL_BENCH_TAG"   # set in each command's environment: its descendants inherit it
CASE_TIMEOUT_S = 120          # a bad input still being worked on after this counts as accepted (silent)


# --- the fixture: tiny shards, a run, predictions -------------------------------------------------------------

def pipeline(*args: str, cwd: Path, env: dict | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *args], cwd=cwd, capture_output=True, text=True,
                          env=env or base_env(), timeout=timeout)


def base_env() -> dict:
    env = dict(os.environ)
    env.setdefault("PYTHONPATH", str(ROOT))
    return env


def build_fixture(work: Path) -> None:
    steps = [("synth", "cvgl", "--out", "raw", "--episodes", "24", "--frames", "1", "--size", "64", "--seed", "3"),
             ("ingest", "cvgl", "--root", "raw", "--out", "shards", "--size", "48", "--shard-size", "4", "--quiet"),
             ("train", "--shards", "shards", "--out", "run", "--epochs", "1", "--batch-size", "8", "--workers", "0",
              "--quiet"),
             ("eval", "--run", "run", "--shards", "shards", "--out", "eval", "--quiet")]
    for step in steps:
        r = pipeline(*step, cwd=work)
        if r.returncode != 0:
            raise SystemExit(f"fixture step {step[0]} failed:\n{r.stderr[-3000:]}")


# --- ways to break a file -------------------------------------------------------------------------------------

def truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def not_torch(path: Path) -> None:
    path.write_bytes(b"this is not a checkpoint\n" * 40)


def empty(path: Path) -> None:
    path.write_bytes(b"")


def directory(path: Path) -> None:
    path.unlink()
    path.mkdir()
    (path / "inside.txt").write_text("a folder where a file belongs\n")


def refused_pickle(path: Path) -> None:
    """A torch file whose pickle names a global outside torch's weights_only allow-list (as a malicious one would)."""
    import argparse as _argparse

    import torch
    torch.save({"model": _argparse.Namespace(payload="os.system")}, path)


def wrong_content(path: Path) -> None:
    """A readable torch file that is not a stereocal checkpoint."""
    import torch
    torch.save({"model": {"weight": torch.zeros(2)}, "epoch": "three"}, path)


def overwrite_member(tar_path: Path, key: str, member: str, make: Callable[[bytes], bytes]) -> None:
    """Replace one member's bytes in place, same length (the tar's size is unchanged)."""
    with tarfile.open(tar_path) as tar:
        info = tar.getmember(f"{key}.{member}")
        old = tar.extractfile(info).read()
    new = make(old)
    assert len(new) == len(old)
    with open(tar_path, "r+b") as f:
        f.seek(info.offset_data)
        f.write(new)


def first_key(tar_path: Path) -> str:
    with tarfile.open(tar_path) as tar:
        return tar.next().name.split(".")[0]


def all_keys(tar_path: Path) -> list[str]:
    with tarfile.open(tar_path) as tar:
        return sorted({m.name.split(".")[0] for m in tar.getmembers()})


def garbage_json(old: bytes) -> bytes:
    return (b"{\"params\": {\"fx\": " + b"9" * len(old))[: len(old)]


def nan_focal(old: bytes) -> bytes:
    calib = json.loads(old)
    calib["params"]["fx"] = float("nan")
    text = json.dumps(calib, sort_keys=True).encode()
    return text + b" " * (len(old) - len(text)) if len(text) <= len(old) else text[: len(old)]


def broken_png(old: bytes) -> bytes:
    """Signature, IHDR and IEND kept, the image data zeroed: looks like a PNG, does not decode."""
    return old[:40] + b"\0" * (len(old) - 60) + old[-20:]


def edit_manifest(shards: Path, edit: Callable[[dict], None]) -> None:
    manifest = json.loads((shards / "manifest.json").read_text())
    edit(manifest)
    (shards / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True))


def flip_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


# --- the cases ----------------------------------------------------------------------------------------------

@dataclass
class Case:
    name: str
    args: list                      # the command's arguments; "{x}" filled from the case's paths
    expect: str                     # "error", "skip" or "ok"
    names: list = field(default_factory=list)   # what stderr must name ("{x}" filled): a file, an option, a key
    prepare: Callable | None = None  # (case dir) -> dict of extra fill-ins
    copy: tuple = ("shards", "run", "eval")   # fixture folders copied into the case's folder
    kill: int = 0                   # send this signal once the command's loader workers run
    inputs: tuple = ("shards", "run", "eval")   # folders whose files must survive unchanged (new files are fine)


def ckpt_case(command: str, kind: str, breaker: Callable) -> Case:
    def prepare(d: Path) -> dict:
        target = d / "run" / ("last.pt" if command == "train" else "best.pt")
        breaker(target)
        return {"ckpt": str(target)}
    args = {"eval": ["eval", "--run", "run", "--ckpt", "{ckpt}", "--shards", "shards", "--out", "out", "--quiet"],
            "calibrate": ["calibrate", "{left}", "{right}", "--run", "run", "--out", "out", "--quiet"],
            "train": ["train", "--shards", "shards", "--out", "run", "--resume", "--epochs", "2", "--batch-size", "8",
                      "--workers", "0", "--quiet"]}[command]
    return Case(f"{command}: checkpoint {kind}", args, "error", ["{ckpt}"], prepare)


def predictions_case(command: str, kind: str, breaker: Callable) -> Case:
    def prepare(d: Path) -> dict:
        breaker(d / "eval" / "predictions.parquet")
        return {}
    args = {"eval": ["eval", "--score", "eval/predictions.parquet", "--out", "out", "--quiet"],
            "review": ["review", "--predictions", "eval/predictions.parquet", "--shards", "shards", "--out", "out",
                       "--quiet"]}[command]
    return Case(f"{command}: predictions {kind}", args, "error", ["eval/predictions.parquet"], prepare)


def train_args(options: dict | None = None) -> list:
    """A fresh tiny training run (one epoch of batches of 8, no workers), with `options` replacing those."""
    chosen = {"--epochs": "1", "--batch-size": "8", "--workers": "0", **(options or {})}
    return ["train", "--shards", "shards", "--out", "newrun", "--quiet", *(x for kv in chosen.items() for x in kv)]


TRAIN = train_args()
EVAL = ["eval", "--run", "run", "--shards", "shards", "--out", "out", "--quiet"]
REVIEW = ["review", "--predictions", "eval/predictions.parquet", "--shards", "shards", "--out", "out", "--quiet"]


def shard_case(name: str, args: list, expect: str, names: list, edit: Callable[[Path], dict | None]) -> Case:
    def prepare(d: Path) -> dict:
        return edit(d / "shards") or {}
    return Case(name, args, expect, names, prepare)


def _truncate_shard(split: str):
    def edit(s: Path) -> dict:
        truncate(s / f"cvgl-{split}-000000.tar")
    return edit


def _remove_shard(split: str):
    def edit(s: Path) -> dict:
        (s / f"cvgl-{split}-000000.tar").unlink()
    return edit


def _corrupt_member(split: str, member: str, make: Callable):
    def edit(s: Path) -> dict:
        tar = s / f"cvgl-{split}-000000.tar"
        key = first_key(tar)
        overwrite_member(tar, key, member, make)
        return {"key": key}
    return edit


def _corrupt_every_calib(s: Path) -> dict:
    for tar in sorted(s.glob("cvgl-*.tar")):
        for key in all_keys(tar):
            overwrite_member(tar, key, "calib.json", garbage_json)
    return {}


def _test_over_train(s: Path) -> dict:
    shutil.copyfile(s / "cvgl-test-000000.tar", s / "cvgl-train-000000.tar")   # the same size here
    return {}


def _huge_count(s: Path) -> dict:
    def edit(m: dict) -> None:
        m["splits"]["train"]["shards"][0]["samples"] = 1_000_000_000
        m["splits"]["train"]["samples"] += 1_000_000_000 - 4
    edit_manifest(s, edit)


def _no_label_stats(s: Path) -> dict:
    edit_manifest(s, lambda m: m.pop("label_stats"))


def _flip_train_byte(s: Path) -> dict:
    flip_byte(s / "cvgl-train-000001.tar")


def _pick_pair(d: Path) -> dict:
    left = sorted((d.parent / "fixture" / "raw").rglob("LeftRGB_*.png"))[0]
    return {"left": str(left), "right": str(left.with_name(left.name.replace("Left", "Right")))}


def build_cases() -> list[Case]:
    breakers = {"truncated": truncate, "not a torch file": not_torch, "empty": empty, "refused pickle": refused_pickle,
                "a directory": directory, "readable but not a checkpoint": wrong_content}
    cases = [ckpt_case(c, k, b) for c in ("eval", "calibrate", "train") for k, b in breakers.items()]
    bad_predictions = {"truncated": truncate, "not parquet": not_torch, "empty": empty, "a directory": directory}
    cases += [predictions_case(c, k, b) for c in ("eval", "review") for k, b in bad_predictions.items()]
    cases += [
        shard_case("train: truncated shard", TRAIN, "error", ["cvgl-train-000000.tar"], _truncate_shard("train")),
        shard_case("train: missing shard", TRAIN, "error", ["cvgl-train-000000.tar"], _remove_shard("train")),
        shard_case("train: test shard copied over a train shard", TRAIN, "error", ["cvgl-train-000000.tar"],
                   _test_over_train),
        shard_case("train: manifest count 1e9", TRAIN, "error", ["manifest.json", "samples"], _huge_count),
        shard_case("train: manifest without label_stats", TRAIN, "error", ["manifest.json", "label_stats"],
                   _no_label_stats),
        shard_case("train: corrupt calib.json (JSON)", TRAIN, "skip", ["{key}"],
                   _corrupt_member("train", "calib.json", garbage_json)),
        shard_case("train: calib.json with fx NaN", TRAIN, "skip", ["{key}"],
                   _corrupt_member("train", "calib.json", nan_focal)),
        shard_case("train: every sample corrupt", TRAIN, "error", ["shards"], _corrupt_every_calib),
        shard_case("train --verify: a flipped byte", TRAIN + ["--verify"], "error", ["cvgl-train-000001.tar"],
                   _flip_train_byte),
        shard_case("eval: truncated shard", EVAL, "error", ["cvgl-test-000000.tar"], _truncate_shard("test")),
        shard_case("eval: missing shard", EVAL, "error", ["cvgl-test-000000.tar"], _remove_shard("test")),
        shard_case("eval: corrupt calib.json", EVAL, "skip", ["{key}"],
                   _corrupt_member("test", "calib.json", garbage_json)),
        shard_case("eval: manifest without label_stats", EVAL, "error", ["manifest.json", "label_stats"],
                   _no_label_stats),
        shard_case("review: truncated shard", REVIEW, "error", ["cvgl-test-000000.tar"], _truncate_shard("test")),
        shard_case("review: missing shard", REVIEW, "error", ["cvgl-test-000000.tar"], _remove_shard("test")),
        shard_case("review: corrupt calib.json", REVIEW, "skip", ["{key}"],
                   _corrupt_member("test", "calib.json", garbage_json)),
        shard_case("review: corrupt left.png", REVIEW, "skip", ["{key}", "left.png"],
                   _corrupt_member("test", "left.png", broken_png)),
        shard_case("verify: a flipped byte", ["verify", "shards"], "error", ["cvgl-train-000001.tar", "sha256"],
                   _flip_train_byte),
        shard_case("verify: manifest count 1e9", ["verify", "shards"], "error", ["cvgl-train-000000.tar", "samples"],
                   _huge_count),
    ]
    for option, value in (("--epochs", "-1"), ("--epochs", "0"), ("--batch-size", "0"), ("--lr", "-1"),
                          ("--workers", "-1")):
        cases.append(Case(f"train {option} {value}", train_args({option: value}), "error", [option], copy=("shards",)))
    cases += [Case("eval --batch-size 0", EVAL + ["--batch-size", "0"], "error", ["--batch-size"]),
              Case("eval --workers -1", EVAL + ["--workers", "-1"], "error", ["--workers"]),
              Case("review --limit -1", REVIEW + ["--limit", "-1"], "error", ["--limit"])]
    for c in cases:
        if c.args[0] == "calibrate":
            inner = c.prepare
            c.prepare = (lambda inner: lambda d: {**_pick_pair(d), **inner(d)})(inner)
    two = {"--batch-size": "2", "--workers": "2"}
    cases += [Case("processes: train --workers 2 to the end", train_args({**two, "--epochs": "2"}), "ok",
                   copy=("shards",)),
              Case("processes: train --workers 2, SIGKILL", train_args({**two, "--epochs": "500"}), "killed",
                   copy=("shards",), kill=signal.SIGKILL),
              Case("processes: train --workers 2, SIGTERM", train_args({**two, "--epochs": "500"}), "killed",
                   copy=("shards",), kill=signal.SIGTERM),
              Case("verify: intact shards", ["verify", "shards"], "ok", copy=("shards",))]
    return cases


# --- running a case --------------------------------------------------------------------------------------------

def snapshot(d: Path, folders: tuple) -> dict:
    out = {}
    for folder in folders:
        for p in sorted((d / folder).rglob("*")) if (d / folder).exists() else ():
            if p.is_file():
                out[str(p.relative_to(d))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def tagged_processes(tag: str) -> list[int]:
    """pids whose environment carries the tag (this user's processes only: /proc/<pid>/environ)."""
    found = []
    needle = f"{TAG}={tag}".encode()
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if needle in (entry / "environ").read_bytes().split(b"\0"):
                    found.append(int(entry.name))
            except OSError:
                continue
    return found


def _comm(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return "?"


def _has_worker(pids: list[int]) -> bool:
    return any(_comm(pid) == "pt_data_worker" for pid in pids)


def run_command(case: Case, d: Path, fill: dict) -> tuple[int | str, str, list[int]]:
    """(exit status or "timeout", stderr, names of the command's processes alive 2 s after it ended)."""
    tag = uuid.uuid4().hex
    env = {**base_env(), TAG: tag}
    args = [a.format(**fill) for a in case.args]
    with open(d / "stderr.txt", "w+") as err:
        proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", *args], cwd=d, env=env,
                                stdout=subprocess.DEVNULL, stderr=err)
        if case.kill:
            deadline = time.time() + 120
            while time.time() < deadline and proc.poll() is None and not _has_worker(tagged_processes(tag)):
                time.sleep(0.1)
            time.sleep(0.5)
            proc.send_signal(case.kill)
        try:
            status = proc.wait(timeout=CASE_TIMEOUT_S)
        except subprocess.TimeoutExpired:   # still going on a bad input (e.g. planning 1e9 samples): silent
            proc.kill()
            proc.wait()
            status = "timeout"
        time.sleep(2.0)
        left = tagged_processes(tag)
        names = [_comm(pid) for pid in left]
        for pid in left:   # ours: the bench started them
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
        err.seek(0)
        return status, err.read(), names


def names_all(case: Case, stderr: str, fill: dict, d: Path) -> bool:
    """stderr names each of case.names (a path given absolute may be named relative to the case's folder)."""
    for name in (n.format(**fill) for n in case.names):
        relative = os.path.relpath(name, d) if os.path.isabs(name) else name
        if name not in stderr and relative not in stderr:
            return False
    return True


def judge(case: Case, status: int, stderr: str, fill: dict, d: Path) -> str:
    if "Traceback" in stderr:
        return "tracebacks"
    named = names_all(case, stderr, fill, d)
    if status == "timeout":
        return "silent" if case.expect in ("error", "skip") else "unnamed_errors"
    if case.expect == "ok":
        return "ok" if status == 0 else "unnamed_errors"
    if case.expect == "killed":
        return "ok"
    if case.expect == "skip":
        return "clean_skips" if status == 0 and named else "silent" if status == 0 else \
            "clean_errors" if named else "unnamed_errors"
    if status == 0:
        return "silent"
    return "clean_errors" if named else "unnamed_errors"


def run_case(case: Case, work: Path, index: int) -> dict:
    d = work / f"case{index:02d}"
    d.mkdir()
    for folder in case.copy:
        shutil.copytree(work / "fixture" / folder, d / folder)
    fill = case.prepare(d) if case.prepare else {}
    fill = fill or {}
    before = snapshot(d, case.inputs)
    status, stderr, left = run_command(case, d, fill)
    after = snapshot(d, case.inputs)
    lost = sorted(k for k, v in before.items() if after.get(k) != v)
    return {"case": case.name, "status": status, "verdict": judge(case, status, stderr, fill, d), "lost": lost,
            "processes_left": len(left), "left": left, "stderr": stderr.strip().splitlines()[-1:] if stderr.strip() else []}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--keep", type=Path, help="work in this folder and keep it (default: a temporary one)")
    parser.add_argument("--only", help="only the cases whose name contains this")
    parser.add_argument("--verbose", action="store_true", help="print each case's verdict and last stderr line")
    args = parser.parse_args(argv)
    work = args.keep or Path(tempfile.mkdtemp(prefix="stereocal-reliability-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        if not (work / "fixture" / "eval" / "predictions.parquet").exists():
            (work / "fixture").mkdir(exist_ok=True)
            build_fixture(work / "fixture")
        for old in work.glob("case*"):
            shutil.rmtree(old)   # the bench's own earlier cases
        cases = [c for c in build_cases() if not args.only or args.only in c.name]
        counts = dict.fromkeys(("cases", "tracebacks", "clean_errors", "clean_skips", "unnamed_errors", "silent",
                                "data_lost", "processes_left", "ok"), 0)
        results = []
        for i, case in enumerate(cases):
            r = run_case(case, work, i)
            results.append(r)
            counts["cases"] += 1
            counts[r["verdict"]] += 1
            counts["data_lost"] += bool(r["lost"])
            counts["processes_left"] += r["processes_left"]
            if args.verbose:
                print(f"{r['verdict']:<15} {r['status']!s:>7} {case.name}: {' '.join(r['stderr'])[:160]}"
                      + (f" LOST {r['lost']}" if r["lost"] else "")
                      + (f" LEFT {r['left']}" if r["processes_left"] else ""), file=sys.stderr)
        print(json.dumps({**counts, "by_case": {r["case"]: r["verdict"] for r in results}}, indent=1))
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
