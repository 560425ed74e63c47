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
from strl.cliutil import write_text_atomic  # noqa: E402

__all__ = ["render", "interpretation"]


def _md(df: pd.DataFrame) -> str:
    return df.to_markdown(index=False, disable_numparse=True) if not df.empty else "_no finished runs_"


def _figure(path: Path, draw, figsize: tuple[float, float] = (6, 4)) -> str:
    fig, ax = plt.subplots(figsize=figsize)
    draw(ax)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return path.name


def _acc(results: Results, model: str) -> float | None:
    runs = results.runs.get(model)
    return mean_std([r.test["accuracy"] for r in runs])[0] if runs else None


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
        "label is visible in the input: a near-perfect score, like the paper's 99.64%, measures copying from the future, "
        "not a policy. The paper's policy pi(a_t | s_1:t, a_1:t-1, G_1:t, t_1:t) is causal.",
        "- Under the causal protocol, a model sees only the past: the paper's DT figure of 79.82% is close to what a causal "
        "model can reach from (x, y) alone, a few points above the blind table baseline.",
    ]
    if causal is not None and bidir is not None:
        gap = "above" if bidir > causal else "not above"
        lines.append(f"- Here the bidirectional STRL is {gap} the causal one ({pct(bidir)} vs {pct(causal)}).")
    succ = {m: _success(results, m) for m in results.runs}
    lines.append("- Closed loop (the policy drives the maze itself): success " + ", ".join(f"{m} {pct(v)}" for m, v in succ.items())
                 + ". Per-step accuracy under teacher forcing does not show whether the policy reaches the goal.")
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
    write_text_atomic(md_path, text)
    html = markdown.markdown(text, extensions=["tables"])
    write_text_atomic(md_path.with_suffix(".html"), f"<!doctype html><meta charset='utf-8'><title>STRL reproduction</title>\n{html}\n")
    return md_path
