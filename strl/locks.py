"""One owner per folder: the lock a command holds on the folder it writes (issue 29).

A training run folder, a reproduction grid folder and an export folder each belong to one
command at a time: two `strl-train --out D` started together would otherwise both train and the
folder would end with one run's checkpoint and the other's nothing. `folder_lock(D)` takes an
exclusive `fcntl.flock` on `D/.strl.lock`, non-blocking: a second command is refused in one line
naming the holder's process id.

Why `fcntl.flock` and not the `filelock` package: on POSIX `filelock` is this same flock call
under a wrapper, and the standard library needs no dependency. The kernel drops a flock when its
process ends in any way (exit, exception, Ctrl-C, `kill -9`), so a lock is never held by a dead
process. What a dead holder does leave is its process id in the file (a clean release empties
it); the next owner finds it, says in one line on stderr that it recovered the stale lock, and
goes on. The file itself stays (unlinking a lock file races with a third process opening it).
Locks are advisory and POSIX-only (this project's launchers, torchrun and prctl, are Linux's).

The lock is re-entrant per thread: `strl-train` holds its run folder and calls `strl.train.train()`,
which takes the same lock so that a library caller is covered too; the thread that holds a folder
enters it again without a second flock (which the kernel would refuse: two open files of one
process conflict). Another thread, or another process, is refused.
"""

from __future__ import annotations

import fcntl
import os
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from strl.errors import StrlError

__all__ = ["LOCK_NAME", "HELD_ENV", "FolderBusy", "folder_lock"]

LOCK_NAME = ".strl.lock"
# the folders a launcher holds for its child processes (torchrun ranks), os.pathsep-separated resolved paths
HELD_ENV = "STRL_HELD_LOCKS"
# resolved folder -> (process, thread) holding its lock here (the process: a forked child inherits the dict)
_OWNED: dict[str, tuple[int, int]] = {}


class FolderBusy(StrlError):
    """The folder is owned by another running strl command."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def _held_by_launcher(folder: Path) -> bool:
    return str(folder.resolve()) in os.environ.get(HELD_ENV, "").split(os.pathsep)


@contextmanager
def folder_lock(folder: str | os.PathLike[str], what: str = "folder") -> Iterator[Path]:
    """Hold `folder` (created if needed) for this process until the block ends; refuse with
    `FolderBusy` (one line) while another process holds it. A folder this process's launcher
    holds for it (`HELD_ENV`) is entered without a second lock. A folder it created and left
    holding nothing but the lock (a command refused before any work) is removed again."""
    folder = Path(folder)
    created = not folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    if _held_by_launcher(folder):
        yield folder
        return
    key = str(folder.resolve())
    me = (os.getpid(), threading.get_ident())
    if _OWNED.get(key) == me:  # this thread holds it already (strl-train, then train())
        yield folder
        return
    path = folder / LOCK_NAME
    fh = open(path, "a+", encoding="utf-8")
    try:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip()
            by = ("another call in this process" if holder == str(os.getpid()) else
                  f"another strl command{f' (process {holder})' if holder.isdigit() else ''}")
            raise FolderBusy(f"{folder}: this {what} is in use by {by}; wait for it to end or choose "
                             "another folder") from None
        fh.seek(0)
        previous = fh.read().strip()
        if previous.isdigit() and int(previous) != os.getpid() and not _alive(int(previous)):
            print(f"strl: {folder}: recovered the lock left by process {previous}, which is no longer running",
                  file=sys.stderr)
        fh.seek(0)
        fh.truncate()
        try:  # the holder's id is for the messages only: a full disk must not stop the command here
            fh.write(f"{os.getpid()}\n")
            fh.flush()
        except OSError:
            pass
        _OWNED[key] = me
        try:
            yield folder
        finally:
            del _OWNED[key]
            fh.seek(0)
            fh.truncate()  # a clean release leaves no process id behind
            fh.flush()
            if created and [p.name for p in folder.iterdir()] == [LOCK_NAME]:  # refused before any work
                path.unlink()
                folder.rmdir()
            fcntl.flock(fh, fcntl.LOCK_UN)
    finally:
        fh.close()
