"""What every strl command shares: the parser, one-line errors, output formats, atomic -o.

Commands are `main(argv=None) -> int`: 0 on success, 2 on bad input with one line on stderr
(argparse's usage errors included), never a traceback for a user error.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

from strl import __version__

__all__ = ["UserError", "Parser", "make_parser", "run_main", "emit", "write_text_atomic"]


class UserError(Exception):
    """Bad input: reported as one line on stderr with exit code 2."""


class Parser(argparse.ArgumentParser):
    """ArgumentParser whose errors are a single line and exit 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def make_parser(prog: str, description: str, formats: Sequence[str] = ("table", "json")) -> Parser:
    p = Parser(prog=prog, description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    p.add_argument("--format", choices=list(formats), default=formats[0], help="output format")
    p.add_argument("-o", "--output", type=Path, default=None, help="write the output here instead of stdout")
    return p


def write_text_atomic(path: Path, text: str) -> None:
    from strl.checkpoint import atomic_write

    atomic_write(path, lambda fh: fh.write(text.encode()))


def emit(text: str, output: Path | None) -> None:
    """Print text, or write it atomically to output."""
    if output is None:
        sys.stdout.write(text if text.endswith("\n") else text + "\n")
    else:
        write_text_atomic(output, text if text.endswith("\n") else text + "\n")


def to_json(obj: Any) -> str:
    return json.dumps(obj, indent=2, default=str)


def run_main(prog: str, body: Callable[[], int]) -> int:
    """Run a command body, turning user errors into one line on stderr and exit 2."""
    from strl.checkpoint import CheckpointError

    try:
        return body()
    except (UserError, CheckpointError, ValueError, FileNotFoundError, IsADirectoryError, PermissionError) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"{prog}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
