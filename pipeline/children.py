"""Child processes that end with their parent, even when the parent is killed with SIGKILL.

A pool worker whose parent is gone has nobody to hand its result to, yet would go on reading and writing files.
`pool_initializer` makes a multiprocessing.Pool worker die with the process that started the pool: Linux's
parent-death signal (prctl PR_SET_PDEATHSIG, set through ctypes), or elsewhere a thread that polls
os.getppid(). This module imports only the standard library, so that a spawned worker reaches its initializer
before it imports anything heavy.
"""

from __future__ import annotations

import ctypes
import importlib
import os
import signal
import sys
import threading
import time

PR_SET_PDEATHSIG = 1      # <linux/prctl.h>
POLL_SECONDS = 0.5        # the fallback's check interval


def die_with_parent(parent_pid: int) -> None:
    """End this process when `parent_pid`, its parent, ends (SIGKILL from the kernel, or the polling fallback)."""
    if not _parent_death_signal(signal.SIGKILL):
        threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True, name="watch-parent").start()
    if os.getppid() != parent_pid:   # the parent died before the signal was set: nobody would send it
        os._exit(1)


def pool_initializer(parent_pid: int, setup: str = "") -> None:
    """A Pool initializer: die_with_parent(parent_pid), then call `setup` ("module:function", optional), which
    may import heavy modules (it runs after the parent-death signal is set)."""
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
