"""The paper's experiment grid (issues 6 and 13), each (model, seed) trained and evaluated at a
chosen preset, written as a folder of JSON.

Rows (`GRID_MODELS`): STRL causal and bidirectional, STRL bidirectional without the previous-
action input (the token at t+1 then no longer holds a_t: what is left of the leak is s_{t+1} -
s_t), the DT, STRL causal and DT with the four wall bits observed, and STRL causal and
bidirectional on the regenerated D4RL maze2d data (`maze2d-*`, scored on its validation split),
the trained ANN twins (`ann`, `ann-walls`: STRL with ReLU, one pass), the energy baseline, and the
spike-driven STRL (`sd-*`, issue 15) with walls at T_s 1, 2 and the preset's 4.

Layout of the results folder (the renderer reads only this):
    grid.json                         what was asked: preset, seeds, models, configs, precision
    baselines-<obs>.json              blind baselines on the held-out split (maze2d: baselines-maze2d.json)
    <model>/seed<k>/metrics.json      per-epoch train/val loss and accuracy (strl.train)
    <model>/seed<k>/test_metrics.json held-out split and closed-loop metrics of the best checkpoint
    <model>/seed<k>/energy.json       strl-energy report of the best checkpoint (JSON)
    <model>/seed<k>/best.pt, last.pt  checkpoints (large: not committed)
    <study>.json                      a study's own results, from its script (`report_sections`: `study`)
A finished run (test_metrics.json present) is not trained again and a present energy.json is
not recomputed; an interrupted run resumes from its last.pt (on any device: `run_grid`'s
`device` says where runs train and evaluate, `energy_report_json`'s `device` where it counts;
neither is part of the results; `precision` is, and grid.json records it). Several `run_grid`
calls over disjoint models may fill one folder, at once or one after another: grid.json holds
the union of their models, and a call whose preset, configs or precision differ is refused.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, fields, replace
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Callable

from strl.baselines import blind_baselines
from strl.config import DataConfig, ModelConfig, TrainConfig, config_from_dict, get_preset, to_dict
from strl.data import default_cache_dir, load_or_build
from strl.device import resolve_device, resolve_precision
from strl.energy.costs import load_profiles, resolve
from strl.energy.report import build_report
from strl.errors import ConfigError
from strl.families import run_config
from strl.files import write_json
from strl.reports import schema
from strl.sources import GRID, SOURCES, load_training_data, train_defaults
from strl.train import train

if TYPE_CHECKING:
    from strl.reports.sections import Section

__all__ = ["GRID_MODELS", "EXECUTORS", "GridSpec", "data_file_options", "report_sections", "run_grid", "run_one",
           "energy_report_json", "maze2d_file"]

# kind, attention, obs; "data": "maze" (the 21x21 grids, default) or "maze2d"; "model": ModelConfig overrides;
# "train": TrainConfig overrides of the row (e.g. {"spike_penalty": 8.0}), over the grid's own (--epochs, ...).
GRID_MODELS: dict[str, dict] = {
    "strl-causal": {"kind": "strl", "attention": "causal", "obs": "xy"},
    "strl-bidirectional": {"kind": "strl", "attention": "bidirectional", "obs": "xy"},
    "strl-bidirectional-noprev": {"kind": "strl", "attention": "bidirectional", "obs": "xy",
                                  "model": {"prev_action_input": False}},
    "dt": {"kind": "dt", "attention": "causal", "obs": "xy"},
    "strl-causal-walls": {"kind": "strl", "attention": "causal", "obs": "xy+walls"},
    "dt-walls": {"kind": "dt", "attention": "causal", "obs": "xy+walls"},
    "maze2d-strl-causal": {"kind": "strl", "attention": "causal", "obs": "xy", "data": "maze2d"},
    "maze2d-strl-bidirectional": {"kind": "strl", "attention": "bidirectional", "obs": "xy", "data": "maze2d"},
    # the trained ANN twins (issue 14): STRL with each LIF a ReLU, one pass; the energy baseline of the rows above
    "ann": {"kind": "ann", "attention": "causal", "obs": "xy"},
    "ann-walls": {"kind": "ann", "attention": "causal", "obs": "xy+walls"},
    # the spike-driven STRL (issue 15, strl/spike_driven.py) and its micro-step sweep (T_s 1, 2; 4 is the preset's)
    "sd-causal": {"kind": "spike-driven", "attention": "causal", "obs": "xy"},
    "sd-causal-walls": {"kind": "spike-driven", "attention": "causal", "obs": "xy+walls"},
    "sd-causal-walls-t1": {"kind": "spike-driven", "attention": "causal", "obs": "xy+walls", "model": {"t_steps": 1}},
    "sd-causal-walls-t2": {"kind": "spike-driven", "attention": "causal", "obs": "xy+walls", "model": {"t_steps": 2}},
    # the spike-driven STRL's own ANN twins (issue 26, strl/spike_driven.py: each LIF a ReLU, one pass)
    "ann-sd": {"kind": "ann-sd", "attention": "causal", "obs": "xy"},
    "ann-sd-walls": {"kind": "ann-sd", "attention": "causal", "obs": "xy+walls"},
    # the equal-bit QNN twins (issue 26, strl/quant.py): every Linear input at ceil(log2(T_s + 1)) = 3 bits, weights 8
    "qnn-walls": {"kind": "ann", "attention": "causal", "obs": "xy+walls", "model": {"act_bits": 3, "weight_bits": 8}},
    "qnn-sd-walls": {"kind": "ann-sd", "attention": "causal", "obs": "xy+walls",
                     "model": {"act_bits": 3, "weight_bits": 8}},
    # the activity-regularisation study (issue 27, reports/sparsity.py): the spike-driven STRL with walls at T_s 1,
    # 2, 4 x spike_penalty 0 (the unpenalised reference), 2, 8, 32; and its equal-bit QNN twins at T_s 1 and 2
    # (ceil(log2(T_s + 1)) = 1 and 2 bits; T_s 4's is qnn-sd-walls)
    **{f"sd-walls-t{t}-l{lam}": {"kind": "spike-driven", "attention": "causal", "obs": "xy+walls",
                                 "model": {"t_steps": t}, "train": {"spike_penalty": float(lam)}}
       for t in (1, 2, 4) for lam in (0, 2, 8, 32)},
    **{f"qnn-sd-walls-a{k}": {"kind": "ann-sd", "attention": "causal", "obs": "xy+walls",
                              "model": {"act_bits": k, "weight_bits": 8}} for k in (1, 2)},
    # the same study with a learnable leak and threshold per LIF layer (ModelConfig.lif_learn "both", strl/lif.py)
    **{f"sd-walls-t{t}-l{lam}-learn": {"kind": "spike-driven", "attention": "causal", "obs": "xy+walls",
                                       "model": {"t_steps": t, "lif_learn": "both"},
                                       "train": {"spike_penalty": float(lam)}}
       for t in (1, 2) for lam in (2, 8)},
    # which half of it counts: the leak alone (PLIF) and the threshold alone at T_s 2, penalty 2
    **{f"sd-walls-t2-l2-learn-{learn}": {"kind": "spike-driven", "attention": "causal", "obs": "xy+walls",
                                         "model": {"t_steps": 2, "lif_learn": learn}, "train": {"spike_penalty": 2.0}}
       for learn in ("leak", "threshold")},
}
MAZE2D_STEPS, MAZE2D_SEED = 1_000_000, 0  # the regenerated maze2d-umaze-v1 (D4RL's size; `strl-data maze2d`)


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
    # a data source's file: each field with an "option" help is a `strl-reproduce run --<field>` (data_file_options)
    maze2d: Path | None = field(default=None, metadata={"option": "maze2d HDF5 file of the maze2d-* rows (default: "
                                                                  "regenerated once into the cache, needs mujoco)"})

    def __post_init__(self) -> None:
        unknown = [m for m in self.models if m not in GRID_MODELS]
        if unknown:
            raise ConfigError(f"unknown grid model(s) {', '.join(unknown)}; choose from {', '.join(GRID_MODELS)}")
        names = {f.name for f in fields(TrainConfig)}
        for m in self.models:
            bad = sorted(set(GRID_MODELS[m].get("train", {})) - names)
            if bad:
                raise ConfigError(f"grid model {m}: unknown TrainConfig override(s) {', '.join(bad)}")
        if self.seeds < 1:
            raise ConfigError(f"seeds must be >= 1, got {self.seeds}")
        get_preset(self.preset)


def data_file_options() -> dict[str, str]:
    """GridSpec's data-file fields, field -> help: the `strl-reproduce run` options that give a data
    source's file (declared once, at the field)."""
    return {f.name: f.metadata["option"] for f in fields(GridSpec) if "option" in f.metadata}


def report_sections() -> list[Section]:
    """The sections a study or data source adds to the rendered report, in report order
    (reports.render renders each that applies to a results folder and names none of them).

    To add one: declare a `strl.reports.sections.Section` in the study's or source's own module (a name,
    `applies`, and any of `parts`, `summary`, `among_tables`, `study` for its `<study>.json`),
    list it below, and give it a fixture in tests/test_reports.py."""
    from strl.reports import maze2d, sparsity, tradeoff

    return [tradeoff.SECTION, sparsity.SECTION, maze2d.GRID_ROWS, maze2d.STUDY]


def energy_report_json(checkpoint: Path, out: Path, max_trajectories: int, cache_dir: Path | None, *,
                       device: str = "cpu") -> None:
    """The energy report (`strl.energy.report.build_report`, every built-in profile, the data's held-out
    split) of a checkpoint, counted on `device`, written as JSON like `strl-energy report --format json`."""
    profiles = load_profiles()
    report = build_report(checkpoint, None, profiles, resolve(None, profiles), max_trajectories=max_trajectories,
                          cache_dir=cache_dir, device=device)
    write_json(out, report.to_dict())


def maze2d_file(spec: GridSpec, cache_dir: Path | None) -> Path:
    """The maze2d file of the maze2d-* rows: spec.maze2d, or the D4RL-sized file regenerated once
    (MuJoCo, `strl.maze2d.generator`, seed 0) into the cache directory."""
    if spec.maze2d is not None:
        return Path(spec.maze2d)
    path = Path(cache_dir or default_cache_dir()) / f"maze2d-umaze-gen-{MAZE2D_STEPS}-seed{MAZE2D_SEED}.hdf5"
    if not path.is_file():
        from strl.maze2d.generator import MAX_EPISODE_STEPS, generate, write_d4rl

        write_d4rl(path, generate(MAZE2D_STEPS, MAZE2D_SEED),
                   {"generator": "strl.maze2d.generator", "seed": MAZE2D_SEED, "max_episode_steps": MAX_EPISODE_STEPS})
    return path


def _merge_grid(path: Path, grid: dict) -> None:
    """Write grid.json as the union of its models and the ones asked; refuse a different grid."""
    if path.is_file():
        old = schema.load_json(path, schema.GRID)
        for key, cls in (("model_config", ModelConfig), ("data_config", DataConfig), ("train_config", TrainConfig)):
            try:  # through the dataclass: a field added since (with its default) is no difference
                old[key] = to_dict(config_from_dict(cls, old[key]))
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"{path}: {key}: {str(exc).splitlines()[0][:200]}") from None
        same = ("preset", "model_config", "data_config", "train_config", "precision")
        diff = [k for k in same if old.get(k) != grid[k]]
        if diff:
            raise ConfigError(f"{path.parent} holds a different grid ({', '.join(diff)} differ); use another --out")
        models = {**old["models"], **grid["models"]}
        grid = {**grid, "seeds": max(old["seeds"], grid["seeds"]),
                "models": {m: models[m] for m in GRID_MODELS if m in models}}
    write_json(path, grid, root=path.parent)


EXECUTORS = ("local", "ray")


def run_grid(spec: GridSpec, out_dir: Path, cache_dir: Path | None = None, progress: bool = True,
             energy: Callable[[Path, Path, int, Path | None], None] | None = energy_report_json, *,
             device: str = "cpu", precision: str = "fp32", executor: str = "local", address: str | None = None,
             cpus_per_run: float = 1.0, gpus_per_run: float = 0.0, connect_timeout: float = 10.0) -> Path:
    """Train and evaluate every (model, seed) of the grid into out_dir on `device` in `precision`
    (`strl.train.train`); returns out_dir.

    `executor`: "local" runs them one after another in this process; "ray" makes each a Ray task
    (`strl.reports.executors.run_on_ray`: `cpus_per_run` / `gpus_per_run` declared, a local Ray or
    the cluster at `address`, which must answer within `connect_timeout` seconds: checked before any
    work), writing the same files. `energy=None` skips the energy reports (a
    later run with them fills in what is missing); the default counts on `device` too (a callable
    of your own is called with the four positional arguments only: bind a device into it, e.g.
    with functools.partial)."""
    if executor not in EXECUTORS:
        raise ConfigError(f"executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if executor == "ray":
        from strl.reports.executors import check_ray

        check_ray(address, connect_timeout)
    dev = resolve_device(device)
    precision = resolve_precision(precision, dev)  # grid.json records what the runs computed in
    if energy is energy_report_json:
        energy = partial(energy_report_json, device=str(dev))
    out_dir = Path(out_dir)
    preset = get_preset(spec.preset)
    data_over, train_over = _overrides(spec)
    grid = {
        "preset": spec.preset, "seeds": spec.seeds, "models": {m: GRID_MODELS[m] for m in spec.models},
        "model_config": to_dict(preset.model), "data_config": to_dict(replace(preset.data, **data_over)),
        "train_config": to_dict(replace(preset.train, **train_over)), "precision": precision,
        "overrides": {k: v for k, v in {"mazes": spec.mazes, "t_max": spec.t_max, "epochs": spec.epochs,
                                        "max_steps": spec.max_steps,
                                        "rollouts": spec.rollouts, "rollout_t_max": spec.rollout_t_max}.items()
                      if v is not None},
    }
    _merge_grid(out_dir / "grid.json", grid)
    datasets: dict[str, object] = {}
    for name in spec.models:  # every dataset built (cached) and its blind baselines written once, here
        key = _data_key(name)
        if key not in datasets:
            datasets[key] = dataset = _dataset(spec, _data_cfg(spec, name),
                                               GRID_MODELS[name].get("data") == "maze2d", cache_dir, progress)
            base_path = out_dir / f"baselines-{key}.json"
            if not base_path.exists():
                write_json(base_path, blind_baselines(dataset.split("train"), dataset.split(dataset.held_out)),
                           root=out_dir)
    # seed-major: an interrupted grid holds every row at fewer seeds
    jobs = [(name, seed) for seed in range(spec.seeds) for name in spec.models
            if not ((out_dir / name / f"seed{seed}" / "test_metrics.json").exists()
                    and (energy is None or (out_dir / name / f"seed{seed}" / "energy.json").exists()))]
    run = partial(run_one, spec, out_dir, cache_dir, energy, str(dev), precision)
    if executor == "ray":
        from strl.reports.executors import run_on_ray

        run_on_ray(jobs, run, address=address, cpus=cpus_per_run, gpus=gpus_per_run, progress=progress,
                   connect_timeout=connect_timeout)
    else:
        for name, seed in jobs:
            run(name, seed, dataset=datasets[_data_key(name)], progress=progress)
            _merge_grid(out_dir / "grid.json", grid)  # again: a concurrent call may have written it meanwhile
    _merge_grid(out_dir / "grid.json", grid)
    return out_dir


def _overrides(spec: GridSpec) -> tuple[dict, dict]:
    data_over = {k: v for k, v in {"n_mazes": spec.mazes, "t_max": spec.t_max}.items() if v is not None}
    train_over = {k: v for k, v in {"epochs": spec.epochs, "max_steps": spec.max_steps, "rollouts": spec.rollouts,
                                    "rollout_t_max": spec.rollout_t_max}.items() if v is not None}
    return data_over, train_over


def _train_overrides(spec: GridSpec, name: str) -> dict:
    """The TrainConfig overrides of one row's runs: the grid's (`_overrides`), then the row's own "train"."""
    return {**_overrides(spec)[1], **GRID_MODELS[name].get("train", {})}


def _data_key(name: str) -> str:
    over = GRID_MODELS[name]
    return "maze2d" if over.get("data") == "maze2d" else over["obs"]


def _data_cfg(spec: GridSpec, name: str) -> DataConfig:
    return replace(get_preset(spec.preset).data, obs=GRID_MODELS[name]["obs"], **_overrides(spec)[0])


def run_one(spec: GridSpec, out_dir: Path, cache_dir: Path | None, energy: Callable | None, device: str, precision: str,
            name: str, seed: int, *, dataset: object | None = None, progress: bool = False) -> str:
    """One (model, seed) of the grid: train and evaluate it (resuming), then its energy report;
    the dataset is read from the cache when not given (a Ray worker). Returns the run folder."""
    data_cfg = _data_cfg(spec, name)
    maze2d = GRID_MODELS[name].get("data") == "maze2d"
    if dataset is None:
        dataset = _dataset(spec, data_cfg, maze2d, cache_dir, False)
    run = run_config(spec.preset, kind=GRID_MODELS[name]["kind"], attention=GRID_MODELS[name]["attention"],
                     data=data_cfg, seed=seed,
                     state_dim=dataset.state_dim, model=GRID_MODELS[name].get("model"), **_train_overrides(spec, name),
                     train_defaults=train_defaults(SOURCES["maze2d" if maze2d else GRID.name], spec.preset))
    run_dir = out_dir / name / f"seed{seed}"
    if not (run_dir / "test_metrics.json").exists():
        train(run.model, run.data, run.train, run_dir, dataset=dataset, progress=progress,
              device=device, precision=precision)
    if energy is not None and not (run_dir / "energy.json").exists():
        energy(run_dir / "best.pt", run_dir / "energy.json", spec.energy_trajectories, cache_dir)
    return str(run_dir)


def _dataset(spec: GridSpec, data_cfg: DataConfig, maze2d: bool, cache_dir: Path | None, progress: bool):
    """The grid mazes of data_cfg, or the maze2d file read with data_cfg's truncation and rewards."""
    if not maze2d:
        return load_or_build(data_cfg, cache_dir, progress=progress)[0]
    return load_training_data(f"maze2d:{os.fspath(maze2d_file(spec, cache_dir))}", data_cfg,
                              cache_dir, obs=data_cfg.obs)
