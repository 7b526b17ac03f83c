"""Progress that suits the stream: a tqdm bar on a terminal, plain lines in a log.

A log file or a CI console is not a terminal: carriage-return redraws there pile up into megabytes of
half-lines. So when the stream is not a terminal, a stage writes one line when it ends ("ingest cvgl:
1500 pairs, 3.2 s") and, for stages longer than HEARTBEAT_S, one line per HEARTBEAT_S while it runs.
`enabled=False` (the commands' --quiet) writes nothing either way.

    with progress_bar(total=n, desc="ingest cvgl", unit="pair", enabled=not quiet) as bar:
        bar.update(k)
        bar.set_postfix_str("80 samples/s")
"""

from __future__ import annotations

import sys
import time

from tqdm import tqdm

HEARTBEAT_S = 60.0   # a stage in a log says where it is at least this often


def is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):   # no isatty, or a closed file
        return False


def plural(unit: str, n: int) -> str:
    if n == 1:
        return unit
    if unit in ("epoch",):   # a hard "ch"
        return unit + "s"
    return unit + ("es" if unit.endswith(("s", "x", "ch", "sh")) else "s")


def plural_count(n: int, unit: str) -> str:
    """"1 sample", "2 samples": n and its unit in the right number."""
    return f"{n} {plural(unit, n)}"


class LineProgress:
    """The part of tqdm's interface the commands use, written as whole lines (no '\\r'); stream None: silent."""

    def __init__(self, total: int | None, desc: str, unit: str, stream, heartbeat: float = HEARTBEAT_S,
                 final: bool = True):
        self.total, self.desc, self.unit, self.stream, self.heartbeat = total, desc, unit, stream, heartbeat
        self.n, self.postfix, self.closed, self.final = 0, "", False, final
        self.start = self.last = time.perf_counter()

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.perf_counter()
        if now - self.last >= self.heartbeat:
            self.last = now
            self._write(running=True)

    def set_postfix_str(self, text: str) -> None:
        self.postfix = text

    def close(self, stopped: bool = False) -> None:
        if not self.closed:
            self.closed = True
            if self.final or stopped:
                self._write(stopped=stopped)

    def _write(self, running: bool = False, stopped: bool = False) -> None:
        if self.stream is None:
            return
        partial = (running or stopped) and self.total
        count = f"{self.n}/{self.total} {plural(self.unit, self.total)}" if partial else \
            f"{self.n} {plural(self.unit, self.n)}"
        parts = [f"{'stopped at ' if stopped else ''}{count}", f"{time.perf_counter() - self.start:.1f} s"]
        self.stream.write(f"{self.desc}: {', '.join(parts + ([self.postfix] if self.postfix else []))}\n")
        self.stream.flush()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(stopped=exc_type is not None)


def progress_bar(total: int | None, desc: str, unit: str, enabled: bool = True, stream=None, final: bool = True):
    """A progress bar on `stream` (default stderr): tqdm on a terminal, LineProgress otherwise (final False: no
    closing line, where the caller writes its own, e.g. an epoch's with its losses)."""
    stream = sys.stderr if stream is None else stream
    if not enabled:
        return LineProgress(total, desc, unit, None)
    if is_terminal(stream):
        return tqdm(total=total, desc=desc, unit=unit, file=stream)
    return LineProgress(total, desc, unit, stream, final=final)
