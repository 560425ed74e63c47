"""Writing export files so that none is ever left half-written, and refusing what must be refused.

Every exporter writes through `atomic_output`: `strl.files.atomic_path` (a temp file beside the
target, renamed into place only when the writer returns), after refusing an existing target
without `force`; a folder that cannot be written is refused with a one-line `OutputError`.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import ExitStack, contextmanager
from pathlib import Path

from strl.errors import StrlError
from strl.files import atomic_path

__all__ = ["OutputError", "VerificationError", "atomic_output", "check_targets"]


class OutputError(StrlError, ValueError):
    """An output path that exists (without --force) or cannot be written."""


class VerificationError(Exception):
    """A written file that does not reproduce the model (exit 1 in the CLI: not a user error).
    `summary`, when given, is what the check measured: the CLI prints it before the failure line."""

    def __init__(self, message: str, summary: dict | None = None) -> None:
        super().__init__(message)
        self.summary = summary


def check_targets(paths: Sequence[Path], force: bool) -> None:
    """Refuse before any work is done: an existing target without force, or a directory."""
    for path in paths:
        path = Path(path)
        if path.is_dir():
            raise OutputError(f"{path}: is a directory")
        if path.exists() and not force:
            raise OutputError(f"{path}: exists (use --force to overwrite)")


@contextmanager
def atomic_output(path: Path, force: bool) -> Iterator[Path]:
    """Yield a temporary path beside `path`; rename it into place only if the body succeeds."""
    check_targets([path], force)
    stack = ExitStack()
    try:
        tmp = stack.enter_context(atomic_path(path))
    except OSError as exc:
        raise OutputError(f"{path}: cannot write there ({exc.strerror or type(exc).__name__})") from None
    with stack:  # the body's errors reach atomic_path, which removes the temp file
        yield tmp
