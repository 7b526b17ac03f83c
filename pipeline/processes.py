"""Child processes die with the command that started them.

Three pieces, all used by the streaming loader (pipeline/loader.py) and the commands that run it:
- `die_with_parent()`: the kernel sends this process SIGKILL when its parent dies (Linux prctl
  PR_SET_PDEATHSIG), even when the parent was killed with SIGKILL and could clean nothing up.
- The DataLoader's workers start from a multiprocessing fork server. The fork server runs
  die_with_parent() as it starts (its preload, pipeline/_forkserver.py), each worker runs it in its
  worker_init_fn: killing the command kills the fork server, which kills the workers. (A fork server
  stays up for as long as any of its children holds its pipe, so without this a worker and the fork
  server kept each other alive, orphaned, after the command had gone.)
- `exit_on_sigterm(command)`: SIGTERM becomes SystemExit in the command's main thread, so the
  `finally` blocks run and the loaders join their workers before the process exits.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

PR_SET_PDEATHSIG = 1   # linux/prctl.h


def die_with_parent() -> bool:
    """Ask the kernel for SIGKILL when the parent dies; exit at once if it died already. False where the
    platform has no prctl (not Linux): there the loader's own watchdog (a few seconds) is all there is."""
    if not sys.platform.startswith("linux"):
        return False
    parent = os.getppid()
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
            return False
    except (OSError, AttributeError):
        return False
    if os.getppid() != parent:   # the parent went between fork and prctl: nobody would send the signal
        os._exit(1)
    return True


def exit_on_sigterm(command: str) -> None:
    """SIGTERM -> SystemExit(143) in the main thread (after one line on stderr), so cleanup runs. A no-op off the
    main thread, where Python cannot install signal handlers."""
    def handler(signum, frame):
        sys.stderr.write(f"pipeline {command}: stopped by SIGTERM\n")
        raise SystemExit(128 + signum)
    try:
        signal.signal(signal.SIGTERM, handler)
    except ValueError:   # not the main thread (e.g. a command called from a thread of a test)
        pass
