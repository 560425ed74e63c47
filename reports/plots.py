"""matplotlib figures of a results folder (a study's own figures sit in its module). Every function
takes `ax=` and returns the artists' axes; none calls plt.show(). Shading is +- one std over seeds."""

from __future__ import annotations

import numpy as np
from matplotlib.axes import Axes

from strl.maze import ACTION_NAMES
from strl.reports.paper import TABLE1_STRL_EPOCHS
from strl.reports.results import Results
from strl.reports.tables import ann_energy, ann_pricing, maze_models

__all__ = ["plot_curves", "plot_compare", "plot_confusion", "plot_closed_loop", "plot_energy"]


def _curve(results: Results, model: str, key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    runs = results.runs.get(model, [])
    epochs = sorted({h["epoch"] for r in runs for h in r.history})
    vals = np.array([[next((h[key] for h in r.history if h["epoch"] == e), np.nan) for e in epochs]
                     for r in runs], float)
    return np.array(epochs), np.nanmean(vals, 0), (np.nanstd(vals, 0) if len(runs) > 1 else np.zeros(len(epochs)))


def plot_curves(results: Results, model: str, metric: str, ax: Axes) -> Axes:
    """Train and validation `metric` ("loss" or "accuracy") per epoch (paper Figures 2 and 4)."""
    for split, colour in (("train", "tab:blue"), ("val", "tab:red")):
        x, m, s = _curve(results, model, f"{split}_{metric}")
        ax.plot(x, m, marker="o", color=colour, label=f"{split}")
        ax.fill_between(x, m - s, m + s, color=colour, alpha=0.2)
    ax.set_xlabel("epoch")
    ax.set_ylabel(metric)
    ax.set_title(f"{model}: {metric}")
    ax.legend()
    return ax


def plot_compare(results: Results, models: list[str], key: str, ax: Axes, paper: bool = True) -> Axes:
    """One per-epoch metric (e.g. "val_accuracy") of several models against the fraction of
    training, mean +- std over seeds (causal against bidirectional: the paper's Figures 2 and 3),
    with the paper's STRL (Table 1) at the same fractions when `paper`."""
    for model in models:
        x, m, s = _curve(results, model, key)
        if len(x) == 0:
            continue
        f = x / x.max()
        ax.plot(f, m, marker=".", label=model)
        ax.fill_between(f, m - s, m + s, alpha=0.2)
    col = {"train_loss": 0, "train_accuracy": 1, "val_loss": 2, "val_accuracy": 3}.get(key)
    if paper and col is not None:
        ax.plot([e / 10 for e in TABLE1_STRL_EPOCHS], [v[col] for v in TABLE1_STRL_EPOCHS.values()], "k--", marker="x",
                label="paper STRL (Table 1)")
    ax.set_xlabel("fraction of training")
    ax.set_ylabel(key.replace("_", " "))
    ax.set_title(f"{key.replace('_', ' ')} per epoch")
    ax.legend(fontsize=7)
    return ax


def plot_confusion(results: Results, model: str, ax: Axes) -> Axes:
    """Test confusion matrix summed over seeds, rows normalised (paper Figure 3)."""
    conf = np.sum([np.array(r.test["confusion"]) for r in results.runs[model]], axis=0).astype(float)
    norm = conf / np.maximum(conf.sum(1, keepdims=True), 1)
    ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    for i in range(norm.shape[0]):
        for j in range(norm.shape[1]):
            ax.text(j, i, f"{norm[i, j]:.2f}", ha="center", va="center", color="white" if norm[i, j] > 0.5 else "black")
    ax.set_xticks(range(4), ACTION_NAMES)
    ax.set_yticks(range(4), ACTION_NAMES)
    ax.set_xlabel("predicted")
    ax.set_ylabel("expert")
    ax.set_title(f"{model}: test confusion")
    return ax


def plot_closed_loop(results: Results, ax: Axes) -> Axes:
    """Closed-loop success rate and SPL per grid-maze model."""
    models = maze_models(results)
    x = np.arange(len(models))
    for k, (key, label) in enumerate((("success_rate", "success"), ("spl", "SPL"))):
        vals = [[v for r in results.runs[m] if (v := r.closed_loop.get(key)) is not None] for m in models]
        ax.bar(x + (k - 0.5) * 0.4, [np.mean(v) for v in vals], 0.4, yerr=[np.std(v) for v in vals], label=label)
    ax.set_xticks(x, models, rotation=20)
    ax.set_ylim(0, 1)
    ax.set_title("closed loop on held-out mazes")
    ax.legend()
    return ax


def plot_energy(results: Results, profile: str, ax: Axes) -> Axes:
    """Energy per decision of each model against its own network priced as an ANN on one profile (log
    scale): zero-skipped for a one-pass ANN priced so, dense otherwise (the legend says which)."""
    models = [m for m, runs in results.runs.items() if any(r.energy and profile in r.energy["energy"] for r in runs)]
    x = np.arange(len(models))
    has = lambda r: r.energy and profile in r.energy["energy"]  # noqa: E731
    ours = [np.mean([r.energy["energy"][profile]["joules_per_decision"] for r in results.runs[m] if has(r)])
            for m in models]
    ann = [np.mean([ann_energy(r.energy)[profile]["joules_per_decision"] for r in results.runs[m] if has(r)])
           for m in models]
    how = "/".join(sorted({ann_pricing(r.energy) for m in models for r in results.runs[m] if has(r)}))
    ax.bar(x - 0.2, ours, 0.4, label="model")
    ax.bar(x + 0.2, ann, 0.4, label=f"same network as an ANN ({how})")
    ax.set_yscale("log")
    ax.set_xticks(x, models, rotation=20)
    ax.set_ylabel("J per decision")
    ax.set_title(f"energy per decision ({profile})")
    ax.legend()
    return ax
