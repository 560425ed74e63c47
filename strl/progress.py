"""Progress on stderr that a log file can read: tqdm bars and one line per phase.

On a terminal a bar is tqdm's own, redrawn in place. Where stderr is not a terminal (`make run`'s
log, `strl-train ... 2> log`) a redrawn bar would be one endless line of carriage returns, and
tqdm's `disable=None` turns it off, which leaves a log silent for minutes. There `bar` writes
its state as a plain line every `LOG_EVERY_S` seconds (`$STRL_PROGRESS_EVERY` when set) and once
when it closes, if it ran that long: work shorter than that adds no line to a log, so a command
refused after a quick step (the dataset built, then a bad setting) still says only its one line.

The phases between bars (an epoch's validation, the test split, the closed loop, a render) are
`logging` records of the `strl` loggers at INFO: a library module logs them whether or not
anyone listens; a command that shows progress listens inside `phase_lines()`, which writes each
record as one line on stderr (above a running bar on a terminal) and stops listening when the
block ends. Without it (the tests, a library call) the records go nowhere. A library loop with
no progress flag of its own (the closed loop) shows a bar while `listening()`.
"""

from __future__ import annotations

import io
import logging
import os
import sys
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from typing import Any, TextIO

from tqdm import tqdm

from strl.errors import ConfigError

__all__ = ["LOG_EVERY_S", "EVERY_ENV", "is_terminal", "log_every", "bar", "phase_lines", "listening"]

LOG_EVERY_S = 30.0  # a bar in a log: one line this often once it has run this long (and one when it closes)
EVERY_ENV = "STRL_PROGRESS_EVERY"  # seconds, overriding LOG_EVERY_S (0: every update)
_LOGGER = "strl"  # every module's logger (`logging.getLogger(__name__)`) is under it


def is_terminal(stream: TextIO | None = None) -> bool:
    """Is the stream (default: this moment's sys.stderr) an interactive terminal?"""
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # a closed or file-like stream without isatty
        return False


class _Lines(io.TextIOBase):
    """A file for tqdm that turns its in-place redraws ("\\r" + state) into whole lines, each
    state written once (a close that repeats the last state at a later time adds no line)."""

    def __init__(self, stream: TextIO) -> None:
        self._stream, self._last = stream, ""

    def write(self, text: str) -> int:
        for part in text.replace("\r", "\n").split("\n"):
            line = part.strip()
            state = _state(line)
            if line and state != self._last:
                self._stream.write(line + "\n")
                self._last = state
        return len(text)

    def flush(self) -> None:
        self._stream.flush()


def _state(line: str) -> str:
    """A tqdm line without its clock: name, count and postfix, not "[elapsed<remaining, rate, ...]"."""
    head, _, tail = line.partition(" [")
    return head + "|" + ", ".join(tail.rstrip("]").split(", ")[2:])


def log_every() -> float:
    """Seconds between a bar's lines in a log: $STRL_PROGRESS_EVERY, else LOG_EVERY_S."""
    text = os.environ.get(EVERY_ENV)
    if text is None:
        return LOG_EVERY_S
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not 0.0 <= value < float("inf"):
        raise ConfigError(f"${EVERY_ENV}={text!r}: give the seconds between progress lines, a number >= 0")
    return value


def bar(iterable: Iterable[Any] | None = None, *, total: int | None = None, desc: str, unit: str = "it",
        enabled: bool = True, initial: int = 0, unit_scale: bool = False, every_s: float | None = None) -> tqdm:
    """A tqdm bar on stderr named `desc`: redrawn on a terminal; elsewhere a plain line every
    `every_s` seconds (default `log_every()`) once it has run that long, and its final state then;
    nothing at all unless `enabled`."""
    kw: dict[str, Any] = {"total": total, "desc": desc, "unit": unit, "initial": initial, "unit_scale": unit_scale}
    if not enabled:
        return tqdm(iterable, disable=True, **kw)
    if is_terminal():
        return tqdm(iterable, file=sys.stderr, **kw)
    every = log_every() if every_s is None else every_s
    return tqdm(iterable, file=_Lines(sys.stderr), mininterval=every, maxinterval=max(every, 1.0), miniters=1,
                delay=every, ascii=True, ncols=80, **kw)


class _PhaseHandler(logging.Handler):
    """One line per record on this moment's stderr; on a terminal through tqdm.write, so that a
    running bar is redrawn below the line instead of overwritten."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            tqdm.write(self.format(record), file=sys.stderr)
        except Exception:  # logging's contract: a handler never raises into the code that logged
            self.handleError(record)


@contextmanager
def phase_lines(enabled: bool = True) -> Iterator[None]:
    """Within the block, write the `strl` loggers' INFO records as lines on stderr (when
    `enabled`; a block inside another one adds no second handler)."""
    logger = logging.getLogger(_LOGGER)
    if not enabled or any(isinstance(h, _PhaseHandler) for h in logger.handlers):
        yield
        return
    handler, level = _PhaseHandler(logging.INFO), logger.level
    logger.addHandler(handler)
    if logger.getEffectiveLevel() > logging.INFO:
        logger.setLevel(logging.INFO)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)


def listening() -> bool:
    """Is a command showing progress (inside `phase_lines`)? A library loop without a progress
    flag of its own shows its bar then."""
    return any(isinstance(h, _PhaseHandler) for h in logging.getLogger(_LOGGER).handlers)
