"""`pipeline ingest {cvgl,daimler}`: a raw dataset to webdataset shards, one parquet index per split,
manifest.json and rejects.parquet (docs/shards.md).

Inputs are split by episode (CVGL; Daimler keeps the dataset's own splits). Each split's inputs are
sorted by key and cut into chunks of --shard-size; chunk j becomes shard j, built by one worker,
written under a temporary name and renamed when complete, with a sidecar (_parts/<shard>.json)
holding its rows, its rejects and the hash of its plan. A rerun reuses every shard whose plan and
checksum match, so an interrupted ingest resumes and its output is byte-identical to that of an
uninterrupted one. Inputs that cannot be used are listed in rejects.parquet with the reason.
"""

from __future__ import annotations

import argparse
import fnmatch
import hashlib
import json
import multiprocessing as mp
import os
import platform
import sys
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa

from model import camera
from model.config import merge_settings, read_toml
from model.parameters import PARAMS, UNITS
from pipeline import __version__
from pipeline.locks import LockError, out_lock
from pipeline.processes import pool_initializer
from pipeline.cli import add_quiet, command_parser, report_error, setting_type
from pipeline.decode import RejectError, encode_png, is_plain_rgb_png
from pipeline.progress import plural_count, progress_bar
from pipeline.shards import schema
from pipeline.shards.schema import DERIVED, REF_FIELDS, VECTOR_LABELS
from pipeline.shards.writer import (remove_temps, sha256_bytes, sha256_file, write_json_atomic,
                                    write_parquet_atomic, write_tar_atomic, writer_gone)
from pipeline.sources import cvgl, daimler, hold_out
from pipeline.transforms import derived_labels

# Ingest settings shared by the datasets; one comment per key. Unknown keys are errors.
INGEST_DEFAULTS = {
    "size": 150,                            # stored images are size x size pixels (the paper: 150)
    "shard_size": 1000,                     # samples per shard
    "workers": 1,                           # parallel worker processes, one shard each at a time
    "ref_pixels": [[0.3, 0.85], [0.7, 0.85]],  # reference pixel targets (u/(W-1), v/(H-1)) in the labelled
                                            # image: lower image, where the road is; the first gives d
    "split": {"train": 0.6, "val": 0.1, "test": 0.3},  # fractions of rigs (episodes) per split; val selects the
                                            # checkpoint, test is only scored (Daimler: val carved from train)
    "test_towns": [],                       # split by town instead: these towns are test ...
    "val_towns": [],                        # ... these val, the rest train
    "seed": 0,                              # seed of the episode shuffle before splitting
    "png_compression": 3,                   # zlib level of re-encoded PNGs (0-9)
}
INGEST_LIMITS = {"size": "[8, 4096]", "shard_size": "[1, inf)", "workers": "[1, 256]", "ref_pixels": "[0, 1]",
                 "split": "[0, inf)", "seed": "[0, inf)", "png_compression": "[0, 9]"}
SPLITS = ("train", "val", "test")
PARTS = "_parts"
DATASETS = {"cvgl": cvgl, "daimler": daimler}   # reader modules, see pipeline/sources/__init__.py


class IngestError(Exception):
    """A problem with the whole ingest (not one input): reported and exit code 2."""


def make_config(overrides: dict, dataset: str = "cvgl") -> dict:
    """The ingest settings of `dataset`: shared defaults, the reader's defaults, then overrides."""
    reader = DATASETS[dataset]
    defaults = json.loads(json.dumps({**INGEST_DEFAULTS, **reader.DEFAULTS}))
    config = merge_settings(defaults, overrides, {**INGEST_LIMITS, **reader.LIMITS}, "", IngestError)
    try:
        reader.check_config(config)
    except ValueError as err:
        raise IngestError(str(err)) from err
    bad = sorted(set(config["split"]) - set(SPLITS))
    if bad or not config["split"] or sum(config["split"].values()) <= 0:
        raise IngestError(f"split: must map {SPLITS} to finite fractions >= 0 that are not all 0, got "
                          f"{config['split']}")
    if not config["ref_pixels"] or any(not isinstance(p, list) or len(p) != 2 for p in config["ref_pixels"]):
        raise IngestError(f"ref_pixels: must be a list of (u, v) fractions in [0, 1], got {config['ref_pixels']}")
    return config


# --- one sample -----------------------------------------------------------------

LABEL_BATCH = 64  # samples labelled together: the camera model runs batched, not once per sample


def label_batch(prepared: list[dict], reader, config: dict, layout: str) -> tuple[list[dict], list[list]]:
    """The labels of a batch of prepared inputs, computed together: (labelled, rejects)."""
    cams = reader.cameras(prepared, config, layout)
    depth = np.stack([p["depth"] for p in prepared])
    given = np.stack([p["disparity"] for p in prepared])
    from_depth = camera.depth_to_disparity(camera.as_float64(depth), camera.as_float64(cams["fx"]),
                                           camera.as_float64(cams["b"])).numpy()
    disparity = np.where(np.isnan(given), from_depth, given)
    good = np.all(np.isfinite(disparity) & (disparity > 0), axis=1)
    rejects = [[p["item"].key, p["item"].source, "bad_disparity",
                f"{p['d_file']}: reference disparity {disparity[i].tolist()} is not finite and positive"]
               for i, p in enumerate(prepared) if not good[i]]
    finite = np.all([np.isfinite(cams[k]) for k in cams], axis=0)   # the readers' range checks should make this moot
    rejects += [[p["item"].key, p["item"].source, "bad_label",
                 f"{p['label_file']}: label(s) {[k for k in cams if not np.isfinite(cams[k][i])]} not finite"]
                for i, p in enumerate(prepared) if good[i] and not finite[i]]
    keep = np.flatnonzero(good & finite)
    if len(keep) == 0:
        return [], rejects
    params = {k: v[keep] for k, v in cams.items()}
    params["d"] = disparity[keep, 0]
    uv, disparity = np.stack([prepared[i]["uv"] for i in keep]), disparity[keep]
    derived = derived_labels(params, uv, disparity)
    labelled = []
    for j, i in enumerate(keep.tolist()):
        labelled.append({**prepared[i], "params": {k: float(params[k][j]) for k in PARAMS},
                         "refs": [dict(zip(REF_FIELDS, map(float, (u, v, d, *p))))
                                  for (u, v), d, p in zip(uv[j], disparity[j], derived["points"][j])],
                         "derived": {n: derived[n][j].tolist() for n in VECTOR_LABELS}})
    return labelled, rejects


def encode_sample(s: dict, dataset: str, reader, config: dict, layout: str) -> tuple[dict, dict]:
    """A labelled input to (webdataset sample, index row)."""
    key, size = s["item"].key, config["size"]
    images = {}
    for name in ("left", "right"):
        source = s[f"{name}_bytes"]
        images[name] = source if source is not None and is_plain_rgb_png(source) else \
            encode_png(s[name], config["png_compression"])
    calib = schema.make_calib(key, dataset, s["params"], size, s, reader, reader.raw_convention(config, layout))
    row = schema.index_row(key, s["params"], size, s, sha256_bytes(images["left"]))
    sample = {"__key__": key, schema.LEFT: images["left"], schema.RIGHT: images["right"], **s["members"],
              schema.CALIB: json.dumps(calib, sort_keys=True).encode()}
    return sample, row


def make_samples(dataset: str, root: Path, items: list, config: dict, layout: str, rejects: list):
    """Yield (sample, row) for each good input, in order; append [key, source, kind, reason] for the others."""
    reader = DATASETS[dataset]
    for start in range(0, len(items), LABEL_BATCH):
        prepared = []
        for item in items[start:start + LABEL_BATCH]:
            try:
                prepared.append(reader.prepare(root, item, config))
            except RejectError as err:
                rejects.append([item.key, item.source, err.kind, err.reason])
            except Exception as err:  # an input we did not foresee must not stop the ingest, nor vanish
                rejects.append([item.key, item.source, "unexpected_error",
                                f"{item.source}: {type(err).__name__}: {err}"])
        if not prepared:
            continue
        labelled, bad = label_batch(prepared, reader, config, layout)
        rejects.extend(bad)
        for s in labelled:
            yield encode_sample(s, dataset, reader, config, layout)


# --- one shard ------------------------------------------------------------------

def _init_worker() -> None:
    """A pool worker's setup (after pipeline.processes.pool_initializer made it die with its parent)."""
    import cv2
    import torch
    torch.set_num_threads(1)
    cv2.setNumThreads(1)


def build_shard(task: dict) -> dict:
    """Write one shard and its sidecar; returns the sidecar."""
    root, out, name = Path(task["root"]), Path(task["out"]), task["name"]
    rows, rejects = [], []

    def samples():
        for sample, row in make_samples(task["dataset"], root, task["items"], task["config"], task["layout"],
                                        rejects):
            rows.append({**row, "shard": name, "split": task["split"]})
            yield sample

    part = {"plan": task["plan"], "shard": name, "split": task["split"], "rows": rows, "rejects": rejects}

    def sidecar(count: int, nbytes: int, sha: str) -> None:   # before the shard's rename: a shard always has one
        part.update(samples=count, bytes=nbytes, sha256=sha)
        write_json_atomic(out / PARTS / f"{name}.json", part, indent=None)

    write_tar_atomic(out / name, samples(), before_commit=sidecar)
    return part


def reusable_part(out: Path, name: str, plan: str) -> dict | None:
    """The sidecar of a complete shard made by the same plan, else None."""
    part_path, shard = out / PARTS / f"{name}.json", out / name
    if not (part_path.exists() and shard.exists()):
        return None
    try:
        part = json.loads(part_path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if part.get("plan") != plan or part.get("sha256") != sha256_file(shard):
        return None
    return part


# --- planning -------------------------------------------------------------------

def assign_splits(groups: dict[str, str], config: dict) -> dict[str, str]:
    """Episode -> split. groups: episode -> town."""
    if config["test_towns"] or config["val_towns"]:
        towns = set(groups.values())
        missing = sorted((set(config["test_towns"]) | set(config["val_towns"])) - towns)
        if missing:
            raise IngestError(f"town(s) {missing} not in the raw data (towns: {sorted(towns)})")
        return {g: "test" if t in config["test_towns"] else "val" if t in config["val_towns"] else "train"
                for g, t in groups.items()}
    names = sorted(groups)
    order = [names[i] for i in np.random.default_rng(config["seed"]).permutation(len(names))]
    fractions = {s: config["split"].get(s, 0.0) for s in SPLITS}
    total = sum(fractions.values())
    exact = {s: f / total * len(names) for s, f in fractions.items()}
    counts = {s: int(np.floor(v)) for s, v in exact.items()}
    for s in sorted(SPLITS, key=lambda s: counts[s] - exact[s]):  # largest remainder first
        if sum(counts.values()) >= len(names):
            break
        counts[s] += 1
    for s in SPLITS:  # a split asked for gets at least one episode when there are enough
        if fractions[s] > 0 and counts[s] == 0:
            donor = max(SPLITS, key=lambda x: counts[x])
            if counts[donor] > 1:
                counts[donor] -= 1
                counts[s] += 1
    result, start = {}, 0
    for s in SPLITS:
        for g in order[start:start + counts[s]]:
            result[g] = s
        start += counts[s]
    return result


def carve_val(items: list, config: dict) -> set[str]:
    """The groups of the rigs carved out of a raw train split that has no val split of its own.

    A rig is a town (Cityscapes: a city, one rig each in our renders); carving needs at least two rigs in
    train, so that training keeps one. The carved fraction is val / (train + val) of the split setting.
    """
    if any(i.split == "val" for i in items):
        return set()
    train = {i.group: i.town for i in items if i.split == "train"}
    val, fit = config["split"].get("val", 0.0), config["split"].get("train", 0.0)
    chosen = hold_out(sorted(set(train.values())), val / max(val + fit, 1e-12), config["seed"])
    return {g for g, town in train.items() if town in chosen}


def _file_stamp(root: Path, rel: str) -> list:
    try:
        st = (root / rel).stat()
    except OSError as err:   # gone since discovery: the read will reject it
        return [rel, None, err.errno]
    return [rel, st.st_size, st.st_mtime_ns]


def plan_hash(root: Path, items: list, config: dict, layout: str, split: str) -> str:
    content_config = {k: v for k, v in config.items() if k != "workers"}
    if layout == "npy":  # the CVGL array release: every sample lives in the same arrays
        stamps = [_file_stamp(root, f"{n}.npy") for n in cvgl.NPY_IMAGES + cvgl.NPY_LABELS]
    else:
        stamps = [_file_stamp(root, rel) for item in items for _, rel in item.files]
    payload = {"version": __version__, "layout": layout, "split": split, "config": content_config,
               "items": [[i.key, i.files, i.params, i.index] for i in items], "stamps": stamps}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def label_stats(rows: list[dict]) -> dict:
    stats = {}
    for col in PARAMS + DERIVED:
        v = np.array([r[col] for r in rows], np.float64)
        if len(v):
            stats[col] = {"mean": float(v.mean()), "std": float(v.std()), "min": float(v.min()),
                          "max": float(v.max()), "count": int(len(v))}
    return stats


def versions() -> dict:
    import cv2
    import pyarrow
    import torch
    import webdataset
    return {"stereocal": __version__, "python": platform.python_version(), "numpy": np.__version__,
            "opencv": cv2.__version__, "torch": torch.__version__, "webdataset": webdataset.__version__,
            "pyarrow": pyarrow.__version__}


# --- the whole ingest -----------------------------------------------------------

def ingest(dataset: str, root: Path, out: Path, config: dict, progress: bool = True) -> dict:
    """Run an ingest; returns the manifest."""
    try:
        found = DATASETS[dataset].discover(root, config)
    except (OSError, ValueError) as err:
        raise IngestError(str(err)) from err
    prepare_out(out)
    try:
        with out_lock(out, "ingest"):   # another ingest into the same --out would mix its shards with these
            (out / PARTS).mkdir(exist_ok=True)
            return _ingest(dataset, root, out, config, found, progress)
    except LockError as err:
        raise IngestError(str(err)) from None
    except OSError as err:   # writing the output: a full disk, a folder made read-only meanwhile, ...
        raise IngestError(f"{err.filename or out}: {err.strerror or err}") from err


def _ingest(dataset: str, root: Path, out: Path, config: dict, found, progress: bool) -> dict:
    # the old manifest would describe shards about to change: a folder without one is an ingest not finished
    (out / schema.MANIFEST).unlink(missing_ok=True)
    remove_own_temps(out, dataset)
    items, rejects = unique_items(found.items)
    items, linked = distinct_inputs(items, root)
    rejects = [list(r) for r in found.rejects] + rejects + linked
    if all(i.split in SPLITS for i in items):   # the dataset's own splits (Cityscapes layout), val carved if absent
        carved = carve_val(items, config)
        split_of = {i.key: "val" if i.split == "train" and i.group in carved else i.split for i in items}
    else:
        by_group = assign_splits({i.group: i.town for i in items}, config)
        split_of = {i.key: by_group[i.group] for i in items}
    tasks, parts = [], {}
    for split in SPLITS:
        chosen = sorted((i for i in items if split_of[i.key] == split), key=lambda i: i.key)
        for j in range(0, len(chosen), config["shard_size"]):
            chunk = chosen[j:j + config["shard_size"]]
            name = schema.shard_name(dataset, split, j // config["shard_size"])
            plan = plan_hash(root, chunk, config, found.layout, split)
            part = reusable_part(out, name, plan)
            if part is not None:
                parts[name] = part
            else:
                tasks.append({"dataset": dataset, "root": str(root), "out": str(out), "name": name, "split": split,
                              "items": chunk,
                              "config": config, "plan": plan, "layout": found.layout})
            parts.setdefault(name, None)
    resumed = sum(1 for p in parts.values() if p is not None)
    with progress_bar(total=len(items), desc=f"ingest {dataset}", unit="pair", enabled=progress) as bar:
        bar.update(sum(len(p["rows"]) + len(p["rejects"]) for p in parts.values() if p is not None))
        for part in build_shards(tasks, config["workers"]):
            parts[part["shard"]] = part
            bar.update(len(part["rows"]) + len(part["rejects"]))
    remove_stale_shards(out, dataset, set(parts))
    seen = len(found.items) + len(found.rejects)
    return finish(dataset, root, out, config, found.layout, seen, parts, rejects, resumed)


def build_shards(tasks: list[dict], workers: int):
    """Yield the sidecar of each task's shard as it is written: in this process, or in a pool of workers that die
    with this process (pipeline/processes.py), so that a killed ingest leaves no worker writing behind it."""
    if workers > 1 and len(tasks) > 1:
        with mp.get_context("spawn").Pool(min(workers, len(tasks)), initializer=pool_initializer,
                                          initargs=(os.getpid(), "pipeline.ingest:_init_worker")) as pool:
            yield from pool.imap_unordered(build_shard, tasks)
    else:
        for task in tasks:
            yield build_shard(task)


def prepare_out(out: Path) -> None:
    """Create --out (its _parts/ come under the lock); a path that is a file, lies under a file or cannot be
    written is an IngestError naming it."""
    if out.exists() and not out.is_dir():
        raise IngestError(f"--out {out}: exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise IngestError(f"--out {out}: cannot create the folder ({err.strerror}: {err.filename})") from err
    for folder in (out, out / PARTS):
        if folder.exists() and not os.access(folder, os.W_OK | os.X_OK):
            raise IngestError(f"--out {out}: {folder} is not writable")


def _own_output(name: str, dataset: str) -> bool:
    """True for a name the ingest of `dataset` writes in --out or _parts/."""
    shards = schema.shard_glob(dataset)
    return any(fnmatch.fnmatchcase(name, pattern) for pattern in (
        shards, f"{shards}.json", schema.index_name(dataset, "*"), schema.MANIFEST, schema.REJECTS))


def remove_own_temps(out: Path, dataset: str) -> None:
    """Delete the temporary files of an earlier, killed ingest (writer.temp_path's pattern, for a file the ingest
    writes, its writer gone): never complete. Any other file, a user's *.tmp included, stays."""
    for folder in (out, out / PARTS):
        remove_temps(folder, writer_gone, lambda final: _own_output(final, dataset))


def remove_stale_shards(out: Path, dataset: str, planned: set) -> None:
    """Shards of an earlier, larger plan are not part of this dataset any more: remove those this ingest wrote
    (their sidecar holds their checksum) with their sidecars; another file with a shard's name stays."""
    for old in sorted(out.glob(schema.shard_glob(dataset))):
        sidecar = out / PARTS / f"{old.name}.json"
        if old.name in planned or not old.is_file():
            continue
        try:
            part = json.loads(sidecar.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(part, dict) and part.get("sha256") == sha256_file(old):
            old.unlink()
            sidecar.unlink()


def unique_items(found_items: list) -> tuple[list, list]:
    """(items whose key no other item has, a duplicate_key reject for each item that shares its key). Keys are
    made of [A-Za-z0-9_-] and frame numbers lose their leading zeros, so `a b` and `a_b`, or `1` and `000001`,
    can meet: keeping one would be an arbitrary choice and writing both would overwrite one, so both are
    rejected, each reason naming the other files."""
    by_key = defaultdict(list)
    for item in found_items:
        by_key[item.key].append(item)
    items, rejects = [], []
    for key, group in by_key.items():
        if len(group) == 1:
            items.append(group[0])
            continue
        for item in group:
            others = ", ".join(o.source for o in group if o is not item)
            rejects.append([key, item.source, "duplicate_key",
                            f"{item.source}: key {key} is also the key of {others}; rename one of them"])
    return items, rejects


def distinct_inputs(items: list, root: Path) -> tuple[list, list]:
    """(items, a duplicate_input reject for each item whose left image is a file an earlier item (in key order)
    already reads: an episode or image reachable under two names through a link. Both would be written, with
    one image hash, and could land in two splits: the test split would hold training images."""
    first, kept, rejects = {}, [], []
    for item in sorted(items, key=lambda i: i.key):
        left = item.file("left")
        real = os.path.realpath(root / left) if left else None
        if real is not None and real in first:
            rejects.append([item.key, item.source, "duplicate_input",
                            f"{left}: the same file as {first[real]} (a link): one input under two names"])
            continue
        first.setdefault(real, left)
        kept.append(item)
    order = {id(i): n for n, i in enumerate(items)}
    return sorted(kept, key=lambda i: order[id(i)]), rejects


def finish(dataset, root, out, config, layout, seen, parts, rejects, resumed) -> dict:
    ordered = [parts[n] for n in sorted(parts)]
    splits, rows_by_split = {}, {}
    for split in SPLITS:
        mine = [p for p in ordered if p["split"] == split]
        if not mine:
            continue
        rows = [r for p in mine for r in p["rows"]]
        rows_by_split[split] = rows
        index = schema.index_name(dataset, split)
        write_parquet_atomic(out / index, schema.index_table(rows))
        splits[split] = {"samples": len(rows), "index": index, "index_sha256": sha256_file(out / index),
                         "episodes": len({(r["town"], r["episode"]) for r in rows}),
                         "shards": [{"path": p["shard"], "samples": p["samples"], "bytes": p["bytes"],
                                     "sha256": p["sha256"]} for p in mine]}
    rejects = sorted(rejects + [r for p in ordered for r in p["rejects"]], key=lambda r: (r[1], r[0]))
    write_parquet_atomic(out / schema.REJECTS, pa.table(
        {c: pa.array([r[i] for r in rejects], pa.string()) for i, c in enumerate(schema.REJECT_COLUMNS)}))
    written = sum(len(r) for r in rows_by_split.values())
    train = rows_by_split.get("train") or [r for rows in rows_by_split.values() for r in rows]
    manifest = {
        "format": schema.FORMAT,
        "dataset": dataset,
        "layout": layout,
        "extrinsic_semantics": DATASETS[dataset].EXTRINSICS,
        "labelled_camera": DATASETS[dataset].LABELLED_CAMERA,
        "units": UNITS,
        "columns": {"params": list(PARAMS), "derived": list(DERIVED)},
        "d_source": dict(sorted(Counter(r["d_source"] for rows in rows_by_split.values() for r in rows).items())),
        "splits": splits,
        "label_stats": label_stats(train),
        "label_stats_split": "train" if "train" in rows_by_split else "all",
        "label_stats_by_split": {s: label_stats(r) for s, r in rows_by_split.items()},
        "config": {**{k: v for k, v in config.items() if k != "workers"}, "root": os.path.abspath(root)},
        "versions": versions(),
        "counts": {"inputs_seen": seen,
                   "written": written, "rejected": len(rejects),
                   "rejected_by_kind": dict(sorted(Counter(r[2] for r in rejects).items()))},
        "rejects": schema.REJECTS,
    }
    assert set(manifest) == set(schema.MANIFEST_FIELDS), sorted(set(manifest) ^ set(schema.MANIFEST_FIELDS))
    write_json_atomic(out / schema.MANIFEST, manifest)
    manifest["_resumed_shards"] = resumed
    return manifest


# --- command line ---------------------------------------------------------------

def _split_arg(text: str) -> dict:
    try:
        pairs = [p.split("=") for p in text.split(",") if p]
        return {k.strip(): float(v) for k, v in pairs}
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"--split wants name=fraction,...: {text!r}") from err


def _refs_arg(text: str) -> list:
    try:
        return [[float(c) for c in p.split(",")] for p in text.split(";") if p]
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"--ref-pixels wants 'u,v;u,v' fractions: {text!r}") from err


def _option(key: str):
    """The argparse type of the option of ingest setting `key` (INGEST_LIMITS)."""
    return setting_type(INGEST_DEFAULTS, INGEST_LIMITS, key)


def _list_arg(text: str) -> list:
    return [t for t in text.split(",") if t]


def _common_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--root", type=Path, required=True, help="raw dataset root")
    p.add_argument("--out", type=Path, required=True, help="output folder for shards, indexes and manifest")
    p.add_argument("--config", type=Path, help="TOML file of settings (the keys of the options, with underscores)")
    p.add_argument("--size", type=_option("size"), help=f"stored square size, px (default {INGEST_DEFAULTS['size']})")
    p.add_argument("--shard-size", type=_option("shard_size"), help=f"samples per shard (default {INGEST_DEFAULTS['shard_size']})")
    p.add_argument("--workers", type=_option("workers"), help="worker processes, one shard each at a time (default 1)")
    p.add_argument("--ref-pixels", type=_refs_arg, help="reference pixel targets as u,v fractions of the image, "
                                                       "';'-separated (default '0.3,0.85;0.7,0.85')")
    p.add_argument("--png-compression", type=_option("png_compression"), help="PNG level for re-encoded images (default 3)")
    add_quiet(p)


def build_parser() -> argparse.ArgumentParser:
    parser = command_parser("ingest", __doc__, quiet=False)
    sub = parser.add_subparsers(dest="dataset", required=True)
    p = sub.add_parser("cvgl", help="CVGL (CARLA): episode layout or the .npy array release",
                       description="Ingest CVGL: <root>/<town>/episode_<n>/ folders or the .npy array release.")
    _common_arguments(p)
    p.add_argument("--split", type=_split_arg, help="fractions of episodes (rigs) per split (default "
                                                   "train=0.6,val=0.1,test=0.3)")
    p.add_argument("--test-towns", type=_list_arg, help="split by town: these towns are test, the rest train")
    p.add_argument("--val-towns", type=_list_arg, help="with --test-towns: val towns")
    p.add_argument("--units", choices=cvgl.CHOICES["units"], help="params.txt position units (default m)")
    p.add_argument("--npy-convention", choices=cvgl.CHOICES["npy_convention"],
                   help="array release extrinsics (default carla)")
    p.add_argument("--d-source", choices=cvgl.CHOICES["d_source"], help="where d comes from (default auto)")
    p.add_argument("--seed", type=_option("seed"), help="split shuffle seed (default 0)")
    p = sub.add_parser("daimler", help="Tsinghua-Daimler / Cityscapes layout with camera JSON and 16-bit disparity",
                       description="Ingest leftImg8bit/, rightImg8bit/ (optional: else the right view is warped from "
                                   "the left and the disparity), disparity/ and camera/; splits are the dataset's.")
    _common_arguments(p)
    p.add_argument("--split", dest="splits", metavar="SPLITS", type=_list_arg, help="raw split folder(s) to read, e.g. test or "
                                                                  "train,val (default: all present)")
    p.add_argument("--keep-aspect", action="store_true", default=None,
                   help="resize keeping the aspect ratio and pad to the square (default: stretch, as in the paper)")
    p.add_argument("--disparity-window", type=setting_type(daimler.DEFAULTS, daimler.LIMITS, "disparity_window"),
                   help="window (px) of the median d at a reference pixel (default 5)")
    return parser


def config_from_args(args) -> dict:
    overrides = {}
    if args.config is not None:   # checked alone first, so that its errors name it
        try:
            overrides.update(read_toml(args.config))   # its errors name the file
            make_config(overrides, args.dataset)
        except (ValueError, IngestError) as err:
            raise IngestError(err if isinstance(err, ValueError) else f"{args.config}: {err}") from None
    for key in (*INGEST_DEFAULTS, *DATASETS[args.dataset].DEFAULTS):
        value = getattr(args, key, None)
        if value is not None:
            overrides[key] = value
    try:
        return make_config(overrides, args.dataset)
    except IngestError as err:
        raise IngestError(f"command line: {err}") from None


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        manifest = ingest(args.dataset, args.root, args.out, config_from_args(args), progress=not args.quiet)
    except IngestError as err:
        return report_error("ingest", err)
    counts = manifest["counts"]
    print(f"{args.out}: {plural_count(counts['written'], 'sample')} written, {counts['rejected']} rejected "
          f"({plural_count(manifest['_resumed_shards'], 'shard')} reused); "
          + ", ".join(f"{s} {v['samples']} in {plural_count(len(v['shards']), 'shard')}"
                      for s, v in manifest["splits"].items()))
    if counts["rejected"]:
        print(f"  rejects by kind: {counts['rejected_by_kind']} (details: {args.out / schema.REJECTS})")
    if not counts["written"]:   # nothing to train on: a failure, whatever was rejected why
        return report_error("ingest", f"{args.out}: no sample written: every input was rejected "
                                      f"({args.out / schema.REJECTS} says why)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
