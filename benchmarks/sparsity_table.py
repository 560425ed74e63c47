"""The activity-regularisation blocks (docs/energy.md's summary, the README's headline) from its committed results
(reports/sparsity.py over reports/results/sparsity; nothing measured here).

    .venv/bin/python benchmarks/sparsity_table.py [--results reports/results/sparsity]

tests/test_readme_tables.py checks that docs/energy.md holds exactly this output.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from strl.reports import sparsity  # noqa: E402
from strl.reports.results import load_results  # noqa: E402


def render(results_dir: Path) -> str:
    if not (results_dir / "grid.json").is_file():
        return "_no activity-regularisation study in the results_"
    numbers = sparsity.study_numbers(load_results(results_dir))
    return "\n".join(sparsity.summary_lines(numbers))


def headline(results_dir: Path) -> str:
    """The README's one sentence on the study (sparsity-headline block)."""
    if not (results_dir / "grid.json").is_file():
        return "_no activity-regularisation study in the results_"
    return sparsity.headline(sparsity.study_numbers(load_results(results_dir)))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--results", type=Path, default=ROOT / "reports" / "results" / "sparsity")
    print(render(p.parse_args(argv).results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
