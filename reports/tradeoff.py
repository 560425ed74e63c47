"""The accuracy-energy trade-off study of issue 15: the paper's STRL, the spike-driven STRL
(strl/spike_driven.py), each one's trained ANN twin and the DT, side by side per observation, with
the spike-driven model's micro-step sweep, the targets it is held to, and the Pareto points
(joules per decision against closed-loop success); and (issue 26) the memory sweep and the
break-even against each model's own twin (reports/breakeven_study.py).

Pricing, as everywhere in the report: a spiking model at its own counts on each profile; the
twins and the DT as ANNs at their best (`strl.reports.tables.ann_energy`: their network zero-skipped
where the report was priced so, else dense; on a neuromorphic profile, their work on its fp32
host), all under the same dataflow and memory. Each spiking row is compared with its own
architecture's twin (`strl.reports.tables.twin_info`: the spike-driven STRL's `ann-sd*`, the paper
STRL's `ann*`; a spike-driven row falls back to the paper STRL's twin, labelled, while its own
has no runs). Targets (issue 15): the spike-driven STRL at <= 0.5x the twin's joules on
cmos45-fp32 and cmos45-int8, per-step accuracy within 1 point and closed-loop success within 5
points of the paper STRL with walls observed, and on Loihi a host share of the blocks' energy under 10%.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import pandas as pd

from strl.reports import breakeven_study, schema
from strl.reports.plots import UJ_PER_J, host_note, host_of
from strl.reports.results import Results
from strl.reports.sections import Section, acc, figure, label_points, md, pct, success
from strl.reports.tables import ann_energy, fmt, mean_std, pricing_label, twin_info, twin_of

if TYPE_CHECKING:
    from matplotlib.axes import Axes

__all__ = ["STUDY", "TARGETS", "spiking", "t_steps", "model_joules", "blocks_host_share",
           "host_layers", "tradeoff_table", "pricing_parts",
           "targets", "pareto_points", "dataflow_table", "dataflow_ratios", "plot_pareto", "tradeoff_text", "SECTION"]

# per observation: the paper STRL, the spike-driven STRL, their twins, the DT; then the T_s sweep
STUDY = ("strl-causal", "sd-causal", "ann", "ann-sd", "dt",
         "strl-causal-walls", "sd-causal-walls", "ann-walls", "ann-sd-walls", "qnn-walls", "qnn-sd-walls", "dt-walls",
         "sd-causal-walls-t1", "sd-causal-walls-t2")
TARGETS = {"over_twin": 0.5, "accuracy_points": 1.0, "success_points": 5.0, "loihi_blocks_host_share": 0.10}
COST_PROFILES = ("cmos45-fp32", "cmos45-int8")  # the ones the 0.5x target names


def _spec(results: Results, model: str) -> dict:
    return results.grid["models"].get(model, {})


def spiking(results: Results, model: str) -> bool:
    from strl.families import FAMILIES

    fam = FAMILIES.get(_spec(results, model).get("kind", ""))
    return fam is not None and fam.spiking


def t_steps(results: Results, model: str) -> int | None:
    spec = _spec(results, model)
    if not spiking(results, model):
        return None
    return int(spec.get("model", {}).get("t_steps", results.grid["model_config"]["t_steps"]))


def _energy(results: Results, model: str, report: dict) -> dict:
    """A report's per-profile energy as the comparison prices it (spiking: own; ANN, DT: as an ANN at
    its best, `ann_energy`)."""
    return report["energy"] if spiking(results, model) else ann_energy(report)


def model_joules(results: Results, model: str, profile: str) -> float | None:
    """Mean joules per decision over the seeds' energy reports."""
    vals = [_energy(results, model, r.energy)[profile]["joules_per_decision"] for r in results.runs.get(model, [])
            if r.energy and profile in _energy(results, model, r.energy)]
    return mean_std(vals)[0] if vals else None


def _block_layers(report: dict) -> list[dict]:
    return [layer for layer in report.get("layers", []) if layer["name"].startswith("blocks.")]


def blocks_host_share(report: dict, profile: str = "loihi") -> float | None:
    """Share of the blocks' energy on `profile` spent on the host (placement host, or graded: a
    binary-spike chip runs a real-fed layer on the host), from the report's per-layer figures."""
    layers = _block_layers(report)
    total = sum(layer["energy_joules"].get(profile, 0.0) for layer in layers)
    host = sum(layer["energy_joules"].get(profile, 0.0) for layer in layers
               if layer.get("placement") in ("host", "graded"))
    return host / total if total else None


def host_layers(report: dict, profile: str = "loihi") -> list[tuple[str, str, float]]:
    """(layer, kind, share of the model's energy on `profile`) of every host or graded layer with energy."""
    total = report["energy"][profile]["joules_total"]
    rows = [(layer["name"], layer["kind"], layer["energy_joules"].get(profile, 0.0) / total)
            for layer in report.get("layers", [])
            if layer.get("placement") in ("host", "graded") and layer["energy_joules"].get(profile, 0.0) > 0]
    return sorted(rows, key=lambda r: -r[2])


def _profiles(results: Results) -> list[str]:
    return list(dict.fromkeys(p for runs in results.runs.values() for r in runs if r.energy
                              for p in r.energy["energy"]))


def tradeoff_table(results: Results) -> pd.DataFrame:
    """One row per study model present: observation, T_s, accuracy, closed loop, joules per
    decision on every profile and the ratio to its trained twin (named, with whether it shares the
    model's architecture), the pricing, and Loihi's blocks host share."""
    rows = []
    for model in (m for m in STUDY if results.runs.get(m)):
        runs, spec = results.runs[model], _spec(results, model)
        info = twin_info(results, model) if spiking(results, model) else None
        twin = info["twin"] if info else None
        row = {"model": model, "observation": spec.get("obs", "-"), "T_s": t_steps(results, model) or "-",
               "seeds": len(runs), "test acc": fmt([r.test["accuracy"] for r in runs], True),
               "closed-loop success": fmt([r.closed_loop["success_rate"] for r in runs], True),
               "twin": info["label"] if info else "-",
               "pricing": pricing_label([r.energy for r in runs if r.energy])}
        for p in _profiles(results):
            j = model_joules(results, model, p)
            tj = model_joules(results, twin, p) if twin else None
            row[f"J {p}"] = f"{j:.3e}" if j else "-"
            row[f"/ twin {p}"] = f"{j / tj:.2f}" if j and tj else "-"
        shares = [s for r in runs if r.energy and spiking(results, model)
                  and (s := blocks_host_share(r.energy)) is not None]
        row["loihi blocks on host"] = f"{100 * mean_std(shares)[0]:.1f}%" if shares else "-"
        rows.append(row)
    return pd.DataFrame(rows)


def _mean(results: Results, model: str, get) -> float | None:
    runs = results.runs.get(model, [])
    return mean_std([get(r) for r in runs])[0] if runs else None


def targets(results: Results, model: str = "sd-causal-walls", paper: str = "strl-causal-walls") -> list[dict]:
    """Each issue-15 target for `model`: what it asks, the measured value, met or missed and by how much."""
    if not results.runs.get(model):
        return []
    info = twin_info(results, model)
    twin = info["twin"] if info else None
    out = []
    for p in COST_PROFILES:
        j, tj = model_joules(results, model, p), model_joules(results, twin, p) if twin else None
        if j and tj:
            out.append({"target": f"J/decision on {p} at most {TARGETS['over_twin']}x the trained twin "
                                  f"({info['label']})",
                        "measured": f"{j / tj:.2f}x", "met": j / tj <= TARGETS["over_twin"],
                        "gap": f"{j / tj / TARGETS['over_twin']:.2f}x the target"
                        if j / tj > TARGETS["over_twin"] else ""})
    if results.runs.get(paper):
        for key, label, limit in (("accuracy", "per-step test accuracy", TARGETS["accuracy_points"]),
                                  ("success_rate", "closed-loop success", TARGETS["success_points"])):
            get = (lambda r, k=key: r.test[k]) if key == "accuracy" else (lambda r, k=key: r.closed_loop[k])
            diff = 100 * (_mean(results, model, get) - _mean(results, paper, get))
            out.append({"target": f"{label} within {limit:g} points of {paper}", "measured": f"{diff:+.2f} points",
                        "met": diff >= -limit, "gap": f"{-diff - limit:.2f} points short" if diff < -limit else ""})
    shares = [s for r in results.runs[model] if r.energy and (s := blocks_host_share(r.energy)) is not None]
    if shares:
        s = mean_std(shares)[0]
        limit = TARGETS["loihi_blocks_host_share"]
        out.append({"target": f"Loihi: host share of the blocks' energy below {100 * limit:.0f}%",
                    "measured": f"{100 * s:.1f}%",
                    "met": s < limit, "gap": f"{100 * (s - limit):.1f} points over" if s >= limit else ""})
    return out


def pareto_points(results: Results, profile: str) -> list[dict]:
    """(model, joules per decision, closed-loop success, on the Pareto front) of every study model
    with both; the front: no other model is both cheaper and at least as successful."""
    pts = []
    for model in (m for m in STUDY if results.runs.get(m)):
        j = model_joules(results, model, profile)
        s = _mean(results, model, lambda r: r.closed_loop["success_rate"])
        if j is not None and s is not None:
            pts.append({"model": model, "joules": j, "success": s, "obs": _spec(results, model).get("obs", "-")})
    for p in pts:
        p["front"] = not any(q is not p and q["joules"] <= p["joules"] and q["success"] >= p["success"]
                             and (q["joules"] < p["joules"] or q["success"] > p["success"]) for q in pts)
    return pts


def dataflow_table(results: Results, seed: int = 0) -> pd.DataFrame:
    """The study models of one seed under every dataflow, with each spiking model's ratio to its
    twin (named) under the same dataflow, and each report's pricing, from
    `energy-dataflows/<dataflow>/<model>/seed<k>/energy.json` (benchmarks/energy_dataflows.py
    writes them); empty when the folder holds none."""
    root = Path(results.root) / "energy-dataflows"
    reports: dict[tuple[str, str], dict] = {}
    raw: dict[tuple[str, str], dict] = {}
    for df_dir in sorted(p for p in root.glob("*") if p.is_dir()) if root.is_dir() else []:
        for model in STUDY:
            path = df_dir / model / f"seed{seed}" / "energy.json"
            if path.is_file() and model in results.grid["models"]:
                raw[df_dir.name, model] = schema.load_json(path, schema.ENERGY)
                reports[df_dir.name, model] = _energy(results, model, raw[df_dir.name, model])
    rows = []
    for (df, model), energy in reports.items():
        found = _dataflow_twin(results, model, {m for d, m in reports if d == df}) if spiking(results, model) else None
        twin = reports.get((df, found[0])) if found else None
        row = {"dataflow": df, "model": model, "twin": found[1] if found else "-",
               "pricing": pricing_label([raw[df, model]])}
        for p, e in energy.items():
            row[f"J {p}"] = f"{e['joules_per_decision']:.3e}"
            row[f"/ twin {p}"] = (f"{e['joules_per_decision'] / twin[p]['joules_per_decision']:.2f}"
                                  if twin and p in twin else "-")
        rows.append(row)
    return pd.DataFrame(rows)


def _dataflow_twin(results: Results, model: str, present: set[str]) -> tuple[str, str] | None:
    """(row, label) of the twin a dataflow report is compared with: the row's own (`twin_of`) when
    that dataflow's folder holds its report, else the paper STRL's twin of the same observation
    (labelled another architecture when it is one)."""
    own = twin_of(results, model)
    if own in present:
        return own, own
    paper = "ann-walls" if _spec(results, model).get("obs") == "xy+walls" else "ann"
    same = _spec(results, model).get("kind") == "strl"
    return (paper, paper if same else f"{paper} (another architecture)") if paper in present else None


def dataflow_ratios(results: Results, model: str, seed: int = 0) -> dict[str, dict[str, float]]:
    """dataflow -> profile -> the model's joules over its twin's under that dataflow (seed `seed`'s
    reports under energy-dataflows/; empty when absent)."""
    df = dataflow_table(results, seed)
    if df.empty:
        return {}
    out: dict[str, dict[str, float]] = {}
    for _, row in df[df["model"] == model].iterrows():
        out[row["dataflow"]] = {c.removeprefix("/ twin "): float(row[c]) for c in df.columns
                                if c.startswith("/ twin ") and row[c] != "-"}
    return out


def plot_pareto(results: Results, profile: str, ax: Axes) -> Axes:
    """Closed-loop success against joules per decision (linear) of the study's models on one profile,
    mean over seeds; filled markers are on the Pareto front, circles see (x, y), squares the walls
    too; labels placed clear of each other (`label_points`). On a neuromorphic profile the title says
    at which host prices the ANNs and the DT run."""
    pts = [{**p, "joules": UJ_PER_J * p["joules"]} for p in pareto_points(results, profile)]
    for p in pts:
        marker = "s" if p["obs"] == "xy+walls" else "o"
        ax.scatter(p["joules"], p["success"], marker=marker, s=50, edgecolors="k",
                   facecolors="tab:red" if p["front"] else "none", zorder=3)
    front = sorted((p for p in pts if p["front"]), key=lambda p: p["joules"])
    if len(front) > 1:
        ax.step([p["joules"] for p in front], [p["success"] for p in front], where="post", color="tab:red", alpha=0.5)
    for marker, face, label in (("o", "none", "observes (x, y)"), ("s", "none", "observes (x, y) and the walls"),
                                ("o", "tab:red", "on the Pareto front (filled)")):
        ax.scatter([], [], marker=marker, s=50, edgecolors="k", facecolors=face, label=label)
    ax.set_xlim(0, 1.1 * max((p["joules"] for p in pts), default=1))
    ax.set_xlabel(f"µJ per decision ({profile}, mean over seeds)")
    ax.set_ylabel("closed-loop success")
    ax.set_ylim(-0.05, 1.05)
    ax.set_title(f"accuracy-energy trade-off ({profile}){host_note(profile, host_of(results, profile))}",
                 fontsize=9)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    label_points(ax, [p["joules"] for p in pts], [p["success"] for p in pts], [p["model"] for p in pts])
    return ax


def _over_twin(results: Results, model: str, twin: str) -> dict[str, float]:
    """Per profile, a model's joules per decision over its twin's (the study's pricing)."""
    out = {}
    for p in ("cmos45-fp32", "cmos45-int8", "loihi", "truenorth"):
        j, tj = model_joules(results, model, p), model_joules(results, twin, p)
        if j and tj:
            out[p] = j / tj
    return out


def _per_op_words(ratios: dict[str, float]) -> str:
    cmos = [ratios[p] for p in ("cmos45-fp32", "cmos45-int8") if p in ratios]
    if not cmos:
        return ""
    word = "more" if min(cmos) > 1 else "less" if max(cmos) < 1 else "about as much"
    return f" Without weight reuse over the micro-steps (per-op) it costs {word} than its twin on CMOS."


def tradeoff_text(results: Results) -> str:
    """The study's sentences, from the measured numbers."""
    lines = []
    rows = (("(x, y)", "strl-causal", "sd-causal"), ("walls observed", "strl-causal-walls", "sd-causal-walls"))
    for obs, paper, sd in rows:
        sd_twin, paper_twin = twin_info(results, sd), twin_info(results, paper)
        if not results.runs.get(sd) or not sd_twin:
            continue
        ours = _over_twin(results, sd, sd_twin["twin"])
        theirs = _over_twin(results, paper, paper_twin["twin"]) if paper_twin else {}
        reports = [r.energy for m in (sd, paper, sd_twin["twin"]) for r in results.runs.get(m, []) if r.energy]
        text = (f"- {obs}: the spike-driven STRL reaches {pct(acc(results, sd))} per step and "
                f"{pct(success(results, sd))} closed-loop success (the paper STRL {pct(acc(results, paper))} and "
                f"{pct(success(results, paper))}; the spike-driven STRL's twin `{sd_twin['label']}` "
                f"{pct(acc(results, sd_twin['twin']))} and {pct(success(results, sd_twin['twin']))}); per decision it "
                "costs " + ", ".join(f"{r:.2f}x on {p}" for p, r in ours.items())
                + f" {'its own' if sd_twin['same_architecture'] else 'the paper STRL' + chr(39) + 's'} trained twin")
        if theirs:
            text += (", where the paper STRL costs " + ", ".join(f"{r:.2f}x" for r in theirs.values())
                     + f" its own (`{paper_twin['twin']}`)")
        lines.append(text + f" ({pricing_label(reports)}).")
    sweep_rows = ("sd-causal-walls-t1", "sd-causal-walls-t2", "sd-causal-walls")
    sweep = [(t_steps(results, m), m) for m in sweep_rows if results.runs.get(m)]
    if len(sweep) > 1:
        lines.append("- Micro-steps (walls observed): " + "; ".join(
            f"T_s {t}: {pct(acc(results, m))} per step, {pct(success(results, m))} success, "
            f"{model_joules(results, m, 'cmos45-int8'):.3e} J on cmos45-int8" for t, m in sweep) + ".")
    flows = dataflow_ratios(results, "sd-causal-walls")
    if flows:
        table = dataflow_table(results)
        twins = ", ".join(dict.fromkeys(table[table["model"] == "sd-causal-walls"]["twin"]))
        lines.append(f"- The verdict depends on the dataflow (sd-causal-walls, seed 0, against {twins} "
                     "under the same terms, as its reports under energy-dataflows/ were priced): " + "; ".join(
            f"{df}: {r.get('cmos45-fp32', float('nan')):.2f}x on cmos45-fp32, "
            f"{r.get('cmos45-int8', float('nan')):.2f}x on cmos45-int8, {r.get('loihi', float('nan')):.2f}x on loihi"
            for df, r in flows.items())
                     + "." + _per_op_words(flows.get("per-op", {}))
                     + (" Under `none` Loihi's all-in per-event figures (memory inside) meet a compute-only ANN."
                        if "none" in flows else ""))
    for t in targets(results):
        lines.append(f"- Target: {t['target']}: measured {t['measured']}, "
                     + ("met." if t["met"] else f"missed ({t['gap']})."))
    runs = [r for r in results.runs.get("sd-causal-walls", []) if r.energy]
    if runs:
        host = ", ".join(f"{n} ({k}, {100 * s:.1f}%)" for n, k, s in host_layers(runs[0].energy))
        lines.append(f"- What stays on the host on Loihi (sd-causal-walls, seed {runs[0].seed}; share of the model's "
                     f"Loihi energy): {host}.")
    return "\n".join(lines)


def _applies(results: Results) -> bool:
    """The grid has a finished spike-driven row."""
    return any(results.grid["models"].get(m, {}).get("kind") == "spike-driven" for m in results.runs)


def pricing_parts(results: Results, figs: Path) -> list[str]:
    """The memory sweep, the break-even and the spike budget against each model's own twin
    (reports/breakeven_study.py: the committed reports' counts priced again in memory), their
    sentences, and the ratio-against-firing-rate figure of each model."""
    sweep = breakeven_study.memory_sweep(results)
    rows = breakeven_study.breakeven_rows(results)
    budgets = breakeven_study.spike_budget_rows(results)
    if not sweep and not rows:
        return []
    parts = ["### Against each model's own twin: the memory sweep and the break-even (issue 26)",
             "The counts of the committed reports priced again (`strl.energy.report.reprice`, nothing written): each "
             "model against its own architecture's trained twin, the twin priced as an ANN at its best (zero-skip: "
             "an exact-zero input costs no MAC and no weight row), both sides under the same dataflow and memory "
             "organisation; mean over seeds, each seed against the twin's mean. Break-even figures are "
             "energy/breakeven.py's linear spike model (the spike-driven counts scale with the firing rate; "
             "T_s scales every per-micro-step layer), not measurements.",
             "\n".join(breakeven_study.breakeven_lines(sweep, rows, budgets))]
    if sweep:
        parts += [f"Ratio to the twin (model J / twin J) under each memory organisation ({sweep[0]['dataflow']} "
                  "dataflow, ANN zero-skip):", md(breakeven_study.memory_sweep_table(results, sweep))]
    if rows:
        parts += ["Break-even per profile and dataflow (monolithic memory, ANN zero-skip; `none`: a spiking chip's "
                  "all-in figures against a compute-only ANN, not like for like):",
                  md(breakeven_study.breakeven_table(results, rows))]
    if budgets:
        parts += ["Spike budget (spikes per synapse per inference: the ACs of the spike-fed Linear layers per "
                  "decision over their synapses):", md(breakeven_study.spike_budget_table(budgets))]
    if rows:
        parts.append("The ratio to the twin against the firing rate (per-token, monolithic memory): per seed "
                     "(F + (r / r_measured) V) / E_twin with F the spike-free and V the spike-driven joules, averaged "
                     "over seeds; a circle marks the measured rate, a cross the break-even where a line crosses 1.")
    hosts = {p: h for p in dict.fromkeys(r["profile"] for r in rows) if (h := host_of(results, p))}
    for model in dict.fromkeys(r["model"] for r in rows):
        draw = lambda ax, m=model: breakeven_study.plot_breakeven(rows, m, ax, hosts=hosts)  # noqa: E731
        name = figure(figs / f"breakeven-{model}.png", draw, (9.5, 4.5))
        parts.append(f"![break-even {model}](figures/{name})")
    return parts


def _parts(results: Results, figs: Path) -> list[str]:
    """The study's section: its text, table, dataflow table, Pareto figures, and the memory sweep
    and break-even against each model's own twin."""
    parts = ["## The spike-driven STRL: accuracy against energy (issue 15)",
             "The paper STRL, the spike-driven STRL (strl/spike_driven.py: every Linear after the embedding reads "
             "spikes), each one's trained ANN twin (`ann*`: the paper STRL with ReLU; `ann-sd*`: the spike-driven "
             "STRL with ReLU, one pass) and the DT, and the spike-driven model at T_s 1, 2 and 4. The twins and the "
             "DT are priced as ANNs at their best (zero-skip where their reports were priced so; on Loihi and "
             "TrueNorth, on their fp32 host); `/ twin` is against the row's own twin, named in the `twin` column "
             "(another architecture's only while the row's own has no runs, and labelled so).",
             tradeoff_text(results), md(tradeoff_table(results))]
    flows = dataflow_table(results)
    if not flows.empty:
        parts += ["Seed 0 under every dataflow (`python benchmarks/energy_dataflows.py --study`):", md(flows)]
    for profile in ("cmos45-int8", "loihi"):
        draw = lambda ax, p=profile: plot_pareto(results, p, ax)  # noqa: E731
        name = figure(figs / f"pareto-{profile}.png", draw, (9.5, 5))
        parts.append(f"![pareto {profile}](figures/{name})")
    return parts + pricing_parts(results, figs)


# the study's section of the report, after the grid's tables
SECTION = Section("spike-driven trade-off", applies=_applies, parts=_parts)
