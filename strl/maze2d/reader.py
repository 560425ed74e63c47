"""D4RL maze2d (paper section 5, docs/maze2d.md): read the HDF5 file, make STRL trajectories.

The file (real D4RL `maze2d-umaze-v1`, or one written by `strl.maze2d.generator`) is one continuous
stream: `observations` (N, 4) = x, y, vx, vy; `actions` (N, 2) in [-1, 1]; `rewards` (N,);
`terminals` (N,) (all false in D4RL); `timeouts` (N,) (true on the last step of an episode: the
goal was reached, or 300 steps passed); `infos/goal`, `infos/qpos`, `infos/qvel` (N, 2).

- Episodes: the stream is cut after every step with `timeouts` or `terminals` true; steps after
  the last cut form a final (unfinished) episode.
- Actions: a 2-D action becomes left/right/up/down (0..3) by its dominant component, with a
  stated tie-break (`strl.maze2d.task.discretise_actions`).
- Rewards (`rewards="goal"`, the default): the paper's grid convention, `step_reward` (-0.1)
  per step plus `goal_reward` (+1) on the last step of an episode that ends within
  `goal_radius` (0.5, D4RL's sparse radius) of its goal. `rewards="dataset"` uses the file's
  rewards instead (for maze2d-umaze-v1: 1 within 0.5 of the fixed goal (1, 1), else 0).
  G_t sums the rewards from t to the end of the logged episode, before truncation at t_max.
- State: (x, y) as the paper does (`obs="xy"`), or (x, y, goal_x, goal_y) (`obs="xy+goal"`).
- Split 80/20 train/val by episode (a seeded permutation); there is no test split, so the
  final evaluation reports the validation split (`held_out`). Normalisation is eq. 18 over
  train, and returns-to-go are divided by `rtg_scale` (10 by default, as for the grid mazes).
- Evaluation (`Maze2dDataset.evaluate`, the maze2d source's evaluator): the validation split open
  loop, and the policy in the MuJoCo maze (`strl.maze2d.env.closed_loop`, needs mujoco).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from torch import nn

from strl.config import config_from_dict
from strl.errors import DataError
from strl.evaluate import default_target_return, evaluate_split
from strl.maze2d.env import closed_loop
from strl.maze2d.task import REF_MAX_SCORE, REF_MIN_SCORE, Maze2dConfig, discretise_actions, normalized_score
from strl.memory import require_memory
from strl.trajectories import SplitDataset, Trajectories, returns_to_go

__all__ = [
    "Maze2dConfig",
    "Maze2dDataset",
    "REF_MIN_SCORE",
    "REF_MAX_SCORE",
    "SCHEMA",
    "read_d4rl",
    "episode_bounds",
    "discretise_actions",
    "build_maze2d",
    "normalized_score",
]

# key -> trailing shape of each array (the leading dimension is N, the same for all).
SCHEMA: dict[str, tuple[int, ...]] = {
    "observations": (4,),
    "actions": (2,),
    "rewards": (),
    "terminals": (),
    "timeouts": (),
    "infos/goal": (2,),
    "infos/qpos": (2,),
    "infos/qvel": (2,),
}


def read_d4rl(path: str | Path) -> dict[str, np.ndarray]:
    """Read and check a maze2d HDF5 file; a missing key, a wrong shape or a NaN is refused
    with a DataError that names the key."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise DataError(f"{path}: not an HDF5 file ({str(exc).splitlines()[0][:120]})") from None
    with f:
        out: dict[str, np.ndarray] = {}
        for key, tail in SCHEMA.items():
            if key not in f or not isinstance(f[key], h5py.Dataset):
                raise DataError(f"{path}: missing key {key!r}")
            shape = tuple(f[key].shape)
            if len(shape) != 1 + len(tail) or shape[1:] != tail:
                raise DataError(f"{path}: key {key!r} has shape {shape}, expected (N, "
                                f"{', '.join(map(str, tail))})".replace(", )", ")"))
            # before reading it
            require_memory(int(f[key].size) * f[key].dtype.itemsize, f"{path}: key {key!r} of shape {shape}")
            out[key] = f[key][()]
    n = len(out["observations"])
    for key, arr in out.items():
        if len(arr) != n:
            raise DataError(f"{path}: key {key!r} has {len(arr)} rows, 'observations' has {n}")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise DataError(f"{path}: key {key!r} has NaN or infinite values")
        if arr.dtype.kind not in "biuf":
            raise DataError(f"{path}: key {key!r} has dtype {arr.dtype}, expected numbers")
    if n == 0:
        raise DataError(f"{path}: key 'observations' is empty")
    return out


def episode_bounds(timeouts: np.ndarray, terminals: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of each episode: cut after every step with a timeout or terminal."""
    ends = np.flatnonzero(np.asarray(timeouts, bool) | np.asarray(terminals, bool)) + 1
    n = len(timeouts)
    starts = np.r_[0, ends]
    stops = np.r_[ends, n]
    return [(int(a), int(b)) for a, b in zip(starts, stops) if b > a]


@dataclass(frozen=True)
class Maze2dDataset(SplitDataset):
    """maze2d episodes as padded trajectories, split 80/20 by episode."""

    config: Maze2dConfig
    trajectories: Trajectories  # maze_index = episode index, path_length = full episode length
    splits: dict[str, np.ndarray]
    goals: np.ndarray  # (N, 2) the goal of each episode
    reached: np.ndarray  # (N,) bool, the episode ended within goal_radius of its goal
    stream_steps: int

    name = "maze2d"
    held_out = "val"  # no test split: the paper splits maze2d 80/20 into train and validation

    @property
    def state_dim(self) -> int:
        return self.config.state_dim


    @property
    def rtg_scale(self) -> float:
        return self.config.rtg_scale

    @classmethod
    def rebuild(cls, info: dict[str, Any], owner: Path) -> "Maze2dDataset":
        """From a checkpoint's `dataset` entry (`owner`: the checkpoint, named in errors): the recorded
        file read with the recorded config, refused in one line if it is gone or holds other data."""
        cfg = config_from_dict(Maze2dConfig, info["config"])
        if not Path(cfg.path).is_file():
            raise DataError(f"{owner}: its maze2d data file {cfg.path} is missing (the checkpoint was trained on it)")
        ds = build_maze2d(cfg)
        got = ds.info()
        if any(got[k] != info.get(k, got[k]) for k in ("sizes", "stream_steps")):
            raise DataError(f"{owner}: {cfg.path} no longer holds the maze2d data the checkpoint was trained on "
                            f"(splits {got['sizes']}, recorded {info.get('sizes')})")
        return ds

    def evaluate(self, model: nn.Module, ckpt: Any, target_return: float | None = None, split: str | None = None,
                 mode: str = "incremental") -> dict[str, Any]:
        """A split (default val: maze2d has no test split) and the MuJoCo closed loop, under ckpt's
        train and model configs (`strl.evaluate.evaluate` calls this)."""
        tc, mc = ckpt.train_config, ckpt.model_config
        split = split or self.held_out
        val = evaluate_split(model, self.split(split), ckpt.normalization, mc.n_actions, tc.eval_batch_size)
        target = default_target_return(self.split("train")) if target_return is None else target_return
        closed = closed_loop(model, ckpt.normalization, self.config, target, episodes=tc.rollouts, seed=tc.seed,
                             t_max=self.config.eval_t_max, max_len=mc.max_len, mode=mode)
        return {"test": {**val, "split": split}, "closed_loop": closed.to_dict()}

    def info(self) -> dict[str, Any]:
        return {
            "name": self.name, "path": self.config.path, "config": self.config.to_dict(),
            "stream_steps": self.stream_steps,
            "sizes": {k: int(len(v)) for k, v in self.splits.items()},
            "reached_goal_fraction": float(self.reached.mean()),
            "mean_episode_length": float(self.trajectories.path_length.mean()),
            "truncated_fraction": float((self.trajectories.path_length > self.config.t_max).mean()),
        }


def _episode_rewards(rew: np.ndarray, reached: bool, cfg: Maze2dConfig) -> np.ndarray:
    if cfg.rewards == "dataset":
        return rew.astype(np.float32)
    out = np.full(len(rew), cfg.step_reward, np.float32)
    if reached:
        out[-1] += cfg.goal_reward
    return out


def build_maze2d(cfg: Maze2dConfig) -> Maze2dDataset:
    """Read cfg.path and turn it into padded, split trajectories."""
    raw = read_d4rl(cfg.path)
    obs, goal = raw["observations"].astype(np.float32), raw["infos/goal"].astype(np.float32)
    labels = discretise_actions(raw["actions"], obs[:, 2:4])
    bounds = episode_bounds(raw["timeouts"], raw["terminals"])
    n, t = len(bounds), cfg.t_max
    traj = Trajectories.empty(n, t, cfg.state_dim)
    traj.maze_index[:] = np.arange(n)
    goals, reached = np.zeros((n, 2), np.float32), np.zeros(n, bool)
    for i, (a, b) in enumerate(bounds):
        goals[i] = goal[b - 1]
        reached[i] = float(np.hypot(*(obs[b - 1, :2] - goal[b - 1]))) <= cfg.goal_radius
        r = _episode_rewards(raw["rewards"][a:b], bool(reached[i]), cfg)
        g = returns_to_go(r)
        k = min(b - a, t)
        state = obs[a:b, :2] if cfg.obs == "xy" else np.concatenate([obs[a:b, :2], goal[a:b]], axis=1)
        traj.states[i, :k], traj.actions[i, :k] = state[:k], labels[a : a + k]
        traj.rewards[i, :k], traj.rtg[i, :k], traj.mask[i, :k] = r[:k], g[:k], True
        traj.path_length[i] = b - a
    n_train = int(round(cfg.split[0] * n))
    if min(n_train, n - n_train) < 1:
        raise DataError(f"{cfg.path}: {n} episodes are too few for the split {cfg.split}")
    order = np.random.default_rng([cfg.seed, 1]).permutation(n)
    splits = {"train": np.sort(order[:n_train]), "val": np.sort(order[n_train:])}
    return Maze2dDataset(cfg, traj, splits, goals, reached, len(obs))
