from __future__ import annotations

import numpy as np
import pytest

from strl.baselines import blind_baselines
from strl.data import MazeDataset
from strl.trajectories import Trajectories


def _traj(paths: list[list[tuple[int, int, int]]], t: int = 4) -> Trajectories:
    """Trajectories from lists of (x, y, action)."""
    n = len(paths)
    states = np.zeros((n, t, 2), np.float32)
    actions = np.zeros((n, t), np.int64)
    mask = np.zeros((n, t), bool)
    for i, p in enumerate(paths):
        for k, (x, y, a) in enumerate(p):
            states[i, k] = (x, y)
            actions[i, k] = a
            mask[i, k] = True
    z = np.zeros((n, t), np.float32)
    return Trajectories(states, actions, z, z, mask, np.arange(n), mask.sum(1))


def test_hand_made_dataset() -> None:
    # training: right, right, down from (0,1); and right, down, down from (0,1)
    train = _traj([[(0, 1, 1), (1, 1, 1), (2, 1, 3)], [(0, 1, 1), (1, 1, 3), (1, 2, 3)]])
    # test tokens: (0,1,prev=none)->1, (1,1,prev=1)->3, (1,2,prev=3)->3, (5,5,prev=3)->0
    test = _traj([[(0, 1, 1), (1, 1, 3), (1, 2, 3), (5, 5, 0)]])
    out = blind_baselines(train, test)
    assert out["tokens"] == 4
    # majority: training actions 1,1,3,1,3,3 -> tie 3 vs 3: lowest index = 1; test hits tokens 0 -> 1/4
    assert out["majority"] == pytest.approx(1 / 4)
    # repeat: first action 1 (hit), prev 1 -> 1 (miss, truth 3), prev 3 -> 3 (hit), prev 3 -> 3 (miss) = 2/4
    assert out["repeat"] == pytest.approx(2 / 4)
    # table: (0,1,none)->1 hit; (1,1,1): counts a=1 once, a=3 once -> tie -> 1, miss;
    # (1,2,3)->3 hit; (5,5,3) unseen -> P(a|prev=3): a=3 twice -> 3, miss (truth 0) = 2/4
    assert out["table"] == pytest.approx(2 / 4)


def test_on_maze_data_ordering(dataset: MazeDataset) -> None:
    out = blind_baselines(dataset.split("train"), dataset.split("test"))
    assert 0.0 < out["majority"] <= out["table"] <= 1.0
    assert out["repeat"] > out["majority"]  # corridors make the previous action a strong guess
