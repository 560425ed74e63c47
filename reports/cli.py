"""`strl-reproduce run|render|reprice`: the paper's experiment grid, its rendered report, and its energy
reports priced again from their counts."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from strl import __version__
from strl.cliutil import (
    COUNT,
    HelpFormatter,
    Parser,
    add_cache_dir,
    add_common,
    add_device,
    check_output,
    check_writable,
    emit,
    finite_float,
    int_at_least,
    run_main,
    to_json,
)

__all__ = ["main"]


def _parser() -> Parser:
    from strl.reports.grid import GRID_MODELS, data_file_options

    p = Parser(prog="strl-reproduce", description="Run the paper's experiment grid and render its report.")
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    r = sub.add_parser("run", help="train and evaluate every (model, seed); resumes; then renders")
    r.add_argument("--preset", default="cpu", help="tiny | small | cpu | paper (default cpu: the reproduction preset)")
    r.add_argument("--seeds", type=COUNT, default=5, help="seeds per model: runs 0 to N-1 of each")
    r.add_argument("--models", nargs="+", default=list(GRID_MODELS),
                   help=f"the grid's rows to run (default: every one): {', '.join(GRID_MODELS)}")
    r.add_argument("--epochs", type=COUNT, default=None, help="training epochs of each run (default: the preset's)")
    r.add_argument("--max-steps", type=COUNT, default=None, help="stop each run after this many optimiser steps")
    r.add_argument("--mazes", type=int_at_least(3), default=None,
                   help="number of mazes of the dataset (default: the preset's)")
    r.add_argument("--rollouts", type=int_at_least(0), default=None,
                   help="closed-loop episodes per run (default: the preset's)")
    r.add_argument("--energy-trajectories", type=COUNT, default=200, help="test trajectories counted per energy report")
    r.add_argument("--no-energy", action="store_true", help="skip the energy reports (a later run fills them in)")
    for name, help_text in data_file_options().items():  # a data source's file, declared at its GridSpec field
        r.add_argument(f"--{name.replace('_', '-')}", type=Path, default=None, help=help_text)
    r.add_argument("--threads", type=COUNT, default=None, help="torch intra-op threads (default: torch's)")
    r.add_argument("--executor", choices=["local", "ray"], default="local",
                   help="local: one run after another here; ray: each (model, seed) a Ray task (pip "
                        "install 'strl[ray]')")
    r.add_argument("--address", default=None, help="ray: the cluster to join, host:port (its GCS, default port 6379), "
                                                    "ray://host:port (Ray Client, needs ray[client]) or auto "
                                                    "(default: start a local Ray instance)")
    r.add_argument("--connect-timeout", type=finite_float(above=0.0), default=10.0, metavar="SECONDS",
                   help="ray: seconds the --address may take to answer before the run is refused (default 10)")
    r.add_argument("--cpus-per-run", type=finite_float(above=0.0), default=1.0, help="ray: CPUs each run declares")
    r.add_argument("--gpus-per-run", type=finite_float(at_least=0.0), default=0.0,
                   help="ray: GPUs each run declares (use with --device cuda)")
    add_cache_dir(r)
    add_device(r, precision=True)
    r.add_argument("--out", type=Path, default=Path("runs/reproduce"),
                   help="the grid's folder: a run per (model, seed), grid.json and the report (a rerun resumes)")
    d = sub.add_parser("render", help="render reproduction.md/.html and figures from a results folder")
    d.add_argument("results", type=Path, help="a results folder (the --out of strl-reproduce run)")
    from strl.energy.dataflow import MEMORIES
    from strl.energy.pricing import ANN_PRICINGS

    e = sub.add_parser("reprice", help="price every energy.json under a results folder again from its counts, "
                                       "in place (each keeps its dataflow; no checkpoint or data needed); "
                                       "`render` it after")
    e.add_argument("results", type=Path, help="a results folder (the --out of strl-reproduce run)")
    e.add_argument("--memory", choices=list(MEMORIES), default="monolithic",
                   help="where the weights live, both sides alike (energy/dataflow.py; default monolithic)")
    e.add_argument("--ann-pricing", choices=list(ANN_PRICINGS), default="zero-skip",
                   help="an ANN's MACs: zero-skip (no MAC and no weight row for a zero input; default, the ANN "
                        "at its best) or dense")
    for q in (r, d, e):
        q.formatter_class = HelpFormatter  # each option's default in its help, once
        add_common(q, output_help="write the summary (where the report went, what was repriced) here instead of "
                                  "stdout")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)

    def body() -> int:
        from strl.reports.render import render

        check_output(args.output, args.force)

        if args.command == "reprice":
            from strl.reports.repricing import reprice_results

            written, skipped = reprice_results(args.results, args.memory, args.ann_pricing)
            summary = {"results": str(args.results), "memory": args.memory, "ann_pricing": args.ann_pricing,
                       "repriced": [str(p) for p in written],
                       "skipped": [{"path": str(p), "why": why} for p, why in skipped]}
            text = "\n".join([f"repriced {len(written)} energy reports under {args.results} ({args.memory} memory, "
                              f"ANN {args.ann_pricing}; each its own dataflow); render with: strl-reproduce render "
                              f"{args.results}", *(f"skipped {p}: {why}" for p, why in skipped)])
            emit(to_json(summary) if args.format == "json" else text, args.output)
            return 0
        if args.command == "run":
            from strl.reports.grid import GridSpec, data_file_options, energy_report_json, run_grid

            spec = GridSpec(args.preset, args.seeds, tuple(args.models), args.epochs, args.max_steps, args.mazes,
                            rollouts=args.rollouts, energy_trajectories=args.energy_trajectories,
                            **{name: getattr(args, name) for name in data_file_options()})
            if args.threads:
                import torch

                torch.set_num_threads(args.threads)
            if args.executor == "local" and (args.address or args.cpus_per_run != 1.0 or args.gpus_per_run
                                             or args.connect_timeout != 10.0):
                from strl.cliutil import UserError

                raise UserError("--address, --connect-timeout, --cpus-per-run and --gpus-per-run apply to "
                                "--executor ray")
            check_writable(args.out, folder=True)  # before any work (issue 29)
            from strl.locks import folder_lock

            with folder_lock(args.out, "grid folder"):  # a second grid run in it at once: one line
                run_grid(spec, args.out, args.cache_dir, energy=None if args.no_energy else energy_report_json,
                         device=args.device, precision=args.precision, executor=args.executor,
                         address=args.address, cpus_per_run=args.cpus_per_run, gpus_per_run=args.gpus_per_run,
                         connect_timeout=args.connect_timeout)
            root = args.out
        else:
            root = args.results
        md = render(root, progress=True)  # a bar over its steps: the render takes a minute
        summary = {"report": str(md), "html": str(md.with_suffix(".html"))}
        emit(to_json(summary) if args.format == "json" else f"report: {md}", args.output)
        return 0

    return run_main("strl-reproduce", body)
