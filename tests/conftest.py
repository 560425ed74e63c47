"""Small, fresh fixtures shared by the tests."""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import pytest
from hypothesis import settings

from strl.config import DataConfig, ModelConfig, TrainConfig, get_preset
from strl.data import MazeDataset, build_dataset

# Property tests draw the same examples on every run (derandomize): a failure in CI reruns to the same
# example; STRL_HYPOTHESIS=explore draws new ones each run (how the fuzz tests look for new crashes).
settings.register_profile("repeatable", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile("explore" if os.environ.get("STRL_HYPOTHESIS") == "explore" else "repeatable")


@pytest.fixture(scope="session")
def data_cfg() -> DataConfig:
    return DataConfig(n_mazes=60, seed=3)


@pytest.fixture(scope="session")
def dataset(data_cfg: DataConfig) -> MazeDataset:
    return build_dataset(data_cfg, workers=1)


@pytest.fixture(scope="session")
def short_dataset() -> MazeDataset:
    """60 mazes truncated at 30 steps: for tests that train several models."""
    return build_dataset(DataConfig(n_mazes=60, seed=3, t_max=30), workers=1)


@pytest.fixture()
def model_cfg() -> ModelConfig:
    return replace(get_preset("tiny").model, d_model=16, n_layers=2, n_heads=2, d_hidden=32, t_steps=2)


@pytest.fixture()
def train_cfg() -> TrainConfig:
    return TrainConfig(epochs=2, batch_size=8, max_steps=4, rollouts=4, rollout_t_max=30, eval_batch_size=64)


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory: pytest.TempPathFactory, dataset: MazeDataset) -> Path:
    """A tiny STRL trained for a few steps; returns the run folder (best.pt, last.pt, metrics)."""
    from strl.train import train

    cfg = replace(get_preset("tiny").model, d_model=16, n_layers=2, n_heads=2, d_hidden=32, t_steps=2)
    out = tmp_path_factory.mktemp("run")
    train(cfg, dataset.config, TrainConfig(epochs=1, batch_size=8, max_steps=3, rollouts=3, rollout_t_max=20), out,
          dataset=dataset, progress=False)
    return out


@pytest.fixture(scope="session")
def trained_twin_run(tmp_path_factory: pytest.TempPathFactory, dataset: MazeDataset) -> Path:
    """trained_run's ANN twin (each LIF a ReLU, one pass) trained for a few steps; returns the run folder."""
    from strl.train import train

    cfg = replace(get_preset("tiny").model, d_model=16, n_layers=2, n_heads=2, d_hidden=32, t_steps=1, neuron="relu")
    out = tmp_path_factory.mktemp("twin-run")
    train(cfg, dataset.config, TrainConfig(epochs=1, batch_size=8, max_steps=3, rollouts=3, rollout_t_max=20), out,
          dataset=dataset, progress=False)
    return out


@pytest.fixture(scope="session")
def trained_sd_run(tmp_path_factory: pytest.TempPathFactory, dataset: MazeDataset) -> Path:
    """A tiny spike-driven STRL (strl/spike_driven.py) trained for a few steps; returns the run folder."""
    from strl.train import train

    cfg = replace(get_preset("tiny").model, d_model=16, n_layers=2, n_heads=2, d_hidden=32, t_steps=2,
                  variant="spike-driven",
                  attention_scale="fixed")
    out = tmp_path_factory.mktemp("sd-run")
    train(cfg, dataset.config, TrainConfig(epochs=1, batch_size=8, max_steps=3, rollouts=3, rollout_t_max=20), out,
          dataset=dataset, progress=False)
    return out


@pytest.fixture(scope="session")
def compiler() -> None:
    """Skip where TorchInductor cannot compile here (no C++ compiler): the compiled LIF kernel and
    the fused training step need it."""
    import torch

    try:
        torch.compile(lambda x: x * 2.0 + 1.0, dynamic=True)(torch.ones(3))
    except Exception as exc:  # noqa: BLE001 - any failure means: nothing compiles on this machine
        pytest.skip(f"torch.compile does not work here: {type(exc).__name__}")
