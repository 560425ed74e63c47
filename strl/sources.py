"""Which data: the `--data` spec of training, and the dataset a checkpoint belongs to.

`--data` specs: `maze` (the 21x21 grid mazes), `maze2d:PATH` (a D4RL maze2d HDF5 file), or both,
comma-separated (`maze,maze2d:PATH`): the paper's batches sample both kinds of trajectory
("each training batch randomly samples from both procedural and D4RL trajectories"). A mixed
dataset concatenates the splits (grid train + maze2d train, grid val + maze2d val, grid test),
fits eq. 18 and `rtg_scale` on the joint training split, and is evaluated source by source
(`strl.evaluate`).

`dataset_for(ckpt)` is the one way every command (`strl-eval`, `strl-energy`, `strl-export
--verify`) finds a checkpoint's data, from its `dataset` entry: grid mazes are rebuilt (or read
from the cache) from the data config, maze2d from the recorded file and reader config. A file
that is gone, or that no longer holds what the checkpoint was trained on, is refused with one
line naming it. A recorded cache file is only read, and only when it holds the checkpoint's data
config; datasets are written only under `cache_dir` (or $STRL_CACHE).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from strl.config import DataConfig, config_from_dict, to_dict
from strl.data import MazeDataset, load_dataset, load_or_build
from strl.errors import DataError
from strl.maze2d.reader import Maze2dConfig, Maze2dDataset, build_maze2d
from strl.trajectories import SplitDataset, Trajectories, concat

__all__ = ["Dataset", "MixedDataset", "parse_data_spec", "load_training_data", "dataset_for"]


def parse_data_spec(spec: str) -> tuple[bool, str | None]:
    """'maze' | 'maze2d:PATH' | 'maze,maze2d:PATH' -> (use the grid mazes, maze2d path or None)."""
    grid, path = False, None
    for part in (p.strip() for p in spec.split(",")):
        if part == "maze" and not grid:
            grid = True
        elif part.startswith("maze2d:") and path is None and part[len("maze2d:") :]:
            path = part[len("maze2d:") :]
        else:
            raise DataError(f"bad --data {spec!r}: use maze, maze2d:PATH or maze,maze2d:PATH")
    return grid, path


@dataclass(frozen=True)
class MixedDataset(SplitDataset):
    """The grid mazes and maze2d in one set of splits; `source` says which each trajectory is."""

    grid: MazeDataset
    maze2d: Maze2dDataset
    trajectories: Trajectories
    source: np.ndarray  # (N,) 0 = grid maze, 1 = maze2d
    splits: dict[str, np.ndarray]

    name = "maze+maze2d"
    held_out = "test"  # the grid's test split (maze2d has none)

    @classmethod
    def combine(cls, grid: MazeDataset, maze2d: Maze2dDataset) -> "MixedDataset":
        off = len(grid.trajectories)
        splits = {
            "train": np.r_[grid.splits["train"], maze2d.splits["train"] + off],
            "val": np.r_[grid.splits["val"], maze2d.splits["val"] + off],
            "test": grid.splits["test"],
        }
        source = np.r_[np.zeros(off, np.int64), np.ones(len(maze2d.trajectories), np.int64)]
        return cls(grid, maze2d, concat([grid.trajectories, maze2d.trajectories]), source, splits)

    @property
    def state_dim(self) -> int:
        return self.maze2d.state_dim


    @property
    def rtg_scale(self) -> float:
        return self.grid.config.rtg_scale

    def info(self) -> dict[str, Any]:
        return {"name": self.name, "sizes": {k: int(len(v)) for k, v in self.splits.items()},
                "grid": {"config": to_dict(self.grid.config), "cache_file": self.grid.cache_file},
                "maze2d": self.maze2d.info()}


Dataset = MazeDataset | Maze2dDataset | MixedDataset


def _maze2d_config(path: str, data_cfg: DataConfig, obs: str, rewards: str) -> Maze2dConfig:
    return Maze2dConfig(path=path, t_max=data_cfg.t_max, seed=data_cfg.seed, obs=obs, rewards=rewards,  # type: ignore[arg-type]
                        step_reward=data_cfg.step_reward, goal_reward=data_cfg.goal_reward, rtg_scale=data_cfg.rtg_scale)


def load_training_data(spec: str, data_cfg: DataConfig, cache_dir: Path | None = None, obs: str = "xy", rewards: str = "goal",
                       progress: bool = False) -> Dataset:
    """The dataset of a --data spec (grid mazes from data_cfg, maze2d from its file, or both)."""
    grid, path = parse_data_spec(spec)
    if path is None:
        return load_or_build(data_cfg, cache_dir, progress=progress)[0]
    m2d = build_maze2d(_maze2d_config(path, data_cfg, obs, rewards))
    if not grid:
        return m2d
    if m2d.state_dim != data_cfg.state_dim:
        raise DataError(f"mixing needs the same state: grid obs {data_cfg.obs!r} has {data_cfg.state_dim} dims, "
                        f"maze2d obs {obs!r} has {m2d.state_dim}")
    return MixedDataset.combine(load_or_build(data_cfg, cache_dir, progress=progress)[0], m2d)


def _grid_for(cfg: DataConfig, recorded: str | None, cache_dir: Path | None) -> MazeDataset:
    """The grid dataset of cfg: the recorded cache file if it still holds cfg (read only), else
    the cache under cache_dir / $STRL_CACHE (built there when absent)."""
    if cache_dir is None and recorded and Path(recorded).is_file():
        try:
            ds = load_dataset(Path(recorded))
        except Exception:  # noqa: BLE001 - a broken recorded file is only not used (never rewritten: it is not ours to write)
            ds = None
        if ds is not None and ds.config == cfg:
            return ds
    return load_or_build(cfg, cache_dir)[0]


def _maze2d_for(info: dict[str, Any], owner: Path) -> Maze2dDataset:
    cfg = config_from_dict(Maze2dConfig, info["config"])
    if not Path(cfg.path).is_file():
        raise DataError(f"{owner}: its maze2d data file {cfg.path} is missing (the checkpoint was trained on it)")
    ds = build_maze2d(cfg)
    got = ds.info()
    if any(got[k] != info.get(k, got[k]) for k in ("sizes", "stream_steps")):
        raise DataError(f"{owner}: {cfg.path} no longer holds the maze2d data the checkpoint was trained on "
                        f"(splits {got['sizes']}, recorded {info.get('sizes')})")
    return ds


def dataset_for(ckpt: Any, cache_dir: Path | None = None) -> Dataset:
    """The dataset a checkpoint was trained on, from its `dataset` entry (see the module doc)."""
    info = ckpt.dataset or {}
    name = info.get("name", MazeDataset.name)
    try:
        if name == MazeDataset.name:
            return _grid_for(ckpt.data_config, info.get("cache_file"), cache_dir)
        if name == Maze2dDataset.name:
            return _maze2d_for(info, ckpt.path)
        if name == MixedDataset.name:
            grid = _grid_for(config_from_dict(DataConfig, info["grid"]["config"]), info["grid"].get("cache_file"), cache_dir)
            return MixedDataset.combine(grid, _maze2d_for(info["maze2d"], ckpt.path))
    except (KeyError, TypeError) as exc:
        raise DataError(f"{ckpt.path}: its dataset entry is incomplete ({type(exc).__name__}: {exc})") from None
    raise DataError(f"{ckpt.path}: unknown dataset {name!r} (known: {MazeDataset.name}, {Maze2dDataset.name}, {MixedDataset.name})")
