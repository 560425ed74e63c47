"""Incremental causal decoding (strl.decode) against the full-window recompute, on real rollouts."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import replace

import pytest
import torch

from strl.config import ModelConfig
from strl.data import MazeDataset
from strl.decode import WindowPolicy, decoder_for
from strl.dt import DecisionTransformer
from strl.errors import ConfigError
from strl.evaluate import rollout
from strl.model import STRL
from strl.spike_driven import SpikeDrivenDecoder, SpikeDrivenSTRL
from strl.trajectories import PolicyWindow


def _model(model_cfg: ModelConfig, dataset: MazeDataset, kind: str, **over: object) -> torch.nn.Module:
    # theta 0.3: an untrained STRL then spikes in every layer, so the caches carry information;
    # kind "ann": STRL's ANN twin (ReLU, one pass: its cached K, V are real)
    twin = {"kind": "strl", "neuron": "relu", "t_steps": 1} if kind == "ann" else {"kind": kind}
    cfg = replace(model_cfg, state_dim=dataset.state_dim, theta=0.3 if kind == "strl"
                  else model_cfg.theta, **twin, **over)
    torch.manual_seed(5)
    return (STRL if cfg.kind == "strl" else DecisionTransformer)(cfg)


def _check(model: torch.nn.Module, dataset: MazeDataset, t_max: int, mazes: int = 6) -> dict:
    res = rollout(model, [dataset.maze(i) for i in range(mazes)], dataset.normalization(), dataset.config,
                  target_return=-20.0, t_max=t_max, max_len=model.cfg.max_len, mode="check")
    assert res.decoding == "full" and res.decoding_check is not None
    return res.decoding_check


@pytest.mark.parametrize("kind", ["strl", "dt", "ann"])
def test_incremental_matches_the_recompute_on_every_step(model_cfg: ModelConfig,
                                                         dataset: MazeDataset, kind: str) -> None:
    check = _check(_model(model_cfg, dataset, kind, max_len=40), dataset, t_max=40)
    assert check["steps"] == 40  # every step of the rollout was decoded both ways
    assert check["action_mismatches"] == 0
    assert check["max_abs_diff"] < 1e-5  # float rounding at most (bitwise: the next test)


@pytest.mark.parametrize("kind", ["strl", "dt"])
def test_past_max_len_the_window_slides_and_is_recomputed(model_cfg: ModelConfig,
                                                          dataset: MazeDataset, kind: str) -> None:
    model = _model(model_cfg, dataset, kind, max_len=8)
    check = _check(model, dataset, t_max=30)
    assert check["steps"] == 8 and check["action_mismatches"] == 0
    full = rollout(model, [dataset.maze(i) for i in range(6)], dataset.normalization(), dataset.config,
                   -20.0, 30, 8, "full")
    fast = rollout(model, [dataset.maze(i) for i in range(6)], dataset.normalization(), dataset.config, -20.0, 30, 8)
    assert fast.decoding == "incremental" and full.decoding == "full"
    assert (fast.success_rate, fast.spl, fast.path_length_ratio) == (full.success_rate, full.spl,
                                                                     full.path_length_ratio)


_STRICT = """
import json, torch
from dataclasses import replace
from strl.config import DataConfig, get_preset
from strl.data import build_dataset
from strl.evaluate import rollout
from strl.model import STRL
from strl.spike_driven import SpikeDrivenDecoder, SpikeDrivenSTRL
ds = build_dataset(DataConfig(n_mazes=20, seed=3), workers=1)
torch.manual_seed(5)
model = STRL(replace(get_preset("tiny").model, state_dim=ds.state_dim, theta=0.3, max_len=60))
res = rollout(model, [ds.maze(i) for i in range(4)], ds.normalization(), ds.config, -20.0, 60, 60, "check")
print(json.dumps(res.decoding_check))
"""


@pytest.mark.skipif(not torch.backends.mkl.is_available(), reason="strict CNR is an MKL mode")
def test_strl_is_bitwise_exact_under_strict_cnr() -> None:
    """With MKL's strict reproducibility mode a product's row no longer depends on the row count,
    and the incremental STRL's logits equal the recompute's bit for bit (strl.decode docstring)."""
    env = {**os.environ, "MKL_CBWR": "AUTO,STRICT"}
    out = subprocess.run([sys.executable, "-c", _STRICT], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    check = json.loads(out.stdout.strip().splitlines()[-1])
    assert check["steps"] == 60 and check["unequal_steps"] == 0, check


def test_bidirectional_models_recompute(model_cfg: ModelConfig, dataset: MazeDataset) -> None:
    model = _model(model_cfg, dataset, "strl", attention="bidirectional", max_len=40)
    assert decoder_for(model, 3) is None
    res = rollout(model, [dataset.maze(i) for i in range(3)], dataset.normalization(), dataset.config, -20.0, 10, 40)
    assert res.decoding == "full"


def test_unknown_mode_is_refused(model_cfg: ModelConfig, dataset: MazeDataset) -> None:
    window = PolicyWindow(2, 10, dataset.state_dim, 4)
    with pytest.raises(ConfigError, match="rollout mode"):
        WindowPolicy(_model(model_cfg, dataset, "strl"), window, dataset.normalization(), 10, "fast")


# --- the spike-driven STRL: running sums of k_j^T v_j, constant time per step ---------------------
def _spike_driven(model_cfg: ModelConfig, dataset: MazeDataset, **over: object) -> SpikeDrivenSTRL:
    # theta 0.3: the untrained model then fires in every layer, attention's LIF included
    cfg = replace(model_cfg, state_dim=dataset.state_dim, variant="spike-driven", theta=0.3, **over)
    torch.manual_seed(5)
    return SpikeDrivenSTRL(cfg).eval()


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_spike_driven_running_sums_equal_the_recompute_bit_for_bit(model_cfg: ModelConfig, dataset: MazeDataset,
                                                                    precision: str) -> None:
    """Integer coincidence counts: the decoder's logits equal the full recompute's with torch.equal
    on every step, in fp32 and under bf16 autocast, whatever the BLAS does."""
    model = _spike_driven(model_cfg, dataset, max_len=40)
    assert isinstance(decoder_for(model, 2), SpikeDrivenDecoder)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
        check = _check(model, dataset, t_max=40)
    assert check == {"steps": 40, "unequal_steps": 0, "action_mismatches": 0, "max_abs_diff": 0.0}


def test_spike_driven_closed_loop_decodes_incrementally_and_slides_past_max_len(model_cfg: ModelConfig,
                                                                               dataset: MazeDataset) -> None:
    model = _spike_driven(model_cfg, dataset, max_len=8)
    assert _check(model, dataset, t_max=30)["steps"] == 8  # past max_len the window slides: recomputed
    mazes = [dataset.maze(i) for i in range(6)]
    full = rollout(model, mazes, dataset.normalization(), dataset.config, -20.0, 30, 8, "full")
    fast = rollout(model, mazes, dataset.normalization(), dataset.config, -20.0, 30, 8)
    assert fast.decoding == "incremental" and full.decoding == "full"
    assert (fast.success_rate, fast.spl, fast.path_length_ratio) == (full.success_rate, full.spl,
                                                                     full.path_length_ratio)


def test_spike_driven_decoder_state_is_constant_and_steps_in_order(model_cfg: ModelConfig,
                                                                   dataset: MazeDataset) -> None:
    """One (d_h x d_h) sum per block, micro-step, episode and head, whatever the position; an episode
    stepped out of order is refused (its sum would hold the wrong tokens)."""
    model = _spike_driven(model_cfg, dataset, max_len=40)
    dec = decoder_for(model, 3)
    cfg = model.cfg
    d_h = cfg.d_model // cfg.n_heads
    assert [tuple(s.shape) for s in dec.sums] == [(cfg.t_steps, 3, cfg.n_heads, d_h, d_h)] * cfg.n_layers
    window = PolicyWindow(3, 40, dataset.state_dim, 4)
    rows = torch.arange(3)
    inputs = window.inputs(0, rows.numpy(), dataset.normalization(), 1)[:4]
    dec.step(0, rows, *inputs)
    with pytest.raises(ConfigError, match="once per position in order"):
        dec.step(0, rows, *inputs)
    with pytest.raises(ConfigError, match="once per position in order"):
        dec.step(2, rows, *inputs)
    twin = replace(cfg, neuron="relu", t_steps=1)
    assert decoder_for(SpikeDrivenSTRL(twin), 3) is None  # real-valued sums: the twin recomputes
    assert decoder_for(SpikeDrivenSTRL(replace(cfg, attention="bidirectional")), 3) is None
