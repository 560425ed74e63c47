"""pandas tables of a results folder: the paper's Tables 1 and 2 beside ours, closed loop,
blind baselines and energy per decision (a study's or data source's own tables sit in its module).
Values are mean and std over seeds (ddof 1), and the range (min to max) where the spread matters."""

from __future__ import annotations

import numpy as np
import pandas as pd

from strl.reports.paper import TABLE1_STRL_EPOCHS, TABLE2_TEST
from strl.reports.results import Results

__all__ = ["epoch_table", "test_table", "closed_loop_table", "baselines_table", "energy_table",
           "dense_ann_energy", "mean_std", "is_maze2d", "maze_models", "maze2d_models", "aligned_epochs",
           "twin_of", "twin_info", "twin_joules", "twin_reports", "ann_energy", "ann_pricing", "pricing_of",
           "pricing_label", "is_twin_row", "qnn_twin_of"]


def is_maze2d(results: Results, model: str) -> bool:
    """A row trained on the maze2d file (scored on its validation split) rather than the grids."""
    return results.grid["models"].get(model, {}).get("data") == "maze2d"


def maze_models(results: Results) -> list[str]:
    return [m for m in results.runs if not is_maze2d(results, m)]


def maze2d_models(results: Results) -> list[str]:
    return [m for m in results.runs if is_maze2d(results, m)]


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


def spread(values: list[float], pct: bool = False) -> str:
    """min to max over seeds."""
    arr = np.asarray(values, dtype=float)
    if arr.size == 0:
        return "-"
    lo, hi = (100 * arr.min(), 100 * arr.max()) if pct else (arr.min(), arr.max())
    return f"{lo:.2f} to {hi:.2f}%" if pct else f"{lo:.4f} to {hi:.4f}"


def aligned_epochs(n_epochs: int) -> list[tuple[int, int]]:
    """(our epoch, the paper's Table 1 epoch at the same fraction of training): our runs and the
    paper's differ in epoch length (ours: a few dozen steps; the paper's: 50,000 x 0.7 / 32 =
    1,094), so they compare at equal fractions of the budget. Ten rows when we have >= 10 epochs."""
    ours = (sorted({max(1, round(k * n_epochs / 10)) for k in range(1, 11)}) if n_epochs >= 10
            else list(range(1, n_epochs + 1)))
    return [(e, round(10 * e / n_epochs)) for e in ours]


def epoch_table(results: Results, model: str) -> pd.DataFrame:
    """Train/val loss and accuracy of one model at ten points of training (Table 1), beside the
    paper's STRL at the same fraction of its training (`aligned_epochs`)."""
    runs = results.runs.get(model, [])
    n_epochs = max((h["epoch"] for r in runs for h in r.history), default=0)
    rows = []
    for e, k in aligned_epochs(n_epochs):
        per = [next((h for h in r.history if h["epoch"] == e), None) for r in runs]
        per = [h for h in per if h is not None]
        paper = TABLE1_STRL_EPOCHS.get(k) if not is_maze2d(results, model) else None
        rows.append({
            "epoch": e, "step": per[0]["step"] if per else "-", "paper epoch": k if paper else "-",
            "train loss": fmt([h["train_loss"] for h in per]),
            "train acc": fmt([h["train_accuracy"] for h in per], True),
            "val loss": fmt([h["val_loss"] for h in per]), "val acc": fmt([h["val_accuracy"] for h in per], True),
            "paper train loss": f"{paper[0]:.4f}" if paper else "-",
            "paper train acc": f"{100 * paper[1]:.2f}%" if paper else "-",
            "paper val loss": f"{paper[2]:.4f}" if paper else "-",
            "paper val acc": f"{100 * paper[3]:.2f}%" if paper else "-",
        })
    return pd.DataFrame(rows)


def _paper_key(model: str) -> str | None:
    """The paper's row for a grid model: its DT, its STRL; none for our extra rows."""
    return {"dt": "dt", "strl-causal": "strl", "strl-bidirectional": "strl"}.get(model)


def _train_seconds(runs: list) -> list[float]:
    return [sum(h.get("seconds", 0.0) for h in r.history) for r in runs]


def test_table(results: Results) -> pd.DataFrame:
    """Test loss and accuracy per grid-maze model (Table 2) with the paper's numbers beside ours."""
    rows = []
    for model in maze_models(results):
        runs = results.runs[model]
        spec = results.grid["models"].get(model, {})
        rows.append({
            "model": model, "neuron": "ReLU (ANN twin)" if spec.get("kind") in ("ann", "ann-sd")
            else ("-" if spec.get("kind") == "dt" else "LIF"),
            "attention": spec.get("attention", "-"), "observation": spec.get("obs", "-"),
            "previous action": "no" if spec.get("model", {}).get("prev_action_input") is False
            else "yes", "seeds": len(runs),
            "test loss": fmt([r.test["loss"] for r in runs]), "test acc": fmt([r.test["accuracy"] for r in runs], True),
            "test acc range": spread([r.test["accuracy"] for r in runs], True),
            "path fidelity": fmt([r.test["path_fidelity"] for r in runs], True),
            "train s / run": f"{mean_std(_train_seconds(runs))[0]:.0f}",
            "paper test loss": f"{paper[0]:.4f}" if (paper := TABLE2_TEST.get(_paper_key(model) or "")) else "-",
            "paper test acc": f"{100 * paper[1]:.2f}%" if paper else "-",
        })
    return pd.DataFrame(rows)


def closed_loop_table(results: Results) -> pd.DataFrame:
    """Closed loop on held-out grid mazes: success, SPL and path length over the A* length."""
    rows = []
    for model in maze_models(results):
        runs = results.runs[model]
        c0 = runs[0].closed_loop
        rows.append({
            "model": model, "episodes": c0["episodes"], "horizon": c0["t_max"],
            "target return": f"{c0['target_return']:.2f}",
            "success": fmt([r.closed_loop["success_rate"] for r in runs], True),
            "success range": spread([r.closed_loop["success_rate"] for r in runs], True),
            "SPL": fmt([r.closed_loop.get("spl") for r in runs]),
            "length / A*": fmt([r.closed_loop.get("path_length_ratio") for r in runs]),
        })
    return pd.DataFrame(rows)


def baselines_table(results: Results) -> pd.DataFrame:
    """Blind baselines per data (`strl.baselines`): the grid's test split per observation, maze2d's validation split."""
    return pd.DataFrame([
        {"observation": "maze2d (x, y), val split" if obs == "maze2d" else obs,
         "majority": f"{100 * b['majority']:.2f}%",
         "repeat previous action": f"{100 * b['repeat']:.2f}%",
         "table P(a | x, y, a_prev)": f"{100 * b['table']:.2f}%", "tokens": b["tokens"]}
        for obs, b in results.baselines.items()
    ])


def dense_ann_energy(report: dict) -> dict:
    """Per-profile energy of the same network priced as a dense ANN (every synaptic op a MAC), from a
    strl-energy report: the dense figure, kept beside `ann_energy` and labelled dense where shown."""
    return (report.get("ann_baseline") or {}).get("dense_same_network", {}).get("energy", {})


def pricing_of(report: dict) -> dict:
    """The assumptions a report was priced under: its `pricing` (schema 3: dataflow, memory, ann), or
    for an older report its dataflow with the monolithic memory and a dense ANN (all it had)."""
    if report.get("pricing"):
        return dict(report["pricing"])
    return {"dataflow": (report.get("dataflow") or {}).get("name", "profile"),
            "memory": (report.get("dataflow") or {}).get("memory_organisation", "monolithic"), "ann": "dense"}


def ann_pricing(report: dict) -> str:
    """How `ann_energy` prices a report's network as an ANN: "zero-skip" when the report holds its
    zero-skipped network and was priced so, else "dense"."""
    zs = (report.get("ann_baseline") or {}).get("zero_skip_same_network")
    return "zero-skip" if zs and pricing_of(report)["ann"] == "zero-skip" else "dense"


def ann_energy(report: dict) -> dict:
    """Per-profile energy of a report's network as an ANN at its best under the report's pricing: a
    one-pass ANN's own network zero-skipped (`zero_skip_same_network`: no MAC and no weight row for a
    zero input) when the report was priced zero-skip, else the dense figure (`dense_ann_energy`; a
    spiking network's one-pass ANN has no activations to skip). `ann_pricing` says which."""
    if ann_pricing(report) == "zero-skip":
        return report["ann_baseline"]["zero_skip_same_network"]["energy"]
    return dense_ann_energy(report)


def pricing_label(reports: list[dict]) -> str:
    """The pricing of a set of reports in words: "per-token, monolithic memory, ANN zero-skip" (the
    ANN pricing asked; several values joined by "/" when the reports differ)."""
    if not reports:
        return "-"
    ps = [pricing_of(r) for r in reports]
    dataflow, memory, ann = ("/".join(dict.fromkeys(p[k] for p in ps)) for k in ("dataflow", "memory", "ann"))
    return f"{dataflow}, {memory} memory, ANN {ann}"


def _family(spec: dict):
    """The model family of a grid row (its `kind` is the family's registry name), or None."""
    from strl.families import FAMILIES

    return FAMILIES.get(spec.get("kind", ""))


def is_twin_row(results: Results, model: str) -> bool:
    """A trained one-pass ANN twin row: its family is an architecture's `--model ann` (float or QNN)."""
    fam = _family(results.grid["models"].get(model, {}))
    return fam is not None and fam.model == "ann"


def _bits(spec: dict) -> int | None:
    return (spec.get("model") or {}).get("act_bits")


def _twin_rows(results: Results, spec: dict, variant: str, act_bits: int | None) -> list[str]:
    """Grid rows of `variant`'s ANN twin family on the same data, observation and attention as `spec`,
    at `act_bits` (None: the float twin), that have runs."""
    from strl.families import resolve

    twin = resolve("ann", variant).name
    keys = ("obs", "attention", "data")
    return [m for m, s in results.grid["models"].items() if s.get("kind") == twin and _bits(s) == act_bits
            and all(s.get(k) == spec.get(k) for k in keys) and results.runs.get(m)]


def _twinnable(spec: dict) -> bool:
    fam = _family(spec)
    return fam is not None and fam.spiking and spec.get("attention") == "causal" and spec.get("data") != "maze2d"


def twin_info(results: Results, model: str) -> dict | None:
    """The trained ANN twin row that prices `model`, with whether it shares the model's architecture:
    {twin, same_architecture, label}: the row of its own family's twin (strl.families: the ANN family
    of the same `--variant`, float) on the same observation, else the paper STRL's twin (another
    architecture, labelled) while its own has no runs. None for rows that are not causal spiking
    ones (the twins are causal) and for maze2d."""
    spec = results.grid["models"].get(model, {})
    if not _twinnable(spec):
        return None
    variant = _family(spec).variant
    own, paper = _twin_rows(results, spec, variant, None), _twin_rows(results, spec, "paper", None)
    if own:
        return {"twin": own[0], "same_architecture": True, "label": own[0]}
    if paper:
        return {"twin": paper[0], "same_architecture": False,
                "label": f"{paper[0]} (another architecture: its own twin has no runs)"}
    return None


def qnn_twin_of(results: Results, model: str) -> str | None:
    """The equal-bit QNN twin row of a causal spiking row, when it has runs: its own family's twin at
    K = ceil(log2(T_s + 1)) activation bits (strl.quant.equal_bits; 3 bits at T_s 4)."""
    spec = results.grid["models"].get(model, {})
    if not _twinnable(spec):
        return None
    from strl.quant import equal_bits

    t = int((spec.get("model") or {}).get("t_steps", results.grid["model_config"]["t_steps"]))
    rows = _twin_rows(results, spec, _family(spec).variant, equal_bits(t))
    return rows[0] if rows else None


def twin_of(results: Results, model: str) -> str | None:
    """The name of the trained ANN twin row that prices `model` (`twin_info`)."""
    info = twin_info(results, model)
    return info["twin"] if info else None


def twin_reports(results: Results, twin: str) -> list[dict]:
    return [r.energy for r in results.runs.get(twin, []) if r.energy]


def twin_joules(results: Results, twin: str, profile: str) -> float | None:
    """The trained twin's joules per decision on a profile, priced as an ANN at its best (`ann_energy`:
    zero-skipped where its reports were priced so; on a neuromorphic profile, on its host)."""
    vals = [ann_energy(rep)[profile]["joules_per_decision"] for rep in twin_reports(results, twin)
            if profile in ann_energy(rep)]
    return mean_std(vals)[0] if vals else None


def energy_table(results: Results) -> pd.DataFrame:
    """Joules per decision per profile for each model, beside its own network priced as an ANN
    (untrained; `ann_energy`: zero-skipped for a one-pass ANN priced so, dense otherwise, the column
    says which) and the trained ANN twin (`twin_info`, its ANN pricing, whether it shares the
    model's architecture, and its accuracy), with the pricing (dataflow, memory, ANN) of each row."""
    rows = []
    for model, runs in results.runs.items():
        reports = [r.energy for r in runs if r.energy]
        if not reports:
            continue
        info = twin_info(results, model)
        twin = info["twin"] if info else None
        treps = twin_reports(results, twin) if twin else []
        for profile in dict.fromkeys(p for rep in reports for p in rep["energy"]):
            ours = [rep["energy"][profile]["joules_per_decision"] for rep in reports if profile in rep["energy"]]
            ann = [ann_energy(rep)[profile]["joules_per_decision"] for rep in reports if profile in ann_energy(rep)]
            m, s = mean_std(ours)
            a, _ = mean_std(ann)
            tj = twin_joules(results, twin, profile) if twin else None
            rows.append({"model": model, "profile": profile, "J / decision": f"{m:.3e} ± {s:.1e}",
                         "test acc": fmt([r.test["accuracy"] for r in runs], True),
                         "pricing": pricing_label(reports),
                         "same net as ANN (untrained) J": f"{a:.3e}" if ann else "-",
                         "same net ANN pricing": "/".join(dict.fromkeys(ann_pricing(r) for r in reports)),
                         "model / same net as ANN": f"{m / a:.3f}" if ann and a else "-",
                         "twin": info["label"] if info else "-",
                         "twin same architecture": ("yes" if info["same_architecture"] else "no") if info else "-",
                         "twin ANN pricing": "/".join(dict.fromkeys(ann_pricing(r) for r in treps)) if treps else "-",
                         "trained ANN twin J": f"{tj:.3e}" if tj else "-",
                         "twin test acc": fmt([r.test["accuracy"] for r in results.runs[twin]], True) if twin else "-",
                         "model / trained twin": f"{m / tj:.3f}" if tj else "-"})
    return pd.DataFrame(rows)
