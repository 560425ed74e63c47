"""The D4RL maze2d source's part of the report: the grid's maze2d-* rows (paper Table 3, scored on
the validation split, closed loop in MuJoCo) and the tiny-preset study of `maze2d.json`
(benchmarks/maze2d_runs.py), beside the paper's Table 3 numbers (seed/000_628dcb6e1a6694d0.txt).
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from strl.reports import schema
from strl.reports.results import Results
from strl.reports.sections import Section, md, pct, stat
from strl.reports.tables import fmt, maze2d_models, spread

__all__ = ["TABLE3_MAZE2D_EPOCHS", "MAZE2D_FINAL", "maze2d_grid_table", "maze2d_table", "GRID_ROWS", "STUDY"]

# epoch: (train loss, train acc, val loss, val acc) -- paper Table 3 (maze2d-umaze-v1); accuracies are fractions
TABLE3_MAZE2D_EPOCHS: dict[int, tuple[float, float, float, float]] = {
    1: (0.1406, 0.9532, 0.0758, 0.9716),
    5: (0.0432, 0.9832, 0.0328, 0.9883),
    10: (0.0246, 0.9907, 0.0214, 0.9920),
}

# maze2d-umaze-v1 after 20 epochs, from the paper's text: (train acc, val acc)
MAZE2D_FINAL: tuple[float, float] = (0.9955, 0.9959)


def maze2d_grid_table(results: Results) -> pd.DataFrame:
    """The maze2d rows: validation split (maze2d has no test split) and MuJoCo closed loop, beside
    the paper's Table 3 (its epoch 10 and its final 20-epoch figure)."""
    rows = []
    for model in maze2d_models(results):
        runs = results.runs[model]
        c0 = runs[0].closed_loop
        rows.append({
            "model": model, "attention": results.grid["models"][model]["attention"], "seeds": len(runs),
            "val loss": fmt([r.test["loss"] for r in runs]), "val acc": fmt([r.test["accuracy"] for r in runs], True),
            "val acc range": spread([r.test["accuracy"] for r in runs], True),
            f"success ({c0['t_max']} steps)": fmt([r.closed_loop["success_rate"] for r in runs], True),
            "D4RL score": fmt([r.closed_loop.get("normalized_score") for r in runs]),
            "paper val acc (epoch 10 / 20)": f"{100 * TABLE3_MAZE2D_EPOCHS[10][3]:.2f}% / {100 * MAZE2D_FINAL[1]:.2f}%",
        })
    return pd.DataFrame(rows)


def maze2d_table(results: Results) -> pd.DataFrame:
    """The study's runs (maze2d.json) per epoch beside the paper's Table 3, with their closed-loop D4RL score."""
    rows = []
    for name, run in (results.studies.get("maze2d") or {}).get("runs", {}).items():
        c = run.get("closed_loop", {})
        for h in run["history"]:
            paper = TABLE3_MAZE2D_EPOCHS.get(h["epoch"])
            rows.append({
                "run": name, "epoch": h["epoch"], "train loss": f"{h['train_loss']:.4f}",
                "train acc": f"{100 * h['train_accuracy']:.2f}%",
                "val loss": f"{h['val_loss']:.4f}", "val acc": f"{100 * h['val_accuracy']:.2f}%",
                "paper val acc": f"{100 * paper[3]:.2f}%" if paper else "-",
                "success (300 steps)": f"{100 * c['success_rate']:.0f}%"
                if h["epoch"] == run.get("best_epoch") and c else "",
                "D4RL score": f"{c['normalized_score']:.1f}" if h["epoch"] == run.get("best_epoch") and c else "",
            })
    return pd.DataFrame(rows)


def _lines(results: Results) -> list[str]:
    """The maze2d rows' validation accuracy and D4RL score, for "What the numbers mean"."""
    m2 = {m: stat(results, m, lambda r: r.test["accuracy"]) for m in maze2d_models(results)}
    score = {m: stat(results, m, lambda r: r.closed_loop.get("normalized_score")) for m in m2}
    return ["- maze2d (regenerated D4RL maze2d-umaze-v1, validation split, 300-step MuJoCo episodes): "
            + ", ".join(f"{m} {pct(v[0])} per step, D4RL score {score[m][0]:.1f}" for m, v in m2.items())
            + "; the paper reports 99.59% validation accuracy after 20 epochs and no closed-loop score."]


def _grid_table(results: Results) -> list[str]:
    """Table 3 of the grid's maze2d rows."""
    return ["## Table 3: maze2d (regenerated D4RL maze2d-umaze-v1)",
            "Scored on the validation split (maze2d has no test split); closed loop in MuJoCo from D4RL's start "
            "states; the D4RL score is normalised as D4RL does (0 random, 100 expert).",
            md(maze2d_grid_table(results))]


def _study_parts(results: Results, figs: Path) -> list[str]:
    """The tiny-preset D4RL maze2d study from maze2d.json (paper Table 3)."""
    m = results.studies["maze2d"]
    ref = m.get("d4rl_reference", {})
    base = m.get("blind_baselines_val", {})
    return [
        "## D4RL maze2d-umaze-v1: the tiny-preset study (paper Table 3)",
        f"From `maze2d.json` (benchmarks/maze2d_runs.py). Data: {m.get('task', '')}. Blind baselines on validation "
        "tokens: " + ", ".join(f"{k} {100 * v:.2f}%" for k, v in base.items())
        + ". Reference D4RL scores in this environment: "
        + ", ".join(f"{k} {v['normalized_score']:.1f}" for k, v in ref.items() if isinstance(v, dict)) + ".",
        md(maze2d_table(results)),
    ]


# the grid's maze2d-* rows: a line of the interpretation and Table 3 among the grid's tables
GRID_ROWS = Section("maze2d rows", applies=lambda results: bool(maze2d_models(results)),
                    summary=_lines, among_tables=_grid_table)
# the tiny-preset study, when the folder holds its maze2d.json
STUDY = Section("maze2d study", applies=lambda results: bool(results.studies.get("maze2d")),
                parts=_study_parts, study="maze2d", study_schema=schema.MAZE2D_STUDY)
