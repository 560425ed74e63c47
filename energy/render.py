"""Text renderings of a saved EnergyReport: table (rich), json, csv, md, html. They compute nothing
beyond formatting what the report holds."""

from __future__ import annotations

import html
import json
from importlib import resources
from pathlib import PurePosixPath
from typing import Any, Sequence

from strl.energy.report import EnergyReport
from strl.errors import ConfigError
from strl.terminal import fit_table, wrap_lines

__all__ = ["FORMATS", "render", "layer_rows", "energy_rows", "literature_rows", "breakeven_rows", "stylesheet",
           "html_page", "check_src"]

FORMATS = ("table", "json", "csv", "md", "html")
LAYER_COLUMNS = ("name", "kind", "neurons", "spikes", "firing_rate", "ac", "mac", "mac_nnz", "adds",
                 "nonlinear", "neuron_updates")
# a report's key -> the rendered column: a layer's `neurons` is its width summed over the counted tokens
SHOWN_AS = {"neurons": "neurons_x_tokens"}


def layer_rows(report: EnergyReport) -> list[dict[str, Any]]:
    """One row per layer plus a total row; energy columns `J_<profile>` (columns named by SHOWN_AS)."""
    rows = []
    for la in report.layers:
        row = {SHOWN_AS.get(k, k): la[k] for k in LAYER_COLUMNS}
        row.update({f"J_{p}": j for p, j in la["energy_joules"].items()})
        rows.append(row)
    t = report.totals
    total = {"name": "total", "kind": "", **{SHOWN_AS.get(k, k): t[k] for k in LAYER_COLUMNS[2:] if k in t},
             "firing_rate": t["firing_rate"]}
    total.update({f"J_{p}": e["joules_total"] for p, e in report.energy.items()})
    rows.append({k: total.get(k) for k in rows[0]} if rows else total)
    return rows


def energy_rows(report: EnergyReport) -> list[dict[str, Any]]:
    """Per profile: J per decision for the model, the dense ANN and the baseline (under the report's
    ANN pricing, and dense beside it), with the ratios and the terms they are on."""
    dense = report.ann_baseline["dense_same_network"]["energy"]
    zs = (report.ann_baseline.get("zero_skip_same_network") or {}).get("energy", {})
    base_side = report.ann_baseline.get("checkpoint") or {}
    base = base_side.get("energy", {})
    base_dense = (report.ann_baseline.get("checkpoint_dense") or {}).get("energy", {})
    tag = base_side.get("pricing", "")
    rows = []
    for p, e in report.energy.items():
        row = {
            "profile": p,
            f"{report.kind}_J_per_decision": e["joules_per_decision"],
            f"{report.kind}_J_per_trajectory": e["joules_per_trajectory"],
            "host_share": e["joules_host"] / e["joules_total"] if e["joules_total"] else None,
            "dense_ann_J_per_decision": dense[p]["joules_per_decision"],
            "dense_ann_priced_on": dense[p]["priced_on"],
            "ratio_vs_dense_ann": dense[p]["model_over_ann"],
        }
        if zs:
            row["zero_skip_ann_J_per_decision"] = zs[p]["joules_per_decision"] if p in zs else None
        if base:
            row[f"baseline_{tag}_J_per_decision"] = base[p]["joules_per_decision"] if p in base else None
            row[f"ratio_vs_baseline_{tag}"] = base[p]["model_over_ann"] if p in base else None
        if base_dense:
            row["ratio_vs_baseline_dense"] = base_dense[p]["model_over_ann"] if p in base_dense else None
        row["basis"] = dense[p].get("basis", "")
        rows.append(row)
    return rows


def breakeven_rows(report: EnergyReport) -> list[dict[str, Any]]:
    """Per profile and dataflow: the ratio to the strongest fair twin, the measured and break-even
    firing rates and T_s (energy.breakeven's model)."""
    rows = []
    for p, by_df in report.breakeven.items():
        for df, e in by_df.items():
            rows.append({"profile": p, "dataflow": df, "twin": e["twin"], "ratio": e["ratio"],
                         "firing_rate": e["firing_rate"], "breakeven_firing_rate": e["breakeven_firing_rate"],
                         "t_steps": e["t_steps"], "breakeven_t_steps": e["breakeven_t_steps"],
                         "verdict": e["verdict"]})
    return rows


def literature_rows(report: EnergyReport) -> list[dict[str, Any]]:
    """The SNN papers' formula on the same counts, beside the honest cmos45-fp32 figure."""
    lit = report.literature
    if not lit:
        return []
    honest = report.energy.get("cmos45-fp32", {}).get("joules_per_decision")
    return [{
        "convention": "literature (" + lit["formula"] + ")", "J_per_decision": lit["joules_per_decision"],
        "ann_J_per_decision": lit["ann_joules_per_decision"], "ratio_vs_dense_ann": lit["model_over_ann"],
        "baseline_J_per_decision": lit.get("baseline_joules_per_decision"),
        "ratio_vs_baseline": lit.get("model_over_baseline"),
        "honest_cmos45_fp32_J_per_decision": honest,
    }]


def breakdown_rows(report: EnergyReport) -> list[dict[str, Any]]:
    rows = []
    for p, e in report.energy.items():
        for op, b in e["breakdown"].items():
            rows.append({"profile": p, "op": op, "where": b["where"], "count": b["count"], "pj_per_op": b["pj_per_op"],
                         "joules": b["joules"], "J_per_decision": b["joules"] / report.tokens
                         if report.tokens else None})
    return rows


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _data(report: EnergyReport) -> str:
    d = report.dataset
    return f"data {d['name']} (state_dim {d['state_dim']}), " if d else ""


def _header(report: EnergyReport) -> list[str]:
    m = report.model
    lines = [f"checkpoint {report.checkpoint} ({report.kind}, d={m['d_model']}, L={m['n_layers']}, "
             f"T_s={report.t_steps}, {m['attention']}); {_data(report)}split {report.split}: {report.trajectories} "
             f"trajectories, {report.tokens} decisions"]
    if report.uncounted:
        lines.append("UNCOUNTED modules (their ops are not in the totals): "
                     + ", ".join(f"{u['name']} ({u['type']}, {u['calls']} calls)" for u in report.uncounted))
    for name, prof in report.profiles.items():
        lines.append(f"profile {name}: {prof['description']}; assumptions: " + "; ".join(prof["assumptions"]))
    if report.dataflow:
        df = report.dataflow
        where = "; ".join(f"{p}: {m['level']} ({m['weight_bytes']} B at {m['weight_bits']} bit, "
                          f"{m['pj_per_read']:.3g} pJ per read)"
                          for p, m in df.get("memory", {}).items())
        lines.append(f"dataflow {df['name']} (energy/dataflow.py), {df.get('memory_organisation', 'monolithic')} "
                     f"memory, {df['parameters']} parameters" + (f"; {where}" if where else ""))
    if report.pricing:
        lines.append(f"ANN pricing: {report.pricing['ann']} (energy/pricing.py)")
    if report.spike_budget:
        b = report.spike_budget
        sps = b.get("spikes_per_synapse_per_inference")
        lo, hi = b["dampfhoffer_spikes_per_synapse"]
        ylo, yhi = b["yan_firing_rate_t5"]
        lines.append(f"spike budget: firing rate {_fmt(b.get('firing_rate'))}, {_fmt(sps)} spikes per synapse per "
                     f"inference (Dampfhoffer et al. 2023: SNNs compete at {lo}-{hi}; Yan et al. 2024: a T = 5 SNN "
                     f"must fire below {100 * ylo:.1f}-{100 * yhi:.1f}% against a 3-bit QNN)")
    for side, pol in (("model", report.policy),
                      ("baseline", (report.ann_baseline.get("checkpoint") or {}).get("policy"))):
        if pol:
            acc = ("not evaluated" if pol.get("accuracy") is None
                   else f"{100 * pol['accuracy']:.2f}% per step ({pol.get('split')})")
            succ = ("" if pol.get("closed_loop_success") is None
                    else f", closed-loop success {100 * pol['closed_loop_success']:.0f}%")
            lines.append(f"{side}: {pol['label']}, {acc}{succ}")
    if report.literature:
        lines.append(f"literature convention: {report.literature['citation']}")
    lines += [f"note: {n}" for n in report.notes]
    return lines


def _rich(title: str, rows: list[dict[str, Any]], width: int | None = None) -> str:
    """A section as a table that fits the terminal (`strl.terminal.fit_table`): a layer name is how a
    reader tells q, k, v and o apart, so no name or number is cut; a wide table is split into parts."""
    header = list(rows[0]) if rows else []
    return fit_table(title, header, [[_fmt(r[k]) for k in header] for r in rows], width)


def _md_text(text: str) -> str:
    """A string as Markdown text that a Markdown-to-HTML step cannot turn into markup (a path or a
    name from a file may hold `<script>`), with table pipes escaped."""
    return html.escape(str(text), quote=False).replace("|", "\\|")


def _markdown(rows: list[dict[str, Any]]) -> str:
    if not rows:
        return ""
    keys = list(rows[0])
    out = ["| " + " | ".join(_md_text(k) for k in keys) + " |", "|" + "---|" * len(keys)]
    out += ["| " + " | ".join(_md_text(_fmt(r[k])) for k in keys) + " |" for r in rows]
    return "\n".join(out) + "\n"


def _html_table(rows: list[dict[str, Any]]) -> str:
    if not rows:
        return "<table></table>"
    keys = list(rows[0])
    head = "".join(f"<th>{html.escape(k)}</th>" for k in keys)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(r[k]))}</td>" for k in keys) + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def stylesheet() -> str:
    """The one stylesheet of the HTML reports (energy/data/report.css, shipped as package data)."""
    return resources.files("strl.energy").joinpath("data/report.css").read_text(encoding="utf-8")


def html_page(title: str, body: str) -> str:
    """A whole HTML document: `body` (markup already safe) under the inlined stylesheet."""
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{html.escape(title)}</title>\n<style>\n{stylesheet()}</style></head>\n<body>\n{body}\n"
            "</body></html>\n")


def check_src(src: str) -> str:
    """`src` if it is a relative path inside the page's folder (no scheme, no root, no `..`, no
    backslash): the only link or image source a report writes; else a ConfigError."""
    path = PurePosixPath(src)
    if (not src or "\\" in src or ":" in path.parts[0] or path.is_absolute() or ".." in path.parts
            or any(c in src for c in "\"'<>?#")):
        raise ConfigError(f"{src!r}: a report links only relative paths inside its own folder")
    return src


def _html(report: EnergyReport, header: list[str], sections: list[tuple[str, list[dict[str, Any]]]],
          images: Sequence[str]) -> str:
    """The HTML report: the headline table first, its plots, then the other tables, the profiles and
    assumptions, and the per-layer table last; a contents list at the top."""
    ordered = sorted(sections, key=lambda s: s[0].startswith("per layer"))  # the 40-row per-layer table last
    blocks = [(t, _html_table(r)) for t, r in ordered[:1]]
    if images:
        blocks.append(("plots (written by the same call, --plots)", "".join(
            f"<figure><img src=\"{html.escape(check_src(src))}\" alt=\"{html.escape(PurePosixPath(src).stem)}\">"
            f"<figcaption>{html.escape(src)}</figcaption></figure>" for src in images)))
    blocks += [(t, _html_table(r)) for t, r in ordered[1:-1]] if len(ordered) > 1 else []
    blocks.append(("profiles and assumptions", "<ul>" + "".join(f"<li>{html.escape(h)}</li>" for h in header[1:])
                   + "</ul>"))
    blocks += [(t, _html_table(r)) for t, r in ordered[-1:]] if len(ordered) > 1 else []
    toc = "".join(f"<li><a href=\"#s{k}\">{html.escape(t)}</a></li>" for k, (t, _) in enumerate(blocks))
    parts = [f"<h1>Energy report: {html.escape(report.checkpoint)}</h1>", f"<p>{html.escape(header[0])}</p>",
             f"<nav class=\"toc\"><ul>{toc}</ul></nav>"]
    parts += [f"<h2 id=\"s{k}\">{html.escape(t)}</h2>{b}" for k, (t, b) in enumerate(blocks)]
    return html_page("strl energy report", "\n".join(parts))


def render(report: EnergyReport, fmt: str, images: Sequence[str] = ()) -> str:
    """The report in `fmt`; `images` (html only): the plots to embed, as paths relative to the page."""
    if fmt == "json":
        return json.dumps(report.to_dict(), indent=2)
    if fmt == "csv":
        import pandas as pd

        return pd.DataFrame(layer_rows(report)).to_csv(index=False)
    sections = [("per layer (counts over the split; J_<profile> joules)", layer_rows(report)),
                ("energy per decision: model against the ANN baselines", energy_rows(report)),
                ("energy by op kind", breakdown_rows(report)),
                ("the SNN papers' convention on the same counts (not the honest figure)", literature_rows(report)),
                ("break-even against the strongest fair twin (energy.breakeven: spikes scaled linearly)",
                 breakeven_rows(report))]
    sections = [(t, r) for t, r in sections if r]
    header = _header(report)
    if fmt == "table":
        return "\n".join(wrap_lines(header)) + "\n" + "".join(_rich(t, r) for t, r in sections)
    if fmt == "md":
        text = f"# Energy report: {_md_text(report.checkpoint)}\n\n" + "".join(f"- {_md_text(h)}\n" for h in header)
        return text + "".join(f"\n## {_md_text(t)}\n\n{_markdown(r)}" for t, r in sections)
    if fmt == "html":
        return _html(report, header, sections, images)
    raise ConfigError(f"unknown format {fmt!r}; choose one of {', '.join(FORMATS)}")
