"""Evaluation: per-step accuracy, confusion matrix, path fidelity, closed-loop rollouts on grid
mazes, and `evaluate`, the one call every command makes to evaluate a dataset.

Open loop (teacher forcing on expert trajectories): accuracy over valid tokens, the 4x4
confusion matrix (rows = expert action, columns = predicted), and path fidelity, the fraction
of trajectories whose every valid action is predicted right.
Closed loop on grid mazes: the policy drives `strl.maze.MazeEnv` from the start for up to
`t_max` steps (default 200), conditioned on a target return that is stated in the output,
deciding incrementally from cached keys and values where it can (`strl.decode`; `mode="full"`
recomputes the window every step);
success rate, SPL (success weighted by A* length / max(taken, A* length), Anderson et al. 2018)
and the ratio of taken to A* path length on successes. Histories longer than the model's
window keep the last `max_len` steps (`strl.trajectories.PolicyWindow`).

`evaluate(dataset, model, ckpt)` runs the dataset's evaluator under the checkpoint's settings: the
grid mazes' (`evaluate_grid`: test split and grid rollouts) for a `MazeDataset`, else the dataset's
own `evaluate` method (each other data source's dataset class has one; the registry of sources,
`strl.sources.SOURCES`, names them). `grid_summary` gives the grid's rows of the summary table.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from strl.config import DataConfig
from strl.data import MazeDataset, observe
from strl.decode import WindowPolicy
from strl.device import model_device, move_batch
from strl.errors import DataError
from strl.maze import ACTIONS, Maze, MazeEnv, astar
from strl.progress import bar, listening
from strl.trajectories import Normalization, PolicyWindow, Trajectories, iter_batches, model_inputs

__all__ = [
    "masked_loss_and_correct",
    "evaluate_split",
    "RolloutResult",
    "rollout",
    "default_target_return",
    "evaluate_grid",
    "grid_summary",
    "evaluate",
]

_log = logging.getLogger(__name__)  # a line per phase while a command shows progress (strl.progress)


def masked_loss_and_correct(logits: torch.Tensor, actions: torch.Tensor,
                            mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean cross-entropy over valid tokens (paper eq. 17, averaged) and the correct-token count."""
    loss = F.cross_entropy(logits[mask], actions[mask])
    correct = (logits.argmax(-1) == actions)[mask].sum()
    return loss, correct


@torch.inference_mode()
def evaluate_split(model: nn.Module, traj: Trajectories, norm: Normalization, n_actions: int = 4,
                   batch_size: int = 256) -> dict:
    """Loss, accuracy, confusion matrix and path fidelity over a split (batches computed on the
    model's device; the numbers come back as Python values)."""
    model.eval()
    device = model_device(model)
    confusion = torch.zeros(n_actions, n_actions, dtype=torch.long, device=device)
    loss_sum, tokens, perfect = 0.0, 0, 0
    for b in iter_batches(traj, norm, n_actions, batch_size):
        b = move_batch(b, device)
        logits = model(*model_inputs(b))
        m, a, p = b["mask"], b["actions"], logits.argmax(-1)
        loss_sum += float(F.cross_entropy(logits[m], a[m], reduction="sum"))
        tokens += int(m.sum())
        confusion += torch.bincount(a[m] * n_actions + p[m], minlength=n_actions**2).reshape(n_actions, n_actions)
        perfect += int(((p == a) | ~m).all(1).sum())
    return {
        "loss": loss_sum / max(tokens, 1),
        "accuracy": float(confusion.trace()) / max(tokens, 1),
        "confusion": confusion.tolist(),
        "path_fidelity": perfect / max(len(traj), 1),
        "tokens": tokens,
        "trajectories": len(traj),
    }


def default_target_return(train: Trajectories) -> float:
    """Median initial return-to-go G_1 of the training split (the conditioning used by default)."""
    return float(np.median(train.rtg[:, 0]))


@dataclass(frozen=True)
class RolloutResult:
    success_rate: float
    spl: float
    path_length_ratio: float | None  # mean taken / A* length over successful episodes
    episodes: int
    t_max: int
    target_return: float
    decoding: str = "full"  # "incremental" when strl.decode served the steps that fit max_len
    decoding_check: dict | None = None  # mode "check": incremental against full, per step (strl.decode)

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@torch.inference_mode()
def rollout(model: nn.Module, mazes: list[Maze], norm: Normalization, data_cfg: DataConfig, target_return: float,
            t_max: int = 200, max_len: int = 100, mode: str = "incremental") -> RolloutResult:
    """Run the policy greedily on each maze's MazeEnv in lockstep; G_{t+1} = G_t - r_t.
    `mode`: "incremental" (causal models decide from caches while the history fits max_len) or "full"."""
    model.eval()
    n = len(mazes)
    if n == 0:  # --rollouts 0: no closed loop (its rate reads 0 of 0 episodes)
        return RolloutResult(0.0, 0.0, None, 0, t_max, float(target_return), "full")
    envs = [MazeEnv(m, data_cfg.step_reward, data_cfg.goal_reward) for m in mazes]
    window = PolicyWindow(n, t_max, data_cfg.state_dim, len(ACTIONS))
    policy = WindowPolicy(model, window, norm, max_len, mode)
    done_at = np.full(n, -1)
    g = np.full(n, target_return, np.float32)
    steps = bar(total=t_max, desc="closed loop", unit="step", enabled=listening())  # while a command shows progress
    for t in range(t_max):
        window.observe(t, np.array([observe(e.maze.grid, *e.pos, data_cfg.obs) for e in envs],
                                   np.float32).reshape(n, -1), g)
        active = np.flatnonzero(done_at < 0)  # finished episodes are not run again
        actions = policy.logits(t, active).argmax(-1).cpu().numpy()
        for i, a in zip(active.tolist(), actions.tolist()):
            _, reward, done = envs[i].step(a)
            g[i] -= reward
            if done:
                done_at[i] = t + 1
        window.act(t, active, actions)
        steps.update(1)
        if (done_at >= 0).all():
            break
    steps.close()
    optimal = np.array([len(astar(m)) - 1 for m in mazes], dtype=np.float64)
    success = done_at >= 0
    taken = np.where(success, done_at, 0).astype(np.float64)
    spl = float(np.mean(np.where(success, optimal / np.maximum(taken, optimal), 0.0)))
    ratio = float(np.mean(taken[success] / optimal[success])) if success.any() else None
    return RolloutResult(float(success.mean()), spl, ratio, n, t_max, float(target_return),
                         "incremental" if policy.incremental else "full", policy.check if mode == "check" else None)


def evaluate_grid(ds: MazeDataset, model: nn.Module, ckpt: Any, target_return: float | None = None,
                  split: str | None = None,
                  mode: str = "incremental") -> dict[str, Any]:
    """A split (default test) and closed-loop rollouts on its first `rollouts` mazes."""
    tc, mc = ckpt.train_config, ckpt.model_config
    traj = ds.split(split or ds.held_out)
    _log.info(f"{split or ds.held_out} split: {len(traj)} trajectories")
    test = evaluate_split(model, traj, ckpt.normalization, mc.n_actions, tc.eval_batch_size)
    mazes = [ds.maze(i) for i in traj.maze_index[: tc.rollouts]]
    target = default_target_return(ds.split("train")) if target_return is None else target_return
    _log.info(f"closed loop: {len(mazes)} episodes of up to {tc.rollout_t_max} steps ({mode} decoding)")
    closed = rollout(model, mazes, ckpt.normalization, ds.config, target, tc.rollout_t_max, mc.max_len, mode)
    return {"test": test, "closed_loop": closed.to_dict()}


def grid_summary(name: str, metrics: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """The summary table of grid-maze metrics: [(title, row)] (what strl-train and strl-eval print)."""
    t, c = metrics.get("test", {}), metrics.get("closed_loop", {})
    return [("test and closed loop", {
        "model": name, "test_loss": t.get("loss"), "test_accuracy": t.get("accuracy"),
        "path_fidelity": t.get("path_fidelity"),
        "success_rate": c.get("success_rate"), "spl": c.get("spl"), "length_ratio": c.get("path_length_ratio"),
        "rollout_t_max": c.get("t_max"), "target_return": c.get("target_return"),
    })]


def evaluate(dataset: Any, model: nn.Module, ckpt: Any, target_return: float | None = None, split: str | None = None,
             rollout_mode: str = "incremental") -> dict[str, Any]:
    """The dataset's evaluation of model under ckpt's train and model configs, on `split` (default:
    the dataset's held-out split), closed loops decoded by `rollout_mode` (see the module doc)."""
    if isinstance(dataset, MazeDataset):
        return evaluate_grid(dataset, model, ckpt, target_return, split, rollout_mode)
    own = getattr(type(dataset), "evaluate", None)
    if not callable(own):
        raise DataError(f"no evaluator for dataset {getattr(dataset, 'name', type(dataset).__name__)!r}: "
                        "its class has no evaluate method (see strl.sources)")
    return own(dataset, model, ckpt, target_return, split, rollout_mode)
