"""Render a results folder as `reproduction.md`, `reproduction.html` and PNG figures.

Reads only the folder (`strl.reports.results.load_results`); trains and computes nothing. The grid's own
sections are here; each study or data source adds its own (`strl.reports.grid.report_sections`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from markdown.extensions import Extension
from markdown.treeprocessors import Treeprocessor

from strl.energy.render import check_src, html_page
from strl.errors import ConfigError
from strl.files import check_inside, write_text
from strl.reports import plots, tables
from strl.reports.grid import GRID_MODELS, report_sections
from strl.reports.results import Results, load_results
from strl.reports.sections import Section
from strl.reports.sections import acc as _acc
from strl.reports.sections import acc_std as _acc_std
from strl.reports.sections import figure as _figure
from strl.reports.sections import md as _md
from strl.reports.sections import pct as _pct
from strl.reports.sections import pts as _pts
from strl.reports.sections import success as _success
from strl.reports.tables import mean_std

__all__ = ["render", "interpretation", "command", "to_html"]


def _no_markup(text: str) -> str:
    """The report's Markdown with `&` and `<` escaped: it holds no markup of its own, and a string
    from grid.json or a report (`<script>`, `<img onerror=...>`) must stay text in the HTML too."""
    return text.replace("&", "&amp;").replace("<", "&lt;")


def _dataflow_line(results: Results) -> str:
    """Which dataflow, memory organisation and ANN pricing the energy reports priced (energy/pricing.py)."""
    reports = [r.energy for runs in results.runs.values() for r in runs if r.energy]
    if not reports:
        return "_no energy reports_"
    return (f"Priced with {tables.pricing_label(reports)} (energy/pricing.py, energy/dataflow.py: weight reads at "
            "the memory level of each model's weight bytes, activation traffic from an 8 KB buffer; both sides "
            "alike; an ANN zero-skipped costs no MAC and no weight row for a zero input, dense costs every one). "
            "These are modelling choices: `strl-energy report --dataflow per-op|none --memory "
            "monolithic|banked-32k|banked-8k|resident --ann-pricing zero-skip|dense` prices the same counts "
            "otherwise, and `strl-reproduce reprice RESULTS` prices a results folder's reports again. Each row "
            "names its twin, whether the twin shares its architecture, and the twin's ANN pricing.")


def command(results: Results) -> str:
    """The one command that reproduces the folder (grid.json: preset, seeds, precision, models, overrides)."""
    g = results.grid
    parts = ["strl-reproduce run", f"--preset {g['preset']}", f"--seeds {g['seeds']}"]
    if g.get("precision", "fp32") != "fp32":
        parts.append(f"--precision {g['precision']}")
    if set(g["models"]) != set(GRID_MODELS):
        parts.append("--models " + " ".join(g["models"]))
    flags = {"epochs": "--epochs", "max_steps": "--max-steps", "mazes": "--mazes", "rollouts": "--rollouts"}
    parts += [f"{flags[k]} {v}" for k, v in g.get("overrides", {}).items() if k in flags]
    return " ".join(parts + ["--out", str(results.root)])


def _applying(results: Results) -> list[Section]:
    """The declared study and data-source sections that this folder holds something for."""
    return [sec for sec in report_sections() if sec.applies(results)]


def interpretation(results: Results, sections: list[Section] | None = None) -> str:
    """Factual sentences built from the measured numbers (no claims the folder cannot back); the
    sections' own lines (default: those that apply) come after the closed-loop ones."""
    acc = {m: _acc(results, m) for m in results.runs}
    lines = [_accuracy_line(results, acc)]
    lines += _leak_lines(results, acc)
    lines += _causal_lines(results, acc)
    lines += _closed_loop_lines(results)
    for sec in _applying(results) if sections is None else sections:
        lines += sec.summary(results)
    lines += _twin_lines(results)
    lines += _dense_ann_lines(results)
    return "\n".join(lines)


def _accuracy_line(results: Results, acc: dict[str, float | None]) -> str:
    """Per-step test accuracy of every maze model beside the blind baselines on the same tokens."""
    base = results.baselines.get("xy", {})
    return ("- Per-step test accuracy (teacher forcing, held-out layouts): "
            + ", ".join(f"{m} {_pct(acc[m])}" for m in tables.maze_models(results))
            + f"; blind baselines on the same test tokens: repeat the previous action {_pct(base.get('repeat'))}, "
            f"a table of P(a | x, y, previous action) {_pct(base.get('table'))}, "
            f"majority class {_pct(base.get('majority'))}.")


def _leak_lines(results: Results, acc: dict[str, float | None]) -> list[str]:
    """What bidirectional attention adds over causal, and how much of it the previous action carries."""
    causal, bidir, noprev = (acc.get(m) for m in ("strl-causal", "strl-bidirectional", "strl-bidirectional-noprev"))
    if causal is None or bidir is None:
        return []
    spread = max(_acc_std(results, "strl-causal"), _acc_std(results, "strl-bidirectional"))
    level = "reaches" if bidir >= 0.99 else "does not reach"
    lines = [
        f"- The leak: bidirectional attention lifts STRL from {_pct(causal)} (causal) to {_pct(bidir)} "
        f"({_pts(bidir, causal)}; std over seeds up to {_pct(spread)}), and {level} the paper's level "
        "(99.64%; >= 99%). With bidirectional attention token t+1 carries a_t as its previous action, and "
        "s_{t+1} - s_t = a_t: the label is in the input. A score near the paper's therefore comes from reading the "
        "future, not from a policy pi(a_t | s_1:t, a_1:t-1, G_1:t, t_1:t), which is causal."]
    if noprev is not None:
        lines.append(
            f"- Where the leak sits: without the previous-action input the bidirectional STRL reaches {_pct(noprev)}. "
            f"Of the {100 * (bidir - causal):.1f}-point gap, {100 * (bidir - noprev):.1f} points go with the previous "
            f"action of token t+1 and {100 * (noprev - causal):.1f} points remain with the next state alone "
            "(s_{t+1} - s_t names the move).")
    return lines


def _causal_lines(results: Results, acc: dict[str, float | None]) -> list[str]:
    """The causal STRL against the blind table and the DT, without and with the walls in view."""
    causal, dt = acc.get("strl-causal"), acc.get("dt")
    walls, dt_walls = acc.get("strl-causal-walls"), acc.get("dt-walls")
    base, base_w = results.baselines.get("xy", {}), results.baselines.get("xy+walls", {})
    lines = []
    if causal is not None:
        ref = ([f"{_pts(causal, base['table'])} against the blind table baseline ({_pct(base['table'])})"]
               if "table" in base else [])
        if dt is not None:
            ref.append(f"{_pts(causal, dt)} against our DT ({_pct(dt)})")
        lines.append(f"- A causal STRL that sees only (x, y) reaches {_pct(causal)}: " + ", ".join(ref)
                     + ". The paper's DT figure, 79.82%, is a causal number: it is the one to compare a causal STRL "
                     "with. Without the walls in view, an unseen layout is only partly predictable from "
                     "position and history.")
    if walls is not None or dt_walls is not None:
        lines.append(f"- With the four neighbouring wall bits observed (`--obs xy+walls`): causal STRL {_pct(walls)}, "
                     f"DT {_pct(dt_walls)} per step (the blind table baseline, which sees position and previous action "
                     f"only, {_pct(base_w.get('table'))}): with the walls in view a causal policy has what it needs, "
                     "and closed loop shows it.")
    return lines


def _closed_loop_lines(results: Results) -> list[str]:
    """Closed-loop success of the maze models, and why per-step accuracy does not show it."""
    succ = {m: _success(results, m) for m in tables.maze_models(results)}
    if not succ:
        return []
    text = ("- Closed loop (the policy drives the maze itself, held-out layouts): success "
            + ", ".join(f"{m} {_pct(v)}" for m, v in succ.items()) + ".")
    if "strl-bidirectional" in succ and "strl-causal" in succ:
        text += (" In closed loop there is no future token to read: the bidirectional STRL succeeds in "
                 f"{_pct(succ['strl-bidirectional'])} of episodes against the causal one's "
                 f"{_pct(succ['strl-causal'])}, "
                 "so its per-step accuracy does not carry over.")
    return [text + " Per-step accuracy under teacher forcing does not show whether a policy reaches the goal."]


def _twin_lines(results: Results) -> list[str]:
    """Each causal STRL's joules per decision over its trained ANN twin's, per profile."""
    lines = []
    for model in ("strl-causal", "strl-causal-walls"):
        twin = tables.twin_of(results, model)
        reps = [r.energy for r in results.runs.get(model, []) if r.energy]
        if not twin or not reps:
            continue
        per = {p: mean_std([rep["energy"][p]["joules_per_decision"] for rep in reps])[0] / tj
               for p in reps[0]["energy"] if (tj := tables.twin_joules(results, twin, p))}
        if not per:
            continue
        verdict = (" (more on every profile)." if min(per.values()) > 1 else
                   " (less on every profile)." if max(per.values()) < 1 else ".")
        how = "/".join(dict.fromkeys(tables.ann_pricing(r) for r in tables.twin_reports(results, twin)))
        lines.append(f"- Against its trained ANN twin (`{twin}`: the same architecture with ReLU, one pass, priced "
                     f"{how}; {_pct(_acc(results, twin))} per step, {_pct(_success(results, twin))} closed-loop "
                     f"success), {model} ({_pct(_acc(results, model))}) costs "
                     + ", ".join(f"{r:.2f}x on {p}" for p, r in per.items())
                     + f" per decision ({tables.pricing_label(reps)})" + verdict)
    return lines


def _dense_ann_lines(results: Results) -> list[str]:
    """The STRL models' joules per decision over their own network priced as a dense ANN."""
    strl = [m for m in results.runs if results.grid["models"].get(m, {}).get("kind", "strl") == "strl"]
    ratios = [rep["energy"][p]["joules_per_decision"] / ann[p]["joules_per_decision"]
              for m in strl for r in results.runs[m] if (rep := r.energy)
              for ann in [tables.dense_ann_energy(rep)] for p in rep["energy"] if p in ann]
    if not ratios:
        return []
    word = "more" if min(ratios) > 1 else ("less" if max(ratios) < 1 else "more on some profiles and less on others")
    return [f"- Energy: per decision, the STRL models cost {min(ratios):.2f}x to {max(ratios):.2f}x their own network "
            f"run as a dense ANN, i.e. {word} than that ANN (see the energy table for each profile and the DT). "
            "That dense ANN is priced, not trained; the trained twin is the row above."]


def render(root: Path, progress: bool = False) -> Path:
    """Write root/reproduction.md, root/reproduction.html and root/figures/*.png; return the .md path.
    `progress`: a bar over its steps once the results are read (the tables, each section, the
    comparison figures, each model's figures, the last figures, the pages; strl.progress)."""
    from strl.progress import bar

    declared = report_sections()
    results = load_results(root, {sec.study: sec.study_schema for sec in declared if sec.study})
    sections = [sec for sec in declared if sec.applies(results)]
    figs = Path(root) / "figures"
    check_inside(figs / "figure.png", root)  # figures/ a link out of the folder: refused before any write
    figs.mkdir(parents=True, exist_ok=True)
    with bar(total=len(sections) + len(results.runs) + 4, desc="render", unit="step", enabled=progress) as steps:
        def step(name: str) -> None:  # the step just done, and the one now running
            steps.update(1)
            steps.set_postfix_str(name, refresh=False)

        steps.set_postfix_str("tables", refresh=False)
        parts = _intro_sections(results, sections)
        for sec in sections:
            step(sec.name)
            parts += sec.parts(results, figs)
        parts += _figure_sections(results, figs, step)
        step("reproduction.md and .html")
        md = _write_report(Path(root), "\n\n".join(parts) + "\n")
        steps.update(1)
    return md


def _setup_paragraph(results: Results) -> str:
    """The grid's preset, seeds, models, model shape, dataset and training settings in one paragraph."""
    g = results.grid
    dc, tc, mc = g["data_config"], g["train_config"], g["model_config"]
    steps = f", at most {tc['max_steps']} steps" if tc.get("max_steps") else ""
    return (f"Preset `{g['preset']}`, {g['seeds']} seed(s) per model, precision {g.get('precision', 'fp32')}, models: "
            f"{', '.join(g['models'])}. Model: d {mc['d_model']}, L {mc['n_layers']}, "
            f"{mc['n_heads']} head(s), T_s {mc['t_steps']}, attention scale "
            f"{mc.get('attention_scale', 'fixed')}. Dataset: {dc['n_mazes']} mazes of {dc['size']}x{dc['size']} split "
            f"by layout, T_max {dc['t_max']}; training: {tc['epochs']} epochs{steps}, batch {tc['batch_size']}, "
            f"lr {tc['lr']}. Values are mean ± std over seeds; ranges are min to max. Paper numbers are from the "
            "paper's Tables 1 to 3 (preset `paper`, one run per number).")


def _intro_sections(results: Results, sections: list[Section]) -> list[str]:
    """The title, setup, interpretation and the tables of every grid: accuracy, closed loop, the
    sections' own tables, blind baselines and energy."""
    parts = [
        "# Reproduction: Energy-Efficient Deep RL with Spiking Transformers (STRL)",
        f"Reproduce with `{command(results)}` (resumes; finished runs are kept).",
        _setup_paragraph(results),
        "## What the numbers mean", interpretation(results, sections),
        "## Table 2: test loss and accuracy", _md(tables.test_table(results)),
        "## Closed loop on held-out mazes", _md(tables.closed_loop_table(results)),
    ]
    for sec in sections:
        parts += sec.among_tables(results)
    return parts + [
        "## Blind baselines", _md(tables.baselines_table(results)),
        "## Energy per decision", _dataflow_line(results), _md(tables.energy_table(results)),
    ]


def _figure_sections(results: Results, figs: Path, step: Callable[[str], None] = lambda name: None) -> list[str]:
    """The comparison figures, each model's per-epoch table and figures, then closed loop and energy;
    `step(name)` is called as each group of figures begins (render's bar)."""
    step("comparison figures")
    mazes = tables.maze_models(results)
    parts = []
    if results.runs:
        compare = [m for m in ("strl-causal", "strl-bidirectional", "strl-bidirectional-noprev", "dt")
                   if m in results.runs] or mazes
        parts.append("## Figures 2 and 3: causal against bidirectional")
        for key in ("val_accuracy", "val_loss", "train_accuracy"):
            name = _figure(figs / f"compare-{key}.png", lambda ax,
                           k=key: plots.plot_compare(results, compare, k, ax), (7, 4.2))
            parts.append(f"![{key}](figures/{name})")
    for model in results.runs:
        step(f"{model} figures")
        parts += _model_sections(results, figs, model)
    step("closed-loop and energy figures")
    if mazes:
        parts.append("## Figures: closed loop and energy")
        name = _figure(figs / "closed-loop.png", lambda ax: plots.plot_closed_loop(results, ax),
                       (9, plots.bar_height(len(mazes))))
        parts.append(f"![closed loop](figures/{name})")
    if results.runs:
        profiles = list(dict.fromkeys(p for runs in results.runs.values() for r in runs if r.energy
                                      for p in r.energy["energy"]))
        for profile in profiles:
            name = _figure(figs / f"energy-{profile}.png", lambda ax,
                           p=profile: plots.plot_energy(results, p, ax), (9.5, plots.bar_height(len(results.runs))))
            parts.append(f"![energy {profile}](figures/{name})")
    return parts


def _model_sections(results: Results, figs: Path, model: str) -> list[str]:
    """One model's Table 1 (per-epoch metrics), its loss and accuracy curves and its confusion matrix."""
    parts = [f"## Table 1: per-epoch metrics, {model}", _md(tables.epoch_table(results, model))]
    for metric in ("loss", "accuracy"):
        draw = lambda ax, k=metric: plots.plot_curves(results, model, k, ax)  # noqa: E731
        name = _figure(figs / f"curves-{model}-{metric}.png", draw)
        parts.append(f"![{model} {metric}](figures/{name})")
    name = _figure(figs / f"confusion-{model}.png", lambda ax: plots.plot_confusion(results, model, ax), (4.5, 4))
    parts.append(f"![{model} confusion](figures/{name})")
    return parts


def _write_report(root: Path, markdown_text: str) -> Path:
    """Write the Markdown (markup escaped) and its HTML beside it (one inlined stylesheet, a table of
    contents, every link and image a relative path inside the folder); return the .md path."""
    text = _no_markup(markdown_text)
    md_path = root / "reproduction.md"
    write_text(md_path, text, root=root)
    write_text(md_path.with_suffix(".html"), to_html(text, "STRL reproduction"), root=root)
    return md_path


def to_html(text: str, title: str) -> str:
    """A report's Markdown as a whole HTML page (`strl.energy.render.html_page`): tables, a table of
    contents before the first section, and any link or image whose target is not a relative path
    inside the report's folder (a scheme such as `javascript:`, a root, `..`) turned into its text."""
    import markdown

    md = markdown.Markdown(extensions=["tables", "toc", _SafeLinks()], extension_configs={"toc": {"toc_depth": "2-3"}})
    body = md.convert(text)
    toc = md.toc if md.toc_tokens else ""  # <div class="toc">: the h2 and h3 headings, linked
    head, sep, rest = body.partition("<h2")
    return html_page(title, head + toc + sep + rest if sep else body + toc)


class _SafeLinks(Extension):
    """Markdown extension: a link or image source that `check_src` refuses becomes plain text."""

    def extendMarkdown(self, md) -> None:  # noqa: N802 (Python-Markdown's name)
        md.treeprocessors.register(_SafeLinkTree(md), "strl-safe-links", 0)


class _SafeLinkTree(Treeprocessor):
    def run(self, root) -> None:
        for el in root.iter():
            attr = {"a": "href", "img": "src"}.get(el.tag)
            if attr is None or el.get(attr) is None:
                continue
            target = el.get(attr)
            if el.tag == "a" and target.startswith("#"):  # the contents' own anchors
                continue
            try:
                check_src(target)
            except ConfigError:
                text = el.get("alt") if el.tag == "img" else "".join(el.itertext())
                el.clear()
                el.tag, el.text = "span", f"{text} ({target})"
