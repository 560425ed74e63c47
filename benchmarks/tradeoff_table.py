"""The spike-driven trade-off table of docs/energy.md, from the committed grid results (reports/tradeoff.py).

    .venv/bin/python benchmarks/tradeoff_table.py [--results reports/results]

Prints, for every row of the issue-15 study present (the paper STRL, the spike-driven STRL, the
trained ANN twin and the DT, with (x, y) and with walls observed, and the spike-driven model at
T_s 1 and 2), the seeds, per-step test accuracy, closed-loop success, joules per decision on
cmos45-fp32, cmos45-int8 and Loihi with the ratio to the row's trained twin, and Loihi's host
share of the blocks' energy; then each target with its measured value, and seed 0's ratio to the
twin under every dataflow (reports/results/energy-dataflows). Nothing is measured
here (tests/test_readme_tables.py checks that docs/energy.md holds exactly this output).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from strl.reports.results import load_results  # noqa: E402
from strl.reports.sections import md  # noqa: E402  (table pipes escaped)
from strl.reports.tradeoff import dataflow_ratios, targets, tradeoff_table  # noqa: E402

PROFILES = ("cmos45-fp32", "cmos45-int8", "loihi")


def render(results_dir: Path) -> str:
    r = load_results(results_dir)
    df = tradeoff_table(r)
    if df.empty:
        return "_no study rows in the results_"
    cols = ["model", "observation", "T_s", "seeds", "test acc", "closed-loop success", "twin"]
    cols += [c for p in PROFILES for c in (f"J {p}", f"/ twin {p}")] + ["loihi blocks on host"]
    pricing = sorted({p for p in df["pricing"] if p})
    lines = [f"Priced {'; '.join(pricing)}; `/ twin` against the row's own trained twin.", "",
             md(df[cols])]
    lines += ["", *(f"- {t['target']}: {t['measured']}, "
                    + ("met" if t["met"] else f"missed ({t['gap']})") for t in targets(r))]
    for model in ("sd-causal-walls", "strl-causal-walls"):
        flows = dataflow_ratios(r, model)
        if flows:
            lines.append(f"- {model} against its twin by dataflow (seed 0, both sides under the same terms): "
                         + "; ".join(
                f"{df} " + ", ".join(f"{ratio:.2f}x {p}" for p, ratio in ratios.items() if p in PROFILES)
                for df, ratios in flows.items()))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--results", type=Path, default=ROOT / "reports" / "results")
    print(render(p.parse_args(argv).results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
