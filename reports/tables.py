"""pandas tables of a results folder: the paper's Tables 1 and 2 beside ours, closed loop,
blind baselines and energy per decision. Values are mean and std over seeds."""

from __future__ import annotations

import numpy as np
import pandas as pd

from reports.paper import TABLE1_STRL_EPOCHS, TABLE2_TEST, TABLE3_MAZE2D_EPOCHS
from reports.results import Results

__all__ = ["epoch_table", "test_table", "closed_loop_table", "baselines_table", "energy_table", "dense_ann_energy", "maze2d_table",
           "mean_std"]


def mean_std(values: list[float]) -> tuple[float, float]:
    arr = np.asarray([v for v in values if v is not None], dtype=float)
    if arr.size == 0:
        return float("nan"), float("nan")
    return float(arr.mean()), float(arr.std(ddof=1)) if arr.size > 1 else 0.0


def fmt(values: list[float], pct: bool = False) -> str:
    m, s = mean_std(values)
    if np.isnan(m):
        return "-"
    return f"{100 * m:.2f} ± {100 * s:.2f}%" if pct else f"{m:.4f} ± {s:.4f}"


def epoch_table(results: Results, model: str) -> pd.DataFrame:
    """Per-epoch train/val loss and accuracy of one model (Table 1), with the paper's STRL."""
    runs = results.runs.get(model, [])
    epochs = sorted({h["epoch"] for r in runs for h in r.history})
    rows = []
    for e in epochs:
        per = [next((h for h in r.history if h["epoch"] == e), None) for r in runs]
        per = [h for h in per if h is not None]
        paper = TABLE1_STRL_EPOCHS.get(e)
        rows.append({
            "epoch": e,
            "train loss": fmt([h["train_loss"] for h in per]), "train acc": fmt([h["train_accuracy"] for h in per], True),
            "val loss": fmt([h["val_loss"] for h in per]), "val acc": fmt([h["val_accuracy"] for h in per], True),
            "paper train loss": f"{paper[0]:.4f}" if paper else "-", "paper train acc": f"{100 * paper[1]:.2f}%" if paper else "-",
            "paper val loss": f"{paper[2]:.4f}" if paper else "-", "paper val acc": f"{100 * paper[3]:.2f}%" if paper else "-",
        })
    return pd.DataFrame(rows)


def _paper_key(model: str) -> str | None:
    """The paper's row for a grid model: its DT, its STRL; none for our extra walls row."""
    return {"dt": "dt", "strl-causal": "strl", "strl-bidirectional": "strl"}.get(model)


def test_table(results: Results) -> pd.DataFrame:
    """Test loss and accuracy per model (Table 2) with the paper's numbers beside ours."""
    rows = []
    for model, runs in results.runs.items():
        paper = TABLE2_TEST.get(_paper_key(model) or "")
        rows.append({
            "model": model, "seeds": len(runs),
            "test loss": fmt([r.test["loss"] for r in runs]), "test acc": fmt([r.test["accuracy"] for r in runs], True),
            "path fidelity": fmt([r.test["path_fidelity"] for r in runs], True),
            "paper test loss": f"{paper[0]:.4f}" if paper else "-", "paper test acc": f"{100 * paper[1]:.2f}%" if paper else "-",
        })
    return pd.DataFrame(rows)


def closed_loop_table(results: Results) -> pd.DataFrame:
    rows = []
    for model, runs in results.runs.items():
        c0 = runs[0].closed_loop
        rows.append({
            "model": model, "episodes": c0["episodes"], "horizon": c0["t_max"], "target return": f"{c0['target_return']:.2f}",
            "success": fmt([r.closed_loop["success_rate"] for r in runs], True), "SPL": fmt([r.closed_loop["spl"] for r in runs]),
            "length / A*": fmt([r.closed_loop["path_length_ratio"] for r in runs]),
        })
    return pd.DataFrame(rows)


def baselines_table(results: Results) -> pd.DataFrame:
    return pd.DataFrame([
        {"observation": obs, "majority": f"{100 * b['majority']:.2f}%", "repeat previous action": f"{100 * b['repeat']:.2f}%",
         "table P(a | x, y, a_prev)": f"{100 * b['table']:.2f}%", "tokens": b["tokens"]}
        for obs, b in results.baselines.items()
    ])


def dense_ann_energy(report: dict) -> dict:
    """Per-profile energy of the same network priced as a dense ANN, from a strl-energy report."""
    return report.get("ann_baseline", {}).get("dense_same_network", {}).get("energy", {})


def energy_table(results: Results) -> pd.DataFrame:
    """Joules per decision per profile for each model and its dense-ANN twin (from energy.json)."""
    rows = []
    for model, runs in results.runs.items():
        reports = [r.energy for r in runs if r.energy]
        if not reports:
            continue
        for profile in dict.fromkeys(p for rep in reports for p in rep["energy"]):
            ours = [rep["energy"][profile]["joules_per_decision"] for rep in reports if profile in rep["energy"]]
            ann = [dense_ann_energy(rep)[profile]["joules_per_decision"] for rep in reports if profile in dense_ann_energy(rep)]
            m, s = mean_std(ours)
            a, _ = mean_std(ann)
            rows.append({"model": model, "profile": profile, "J / decision": f"{m:.3e} ± {s:.1e}",
                         "dense ANN J / decision": f"{a:.3e}" if ann else "-",
                         "model / ANN": f"{m / a:.3f}" if ann and a else "-"})
    return pd.DataFrame(rows)


def maze2d_table(results: Results) -> pd.DataFrame:
    """maze2d runs per epoch beside the paper's Table 3, with their closed-loop D4RL score."""
    rows = []
    for name, run in (results.maze2d or {}).get("runs", {}).items():
        c = run.get("closed_loop", {})
        for h in run["history"]:
            paper = TABLE3_MAZE2D_EPOCHS.get(h["epoch"])
            rows.append({
                "run": name, "epoch": h["epoch"], "train loss": f"{h['train_loss']:.4f}", "train acc": f"{100 * h['train_accuracy']:.2f}%",
                "val loss": f"{h['val_loss']:.4f}", "val acc": f"{100 * h['val_accuracy']:.2f}%",
                "paper val acc": f"{100 * paper[3]:.2f}%" if paper else "-",
                "success (300 steps)": f"{100 * c['success_rate']:.0f}%" if h["epoch"] == run.get("best_epoch") and c else "",
                "D4RL score": f"{c['normalized_score']:.1f}" if h["epoch"] == run.get("best_epoch") and c else "",
            })
    return pd.DataFrame(rows)
