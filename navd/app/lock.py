"""One navd per state directory and per log directory: an exclusive ``flock`` on ``navd.lock``.

Two daemons on the same directories harm each other: the second one's start-up repair
(``navd.log.recover``) took the first one's open log for a crashed one and rewrote it (the
first's 20 s log then ended at 5 s and read complete), and both save the same learned
parameters. ``navd run`` takes ``lock_dirs`` before anything else; a directory already held
is an ``InstanceError`` (exit 75, EX_TEMPFAIL) naming the holder's pid, which the holder wrote
into the lock file.

``flock`` is released by the kernel when its holder exits, however it exits (kill -9
included), so a lock file left behind never blocks a later start; only a live holder does.
A directory where no lock file can be made (read-only, no permission) gets a warning and no
lock: navd navigates without saving there, as before.
"""

from __future__ import annotations

import fcntl
import logging
import os
import stat
from pathlib import Path

from navd.errors import InstanceError
from navd.textsafe import printable

log = logging.getLogger("navd.lock")

LOCK_FILE = "navd.lock"
#: the most of a lock file read for the holder's pid
_PID_BYTES = 64


class DirLocks:
    """The locks ``lock_dirs`` took: released by ``release`` (or at the process's exit)."""

    def __init__(self) -> None:
        self.fds: dict[Path, int] = {}

    def release(self) -> None:
        for fd in self.fds.values():
            try:
                os.close(fd)  # the flock goes with the last descriptor of the open file
            except OSError:
                pass
        self.fds.clear()

    def __enter__(self) -> "DirLocks":
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _holder(fd: int) -> str:
    """The pid the holder wrote in the lock file, as text fit for a message."""
    try:
        text = os.pread(fd, _PID_BYTES, 0).decode("ascii", "replace").strip()
    except OSError:
        text = ""
    return f"pid {text}" if text.isdigit() else "pid unknown" if not text else f"lock file says {printable(text, 40)}"


def _lock_one(d: Path, what: str) -> int | None:
    """An fd holding ``d/navd.lock`` exclusively, or None (no lock possible there: warned)."""
    p = d / LOCK_FILE
    try:
        d.mkdir(parents=True, exist_ok=True)
        # O_NOFOLLOW: a symlink planted at the name must not make navd lock (and write its pid
        # into) another file; O_NONBLOCK: a FIFO there must not block the open
        fd = os.open(p, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, 0o644)
    except OSError as exc:
        log.warning("%s: cannot make the lock file (%s); a second navd on this %s would not be detected",
                    p, exc.strerror or exc, what)
        return None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise InstanceError(f"{p}: not a regular file; remove it (navd locks the {what} with it)")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise InstanceError(f"{d}: {what} in use by another navd ({_holder(fd)}, lock {p}); stop it, or give "
                                f"this one its own {'--state-dir' if what == 'state directory' else '--log-dir'}") \
                from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    except InstanceError:
        os.close(fd)
        raise
    except OSError as exc:
        os.close(fd)
        log.warning("%s: cannot lock (%s); a second navd on this %s would not be detected",
                    p, exc.strerror or exc, what)
        return None
    return fd


def lock_dirs(dirs: dict[str, str | os.PathLike]) -> DirLocks:
    """Lock each directory of ``dirs`` ({what: path}, e.g. {"state directory": ...}); one
    lock for a directory given twice. Raises InstanceError (and holds nothing) when another
    process holds one of them."""
    locks = DirLocks()
    try:
        for what, d in dirs.items():
            d = Path(d).expanduser().resolve()
            if d in locks.fds:
                continue
            fd = _lock_one(d, what)
            if fd is not None:
                locks.fds[d] = fd
    except BaseException:
        locks.release()
        raise
    return locks


__all__ = ["LOCK_FILE", "DirLocks", "lock_dirs"]
