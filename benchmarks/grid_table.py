"""The reproduction table of README.md and docs/reproduction.md, computed from the committed grid results.

    .venv/bin/python benchmarks/grid_table.py [--results reports/results]

Prints, per grid row, the seeds run, the per-step test accuracy (mean ± std and range), the
closed-loop success and the paper's figure where it has one; the maze2d rows with their D4RL
score (validation split); the blind baselines; and the training seconds summed over the runs.
Nothing is measured here: every number is a committed file's (tests/test_readme_tables.py
checks that both hold exactly this output).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from strl.reports import tables  # noqa: E402
from strl.reports.results import load_results  # noqa: E402

PAPER = {"strl-causal": "99.64% (STRL)", "strl-bidirectional": "99.64% (STRL)", "dt": "79.82%"}


def render(results_dir: Path) -> str:
    r = load_results(results_dir)
    lines = ["| row | seeds | per-step test accuracy (range) | closed-loop success | paper |", "|---|---|---|---|---|"]
    for m in tables.maze_models(r):
        acc = [x.test["accuracy"] for x in r.runs[m]]
        succ = [x.closed_loop["success_rate"] for x in r.runs[m]]
        lines.append(f"| {m} | {len(acc)} | {tables.fmt(acc, True)} ({tables.spread(acc, True)}) | "
                     f"{tables.fmt(succ, True)} | {PAPER.get(m, '-')} |")
    for m in tables.maze2d_models(r):
        runs = r.runs[m]
        acc = [x.test["accuracy"] for x in runs]
        succ = [x.closed_loop["success_rate"] for x in runs]
        score = tables.fmt([x.closed_loop["normalized_score"] for x in runs])
        lines.append(f"| {m} (val split; D4RL score {score}) | {len(runs)} | {tables.fmt(acc, True)} "
                     f"({tables.spread(acc, True)}) | {tables.fmt(succ, True)} | 99.59% (20 epochs) |")
    b = r.baselines["xy"]
    blind = f"{100 * b['repeat']:.2f}% / {100 * b['table']:.2f}%"
    lines.append(f"| blind: repeat previous action / table P(a \\| x, y, a_prev) | | {blind} | | |")
    secs = [sum(h.get("seconds", 0) for h in x.history) for runs in r.runs.values() for x in runs]
    return "\n".join(lines) + f"\n\ntraining seconds summed over {len(secs)} runs: {sum(secs):.0f} s"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--results", type=Path, default=ROOT / "reports" / "results")
    print(render(p.parse_args(argv).results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
