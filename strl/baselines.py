"""Blind baselines for per-step action accuracy (docs/model.md): what a policy gets without
looking at the maze. Fitted on the training split, scored on valid tokens of another split.

- majority: always the most frequent training action.
- repeat: a_{t-1} (at t = 0, the most frequent first action of training).
- table: argmax_a count(a | x, y, a_{t-1}) over training tokens; unseen keys fall back to
  count(a | a_{t-1}), then to the majority action. Ties go to the lowest action index.
"""

from __future__ import annotations

import numpy as np

from strl.trajectories import Trajectories

__all__ = ["blind_baselines", "BASELINES"]

BASELINES = ("majority", "repeat", "table")


def _prev(traj: Trajectories, n_actions: int) -> np.ndarray:
    prev = np.full_like(traj.actions, n_actions)
    prev[:, 1:] = traj.actions[:, :-1]
    return prev


def _keys(traj: Trajectories, n_actions: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, y, prev) per valid token, and the actions."""
    m = traj.mask
    xy = traj.states[..., :2][m].astype(np.int64)
    return xy, _prev(traj, n_actions)[m], traj.actions[m]


def blind_baselines(train: Trajectories, test: Trajectories, n_actions: int = 4) -> dict[str, float]:
    """Accuracy of each blind baseline on `test`'s valid tokens."""
    _, tr_prev, tr_a = _keys(train, n_actions)
    majority = int(np.bincount(tr_a, minlength=n_actions).argmax())
    first = int(np.bincount(train.actions[:, 0][train.mask[:, 0]], minlength=n_actions).argmax())
    xy, prev, actions = _keys(test, n_actions)

    repeat = np.where(prev == n_actions, first, prev)

    tr_xy = _keys(train, n_actions)[0]
    size = int(max(tr_xy.max(), xy.max())) + 1
    def key(p_xy: np.ndarray, p_prev: np.ndarray) -> np.ndarray:
        return (p_xy[:, 1] * size + p_xy[:, 0]) * (n_actions + 1) + p_prev

    counts = np.zeros((size * size * (n_actions + 1), n_actions), np.int64)
    np.add.at(counts, (key(tr_xy, tr_prev), tr_a), 1)
    by_prev = np.zeros((n_actions + 1, n_actions), np.int64)
    np.add.at(by_prev, (tr_prev, tr_a), 1)
    c = counts[key(xy, prev)]
    fallback = np.where(by_prev[prev].sum(1) > 0, by_prev[prev].argmax(1), majority)
    table = np.where(c.sum(1) > 0, c.argmax(1), fallback)

    return {
        "majority": float((actions == majority).mean()),
        "repeat": float((actions == repeat).mean()),
        "table": float((actions == table).mean()),
        "tokens": int(len(actions)),
    }
