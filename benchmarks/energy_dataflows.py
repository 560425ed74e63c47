"""The energy-by-dataflow tables of docs/energy.md: STRL, its trained ANN twin and the DT, counted once and
priced under every dataflow of energy/dataflow.py.

    .venv/bin/python benchmarks/energy_dataflows.py [--results reports/results] [--seed 0]
        [--out reports/results/energy-dataflows]
    .venv/bin/python benchmarks/energy_dataflows.py --run-dir runs/demo      # the `make run` checkpoints

Two layouts: the reproduction grid's (`<results>/<model>/seed<k>/best.pt`, reports written to
`<out>/<dataflow>/<model>/seed<k>/energy.json`) or, with `--run-dir`, `make run`'s
(`<run-dir>/<model>/best.pt`, reports written to `<run-dir>/energy/dataflows/<dataflow>/<model>.json`).
Each report is `strl-energy report best.pt --dataflow D --max-trajectories 200 --format json`
of a checkpoint that must be present (checkpoints are not committed: `strl-reproduce run` or
`make run` rebuilds them); a present report is not recomputed. It prints each model's test
accuracy and closed-loop success, then, per dataflow and profile, each model's joules per
decision and STRL's ratio to the twin and to the DT (the twin and the DT priced as ANNs: on a
neuromorphic profile, on its fp32 host), and the SNN papers' formula (energy/literature.py) for STRL.
`--study` also writes the reports of every trade-off study row (reports/tradeoff.py) whose
checkpoint is present, which the rendered reproduction report tabulates.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from strl.energy.costs import load_profiles, resolve  # noqa: E402
from strl.energy.report import build_report  # noqa: E402
from strl.files import write_json  # noqa: E402

DATAFLOWS = ("per-token", "per-op", "none")
MODELS = ("strl-causal", "ann", "dt")
PROFILES = ("cmos45-fp32", "cmos45-int8", "loihi", "truenorth")


class Layout:
    """Where a model's checkpoint, test metrics and per-dataflow report live."""

    def __init__(self, results: Path, out: Path, seed: int, run_dir: Path | None) -> None:
        self.results, self.out, self.seed, self.run_dir = results, out, seed, run_dir

    def model_dir(self, model: str) -> Path:
        return self.run_dir / model if self.run_dir else self.results / model / f"seed{self.seed}"

    def report_path(self, dataflow: str, model: str) -> Path:
        if self.run_dir:
            return self.run_dir / "energy" / "dataflows" / dataflow / f"{model}.json"
        return self.out / dataflow / model / f"seed{self.seed}" / "energy.json"

    def describe(self) -> str:
        where = self.run_dir or self.results
        where = where.resolve().relative_to(ROOT) if where.resolve().is_relative_to(ROOT) else where
        return f"the `make run` checkpoints in {where}" if self.run_dir else f"seed {self.seed} of {where}"


def report(layout: Layout, dataflow: str, model: str, cache_dir: Path | None) -> dict:
    path = layout.report_path(dataflow, model)
    if not path.is_file():
        ckpt = layout.model_dir(model) / "best.pt"
        if not ckpt.is_file():
            raise SystemExit(f"error: {ckpt} is missing (run strl-reproduce run or make run first)")
        profiles = load_profiles()
        rep = build_report(ckpt, None, profiles, resolve(None, profiles), max_trajectories=200,
                           cache_dir=cache_dir, dataflow=dataflow)
        write_json(path, rep.to_dict())
    return json.loads(path.read_text())


def _joules(rep: dict, profile: str, as_ann: bool) -> float:
    """A model's joules per decision; an ANN's as its report prices an ANN (zero-skip: an exact-zero
    input costs no MAC and no weight row; on a neuromorphic profile, its host-priced figure)."""
    from strl.reports.tables import ann_energy

    e = ann_energy(rep) if as_ann else rep["energy"]
    return e[profile]["joules_per_decision"]


def _pricing(rep: dict) -> str:
    from strl.reports.tables import ann_pricing

    memory = rep.get("pricing", {}).get("memory", "monolithic")
    return f"{memory} memory, twin and DT priced {ann_pricing(rep)}"


def _policy(layout: Layout, model: str) -> str:
    test = json.loads((layout.model_dir(model) / "test_metrics.json").read_text())
    return (f"{model} {100 * test['test']['accuracy']:.2f}% "
            f"({100 * test['closed_loop']['success_rate']:.0f}% closed loop)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--results", type=Path, default=ROOT / "reports" / "results")
    p.add_argument("--out", type=Path, default=ROOT / "reports" / "results" / "energy-dataflows")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--run-dir", type=Path, default=None, help="a `make run` folder (runs/demo) instead of the grid's")
    p.add_argument("--cache-dir", type=Path, default=None)
    p.add_argument("--study", action="store_true",
                   help="also write the reports of every row of the trade-off study (reports.tradeoff.STUDY) whose "
                        "checkpoint is present")
    args = p.parse_args(argv)
    layout = Layout(args.results, args.out, args.seed, args.run_dir)
    cache = args.cache_dir or (args.run_dir / "cache" if args.run_dir else None)
    if args.study and not args.run_dir:
        from strl.reports.tradeoff import STUDY

        for model in (m for m in STUDY if (layout.model_dir(m) / "best.pt").is_file()
                      or (layout.report_path("none", m)).is_file()):
            for df in DATAFLOWS:
                report(layout, df, model, cache)
            print(f"{model}: reports under {args.out}/<dataflow>/{model}/seed{args.seed}/", file=sys.stderr)
    print(f"{layout.describe()}; test accuracy (closed-loop success): " + ", ".join(_policy(layout, m) for m in MODELS)
          + f"; {_pricing(report(layout, DATAFLOWS[0], 'ann', cache))}")
    print("\n| dataflow | profile | STRL J/decision | trained twin | DT | STRL / twin | STRL / DT "
          "|\n|---|---|---|---|---|---|---|")
    for df in DATAFLOWS:
        reps = {m: report(layout, df, m, cache) for m in MODELS}
        for prof in PROFILES:
            s, t, d = (_joules(reps["strl-causal"], prof, False), _joules(reps["ann"], prof, True),
                       _joules(reps["dt"], prof, True))
            print(f"| {df} | {prof} | {s:.3e} | {t:.3e} | {d:.3e} | {s / t:.2f} | {s / d:.2f} |")
    lit = {m: report(layout, "none", m, cache)["literature"] for m in MODELS}
    ours = lit["strl-causal"]["joules_per_decision"]
    print(f"\nthe SNN papers' convention ({lit['strl-causal']['formula']}): STRL {ours:.3e} J/decision, "
          f"{ours / lit['ann']['ann_joules_per_decision']:.2f}x the twin and "
          f"{ours / lit['dt']['ann_joules_per_decision']:.2f}x the DT by the same formula (an ANN: E_MAC x FLOPs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
