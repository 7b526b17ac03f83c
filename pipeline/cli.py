"""stereocal command line: `pipeline <command> ...`; `pipeline <command> --help` for each."""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
from pathlib import Path

from model.config import value_error
from pipeline import __version__
from pipeline.processes import exit_on_sigterm

# command -> (module with main(argv), one-line help)
COMMANDS = {
    "synth": ("pipeline.synth.cli", "render a synthetic dataset in a raw layout (cvgl, daimler, rig)"),
    "convert": ("pipeline.convert", "write real stereo data with published calibration in a raw layout (middlebury)"),
    "ingest": ("pipeline.ingest", "convert a raw dataset (cvgl, daimler) into webdataset shards + parquet index + manifest"),
    "train": ("pipeline.train", "train a calibration network by streaming shards (torchrun for DDP)"),
    "verify": ("pipeline.verify", "check shards against their manifest: sizes, sha256, sample counts"),
    "eval": ("pipeline.evaluate", "predict a split to predictions.parquet, then score it (per-parameter tables)"),
    "experiment": ("pipeline.experiment", "train and evaluate the paper's methods and ablation over seeds"),
    "review": ("pipeline.review", "log predictions and reprojected point clouds to rerun (.rrd) and MCAP"),
    "calibrate": ("pipeline.calibrate", "calibrate your own stereo pair(s): network prior + two-view geometry"),
    "demo": ("pipeline.demo", "run the whole path on a small synthetic set"),
}


def command_parser(command: str, doc: str | None, quiet: bool = True) -> argparse.ArgumentParser:
    """The parser of `pipeline <command>`, its module's docstring as the help, laid out as written, with --quiet
    unless the command has subcommands (add_quiet on each)."""
    parser = argparse.ArgumentParser(prog=f"pipeline {command}", description=doc,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    return add_quiet(parser) if quiet else parser


def add_quiet(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """--quiet: no progress bar (long work shows one on a terminal and plain lines in a log)."""
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def report_error(command: str, err: object) -> int:
    """A command's error as one write to stderr (DDP ranks share the stream); returns the exit status 2."""
    sys.stderr.write(f"pipeline {command}: error: {err}\n")
    sys.stderr.flush()
    return 2


def number_type(default: int | float, interval: str):
    """An argparse type: an integer (int default) or a number (float default) in `interval` ("[1, inf)"), checked
    as a config key is (model/config.py's value_error); argparse's error names the option."""
    kind = int if isinstance(default, int) else float

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            value = text
        reason = value_error(value, default, interval)
        if reason:
            raise argparse.ArgumentTypeError(f"{reason}, got {text!r}")
        return value
    parse.__name__ = "an integer" if kind is int else "a number"   # argparse names the type in some messages
    return parse


def setting_type(defaults: dict, limits: dict, key: str):
    """The argparse type of the option that sets config key `key`: its default's kind within its LIMITS."""
    return number_type(defaults[key], limits[key])


def out_folder(text: str) -> Path:
    """The argparse type of --out: a folder, or a path where one can be made (no part of it an existing file,
    which makes the command fail after its work, or a traceback)."""
    path = Path(text)
    for part in (path, *path.parents):
        if part.exists():
            if not part.is_dir():
                raise argparse.ArgumentTypeError(f"{part} exists and is not a folder" + (
                    f" (--out {path} would lie under it)" if part != path else ""))
            break
    return path


positive_int = number_type(1, "[1, inf)")
non_negative_int = number_type(0, "[0, inf)")
positive_float = number_type(1.0, "(0, inf)")
non_negative_float = number_type(0.0, "[0, inf)")


def usage() -> str:
    lines = ["usage: pipeline [--version] <command> [options]", "", "commands:"]
    lines += [f"  {name:<10} {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "Run `pipeline <command> --help` for the options of a command; `python -m pipeline` is the same."]
    return "\n".join(lines)


def dispatch(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(usage(), file=sys.stdout if argv else sys.stderr)   # no command: an error, so usage goes to stderr
        return 0 if argv else 2
    if argv[0] == "--version":
        print(f"stereocal {__version__}")
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"pipeline: unknown command {name!r}\n\n{usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    # every command: SIGTERM unwinds as Ctrl-C does (loaders join their workers, partial files and locks go)
    exit_on_sigterm(name)
    return int(module.main(rest) or 0)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        try:
            return dispatch(argv)
        finally:   # flush here, inside the try: a pipe closed early (`| head`) raises now, not at exit
            sys.stdout.flush()
    except KeyboardInterrupt:   # Ctrl-C: the finally blocks ran (workers joined, temporary files left unrenamed)
        name = argv[0] if argv and argv[0] in COMMANDS else ""
        print(f"pipeline{' ' + name if name else ''}: stopped by Ctrl-C (SIGINT)", file=sys.stderr)
        return 128 + signal.SIGINT
    except BrokenPipeError:
        # the reader went away: no traceback; stdout to devnull so Python's own flush at exit cannot fail again
        # (https://docs.python.org/3/library/signal.html#note-on-sigpipe)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":
    sys.exit(main())
