"""Evaluation: per-step accuracy, confusion matrix, path fidelity, and closed-loop rollouts.

Open loop (teacher forcing on expert trajectories): accuracy over valid tokens, the 4x4
confusion matrix (rows = expert action, columns = predicted), and path fidelity, the fraction
of trajectories whose every valid action is predicted right.
Closed loop: the policy drives the maze itself from the start for up to `t_max` steps
(default 200), conditioned on a target return that is stated in the output; success rate, SPL
(success weighted by A* length / max(taken, A* length), Anderson et al. 2018) and the ratio of
taken to A* path length on successes. Histories longer than the model's window keep the last
`max_len` steps (timesteps stay absolute), as the Decision Transformer does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from strl.config import DataConfig
from strl.data import Normalization, Trajectories, observe, to_batch
from strl.maze import ACTIONS, Maze, astar

__all__ = ["masked_loss_and_correct", "evaluate_split", "RolloutResult", "rollout", "default_target_return"]


def masked_loss_and_correct(logits: torch.Tensor, actions: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean cross-entropy over valid tokens (paper eq. 17, averaged) and the correct-token count."""
    loss = F.cross_entropy(logits[mask], actions[mask])
    correct = (logits.argmax(-1) == actions)[mask].sum()
    return loss, correct


def _trim(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Drop trailing positions that are padding in every row (masked anyway; saves compute)."""
    s = int(batch["mask"].sum(1).max())
    return {k: v[:, :s] for k, v in batch.items()}


@torch.no_grad()
def evaluate_split(model: nn.Module, traj: Trajectories, norm: Normalization, n_actions: int = 4, batch_size: int = 256) -> dict:
    """Loss, accuracy, confusion matrix and path fidelity over a split."""
    model.eval()
    confusion = torch.zeros(n_actions, n_actions, dtype=torch.long)
    loss_sum, tokens, perfect = 0.0, 0, 0
    for start in range(0, len(traj), batch_size):
        b = _trim(to_batch(traj.subset(np.arange(start, min(start + batch_size, len(traj)))), norm, n_actions))
        logits = model(b["states"], b["prev_actions"], b["rtg"], b["timesteps"], b["mask"])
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

    def to_dict(self) -> dict:
        return dict(self.__dict__)


@torch.no_grad()
def rollout(model: nn.Module, mazes: list[Maze], norm: Normalization, data_cfg: DataConfig, target_return: float, t_max: int = 200, max_len: int = 100) -> RolloutResult:
    """Run the policy greedily on each maze in lockstep; rewards as in MazeEnv."""
    model.eval()
    n, n_actions = len(mazes), len(ACTIONS)
    pos = [m.start for m in mazes]
    states = np.zeros((n, t_max, data_cfg.state_dim), np.float32)
    prev = np.full((n, t_max), n_actions, np.int64)
    rtg = np.zeros((n, t_max), np.float32)
    done_at = np.full(n, -1)
    g = np.full(n, target_return, np.float32)
    for t in range(t_max):
        for i, m in enumerate(mazes):
            states[i, t] = observe(m.grid, *pos[i], data_cfg.obs)
        rtg[:, t] = g
        lo = max(0, t + 1 - max_len)
        active = np.flatnonzero(done_at < 0)  # finished episodes are not run again
        logits = model(
            torch.from_numpy(norm.apply(states[active, lo : t + 1])),
            torch.from_numpy(prev[active, lo : t + 1]),
            torch.from_numpy(norm.apply_rtg(rtg[active, lo : t + 1])),
            torch.arange(lo, t + 1).expand(len(active), t + 1 - lo),
            torch.ones(len(active), t + 1 - lo, dtype=torch.bool),
        )
        for i, a in zip(active.tolist(), logits[:, -1].argmax(-1).tolist()):
            m = mazes[i]
            dx, dy = ACTIONS[a]
            if m.is_free(pos[i][0] + dx, pos[i][1] + dy):
                pos[i] = (pos[i][0] + dx, pos[i][1] + dy)
            g[i] -= data_cfg.step_reward  # G_{t+1} = G_t - r_t
            if pos[i] == m.goal:
                g[i] -= data_cfg.goal_reward
                done_at[i] = t + 1
            if t + 1 < t_max:
                prev[i, t + 1] = a
        if (done_at >= 0).all():
            break
    optimal = np.array([len(astar(m)) - 1 for m in mazes], dtype=np.float64)
    success = done_at >= 0
    taken = np.where(success, done_at, 0).astype(np.float64)
    spl = float(np.mean(np.where(success, optimal / np.maximum(taken, optimal), 0.0))) if n else 0.0
    ratio = float(np.mean(taken[success] / optimal[success])) if success.any() else None
    return RolloutResult(float(success.mean()) if n else 0.0, spl, ratio, n, t_max, float(target_return))
