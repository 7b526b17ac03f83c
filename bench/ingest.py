"""Benchmark of synth and ingest (CVGL), printed as JSON. Run by hand, not as a test:

    .venv/bin/python bench/ingest.py --pairs 200

Figures, all on one process (one worker):
- synth_pairs_per_s: rendering + writing the CVGL layout;
- ingest_pairs_per_s: pipeline ingest cvgl at the rendered size (8-bit RGB PNG bytes are stored as they
  are, after a full decode to validate and label them); ingest_cold_pairs_per_s: the first run, with imports;
- ingest_resize_pairs_per_s: the same with --size 128 (decode, resize, encode);
- bound_pairs_per_s: the bound to compare with: PNG decode + encode of the same pairs in one loop, no pipeline;
- ratios of ingest to that bound, bytes per stored sample, peak RSS;
- daimler_*: the Daimler path at full 2048x1024 input (rendered Cityscapes layout): ingest pairs/s beside the
  bound of decoding left, right and the 16-bit disparity, resizing them to 150 px and encoding them, in one loop.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline import ingest  # noqa: E402
from pipeline.synth.cli import synth_cvgl  # noqa: E402
from pipeline.synth.daimler import write_daimler  # noqa: E402


def bound(raw: Path, size: int | None, compression: int) -> float:
    """Pairs/s of PNG decode (+ resize) + encode of every pair, in one plain loop."""
    pairs = sorted(raw.glob("*/episode_*/LeftRGB_*.png"))
    start = time.perf_counter()
    for left in pairs:
        for path in (left, left.with_name(left.name.replace("LeftRGB", "RightRGB"))):
            image = cv2.imdecode(np.frombuffer(path.read_bytes(), np.uint8), cv2.IMREAD_UNCHANGED)
            if size is not None:
                image = cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)
            cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, compression])
    return len(pairs) / (time.perf_counter() - start)


def daimler_bound(raw: Path, size: int, compression: int) -> float:
    """Pairs/s of decode + resize + encode of left, right and disparity of every Daimler frame, in one loop."""
    lefts = sorted(raw.glob("leftImg8bit/*/*/*_leftImg8bit.png"))
    start = time.perf_counter()
    for left in lefts:
        for path in (left, Path(str(left).replace("leftImg8bit", "rightImg8bit")),
                     Path(str(left).replace("leftImg8bit", "disparity", 1).replace("_leftImg8bit", "_disparity"))):
            image = cv2.imdecode(np.frombuffer(path.read_bytes(), np.uint8), cv2.IMREAD_UNCHANGED)
            image = cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)
            cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, compression])
    return len(lefts) / (time.perf_counter() - start)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=int, default=120, help="stereo pairs to render (default 120)")
    parser.add_argument("--frames", type=int, default=10, help="frames per episode (default 10)")
    parser.add_argument("--size", type=int, default=150, help="rendered size (default 150)")
    parser.add_argument("--daimler-frames", type=int, default=12, help="2048x1024 Daimler frames (default 12)")
    parser.add_argument("--keep", type=Path, help="keep the data here instead of a temporary folder")
    args = parser.parse_args(argv)
    work = args.keep or Path(tempfile.mkdtemp(prefix="stereocal-bench-"))
    raw, out, out_small = work / "raw", work / "shards", work / "shards128"
    episodes = max(1, args.pairs // args.frames)
    pairs = episodes * args.frames
    try:
        start = time.perf_counter()
        synth_cvgl(raw, episodes, args.frames, args.size, seed=0, workers=1, progress=False)
        synth_rate = pairs / (time.perf_counter() - start)
        config = ingest.make_config({"shard_size": 100, "workers": 1})
        start = time.perf_counter()
        ingest.ingest("cvgl", raw, work / "cold", config, progress=False)   # includes one-time imports, warm-up
        cold_rate = pairs / (time.perf_counter() - start)
        start = time.perf_counter()
        manifest = ingest.ingest("cvgl", raw, out, config, progress=False)
        ingest_rate = pairs / (time.perf_counter() - start)
        start = time.perf_counter()
        ingest.ingest("cvgl", raw, out_small, ingest.make_config({"shard_size": 100, "size": 128}), progress=False)
        resize_rate = pairs / (time.perf_counter() - start)
        bound_rate = bound(raw, None, config["png_compression"])
        bound_resize_rate = bound(raw, 128, config["png_compression"])
        shard_bytes = sum(s["bytes"] for split in manifest["splits"].values() for s in split["shards"])
        draw = work / "daimler_raw"
        start = time.perf_counter()
        write_daimler(draw, args.daimler_frames, seed=0)
        daimler_synth_rate = args.daimler_frames / (time.perf_counter() - start)
        dconfig = ingest.make_config({"shard_size": 100}, "daimler")
        ingest.ingest("daimler", draw, work / "daimler_cold", dconfig, progress=False)
        start = time.perf_counter()
        dmanifest = ingest.ingest("daimler", draw, work / "daimler_shards", dconfig, progress=False)
        daimler_rate = args.daimler_frames / (time.perf_counter() - start)
        daimler_bound_rate = daimler_bound(draw, 150, dconfig["png_compression"])
        daimler_bytes = sum(s["bytes"] for split in dmanifest["splits"].values() for s in split["shards"])
        report = {
            "pairs": pairs, "size": args.size, "workers": 1,
            "synth_pairs_per_s": round(synth_rate, 2),
            "ingest_pairs_per_s": round(ingest_rate, 1),
            "ingest_cold_pairs_per_s": round(cold_rate, 1),
            "bound_pairs_per_s": round(bound_rate, 1),
            "ingest_over_bound": round(ingest_rate / bound_rate, 3),
            "ingest_resize_pairs_per_s": round(resize_rate, 1),
            "bound_resize_pairs_per_s": round(bound_resize_rate, 1),
            "ingest_resize_over_bound": round(resize_rate / bound_resize_rate, 3),
            "bytes_per_sample": round(shard_bytes / manifest["counts"]["written"]),
            "daimler_frames": args.daimler_frames, "daimler_input": "2048x1024",
            "daimler_synth_frames_per_s": round(daimler_synth_rate, 2),
            "daimler_ingest_pairs_per_s": round(daimler_rate, 2),
            "daimler_bound_pairs_per_s": round(daimler_bound_rate, 2),
            "daimler_ingest_over_bound": round(daimler_rate / daimler_bound_rate, 3),
            "daimler_bytes_per_sample": round(daimler_bytes / dmanifest["counts"]["written"]),
            "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        }
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
