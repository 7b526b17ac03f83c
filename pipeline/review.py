"""`pipeline review`: per-sample predictions and reprojected point clouds for visual review.

Writes REVIEW/review.rrd (rerun viewer: `rerun REVIEW/review.rrd`) and REVIEW/review.mcap (Foxglove),
from a predictions file (pipeline eval) and the shards it was made from. Per sample: both images, a
ground-truth and a predicted camera for each eye, the point cloud back-projected from the sample's disparity
map (disp.png: d = fx b / depth of the labelled camera's pixels, the right camera for CVGL, the left for
Daimler) with the ground-truth and with the predicted calibration, coloured from the labelled camera's image
(every valid pixel, or a subsample of --budget), the reference 3D point, per-parameter errors and the sample's
row. A sample whose map has no valid pixel (or shards without disp.png) keeps everything but the cloud.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import os
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pandas as pd
import torch
import webdataset as wds

from model import camera
from model.parameters import PARAMS, to_display
from pipeline.cli import command_parser, non_negative_int, out_folder, report_error
from pipeline.decode import SampleError, decode_sample
from pipeline.evaluate import EvalError, check_image_size, read_predictions
from pipeline.loader import ShardError, resolve_shards
from pipeline.locks import LockError, out_lock
from pipeline.progress import plural_count, progress_bar
from pipeline.shards import schema
from pipeline.shards.writer import remove_temps, write_json_atomic
from pipeline.verify import check_shards

DEFAULT_BUDGET = 0   # points per cloud per sample; 0: every valid pixel of the disparity map
CAMERAS = ("left_gt", "left_pred", "right_gt", "right_pred")


class ReviewError(Exception):
    """Inputs that do not belong together: reported and exit code 2."""


def _rig(params: dict) -> tuple:
    """K (1,3,3), pitch (1,), t (1,3), b (1,) float64 tensors of a dict of the ten parameters."""
    K = camera.intrinsics_matrix(*camera.as_float64([[params[n]] for n in ("fx", "fy", "px", "py")]))
    pitch, b = camera.as_float64([[params["pitch"]], [params["b"]]])
    return K, pitch, camera.as_float64([[params["tx"], params["ty"], params["tz"]]]), b


def rig_cameras(params: dict, labelled: str) -> dict:
    """{"left": (K, world_from_optical, centre), "right": ...} of a stereo rig from the ten parameters.

    CVGL (labelled "right"): W is the left camera; the labels are the right camera's pose relative to it.
    Daimler (labelled "left"): the labels are the left camera's pose in the vehicle frame; the rectified right
    camera sits b metres to its right.
    """
    K, pitch, t, b = _rig(params)
    K = K[0].numpy()
    posed = camera.optical_to_world_rotation(camera.pitch_to_rotation(pitch))[0].numpy()
    if labelled == "right":
        level = camera.optical_to_world_rotation(camera.pitch_to_rotation(torch.zeros(1, dtype=torch.float64)))[0]
        return {"left": (K, level.numpy(), np.zeros(3)), "right": (K, posed, t[0].numpy())}
    return {"left": (K, posed, t[0].numpy()),
            "right": (K, posed, camera.rectified_partner_centre(pitch, t, b)[0].numpy())}


def cloud(disparity: np.ndarray, params: dict, pixels: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Points (N,3) in W of the chosen pixels (vs, us) of a disparity map, by the paper's back-projection."""
    vs, us = pixels
    K, pitch, t, b = _rig(params)
    uv = camera.as_float64(np.stack([us, vs], -1)[None])
    d = camera.as_float64(disparity[vs, us][None])
    return camera.disparity_to_points(uv, d, K, b, pitch, t)[0].numpy()


def choose_pixels(disparity: np.ndarray, budget: int, key: str) -> tuple[np.ndarray, np.ndarray]:
    """Valid pixels (vs, us) of the map, all of them (budget 0) or a deterministic subsample of `budget`."""
    vs, us = np.nonzero(np.isfinite(disparity) & (disparity > 0))
    if budget and len(vs) > budget:
        rng = np.random.default_rng(int(hashlib.sha256(key.encode()).hexdigest()[:8], 16))
        pick = np.sort(rng.choice(len(vs), size=budget, replace=False))
        vs, us = vs[pick], us[pick]
    return vs, us


def pixel_colors(rgb: np.ndarray, pixels: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """(N,3) uint8 RGB of the chosen pixels (vs, us) of a decoded stored image (the labelled camera's)."""
    vs, us = pixels
    return np.ascontiguousarray(rgb[vs, us])


def select_rows(frame: pd.DataFrame, keys=None, worst: int = 0, by: str = "", limit: int = 0) -> pd.DataFrame:
    if keys:
        missing = sorted(set(keys) - set(frame.key))
        if missing:
            raise ReviewError(f"key(s) {missing[:5]} are not in the predictions file")
        frame = frame[frame.key.isin(keys)]
    if worst:
        if by not in PARAMS:
            raise ReviewError(f"--by must be one of {PARAMS}, got {by!r}")
        frame = frame.assign(_err=(frame[f"pred_{by}"] - frame[f"gt_{by}"]).abs()).nlargest(worst, "_err")
    if limit:
        frame = frame.head(limit)
    return frame.reset_index(drop=True)


def review_samples(predictions: Path, shards_spec: str, keys=None, worst: int = 0, by: str = "", limit: int = 0,
                   budget: int = DEFAULT_BUDGET, verify: bool = False):
    """(meta, selected rows, generator of per-sample review dicts in the order of the rows). The shards holding
    the rows are checked against the manifest first (pipeline/verify.py; verify: their sha256 too). A sample that
    cannot be read (not in its shard, a calib.json or an image that does not decode) comes as {"key", "skipped":
    reason} in its place, and the others go on."""
    if budget < 0:
        raise ReviewError(f"--budget must be >= 0 (0: every valid pixel), got {budget}")
    frame, meta = read_predictions(predictions)
    try:
        shards = resolve_shards(shards_spec)
    except ShardError as err:
        raise ReviewError(str(err)) from err
    try:
        check_image_size(meta["trained_image_size"], shards, predictions)
    except KeyError:
        raise ReviewError(f"{predictions}: no 'trained_image_size' in its metadata (made by an older stereocal); "
                          "predict again with pipeline eval") from None
    if shards.manifest_sha256 != meta["manifest_sha256"]:
        raise ReviewError(f"{predictions} was made from other shards: manifest {meta['manifest_sha256'][:12]}, "
                          f"{shards.manifest_path} is {shards.manifest_sha256[:12]}")
    rows = select_rows(frame, keys, worst, by, limit)
    try:
        index = pd.concat([shards.index(split, ["key", "shard"]).assign(split=split)
                           for split in shards.manifest["splits"]], ignore_index=True)
    except ShardError as err:
        raise ReviewError(str(err)) from err
    where = {k: (str(shards.file(shard)), split)
             for k, shard, split in zip(index.key, index.shard, index.split)}
    missing = sorted(set(rows.key) - set(where))
    if missing:
        raise ReviewError(f"{predictions}: key(s) {missing[:5]} are not in the shards {shards.manifest_path}")
    urls = sorted({where[k][0] for k in rows.key})
    try:
        check_shards(shards, sorted({where[k][1] for k in rows.key}), full=verify, only=urls)
    except ShardError as err:
        raise ReviewError(str(err)) from err
    labelled = shards.manifest.get("labelled_camera", "right")

    def generate():
        found, unreadable = read_wanted(urls, set(rows.key))
        for i, row in enumerate(rows.to_dict("records")):
            if row["key"] not in found:
                yield {"key": row["key"], "skipped": f"{where[row['key']][0]}: sample {row['key']} not read "
                                                     f"({unreadable or 'not in the shard'})"}
                continue
            s = found[row["key"]]
            try:
                decoded = decode_sample(s)   # the images too: a PNG that does not decode is never logged
            except SampleError as err:
                yield {"key": row["key"], "skipped": f"{where[row['key']][0]}: {err}"}
                continue
            yield sample_view(i, row, s, decoded, labelled, budget)

    return meta, rows, generate()


def sample_view(i: int, row: dict, s: dict, decoded: dict, labelled: str, budget: int) -> dict:
    """What the writers log of one sample: its images as stored (decoded once already, so known to be good),
    both rigs, the reference point, the errors and the two clouds of its disparity map."""
    gt = {p: row[f"gt_{p}"] for p in PARAMS}
    pred = {p: row[f"pred_{p}"] for p in PARAMS}
    out = {"index": i, "key": row["key"], "row": row, "left_png": s[schema.LEFT], "right_png": s[schema.RIGHT],
           "size": tuple(decoded["calib"]["image_size"]), "labelled": labelled, "gt": gt, "pred": pred,
           "cameras": {f"{eye}_{who}": cams[eye] for who, cams in (("gt", rig_cameras(gt, labelled)),
                                                                 ("pred", rig_cameras(pred, labelled)))
                       for eye in ("left", "right")},
           "ref_gt": np.array([row["gt_X"], row["gt_Y"], row["gt_Z"]]),
           "ref_pred": np.array([row["pred_X"], row["pred_Y"], row["pred_Z"]]),
           "errors": {p: to_display(p, pred[p] - gt[p]) for p in PARAMS},
           "points_gt": None, "points_pred": None, "colors": None, "valid_pixels": 0}
    if "disp" in decoded:   # the labelled camera's map: its pixels, its pose (rig_cameras)
        pixels = choose_pixels(decoded["disp"], budget, row["key"])
        out["valid_pixels"] = int(np.isfinite(decoded["disp"]).sum())
        if len(pixels[0]):
            out["points_gt"] = cloud(decoded["disp"], gt, pixels)
            out["points_pred"] = cloud(decoded["disp"], pred, pixels)
            out["colors"] = pixel_colors(decoded[labelled], pixels)
    return out


def read_wanted(urls: list[str], wanted: set) -> tuple[dict, str]:
    """({key: raw sample} of the wanted keys found in the shards, the first read error or "")."""
    errors = []

    def note(exn) -> bool:   # a damaged tar: keep what was read, say why the rest is missing
        errors.append(f"{type(exn).__name__}: {exn}")
        return True
    found = {}
    for s in wds.WebDataset(urls, shardshuffle=False, empty_check=False, handler=note):
        if s.get("__key__") in wanted:
            found[s["__key__"]] = s
    return found, errors[0] if errors else ""


def review(predictions: Path, shards_spec: str, out: Path, rrd: bool = True, mcap: bool = True, progress: bool = True,
           **select) -> dict:
    """Write the chosen formats; returns a summary (samples, clouds, files, bytes, seconds, recording_id).

    Each review gets a fresh rerun recording id (in the summary, review.rrd and review.mcap's metadata), so two
    reviews of one checkpoint open as two recordings in one viewer instead of merging."""
    from viz.mcap_writer import McapReview
    from viz.rerun_writer import RerunReview
    meta, rows, samples = review_samples(predictions, shards_spec, **select)
    if rows.empty:
        raise ReviewError(f"{predictions}: no sample selected")
    writers, recording_id = [], str(uuid.uuid4())
    start = time.perf_counter()
    n, without_cloud, skipped = 0, 0, []
    with progress_bar(total=len(rows), desc="review", unit="sample", enabled=progress) as bar, \
            contextlib.ExitStack() as closing:   # the writers are closed whatever ends the loop
        def close(exc_type, exc, tb) -> None:
            # committed only when the pass ends well: a stopped or failed review leaves no partial file there
            try:
                for w in writers:
                    w.close(commit=exc_type is None)
            except BaseException:   # a close stopped midway
                remove_temps(out, {os.getpid()}.__contains__)
                raise
            if exc_type is not None:   # also the file of a writer stopped while it opened (not in the list)
                remove_temps(out, {os.getpid()}.__contains__)
        closing.push(close)
        for sample in samples:
            bar.update(1)
            if "skipped" in sample:   # reported, and the others go on
                print(f"pipeline review: skipping {sample['skipped']}", file=sys.stderr)
                skipped.append({"key": sample["key"], "reason": sample["skipped"]})
                continue
            if not writers:   # opened at the first readable sample: nothing written when none is
                out.mkdir(parents=True, exist_ok=True)
                writers = ([RerunReview(out / "review.rrd", meta, recording_id)] if rrd else []) + \
                          ([McapReview(out / "review.mcap", meta, recording_id)] if mcap else [])
            for w in writers:
                w.write(sample)
            n += 1
            without_cloud += sample["points_gt"] is None
    if not n:
        raise ReviewError(f"{predictions}: none of the {len(rows)} selected samples could be read; the first: "
                          f"{skipped[0]['reason']}")
    summary = {"samples": n, "samples_without_cloud": without_cloud, "skipped": skipped,
               "seconds": round(time.perf_counter() - start, 3),
               "files": {w.path.name: w.path.stat().st_size for w in writers},
               "predictions": str(predictions), "checkpoint_sha256": meta["checkpoint_sha256"],
               "recording_id": recording_id}
    write_json_atomic(out / "review.json", summary)
    return summary


def build_parser() -> argparse.ArgumentParser:
    parser = command_parser("review", __doc__)
    parser.add_argument("--predictions", type=Path, required=True, help="EVAL/predictions.parquet")
    parser.add_argument("--shards", required=True, help="the shards the predictions were made from")
    parser.add_argument("--out", type=out_folder, required=True, help="output folder")
    parser.add_argument("--rrd", action="store_true", help="write review.rrd (default: both formats)")
    parser.add_argument("--mcap", action="store_true", help="write review.mcap (default: both formats)")
    parser.add_argument("--limit", type=non_negative_int, default=200,
                        help="at most this many samples (default 200; 0 = all: the selected samples' encoded images "
                             "are held in memory while the files are written)")
    parser.add_argument("--worst", type=non_negative_int, default=0, help="the N samples with the largest error of --by")
    parser.add_argument("--by", default="", help="parameter for --worst (fx fy px py b d tx ty tz pitch)")
    parser.add_argument("--keys", nargs="+", help="only these sample keys")
    parser.add_argument("--budget", type=non_negative_int, default=DEFAULT_BUDGET,
                        help="at most this many points per cloud (default 0: every valid disparity pixel)")
    parser.add_argument("--verify", action="store_true",
                        help="check the full sha256 of the shards read against the manifest first (sizes, first "
                             "samples and counts are always checked)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    both = not (args.rrd or args.mcap)
    try:
        with out_lock(args.out, "review"):   # one command at a time writes a folder
            summary = review(args.predictions, args.shards, args.out, rrd=args.rrd or both, mcap=args.mcap or both,
                             progress=not args.quiet, keys=args.keys, worst=args.worst, by=args.by,
                             limit=args.limit, budget=args.budget, verify=args.verify)
    except (ReviewError, EvalError, LockError) as err:
        return report_error("review", err)
    print(f"{plural_count(summary['samples'], 'sample')} ({summary['samples_without_cloud']} without a point cloud"
          + (f", {len(summary['skipped'])} skipped: review.json" if summary["skipped"] else "") + ") in "
          f"{summary['seconds']} s: " + ", ".join(f"{args.out / k} ({v} bytes)" for k, v in summary["files"].items()))
    if "review.rrd" in summary["files"]:
        print(f"  open: rerun {args.out / 'review.rrd'}")
    if "review.mcap" in summary["files"]:
        print(f"  open {args.out / 'review.mcap'} in Foxglove (app.foxglove.dev: Open local file)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
