"""The 21x21 grid-maze dataset (paper section 5): expert trajectories, the split by layout, the cache.

A dataset is a set of padded trajectories (one per maze, the A* path truncated at T_max) with
a mask of valid steps, split 70/15/15 by maze layout (a layout that occurs twice is kept once,
so no layout is in two splits). States are normalised with the mean and std of the training
split's valid steps (paper eq. 18, `strl.trajectories.Normalization`). Generated datasets are
cached as `.npz` files keyed by the generation parameters.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from strl.config import DataConfig, config_from_dict, to_dict
from strl.errors import DataError
from strl.files import atomic_write, remove_stale_temps
from strl.maze import ACTION_NAMES, Maze, astar, generate_maze, path_actions, wall_bits
from strl.memory import require_memory
from strl.trajectories import SplitDataset, Trajectories, returns_to_go

__all__ = [
    "MazeDataset",
    "expert_trajectory",
    "build_dataset",
    "load_or_build",
    "load_dataset",
    "find_dataset",
    "cache_path",
    "default_cache_dir",
    "observe",
]

DATASET_FORMAT = 1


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
class MazeDataset(SplitDataset):
    """All trajectories plus the split (indices into them) and the generating config."""

    config: DataConfig
    trajectories: Trajectories
    splits: dict[str, np.ndarray]
    duplicates_removed: int
    cache_file: str | None = None  # where load_or_build found or wrote it

    name = "maze21"
    held_out = "test"  # the split that final evaluation, energy and export verification use

    @property
    def state_dim(self) -> int:
        return self.config.state_dim

    def info(self) -> dict:
        """The checkpoint's `dataset` entry."""
        return {
            "name": self.name,
            "cache_file": self.cache_file,
            "sizes": {k: int(len(v)) for k, v in self.splits.items()},
            "duplicates_removed": int(self.duplicates_removed),
            "reached_goal_fraction": float((self.trajectories.path_length <= self.config.t_max).mean()),
        }


    @property
    def rtg_scale(self) -> float:
        return self.config.rtg_scale

    def maze(self, index: int) -> Maze:
        return generate_maze(self.config.size, self.config.seed, int(index))


def _one(args: tuple[DataConfig, int]) -> tuple[bytes, dict[str, np.ndarray]]:
    cfg, index = args
    maze = generate_maze(cfg.size, cfg.seed, index)
    return hashlib.sha1(maze.grid.tobytes()).digest(), expert_trajectory(maze, cfg)


def _die_with_parent(main: int) -> None:
    """Pool worker initializer: end this worker when the command that started it is gone.
    A parent killed with SIGKILL cannot tell its workers, and they would wait on the job queue
    forever (about 165 MB each); a daemon thread polls twice a second instead."""
    spawner = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(0.5)
            try:
                os.kill(main, 0)
            except ProcessLookupError:
                os._exit(1)
            if os.getppid() != spawner:
                os._exit(1)

    threading.Thread(target=watch, name="strl-die-with-parent", daemon=True).start()


def _pad(items: list[dict[str, np.ndarray]], cfg: DataConfig) -> Trajectories:
    out = Trajectories.empty(len(items), cfg.t_max, cfg.state_dim)
    for i, it in enumerate(items):
        k = len(it["actions"])
        for name in ("states", "actions", "rewards", "rtg"):
            getattr(out, name)[i, :k] = it[name]
        out.mask[i, :k] = True
        out.path_length[i] = it["path_length"]
    return out


# A cache may be shared by processes building the same entry at once (the grid runs two): a temp
# file nobody has written to for 10 minutes belongs to a killed writer (a save takes seconds).
STALE_TEMP_S = 600.0


def dataset_bytes(cfg: DataConfig) -> int:
    """About what building cfg's dataset holds at once: the padded arrays of `Trajectories`
    (states float32 x state_dim, actions int64, rewards and rtg float32, mask bool per step)
    and each maze's unpadded trajectory beside them while they are copied in."""
    per_step = 4 * cfg.state_dim + 8 + 4 + 4 + 1
    return 2 * cfg.n_mazes * (cfg.t_max * per_step + 64)


def build_dataset(cfg: DataConfig, workers: int | None = None, progress: bool = False) -> MazeDataset:
    """Generate cfg.n_mazes mazes, their expert trajectories and the split by layout."""
    require_memory(dataset_bytes(cfg), f"{cfg.n_mazes} mazes of T_max {cfg.t_max}")
    workers = workers or min(os.cpu_count() or 1, 8)
    jobs = [(cfg, i) for i in range(cfg.n_mazes)]
    if workers > 1 and cfg.n_mazes >= 2000:
        with ProcessPoolExecutor(workers, initializer=_die_with_parent, initargs=(os.getpid(),)) as pool:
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
        raise DataError(f"{len(keep)} unique mazes are too few for the split {cfg.split}")
    splits = {
        "train": np.sort(order[:n_train]),
        "val": np.sort(order[n_train : n_train + n_val]),
        "test": np.sort(order[n_train + n_val :]),
    }
    return MazeDataset(cfg, traj, splits, duplicates_removed=cfg.n_mazes - len(keep))


def _progress(it, total: int, enabled: bool):
    if not enabled:
        return it
    from strl.progress import bar

    return bar(it, total=total, desc="mazes", unit="maze")  # a log gets lines (strl.progress)


def default_cache_dir() -> Path:
    """$STRL_CACHE, else ~/.cache/strl."""
    return Path(os.environ.get("STRL_CACHE", Path.home() / ".cache" / "strl"))


def cache_key(cfg: DataConfig) -> str:
    blob = json.dumps({"format": DATASET_FORMAT, **to_dict(cfg)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def save_dataset(ds: MazeDataset, path: Path) -> None:
    """Write the dataset as one `.npz` (atomically, `strl.files`)."""
    arrays = {f"traj_{k}": v for k, v in ds.trajectories.__dict__.items()}
    arrays.update({f"split_{k}": v for k, v in ds.splits.items()})
    meta = json.dumps({"format": DATASET_FORMAT, "config": to_dict(ds.config),
                       "duplicates_removed": ds.duplicates_removed})
    atomic_write(path, lambda fh: np.savez(fh, meta=np.array(meta), **arrays))


_DTYPES = {"states": "f", "actions": "iu", "rewards": "f", "rtg": "f", "mask": "b",
           "maze_index": "iu", "path_length": "iu"}


def check_dataset(ds: MazeDataset, path: Path) -> None:
    """Refuse (DataError naming the file and the array) a dataset whose arrays are not what
    `build_dataset` writes for its config: shapes (N, T_max[, state_dim]), dtypes, finite
    values, actions in range, a split that indexes every trajectory once."""
    cfg, t = ds.config, ds.trajectories
    n = len(t.actions)
    want = {"states": (n, cfg.t_max, cfg.state_dim), "actions": (n, cfg.t_max), "rewards": (n, cfg.t_max),
            "rtg": (n, cfg.t_max), "mask": (n, cfg.t_max), "maze_index": (n,), "path_length": (n,)}
    for name, shape in want.items():
        arr = getattr(t, name)
        if arr.shape != shape:
            raise DataError(f"{path}: {name} has shape {arr.shape}, expected {shape}")
        if arr.dtype.kind not in _DTYPES[name]:
            raise DataError(f"{path}: {name} has dtype {arr.dtype}")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise DataError(f"{path}: {name} has NaN or infinite values")
    if t.actions.min(initial=0) < 0 or t.actions.max(initial=0) >= len(ACTION_NAMES):
        raise DataError(f"{path}: actions outside 0..{len(ACTION_NAMES) - 1}")
    if not (t.maze_index.min(initial=0) >= 0 and t.maze_index.max(initial=0) < cfg.n_mazes):
        raise DataError(f"{path}: maze indices outside 0..{cfg.n_mazes - 1}")
    index = np.concatenate([np.asarray(ds.splits[k]) for k in ("train", "val", "test")])
    if index.dtype.kind not in "iu" or len(index) != n or not np.array_equal(np.sort(index), np.arange(n)):
        raise DataError(f"{path}: the train/val/test split does not index each of its {n} trajectories once")


def load_dataset(path: Path) -> MazeDataset:
    """Read a dataset file written by `save_dataset` and check it (`check_dataset`); anything
    that is not one raises (DataError, or numpy's and zipfile's own errors for broken bytes)."""
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        if not isinstance(meta, dict) or meta.get("format") != DATASET_FORMAT:
            raise DataError(f"{path}: dataset format is not {DATASET_FORMAT}")
        traj = Trajectories(**{k: z[f"traj_{k}"] for k in Trajectories.__dataclass_fields__})
        splits = {k: z[f"split_{k}"] for k in ("train", "val", "test")}
    ds = MazeDataset(config_from_dict(DataConfig, meta["config"]), traj, splits,
                     int(meta["duplicates_removed"]), str(path))
    check_dataset(ds, path)
    return ds


def _why(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0][:160]}" if text else type(exc).__name__


def cache_path(cfg: DataConfig, cache_dir: Path | None = None) -> Path:
    """Where the dataset of cfg is cached: `cache_dir`, else $STRL_CACHE, else ~/.cache/strl."""
    return (cache_dir or default_cache_dir()) / f"maze-{cache_key(cfg)}.npz"


def load_or_build(cfg: DataConfig, cache_dir: Path | None = None, progress: bool = False) -> tuple[MazeDataset, Path]:
    """The cached dataset for cfg, generated and written on first use."""
    path = cache_path(cfg, cache_dir)
    if path.exists():
        try:
            ds = load_dataset(path)
            if ds.config != cfg:
                raise DataError(f"{path}: holds another dataset than its name says")
            return ds, path
        except Exception as exc:  # noqa: BLE001 - truncated, empty, edited, NaN: any broken entry is rebuilt
            print(f"strl: rebuilding the broken dataset cache entry {path} ({_why(exc)})", file=sys.stderr)
            path.unlink(missing_ok=True)
    remove_stale_temps(path, older_than_s=STALE_TEMP_S)
    ds = build_dataset(cfg, progress=progress)
    save_dataset(ds, path)
    return replace(ds, cache_file=str(path)), path


def find_dataset(cfg: DataConfig, recorded: str | None, cache_dir: Path | None = None) -> MazeDataset:
    """The dataset of cfg for a checkpoint: its recorded cache file if that still holds cfg (only
    read, never rewritten: it is not ours to write), else the cache under cache_dir / $STRL_CACHE
    (built there when absent)."""
    if cache_dir is None and recorded and Path(recorded).is_file():
        try:
            ds = load_dataset(Path(recorded))
        except Exception:  # noqa: BLE001 - a broken recorded file is only not used
            ds = None
        if ds is not None and ds.config == cfg:
            return ds
    return load_or_build(cfg, cache_dir)[0]
