"""Render a results folder as `reproduction.md`, `reproduction.html` and PNG figures.

Reads only the folder (`reports.results.load_results`); trains and computes nothing.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402

from reports import plots, tables  # noqa: E402
from reports.results import Results, load_results  # noqa: E402
from reports.tables import mean_std  # noqa: E402
from strl.files import atomic_path, write_text  # noqa: E402

__all__ = ["render", "interpretation"]


def _md(df: pd.DataFrame) -> str:
    return df.to_markdown(index=False, disable_numparse=True) if not df.empty else "_no finished runs_"


def _figure(path: Path, draw, figsize: tuple[float, float] = (6, 4)) -> str:
    fig, ax = plt.subplots(figsize=figsize)
    draw(ax)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path.name


def _acc(results: Results, model: str) -> float | None:
    runs = results.runs.get(model)
    return mean_std([r.test["accuracy"] for r in runs])[0] if runs else None


def _acc_std(results: Results, model: str) -> float:
    runs = results.runs.get(model)
    return mean_std([r.test["accuracy"] for r in runs])[1] if runs else 0.0


def _success(results: Results, model: str) -> float | None:
    runs = results.runs.get(model)
    return mean_std([r.closed_loop["success_rate"] for r in runs])[0] if runs else None


def interpretation(results: Results) -> str:
    """Factual sentences built from the measured numbers (no claims the folder cannot back)."""
    pct = lambda v: "n/a" if v is None else f"{100 * v:.2f}%"  # noqa: E731
    causal, bidir, dt, walls = (_acc(results, m) for m in ("strl-causal", "strl-bidirectional", "dt", "strl-causal-walls"))
    base = results.baselines.get("xy", {})
    lines = [
        f"- Per-step test accuracy: STRL causal {pct(causal)}, STRL bidirectional {pct(bidir)}, DT (causal) {pct(dt)}; "
        f"blind baselines on the same test tokens: repeat the previous action {pct(base.get('repeat'))}, "
        f"a table of P(a | x, y, previous action) {pct(base.get('table'))}, majority class {pct(base.get('majority'))}.",
        "- With bidirectional attention, token t+1 carries a_t as its previous action (and s_{t+1} - s_t = a_t), so the "
        "label is visible in the input: under that protocol a near-perfect score, like the paper's 99.64%, can come from "
        "copying the future rather than from a policy. The paper's policy pi(a_t | s_1:t, a_1:t-1, G_1:t, t_1:t) is causal.",
        "- Under the causal protocol a model sees only the past. The paper's DT figure of 79.82% is "
        + (f"{100 * (0.7982 - base['table']):.1f} points above the blind table baseline measured here" if "table" in base
           else "to be read against the blind baselines")
        + ": it is a causal number, and it is the one to compare a causal STRL with.",
    ]
    if causal is not None and bidir is not None:
        spread = max(_acc_std(results, "strl-causal"), _acc_std(results, "strl-bidirectional"))
        if abs(bidir - causal) <= spread:
            verdict = ("within the seed spread of the causal one: at this size and training budget it has not learned to read a_t "
                       "from token t+1")
        else:
            verdict = "above the causal one" if bidir > causal else "below the causal one"
        lines.append(f"- Here the bidirectional STRL ({pct(bidir)}) is {verdict} ({pct(causal)}, std over seeds up to {pct(spread)}).")
    succ = {m: _success(results, m) for m in results.runs}
    lines.append("- Closed loop (the policy drives the maze itself): success " + ", ".join(f"{m} {pct(v)}" for m, v in succ.items())
                 + ". Per-step accuracy under teacher forcing does not show whether the policy reaches the goal.")
    ratios = [rep["energy"][p]["joules_per_decision"] / ann[p]["joules_per_decision"]
              for m, runs in results.runs.items() if m.startswith("strl") for r in runs if (rep := r.energy)
              for ann in [tables.dense_ann_energy(rep)] for p in rep["energy"] if p in ann]
    if ratios:
        word = "more" if min(ratios) > 1 else ("less" if max(ratios) < 1 else "more on some profiles and less on others")
        lines.append(f"- Energy: per decision, the STRL models cost {min(ratios):.2f}x to {max(ratios):.2f}x their own network run as a "
                     f"dense ANN, i.e. {word} than the ANN (see the energy table for each profile and the DT).")
    if walls is not None:
        lines.append(f"- With the four neighbouring wall bits observed (`--obs xy+walls`), causal STRL reaches {pct(walls)} per step "
                     f"and {pct(succ.get('strl-causal-walls'))} closed-loop success: unseen mazes become solvable.")
    return "\n".join(lines)


def render(root: Path) -> Path:
    """Write root/reproduction.md, root/reproduction.html and root/figures/*.png; return the .md path."""
    import markdown

    results = load_results(root)
    figs = Path(root) / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    g = results.grid
    parts = [
        "# Reproduction: Energy-Efficient Deep RL with Spiking Transformers (STRL)",
        f"Preset `{g['preset']}`, {g['seeds']} seed(s) per model, models: {', '.join(g['models'])}. "
        f"Dataset: {g['data_config']['n_mazes']} mazes of {g['data_config']['size']}x{g['data_config']['size']}, "
        f"T_max {g['data_config']['t_max']}; training: {g['train_config']['epochs']} epochs, batch {g['train_config']['batch_size']}, "
        f"lr {g['train_config']['lr']}. Values are mean ± std over seeds. Paper numbers are from the paper's Tables 1 and 2 "
        "(preset `paper`, one run per number).",
        "## What the numbers mean", interpretation(results),
        "## Table 2: test loss and accuracy", _md(tables.test_table(results)),
        "## Closed loop on held-out mazes", _md(tables.closed_loop_table(results)),
        "## Blind baselines (test split)", _md(tables.baselines_table(results)),
        "## Energy per decision", _md(tables.energy_table(results)),
    ]
    if results.maze2d:
        m = results.maze2d
        ref = m.get("d4rl_reference", {})
        base = m.get("blind_baselines_val", {})
        parts += [
            "## D4RL maze2d-umaze-v1 (paper Table 3)",
            f"Data: {m.get('task', '')}. Blind baselines on validation tokens: "
            + ", ".join(f"{k} {100 * v:.2f}%" for k, v in base.items())
            + ". Reference D4RL scores in this environment: "
            + ", ".join(f"{k} {v['normalized_score']:.1f}" for k, v in ref.items() if isinstance(v, dict)) + ".",
            _md(tables.maze2d_table(results)),
        ]
    for model in results.runs:
        parts += [f"## Table 1: per-epoch metrics, {model}", _md(tables.epoch_table(results, model))]
        for metric in ("loss", "accuracy"):
            name = _figure(figs / f"curves-{model}-{metric}.png", lambda ax, m=model, k=metric: plots.plot_curves(results, m, k, ax))
            parts.append(f"![{model} {metric}](figures/{name})")
        name = _figure(figs / f"confusion-{model}.png", lambda ax, m=model: plots.plot_confusion(results, m, ax), (4.5, 4))
        parts.append(f"![{model} confusion](figures/{name})")
    if results.runs:
        parts.append("## Figures: closed loop and energy")
        parts.append(f"![closed loop](figures/{_figure(figs / 'closed-loop.png', lambda ax: plots.plot_closed_loop(results, ax))})")
        profiles = list(dict.fromkeys(p for runs in results.runs.values() for r in runs if r.energy for p in r.energy["energy"]))
        for profile in profiles:
            name = _figure(figs / f"energy-{profile}.png", lambda ax, p=profile: plots.plot_energy(results, p, ax))
            parts.append(f"![energy {profile}](figures/{name})")
    text = "\n\n".join(parts) + "\n"
    md_path = Path(root) / "reproduction.md"
    write_text(md_path, text)
    html = markdown.markdown(text, extensions=["tables"])
    write_text(md_path.with_suffix(".html"), f"<!doctype html><meta charset='utf-8'><title>STRL reproduction</title>\n{html}\n")
    return md_path
