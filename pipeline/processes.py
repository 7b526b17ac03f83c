"""Child processes die with the command that started them.

The ingest's pool workers (pipeline/ingest.py, `pool_initializer`) and the streaming loader's workers
(pipeline/loader.py) use it. This module imports only the standard library, so that a spawned worker reaches
its initializer before it imports anything heavy. The pieces:
- `die_with_parent()`: the kernel sends this process SIGKILL when its parent dies (Linux prctl
  PR_SET_PDEATHSIG), even when the parent was killed with SIGKILL and could clean nothing up.
- The DataLoader's workers start from a multiprocessing fork server. The fork server runs
  die_with_parent() as it starts (its preload, pipeline/_forkserver.py), each worker runs it in its
  worker_init_fn: killing the command kills the fork server, which kills the workers. (A fork server
  stays up for as long as any of its children holds its pipe, so without this a worker and the fork
  server kept each other alive, orphaned, after the command had gone.)
- `exit_on_sigterm(command)` (pipeline/cli.py installs it for every command): SIGTERM becomes SystemExit in
  the command's main thread, so the `finally` blocks run and the loaders join their workers before the
  process exits.
"""

from __future__ import annotations

import ctypes
import importlib
import os
import signal
import sys
import threading
import time

PR_SET_PDEATHSIG = 1   # linux/prctl.h
POLL_SECONDS = 0.5     # where there is no prctl: how often a thread checks that the parent is still there


def die_with_parent(parent_pid: int | None = None) -> bool:
    """Ask the kernel for SIGKILL when the parent (`parent_pid`, default the current one) dies; exit at once if
    it died already. Where the platform has no prctl (not Linux) a daemon thread polls os.getppid() instead and
    this returns False."""
    parent = os.getppid() if parent_pid is None else parent_pid
    armed = _parent_death_signal(signal.SIGKILL)
    if not armed:
        threading.Thread(target=_watch_parent, args=(parent,), daemon=True, name="watch-parent").start()
    if os.getppid() != parent:   # the parent went before the signal was set: nobody would send it
        os._exit(1)
    return armed


def pool_initializer(parent_pid: int, setup: str = "") -> None:
    """A multiprocessing.Pool initializer: die_with_parent(parent_pid), then call `setup` ("module:function",
    optional), which may import heavy modules (it runs after the parent-death signal is set)."""
    die_with_parent(parent_pid)
    if setup:
        module, name = setup.split(":")
        getattr(importlib.import_module(module), name)()


def _parent_death_signal(sig: int) -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _watch_parent(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(POLL_SECONDS)
    os._exit(1)


def exit_on_sigterm(command: str) -> None:
    """SIGTERM -> SystemExit(143) in the main thread (after one line on stderr), so cleanup runs. A no-op off the
    main thread, where Python cannot install signal handlers. Only in this process: a forked child (a pool's
    worker) gets SIGTERM's default back, since Pool.terminate() stops its workers with SIGTERM, and a worker that
    raised SystemExit in the middle of reading the task queue left its lock taken and its sibling waiting for ever
    (a hang seen in rig mode's forked pool)."""
    owner = os.getpid()

    def handler(signum, frame):
        if os.getpid() != owner:   # forked before the reset below took effect: die as by default
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            return
        sys.stderr.write(f"pipeline {command}: stopped by SIGTERM\n")
        raise SystemExit(128 + signum)
    try:
        signal.signal(signal.SIGTERM, handler)
    except ValueError:   # not the main thread (e.g. a command called from a thread of a test)
        return
    global _RESET_REGISTERED
    if not _RESET_REGISTERED:   # once per process: fork handlers cannot be removed
        os.register_at_fork(after_in_child=_default_sigterm_if_ours)
        _RESET_REGISTERED = True


_RESET_REGISTERED = False


def _default_sigterm_if_ours() -> None:
    """In a forked child: SIGTERM's default action where the handler is exit_on_sigterm's (another is kept)."""
    current = signal.getsignal(signal.SIGTERM)
    if getattr(current, "__qualname__", "").startswith("exit_on_sigterm."):
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
