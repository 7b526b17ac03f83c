"""`pipeline synth {cvgl}`: render a deterministic synthetic dataset in a raw dataset layout."""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
from functools import partial
from pathlib import Path

from tqdm import tqdm

from pipeline.synth import cvgl
from pipeline.synth.scene import TOWN_STYLES


def _towns(text: str) -> list[str]:
    towns = [t for t in text.split(",") if t]
    unknown = [t for t in towns if t not in TOWN_STYLES]
    if unknown or not towns:
        raise argparse.ArgumentTypeError(f"unknown town(s) {unknown}; choose from {', '.join(TOWN_STYLES)}")
    return towns


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pipeline synth", description=__doc__)
    sub = parser.add_subparsers(dest="dataset", required=True)
    p = sub.add_parser("cvgl", help="CVGL (CARLA) episode layout with ground-truth depth for both cameras",
                       description="Render episodes in the CVGL episode layout: params.txt in CARLA's convention, "
                                   "LeftRGB_/RightRGB_ PNGs, LeftDepth_/RightDepth_ .npy and truth.json.")
    p.add_argument("--out", type=Path, required=True, help="output root (created)")
    p.add_argument("--episodes", type=int, default=10, help="number of episodes (default 10)")
    p.add_argument("--frames", type=int, default=10, help="frames per episode (default 10)")
    p.add_argument("--size", type=int, default=150, help="square image size in pixels (default 150)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--towns", type=_towns, default=list(TOWN_STYLES),
                   help=f"comma-separated towns, assigned to episodes in turn (default {','.join(TOWN_STYLES)}; "
                        + "; ".join(f"{k}={v['style']}" for k, v in TOWN_STYLES.items()) + ")")
    p.add_argument("--supersample", type=int, default=2, help="anti-aliasing factor per axis (default 2)")
    p.add_argument("--workers", type=int, default=1, help="parallel processes (default 1)")
    return parser


def _one(episode: int, args) -> str:
    town = args.towns[episode % len(args.towns)]
    return str(cvgl.write_episode(args.out, town, episode, args.frames, args.size, args.seed, args.supersample))


def synth_cvgl(args) -> list[str]:
    args.out.mkdir(parents=True, exist_ok=True)
    job = partial(_one, args=args)
    episodes = range(args.episodes)
    with tqdm(total=args.episodes * args.frames, unit="pair", desc="synth cvgl") as bar:
        if args.workers > 1:
            with mp.get_context("spawn").Pool(args.workers) as pool:
                folders = []
                for folder in pool.imap(job, episodes):
                    folders.append(folder)
                    bar.update(args.frames)
        else:
            folders = []
            for e in episodes:
                folders.append(job(e))
                bar.update(args.frames)
    return folders


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.episodes < 1 or args.frames < 1 or args.size < 8:
        print("pipeline synth: --episodes and --frames must be >= 1 and --size >= 8", file=sys.stderr)
        return 2
    folders = synth_cvgl(args)
    print(f"wrote {len(folders)} episodes x {args.frames} frames to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
