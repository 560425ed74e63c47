"""`strl-energy report CKPT`: count a checkpoint's ops over a split, price them per hardware profile,
print per-layer rows and the totals per profile beside the ANN baselines (thin: parse, call, print)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Sequence

from strl.cliutil import COUNT, add_batch_size, add_cache_dir, add_device, add_split, emit, make_parser, run_main

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    from strl.energy.render import FORMATS

    p = make_parser("strl-energy", "Energy accounting for strl checkpoints (docs/energy.md).", formats=FORMATS)
    from strl.energy.dataflow import DATAFLOWS, MEMORIES
    from strl.energy.pricing import ANN_PRICINGS

    p.add_argument("command", choices=["report", "reprice"],
                   help="report: count a checkpoint, price and compare; reprice: price a saved JSON report's "
                        "counts again under other assumptions (no checkpoint or data needed)")
    p.add_argument("checkpoint", type=Path, help="report: an STRL or DT checkpoint (best.pt); reprice: a report JSON")
    add_split(p, "the split of the checkpoint's own data to count over")
    p.add_argument("--max-trajectories", type=COUNT, default=None,
                   help="count only the first N trajectories of the split")
    p.add_argument("--profile", action="append", default=None, metavar="NAME",
                   help="price on this profile (repeatable; default: all built-in and user profiles)")
    p.add_argument("--profile-file", action="append", default=[], type=Path, metavar="TOML",
                   help="add the profiles of this TOML file (layout of energy/data/profiles.toml)")
    p.add_argument("--baseline", type=Path, default=None,
                   help="an ANN checkpoint to compare against: the model's own twin (strl-train --model ann with "
                        "the model's --variant)")
    p.add_argument("--allow-other-twin", action="store_true",
                   help="accept a baseline of another architecture (e.g. the DT against STRL), labelled in the report")
    p.add_argument("--plots", type=Path, default=None, metavar="DIR",
                   help="write PNG plots into this folder; with --format html the page embeds them, so DIR must lie "
                        "inside the page's folder (that of -o, else the current one)")
    add_batch_size(p, 64, "trajectories per forward pass (counts do not depend on it)")
    p.add_argument("--dataflow", choices=list(DATAFLOWS), default="per-token",
                   help="weight reads (energy/dataflow.py): once per token, reused over the micro-steps (default); per "
                        "synaptic op; none (compute only); or the profile's own price")
    p.add_argument("--memory", choices=list(MEMORIES), default="monolithic",
                   help="where the weights live, both sides alike (energy/dataflow.py): one SRAM sized to them "
                        "(default), 32 KB or 8 KB banks, or resident in PE-local storage")
    p.add_argument("--ann-pricing", choices=list(ANN_PRICINGS), default="zero-skip",
                   help="an ANN's MACs: zero-skip (an exact-zero input costs no MAC and no weight row; default, the "
                        "ANN at its best) or dense (every synaptic op a MAC)")
    add_cache_dir(p)
    add_device(p)
    args = p.parse_args(argv)

    def body() -> int:
        from strl.cliutil import UserError, check_output, check_writable
        from strl.energy.costs import load_profiles, resolve
        from strl.energy.pricing import Pricing
        from strl.energy.render import render
        from strl.energy.report import build_report, reprice

        if args.batch_size < 1:
            raise UserError(f"--batch-size must be >= 1, got {args.batch_size}")
        check_output(args.output, args.force, args.checkpoint, args.baseline, *args.profile_file)
        check_writable(args.plots, folder=True)  # the plots' folder too, before any counting (issue 29)
        page_dir = (args.output.parent if args.output is not None else Path.cwd()).resolve()
        if args.plots is not None and args.format == "html":
            _inside(args.plots, page_dir)
        profiles = load_profiles(args.profile_file)
        chosen = resolve(args.profile, profiles)
        if args.command == "reprice":
            if args.baseline is not None:
                raise UserError("reprice prices the counts a report holds: --baseline needs strl-energy report")
            pricing = Pricing(args.dataflow, args.memory, args.ann_pricing)
            report = reprice(_read_report(args.checkpoint), profiles, chosen, pricing, label=str(args.checkpoint))
        else:
            report = build_report(args.checkpoint, args.split, profiles, chosen, baseline=args.baseline,
                                  max_trajectories=args.max_trajectories, batch_size=args.batch_size,
                                  cache_dir=args.cache_dir, progress=True, device=args.device,
                                  dataflow=args.dataflow, memory=args.memory, ann_pricing=args.ann_pricing,
                                  allow_other_twin=args.allow_other_twin)
        plots = []
        if args.plots is not None:  # before the page, which embeds them
            from strl.energy.plots import write_plots

            plots = write_plots(report, args.plots)
            for path in plots:
                print(f"strl-energy: wrote {path}", file=sys.stderr)
        images = [_inside(path, page_dir) for path in plots] if args.format == "html" else []
        emit(render(report, args.format, images), args.output)
        return 0

    return run_main("strl-energy", body)


def _inside(path: Path, page_dir: Path) -> str:
    """`path` relative to the HTML page's folder (the page links it so), or a one-line error when it
    lies outside that folder."""
    import os

    from strl.cliutil import UserError

    rel = Path(os.path.relpath(Path(path).resolve(), page_dir))
    if rel.parts[:1] == ("..",):
        raise UserError(f"--plots {path}: with --format html the plots must lie inside the page's folder "
                        f"({page_dir}), which links them by relative path")
    return rel.as_posix()


def _read_report(path: Path) -> dict:
    """A saved JSON energy report whose counts can be priced again, bounded and checked against its
    schema (strl.energy.schema): a hand-edited one is refused in one line naming the file and the field."""
    from strl.energy.schema import load_report

    return load_report(path, counted=True)


if __name__ == "__main__":
    raise SystemExit(main())
