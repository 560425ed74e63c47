"""The trade-off study's pricing sweep and break-even (issue 26), computed in memory from the
committed energy reports' counts (`strl.reports.repricing.repriced`, `strl.energy.breakeven`; no file written):

- memory sweep: each model's joules per decision over its own twin's, the twin priced as an ANN at its
  best (zero-skip: no MAC and no weight row for a zero input), under every memory organisation
  (energy.dataflow.MEMORIES) at one dataflow, both sides alike;
- break-even: per profile and dataflow, the measured firing rate, the rate and the T_s at which the
  model would cost what its twin costs (energy.breakeven's linear spike model, stated there), the
  ratio and the twin, mean over seeds; and the spikes per synapse per inference beside Dampfhoffer's
  0.15-1.38 and Yan's 5.7-6.4% firing rate;
- the ratio to the twin against the firing rate: E(r)/E_twin = (F + (r / r_measured) V) / E_twin
  per seed (F the spike-free joules, V the joules the spikes drive), averaged over seeds: a line that
  crosses 1 at the break-even rate.

The memory sweep's twin is the row's own (`strl.reports.tables.twin_info`: its family's ANN twin when it
has runs, else the paper STRL's, labelled another architecture); the break-even's is the
strongest fair twin, per profile and dataflow the cheaper of that twin and the row's equal-bit QNN twin
(`strl.reports.tables.qnn_twin_of`: 3-bit activations, 8-bit weights) when it has runs. Twin joules are the
mean over the twin's seeds; a model's figures are per seed against that mean, then averaged.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from strl.energy.breakeven import DAMPFHOFFER_SPIKES_PER_SYNAPSE, YAN_RATE_T5, breakeven, spike_budget
from strl.energy.dataflow import MEMORIES
from strl.energy.pricing import Pricing
from strl.energy.report import side_from_report
from strl.reports.repricing import report_profiles, repriced
from strl.reports.results import Results
from strl.reports.tables import ann_energy, mean_std, qnn_twin_of, twin_info, twin_reports

if TYPE_CHECKING:
    from matplotlib.axes import Axes

__all__ = ["SWEEP_MODELS", "BREAKEVEN_DATAFLOWS", "twin_priced", "memory_sweep", "memory_sweep_table",
           "breakeven_rows", "breakeven_table", "spike_budget_rows", "spike_budget_table", "ratio_line",
           "plot_breakeven", "breakeven_lines"]

SWEEP_MODELS = ("sd-causal-walls", "strl-causal-walls")  # the study's two spiking rows with walls observed
BREAKEVEN_DATAFLOWS = ("per-token", "per-op", "none")
ANN = "zero-skip"  # the twin at its best


def _reports(results: Results, model: str) -> list[dict]:
    return [r.energy for r in results.runs.get(model, []) if r.energy]


def twin_priced(results: Results, twin: str, pricing: Pricing) -> dict[str, float]:
    """Per profile, the twin's joules per decision as an ANN (its own network under `pricing.ann`),
    its reports priced again under `pricing`, mean over its seeds."""
    per: dict[str, list[float]] = {}
    for rep in twin_reports(results, twin):
        for p, e in ann_energy(repriced(rep, pricing)).items():
            per.setdefault(p, []).append(e["joules_per_decision"])
    return {p: mean_std(v)[0] for p, v in per.items()}


def memory_sweep(results: Results, models: tuple[str, ...] = SWEEP_MODELS,
                 dataflow: str = "per-token") -> list[dict[str, Any]]:
    """One row per (model, profile): for every memory organisation the model's joules per decision,
    its twin's (zero-skip) and their ratio, mean over the model's seeds (each seed against the twin's
    mean), under `dataflow`."""
    rows = []
    for model in models:
        info, reps = twin_info(results, model), _reports(results, model)
        if not info or not reps:
            continue
        by_profile: dict[str, dict[str, Any]] = {}
        for memory in MEMORIES:
            pricing = Pricing(dataflow, memory, ANN)
            tj = twin_priced(results, info["twin"], pricing)
            for p in reps[0]["energy"]:
                if not tj.get(p):
                    continue
                js = [repriced(rep, pricing)["energy"][p]["joules_per_decision"] for rep in reps]
                row = by_profile.setdefault(p, {"model": model, "twin": info["twin"], "twin_label": info["label"],
                                                "same_architecture": info["same_architecture"], "profile": p,
                                                "dataflow": dataflow, "seeds": len(reps), "memory": {}})
                row["memory"][memory] = {"joules": mean_std(js)[0], "twin_joules": tj[p],
                                         "ratio": mean_std([j / tj[p] for j in js])[0]}
        rows += by_profile.values()
    return rows


def memory_sweep_table(results: Results, rows: list[dict] | None = None) -> pd.DataFrame:
    """`memory_sweep` as a table: per memory organisation the ratio (model J / twin J)."""
    rows = memory_sweep(results) if rows is None else rows
    return pd.DataFrame([{"model": r["model"], "twin (zero-skip)": r["twin_label"], "profile": r["profile"],
                          "dataflow": r["dataflow"], "seeds": r["seeds"],
                          **{m: f"{v['ratio']:.2f} ({v['joules']:.2e} / {v['twin_joules']:.2e} J)"
                             for m, v in r["memory"].items()}} for r in rows])


def _mean_or_none(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def breakeven_rows(results: Results, models: tuple[str, ...] = SWEEP_MODELS,
                   memory: str = "monolithic") -> list[dict[str, Any]]:
    """One row per (model, profile, dataflow of BREAKEVEN_DATAFLOWS): `strl.energy.breakeven.breakeven`
    of each seed's counts against the twin's zero-skip joules under the same dataflow and memory,
    mean over seeds (the break-even rate and T_s over the seeds that have one, and how many do)."""
    rows = []
    for model in models:
        info, reps = twin_info(results, model), _reports(results, model)
        if not info or not reps:
            continue
        candidates = [info["twin"]] + ([q] if (q := qnn_twin_of(results, model)) else [])
        twins = {}
        for df in BREAKEVEN_DATAFLOWS:
            priced = {t: twin_priced(results, t, Pricing(df, memory, ANN)) for t in candidates}
            twins[df] = {}
            for p in priced[info["twin"]]:
                js = [(t, priced[t].get(p)) for t in candidates if priced[t].get(p)]
                if js:
                    t, j = min(js, key=lambda x: x[1])  # the strongest fair twin: the cheaper one
                    twins[df][p] = (f"{t} ({ANN})", j)
        per_seed = []
        for rep in reps:
            profiles, chosen = report_profiles(rep)
            per_seed.append(breakeven(side_from_report(rep), chosen, profiles, Pricing("per-token", memory, ANN),
                                      twins, int(rep["t_steps"])))
        for p in reps[0]["energy"]:
            for df in BREAKEVEN_DATAFLOWS:
                es = [b[p][df] for b in per_seed if df in b.get(p, {})]
                if not es:
                    continue
                get = lambda k, es=es: [e[k] for e in es]  # noqa: E731
                rates = get("firing_rate")
                chosen_twin = es[0]["twin"].removesuffix(f" ({ANN})")
                rows.append({
                    "model": model, "twin": chosen_twin,
                    "twin_label": info["label"] if chosen_twin == info["twin"] else f"{chosen_twin} (equal-bit QNN)",
                    "same_architecture": info["same_architecture"], "profile": p, "dataflow": df, "memory": memory,
                    "seeds": len(es), "twin_joules": es[0]["twin_joules_per_decision"],
                    "joules": mean_std(get("joules_per_decision"))[0], "ratio": mean_std(get("ratio"))[0],
                    "firing_rate": _mean_or_none(rates), "t_steps": es[0]["t_steps"],
                    "breakeven_firing_rate": _mean_or_none(get("breakeven_firing_rate")),
                    "seeds_with_breakeven_rate": sum(v is not None for v in get("breakeven_firing_rate")),
                    "breakeven_t_steps": _mean_or_none(get("breakeven_t_steps")),
                    "seeds_with_breakeven_t_steps": sum(v is not None for v in get("breakeven_t_steps")),
                    # the line of the figure: E(r)/E_twin = a + b r, mean over seeds of the per-seed lines
                    "intercept": mean_std([e["spike_free_joules_per_decision"] / e["twin_joules_per_decision"]
                                           for e in es])[0],
                    "slope": mean_std([e["spike_joules_per_decision"] / e["twin_joules_per_decision"] / r
                                       for e, r in zip(es, rates) if r])[0],
                })
    return rows


def _opt(v: float | None, fmt: str, n: int, seeds: int) -> str:
    if v is None:
        return "none"
    return format(v, fmt) + ("" if n == seeds else f" ({n} of {seeds} seeds)")


def breakeven_table(results: Results, rows: list[dict] | None = None) -> pd.DataFrame:
    """`breakeven_rows` as a table."""
    rows = breakeven_rows(results) if rows is None else rows
    return pd.DataFrame([{
        "model": r["model"], "profile": r["profile"], "dataflow": r["dataflow"], "memory": r["memory"],
        "twin (zero-skip)": r["twin_label"], "twin J": f"{r['twin_joules']:.3e}", "J": f"{r['joules']:.3e}",
        "ratio": f"{r['ratio']:.2f}", "firing rate": f"{r['firing_rate']:.4f}" if r["firing_rate"] is not None else "-",
        "break-even rate": _opt(r["breakeven_firing_rate"], ".4f", r["seeds_with_breakeven_rate"], r["seeds"]),
        "T_s": r["t_steps"],
        "break-even T_s": _opt(r["breakeven_t_steps"], ".2f", r["seeds_with_breakeven_t_steps"], r["seeds"]),
    } for r in rows])


def spike_budget_rows(results: Results, models: tuple[str, ...] = SWEEP_MODELS) -> list[dict[str, Any]]:
    """Per model, the mean over seeds of its firing rate and spikes per synapse per inference
    (`strl.energy.breakeven.spike_budget`), beside Dampfhoffer's range and Yan's break-even rate."""
    out = []
    for model in models:
        reps = _reports(results, model)
        if not reps:
            continue
        budgets = [spike_budget(side_from_report(rep)) for rep in reps]
        out.append({"model": model, "seeds": len(reps),
                    "firing_rate": _mean_or_none([b["firing_rate"] for b in budgets]),
                    "spikes_per_synapse": _mean_or_none([b["spikes_per_synapse_per_inference"] for b in budgets]),
                    "dampfhoffer": DAMPFHOFFER_SPIKES_PER_SYNAPSE, "yan": YAN_RATE_T5})
    return out


def spike_budget_table(rows: list[dict]) -> pd.DataFrame:
    d, y = DAMPFHOFFER_SPIKES_PER_SYNAPSE, YAN_RATE_T5
    return pd.DataFrame([{
        "model": r["model"], "seeds": r["seeds"],
        "firing rate": f"{100 * r['firing_rate']:.2f}%" if r["firing_rate"] is not None else "-",
        "spikes / synapse / inference": f"{r['spikes_per_synapse']:.3f}" if r["spikes_per_synapse"] else "-",
        "Dampfhoffer (SNN competes)": f"{d[0]}-{d[1]}",
        "Yan break-even rate (T = 5 vs 3-bit QNN)": f"{100 * y[0]:.1f}-{100 * y[1]:.1f}%",
    } for r in rows])


def ratio_line(row: dict) -> tuple[float, float, float | None]:
    """(intercept, slope, crossing): the mean ratio to the twin is intercept + slope x firing rate;
    it crosses 1 at `crossing` (None when the spike-free work alone costs the twin or more)."""
    a, b = row["intercept"], row["slope"]
    return a, b, ((1 - a) / b if a < 1 and b > 0 else None)


def plot_breakeven(rows: list[dict], model: str, ax: Axes, dataflow: str = "per-token",
                   hosts: dict[str, str] | None = None) -> Axes:
    """The model's ratio to its twin against the firing rate, one line per profile (`ratio_line`),
    the measured rate marked (circle) and the break-even where a line crosses 1 (cross); `hosts`:
    profile -> the profile pricing its host work, named in the legend (the twin runs there)."""
    mine = [r for r in rows if r["model"] == model and r["dataflow"] == dataflow]
    x = np.linspace(0.0, 1.0, 101)
    for r in mine:
        a, b, cross = ratio_line(r)
        host = f" (twin at {h} host prices)" if (h := (hosts or {}).get(r["profile"])) else ""
        (line,) = ax.plot(x, a + b * x, label=r["profile"] + host)
        if r["firing_rate"] is not None:
            ax.plot([r["firing_rate"]], [a + b * r["firing_rate"]], "o", color=line.get_color())
        if cross is not None and cross <= 1:
            ax.plot([cross], [1.0], "x", color=line.get_color(), markersize=9)
    ax.plot([], [], "o", color="gray", label="measured rate (mean over seeds)")
    ax.plot([], [], "x", color="gray", markersize=9, label="break-even (crosses 1)")
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.set_xlim(0, 1)
    ax.set_ylim(bottom=0)
    ax.set_xlabel("mean firing rate (spikes per neuron per micro-step)")
    ax.set_ylabel("J per decision / twin's J (zero-skip)")
    twin = mine[0]["twin_label"] if mine else "-"
    memory = mine[0]["memory"] if mine else "-"
    ax.set_title(f"{model} against {twin}: {dataflow}, {memory} memory", fontsize=9)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return ax


def breakeven_lines(sweep: list[dict], rows: list[dict], budgets: list[dict]) -> list[str]:
    """The sentences of the sweep, the break-even and the spike budget, from their numbers."""
    lines = []
    for model in dict.fromkeys(r["model"] for r in rows):
        mine = [r for r in rows if r["model"] == model and r["dataflow"] == "per-token"]
        if not mine:
            continue
        r0 = mine[0]
        parts = []
        for r in mine:
            text = f"on {r['profile']} it costs {r['ratio']:.2f}x {r['twin_label']}"
            if r["breakeven_firing_rate"] is not None and r["firing_rate"] is not None:
                side = "below" if r["firing_rate"] < r["breakeven_firing_rate"] else "above"
                text += (f" (fires at {r['firing_rate']:.3f}, {side} the break-even rate "
                         f"{r['breakeven_firing_rate']:.3f}")
            else:
                text += (f" (no firing rate breaks even: the spike-free work alone costs "
                         f"{r['intercept']:.2f}x the twin")
            if r["breakeven_t_steps"] is not None:
                text += f"; break-even T_s {r['breakeven_t_steps']:.2f} against its {r['t_steps']}"
            parts.append(text + ")")
        lines.append(f"- {model} against its strongest fair twin, priced zero-skip (per-token, {r0['memory']} memory, "
                     f"mean over {r0['seeds']} seeds): " + "; ".join(parts) + ".")
    for model in dict.fromkeys(r["model"] for r in sweep):
        mine = [r for r in sweep if r["model"] == model]
        parts = []
        for r in mine:
            ratios = {m: v["ratio"] for m, v in r["memory"].items()}
            lo, hi = min(ratios, key=ratios.get), max(ratios, key=ratios.get)
            cheap = [m for m, v in ratios.items() if v < 1]
            dear = [m for m, v in ratios.items() if v >= 1]
            flips = (", cheaper than the twin under every memory" if not dear else
                     ", not cheaper than the twin under any memory" if not cheap else
                     f", cheaper than the twin under {', '.join(cheap)} and not under {', '.join(dear)}")
            parts.append(f"{r['profile']} {ratios[lo]:.2f}x ({lo}) to {ratios[hi]:.2f}x ({hi}){flips}")
        if parts:
            lines.append(f"- The memory organisation moves {model}'s ratio to {mine[0]['twin_label']} "
                         f"({mine[0]['dataflow']}): " + "; ".join(parts) + ".")
    d, y = DAMPFHOFFER_SPIKES_PER_SYNAPSE, YAN_RATE_T5
    for b in budgets:
        sps, rate = b["spikes_per_synapse"], b["firing_rate"]
        if sps is None or rate is None:
            continue
        where = "inside" if d[0] <= sps <= d[1] else "above" if sps > d[1] else "below"
        lines.append(f"- {b['model']} delivers {sps:.2f} spikes per synapse per inference, {where} the "
                     f"{d[0]}-{d[1]} where Dampfhoffer et al. find SNNs compete with an ANN at its best, and fires at "
                     f"{100 * rate:.1f}%, {'above' if rate > y[1] else 'within or below'} the "
                     f"{100 * y[0]:.1f}-{100 * y[1]:.1f}% that Yan et al. put as the break-even of a T = 5 SNN "
                     "against a 3-bit QNN.")
    return lines
