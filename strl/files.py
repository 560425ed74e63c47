"""The one atomic write: a temp file in the target's folder, fsync, `os.replace`, the usual mode.

A reader never sees a half-written file: the data go to a hidden temp file beside the target
(same file system, so the rename is atomic), are flushed to disk, get the mode a plain `open()`
would give (0666 minus the umask; `mkstemp` alone leaves 0600), and only then replace the target.
On any error the temp file is removed and the target is untouched.

With `root=`, a write stays inside that folder: the target's folder, every symbolic link in it
resolved, must lie under the resolved root, or the write is refused (one line, `StrlError`) before
any folder is made or byte written. A command that writes into a folder it was given (a results
folder whose `figures/` a user made a link to somewhere else) passes that folder as the root. The
check is made once, before the write: it guards against a link found in place, not against another
process swapping a folder for a link while the write runs.
"""

from __future__ import annotations

import glob
import json
import os
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from strl.errors import StrlError

__all__ = ["atomic_path", "atomic_write", "check_inside", "remove_stale_temps", "write_text", "write_json",
           "write_hdf5", "fsync_path", "current_umask"]

PathLike = str | os.PathLike[str]


def current_umask() -> int:
    """The process's umask (read by setting and restoring it: there is no getter)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def fsync_path(path: PathLike) -> None:
    """Flush a written file's data to disk by its path."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def check_inside(path: PathLike, root: PathLike) -> Path:
    """`path` as given, refused where its folder (symbolic links resolved) is not under `root`
    (resolved too): the target itself may be a link, which the rename replaces, never follows."""
    path = Path(path)
    real_root, real_dir = Path(os.path.realpath(root)), Path(os.path.realpath(path.parent))
    if real_dir != real_root and not real_dir.is_relative_to(real_root):
        raise StrlError(f"{path}: outside {root} (a symbolic link leads to {real_dir}); refusing to write there")
    return path


@contextmanager
def atomic_path(path: PathLike, *, root: PathLike | None = None) -> Iterator[Path]:
    """Yield a temp path beside `path` for a writer that wants a file name (h5py, savefig);
    it replaces `path` only when the body returns. `root`: refuse a target outside that folder."""
    path = check_inside(path, root) if root is not None else Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        yield Path(tmp)
        fsync_path(tmp)
        os.chmod(tmp, 0o666 & ~current_umask())
        os.replace(tmp, path)
    except OSError as exc:  # a full disk, a quota: named by the target, not the temp file (the target is untouched)
        Path(tmp).unlink(missing_ok=True)
        if exc.filename in (None, tmp, str(tmp)):
            raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from exc
        raise
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def remove_stale_temps(path: str | os.PathLike[str], older_than_s: float = 0.0) -> list[Path]:
    """Remove the temp files `atomic_path` left beside `path` when a kill stopped it mid-write
    (`.NAME.*.tmp`), those not modified for `older_than_s` seconds: 0 where the caller is the
    folder's only writer (a run folder), more where another process may be writing now (a shared
    dataset cache). Returns what was removed."""
    path = Path(path)
    if not path.parent.is_dir():
        return []
    now, gone = time.time(), []
    for tmp in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):
        try:
            if now - tmp.stat().st_mtime >= older_than_s:
                tmp.unlink()
                gone.append(tmp)
        except FileNotFoundError:  # its writer finished (or cleaned up) meanwhile
            pass
    return gone


def atomic_write(path: PathLike, write: Callable[[IO[bytes]], Any], *, root: PathLike | None = None) -> None:
    """Call write(binary file object) on a temp file, then rename it into place (inside `root`, if given)."""
    with atomic_path(path, root=root) as tmp, open(tmp, "wb") as fh:
        write(fh)


def write_hdf5(path: PathLike, build: Callable[[Any], Any]) -> None:
    """Build an HDF5 file in memory (`build(file_like)`: h5py.File or nir.write on an io.BytesIO), then
    write its bytes to `path` with one plain write. The HDF5 library never touches the disk, so a
    full disk is an OSError of that write (one line upstream), not a crash inside libhdf5 (it
    segfaulted on ENOSPC). `path` is usually an atomic_path temp file, which fsyncs it."""
    import io

    buf = io.BytesIO()
    build(buf)
    with open(path, "wb") as fh:  # flushed to disk by the caller (atomic_path, or fsync_path)
        fh.write(buf.getbuffer())


def write_text(path: PathLike, text: str, *, root: PathLike | None = None) -> None:
    """Write text (UTF-8) atomically (inside `root`, if given)."""
    atomic_write(path, lambda fh: fh.write(text.encode()), root=root)


def write_json(path: PathLike, obj: object, *, root: PathLike | None = None) -> None:
    """Write obj as indented JSON atomically (inside `root`, if given)."""
    write_text(path, json.dumps(obj, indent=2) + "\n", root=root)
