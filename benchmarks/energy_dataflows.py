"""The README's energy-by-dataflow table: STRL, its trained ANN twin and the DT of the reproduction
grid, counted once and priced under every dataflow of energy/dataflow.py.

    .venv/bin/python benchmarks/energy_dataflows.py [--results reports/results] [--seed 0] [--out reports/results/energy-dataflows]

For each dataflow (per-token, per-op, none) it writes `<out>/<dataflow>/<model>/seed<k>/energy.json`
(`strl-energy report best.pt --dataflow D --max-trajectories 200 --format json` of the grid's
checkpoint, which must be present: checkpoints are not committed, `strl-reproduce run` rebuilds
them) and prints, per profile, each model's joules per decision and STRL's ratio to the twin and
to the DT, with the three test accuracies. A present energy.json is not recomputed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from energy.costs import load_profiles, resolve  # noqa: E402
from energy.report import build_report  # noqa: E402
from strl.files import write_json  # noqa: E402

DATAFLOWS = ("per-token", "per-op", "none")
MODELS = ("strl-causal", "ann", "dt")
PROFILES = ("cmos45-fp32", "cmos45-int8", "loihi", "truenorth")


def report(results: Path, out: Path, dataflow: str, model: str, seed: int, cache_dir: Path | None) -> dict:
    path = out / dataflow / model / f"seed{seed}" / "energy.json"
    if not path.is_file():
        ckpt = results / model / f"seed{seed}" / "best.pt"
        if not ckpt.is_file():
            raise SystemExit(f"error: {ckpt} is missing (run strl-reproduce run first)")
        profiles = load_profiles()
        rep = build_report(ckpt, None, profiles, resolve(None, profiles), max_trajectories=200, cache_dir=cache_dir, dataflow=dataflow)
        write_json(path, rep.to_dict())
    return json.loads(path.read_text())


def _joules(rep: dict, profile: str, as_ann: bool) -> float:
    """A model's joules per decision; an ANN's on a neuromorphic profile is its host-priced figure."""
    e = rep["ann_baseline"]["dense_same_network"]["energy"] if as_ann else rep["energy"]
    return e[profile]["joules_per_decision"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--results", type=Path, default=ROOT / "reports" / "results")
    p.add_argument("--out", type=Path, default=ROOT / "reports" / "results" / "energy-dataflows")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cache-dir", type=Path, default=None)
    args = p.parse_args(argv)
    acc = {m: json.loads((args.results / m / f"seed{args.seed}" / "test_metrics.json").read_text())["test"]["accuracy"] for m in MODELS}
    print(f"seed {args.seed}; test accuracy: " + ", ".join(f"{m} {100 * a:.2f}%" for m, a in acc.items()))
    print("\n| dataflow | profile | STRL J/decision | trained twin | DT | STRL / twin | STRL / DT |\n|---|---|---|---|---|---|---|")
    for df in DATAFLOWS:
        reps = {m: report(args.results, args.out, df, m, args.seed, args.cache_dir) for m in MODELS}
        for prof in PROFILES:
            s, t, d = _joules(reps["strl-causal"], prof, False), _joules(reps["ann"], prof, True), _joules(reps["dt"], prof, True)
            print(f"| {df} | {prof} | {s:.3e} | {t:.3e} | {d:.3e} | {s / t:.2f} | {s / d:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
