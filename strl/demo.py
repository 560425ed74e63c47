"""The main job behind `make run`: a small maze dataset, tiny STRL (causal and bidirectional),
its trained ANN twin (ReLU, one pass: the energy baseline) and tiny DT trained and evaluated,
and a side-by-side table; everything under --out."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Sequence

from strl.cli import summary_row
from strl.cliutil import HelpFormatter, render_table
from strl.config import get_preset
from strl.data import load_or_build
from strl.families import run_config
from strl.files import write_json
from strl.train import train

__all__ = ["main", "MODELS"]

MODELS: dict[str, dict[str, str]] = {
    "strl-causal": {"kind": "strl", "attention": "causal"},
    "strl-bidirectional": {"kind": "strl", "attention": "bidirectional"},
    "ann": {"kind": "ann", "attention": "causal"},
    "dt": {"kind": "dt", "attention": "causal"},
}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m strl.demo", description=__doc__, formatter_class=HelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/demo"),
                   help="folder of everything it writes: the dataset cache, a run folder per model, summary.json")
    p.add_argument("--preset", default="tiny", help="tiny | small | cpu | paper: the size of data and models")
    args = p.parse_args(argv)
    preset = get_preset(args.preset)
    t0 = time.perf_counter()
    dataset, path = load_or_build(preset.data, args.out / "cache", progress=True)
    print(f"dataset: {path} ({len(dataset.trajectories)} mazes)", file=sys.stderr)
    rows = []
    for name, over in MODELS.items():
        run = run_config(args.preset, **over)
        result = train(run.model, run.data, run.train, args.out / name, dataset=dataset)
        rows.append({**summary_row(name, result.test), "checkpoint": str(result.best)})
    write_json(args.out / "summary.json", rows)
    print(render_table(f"{args.preset} preset: test split and closed loop", rows))
    print(f"everything is under {args.out}/ (summary.json, <model>/best.pt, metrics.csv); "
          f"{time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
