"""`strl-export --to TARGET CKPT -o PATH`: deploy a trained STRL checkpoint to a target.

The targets are one registry dict, `TARGETS` (name -> `Target`); each target is a function
`run(ckpt, args) -> dict` that writes its files and returns a summary, printed as a table or
JSON (`--format`). Every target refuses a bad checkpoint, an existing output without `--force`
and an unwritable path with one line on stderr and exit 2, and never leaves a half-written file;
exit 1 means a `--verify` found the written file not reproducing the model.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from collections.abc import Callable, Sequence
from contextlib import nullcontext, suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from strl.cliutil import (
    COUNT,
    RawHelpFormatter,
    UserError,
    add_batch_size,
    add_cache_dir,
    add_split,
    check_writable,
    emit,
    finite_float,
    make_parser,
    refuse_output_over_input,
    render_table,
    run_main,
    to_json,
)

__all__ = ["Target", "TARGETS", "FLAGS", "FOLDER_TARGETS", "main"]

FOLDER_TARGETS = ("fixed-point", "netx", "lava")  # -o names a folder the export owns (locked while it writes)



@dataclass(frozen=True)
class Target:
    """One export target: a one-line help and the function that writes it."""

    help: str
    run: Callable[[Any, argparse.Namespace], dict[str, Any]]
    also: tuple[str, ...] = ()  # families without spiking neurons it exports too (every spiking family is tried)
    table: Callable[[dict[str, Any]], str] | None = None  # its own --format table rendering, if any


def _need_output(args: argparse.Namespace) -> Path:
    if args.output is None:
        raise UserError(f"--to {args.to} needs -o PATH")
    refuse_output_over_input(args.output, args.checkpoint)  # --force must not overwrite the checkpoint read
    return Path(args.output)


def _nir(ckpt: Any, args: argparse.Namespace) -> dict[str, Any]:
    from strl.export.nir.writer import export_nir

    if args.verify_with is not None:
        from strl.export.nir.readers import export_verified, parse_readers

        readers = parse_readers(args.verify_with)
        return export_verified(ckpt, _need_output(args), readers, force=args.force, limit=args.limit or 8,
                               cache_dir=args.cache_dir,
                               split=args.split, timeout=args.reader_timeout, bias_free=args.bias_free or "affine",
                               max_flip_rate=args.max_flip_rate)
    return export_nir(ckpt, _need_output(args), force=args.force, segments=args.segments, quantized=args.quantized,
                      bias_free=args.bias_free or "affine")


def _fixed_point(ckpt: Any, args: argparse.Namespace) -> dict[str, Any]:
    from strl.export.loihi.fixed_strl import export_fixed_point

    return export_fixed_point(ckpt, _need_output(args), force=args.force, verify=args.verify, split=args.split,
                              limit=args.limit, batch_size=args.batch_size, cache_dir=args.cache_dir, progress=True)


def _fixed_point_table(summary: dict[str, Any]) -> str:
    from strl.export.loihi.fixed_strl import render_table

    return render_table(summary)


def _onnx(ckpt: Any, args: argparse.Namespace) -> dict[str, Any]:
    from strl.export.onnx import export_onnx

    return export_onnx(ckpt, _need_output(args), force=args.force, verify=args.verify, cache_dir=args.cache_dir,
                       progress=True)


def _netx(ckpt: Any, args: argparse.Namespace) -> dict[str, Any]:
    from strl.export.loihi.netx import export_netx

    return export_netx(ckpt, _need_output(args), force=args.force)


def _lava(ckpt: Any, args: argparse.Namespace) -> dict[str, Any]:
    from strl.export.loihi.lava_model import export_lava

    return export_lava(ckpt, _need_output(args), force=args.force, limit=args.limit or 16, split=args.split,
                       batch_size=args.batch_size, cache_dir=args.cache_dir)


TARGETS: dict[str, Target] = {
    "fixed-point": Target("Loihi integers of every spiking layer (-o is a folder: fixed_point.npz + .json); --verify: "
                          "fixed point vs float on --split (spike, action agreement, accuracy)", _fixed_point,
                          table=_fixed_point_table),
    "nir": Target("NIR graph of the whole model, host ops as named Output/Input boundaries (+ JSON sidecar; "
                  "--segments: each NIR segment too; --quantized: fixed-point integers)", _nir),
    "onnx": Target("the whole model as ONNX, micro-steps unrolled, causal mask inside, checked with onnx.checker "
                   "(--verify: onnxruntime vs torch on the test split)", _onnx, also=("dt",)),
    "netx": Target("every LIF of the model in lava-dl netx HDF5 files, one per chain of spiking layers (spike or "
                   "graded input), in folder -o, Loihi integers", _netx),
    "lava": Target("the whole model run end to end with every LIF in lava-nc (its netx files; make lava-env) and the "
                   "host ops between them, on --limit trajectories of --split (default 16), beside our simulator on "
                   "the same integers; -o is a folder: lava_run.json with the action agreements", _lava),
}


# target-specific flags: (the targets they apply to, the families they are built for; () for every one the target takes;
# --quantized: every family with a fixed-point form, export.nir.writer.quantized_graph refuses the others in one line)
FLAGS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "segments": (("nir",), ()), "quantized": (("nir",), ()), "verify_with": (("nir",), ()),
    "bias_free": (("nir",), ()),
    "max_flip_rate": (("nir",), ())}


def _render(summary: dict[str, Any], fmt: str) -> str:
    if fmt == "json":
        return to_json(summary)
    rows = [{"field": k, "value": v if isinstance(v, (int, float, str)) else json.dumps(v)}
            for k, v in summary.items()]
    return render_table(f"strl-export --to {summary.get('target', '?')}", rows)


def _run_leaving_no_empty_folder(target: Target, ckpt: Any, args: argparse.Namespace) -> dict[str, Any]:
    """target.run; when it fails (a verification aside: its file stays), the empty folders it made
    under -o go again (nothing in them is deleted: only empty ones are removed; -o itself, left with
    nothing but its lock, goes with the lock, `strl.locks.folder_lock`)."""
    out = None if args.output is None else Path(args.output)
    before = set(_folders(out))
    try:
        return target.run(ckpt, args)
    except BaseException as exc:  # an interrupt too
        from strl.export.output import VerificationError

        if not isinstance(exc, VerificationError):
            for folder in sorted(set(_folders(out)) - before, key=lambda f: len(f.parts), reverse=True):
                with suppress(OSError):  # not empty: something was written there, and it stays
                    folder.rmdir()
        raise


def _folders(out: Path | None) -> list[Path]:
    """-o and every folder under it (none when it is not a folder)."""
    return [out, *(f for f in out.rglob("*") if f.is_dir())] if out is not None and out.is_dir() else []


def build_parser() -> argparse.ArgumentParser:
    targets = "\n".join(f"  {k}: {t.help}" for k, t in TARGETS.items())
    p = make_parser("strl-export", f"Export a trained STRL checkpoint. Targets:\n{targets}",
                    output_help="the file to write (nir, onnx: one file; netx, fixed-point: a folder); the "
                                "summary goes to stdout")
    p.formatter_class = RawHelpFormatter  # the targets one a line; each option's default once
    p.add_argument("checkpoint", type=Path, help="checkpoint file (best.pt of a strl-train run)")
    p.add_argument("--to", required=True, choices=list(TARGETS), help="export target")
    p.add_argument("--segments", action="store_true",
                   help="nir: also write each NIR-expressible segment as its own graph")
    p.add_argument("--quantized", action="store_true",
                   help="nir: write the fixed-point integer parameters instead of floats")
    p.add_argument("--verify-with", default=None, metavar="READERS",
                   help="nir: import every segment with each NIR reader (comma-separated: snntorch, norse, nirtorch, "
                        "sinabs, rockpool, spyx), feed it the model's host-boundary inputs and compare spike trains "
                        "(writes the segments; exit 1 unless exact)")
    p.add_argument("--bias-free", choices=["affine", "linear"], default=None,
                   help="nir: write a bias-free layer as Affine with a zero bias (default; Sinabs drops bias-free "
                        "Linear) or as Linear (nirtorch's generic Affine mapping leaves a random bias)")
    p.add_argument("--max-flip-rate", type=finite_float(at_least=0.0), default=None, metavar="R",
                   help="nir --verify-with: pass when every segment runs and at most this fraction of spike entries "
                        "differ (default: every spike and output exact); the report gives each reader's flip rate "
                        "and entries compared")
    p.add_argument("--reader-timeout", type=finite_float(above=0.0), default=20.0, metavar="S",
                   help="nir --verify-with: seconds a reader's importer may take on one graph (some never return)")
    p.add_argument("--verify", action="store_true",
                   help="check the written file against the model on its data source's held-out split")
    add_cache_dir(p)
    add_split(p, "fixed-point: the split --verify runs on")
    p.add_argument("--limit", type=COUNT, default=None,
                   help="fixed-point: verify on at most this many trajectories; nir --verify-with: feed this many "
                        "(default 8); lava: run this many (default 16)")
    add_batch_size(p, 64, "fixed-point: trajectories per --verify batch")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)

    def body() -> int:
        from strl.checkpoint import load_checkpoint
        from strl.export.output import VerificationError
        from strl.families import family_of
        from strl.locks import folder_lock

        target = TARGETS[args.to]
        if args.verify_with is not None and not [r for r in args.verify_with.split(",") if r.strip()]:
            raise UserError("--verify-with needs at least one NIR reader (comma-separated, e.g. snntorch,norse)")
        for flag, (targets, _) in FLAGS.items():
            if getattr(args, flag) not in (None, False) and args.to not in targets:
                raise UserError(f"--{flag.replace('_', '-')} applies to --to {'/'.join(targets)}, not --to {args.to}")
        if args.max_flip_rate is not None and not args.verify_with:
            raise UserError("--max-flip-rate applies to --verify-with")
        if args.verify_with and args.quantized:
            raise UserError("--verify-with checks the float graph; the --quantized one holds "
                            "integers no NIR reader runs")
        if args.verify and args.to in ("nir", "netx"):
            raise UserError(f"--to {args.to} has no --verify (its checks are the tests: "
                            f"tests/test_export_{args.to}.py)")
        refuse_output_over_input(args.output, args.checkpoint)
        check_writable(args.output, folder=args.to in FOLDER_TARGETS)  # before the checkpoint is even read
        ckpt = load_checkpoint(args.checkpoint)
        fam = family_of(ckpt.model_config)
        if not (fam.spiking or fam.name in target.also):
            raise UserError(f"{args.checkpoint}: --to {args.to} exports spiking "
                            f"models{''.join(', and the ' + a for a in target.also)}, not the {fam.label} (an energy "
                            "baseline with no spiking neurons)")
        for flag, (_, families) in FLAGS.items():
            if families and getattr(args, flag) and fam.name not in families:
                raise UserError(f"{args.checkpoint}: --{flag.replace('_', '-')} is built for "
                                f"{', '.join(families)}, not the {fam.label}")
        t0 = time.perf_counter()

        def show(summary: dict[str, Any]) -> None:
            summary = {"target": args.to, "checkpoint": str(args.checkpoint), **summary,
                       "seconds": round(time.perf_counter() - t0, 3)}
            text = target.table(summary) if (target.table and args.format == "table") else _render(summary, args.format)
            emit(text, None)  # -o names the exported file; the summary goes to stdout

        owns = args.to in FOLDER_TARGETS and args.output is not None
        owned = folder_lock(args.output, "export folder") if owns else nullcontext()
        try:
            with owned:  # a second export into the same folder at once: one line
                summary = _run_leaving_no_empty_folder(target, ckpt, args)
        except VerificationError as exc:  # the file is written but does not reproduce the model
            if exc.summary is not None:
                show(exc.summary)
            print(f"strl-export: verification failed: {str(exc).splitlines()[0]}", file=sys.stderr)
            return 1
        except FileExistsError as exc:
            raise UserError(str(exc)) from None
        except OSError as exc:  # h5py, onnx or the file system refusing a path
            raise UserError(f"cannot write {args.output}: {exc.strerror or str(exc).splitlines()[0]}") from None
        except RuntimeError as exc:  # h5py reports a failed flush (a full disk) so, with the errno in its text
            code = re.search(r"\berrno = (\d+)", str(exc))
            if code is None:
                raise
            raise UserError(f"cannot write {args.output}: {os.strerror(int(code.group(1)))}") from None
        show(summary)
        return 0

    return run_main("strl-export", body)


if __name__ == "__main__":
    raise SystemExit(main())
