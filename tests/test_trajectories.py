"""strl.trajectories: returns-to-go, batches, the one batch iterator and the closed-loop policy window."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from strl.data import MazeDataset
from strl.errors import ConfigError
from strl.trajectories import PolicyWindow, Trajectories, concat, iter_batches, returns_to_go, to_batch


def test_iter_batches_equals_hand_cut_trimmed_batches(dataset: MazeDataset) -> None:
    traj, norm = dataset.split("train"), dataset.normalization()
    order = np.random.default_rng(0).permutation(len(traj))
    got = list(iter_batches(traj, norm, 4, 7, order=order, limit=20))
    assert [len(b["mask"]) for b in got] == [7, 7, 6]
    for k, b in enumerate(got):
        full = to_batch(traj.subset(order[k * 7 : min((k + 1) * 7, 20)]), norm, 4)
        s = int(full["mask"].sum(1).max())
        assert b["mask"].shape[1] == s and b["mask"][:, -1].any()  # trailing all-padding positions dropped
        for key in full:
            assert torch.equal(b[key], full[key][:, :s])
    with pytest.raises(ConfigError, match="batch size"):
        next(iter_batches(traj, norm, 4, 0))


def test_concat_refuses_different_shapes(dataset: MazeDataset) -> None:
    a = dataset.split("val")
    assert len(concat([a, a])) == 2 * len(a)
    with pytest.raises(ValueError, match="differ"):
        concat([a, Trajectories.empty(1, 5, 2)])


def test_policy_window_keeps_the_last_max_len_steps_with_absolute_timesteps(dataset: MazeDataset) -> None:
    norm = dataset.normalization()
    w = PolicyWindow(episodes=2, t_max=6, state_dim=2, n_actions=4)
    for t in range(5):
        w.observe(t, np.full((2, 2), t, np.float32), np.full(2, -0.1 * t, np.float32))
        w.act(t, np.arange(2), np.array([t % 4, (t + 1) % 4]))
    states, prev, rtg, timesteps, mask = w.inputs(4, np.array([1]), norm, max_len=3)
    assert timesteps.tolist() == [[2, 3, 4]] and mask.all() and states.shape == (1, 3, 2)
    assert prev.tolist() == [[2, 3, 0]]  # a_{t-1} of episode 1 at t = 2, 3, 4
    assert np.allclose(rtg.numpy(), norm.apply_rtg(np.array([[-0.2, -0.3, -0.4]])))
    assert np.allclose(states.numpy(), norm.apply(np.array([[[2, 2], [3, 3], [4, 4]]], np.float32)))
    _, prev0, *_ = w.inputs(0, np.arange(2), norm, max_len=3)
    assert prev0.tolist() == [[4], [4]]  # a_0 is the dummy index |A|


def test_returns_to_go_hand_worked() -> None:
    r = np.array([-0.1, -0.1, -0.1 + 1.0], dtype=np.float32)
    assert np.allclose(returns_to_go(r), [0.7, 0.8, 0.9])


def test_batch_prev_actions_and_mask(dataset: MazeDataset) -> None:
    traj = dataset.split("test")
    b = to_batch(traj, dataset.normalization(), 4)
    assert (b["prev_actions"][:, 0] == 4).all()  # dummy a_0
    assert (b["prev_actions"][:, 1:][b["mask"][:, 1:]] == b["actions"][:, :-1][b["mask"][:, 1:]]).all()
    assert b["states"].dtype == b["rtg"].dtype
    assert np.allclose(b["rtg"].numpy(), traj.rtg / dataset.config.rtg_scale)  # G / rtg_scale before W_r
    assert b["mask"].sum() == int(traj.mask.sum())
