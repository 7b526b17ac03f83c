"""Writing files so that they appear only when complete, with reproducible bytes."""

from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path
from typing import Iterable

import pyarrow as pa
import pyarrow.parquet as pq
import webdataset as wds

TAR_MTIME = 1_700_000_000  # fixed member mtime: the same input and config give byte-identical shards
TMP_SUFFIX = ".tmp"


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_atomic(path: Path, data: bytes) -> None:
    """Write to a temporary name beside `path`, fsync, rename: readers never see a partial file."""
    path = Path(path)
    tmp = path.with_name(path.name + TMP_SUFFIX)
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def write_tar_atomic(path: Path, samples: Iterable[dict]) -> tuple[int, int, str]:
    """Stream samples ({"__key__": key, "<name>.<ext>": bytes}) into a webdataset tar with fixed metadata.

    Written under a temporary name, fsynced and renamed. Returns (samples, bytes, sha256).
    """
    path = Path(path)
    tmp = path.with_name(path.name + TMP_SUFFIX)
    count = 0
    with open(tmp, "wb") as f:
        with wds.TarWriter(f, encoder=False, mtime=TAR_MTIME) as writer:
            for sample in samples:
                if "." in sample["__key__"]:
                    raise ValueError(f"sample key {sample['__key__']!r} has a dot: webdataset would split it")
                writer.write(sample)
                count += 1
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return count, path.stat().st_size, sha256_file(path)


def write_json_atomic(path: Path, obj, indent: int | None = 1) -> None:
    write_atomic(path, (json.dumps(obj, indent=indent, sort_keys=True) + "\n").encode())


def write_parquet_atomic(path: Path, table: pa.Table) -> None:
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd")
    write_atomic(path, buf.getvalue())
