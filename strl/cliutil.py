"""What every strl command shares: the parser and its shared options, one-line errors, output
formats, tables, atomic -o.

Commands are `main(argv=None) -> int`: 0 on success, 2 on bad input with one line on stderr
(argparse's usage errors included), never a traceback for a user error. A user error is a
`strl.errors.StrlError` (or a file the user named that cannot be opened); anything else is a
bug and keeps its traceback. `-o PATH` always names what the command writes: its report, or the
file it produces (export, data generation), written atomically.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

from rich.console import Console
from rich.table import Table

from strl import __version__
from strl.errors import StrlError
from strl.files import write_text

__all__ = [
    "UserError",
    "COUNT",
    "SEED",
    "int_at_least",
    "finite_float",
    "refuse_output_over_input",
    "check_output",
    "Parser",
    "make_parser",
    "add_common",
    "add_cache_dir",
    "add_split",
    "add_batch_size",
    "add_device",
    "run_main",
    "emit",
    "to_json",
    "render_table",
]

SPLITS = ("train", "val", "test")


class UserError(StrlError):
    """Bad command-line input: reported as one line on stderr with exit code 2."""


class Parser(argparse.ArgumentParser):
    """ArgumentParser whose errors are a single line and exit 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def make_parser(prog: str, description: str, formats: Sequence[str] = ("table", "json"),
                output_help: str = "write the output here instead of stdout") -> Parser:
    """The parser with --version, --format and -o (whose help says what this command writes)."""
    p = Parser(prog=prog, description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    add_common(p, formats, output_help)
    return p


def add_common(p: argparse.ArgumentParser, formats: Sequence[str] = ("table", "json"),
               output_help: str = "write the output here instead of stdout") -> None:
    """--version, --format and -o on a parser (or a subcommand's parser)."""
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    p.add_argument("--format", choices=list(formats), default=formats[0], help="output format")
    p.add_argument("-o", "--output", type=Path, default=None, help=output_help)
    p.add_argument("--force", action="store_true",
                   help="overwrite an existing output (every command refuses without it)")


def int_at_least(lo: int) -> Callable[[str], int]:
    """An argparse type: an integer >= lo (a count, a size, a seed), refused in one line otherwise."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {value}")
        return value

    return parse


def finite_float(above: float | None = None, at_least: float | None = None) -> Callable[[str], float]:
    """An argparse type: a finite float (nan and inf refused), optionally > above or >= at_least."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
        if above is not None and not value > above:
            raise argparse.ArgumentTypeError(f"must be > {above:g}, got {value:g}")
        if at_least is not None and value < at_least:
            raise argparse.ArgumentTypeError(f"must be >= {at_least:g}, got {value:g}")
        return value

    return parse


COUNT = int_at_least(1)  # trajectories, steps, epochs, mazes, threads: at least one
SEED = int_at_least(0)  # numpy's generators take seeds >= 0


def add_cache_dir(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cache-dir", type=Path, default=None,
                   help="dataset cache folder (default $STRL_CACHE or ~/.cache/strl; without it, a checkpoint's "
                        "recorded cache file is read if it still holds the checkpoint's data, and "
                        "nothing is written there)")


def add_split(p: argparse.ArgumentParser, what: str = "the split to use") -> None:
    p.add_argument("--split", choices=list(SPLITS), default=None,
                   help=f"{what} (default: the data's held-out split: test for grid mazes, val for data without one)")


def add_batch_size(p: argparse.ArgumentParser, default: int | None,
                   what: str = "trajectories per forward pass") -> None:
    p.add_argument("--batch-size", type=COUNT, default=default, help=what)


def add_device(p: argparse.ArgumentParser, precision: bool = False) -> None:
    """--device (default cpu: results as without the option) and, with `precision`, --precision."""
    # the name is checked by strl.device.resolve_device, first thing in each command: one grammar, one-line errors
    p.add_argument("--device", default="cpu", metavar="{cpu,cuda,auto}",
                   help="where the model computes: cpu, cuda (or cuda:N), or auto (cuda when a GPU is present, else "
                        "cpu); checkpoints load on any device")
    if precision:
        p.add_argument("--precision", choices=["auto", "fp32", "bf16"], default="auto",
                       help="auto (the default: bf16 where the device computes it natively, a CUDA GPU with bf16 or a "
                            "CPU with AVX512-BF16 or AMX, else fp32), fp32, or bf16 mixed precision (torch.autocast)")


def render_table(title: str, rows: list[dict[str, Any]]) -> str:
    """A rich table as plain text (columns from the first row's keys)."""
    table = Table(title=title)
    for key in rows[0] if rows else []:
        if isinstance(rows[0][key], str):  # names are never cut
            width = max(len(str(key)), *(len(str(r[key])) for r in rows))
            table.add_column(str(key), justify="left", no_wrap=True, min_width=width)
        else:  # numbers fold rather than lose digits
            table.add_column(str(key), justify="right", overflow="fold")
    for row in rows:
        table.add_row(*(f"{v:.4f}" if isinstance(v, float) else ("-" if v is None else str(v)) for v in row.values()))
    console = Console(width=160, record=True, file=io.StringIO(), force_terminal=False)  # recorded, not printed
    console.print(table)
    return console.export_text()


def refuse_output_over_input(output: Path | None, *inputs: Path | None) -> None:
    """An output that is one of the command's inputs (resolved paths) is refused before any work:
    `-o CKPT` must never overwrite the checkpoint it reads (issue 18)."""
    if output is None:
        return
    out = Path(output).resolve()
    for path in inputs:
        if path is not None and Path(path).resolve() == out:
            raise UserError(f"{output}: the output would overwrite the input {path}; choose another -o")


def check_output(output: Path | None, force: bool, *inputs: Path | None) -> None:
    """The one overwrite rule (issue 18), checked before any work: an output is never one of the
    inputs, and an existing output is replaced only with --force."""
    refuse_output_over_input(output, *inputs)
    if output is not None and not force and (Path(output).exists() or Path(output).is_symlink()):
        raise UserError(f"{output} exists; pass --force to overwrite it")


def emit(text: str, output: Path | None) -> None:
    """Print text, or write it atomically to output (each command runs `check_output` first)."""
    text = text if text.endswith("\n") else text + "\n"
    if output is None:
        sys.stdout.write(text)
    else:
        write_text(output, text)


def to_json(obj: Any) -> str:
    return json.dumps(obj, indent=2, default=str)


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def run_main(prog: str, body: Callable[[], int]) -> int:
    """Run a command body, turning user errors into one line on stderr and exit 2."""
    try:
        return body()
    except (NotADirectoryError, FileExistsError) as exc:
        # a folder asked for under a regular file (-o, --out, --cache-dir, --plots)
        where = exc.filename if exc.filename else _one_line(exc)
        print(f"{prog}: error: {where}: a file is in the way (a part of this path is a file, not a folder)",
              file=sys.stderr)
        return 2
    except (StrlError, FileNotFoundError, IsADirectoryError, PermissionError) as exc:
        print(f"{prog}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
