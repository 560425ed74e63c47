"""Which CPU-sized STRL can read the next token? A sweep of bidirectional STRLs (issue 13 item 1).

    .venv/bin/python -m strl.reports.sweep [--out reports/results/sweep] [--steps 2000] [--mazes 3000]

The paper's 99.64% per-step accuracy needs the bidirectional model to read a_t from token t+1
(docs/model.md); the tiny preset does not learn to (76.6% after 1,500 steps). Each sweep point
trains a bidirectional STRL for a fixed number of optimiser steps on one maze dataset (split by
layout) and records its per-epoch validation accuracy, so the points compare at equal steps:
width, heads (d_h bounds a binary-Q-K logit by sqrt(d_h)), micro-steps, the learnable attention
gain (`ModelConfig.attention_scale`, a documented deviation), bf16 mixed precision, the peak
learning rate, and around the chosen `cpu` preset its depth and maze count.

Results go to `<out>/sweep.json` (one row per point, written after each point: a rerun skips
the points already there, so an interrupted sweep resumes) and `<out>/sweep.png`.
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from strl.checkpoint import load_checkpoint
from strl.cliutil import COUNT, int_at_least
from strl.config import get_preset, run_config, to_dict
from strl.data import load_or_build
from strl.files import write_json
from strl.reports import schema
from strl.train import train

if TYPE_CHECKING:
    from matplotlib.axes import Axes

__all__ = ["SweepPoint", "SWEEP", "run_sweep", "plot_sweep", "draw_sweep", "SWEEP_MARKERS"]


@dataclass(frozen=True)
class SweepPoint:
    """One bidirectional STRL: ModelConfig overrides of the `small` preset, and its precision."""

    name: str
    model: dict[str, Any] = field(default_factory=dict)
    precision: str = "fp32"
    steps: int | None = None  # this point's optimiser steps (default: the sweep's)
    train: dict[str, Any] = field(default_factory=dict)  # TrainConfig overrides (e.g. lr)
    mazes: int | None = None  # this point's maze count (default: the sweep's)


SWEEP: tuple[SweepPoint, ...] = (
    SweepPoint("small d64 h4", {}),
    SweepPoint("small d64 h1 (d_h 64)", {"n_heads": 1}),
    SweepPoint("small d64 h4 learnable gain", {"attention_scale": "learnable"}),
    SweepPoint("small d64 h1 learnable gain", {"n_heads": 1, "attention_scale": "learnable"}),
    SweepPoint("small d64 h4 bf16", {}, "bf16"),
    SweepPoint("d128 h2 (d_h 64)", {"d_model": 128, "n_heads": 2, "d_hidden": 256}),
    # second round, after the first showed one head plus the learnable gain reaching 97.0%:
    SweepPoint("small d64 h1 learnable gain, 4000 steps", {"n_heads": 1, "attention_scale": "learnable"}, steps=4000),
    SweepPoint("small d64 h1 learnable gain bf16", {"n_heads": 1, "attention_scale": "learnable"}, "bf16"),
    SweepPoint("small d64 h2 (d_h 32) learnable gain", {"n_heads": 2, "attention_scale": "learnable"}),
    SweepPoint("d32 h1 learnable gain", {"d_model": 32, "n_heads": 1, "d_hidden": 64, "attention_scale": "learnable"}),
    # third round: 4000 steps passed 99% at step 1320, while its 2000-step twin had decayed its
    # learning rate by then; does a higher peak rate buy the same in 2000 steps (the grid's budget)?
    SweepPoint("small d64 h1 learnable gain bf16, lr 2e-3", {"n_heads": 1, "attention_scale": "learnable"}, "bf16",
               train={"lr": 2e-3}),
    SweepPoint("small d64 h1 learnable gain bf16, lr 3e-3", {"n_heads": 1, "attention_scale": "learnable"}, "bf16",
               train={"lr": 3e-3}),
    # fourth round, around the chosen cpu preset (1,320 steps at lr 3e-3, bf16): depth and data
    SweepPoint("cpu preset, L 1", {"n_heads": 1, "attention_scale": "learnable", "n_layers": 1}, "bf16", steps=1320,
               train={"lr": 3e-3}),
    SweepPoint("cpu preset, 1500 mazes", {"n_heads": 1, "attention_scale": "learnable"}, "bf16", steps=1320,
               train={"lr": 3e-3}, mazes=1500),
)


def _load(path: Path) -> dict[str, Any]:
    return schema.load_json(path, schema.SWEEP) if path.is_file() else {"rows": []}


def run_sweep(out_dir: Path, points: tuple[SweepPoint, ...] = SWEEP, steps: int = 2000, mazes: int = 3000,
              cache_dir: Path | None = None, seed: int = 0) -> Path:
    """Train each point not yet in `<out_dir>/sweep.json` for `steps` optimiser steps; returns the file.

    The file is re-read just before each row is added, so two sweeps over disjoint points
    (`--only`) may run at once into one folder."""
    out_dir = Path(out_dir)
    path = out_dir / "sweep.json"
    base_cfg = replace(get_preset("small").data, n_mazes=mazes)
    for point in points:
        result = _load(path)
        if any(r["name"] == point.name for r in result["rows"]):
            continue
        data_cfg = replace(base_cfg, n_mazes=point.mazes or mazes)
        dataset, _ = load_or_build(data_cfg, cache_dir)
        per_epoch = math.ceil(len(dataset.split("train")) / get_preset("small").train.batch_size)
        n_steps = point.steps or steps
        run = run_config("small", kind="strl", attention="bidirectional", data=data_cfg, seed=seed,
                         epochs=math.ceil(n_steps / per_epoch), max_steps=n_steps, lif_kernel="compiled", **point.train)
        model_cfg = replace(run.model, **point.model)
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            res = train(model_cfg, data_cfg, run.train, Path(tmp), dataset=dataset, progress=False,
                        evaluate_at_end=False,
                        precision=point.precision)
            state = load_checkpoint(res.best).state_dict
            gains = {k: [round(float(g), 3) for g in v] for k, v in state.items() if k.endswith("core.gain")}
        seconds = time.perf_counter() - t0
        val = [h["val_accuracy"] for h in res.history]
        result = _load(path)
        result["rows"].append({"name": point.name, "precision": point.precision, "model_config": to_dict(model_cfg),
                               "train_overrides": point.train or None,
                               "steps": n_steps, "mazes": data_cfg.n_mazes, "seed": seed, "seconds": round(seconds, 1),
                               "final_val_accuracy": val[-1], "best_val_accuracy": max(val),
                               "learned_attention_gains": gains or None,
                               "history": [{k: h[k] for k in ("epoch", "step", "val_accuracy", "train_loss")}
                                           for h in res.history]})
        result.update(settings={"preset": "small", "attention": "bidirectional", "steps": steps, "mazes": mazes,
                                "data_config": to_dict(base_cfg), "train_config": to_dict(run.train)})
        write_json(path, result)
        print(f"{point.name}: val {val[-1]:.4f} (best {max(val):.4f}) in {seconds:.0f} s", flush=True)
    plot_sweep(path, out_dir / "sweep.png")
    return path


SWEEP_MARKERS = "os^vDP*Xhd<>p8"  # with tab20's colours: no two of up to 14 points look alike


def draw_sweep(rows: list[dict[str, Any]], ax: Axes) -> Axes:
    """Validation accuracy against optimiser steps, one line per point (each its own colour and
    marker), the paper's 99.64% dashed; the legend beside the axes."""
    import matplotlib

    colours = matplotlib.colormaps["tab20"].colors
    for k, r in enumerate(rows):
        steps = [h["step"] for h in r["history"]]
        ax.plot(steps, [h["val_accuracy"] for h in r["history"]], label=r["name"], color=colours[k % len(colours)],
                marker=SWEEP_MARKERS[k % len(SWEEP_MARKERS)], markersize=4, markevery=max(1, len(steps) // 6), lw=1.2)
    ax.axhline(0.9964, ls="--", c="k", lw=0.8, label="paper 99.64%")
    ax.set_xlabel("optimiser steps")
    ax.set_ylabel("validation accuracy (bidirectional)")
    ax.set_title("bidirectional STRL sweep: one seed per point, validation split")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return ax


def plot_sweep(path: Path, png: Path) -> None:
    """sweep.json's rows drawn (`draw_sweep`) into `png`."""
    from strl.reports.sections import figure

    rows = _load(path)["rows"]
    figure(png, lambda ax: draw_sweep(rows, ax), (10, 4.5))


if __name__ == "__main__":
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("reports/results/sweep"))
    p.add_argument("--steps", type=COUNT, default=2000)
    p.add_argument("--mazes", type=int_at_least(3), default=3000)
    p.add_argument("--cache-dir", type=Path, default=None)
    p.add_argument("--only", nargs="+", default=None, help="run only the points of these names")
    p.add_argument("--threads", type=COUNT, default=None, help="torch intra-op threads (default: torch's)")
    a = p.parse_args()
    if a.threads:
        import torch

        torch.set_num_threads(a.threads)
    chosen = SWEEP if a.only is None else tuple(pt for pt in SWEEP if pt.name in a.only)
    if a.only is not None and len(chosen) != len(a.only):
        p.error(f"unknown point(s): {', '.join(sorted(set(a.only) - {pt.name for pt in SWEEP}))}")
    run_sweep(a.out, chosen, steps=a.steps, mazes=a.mazes, cache_dir=a.cache_dir)
