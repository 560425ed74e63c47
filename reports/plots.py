"""matplotlib figures of a results folder (a study's own figures sit in its module). Every function
takes `ax=` and returns the axes; none calls plt.show(). Shading and error bars are +- one std over
seeds, and each figure says so in its legend; energy is drawn on linear axes or as ratios."""

from __future__ import annotations

import numpy as np
from matplotlib.axes import Axes
from matplotlib.patches import Patch

from strl.maze import ACTION_NAMES
from strl.reports.paper import TABLE1_STRL_EPOCHS
from strl.reports.results import Results
from strl.reports.tables import ann_energy, ann_pricing, maze_models

__all__ = ["plot_curves", "plot_compare", "plot_confusion", "plot_closed_loop", "plot_energy", "host_of",
           "host_note", "bar_height", "UJ_PER_J"]

UJ_PER_J = 1e6  # energy axes in microjoules: no "1e-6" offset text to read or to collide with the label


def _curve(results: Results, model: str, key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    runs = results.runs.get(model, [])
    epochs = sorted({h["epoch"] for r in runs for h in r.history})
    vals = np.array([[next((h[key] for h in r.history if h["epoch"] == e), np.nan) for e in epochs]
                     for r in runs], float)
    return np.array(epochs), np.nanmean(vals, 0), (np.nanstd(vals, 0) if len(runs) > 1 else np.zeros(len(epochs)))


def _spread(results: Results, models: list[str]) -> str:
    """What the shading means, for a legend title."""
    n = sorted({len(results.runs.get(m, [])) for m in models})
    seeds = "/".join(map(str, n))
    return f"mean over {seeds} seed(s); shaded: ± 1 std" if max(n, default=0) > 1 else "one seed"


def host_of(results: Results, profile: str) -> str | None:
    """The profile that prices `profile`'s host work (every MAC, so the whole of an ANN or the DT)
    where the folder's energy reports say its chip runs no MAC (a neuromorphic profile); else None."""
    for runs in results.runs.values():
        for r in runs:
            prof = ((r.energy or {}).get("profiles") or {}).get(profile) or {}
            if prof.get("host") and not prof.get("mac_on_chip", True):
                return prof["host"]
    return None


def host_note(profile: str, host: str | None) -> str:
    """The line a figure of a neuromorphic profile carries: the ANNs and the DT are host work."""
    return f"\non {profile}, the ANNs and the DT run on its host, priced at {host}" if host else ""


def bar_height(n: int) -> float:
    """A figure height (inches) that gives each of `n` horizontal bar groups room for its label."""
    return 1.6 + 0.3 * n


def plot_curves(results: Results, model: str, metric: str, ax: Axes) -> Axes:
    """Train and validation `metric` ("loss" or "accuracy") per epoch (paper Figures 2 and 4)."""
    for split, colour in (("train", "tab:blue"), ("val", "tab:red")):
        x, m, s = _curve(results, model, f"{split}_{metric}")
        ax.plot(x, m, marker="o", color=colour, label=f"{split}")
        ax.fill_between(x, m - s, m + s, color=colour, alpha=0.2)
    ax.set_xlabel("epoch")
    ax.set_ylabel(metric)
    ax.set_title(f"{model}: {metric}")
    ax.legend(title=_spread(results, [model]), title_fontsize=7, fontsize=7)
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
    ax.legend(fontsize=7, title=_spread(results, models), title_fontsize=7)
    return ax


def plot_confusion(results: Results, model: str, ax: Axes) -> Axes:
    """Confusion matrix on the held-out split the runs were scored on (test on the grids, val for a
    source without a test split: their `split`), summed over seeds, rows normalised (paper Figure 3)."""
    runs = results.runs[model]
    split = "/".join(sorted({r.test.get("split", "test") for r in runs}))
    conf = np.sum([np.array(r.test["confusion"]) for r in runs], axis=0).astype(float)
    norm = conf / np.maximum(conf.sum(1, keepdims=True), 1)
    ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    for i in range(norm.shape[0]):
        for j in range(norm.shape[1]):
            ax.text(j, i, f"{norm[i, j]:.2f}", ha="center", va="center", color="white" if norm[i, j] > 0.5 else "black")
    ax.set_xticks(range(4), ACTION_NAMES)
    ax.set_yticks(range(4), ACTION_NAMES)
    ax.set_xlabel("predicted")
    ax.set_ylabel("expert")
    ax.set_title(f"{model}: {split} confusion\n(rows sum to 1; {len(runs)} seed(s) summed)", fontsize=9)
    return ax


def plot_closed_loop(results: Results, ax: Axes) -> Axes:
    """Closed-loop success rate and SPL per grid-maze model, mean over seeds with +- one std bars."""
    models = maze_models(results)
    y = np.arange(len(models))
    seeds = "/".join(map(str, sorted({len(results.runs[m]) for m in models})))
    kinds = (("success_rate", "success rate"), ("spl", "SPL (success weighted by path length)"))
    for k, (key, label) in enumerate(kinds):
        vals = [[v for r in results.runs[m] if (v := r.closed_loop.get(key)) is not None] for m in models]
        ax.barh(y + (k - 0.5) * 0.4, [np.mean(v) if v else np.nan for v in vals], 0.4,
                xerr=[np.std(v) if v else np.nan for v in vals], label=label,
                error_kw={"elinewidth": 0.8, "capsize": 2})
    ax.set_yticks(y, models, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(0, 1)
    ax.set_xlabel("fraction of held-out episodes")
    ax.set_ylabel("model")
    ax.set_title("closed loop on held-out mazes")
    ax.legend(fontsize=7, title=f"mean over {seeds} seed(s); bars: ± 1 std", title_fontsize=7,
              loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return ax


def _per_decision(side: dict, profile: str) -> tuple[float, float]:
    """(chip, host) joules per decision of one priced side on `profile`: all host where the side was
    priced on another profile (an ANN on a neuromorphic profile is priced on its host)."""
    e = side[profile]
    j = e["joules_per_decision"]
    if e.get("priced_on", profile) != profile:
        return 0.0, j
    total = e.get("joules_total")
    share = e["joules_host"] / total if total and "joules_host" in e else 0.0
    return j * (1 - share), j * share


def plot_energy(results: Results, profile: str, ax: Axes) -> Axes:
    """Energy per decision of each model beside its own network priced as an ANN on one profile
    (zero-skipped for a one-pass ANN priced so, dense otherwise: the legend says which), mean over
    seeds, on a linear axis; the host's share hatched, the model's ratio to that ANN at each bar."""
    def has(r) -> bool:  # both sides priced on `profile` (a hand-edited report may lack one: left out)
        if not r.energy or profile not in r.energy["energy"]:
            return False
        try:
            return profile in ann_energy(r.energy)
        except (KeyError, TypeError):
            return False

    models = [m for m, runs in results.runs.items() if any(has(r) for r in runs)]
    y = np.arange(len(models))
    def mean_uj(side) -> np.ndarray:  # (models, 2): chip and host microjoules, mean over seeds
        return UJ_PER_J * np.array([np.mean([_per_decision(side(r.energy), profile) for r in results.runs[m] if has(r)],
                                            0) for m in models]).reshape(-1, 2)

    ours, ann = mean_uj(lambda rep: rep["energy"]), mean_uj(ann_energy)
    how = "/".join(sorted({ann_pricing(r.energy) for m in models for r in results.runs[m] if has(r)}))
    host = host_of(results, profile)
    for k, (vals, label, colour) in enumerate(((ours, "model", "tab:blue"),
                                               (ann, f"same network as an ANN ({how})", "tab:orange"))):
        pos = y + (k - 0.5) * 0.4
        ax.barh(pos, vals[:, 0], 0.4, color=colour, label=label)
        ax.barh(pos, vals[:, 1], 0.4, left=vals[:, 0], color=colour, alpha=0.45, hatch="///", edgecolor="white")
    handles, _ = ax.get_legend_handles_labels()
    if ann[:, 1].any() or ours[:, 1].any():
        handles.append(Patch(facecolor="lightgray", edgecolor="gray", hatch="///",
                             label=f"hatched: host work ({host or profile} prices)"))
    for yi, o, a in zip(y, ours.sum(1), ann.sum(1)):
        if a:
            ax.annotate(f"{o / a:.2f}x", (max(o, a), yi), xytext=(3, 0), textcoords="offset points", va="center",
                        fontsize=7)
    ax.set_yticks(y, models, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(0, 1.15 * max(ours.sum(1).max(initial=0), ann.sum(1).max(initial=0)) or 1)
    ax.set_xlabel(f"µJ per decision ({profile}; mean over seeds; label: model / ANN)")
    ax.set_ylabel("model")
    ax.set_title(f"energy per decision ({profile}){host_note(profile, host)}", fontsize=9)
    ax.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return ax
