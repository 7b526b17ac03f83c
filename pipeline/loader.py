"""Streaming loader: shards to batches of tensors, never the whole dataset in memory.

Shards are read with webdataset, split by rank, then by DataLoader worker;
each epoch has its own deterministic shard order and sample shuffle (from the
seed and the epoch), so a resumed run sees exactly what an uninterrupted one
would. Training streams repeat their shards and every rank stops after the
same number of batches, computed from the manifest: uneven shards never make
DDP hang. A sample that fails to decode is skipped and counted per batch.
"""

from __future__ import annotations

import glob
import hashlib
import io
import itertools
import json
import math
import multiprocessing
import random
import sys
import urllib.parse
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch
import webdataset as wds
from braceexpand import braceexpand
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from model.parameters import PARAMS
from pipeline import remote
from pipeline.decode import SampleError, decode_sample
from pipeline.processes import die_with_parent
from pipeline.shards import schema


class ShardError(Exception):
    """Shards that cannot be used: reported with the path at fault."""


@dataclass
class ShardSet:
    manifest: dict
    manifest_path: Path | str   # a Path, or the manifest's URL (pipeline/remote.py)
    splits: dict                # split -> [(url, samples)]

    def file(self, rel: str) -> Path | str:
        """A file the manifest names (relative to its folder): a Path, or a URL beside the manifest's."""
        return remote.join(remote.parent(self.manifest_path), rel)

    @property
    def manifest_name(self) -> str:
        """The manifest as the run's metadata records it: its absolute path, or its URL."""
        return self.manifest_path if remote.is_url(self.manifest_path) else str(Path(self.manifest_path).resolve())

    @property
    def dataset(self) -> str:
        return self.manifest["dataset"]

    @property
    def manifest_sha256(self) -> str:
        return hashlib.sha256(remote.read_bytes(self.manifest_path)).hexdigest()

    @property
    def image_size(self) -> list[int]:
        """[width, height] of the stored images (ingest stores size x size)."""
        size = self.manifest.get("config", {}).get("size")
        if not isinstance(size, int):
            raise ShardError(f"{self.manifest_path}: field 'config.size' (the stored image size) is missing")
        return [size, size]

    @property
    def label_stats(self) -> dict:
        """The manifest's label statistics (normalisation, the constant predictor): a finite mean and std for
        each of the ten parameters, else ShardError naming the manifest and the field."""
        stats = self.manifest.get("label_stats")
        if not isinstance(stats, dict):
            raise ShardError(f"{self.manifest_path}: field 'label_stats' (per-label mean and std) is missing; "
                             "ingest again")
        bad = [p for p in PARAMS if not (isinstance(stats.get(p), dict)
                                         and all(_finite(stats[p].get(k)) for k in ("mean", "std")))]
        if bad:
            raise ShardError(f"{self.manifest_path}: field 'label_stats' has no finite mean and std for {bad}")
        return stats

    def trained_on(self) -> dict:
        """What a model trained on these shards expects of the shards it is later given."""
        return {"dataset": self.dataset, "image_size": self.image_size,
                "extrinsic_semantics": self.manifest.get("extrinsic_semantics", ""),
                "labelled_camera": self.manifest.get("labelled_camera", "")}

    def index_path(self, split: str) -> Path | str:
        return self.file(self.manifest["splits"][split]["index"])

    def index(self, split: str, columns: list[str] | None = None) -> pd.DataFrame:
        """The split's parquet index (schema.INDEX_COLUMNS), or those columns of it; ShardError naming the file
        when it cannot be read."""
        path = self.index_path(split)
        try:
            return pd.read_parquet(io.BytesIO(remote.read_bytes(path)) if remote.is_url(path) else path,
                                   columns=columns)
        except (OSError, ValueError, KeyError) as err:   # pyarrow's ArrowInvalid is a ValueError
            raise ShardError(f"{path}: unreadable {split} index ({type(err).__name__}: {err})") from err

    def urls(self, split: str) -> tuple[list[str], int]:
        shards = self.splits.get(split, [])
        return [u for u, _ in shards], sum(n for _, n in shards)


def _finite(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _read_manifest(path: Path | str) -> dict:
    try:
        manifest = json.loads(remote.read_bytes(path).decode())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ShardError(f"{path}: not a readable manifest ({err})") from err
    if not isinstance(manifest, dict):
        raise ShardError(f"{path}: not a manifest (a JSON {type(manifest).__name__}, not an object)")
    if manifest.get("format") != schema.FORMAT:
        raise ShardError(f"{path}: field 'format' is {manifest.get('format')!r}, this stereocal reads "
                         f"{schema.FORMAT!r} (ingest again)")
    if not isinstance(manifest.get("dataset"), str):
        raise ShardError(f"{path}: field 'dataset' is missing")
    splits = manifest.get("splits")
    if not isinstance(splits, dict):
        raise ShardError(f"{path}: field 'splits' is missing")
    for split, info in splits.items():
        where = f"splits.{split}"
        if not isinstance(info, dict) or not isinstance(info.get("shards"), list) \
                or not isinstance(info.get("index"), str):
            raise ShardError(f"{path}: field '{where}' needs a list 'shards' and an 'index'")
        for i, shard in enumerate(info["shards"]):
            ok = (isinstance(shard, dict) and isinstance(shard.get("path"), str)
                  and all(isinstance(shard.get(k), int) and not isinstance(shard.get(k), bool) and shard[k] >= 0
                          for k in ("samples", "bytes")))
            if not ok:
                raise ShardError(f"{path}: field '{where}.shards[{i}]' needs a path and non-negative integer "
                                 "samples and bytes")
    return manifest


def resolve_shards(spec: str) -> ShardSet:
    """SHARDS folder, its manifest.json, or a brace/glob pattern of shard files beside their manifest; or the URL
    of the folder, of its manifest.json or a brace pattern of its shards (http(s)://, file://, s3://, gs://:
    pipeline/remote.py)."""
    if remote.is_url(spec):
        if urllib.parse.urlsplit(spec).scheme == "file":
            return resolve_shards(str(remote.local_path(spec)))
        return _remote_shards(spec)
    path = Path(spec)
    if path.is_dir():
        manifest_path, chosen = path / schema.MANIFEST, None
    elif path.suffix == ".json":
        manifest_path, chosen = path, None
    else:
        files = sorted({f for pattern in braceexpand(spec) for f in glob.glob(pattern)})
        if not files:
            raise ShardError(f"{spec}: the shard pattern matches no file")
        manifest_path, chosen = Path(files[0]).parent / schema.MANIFEST, {Path(f).resolve() for f in files}
    if not manifest_path.exists():
        raise ShardError(f"{manifest_path}: no {schema.MANIFEST} (run pipeline ingest first)")
    manifest = _read_manifest(manifest_path)
    splits = {}
    for split, info in manifest["splits"].items():
        shards = [(str(manifest_path.parent / s["path"]), s["samples"]) for s in info["shards"]]
        if chosen is not None:
            shards = [(u, n) for u, n in shards if Path(u).resolve() in chosen]
        if shards:
            splits[split] = shards
    if not splits:
        raise ShardError(f"{spec}: no shard of {manifest_path} selected")
    return ShardSet(manifest, manifest_path, splits)


def _remote_shards(url: str) -> ShardSet:
    """The ShardSet of a manifest at a URL (or of a folder URL's manifest.json): every shard a URL beside it; or
    of a brace pattern of shard URLs ('URL/cvgl-train-{000000..000003}.tar', no glob: a server lists nothing),
    the manifest beside them, those of its shards that the pattern names."""
    chosen = None
    if url.endswith(".json"):
        manifest_url = url
    elif url.endswith(".tar") or "{" in urllib.parse.urlsplit(url).path:
        chosen = set(braceexpand(url))
        parents = {remote.parent(u) for u in chosen}
        if len(parents) != 1:
            raise ShardError(f"{url}: the shard pattern names files in {len(parents)} folders (one manifest's)")
        manifest_url = remote.join(parents.pop(), schema.MANIFEST)
    else:
        manifest_url = remote.join(url, schema.MANIFEST)
    manifest = _read_manifest(manifest_url)
    shards = ShardSet(manifest, manifest_url, {})
    splits = {split: [(shards.file(s["path"]), s["samples"]) for s in info["shards"]]
              for split, info in manifest["splits"].items()}
    unknown = sorted((chosen or set()) - {u for listed in splits.values() for u, _ in listed})
    if unknown:   # a server cannot be listed as a folder is globbed: a name the manifest lacks is a typo
        raise ShardError(f"{url}: {len(unknown)} of the shards it names are not in {manifest_url} "
                         f"(first: {unknown[0]})")
    shards.splits = {split: kept for split, listed in splits.items()
                     if (kept := [(u, n) for u, n in listed if chosen is None or u in chosen])}
    if not shards.splits:   # (a pattern names at least one listed shard: checked above)
        raise ShardError(f"{manifest_url}: no shard in the manifest")
    return shards


def _log_and_continue(exn) -> bool:
    print(f"stereocal loader: skipping unreadable data: {exn!r}", file=sys.stderr)
    return True


def decode_training_sample(sample: dict, dense_points: int = 0) -> dict:
    """A shard sample to tensors: images uint8 (3,H,W), params (10,) physical, reference pixel uv (2,), the
    ingest's resize factors scale (2,) = (sx, sy),
    optionally `dense_points` valid pixels (u, v, d) of disp.png. A sample that does not decode, or whose
    calib.json fails decode.check_calib, becomes {"__corrupt__": key, "shard": url, "error": ...} (skipped and
    counted by collate)."""
    key = sample.get("__key__", "?")
    try:
        s = decode_sample(sample, disparity=bool(dense_points))
        calib = s["calib"]
        out = {"key": key,
               "left": torch.from_numpy(np.ascontiguousarray(s["left"].transpose(2, 0, 1))),
               "right": torch.from_numpy(np.ascontiguousarray(s["right"].transpose(2, 0, 1))),
               "params": torch.tensor([calib["params"][p] for p in PARAMS], dtype=torch.float64),
               "uv": torch.tensor([calib["ref_pixels"][0]["u"], calib["ref_pixels"][0]["v"]], dtype=torch.float64),
               "scale": torch.tensor(calib["scale"], dtype=torch.float64)}
        if dense_points:
            dense = torch.zeros(dense_points, 3, dtype=torch.float64)
            mask = torch.zeros(dense_points, dtype=torch.bool)
            if "disp" in s:
                vs, us = np.nonzero(np.isfinite(s["disp"]))
                if len(us):
                    rng = np.random.default_rng(int(hashlib.sha256(key.encode()).hexdigest()[:8], 16))
                    pick = rng.choice(len(us), size=min(dense_points, len(us)), replace=False)
                    n = len(pick)
                    dense[:n] = torch.from_numpy(np.stack([us[pick], vs[pick], s["disp"][vs[pick], us[pick]]], -1))
                    mask[:n] = True
            out["dense"], out["dense_mask"] = dense, mask
        return out
    except Exception as err:  # a corrupt sample is skipped and counted, never fatal
        reason = f"{err.field}: {err.reason}" if isinstance(err, SampleError) else f"{type(err).__name__}: {err}"
        return {"__corrupt__": key, "shard": sample.get("__url__", "?"), "error": reason}


def collate(samples: list[dict]) -> dict:
    """A batch of the good samples; "skipped": how many were corrupt, "errors": one line on each (the caller
    decides what an all-corrupt pass means)."""
    good = [s for s in samples if "__corrupt__" not in s]
    bad = [s for s in samples if "__corrupt__" in s]
    errors = [f"{s['shard']}: sample {s['__corrupt__']}: {s['error']}" for s in bad]
    for line in errors:
        print(f"stereocal loader: skipping corrupt sample: {line}", file=sys.stderr)
    batch = {"keys": [s["key"] for s in good], "skipped": len(bad), "errors": errors}
    if good:
        for name in good[0]:
            if name != "key":
                batch[name] = torch.stack([s[name] for s in good])
    return batch


@dataclass(frozen=True)
class KeyFilter:
    """Which sample keys a stream yields: only `keep` (when given), never `drop` (a val set carved out of train)."""
    keep: frozenset | None = None
    drop: frozenset = frozenset()

    def accepts(self, key: str) -> bool:
        return (self.keep is None or key in self.keep) and key not in self.drop


class ShardStream(IterableDataset):
    """Samples of the shards of this rank and DataLoader worker, in a deterministic per-epoch order."""

    def __init__(self, urls: list[str], epoch: int, seed: int, rank: int = 0, world: int = 1,
                 shuffle_buffer: int = 0, repeat: bool = False, dense_points: int = 0,
                 keys: KeyFilter | None = None):
        super().__init__()
        self.urls, self.epoch, self.seed = list(urls), epoch, seed
        self.rank, self.world, self.shuffle_buffer, self.repeat = rank, world, shuffle_buffer, repeat
        self.dense_points, self.keys = dense_points, keys or KeyFilter()
        # fewer shards than ranks: every rank reads every shard and keeps every world-th sample instead
        self.by_sample = len(self.urls) < world

    def shards_of(self, worker: int, workers: int) -> list[str]:
        urls = list(self.urls)
        if self.shuffle_buffer:
            random.Random(self.seed * 1_000_003 + self.epoch).shuffle(urls)
        return (urls if self.by_sample else urls[self.rank::self.world])[worker::workers]

    def _mine(self, samples):
        """This rank's samples that pass the key filter (before decoding: a skipped sample costs no decode)."""
        for i, sample in enumerate(samples):
            if self.by_sample and i % self.world != self.rank:
                continue
            if self.keys.accepts(sample.get("__key__", "")):
                yield sample

    def __iter__(self):
        info = get_worker_info()
        worker, workers = (info.id, info.num_workers) if info else (0, 1)
        mine = self.shards_of(worker, workers)
        if not mine:
            return
        for cycle in itertools.count():
            ds = wds.WebDataset(mine, shardshuffle=False, nodesplitter=None, workersplitter=None,
                                handler=_log_and_continue, empty_check=False).compose(self._mine)
            if self.shuffle_buffer:
                ds = ds.shuffle(self.shuffle_buffer, initial=self.shuffle_buffer,
                                rng=random.Random(hash((self.seed, self.epoch, self.rank, worker, cycle))))
            yielded = 0
            for sample in ds:
                yielded += 1
                yield decode_training_sample(sample, self.dense_points)
            if not self.repeat or yielded == 0:
                return


def worker_context():
    """Workers start from a fork server: forking the training process itself, which has threads (torch,
    pyarrow, a finished multiprocessing pool), can deadlock the child on a lock held at fork time. The fork
    server dies with this process (pipeline/_forkserver.py), the workers with the fork server (_init_worker)."""
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["pipeline._forkserver", "pipeline.loader"])
    return ctx


def _init_worker(_: int) -> None:
    die_with_parent()   # the fork server: a killed command leaves no worker behind
    # one thread each: the training process's own threads need the cores
    import cv2
    torch.set_num_threads(1)
    cv2.setNumThreads(1)


class Batches:
    """The batches of one pass over a loader. close() (or leaving a `with` block) stops the DataLoader's workers
    and joins them now, on an error or SystemExit too, instead of whenever the iterator is garbage collected."""

    def __init__(self, loader: DataLoader, n_batches: int | None = None):
        self._iterator = iter(loader)
        self._batches = self._iterator if n_batches is None else itertools.islice(self._iterator, n_batches)

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        return next(self._batches)

    def close(self) -> None:
        shutdown = getattr(self._iterator, "_shutdown_workers", None)   # workers > 0: torch's own shutdown
        if shutdown is not None:
            shutdown()

    def __enter__(self) -> "Batches":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def make_loader(urls: list[str], total: int, batch_size: int, workers: int, epoch: int, seed: int, rank: int = 0,
                world: int = 1, shuffle_buffer: int = 0, train: bool = True, dense_points: int = 0,
                max_batches: int = 0, keys: KeyFilter | None = None):
    """(Batches, number of batches; None when not training). Training: every rank gets the same number of
    batches. Close the Batches (or use it in a `with`) when done: that joins the worker processes.

    total: the samples the stream yields over all ranks (after `keys`); shards are split by rank, or by
    sample when there are fewer shards than ranks.
    """
    if not urls:
        raise ShardError("no shards to read")
    stream = ShardStream(urls, epoch, seed, rank, world, shuffle_buffer if train else 0, repeat=train,
                         dense_points=dense_points, keys=keys)
    per_rank = len(stream.shards_of(0, 1))
    workers = max(0, min(workers, per_rank))   # a worker without shards would stall the round-robin
    loader = DataLoader(stream, batch_size=batch_size, num_workers=workers, collate_fn=collate,
                        persistent_workers=False, prefetch_factor=4 if workers else None,
                        worker_init_fn=_init_worker if workers else None,
                        multiprocessing_context=worker_context() if workers else None)
    if not train:
        return Batches(loader), None
    n_batches = max(1, total // (world * batch_size))
    if max_batches:
        n_batches = min(n_batches, max_batches)
    return Batches(loader, n_batches), n_batches
