"""The energy table of docs/energy.md, computed from the committed energy reports of the reproduction grid.

    .venv/bin/python benchmarks/energy_table.py [--results reports/results] [--model strl-causal] [--baseline dt]
        [--twin ann]

Reads `<results>/<model>/seed*/energy.json` and `<results>/<baseline>/seed*/energy.json` (what
`strl-reproduce run` writes: `strl-energy report best.pt --split test --max-trajectories 200
--format json` per run) and prints, per profile, the mean over seeds of: joules per decision, the
host share, the same network priced as a dense ANN (ratio of means, as the reproduction report's
energy table), the trained ANN twin's joules per decision and the baseline's, each priced as an ANN
at its best (`strl.reports.tables.ann_energy`: zero-skipped where its reports were priced so, else dense;
on a neuromorphic profile, on its host), and the ratios, with the pricing (dataflow, memory, ANN)
named, each model's test accuracy
(`test_metrics.json`), and the SNN papers' formula (`literature`, energy/literature.py) beside
the honest count; then the facts docs/energy.md's
energy paragraph cites (trajectories, decisions, firing rate, MACs per decision, the share of
the fp32 energy that NeuroBench does not see). Nothing is measured here: every number is a
committed file's, so the figures of docs/energy.md can be checked against those files with one command.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from strl.reports.tables import ann_energy, ann_pricing, pricing_label  # noqa: E402

PROFILES = ("cmos45-fp32", "cmos45-int8", "loihi", "truenorth")
# Work NeuroBench's hooks do not see (docs/energy.md, "Against NeuroBench"): attention
# products (Q K^T, softmax x V), adds (residuals, biases, embedding sums) and nonlinear ops
# (softmax, scaling, LayerNorm, the mean over micro-steps).
UNSEEN_BY_NEUROBENCH = ("ac_attention", "add", "nonlinear")


def _reports(results: Path, model: str) -> list[dict]:
    paths = sorted((results / model).glob("seed*/energy.json"))
    if not paths:
        raise SystemExit(f"error: no {results / model}/seed*/energy.json")
    return [json.loads(p.read_text()) for p in paths]


def _mean(xs: list[float]) -> float:
    return statistics.fmean(xs)


def _accuracy(results: Path, model: str) -> float:
    return _mean([json.loads(p.read_text())["test"]["accuracy"]
                  for p in sorted((results / model).glob("seed*/test_metrics.json"))])


def table(results: Path, model: str, baseline: str, twin: str = "ann") -> dict:
    ours, base, tw = _reports(results, model), _reports(results, baseline), _reports(results, twin)
    rows = []
    for prof in PROFILES:
        j = _mean([r["energy"][prof]["joules_per_decision"] for r in ours])
        host = _mean([r["energy"][prof]["joules_host"] / r["energy"][prof]["joules_total"] for r in ours])
        ann = _mean([r["ann_baseline"]["dense_same_network"]["energy"][prof]["joules_per_decision"] for r in ours])
        priced_on = ours[0]["ann_baseline"]["dense_same_network"]["energy"][prof].get("priced_on", prof)
        # as an ANN
        b = _mean([ann_energy(r)[prof]["joules_per_decision"] for r in base])
        t = _mean([ann_energy(r)[prof]["joules_per_decision"] for r in tw])
        rows.append({"profile": prof, "j_per_decision": j, "host_share": host, "dense_ann_j_per_decision": ann,
                     "dense_ann_priced_on": priced_on, "over_dense_ann": j / ann,
                     "twin_j_per_decision": t, "over_twin": j / t,
                     "baseline_j_per_decision": b, "over_baseline": j / b})
    lit = _mean([r["literature"]["joules_per_decision"] for r in ours])
    lit_twin = _mean([r["literature"]["ann_joules_per_decision"] for r in tw])
    lit_base = _mean([r["literature"]["ann_joules_per_decision"] for r in base])
    fp32 = [r["energy"]["cmos45-fp32"] for r in ours]
    unseen = _mean([sum(e["breakdown"][k]["joules"] for k in UNSEEN_BY_NEUROBENCH) / e["joules_total"] for e in fp32])
    return {
        "model": model, "baseline": baseline, "twin": twin, "seeds": len(ours), "baseline_seeds": len(base),
        "twin_seeds": len(tw),
        "accuracy": {m: _accuracy(results, m) for m in (model, twin, baseline)},
        "dataflow": ours[0].get("dataflow", {}).get("name"), "pricing": pricing_label(ours + tw + base),
        "twin_ann_pricing": "/".join(dict.fromkeys(ann_pricing(r) for r in tw)),
        "baseline_ann_pricing": "/".join(dict.fromkeys(ann_pricing(r) for r in base)),
        "literature": {"formula": ours[0]["literature"]["formula"], "j_per_decision": lit, "over_twin": lit / lit_twin,
                       "over_baseline": lit / lit_base},
        "files": [str(p.relative_to(ROOT) if p.is_relative_to(ROOT) else p)
                  for m in (model, twin, baseline) for p in sorted((results / m).glob("seed*/energy.json"))],
        "split": ours[0]["split"], "trajectories": sorted({r["trajectories"] for r in ours}),
        "decisions": sorted({r["tokens"] for r in ours}), "model_config": ours[0]["model"],
        "firing_rate": _mean([r["totals"]["firing_rate"] for r in ours]),
        "firing_rate_by_seed": [r["totals"]["firing_rate"] for r in ours],
        "mac_per_decision": _mean([r["per_decision"]["mac"] for r in ours]),
        "dense_ann_mac_per_decision": _mean([r["ann_baseline"]["dense_same_network"]["counts"]["mac"] / r["tokens"]
                                             for r in ours]),
        "fp32_share_unseen_by_neurobench": unseen,
        "rows": rows,
    }


def render(t: dict) -> str:
    acc = t["accuracy"]
    lines = [f"{t['model']} ({100 * acc[t['model']]:.2f}% test accuracy) vs the same network as a dense ANN "
             f"(untrained), the trained ANN twin {t['twin']} ({100 * acc[t['twin']]:.2f}%) and {t['baseline']} "
             f"({100 * acc[t['baseline']]:.2f}%), mean over {t['seeds']}/{t['twin_seeds']}/{t['baseline_seeds']} seeds "
             f"({t['split']} split, {'/'.join(map(str, t['trajectories']))} trajectories, "
             f"{'/'.join(f'{d:,}' for d in t['decisions'])} decisions per seed; firing rate {t['firing_rate']:.3f}; "
             f"{t['pricing']})", "",
             "| profile | STRL J/decision | host share | same net as dense ANN | STRL / dense ANN | "
             f"trained twin ({t['twin_ann_pricing']}) | STRL / twin | DT ({t['baseline_ann_pricing']}) | STRL / DT |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in t["rows"]:
        host = "" if r["dense_ann_priced_on"] == r["profile"] else f" ({r['dense_ann_priced_on'].split('-')[-1]} host)"
        lines.append(f"| {r['profile']} | {r['j_per_decision']:.3e} | {100 * r['host_share']:.0f}% | "
                     f"{r['dense_ann_j_per_decision']:.3e}{host} | {r['over_dense_ann']:.2f} | "
                     f"{r['twin_j_per_decision']:.3e}{host} | {r['over_twin']:.2f} | "
                     f"{r['baseline_j_per_decision']:.3e} | {r['over_baseline']:.2f} |")
    lit = t["literature"]
    lines += ["", f"the SNN papers' convention ({lit['formula']}): STRL {lit['j_per_decision']:.3e} J/decision, "
                  f"{lit['over_twin']:.2f}x the twin and {lit['over_baseline']:.2f}x the DT by the same formula"]
    ratios = [r["over_dense_ann"] for r in t["rows"]]
    lines += ["", f"STRL / dense ANN: {min(ratios):.2f}x to {max(ratios):.2f}x; MACs per decision "
                  f"{t['mac_per_decision']:,.0f} against the dense ANN's {t['dense_ann_mac_per_decision']:,.0f}; share "
                  f"of the fp32 energy NeuroBench does not see {100 * t['fp32_share_unseen_by_neurobench']:.1f}%",
              "files: " + ", ".join(t["files"])]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--results", type=Path, default=ROOT / "reports" / "results")
    p.add_argument("--model", default="strl-causal")
    p.add_argument("--baseline", default="dt")
    p.add_argument("--twin", default="ann", help="the trained ANN twin's grid row")
    p.add_argument("--format", choices=["md", "json"], default="md")
    args = p.parse_args(argv)
    t = table(args.results, args.model, args.baseline, args.twin)
    print(json.dumps(t, indent=2) if args.format == "json" else render(t))
    return 0


if __name__ == "__main__":
    sys.exit(main())
