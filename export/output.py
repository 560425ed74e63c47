"""Writing export files so that none is ever left half-written, and refusing what must be refused.

Every exporter writes through `atomic_output`: a temp file beside the target, renamed into
place only when the writer returns. An existing target without `force`, and a folder that
cannot be written, are refused with a one-line `OutputError` (a ValueError: exit 2 in the CLI).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

__all__ = ["OutputError", "VerificationError", "atomic_output", "check_targets"]


class OutputError(ValueError):
    """An output path that exists (without --force) or cannot be written."""


class VerificationError(Exception):
    """A written file that does not reproduce the model (exit 1 in the CLI: not a user error)."""


def check_targets(paths: Sequence[Path], force: bool) -> None:
    """Refuse before any work is done: an existing target without force, or a directory."""
    for path in paths:
        path = Path(path)
        if path.is_dir():
            raise OutputError(f"{path}: is a directory")
        if path.exists() and not force:
            raise OutputError(f"{path}: exists (use --force to overwrite)")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def atomic_output(path: Path, force: bool) -> Iterator[Path]:
    """Yield a temporary path beside `path`; rename it into place only if the body succeeds."""
    path = Path(path)
    check_targets([path], force)
    parent = path.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise OutputError(f"{path}: cannot write there ({exc.strerror or type(exc).__name__})") from None
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the file the usual mode
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
