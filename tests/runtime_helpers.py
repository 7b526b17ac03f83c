"""Helpers of the reliability tests of train / eval / review / verify: a tiny data set and run, and ways to damage
a shard in place (same size) or find a command's processes."""

from __future__ import annotations

import json
import shutil
import tarfile
from pathlib import Path

from pipeline import evaluate, ingest, train
from pipeline.synth.cli import synth_cvgl

SIZE = 48


def build_tiny(root: Path, run: bool = True) -> dict:
    """24 rigs of one frame at 48 px in shards of 4 (train 4 shards, val 1, test 2); with run: one epoch of
    training (no workers) and the test split's predictions. Returns the paths."""
    synth_cvgl(root / "raw", 24, 1, 64, seed=3, progress=False)
    ingest.ingest("cvgl", root / "raw", root / "shards", ingest.make_config({"size": SIZE, "shard_size": 4}),
                  progress=False)
    paths = {"raw": root / "raw", "shards": root / "shards"}
    if run:
        train.train(train.make_config({"shards": str(root / "shards"), "out": str(root / "run"), "epochs": 1,
                                       "batch_size": 8, "workers": 0}), progress=False)
        evaluate.predict(root / "run", str(root / "shards"), root / "eval", progress=False)
        paths.update(run=root / "run", predictions=root / "eval" / "predictions.parquet")
    return paths


def copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def keys_of(tar_path: Path) -> list[str]:
    with tarfile.open(tar_path) as tar:
        return sorted({m.name.split(".")[0] for m in tar.getmembers()})


def overwrite_member(tar_path: Path, key: str, member: str, make) -> None:
    """Replace one member's bytes in place with make(old), which must keep the length: the shard keeps its size
    (so only a checksum sees it)."""
    with tarfile.open(tar_path) as tar:
        info = tar.getmember(f"{key}.{member}")
        old = tar.extractfile(info).read()
    new = make(old)
    assert len(new) == len(old), (len(new), len(old))
    with open(tar_path, "r+b") as f:
        f.seek(info.offset_data)
        f.write(new)


def garbage(old: bytes) -> bytes:
    """Not JSON, not an image: the same length."""
    return (b"{\"params\": " + b"\xff" * len(old))[: len(old)]


def broken_png(old: bytes) -> bytes:
    """A PNG's signature, header and IEND kept, its image data zeroed: looks like a PNG, does not decode."""
    return old[:40] + b"\0" * (len(old) - 60) + old[-20:]


def manifest_edit(shards: Path, edit) -> None:
    path = shards / "manifest.json"
    manifest = json.loads(path.read_text())
    edit(manifest)
    path.write_text(json.dumps(manifest, indent=1, sort_keys=True))


def tagged_pids(tag: str, name: str = "STEREOCAL_TEST_TAG") -> list[int]:
    """pids of this user's processes whose environment holds name=tag (a command's and all its descendants')."""
    needle, found = f"{name}={tag}".encode(), []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if needle in (entry / "environ").read_bytes().split(b"\0"):
                    found.append(int(entry.name))
            except OSError:   # gone, or another user's
                continue
    return found


def process_name(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return ""


def descendants(pid: int) -> list[int]:
    """Every live process below `pid` (by the parent pids in /proc/<pid>/stat)."""
    parents = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            parents[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])   # the name may hold spaces
    found, todo = [], [pid]
    while todo:
        below = todo.pop()
        children = [p for p, parent in parents.items() if parent == below]
        found += children
        todo += children
    return found
