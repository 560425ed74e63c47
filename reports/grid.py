"""The paper's experiment grid (issue 6): STRL causal, STRL bidirectional, DT, and STRL causal
with wall observations, each over N seeds, at a chosen preset, written as a folder of JSON.

Layout of the results folder (the renderer reads only this):
    grid.json                         what was asked: preset, seeds, models, configs
    baselines-<obs>.json              blind baselines on the test split
    <model>/seed<k>/metrics.json      per-epoch train/val loss and accuracy (strl.train)
    <model>/seed<k>/test_metrics.json test split and closed-loop metrics of the best checkpoint
    <model>/seed<k>/energy.json       strl-energy report of the best checkpoint (JSON)
    <model>/seed<k>/best.pt, last.pt  checkpoints (large: not committed)
A finished run (test_metrics.json present) is not trained again and a present energy.json is
not recomputed; an interrupted run resumes from its last.pt (on any device: `run_grid`'s
`device` and `precision` say where runs train and evaluate, `energy_report_json`'s `device` where
it counts; neither is part of the results).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Callable

from energy.costs import load_profiles, resolve
from energy.report import build_report
from strl.baselines import blind_baselines
from strl.config import get_preset, run_config, to_dict
from strl.data import load_or_build
from strl.device import check_precision, resolve_device
from strl.errors import ConfigError
from strl.files import write_json
from strl.train import train

__all__ = ["GRID_MODELS", "GridSpec", "run_grid", "energy_report_json"]

GRID_MODELS: dict[str, dict[str, str]] = {
    "strl-causal": {"kind": "strl", "attention": "causal", "obs": "xy"},
    "strl-bidirectional": {"kind": "strl", "attention": "bidirectional", "obs": "xy"},
    "dt": {"kind": "dt", "attention": "causal", "obs": "xy"},
    "strl-causal-walls": {"kind": "strl", "attention": "causal", "obs": "xy+walls"},
}


@dataclass(frozen=True)
class GridSpec:
    preset: str = "small"
    seeds: int = 3
    models: tuple[str, ...] = tuple(GRID_MODELS)
    epochs: int | None = None
    max_steps: int | None = None
    mazes: int | None = None
    t_max: int | None = None
    rollouts: int | None = None
    rollout_t_max: int | None = None
    energy_trajectories: int = 200

    def __post_init__(self) -> None:
        unknown = [m for m in self.models if m not in GRID_MODELS]
        if unknown:
            raise ConfigError(f"unknown grid model(s) {', '.join(unknown)}; choose from {', '.join(GRID_MODELS)}")
        if self.seeds < 1:
            raise ConfigError(f"seeds must be >= 1, got {self.seeds}")
        get_preset(self.preset)


def energy_report_json(checkpoint: Path, out: Path, max_trajectories: int, cache_dir: Path | None, *, device: str = "cpu") -> None:
    """The energy report (`energy.report.build_report`, every built-in profile, test split) of a
    checkpoint, counted on `device`, written as JSON like `strl-energy report --format json`."""
    profiles = load_profiles()
    report = build_report(checkpoint, "test", profiles, resolve(None, profiles), max_trajectories=max_trajectories,
                          cache_dir=cache_dir, device=device)
    write_json(out, report.to_dict())


def run_grid(spec: GridSpec, out_dir: Path, cache_dir: Path | None = None, progress: bool = True,
             energy: Callable[[Path, Path, int, Path | None], None] | None = energy_report_json, *,
             device: str = "cpu", precision: str = "fp32") -> Path:
    """Train and evaluate every (model, seed) of the grid into out_dir on `device` in `precision`
    (`strl.train.train`); returns out_dir.

    `energy=None` skips the energy reports (a later run with them fills in what is missing); the
    default counts on `device` too (a callable of your own is called with the four positional
    arguments only: bind a device into it, e.g. with functools.partial)."""
    dev, precision = resolve_device(device), check_precision(precision)
    if energy is energy_report_json:
        energy = partial(energy_report_json, device=str(dev))
    out_dir = Path(out_dir)
    preset = get_preset(spec.preset)
    data_over = {k: v for k, v in {"n_mazes": spec.mazes, "t_max": spec.t_max}.items() if v is not None}
    train_over = {k: v for k, v in {"epochs": spec.epochs, "max_steps": spec.max_steps, "rollouts": spec.rollouts,
                                    "rollout_t_max": spec.rollout_t_max}.items() if v is not None}
    write_json(out_dir / "grid.json", {
        "preset": spec.preset, "seeds": spec.seeds, "models": {m: GRID_MODELS[m] for m in spec.models},
        "model_config": to_dict(preset.model), "data_config": to_dict(replace(preset.data, **data_over)),
        "train_config": to_dict(replace(preset.train, **train_over)),
    })
    for name in spec.models:
        over = GRID_MODELS[name]
        data_cfg = replace(preset.data, obs=over["obs"], **data_over)
        dataset, _ = load_or_build(data_cfg, cache_dir, progress=progress)
        base_path = out_dir / f"baselines-{over['obs']}.json"
        if not base_path.exists():
            write_json(base_path, blind_baselines(dataset.split("train"), dataset.split("test")))
        for seed in range(spec.seeds):
            run = run_config(spec.preset, kind=over["kind"], attention=over["attention"], data=data_cfg, seed=seed, **train_over)
            run_dir = out_dir / name / f"seed{seed}"
            if not (run_dir / "test_metrics.json").exists():
                train(run.model, run.data, run.train, run_dir, dataset=dataset, progress=progress, device=dev, precision=precision)
            if energy is not None and not (run_dir / "energy.json").exists():
                energy(run_dir / "best.pt", run_dir / "energy.json", spec.energy_trajectories, cache_dir)
    return out_dir


def load_json(path: Path) -> object:
    return json.loads(Path(path).read_text())
