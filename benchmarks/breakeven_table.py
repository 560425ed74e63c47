"""The break-even block of docs/energy.md: each spiking model of the study against its strongest fair twin
(its own architecture's trained twin priced zero-skip, or its equal-bit QNN twin when cheaper), the
memory sweep and the spike budget, from the committed grid reports (reports/breakeven_study.py:
their counts priced again in memory; nothing measured or written here).

    .venv/bin/python benchmarks/breakeven_table.py [--results reports/results]

tests/test_readme_tables.py checks that docs/energy.md holds exactly this output.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from strl.reports import breakeven_study as bs  # noqa: E402
from strl.reports.results import load_results  # noqa: E402
from strl.reports.sections import md  # noqa: E402  (table pipes escaped)

COLUMNS = ("model", "profile", "twin (zero-skip)", "ratio", "firing rate", "break-even rate", "T_s", "break-even T_s")


def render(results_dir: Path) -> str:
    r = load_results(results_dir)
    rows = bs.breakeven_rows(r)
    if not rows:
        return "_no spiking study rows with a twin in the results_"
    sweep, budgets = bs.memory_sweep(r), bs.spike_budget_rows(r)
    per_token = [row for row in rows if row["dataflow"] == "per-token"]
    table = bs.breakeven_table(r, per_token)[list(COLUMNS)]
    return "\n".join(["Per-token dataflow, monolithic memory, mean over seeds:", "",
                      md(table), "",
                      *bs.breakeven_lines(sweep, rows, budgets)])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--results", type=Path, default=ROOT / "reports" / "results")
    print(render(p.parse_args(argv).results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
