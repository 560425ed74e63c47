"""Plots of a saved EnergyReport. Each takes `ax=` and returns the artists; `write_plots` saves
PNGs with matplotlib's Agg canvas (no pyplot, no display)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from strl.energy.report import EnergyReport
from strl.files import atomic_path

__all__ = ["plot_firing_rates", "plot_energy_by_profile", "plot_breakdown", "plot_breakeven", "write_plots",
           "PLOT_FILES"]

PLOT_FILES = ("firing_rate.png", "energy_per_decision.png", "op_breakdown.png", "breakeven.png")


def plot_firing_rates(report: EnergyReport, ax) -> Any:
    """Firing rate of every LIF layer."""
    lif = [la for la in report.layers if la["firing_rate"] is not None]
    y = np.arange(len(lif))
    bars = ax.barh(y, [la["firing_rate"] for la in lif], color="tab:blue")
    ax.set_yticks(y, [la["name"] for la in lif], fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("firing rate (spikes per neuron per micro-step)")
    ax.set_title(f"firing rate per LIF layer ({report.kind}, {report.split})")
    return bars


def plot_energy_by_profile(report: EnergyReport, ax) -> Any:
    """Joules per decision per profile: the model, the dense ANN and the baseline checkpoint."""
    profiles = list(report.energy)
    series = [(report.kind.upper(), [report.energy[p]["joules_per_decision"] or 0 for p in profiles])]
    dense = report.ann_baseline["dense_same_network"]["energy"]
    series.append(("dense ANN (same net)", [dense[p]["joules_per_decision"] or 0 for p in profiles]))
    for key in ("zero_skip_same_network", "checkpoint", "checkpoint_dense"):
        side = report.ann_baseline.get(key)
        if side:
            name = "zero-skip ANN (same net)" if key == "zero_skip_same_network" else \
                f"{side['kind'].upper()} baseline ({side['pricing']})"
            series.append((name, [side["energy"][p]["joules_per_decision"] or 0 for p in profiles]))
    x = np.arange(len(profiles))
    w = 0.8 / len(series)
    artists = [ax.bar(x + i * w - 0.4 + w / 2, vals, w, label=name) for i, (name, vals) in enumerate(series)]
    ax.set_xticks(x, profiles)
    ax.set_yscale("log")
    ax.set_ylabel("J per decision")
    ax.set_title("energy per decision by profile (ANN baselines priced on CMOS)")
    ax.legend(fontsize=8)
    return artists


def plot_breakdown(report: EnergyReport, ax) -> Any:
    """Stacked joules per decision by op kind for each profile."""
    profiles = list(report.energy)
    ops = list(next(iter(report.energy.values()))["breakdown"]) if profiles else []
    bottom = np.zeros(len(profiles))
    artists = []
    for op in ops:
        vals = np.array([report.energy[p]["breakdown"][op]["joules"] / max(report.tokens, 1) for p in profiles])
        if not vals.any():
            continue
        artists.append(ax.bar(profiles, vals, bottom=bottom, label=op))
        bottom += vals
    ax.set_ylabel("J per decision")
    ax.set_title("energy by op kind (host work included)")
    ax.legend(fontsize=7)
    return artists


def breakeven_curve(entry: dict[str, Any], rates: np.ndarray) -> np.ndarray:
    """Ratio to the twin at each firing rate under energy.breakeven's linear model."""
    s = rates / entry["firing_rate"]
    return (entry["spike_free_joules_per_decision"] + s * entry["spike_joules_per_decision"]) \
        / entry["twin_joules_per_decision"]


def plot_breakeven(report: EnergyReport, ax, dataflow: str | None = None) -> Any:
    """Ratio to the strongest fair twin against the firing rate, per profile (energy.breakeven),
    the measured rate marked and 1 (break-even) drawn; empty for an ANN."""
    dataflow = dataflow or (report.pricing or {}).get("dataflow", "per-token")
    entries = {p: by_df[dataflow] for p, by_df in report.breakeven.items() if dataflow in by_df}
    entries = {p: e for p, e in entries.items() if e["firing_rate"]}
    artists = []
    if not entries:
        ax.set_title("break-even: no spiking model or no twin in this report")
        return artists
    top = max(2 * e["firing_rate"] for e in entries.values())
    top = max([top] + [1.2 * e["breakeven_firing_rate"] for e in entries.values() if e["breakeven_firing_rate"]])
    rates = np.linspace(0.0, top, 200)
    for p, e in entries.items():
        (line,) = ax.plot(rates, breakeven_curve(e, rates), label=f"{p} (twin: {e['twin']})")
        ax.plot([e["firing_rate"]], [e["ratio"]], "o", color=line.get_color())
        artists.append(line)
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.set_xlabel("mean firing rate (measured: dots; spikes scaled linearly)")
    ax.set_ylabel("J per decision / twin's")
    ax.set_title(f"break-even against the strongest fair twin ({dataflow})")
    ax.legend(fontsize=7)
    return artists


def write_plots(report: EnergyReport, out_dir: Path) -> list[Path]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, fn in zip(PLOT_FILES, (plot_firing_rates, plot_energy_by_profile, plot_breakdown, plot_breakeven)):
        fig = Figure(figsize=(8, 5), layout="constrained")
        FigureCanvasAgg(fig)
        fn(report, fig.add_subplot())
        path = out_dir / name
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=100, format="png")
        paths.append(path)
    return paths
