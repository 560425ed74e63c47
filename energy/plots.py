"""Plots of a saved EnergyReport. Each takes `ax=` and returns the artists; `write_plots` saves
PNGs with matplotlib's Agg canvas (no pyplot, no display). Energy is drawn as ratios or on linear
axes (a log axis makes a 0.75x ratio look like a quarter); host work on a neuromorphic profile is
hatched and named."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib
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


def _host(report: EnergyReport, profile: str) -> str | None:
    """The profile that prices `profile`'s host work where its chip runs no MAC, else None."""
    prof = report.profiles.get(profile) or {}
    return prof.get("host") if prof.get("host") and not prof.get("mac_on_chip", True) else None


def _sides(report: EnergyReport) -> list[tuple[str, dict[str, Any]]]:
    """(label, per-profile energy) of each ANN side the report priced."""
    out = [("dense ANN (same net)", report.ann_baseline["dense_same_network"]["energy"])]
    for key in ("zero_skip_same_network", "checkpoint", "checkpoint_dense"):
        side = report.ann_baseline.get(key)
        if side:
            name = "zero-skip ANN (same net)" if key == "zero_skip_same_network" else \
                f"{side['kind'].upper()} baseline ({side['pricing']})"
            out.append((name, side["energy"]))
    return out


def plot_energy_by_profile(report: EnergyReport, ax) -> Any:
    """The model's joules per decision over each ANN side's, per profile, on a linear axis with 1
    (equal energy) drawn; each bar says its ratio, each profile the model's joules. On a neuromorphic
    profile the ANN sides run on its host (the tick label says at which prices)."""
    profiles = list(report.energy)
    x = np.arange(len(profiles))
    sides = _sides(report)
    w = 0.8 / len(sides)
    artists = []
    for i, (name, energy) in enumerate(sides):
        ratios = [report.energy[p]["joules_per_decision"] / energy[p]["joules_per_decision"]
                  if p in energy and energy[p]["joules_per_decision"] else np.nan for p in profiles]
        bars = ax.bar(x + i * w - 0.4 + w / 2, ratios, w, label=f"{report.kind.upper()} / {name}")
        ax.bar_label(bars, fmt="%.2fx", fontsize=6, padding=1)
        artists.append(bars)
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ticks = [f"{p}\n{report.energy[p]['joules_per_decision']:.2e} J"
             + (f"\nANNs at {h} (host)" if (h := _host(report, p)) else "") for p in profiles]
    ax.set_xticks(x, ticks, fontsize=7)
    ax.set_ylim(bottom=0)
    ax.set_ylabel(f"{report.kind.upper()} J per decision / ANN's (below 1: the model costs less)")
    ax.set_title(f"energy per decision against the ANN baselines ({report.split} split)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return artists


def plot_breakdown(report: EnergyReport, ax) -> Any:
    """Stacked joules per decision by op kind for each profile (linear axis); work a neuromorphic
    profile leaves to its host is hatched."""
    profiles = list(report.energy)
    ops = list(next(iter(report.energy.values()))["breakdown"]) if profiles else []
    bottom = np.zeros(len(profiles))
    artists = []
    hatched = False
    colours = matplotlib.colormaps["tab20"].colors  # one colour per op kind (there are more than ten)
    for k, op in enumerate(ops):
        vals = np.array([1e6 * report.energy[p]["breakdown"][op]["joules"] / max(report.tokens, 1) for p in profiles])
        if not vals.any():
            continue
        host = ["///" if str(report.energy[p]["breakdown"][op].get("where", "")).startswith("host") else None
                for p in profiles]
        bars = ax.bar(profiles, vals, bottom=bottom, label=op, color=colours[k % len(colours)])
        for bar, h in zip(bars, host):
            bar.set_hatch(h)
            hatched = hatched or h is not None
        artists.append(bars)
        bottom += vals
    if hatched:
        hosts = sorted({h for p in profiles if (h := _host(report, p))})
        ax.bar([0], [0], color="white", edgecolor="k", hatch="///", label=f"host work ({', '.join(hosts)} prices)")
    ax.set_ylabel("µJ per decision")
    ax.set_title(f"energy by op kind, host work included ({report.split} split)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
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
        host = f", twin at {h} host prices" if (h := _host(report, p)) else ""
        (line,) = ax.plot(rates, breakeven_curve(e, rates), label=f"{p} (twin: {e['twin']}{host})")
        ax.plot([e["firing_rate"]], [e["ratio"]], "o", color=line.get_color())
        artists.append(line)
    ax.plot([], [], "o", color="gray", label="measured firing rate")
    ax.axhline(1.0, color="k", lw=0.8, ls="--", label="break-even (ratio 1)")
    ax.set_ylim(bottom=0)
    ax.set_xlabel("mean firing rate (spikes scaled linearly from the measured one)")
    ax.set_ylabel("J per decision / twin's")
    ax.set_title(f"break-even against the strongest fair twin ({dataflow})")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return artists


def write_plots(report: EnergyReport, out_dir: Path) -> list[Path]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out_dir = Path(out_dir)
    made = [d for d in (out_dir, *out_dir.parents) if not d.exists()]  # the folders this call creates
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    try:
        for name, fn in zip(PLOT_FILES, (plot_firing_rates, plot_energy_by_profile, plot_breakdown, plot_breakeven)):
            fig = Figure(figsize=(10, 5), layout="constrained")
            FigureCanvasAgg(fig)
            fn(report, fig.add_subplot())
            path = out_dir / name
            with atomic_path(path) as tmp:
                fig.savefig(tmp, dpi=100, format="png")
            paths.append(path)
    except BaseException:
        for d in made:  # a failed call (a full disk) leaves no empty folder of its own behind
            try:
                d.rmdir()
            except OSError:
                break
        raise
    return paths
