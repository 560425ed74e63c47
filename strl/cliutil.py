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
import json
import math
import os
import re
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

from strl import __version__
from strl.errors import StrlError
from strl.files import write_text
from strl.terminal import fit_table

__all__ = [
    "UserError",
    "COUNT",
    "SEED",
    "int_at_least",
    "finite_float",
    "refuse_output_over_input",
    "check_output",
    "check_writable",
    "check_nproc",
    "Parser",
    "HelpFormatter",
    "RawHelpFormatter",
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


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """argparse's "(default: X)" after an option's help, once: not after a help that states its
    default in words, and not for a default of None (no value) or a flag's False."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if "default" in text.lower() or action.default is None or action.default is False:
            return text
        return super()._get_help_string(action)


class RawHelpFormatter(argparse.RawDescriptionHelpFormatter, HelpFormatter):
    """HelpFormatter for a description laid out by hand (a list of targets, one a line)."""


def make_parser(prog: str, description: str, formats: Sequence[str] = ("table", "json"),
                output_help: str = "write the output here instead of stdout") -> Parser:
    """The parser with --version, --format and -o (whose help says what this command writes)."""
    p = Parser(prog=prog, description=description, formatter_class=HelpFormatter)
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


def int_at_least(lo: int, below: int | None = None) -> Callable[[str], int]:
    """An argparse type: an integer >= lo (and < below, when given: a seed), refused in one line otherwise."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {value}")
        if below is not None and value >= below:
            raise argparse.ArgumentTypeError(f"must be < {below} (2**{below.bit_length() - 1}), got {value}")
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
# numpy's generators take any seed >= 0; torch.manual_seed and the int64 tensors a seed meets take < 2**63
SEED = int_at_least(0, below=2**63)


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


def render_table(title: str, rows: list[dict[str, Any]], width: int | None = None) -> str:
    """Rows as a plain-text table (columns from the first row's keys) that fits the terminal
    (`strl.terminal.fit_table`: names and numbers never cut, a wide table split into parts)."""
    header = [str(k) for k in rows[0]] if rows else []
    cells = [[f"{v:.4f}" if isinstance(v, float) else ("-" if v is None else str(v)) for v in row.values()]
             for row in rows]
    return fit_table(title, header, cells, width)


def refuse_output_over_input(output: Path | None, *inputs: Path | None) -> None:
    """An output that is one of the command's inputs (resolved paths) is refused before any work:
    `-o CKPT` must never overwrite the checkpoint it reads (issue 18)."""
    if output is None:
        return
    out = Path(output).resolve()
    for path in inputs:
        if path is not None and Path(path).resolve() == out:
            raise UserError(f"{output}: the output would overwrite the input {path}; choose another -o")


def check_writable(path: Path | None, folder: bool = False) -> None:
    """Refuse, before any work, a path the command could not write at the end (issue 29): a part
    of it that is a regular file (`-o FILE/x.json`, `--out FILE/run`), a folder output that is a
    file, or a nearest existing folder this user may not write in. Nothing is created."""
    if path is None:
        return
    path = Path(path)
    if folder and path.exists() and not path.is_dir():
        raise UserError(f"{path}: a file is in the way (a part of this path is a file, not a folder)")
    if path.exists() and (path.is_dir() if folder else not path.is_dir()):
        parent = path if folder else path.parent
        if not os.access(parent, os.W_OK | os.X_OK):
            raise UserError(f"{parent}: not writable by this user")
        return
    probe = path.parent if path.exists() or not folder else path
    while not probe.exists():
        if probe.is_symlink():  # a dangling link: its target's folder is not ours to create
            raise UserError(f"{probe}: a dangling symbolic link is in the way")
        probe = probe.parent
    if not probe.is_dir():
        raise UserError(f"{probe}: a file is in the way (a part of this path is a file, not a folder)")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise UserError(f"{probe}: not writable by this user")


def check_output(output: Path | None, force: bool, *inputs: Path | None) -> None:
    """The one overwrite rule (issue 18), checked before any work: an output is never one of the
    inputs, an existing output is replaced only with --force, and the path can be written
    (`check_writable`)."""
    refuse_output_over_input(output, *inputs)
    if output is not None and not force and (Path(output).exists() or Path(output).is_symlink()):
        raise UserError(f"{output} exists; pass --force to overwrite it")
    check_writable(output)


def check_nproc(nproc: int, device: str) -> None:
    """`--nproc N` bounded by the machine before anything forks (issue 29): at most its usable
    cores (the CPU affinity mask), or its GPUs with a CUDA device."""
    if nproc <= 1:
        return
    if str(device).startswith("cuda"):
        import torch

        have = torch.cuda.device_count()
        what = "GPU" if have == 1 else "GPUs"
    else:
        have = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        what = "CPU core" if have == 1 else "CPU cores"
    if nproc > have:
        raise UserError(f"--nproc {nproc}: this machine has {have} {what} for data-parallel processes; "
                        f"use --nproc {have} or fewer")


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


def _say(line: str) -> None:
    """A command's one-line error on stderr; on a torchrun rank, through the launcher's record
    (strl.distributed.report_rank_error), so that a refusal every rank meets is printed once."""
    if _TORCHRUN in os.environ:
        from strl.distributed import report_rank_error

        report_rank_error(line)
    else:
        print(line, file=sys.stderr)


_TORCHRUN = "TORCHELASTIC_RUN_ID"  # strl.distributed.IN_TORCHRUN (not imported: it pulls in torch)


def _os_error(exc: OSError) -> str:
    """An OSError on a write (a full disk, a read-only file system, a quota) in one line naming the path."""
    where = exc.filename if exc.filename else None
    code = exc.errno or _errno_in(exc)  # h5py's OSErrors give theirs only inside a multi-line text
    why = os.strerror(code) if code else (str(exc.strerror or "").strip().splitlines() or [""])[0] or _one_line(exc)
    return f"{where}: {why}" if where else why


def _errno_in(exc: BaseException) -> int | None:
    """The errno an HDF5 error names in its text ('errno = 28'), or None."""
    found = re.search(r"\berrno = (\d+)", str(exc))
    return int(found.group(1)) if found else None


def run_main(prog: str, body: Callable[[], int]) -> int:
    """Run a command body, turning user errors into one line on stderr and exit 2 (130 on Ctrl-C).
    An OSError that is not a missing or forbidden path (ENOSPC, EROFS, EDQUOT, EIO) is the machine
    refusing a write: one line naming the path; the atomic writes (strl.files) left the old file as it was."""
    try:
        return body()
    except (NotADirectoryError, FileExistsError) as exc:
        # a folder asked for under a regular file (-o, --out, --cache-dir, --plots)
        where = exc.filename if exc.filename else _one_line(exc)
        _say(f"{prog}: error: {where}: a file is in the way (a part of this path is a file, not a folder)")
        return 2
    except (StrlError, FileNotFoundError, IsADirectoryError, PermissionError) as exc:
        _say(f"{prog}: error: {_one_line(exc)}")
        return 2
    except OSError as exc:
        kept = "; any earlier version of the file is unchanged" if exc.filename else ""  # strl.files' atomic writes
        _say(f"{prog}: error: {_os_error(exc)}{kept}")
        return 2
    except RuntimeError as exc:  # h5py's failed flush (a full disk): a RuntimeError with the errno in its text
        code = _errno_in(exc)
        if code is None:
            raise
        where = re.search(r"\bfilename = '([^']*)'", str(exc))
        _say(f"{prog}: error: {where.group(1) + ': ' if where else ''}{os.strerror(code)}")
        return 2
    except KeyboardInterrupt:
        if _TORCHRUN not in os.environ:  # under torchrun the launcher says it, once (strl.distributed.launch)
            print(f"{prog}: interrupted", file=sys.stderr)
        return 130
