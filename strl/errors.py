"""The project's error base class: what a user's input did wrong, never a bug.

Every command prints a `StrlError` as one line on stderr and exits 2 (`strl.cliutil.run_main`);
any other exception keeps its traceback, because it is a bug. The subclasses that validate
values are also `ValueError`s, so library callers may catch either.
"""

from __future__ import annotations

__all__ = ["StrlError", "ConfigError", "DataError"]


class StrlError(Exception):
    """Bad input to a strl command or library call (one line on stderr, exit code 2)."""


class ConfigError(StrlError, ValueError):
    """A configuration value or argument outside its documented range."""


class DataError(StrlError, ValueError):
    """A dataset, data file or `--data` spec that cannot be used (missing, malformed, too small)."""
