"""`pipeline convert middlebury`: real stereo data with published calibration, written in a raw layout.

middlebury: scikit-image's Middlebury 2014 Motorcycle pair (skimage.data.stereo_motorcycle(),
downsampled 4x) in the Daimler / Cityscapes layout, with its published calibration:
f = 994.978 px, principal point (311.193, 254.877), dx = 31.086 px, baseline 193.001 mm.
The disparity file holds Middlebury's matching offset d_map (left view); the
camera JSON's intrinsic "dx" carries the principal-point offset, so that
depth = f B / (d_map + dx). The pose is the left camera's own frame (x, y, z, pitch = 0).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from pipeline.cli import command_parser, out_folder, report_error
from pipeline.locks import LockError, out_lock
from pipeline.shards.schema import encode_disparity
from pipeline.shards.writer import write_image_atomic, write_text_atomic

MOTORCYCLE = {"fx": 994.978, "fy": 994.978, "u0": 311.193, "v0": 254.877, "dx": 31.086, "baseline": 0.193001}
STEM = "middlebury_000000_000000"   # city "middlebury", sequence 0, frame 0


def motorcycle() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(left RGB, right RGB, left-view disparity d_map with NaN invalid) of the Motorcycle pair."""
    try:
        from skimage import data
    except ImportError as err:
        raise RuntimeError("scikit-image is needed for the Middlebury pair: pip install scikit-image") from err
    left, right, disp = data.stereo_motorcycle()
    return left, right, np.where(np.isfinite(disp), disp, np.nan).astype(np.float32)


def write_motorcycle(out: Path, split: str = "test", with_right: bool = True) -> dict:
    """Write the pair into `out` in the Daimler layout; returns the written paths by kind."""
    left, right, disp = motorcycle()
    city = "middlebury"
    paths = {"left": out / "leftImg8bit" / split / city / f"{STEM}_leftImg8bit.png",
             "disparity": out / "disparity" / split / city / f"{STEM}_disparity.png",
             "camera": out / "camera" / split / city / f"{STEM}_camera.json"}
    if with_right:
        paths["right"] = out / "rightImg8bit" / split / city / f"{STEM}_rightImg8bit.png"
    for path in paths.values():
        path.parent.mkdir(parents=True, exist_ok=True)
    write_image_atomic(paths["left"], cv2.cvtColor(left, cv2.COLOR_RGB2BGR))
    if with_right:
        write_image_atomic(paths["right"], cv2.cvtColor(right, cv2.COLOR_RGB2BGR))
    write_image_atomic(paths["disparity"], encode_disparity(disp))
    m = MOTORCYCLE
    camera = {"extrinsic": {"baseline": m["baseline"], "pitch": 0.0, "roll": 0.0, "yaw": 0.0, "x": 0.0, "y": 0.0,
                            "z": 0.0},
              "intrinsic": {"fx": m["fx"], "fy": m["fy"], "u0": m["u0"], "v0": m["v0"], "dx": m["dx"]}}
    write_text_atomic(paths["camera"], json.dumps(camera, indent=2, sort_keys=True))
    return paths


def build_parser() -> argparse.ArgumentParser:
    parser = command_parser("convert", __doc__)
    sub = parser.add_subparsers(dest="source", required=True)
    p = sub.add_parser("middlebury", help="scikit-image's Middlebury Motorcycle pair in the Daimler layout",
                       description="Write scikit-image's Middlebury 2014 Motorcycle pair, its disparity and its "
                                   "published calibration in the Daimler / Cityscapes layout (leftImg8bit/, "
                                   "rightImg8bit/, disparity/, camera/), ready for `pipeline ingest daimler`.")
    p.add_argument("--out", type=out_folder, required=True, help="output root (created)")
    p.add_argument("--split", default="test", help="split folder name (default test)")
    p.add_argument("--no-right", action="store_true", help="omit the right image (the ingest then warps the left)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        with out_lock(args.out, "convert"):
            paths = write_motorcycle(args.out, args.split, not args.no_right)
    except (RuntimeError, LockError) as err:
        return report_error("convert", err)
    print(f"wrote the Middlebury Motorcycle pair to {args.out} ({', '.join(sorted(paths))})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
