"""Expert trajectories, returns-to-go, the split by layout, normalisation and batching.

A dataset is a set of padded trajectories (one per maze, the A* path truncated at T_max) with
a mask of valid steps, split 70/15/15 by maze layout (a layout that occurs twice is kept once,
so no layout is in two splits). States are normalised with the mean and std of the training
split's valid steps (paper eq. 18, eps added to std). Generated datasets are cached as `.npz`
files keyed by the generation parameters.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from strl.config import DataConfig, to_dict
from strl.maze import Maze, astar, generate_maze, path_actions, wall_bits

__all__ = [
    "Trajectories",
    "MazeDataset",
    "Normalization",
    "expert_trajectory",
    "returns_to_go",
    "build_dataset",
    "load_or_build",
    "default_cache_dir",
    "to_batch",
    "observe",
]

NORM_EPS = 1e-6  # eps added to sigma in eq. 18
DATASET_FORMAT = 1


def returns_to_go(rewards: np.ndarray) -> np.ndarray:
    """G_t = sum_{k >= t} r_k (undiscounted, over the logged episode)."""
    return np.cumsum(rewards[::-1])[::-1].astype(np.float32)


def observe(grid: np.ndarray, x: int, y: int, obs: str) -> list[float]:
    """The state vector: (x, y), or (x, y) plus the four neighbouring wall bits."""
    return [float(x), float(y)] + ([float(b) for b in wall_bits(grid, x, y)] if obs == "xy+walls" else [])


def expert_trajectory(maze: Maze, cfg: DataConfig) -> dict[str, np.ndarray]:
    """The A* path of one maze as (states, actions, rewards, rtg), truncated at cfg.t_max steps."""
    path = astar(maze)
    actions = path_actions(path)[: cfg.t_max]
    n = len(actions)
    states = np.array([observe(maze.grid, *path[t], cfg.obs) for t in range(n)], dtype=np.float32)
    rewards = np.full(n, cfg.step_reward, dtype=np.float32)
    if path[n] == maze.goal:
        rewards[-1] += cfg.goal_reward
    return {
        "states": states,
        "actions": np.array(actions, dtype=np.int64),
        "rewards": rewards,
        "rtg": returns_to_go(rewards),
        "path_length": np.int64(len(path) - 1),
    }


@dataclass(frozen=True)
class Trajectories:
    """Padded trajectories: arrays of shape (N, T_max[, d_s]); `mask` marks valid steps."""

    states: np.ndarray  # (N, T, d_s) float32, raw (not normalised)
    actions: np.ndarray  # (N, T) int64, 0 where padded
    rewards: np.ndarray  # (N, T) float32
    rtg: np.ndarray  # (N, T) float32
    mask: np.ndarray  # (N, T) bool
    maze_index: np.ndarray  # (N,) int64, the maze each trajectory comes from
    path_length: np.ndarray  # (N,) int64, full A* length (before truncation)

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    def subset(self, idx: np.ndarray) -> "Trajectories":
        return Trajectories(**{k: getattr(self, k)[idx] for k in self.__dataclass_fields__})

    @property
    def lengths(self) -> np.ndarray:
        return self.mask.sum(axis=1)


@dataclass(frozen=True)
class Normalization:
    """Per-dimension state statistics of the training split (paper eq. 18), and the constant
    that returns-to-go are divided by before W_r (the Decision Transformer's `scale`; the paper
    is silent, DataConfig.rtg_scale chooses it)."""

    mean: tuple[float, ...]
    std: tuple[float, ...]  # already includes eps
    rtg_scale: float = 1.0

    def __post_init__(self) -> None:
        if len(self.mean) != len(self.std) or min(self.std, default=1.0) <= 0 or self.rtg_scale <= 0:
            raise ValueError("normalization needs equal-length mean/std, std > 0 and rtg_scale > 0")

    @classmethod
    def fit(cls, traj: Trajectories, rtg_scale: float = 1.0) -> "Normalization":
        valid = traj.states[traj.mask].astype(np.float64)
        return cls(tuple(valid.mean(0).tolist()), tuple((valid.std(0) + NORM_EPS).tolist()), float(rtg_scale))

    def apply(self, states: np.ndarray) -> np.ndarray:
        return ((states - np.asarray(self.mean)) / np.asarray(self.std)).astype(np.float32)

    def apply_rtg(self, rtg: np.ndarray) -> np.ndarray:
        return (np.asarray(rtg) / self.rtg_scale).astype(np.float32)

    def to_dict(self) -> dict[str, list[float] | float]:
        return {"state_mean": list(self.mean), "state_std": list(self.std), "rtg_scale": self.rtg_scale}

    @classmethod
    def from_dict(cls, d: dict) -> "Normalization":
        return cls(tuple(float(v) for v in d["state_mean"]), tuple(float(v) for v in d["state_std"]), float(d.get("rtg_scale", 1.0)))


@dataclass(frozen=True)
class MazeDataset:
    """All trajectories plus the split (indices into them) and the generating config."""

    config: DataConfig
    trajectories: Trajectories
    splits: dict[str, np.ndarray]
    duplicates_removed: int
    cache_file: str | None = None  # where load_or_build found or wrote it

    @property
    def state_dim(self) -> int:
        return self.config.state_dim

    def info(self) -> dict:
        """The checkpoint's `dataset` entry."""
        return {
            "name": "maze21",
            "cache_file": self.cache_file,
            "sizes": {k: int(len(v)) for k, v in self.splits.items()},
            "duplicates_removed": int(self.duplicates_removed),
            "reached_goal_fraction": float((self.trajectories.path_length <= self.config.t_max).mean()),
        }

    def evaluate(self, model: "torch.nn.Module", ckpt: Any, target_return: float | None = None) -> dict:
        """Test-split metrics and closed-loop rollouts on test mazes under the checkpoint's settings."""
        from strl.evaluate import default_target_return, evaluate_split, rollout

        tc, mc = ckpt.train_config, ckpt.model_config
        test = evaluate_split(model, self.split("test"), ckpt.normalization, mc.n_actions, tc.eval_batch_size)
        mazes = [self.maze(i) for i in self.split("test").maze_index[: tc.rollouts]]
        target = default_target_return(self.split("train")) if target_return is None else target_return
        closed = rollout(model, mazes, ckpt.normalization, self.config, target, tc.rollout_t_max, mc.max_len)
        return {"test": test, "closed_loop": closed.to_dict()}

    def split(self, name: str) -> Trajectories:
        if name not in self.splits:
            raise ValueError(f"unknown split {name!r}; choose one of {', '.join(self.splits)}")
        return self.trajectories.subset(self.splits[name])

    def normalization(self) -> Normalization:
        return Normalization.fit(self.split("train"), self.config.rtg_scale)

    def maze(self, index: int) -> Maze:
        return generate_maze(self.config.size, self.config.seed, int(index))


def _one(args: tuple[DataConfig, int]) -> tuple[bytes, dict[str, np.ndarray]]:
    cfg, index = args
    maze = generate_maze(cfg.size, cfg.seed, index)
    return hashlib.sha1(maze.grid.tobytes()).digest(), expert_trajectory(maze, cfg)


def _pad(items: list[dict[str, np.ndarray]], cfg: DataConfig) -> Trajectories:
    n, t = len(items), cfg.t_max
    out = Trajectories(
        states=np.zeros((n, t, cfg.state_dim), np.float32),
        actions=np.zeros((n, t), np.int64),
        rewards=np.zeros((n, t), np.float32),
        rtg=np.zeros((n, t), np.float32),
        mask=np.zeros((n, t), bool),
        maze_index=np.zeros(n, np.int64),
        path_length=np.zeros(n, np.int64),
    )
    for i, it in enumerate(items):
        k = len(it["actions"])
        for name in ("states", "actions", "rewards", "rtg"):
            getattr(out, name)[i, :k] = it[name]
        out.mask[i, :k] = True
        out.path_length[i] = it["path_length"]
    return out


def build_dataset(cfg: DataConfig, workers: int | None = None, progress: bool = False) -> MazeDataset:
    """Generate cfg.n_mazes mazes, their expert trajectories and the split by layout."""
    workers = workers or min(os.cpu_count() or 1, 8)
    jobs = [(cfg, i) for i in range(cfg.n_mazes)]
    if workers > 1 and cfg.n_mazes >= 2000:
        with ProcessPoolExecutor(workers) as pool:
            results = list(_progress(pool.map(_one, jobs, chunksize=500), cfg.n_mazes, progress))
    else:
        results = [_one(j) for j in _progress(jobs, cfg.n_mazes, progress)]
    seen: set[bytes] = set()
    keep: list[int] = []
    for i, (key, _) in enumerate(results):
        if key not in seen:
            seen.add(key)
            keep.append(i)
    traj = _pad([results[i][1] for i in keep], cfg)
    traj = Trajectories(**{**traj.__dict__, "maze_index": np.array(keep, np.int64)})
    order = np.random.default_rng([cfg.seed, 1]).permutation(len(keep))
    n_train = int(round(cfg.split[0] * len(keep)))
    n_val = int(round(cfg.split[1] * len(keep)))
    if min(n_train, n_val, len(keep) - n_train - n_val) < 1:
        raise ValueError(f"{len(keep)} unique mazes are too few for the split {cfg.split}")
    splits = {
        "train": np.sort(order[:n_train]),
        "val": np.sort(order[n_train : n_train + n_val]),
        "test": np.sort(order[n_train + n_val :]),
    }
    return MazeDataset(cfg, traj, splits, duplicates_removed=cfg.n_mazes - len(keep))


def _progress(it, total: int, enabled: bool):
    if not enabled:
        return it
    from tqdm import tqdm

    return tqdm(it, total=total, desc="mazes", unit="maze", disable=None)


def default_cache_dir() -> Path:
    """$STRL_CACHE, else ~/.cache/strl."""
    return Path(os.environ.get("STRL_CACHE", Path.home() / ".cache" / "strl"))


def cache_key(cfg: DataConfig) -> str:
    blob = json.dumps({"format": DATASET_FORMAT, **to_dict(cfg)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def save_dataset(ds: MazeDataset, path: Path) -> None:
    """Write atomically (temp file in the same folder, then rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"traj_{k}": v for k, v in ds.trajectories.__dict__.items()}
    arrays.update({f"split_{k}": v for k, v in ds.splits.items()})
    meta = json.dumps({"format": DATASET_FORMAT, "config": to_dict(ds.config), "duplicates_removed": ds.duplicates_removed})
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz.tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, meta=np.array(meta), **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_dataset(path: Path) -> MazeDataset:
    from strl.config import config_from_dict

    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        if meta.get("format") != DATASET_FORMAT:
            raise ValueError(f"{path}: dataset format {meta.get('format')} is not {DATASET_FORMAT}")
        traj = Trajectories(**{k: z[f"traj_{k}"] for k in Trajectories.__dataclass_fields__})
        splits = {k: z[f"split_{k}"] for k in ("train", "val", "test")}
    return MazeDataset(config_from_dict(DataConfig, meta["config"]), traj, splits, meta["duplicates_removed"])


def load_or_build(cfg: DataConfig, cache_dir: Path | None = None, progress: bool = False) -> tuple[MazeDataset, Path]:
    """The cached dataset for cfg, generated and written on first use."""
    path = (cache_dir or default_cache_dir()) / f"maze-{cache_key(cfg)}.npz"
    if path.exists():
        try:
            return replace(load_dataset(path), cache_file=str(path)), path
        except (OSError, ValueError, KeyError):
            path.unlink(missing_ok=True)  # a corrupt cache entry is rebuilt
    ds = build_dataset(cfg, progress=progress)
    save_dataset(ds, path)
    return replace(ds, cache_file=str(path)), path


def to_batch(traj: Trajectories, norm: Normalization, n_actions: int) -> dict[str, torch.Tensor]:
    """Model inputs for a set of trajectories: normalised states, previous actions (a_0 is the
    dummy index n_actions), scaled returns-to-go, timesteps, mask, and the target actions."""
    actions = torch.from_numpy(traj.actions)
    prev = torch.full_like(actions, n_actions)
    prev[:, 1:] = actions[:, :-1]
    mask = torch.from_numpy(traj.mask)
    prev = torch.where(mask, prev, torch.full_like(prev, n_actions))
    n, t = actions.shape
    return {
        "states": torch.from_numpy(norm.apply(traj.states)),
        "prev_actions": prev,
        "rtg": torch.from_numpy(norm.apply_rtg(traj.rtg)),
        "timesteps": torch.arange(t).expand(n, t).clone(),
        "mask": mask,
        "actions": actions,
    }
