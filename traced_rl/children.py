"""What every child process of a run does first: leave the stop signals to its parent and
die with it.

A job scheduler (SLURM at a time limit or ``scancel``, ``timeout``, a terminal's Ctrl-C)
signals the whole process group. The recipes' main process then finishes its cycle,
writes its checkpoint and stops its children itself, which needs them alive meanwhile:
so children ignore SIGINT and SIGTERM. And when the main process dies for any reason,
``kill -9`` included, its children must not linger (the transition-model worker holds
~400 MB): on Linux the kernel kills them (``prctl(PR_SET_PDEATHSIG, SIGKILL)``); elsewhere
a watcher thread exits the child within a second of its parent's death.

This module imports nothing from ``traced_rl``, so any worker module can use it.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time

__all__ = ["child_process_setup"]

_PR_SET_PDEATHSIG = 1


def child_process_setup(parent_pid: int) -> None:
    """Call first thing in a child process started by ``parent_pid``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    armed = False
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            armed = libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
        except (OSError, AttributeError):
            armed = False
    if os.getppid() != parent_pid:  # the parent died before we could ask to follow it
        os._exit(0)
    if not armed:
        threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True, name="parent-watch").start()


def _watch_parent(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(0.5)
    os._exit(0)
