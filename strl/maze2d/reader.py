"""D4RL maze2d (paper section 5, DESIGN section 5): read the HDF5 file, make STRL trajectories.

The file (real D4RL `maze2d-umaze-v1`, or one written by `strl.maze2d.generator`) is one continuous
stream: `observations` (N, 4) = x, y, vx, vy; `actions` (N, 2) in [-1, 1]; `rewards` (N,);
`terminals` (N,) (all false in D4RL); `timeouts` (N,) (true on the last step of an episode: the
goal was reached, or 300 steps passed); `infos/goal`, `infos/qpos`, `infos/qvel` (N, 2).

- Episodes: the stream is cut after every step with `timeouts` or `terminals` true; steps after
  the last cut form a final (unfinished) episode.
- Actions: a 2-D action becomes left/right/up/down (0..3, as in `strl.maze`) by its dominant
  component: |a_x| > |a_y| -> left (a_x < 0) or right, |a_y| > |a_x| -> up (a_y < 0) or down.
  Tie-break, needed because D4RL's clipped PD actions often saturate both components at +-1:
  on |a_x| == |a_y| the velocity at that step (vx, vy) decides the same way; if it ties too,
  the horizontal component wins; a zero component counts as positive (right, down).
- Rewards (`rewards="goal"`, the default): the paper's grid convention, `step_reward` (-0.1)
  per step plus `goal_reward` (+1) on the last step of an episode that ends within
  `goal_radius` (0.5, D4RL's sparse radius) of its goal. `rewards="dataset"` uses the file's
  rewards instead (for maze2d-umaze-v1: 1 within 0.5 of the fixed goal (1, 1), else 0).
  G_t sums the rewards from t to the end of the logged episode, before truncation at t_max.
- State: (x, y) as the paper does (`obs="xy"`), or (x, y, goal_x, goal_y) (`obs="xy+goal"`).
- Split 80/20 train/val by episode (a seeded permutation); there is no test split, so the
  final evaluation reports the validation split (`held_out`). Normalisation is eq. 18 over
  train, and returns-to-go are divided by `rtg_scale` (10 by default, as for the grid mazes).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import h5py
import numpy as np

from strl.errors import ConfigError, DataError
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

# D4RL reference returns of maze2d-umaze-v1 (d4rl/infos.py, REF_MIN_SCORE / REF_MAX_SCORE).
REF_MIN_SCORE = 23.85
REF_MAX_SCORE = 161.86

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


def normalized_score(total_return: float) -> float:
    """D4RL normalised score 100 (R - R_min) / (R_max - R_min) for maze2d-umaze-v1."""
    return 100.0 * (total_return - REF_MIN_SCORE) / (REF_MAX_SCORE - REF_MIN_SCORE)


@dataclass(frozen=True)
class Maze2dConfig:
    """How a maze2d file becomes STRL trajectories."""

    path: str
    t_max: int = 100  # truncation of each episode (the paper pads/truncates to 100 steps)
    split: tuple[float, float] = (0.8, 0.2)  # train, val by episode (paper: 80% / 20%)
    seed: int = 0
    obs: Literal["xy", "xy+goal"] = "xy"
    rewards: Literal["goal", "dataset"] = "goal"
    step_reward: float = -0.1
    goal_reward: float = 1.0
    goal_radius: float = 0.5  # D4RL maze2d sparse reward radius
    eval_t_max: int = 300  # closed-loop horizon: maze2d-umaze-v1's episode length (the score assumes 300)
    rtg_scale: float = 10.0  # G_t is divided by this before W_r (as DataConfig.rtg_scale; the paper is silent)

    def __post_init__(self) -> None:
        if self.t_max < 1:
            raise ConfigError(f"t_max must be >= 1, got {self.t_max}")
        if abs(sum(self.split) - 1.0) > 1e-9 or min(self.split) <= 0 or len(self.split) != 2:
            raise ConfigError(f"split must be two positive fractions summing to 1, got {self.split}")
        if self.obs not in ("xy", "xy+goal"):
            raise ConfigError(f"obs must be 'xy' or 'xy+goal', got {self.obs!r}")
        if self.rewards not in ("goal", "dataset"):
            raise ConfigError(f"rewards must be 'goal' or 'dataset', got {self.rewards!r}")
        if not self.rtg_scale > 0:
            raise ConfigError(f"rtg_scale must be > 0, got {self.rtg_scale}")

    @property
    def state_dim(self) -> int:
        return 2 if self.obs == "xy" else 4

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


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
                raise DataError(f"{path}: key {key!r} has shape {shape}, expected (N, {', '.join(map(str, tail))})".replace(", )", ")"))
            require_memory(int(f[key].size) * f[key].dtype.itemsize, f"{path}: key {key!r} of shape {shape}")  # before reading it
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


def discretise_actions(actions: np.ndarray, velocities: np.ndarray) -> np.ndarray:
    """(N, 2) actions -> (N,) indices 0..3 = left, right, up, down (tie-break: module doc)."""
    a = np.asarray(actions, np.float64)
    v = np.asarray(velocities, np.float64)
    ax, ay = np.abs(a[:, 0]), np.abs(a[:, 1])
    tie = ax == ay
    x, y = np.where(tie, v[:, 0], a[:, 0]), np.where(tie, v[:, 1], a[:, 1])
    horizontal = np.where(tie, np.abs(x) >= np.abs(y), ax > ay)
    comp = np.where(horizontal, x, y)
    positive = comp >= 0
    # left 0, right 1 (horizontal); up 2, down 3 (vertical)
    return np.where(horizontal, np.where(positive, 1, 0), np.where(positive, 3, 2)).astype(np.int64)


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

    def info(self) -> dict[str, Any]:
        return {
            "name": self.name, "path": self.config.path, "config": self.config.to_dict(), "stream_steps": self.stream_steps,
            "sizes": {k: int(len(v)) for k, v in self.splits.items()}, "reached_goal_fraction": float(self.reached.mean()),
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
