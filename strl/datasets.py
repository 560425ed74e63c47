"""Training data other than the 21x21 grid mazes: maze2d alone, or mixed with the grid mazes.

`train()` takes any object with `split(name)`, `normalization()`, `info()`, `state_dim` and
`evaluate(model, ckpt) -> dict`; `strl.data.MazeDataset` keeps its own path in `train`.
`--data` specs: `maze` (the grid mazes), `maze2d:PATH`, or both, comma-separated
(`maze,maze2d:PATH`): the paper's batches sample both kinds of trajectory ("each training
batch randomly samples from both procedural and D4RL trajectories"). A mixed dataset
concatenates the splits (grid train + maze2d train, grid val + maze2d val, grid test), fits
eq. 18 on the joint training split, and evaluates each source on its own: the grid on its test
split and grid rollouts, maze2d on its validation split and MuJoCo closed loop.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from torch import nn

from strl.config import DataConfig, to_dict
from strl.data import MazeDataset, Normalization, Trajectories, load_or_build
from strl.maze2d import Maze2dConfig, Maze2dDataset, build_maze2d

__all__ = ["MixedDataset", "parse_data_spec", "load_training_data", "dataset_from_info", "evaluate_checkpoint"]


def parse_data_spec(spec: str) -> tuple[bool, str | None]:
    """'maze' | 'maze2d:PATH' | 'maze,maze2d:PATH' -> (use the grid mazes, maze2d path or None)."""
    grid, path = False, None
    for part in (p.strip() for p in spec.split(",")):
        if part == "maze" and not grid:
            grid = True
        elif part.startswith("maze2d:") and path is None and part[len("maze2d:") :]:
            path = part[len("maze2d:") :]
        else:
            raise ValueError(f"bad --data {spec!r}: use maze, maze2d:PATH or maze,maze2d:PATH")
    return grid, path


def _concat(parts: list[Trajectories]) -> Trajectories:
    return Trajectories(**{k: np.concatenate([getattr(p, k) for p in parts]) for k in Trajectories.__dataclass_fields__})


@dataclass(frozen=True)
class MixedDataset:
    """The grid mazes and maze2d in one set of splits; `source` says which each trajectory is."""

    grid: MazeDataset
    maze2d: Maze2dDataset
    trajectories: Trajectories
    source: np.ndarray  # (N,) 0 = grid maze, 1 = maze2d
    splits: dict[str, np.ndarray]
    grid_cache: str | None = None

    name = "maze+maze2d"

    @classmethod
    def combine(cls, grid: MazeDataset, maze2d: Maze2dDataset, grid_cache: str | None = None) -> "MixedDataset":
        g, m = grid.trajectories, maze2d.trajectories
        if g.states.shape[1:] != m.states.shape[1:]:
            raise ValueError(f"grid trajectories {g.states.shape[1:]} and maze2d {m.states.shape[1:]} differ in (t_max, state_dim)")
        off = len(g)
        splits = {
            "train": np.r_[grid.splits["train"], maze2d.splits["train"] + off],
            "val": np.r_[grid.splits["val"], maze2d.splits["val"] + off],
            "test": grid.splits["test"],
        }
        source = np.r_[np.zeros(len(g), np.int64), np.ones(len(m), np.int64)]
        return cls(grid, maze2d, _concat([g, m]), source, splits, grid_cache)

    @property
    def state_dim(self) -> int:
        return self.maze2d.state_dim

    def split(self, name: str) -> Trajectories:
        if name not in self.splits:
            raise ValueError(f"unknown split {name!r}; choose one of {', '.join(self.splits)}")
        return self.trajectories.subset(self.splits[name])

    def normalization(self) -> Normalization:
        return Normalization.fit(self.split("train"))

    def info(self) -> dict[str, Any]:
        return {"name": self.name, "sizes": {k: int(len(v)) for k, v in self.splits.items()},
                "grid": {"config": to_dict(self.grid.config), "cache_file": self.grid_cache},
                "maze2d": self.maze2d.info()}

    def evaluate(self, model: nn.Module, ckpt: Any, target_return: float | None = None) -> dict:
        grid, m2d = self.grid.evaluate(model, ckpt), self.maze2d.evaluate(model, ckpt, target_return)
        return {**grid, "maze2d": m2d}


def load_training_data(spec: str, data_cfg: DataConfig, cache_dir: Path | None = None, obs: str = "xy", rewards: str = "goal",
                       progress: bool = False) -> MazeDataset | Maze2dDataset | MixedDataset | None:
    """The dataset for a --data spec; None for plain 'maze' (train() builds it from data_cfg)."""
    grid, path = parse_data_spec(spec)
    if path is None:
        return None
    m2d = build_maze2d(Maze2dConfig(path=path, t_max=data_cfg.t_max, seed=data_cfg.seed, obs=obs, rewards=rewards,  # type: ignore[arg-type]
                                    step_reward=data_cfg.step_reward, goal_reward=data_cfg.goal_reward))
    if not grid:
        return m2d
    if m2d.state_dim != data_cfg.state_dim:
        raise ValueError(f"mixing needs the same state: grid obs {data_cfg.obs!r} has {data_cfg.state_dim} dims, maze2d obs {obs!r} has {m2d.state_dim}")
    ds, cache = load_or_build(data_cfg, cache_dir, progress=progress)
    return MixedDataset.combine(ds, m2d, str(cache))


def _maze2d_config(d: dict[str, Any]) -> Maze2dConfig:
    return Maze2dConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def dataset_from_info(info: dict[str, Any], cache_dir: Path | None = None) -> Maze2dDataset | MixedDataset:
    """Rebuild a checkpoint's maze2d or mixed dataset from its `dataset` entry (the file must still exist)."""
    from strl.config import config_from_dict

    if info.get("name") == "maze2d":
        return build_maze2d(_maze2d_config(info["config"]))
    if info.get("name") == MixedDataset.name:
        grid, cache = load_or_build(config_from_dict(DataConfig, info["grid"]["config"]), cache_dir)
        return MixedDataset.combine(grid, build_maze2d(_maze2d_config(info["maze2d"]["config"])), str(cache))
    raise ValueError(f"checkpoint dataset {info.get('name')!r} is neither maze2d nor mixed")


def evaluate_checkpoint(ckpt: Any, cache_dir: Path | None = None, rollouts: int | None = None, target_return: float | None = None) -> dict:
    """`strl-eval` for a checkpoint trained on maze2d or mixed data."""
    from dataclasses import replace

    ds = dataset_from_info(ckpt.dataset, cache_dir)
    if rollouts is not None:
        ckpt = replace(ckpt, train_config=replace(ckpt.train_config, rollouts=rollouts))
    return ds.evaluate(ckpt.build_model(), ckpt, target_return)
