"""`pipeline synth {cvgl,daimler,rig}`: render a deterministic synthetic dataset in a raw dataset layout."""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing as mp
import os
import sys
from functools import partial
from pathlib import Path

import numpy as np

from pipeline.cli import (add_quiet, command_parser, non_negative_float, non_negative_int, number_type, out_folder,
                          positive_int, report_error)
from pipeline.locks import LockError, out_lock
from pipeline.progress import plural_count, progress_bar
from pipeline.shards.writer import remove_temps
from pipeline.synth import cvgl, daimler, rig
from pipeline.synth.scene import HELDOUT_STYLES, TOWN_STYLES


def _towns(text: str, known=TOWN_STYLES) -> list[str]:
    towns = [t for t in text.split(",") if t]
    unknown = [t for t in towns if t not in known]
    if unknown or not towns:
        raise argparse.ArgumentTypeError(f"unknown town(s) {unknown}; choose from {', '.join(known)}")
    return towns


def _cvgl_towns(text: str) -> list[str]:
    return _towns(text, {**TOWN_STYLES, **HELDOUT_STYLES})


_SIZE = number_type(0, "[8, 16384]")          # px of a rendered image side
_SUPERSAMPLE = number_type(0, "[1, 8]")       # anti-aliasing factor per axis (its cost grows with the square)
_WORKERS = number_type(0, "[1, 256]")         # processes


def build_parser() -> argparse.ArgumentParser:
    parser = command_parser("synth", __doc__, quiet=False)
    sub = parser.add_subparsers(dest="dataset", required=True)
    p = sub.add_parser("cvgl", help="CVGL (CARLA) episode layout with ground-truth depth for both cameras",
                       description="Render episodes in the CVGL episode layout: params.txt in CARLA's convention, "
                                   "LeftRGB_/RightRGB_ PNGs, LeftDepth_/RightDepth_ .npy and truth.json.")
    p.add_argument("--out", type=out_folder, required=True, help="output root (created)")
    p.add_argument("--episodes", type=positive_int, default=10, help="number of episodes (default 10)")
    p.add_argument("--frames", type=positive_int, default=10, help="frames per episode (default 10)")
    p.add_argument("--size", type=_SIZE, default=150, help="square image size in pixels (default 150)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="random seed (default 0)")
    p.add_argument("--towns", type=_cvgl_towns, default=list(TOWN_STYLES),
                   help=f"comma-separated towns, assigned to episodes in turn (default {','.join(TOWN_STYLES)}; "
                        + "; ".join(f"{k}={v['style']}" for k, v in TOWN_STYLES.items()) + "). Held out, never "
                        "in the default: " + "; ".join(f"{k}={v['style']}" for k, v in HELDOUT_STYLES.items())
                        + " (its own ranges of layout, colour, light, camera height and sensor, drawn per episode "
                          "whether or not --randomise is given)")
    p.add_argument("--randomise", type=_share, nargs="?", const=1.0, default=0.0, metavar="SHARE",
                   help="domain randomisation of SHARE of the episodes (default 1 when given, 0 when not; which "
                        "ones is drawn per episode): scene layout, colours, markings, sky, sun, fog, the left "
                        "camera's height (1.2-2.0 m), the FoV (30-120 deg), the image aspect (1, 4:3, 16:9) and "
                        "each image's exposure, gamma, colour, noise, blur, vignetting and JPEG; depth and the "
                        "labels stay exact")
    p.add_argument("--supersample", type=_SUPERSAMPLE, default=2, help="anti-aliasing factor per axis (default 2)")
    p.add_argument("--workers", type=_WORKERS, default=1, help="parallel processes (default 1)")
    add_quiet(p)
    p = sub.add_parser("daimler", help="Tsinghua-Daimler / Cityscapes layout from rectified Daimler-like rigs",
                       description="Render frames in the Cityscapes layout (leftImg8bit/, rightImg8bit/, 16-bit "
                                   "disparity/, camera/ JSON) from rectified rigs with Daimler-like calibration "
                                   "(fx about 2260 px at 2048 px, baseline about 0.21 m, 1.2 m high, pitch about "
                                   "0.04 rad), one rig per city (town style).")
    p.add_argument("--out", type=out_folder, required=True, help="output root (created)")
    p.add_argument("--frames", type=positive_int, default=6, help="frames in all, cities in turn (default 6)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="random seed (default 0)")
    p.add_argument("--no-right", action="store_true", help="omit rightImg8bit (the ingest then warps the left)")
    p.add_argument("--width", type=_SIZE, default=2048, help="image width (default 2048)")
    p.add_argument("--height", type=_SIZE, default=1024, help="image height (default 1024)")
    p.add_argument("--split", default="test", help="split folder name (default test)")
    p.add_argument("--towns", type=_towns, default=list(TOWN_STYLES), help="comma-separated towns, one city each (default: all)")
    p.add_argument("--supersample", type=_SUPERSAMPLE, default=1,
                   help="anti-aliasing factor per axis (default 1)")
    add_quiet(p)
    _add_rig_parser(sub)
    return parser


def _value_or_range(text: str):
    """A number, or LO,HI (a range drawn per rig)."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or LO,HI, got {text!r}") from None
    if len(values) not in (1, 2) or (len(values) == 2 and values[0] > values[1]):
        raise argparse.ArgumentTypeError(f"expected a number or LO,HI with LO <= HI, got {text!r}")
    return values[0] if len(values) == 1 else tuple(values)


# CLI flag -> rig option (rig.COMMON), each set only when given
RIG_FLAGS = {"fov_deg": "fov-deg", "aspect": "aspect", "focal_ratio": "focal-ratio",
             "principal_offset": "principal-offset", "k1": "k1", "k2": "k2", "k1_right": "k1-right",
             "k2_right": "k2-right", "rotation_deg": "rotation-deg", "baseline": "baseline", "motion": "motion",
             "randomise": "randomise"}


def _add_rig_parser(sub) -> None:
    presets = "; ".join(f"{name}: {text}" for name, text in (
        ("general", "street, FoV 40-90 deg, each relative angle within +-8 deg, b 0.1-0.6 m"),
        ("parallel", "room dominated by its back wall, a board and boxes that move every frame, total relative "
                     "rotation 0-2 deg, b 0.05-0.3 m"),
        ("narrow", "parallel or general with FoV 20-35 deg"),
        ("distorted", "general or parallel with k1 -0.35-0.15, k2 -0.05-0.05 on both cameras"),
        ("moving", "a street rig that drives, 0.5-2 m and a 1-5 deg turn per frame")))
    p = sub.add_parser("rig", help="stereo rigs with many frames each (pair folders) and exact ground truth",
                       description="Render stereo rigs for testing rig calibration: OUT/rig_<n>/truth.json (K and D of "
                                   "both cameras, OpenCV's R and T, the relative rig, every frame's poses) and "
                                   "OUT/rig_<n>/frame_<k>/left.png, right.png, left_depth.npy, right_depth.npy; "
                                   "`pipeline calibrate --rig OUT/rig_<n>` reads a rig folder. Presets: " + presets
                                   + ". Each option below replaces the preset's value (a number) or range (LO,HI).")
    p.add_argument("--out", type=out_folder, required=True, help="output root (created)")
    p.add_argument("--preset", choices=list(rig.PRESETS), default="general", help="rig preset (default general)")
    p.add_argument("--rigs", type=positive_int, default=4, help="number of rigs (default 4)")
    p.add_argument("--frames", type=positive_int, default=8, help="frames per rig (default 8)")
    p.add_argument("--width", type=_SIZE, default=640, help="image width in pixels (default 640)")
    p.add_argument("--height", type=_SIZE, default=480, help="image height in pixels (default 480)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="random seed (default 0)")
    p.add_argument("--supersample", type=_SUPERSAMPLE, default=2, help="anti-aliasing factor per axis (default 2)")
    p.add_argument("--fov-deg", type=_value_or_range, help="horizontal FoV of the left camera's K, deg")
    p.add_argument("--aspect", type=_value_or_range, help="fy / fx of both cameras (default 1)")
    p.add_argument("--focal-ratio", type=_value_or_range, help="fx_right / fx_left (default 1)")
    p.add_argument("--principal-offset", type=non_negative_float,
                   help="max |px - centre| and |py - centre| of each camera, share of the width (default 0)")
    p.add_argument("--k1", type=_value_or_range, help="radial distortion k1 of both cameras (OpenCV's model)")
    p.add_argument("--k2", type=_value_or_range, help="radial distortion k2 of both cameras")
    p.add_argument("--k1-right", type=_value_or_range, help="the right camera's own k1 (default: the left's)")
    p.add_argument("--k2-right", type=_value_or_range, help="the right camera's own k2 (default: the left's)")
    p.add_argument("--rotation-deg", type=non_negative_float,
                   help="max |roll|, |pitch|, |yaw| of the right camera relative to the left, deg")
    p.add_argument("--baseline", type=_value_or_range, help="baseline |t| in metres, a value or LO,HI")
    p.add_argument("--motion", action=argparse.BooleanOptionalAction, default=None,
                   help="frames along a continuous path through a static scene (default: the preset's)")
    p.add_argument("--randomise", action="store_true", default=None,
                   help="randomised street style and each image's sensor rendition (appearance.draw)")
    p.add_argument("--workers", type=positive_int, default=1, help="parallel processes (default 1)")
    add_quiet(p)


def _one_rig(index: int, out: Path, preset: str, frames: int, width: int, height: int, seed: int, supersample: int,
             overrides: dict) -> str:
    return str(rig.write_rig(out, index, preset, frames, width, height, seed, supersample, overrides))


@contextlib.contextmanager
def _pool(workers: int, out: Path):
    """A spawned pool of render workers; where the pool ends early (an error, SIGTERM: Pool.terminate stops its
    workers mid-write) their temporary files under out go with it."""
    with mp.get_context("spawn").Pool(workers) as pool:
        pids = {p.pid for p in pool._pool}
        try:
            yield pool
        except BaseException:
            pool.terminate()
            pool.join()
            remove_temps(out, pids.__contains__, recursive=True)
            raise


def synth_rig(args: argparse.Namespace) -> int:
    """`pipeline synth rig`: every rig's options checked by drawing the first rig before anything is written."""
    overrides = {key: getattr(args, key) for key in RIG_FLAGS if getattr(args, key) is not None}
    if args.width < 8 or args.height < 8:
        return report_error("synth", "--width and --height must be >= 8")
    try:
        rig.sample_rig(np.random.default_rng([args.seed, 0, 0]), args.preset, args.width, overrides, args.height)
    except ValueError as err:
        return report_error("synth", err)
    job = partial(_one_rig, out=args.out, preset=args.preset, frames=args.frames, width=args.width,
                  height=args.height, seed=args.seed, supersample=args.supersample, overrides=overrides)
    try:
        with progress_bar(total=args.rigs * args.frames, desc="synth rig", unit="pair", enabled=not args.quiet) as bar:
            if args.workers > 1 and args.rigs > 1:
                with _pool(min(args.workers, args.rigs), args.out) as pool:
                    for _ in pool.imap(job, range(args.rigs)):
                        bar.update(args.frames)
            else:
                for i in range(args.rigs):
                    job(i)
                    bar.update(args.frames)
    except ValueError as err:   # a later rig's draw that the ranges cannot satisfy
        return report_error("synth", err)
    os.sync()   # the files were written unsynced (write_atomic durable=False): on disk once, here
    print(f"wrote {plural_count(args.rigs, 'rig')} x {plural_count(args.frames, 'frame')} ({args.preset}) to "
          f"{args.out}")
    return 0


def check_share(value) -> float:
    """A share of randomised episodes: a number in [0, 1] (not a bool); ValueError otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
        raise ValueError(f"expected a share in [0, 1], got {value!r}")
    return float(value)


def _share(text: str) -> float:
    try:
        return check_share(float(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a share in [0, 1], got {text!r}") from None


def randomised(share: float, seed: int, episode: int) -> bool:
    """Whether episode `episode` of a set with `share` randomised episodes is one (its own random draw)."""
    return share >= 1.0 or (share > 0.0 and np.random.default_rng([seed, episode, 17]).random() < share)


def _one(episode: int, out: Path, towns: list, frames: int, size: int, seed: int, supersample: int,
         randomise: float = 0.0) -> str:
    return str(cvgl.write_episode(out, towns[episode % len(towns)], episode, frames, size, seed, supersample,
                                  randomise=randomised(randomise, seed, episode)))


def synth_cvgl(out: Path, episodes: int, frames: int, size: int = 150, seed: int = 0, towns: list | None = None,
               supersample: int = 2, workers: int = 1, progress: bool = True,
               randomise: float = 0.0) -> list[str]:
    """Render `episodes` episodes (towns assigned in turn) into the CVGL episode layout under `out`.

    randomise: the share of episodes with domain randomisation (cvgl.write_episode; True = 1), each episode's
    own draw; a held-out town's episodes are drawn within its own ranges either way.
    """
    share = check_share(float(randomise))   # before anything is written
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    job = partial(_one, out=out, towns=list(towns or TOWN_STYLES), frames=frames, size=size, seed=seed,
                  supersample=supersample, randomise=share)
    folders = []
    with progress_bar(total=episodes * frames, desc="synth cvgl", unit="pair", enabled=progress) as bar:
        if workers > 1 and episodes > 1:
            with _pool(min(workers, episodes), out) as pool:
                for folder in pool.imap(job, range(episodes)):
                    folders.append(folder)
                    bar.update(frames)
        else:
            for e in range(episodes):
                folders.append(job(e))
                bar.update(frames)
    os.sync()   # the files were written unsynced (write_atomic durable=False): on disk once, here
    return folders


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        with out_lock(args.out, "synth"):   # one command at a time writes a folder
            return _synth(args)
    except LockError as err:
        return report_error("synth", err)


def _synth(args: argparse.Namespace) -> int:
    if args.dataset == "rig":
        return synth_rig(args)
    if args.dataset == "daimler":
        if args.frames < 1 or args.width < 8 or args.height < 8:
            print("pipeline synth: --frames must be >= 1 and the size >= 8", file=sys.stderr)
            return 2
        stems = []
        with progress_bar(total=args.frames, desc="synth daimler", unit="frame", enabled=not args.quiet) as bar:
            for i in range(args.frames):
                stems += daimler.write_daimler_frame(args.out, i, args.frames, args.seed, args.width, args.height,
                                                     args.split, args.no_right, args.towns, args.supersample)
                bar.update(1)
        os.sync()   # the files were written unsynced (write_atomic durable=False): on disk once, here
        print(f"wrote {plural_count(len(stems), 'frame')} "
              f"({'left only' if args.no_right else 'left and right'}) to {args.out}")
        return 0
    if args.episodes < 1 or args.frames < 1 or args.size < 8:
        print("pipeline synth: --episodes and --frames must be >= 1 and --size >= 8", file=sys.stderr)
        return 2
    folders = synth_cvgl(args.out, args.episodes, args.frames, args.size, args.seed, args.towns, args.supersample,
                         args.workers, progress=not args.quiet, randomise=args.randomise)
    print(f"wrote {plural_count(len(folders), 'episode')} x {plural_count(args.frames, 'frame')} to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
