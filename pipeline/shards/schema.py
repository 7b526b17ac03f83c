"""The shard schema, in one place: file names, a sample's members, calib.json's fields, the index columns
(types and units, written into the parquet field metadata), the manifest's fields and the disparity encoding
(docs/shards.md says the same in prose). The ingest writes through these, the loader, eval and review read
through them.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from model.parameters import PARAMS, UNITS

FORMAT = "stereocal-shards/1"      # manifest["format"]: bumped when a reader of older shards would misread these
MANIFEST = "manifest.json"
REJECTS = "rejects.parquet"


def shard_name(dataset: str, split: str, index: int) -> str:
    return f"{dataset}-{split}-{index:06d}.tar"


def shard_glob(dataset: str) -> str:
    return f"{dataset}-*-*.tar"


def index_name(dataset: str, split: str) -> str:
    return f"{dataset}-{split}.parquet"


# --- a sample's members (webdataset: "<key>.<member>") ------------------------------

LEFT, RIGHT, DISP, CALIB = "left.png", "right.png", "disp.png", "calib.json"
IMAGE = {"left": LEFT, "right": RIGHT}   # camera -> its image member
MEMBERS = {
    LEFT: "8-bit RGB PNG at the stored size (the raw PNG's bytes when already plain RGB, else re-encoded)",
    RIGHT: "8-bit RGB PNG at the stored size",
    DISP: "optional 16-bit PNG of d = fx b / depth of the labelled camera's pixels at the stored size, "
          "Cityscapes encoding p = 256 d + 1, 0 = invalid",
    CALIB: "JSON (sorted keys) of the fields in CALIB_FIELDS",
}


def encode_disparity(disparity: np.ndarray) -> np.ndarray:
    """Cityscapes encoding: p = 256 d + 1 (uint16, rounded), 0 = invalid (NaN or <= 0)."""
    valid = np.isfinite(disparity) & (disparity > 0)
    p = np.clip(np.round(np.where(valid, disparity, 0) * 256.0 + 1.0), 1, 65535)
    return np.where(valid, p, 0).astype(np.uint16)


def decode_disparity(values: np.ndarray) -> np.ndarray:
    """Cityscapes encoding to pixels: d = (p - 1) / 256 (float32), p = 0 invalid (NaN)."""
    d = values.astype(np.float32)
    d -= 1.0
    d *= 1.0 / 256.0
    d[values == 0] = np.nan
    return d


# --- calib.json -----------------------------------------------------------------

VECTOR_LABELS = ("vx", "vy", "vz", "wc")   # derived unit 3-vectors: vanishing points, the world origin's image
DERIVED = ("X", "Y", "Z") + tuple(f"{n}_{k}" for n in VECTOR_LABELS for k in range(3))   # derived index columns
REF_FIELDS = ("u", "v", "d", "X", "Y", "Z")   # per reference pixel: its pixel, d, back-projected point

CALIB_FIELDS = {
    "key": "the sample key ([A-Za-z0-9_-])",
    "dataset": "cvgl or daimler",
    "params": "the ten parameters (model/parameters.py), SI units, pixels of the stored image",
    "units": "unit of each parameter",
    "image_size": "[width, height] stored, px",
    "original_size": "[width, height] of the raw image, px",
    "scale": "[sx, sy]: stored pixel = raw pixel * scale + offset",
    "offset": "[ox, oy] px (padding of --keep-aspect)",
    "ref_pixels": "list of {u, v, d, X, Y, Z}: reference pixels of the labelled image (the first gives d)",
    "d_source": "where d comes from: depth, sgbm, released or disparity",
    "labelled_camera": "the camera whose pose (t, pitch) the labels describe: right (CVGL) or left (Daimler)",
    "derived": "X, Y, Z of the first reference pixel, and the unit vectors vx, vy, vz, wc",
    "town": "town (CVGL) or city (Daimler)",
    "episode": "episode (CVGL) or sequence (Daimler)",
    "frame": "frame id",
    "source": "raw file paths, relative to the dataset root",
    "raw": "the raw calibration values as read",
    "raw_convention": "the raw values' convention and units",
}   # then the reader's own fields (prepared["calib"], e.g. disparity_source, disparity_note)


def make_calib(key: str, dataset: str, params: dict, size: int, sample: dict, reader, raw_convention: str) -> dict:
    """calib.json of one labelled input (`sample` as pipeline.ingest labels it)."""
    refs = sample["refs"]
    calib = {
        "key": key, "dataset": dataset, "params": params, "units": {k: UNITS[k] for k in PARAMS},
        "image_size": [size, size], "original_size": list(sample["size0"]), "scale": list(sample["scale"]),
        "offset": list(sample["offset"]), "ref_pixels": refs, "d_source": sample["d_source"],
        "labelled_camera": reader.LABELLED_CAMERA,
        "derived": {"X": refs[0]["X"], "Y": refs[0]["Y"], "Z": refs[0]["Z"], **sample["derived"]},
        "town": sample["item"].town, "episode": sample["item"].episode, "frame": sample["item"].frame,
        "source": sample["sources"], "raw": sample["raw"], "raw_convention": raw_convention, **sample["calib"],
    }
    return calib


# --- the index (one parquet file per split) ---------------------------------------

_F64, _I64, _STR, _F64S = pa.float64(), pa.int64(), pa.string(), pa.list_(pa.float64())
INDEX_COLUMNS = {   # column -> (arrow type, unit; "" none, "1" dimensionless), in the file's order
    "key": (_STR, ""), "shard": (_STR, ""), "split": (_STR, ""), "town": (_STR, ""), "episode": (_STR, ""),
    "frame": (_STR, ""),
    **{p: (_F64, UNITS[p]) for p in PARAMS},
    "u": (_F64, "px"), "v": (_F64, "px"),
    **{c: (_F64, UNITS[c] if c in UNITS else "1") for c in DERIVED},
    **{f"ref_{c}": (_F64S, UNITS.get(c, "px")) for c in REF_FIELDS},
    "width": (_I64, "px"), "height": (_I64, "px"), "orig_width": (_I64, "px"), "orig_height": (_I64, "px"),
    "scale_x": (_F64, "1"), "scale_y": (_F64, "1"), "offset_x": (_I64, "px"), "offset_y": (_I64, "px"),
    "d_source": (_STR, ""), "source_left": (_STR, ""), "source_right": (_STR, ""), "left_sha256": (_STR, ""),
}   # then the reader's own columns (prepared["row"]), sorted by name, types inferred


def index_row(key: str, params: dict, size: int, sample: dict, left_sha256: str) -> dict:
    """The index row of one labelled input, less shard and split (known once its shard is written)."""
    refs, item = sample["refs"], sample["item"]
    (width0, height0), (sx, sy), (ox, oy) = sample["size0"], sample["scale"], sample["offset"]
    return {"key": key, "town": item.town, "episode": item.episode, "frame": item.frame, **params,
            "u": refs[0]["u"], "v": refs[0]["v"], "X": refs[0]["X"], "Y": refs[0]["Y"], "Z": refs[0]["Z"],
            **{f"{n}_{k}": sample["derived"][n][k] for n in VECTOR_LABELS for k in range(3)},
            **{f"ref_{c}": [r[c] for r in refs] for c in REF_FIELDS},
            "width": size, "height": size, "orig_width": width0, "orig_height": height0, "scale_x": sx, "scale_y": sy,
            "offset_x": ox, "offset_y": oy, "d_source": sample["d_source"], "source_left": sample["sources"]["left"],
            "source_right": sample["sources"].get("right", ""), "left_sha256": left_sha256, **sample["row"]}


def index_table(rows: list[dict]) -> pa.Table:
    """The index of a split: INDEX_COLUMNS (declared types, each field's unit in its metadata), then the
    reader's own columns (types inferred)."""
    if not rows:
        return pa.schema(_field(name, kind, unit) for name, (kind, unit) in INDEX_COLUMNS.items()).empty_table()
    extra = sorted(set(rows[0]) - set(INDEX_COLUMNS))
    table = pa.Table.from_pylist([{c: r[c] for c in (*INDEX_COLUMNS, *extra)} for r in rows])
    return table.cast(pa.schema(_field(f.name, *INDEX_COLUMNS.get(f.name, (f.type, ""))) for f in table.schema))


def _field(name: str, kind: pa.DataType, unit: str) -> pa.Field:
    return pa.field(name, kind, metadata={"unit": unit} if unit else None)


def column_unit(field: pa.Field) -> str:
    """The unit an index column declares ("" when none)."""
    return (field.metadata or {}).get(b"unit", b"").decode()


# --- manifest.json -----------------------------------------------------------------

MANIFEST_FIELDS = {
    "format": "FORMAT",
    "dataset": "cvgl or daimler",
    "layout": "the raw layout read (CVGL: episodes or npy)",
    "extrinsic_semantics": "what (b, tx, ty, tz, pitch) mean in this dataset",
    "labelled_camera": "right (CVGL: the right camera relative to the left) or left (Daimler: the left in the "
                       "vehicle frame)",
    "units": "unit of every label",
    "columns": "{params: [...], derived: [...]}",
    "d_source": "sample count per d source",
    "splits": "per split: samples, index, index_sha256, episodes, shards [{path, samples, bytes, sha256}]",
    "label_stats": "per label column: mean, std, min, max over label_stats_split (normalisation, constant row)",
    "label_stats_split": "train, or all when there is no train split",
    "label_stats_by_split": "the same statistics per split",
    "config": "the ingest settings and the raw root",
    "versions": "stereocal, python and package versions",
    "counts": "inputs_seen, written, rejected, rejected_by_kind",
    "rejects": "REJECTS",
}
REJECT_COLUMNS = ("key", "source", "kind", "reason")   # rejects.parquet, all strings
