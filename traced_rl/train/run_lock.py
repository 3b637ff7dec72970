"""One training process per run dir.

Two processes training one run dir (two queues reaching the same run, a job started by hand
beside its requeued copy, ``resume=auto`` typed twice) would overwrite each other's
``checkpoint.pt`` and interleave their metric rows: a run that looks whole and is not. So a
recipe holds ``<run dir>/run.lock`` from its start to its exit::

    with hold_run_dir(run_dir):      # RunDirInUse if another process holds it
        ...train...

The lock is the kernel's (``fcntl.flock``): it goes with the process, so a run that is killed
(SIGKILL, a node that dies) leaves no stale lock behind, only a file that the next start
takes over. The file says who holds it (pid, host, start time, command), for the error. It
is removed on release, so a start leaves the run dir as it found it. Where ``fcntl`` is
missing (Windows), or the run dir's file system has no locks, nothing is locked (with a
warning for the latter). Over NFS, Linux maps ``flock`` to NFS locks.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path

try:
    import fcntl
except ImportError:  # Windows: no locking
    fcntl = None  # type: ignore[assignment]

log = logging.getLogger("traced_rl")

__all__ = ["LOCK_NAME", "EXIT_IN_USE", "RunDirInUse", "hold_run_dir", "run_dir_holder"]

#: the lock file in a run dir
LOCK_NAME = "run.lock"
#: a recipe's exit status when its run dir is in use (``EX_TEMPFAIL``: try again later)
EXIT_IN_USE = 75


class RunDirInUse(RuntimeError):
    """Another process trains in this run dir.

    Attributes:
        run_dir: the run dir.
        holder: what the holder wrote: ``pid``, ``host``, ``since`` (UTC), ``command``
            (empty if it could not be read).
    """

    def __init__(self, run_dir: Path, holder: dict) -> None:
        self.run_dir, self.holder = run_dir, holder
        who = (f"pid {holder.get('pid', '?')} on {holder.get('host', '?')} since {holder.get('since', '?')}"
               + (f" ({holder['command']})" if holder.get("command") else "")) if holder else "another process"
        stop = f"; to stop it: kill -TERM {holder['pid']} (it checkpoints and exits)" \
            if holder.get("pid") and holder.get("host") == socket.gethostname() else ""
        super().__init__(f"run dir {run_dir} is in use: {who} trains in it. Two runs in one dir would overwrite "
                         f"each other's checkpoint and metrics; wait for it to end{stop}")


def _read(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


class _NoLocks(Exception):
    """The file system of the run dir has no ``flock`` (some FUSE and old NFS mounts)."""


def _try_lock(fd: int) -> bool:
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    except OSError as err:
        if err.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
            raise _NoLocks(str(err)) from err
        raise
    return True


def run_dir_holder(run_dir: str | Path) -> dict | None:
    """Who holds ``run_dir`` now (see :class:`RunDirInUse`), or ``None`` if no process does.
    Takes and drops the lock to find out; changes nothing."""
    path = Path(run_dir) / LOCK_NAME
    if fcntl is None or not path.is_file():
        return None
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:  # released meanwhile
        return None
    try:
        if _try_lock(fd):
            fcntl.flock(fd, fcntl.LOCK_UN)
            return None
        return _read(path)
    except _NoLocks:
        return None
    finally:
        os.close(fd)


@contextlib.contextmanager
def hold_run_dir(run_dir: str | Path) -> Iterator[None]:
    """Hold ``run_dir``'s lock for the body (the dir must exist); raises :class:`RunDirInUse`
    at once, changing nothing, if another process (or another holder in this one) has it."""
    run_dir = Path(run_dir)
    if fcntl is None:
        yield
        return
    path = run_dir / LOCK_NAME
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            locked = _try_lock(fd)
        except _NoLocks as err:
            os.close(fd)
            path.unlink(missing_ok=True)
            log.warning("%s: no file locks on this file system (%s); nothing stops a second run in this dir",
                        run_dir, err)
            yield
            return
        if not locked:
            os.close(fd)
            raise RunDirInUse(run_dir, _read(path))
        try:  # a holder that released meanwhile removed the file we locked: lock the new one
            if os.stat(path).st_ino == os.fstat(fd).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)
    try:
        info = {"pid": os.getpid(), "host": socket.gethostname(),
                "since": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()), "command": " ".join(sys.argv)}
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps(info).encode())
        yield
    finally:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()  # before the unlock: a start that waits on this inode then sees it gone and retries
        os.close(fd)
