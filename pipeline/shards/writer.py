"""Writing files so that they appear only when complete, with reproducible bytes.

A file is written under a temporary name of its own, `<name>.stereocal-partial-<pid>-<8 hex>.tmp`, and renamed
when complete. The pattern is ours alone: a cleanup may remove such files (own_temp_target) and nothing else, so
a user's `*.tmp` is never touched, and two writers never share a temporary file.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import secrets
from pathlib import Path
from typing import Callable, Iterable

import pyarrow as pa
import pyarrow.parquet as pq
import webdataset as wds

TAR_MTIME = 1_700_000_000  # fixed member mtime: the same input and config give byte-identical shards
TMP_SUFFIX = ".tmp"
TMP_TAG = ".stereocal-partial-"
_TMP_NAME = re.compile(rf"^(?P<final>.+){re.escape(TMP_TAG)}(?P<pid>\d+)-[0-9a-f]{{8}}{re.escape(TMP_SUFFIX)}$")


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def temp_path(path: Path) -> Path:
    """A temporary name beside `path`, unique to this process and call."""
    return path.with_name(f"{path.name}{TMP_TAG}{os.getpid()}-{secrets.token_hex(4)}{TMP_SUFFIX}")


def own_temp_target(name: str) -> tuple[str, int] | None:
    """(final name, writer's pid) when `name` is a temporary file of ours (temp_path), else None."""
    m = _TMP_NAME.match(name)
    return (m["final"], int(m["pid"])) if m else None


def remove_temps(root: Path, writer, ours=None, recursive: bool = False) -> None:
    """Delete in root (and below, where recursive) our temporary files (temp_path's pattern) whose writer's pid
    writer(pid) says will never finish them (a pool's workers stopped mid-write, this process's write stopped by
    SIGTERM, an earlier run killed: writer_gone), and whose final name ours(name) accepts (default: any). Any
    other file, a user's *.tmp included, stays."""
    for path in (Path(root).rglob if recursive else Path(root).glob)(f"*{TMP_TAG}*"):
        own = own_temp_target(path.name)
        if own is not None and writer(own[1]) and (ours is None or ours(own[0])):
            path.unlink(missing_ok=True)


def writer_gone(pid: int) -> bool:
    """Whether no process `pid` runs any more (its temporary files are a killed writer's)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:   # another user's process
        return False
    return False


def commit_temp(tmp: Path, path: Path) -> None:
    """Rename a finished temporary file (temp_path) to its final name and fsync the folder."""
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def write_atomic(path: Path, data: bytes, durable: bool = True) -> None:
    """Write to a temporary name beside `path`, fsync, rename: readers never see a partial file. durable False:
    no fsync (a bulk writer of thousands of small files, 7 ms each here, that calls os.sync() once at its end);
    the rename still keeps a partial file from its final name."""
    path = Path(path)
    tmp = temp_path(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            if durable:
                f.flush()
                os.fsync(f.fileno())
        commit_temp(tmp, path) if durable else os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)   # after an error; gone already after the rename


def write_image_atomic(path: Path, image, params: tuple = (), durable: bool = True) -> None:
    """cv2.imwrite's bytes (the encoder of path's suffix, its params) through write_atomic."""
    import cv2
    ok, data = cv2.imencode(Path(path).suffix, image, list(params))
    if not ok:
        raise ValueError(f"{path}: OpenCV could not encode the image")
    write_atomic(path, data.tobytes(), durable)


def write_npy_atomic(path: Path, array, durable: bool = True) -> None:
    """np.save's bytes through write_atomic."""
    import numpy as np
    buf = io.BytesIO()
    np.save(buf, array)
    write_atomic(path, buf.getvalue(), durable)


def write_tar_atomic(path: Path, samples: Iterable[dict],
                     before_commit: Callable[[int, int, str], None] | None = None) -> tuple[int, int, str]:
    """Stream samples ({"__key__": key, "<name>.<ext>": bytes}) into a webdataset tar with fixed metadata.

    Written under a temporary name, fsynced and renamed; before_commit(samples, bytes, sha256), when given, runs
    just before the rename (the ingest writes the shard's sidecar there, so that a complete shard always has
    one). Returns (samples, bytes, sha256).
    """
    path = Path(path)
    tmp = temp_path(path)
    count = 0
    try:
        with open(tmp, "wb") as f:
            with wds.TarWriter(f, encoder=False, mtime=TAR_MTIME) as writer:
                for sample in samples:
                    if "." in sample["__key__"]:
                        raise ValueError(f"sample key {sample['__key__']!r} has a dot: webdataset would split it")
                    writer.write(sample)
                    count += 1
            f.flush()
            os.fsync(f.fileno())
        result = count, tmp.stat().st_size, sha256_file(tmp)
        if before_commit is not None:
            before_commit(*result)
        commit_temp(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return result


def write_text_atomic(path: Path, text: str, durable: bool = True) -> None:
    """write_atomic of UTF-8 text."""
    write_atomic(path, text.encode(), durable)


def write_json_atomic(path: Path, obj, indent: int | None = 1) -> None:
    write_atomic(path, (json.dumps(obj, indent=indent, sort_keys=True) + "\n").encode())


def write_parquet_atomic(path: Path, table: pa.Table) -> None:
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd")
    write_atomic(path, buf.getvalue())
