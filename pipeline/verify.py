"""`pipeline verify SHARDS`: check shards against their manifest.json.

For every split of the manifest: the index parquet's sha256 (field index_sha256) and its row count (field
samples); for every shard file: that it exists, its size (field bytes), its sha256 (field sha256), its sample
count (field samples) against the keys in the tar and the rows the index gives it, and that its first sample is
one of those rows (a shard of another split copied over it). Prints a summary per split; exit 0 when everything
agrees, 2 with the list of mismatches, each naming the file and the manifest field.

pipeline train, eval and review run a cheaper check of the shards they are about to read before they start
(check_shards): each file exists, has the manifest's size, its first sample belongs to it by the index, and the
manifest's sample counts agree with the index; the index files' sha256 are checked too (they are small). That
catches a missing, truncated or extended shard, a shard of another split or dataset copied over one (even of the
same size) and a manifest whose counts were edited, without reading the shards. What it cannot see is a change
inside a shard that keeps its size (a flipped byte): their --verify flag adds the full sha256 of every shard
they read, as this command does. A sample that is damaged inside an intact-looking shard is skipped and counted
when it is read (docs/training-and-eval.md).
"""

from __future__ import annotations

import re
import sys
import tarfile
from dataclasses import dataclass
from pathlib import Path

from pipeline import remote
from pipeline.cli import command_parser, report_error
from pipeline.loader import ShardError, ShardSet, resolve_shards
from pipeline.progress import plural_count

_KEY = re.compile(r"^((?:.*/|)[^.]+)[.]([^/]*)$")   # webdataset's key.member split of a member name


@dataclass
class Mismatch:
    """One disagreement between a file and its manifest entry."""
    file: Path
    field: str
    expected: object
    found: object

    def __str__(self) -> str:
        return f"{self.file}: field '{self.field}': the manifest says {self.expected}, found {self.found}"


def member_key(name: str) -> str:
    match = _KEY.match(name)
    return match.group(1) if match else name


def first_key(path) -> str | None:
    """The key of a tar's first member (its first 512 bytes only: a Range request over HTTP); None when there is
    no readable header."""
    block = remote.head_bytes(path, tarfile.BLOCKSIZE)
    try:
        return member_key(tarfile.TarInfo.frombuf(block, tarfile.ENCODING, "surrogateescape").name)
    except tarfile.HeaderError:
        return None


def tar_keys(path) -> int | str:
    """How many distinct sample keys the tar holds (streamed), or why it cannot be read to the end."""
    try:
        with remote.open_stream(path) as stream, tarfile.open(fileobj=stream, mode="r|") as tar:
            return len({member_key(m.name) for m in tar if m.isfile()})
    except (tarfile.TarError, OSError, EOFError) as err:
        return f"an unreadable tar ({err})"


def index_rows(shards: ShardSet, split: str, problems: list) -> dict | None:
    """{shard file name: set of keys} by the split's index; None (a mismatch recorded) when it is unusable."""
    info, path = shards.manifest["splits"][split], shards.index_path(split)
    if remote.size(path) is None:
        problems.append(Mismatch(path, f"splits.{split}.index", "a parquet file", "none"))
        return None
    expected = info.get("index_sha256")
    found = remote.sha256(path) if expected else None
    if found != expected:
        problems.append(Mismatch(path, f"splits.{split}.index_sha256", expected[:16] + "...", found[:16] + "..."))
        return None
    try:
        rows = shards.index(split, ["key", "shard"])
    except ShardError as err:
        problems.append(Mismatch(path, f"splits.{split}.index", "a readable index", str(err)))
        return None
    if len(rows) != info.get("samples"):
        problems.append(Mismatch(path, f"splits.{split}.samples", info.get("samples"), f"{len(rows)} index rows"))
    by_shard: dict = {}
    for key, shard in zip(rows.key, rows.shard):
        by_shard.setdefault(shard, set()).add(key)
    return by_shard


def check_shard(path, entry: dict, keys: set | None, split: str, full: bool) -> list[Mismatch]:
    """One shard (a Path or a URL) against its manifest entry ({path, samples, bytes, sha256}) and its index rows
    `keys`."""
    where = f"splits.{split}.shards[{entry['path']}]"
    size = remote.size(path)
    if size is None:
        exists = remote.is_url(path) or Path(path).exists()
        return [Mismatch(path, f"{where}.path", "a shard file", "not a file" if exists else "none")]
    problems = []
    if size != entry["bytes"]:
        problems.append(Mismatch(path, f"{where}.bytes", entry["bytes"], size))
    if keys is not None:
        if len(keys) != entry["samples"]:
            problems.append(Mismatch(path, f"{where}.samples", entry["samples"], f"{len(keys)} index rows"))
        first = first_key(path)
        if first not in keys:
            problems.append(Mismatch(path, f"{where} (first sample)", f"a sample of this {split} shard",
                                     f"{first!r}, which the index does not place here" if first else "no tar header"))
    if full:
        found = tar_keys(path)
        if found != entry["samples"]:
            problems.append(Mismatch(path, f"{where}.samples", entry["samples"],
                                     f"{found} samples in the tar" if isinstance(found, int) else found))
        digest = remote.sha256(path)
        if digest != entry.get("sha256"):
            problems.append(Mismatch(path, f"{where}.sha256", str(entry.get("sha256"))[:16] + "...",
                                     digest[:16] + "..."))
    return problems


def check_split(shards: ShardSet, split: str, full: bool, only: set | None = None) -> list[Mismatch]:
    """Every shard of a split that `shards` selected (or only the files named in `only`)."""
    problems: list = []
    by_shard = index_rows(shards, split, problems)
    selected = {_same(u) for u, _ in shards.splits.get(split, [])}
    entries = shards.manifest["splits"][split]["shards"]
    if only is None and len(selected) == len(entries):   # the whole split: its total is the sum of its shards
        total = sum(e["samples"] for e in entries)
        if total != shards.manifest["splits"][split].get("samples"):
            problems.append(Mismatch(shards.manifest_path, f"splits.{split}.samples",
                                     shards.manifest["splits"][split].get("samples"), f"{total} over its shards"))
    for entry in entries:
        path = shards.file(entry["path"])
        if _same(path) not in selected or (only is not None and _same(path) not in only):
            continue
        keys = None if by_shard is None else by_shard.get(Path(entry["path"]).name, set())
        problems += check_shard(path, entry, keys, split, full)
    return problems


def _same(location):
    """One form of a shard's location for comparisons: its resolved Path, or its URL."""
    return location if remote.is_url(location) else Path(location).resolve()


def check_shards(shards: ShardSet, splits, full: bool = False, only=None) -> None:
    """The check at the start of train / eval / review: ShardError listing every mismatch of the shards of
    `splits` they read (only: those files). full: the sha256 and the tar's sample count too (--verify)."""
    only = None if only is None else {_same(u) for u in only}
    problems = [m for split in splits for m in check_split(shards, split, full, only)]
    if problems:
        listed = "\n  ".join(str(m) for m in problems[:20]) + ("\n  ..." if len(problems) > 20 else "")
        raise ShardError(f"{shards.manifest_path}: {len(problems)} shard file(s) or field(s) do not match the "
                         f"manifest (pipeline verify {shards.manifest_path} checks them all):\n  {listed}")


def build_parser():
    parser = command_parser("verify", __doc__)
    parser.add_argument("shards", help="SHARDS folder or its manifest.json, or their URL (http(s)://, file://, s3://, gs://)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        shards = resolve_shards(args.shards)
    except ShardError as err:
        return report_error("verify", err)
    problems = []
    for split in shards.manifest["splits"]:
        if split not in shards.splits:
            continue
        found = check_split(shards, split, full=True)
        problems += found
        urls, total = shards.urls(split)
        size = sum(e["bytes"] for e in shards.manifest["splits"][split]["shards"])
        print(f"{split}: {plural_count(len(urls), 'shard')}, {plural_count(total, 'sample')}, {size} bytes: "
              + (f"{len(found)} mismatch(es)" if found else "ok"))
    if problems:
        return report_error("verify", f"{shards.manifest_path}: {len(problems)} mismatch(es):\n  "
                            + "\n  ".join(str(m) for m in problems))
    print(f"{shards.manifest_path}: every shard and index matches it")
    return 0


if __name__ == "__main__":
    sys.exit(main())
