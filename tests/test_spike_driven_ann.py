"""The spike-driven STRL's ANN twin (`strl.spike_driven.ANN_TWIN`, registry name "ann-sd"): the
spike-driven architecture with every LIF a ReLU, one pass, the same weights; its op counts are an
ANN's (every Linear d_in x d_out MACs per valid token); `strl-train --model ann --variant
spike-driven` trains it. The family contract (causality, padding, exports refused) is
tests/test_families.py's."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from strl.checkpoint import build_model
from strl.config import ModelConfig
from strl.energy.hooks import count_ops
from strl.families import family_of, run_config
from strl.lif import LIF
from strl.model import ReLUNeuron
from strl.spike_driven import ANN_TWIN, FAMILY, SSA_SCALE, LinearBN, SpikeAttentionCore, SpikeDrivenSTRL

SNN = ModelConfig(d_model=16, n_layers=2, n_heads=2, d_hidden=32, t_steps=3, theta=0.5, variant="spike-driven",
                  max_len=12)
TWIN = replace(SNN, neuron="relu", t_steps=1)


def _inputs(b: int = 3, s: int = 12, pad_from: int | None = None) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    out = {"states": torch.randn(b, s, 2, generator=g), "prev_actions": torch.randint(0, 5, (b, s), generator=g),
           "rtg": torch.randn(b, s, generator=g), "timesteps": torch.arange(s).expand(b, s).clone(),
           "mask": torch.ones(b, s, dtype=torch.bool)}
    if pad_from is not None:
        out["mask"][0, pad_from:] = False
    return out


def _model(cfg: ModelConfig) -> SpikeDrivenSTRL:
    torch.manual_seed(0)
    return build_model(cfg)


def test_twin_is_spike_driven_strl_with_relu_and_one_pass() -> None:
    """The same modules and parameter names as the spiking model, each LIF a ReLU, T_s = 1."""
    twin, snn = _model(TWIN).eval(), _model(SNN)
    assert family_of(TWIN) is ANN_TWIN and family_of(SNN) is FAMILY and isinstance(twin, SpikeDrivenSTRL)
    assert not any(isinstance(m, LIF) for m in twin.modules())
    assert sum(isinstance(m, ReLUNeuron) for m in twin.modules()) == sum(isinstance(m, LIF) for m in snn.modules())
    assert ([(n, p.shape) for n, p in twin.named_parameters()] == [(n, p.shape) for n, p in snn.named_parameters()])
    assert [n for n, _ in twin.named_buffers()] == [n for n, _ in snn.named_buffers()]  # BN statistics too
    twin.load_state_dict(snn.state_dict())  # the spiking model's weights load as they are
    out = twin(**_inputs())
    assert out.shape == (3, 12, 4) and torch.isfinite(out).all()
    assert out.detach().unique().numel() > 1  # real-valued, not constant
    with pytest.raises(ValueError, match="one pass"):
        replace(SNN, neuron="relu")  # t_steps 3
    with pytest.raises(ValueError, match="fixed attention scale"):
        family_of(replace(TWIN, attention_scale="learnable"))
    cfg = run_config("tiny", kind="ann-sd").model
    assert (cfg.kind, cfg.variant, cfg.neuron, cfg.t_steps, cfg.attention_scale) == (
        "strl", "spike-driven", "relu", 1, "fixed")
    assert ANN_TWIN.data_parallel == FAMILY.data_parallel  # BatchNorm statistics per rank, as the spiking model's


def test_batchnorm_folds_into_each_linear_at_inference() -> None:
    """As in the spiking model: in eval each LinearBN is the one folded Linear the exporters write."""
    model = _model(TWIN).train()
    with torch.no_grad():
        for _ in range(3):
            model(**_inputs())  # move the running statistics
    model.eval()
    seen: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
    hooks = [m.register_forward_hook(lambda mod, args, out, n=n: seen.__setitem__(n, (args[0], out)))
             for n, m in model.named_modules() if isinstance(m, LinearBN)]
    with torch.no_grad():
        model(**_inputs())
    for h in hooks:
        h.remove()
    assert len(seen) == 2 * 6
    modules = dict(model.named_modules())
    for name, (x, out) in seen.items():
        torch.testing.assert_close(modules[name].folded_linear()(x), out, rtol=1e-5, atol=1e-5)


def test_the_attention_scale_is_divided_out_by_batchnorm() -> None:
    """ReLU(s A) W_O then BN is ReLU(A) W_O then BN (s > 0): the twin drops Spikformer's scale s.
    In training the two agree but for BN's eps (eps / s^2 without the scale), and so do their
    gradients; at inference once the running statistics have converged to the batch ones."""
    plain = _model(TWIN).train()
    scaled = copy.deepcopy(plain)
    for m in scaled.modules():
        if isinstance(m, SpikeAttentionCore):
            m.register_forward_hook(lambda _m, _i, out: out * SSA_SCALE)
    inputs = _inputs(pad_from=8)
    a, b = plain(**inputs), scaled(**inputs)
    torch.testing.assert_close(a, b, rtol=0, atol=2e-3)
    a.square().mean().backward()
    b.square().mean().backward()
    grads = dict(scaled.named_parameters())
    for name, p in plain.named_parameters():
        torch.testing.assert_close(p.grad, grads[name].grad, rtol=0, atol=1e-2 * float(p.grad.abs().max()) + 1e-6)
    with torch.no_grad():
        for _ in range(150):  # the running statistics converge (momentum 0.1: 0.9^150 ~ 1e-7)
            plain(**inputs), scaled(**inputs)
    plain.eval(), scaled.eval()
    with torch.no_grad():
        torch.testing.assert_close(plain(**inputs), scaled(**inputs), rtol=0, atol=2e-3)


def test_counts_are_an_anns() -> None:
    """No module uncounted, no spikes and no ACs; every Linear counts d_in x d_out MACs per valid token
    (its ANN equivalent always; its own count too but for a token whose input is all zeros, which
    energy.hooks counts as a silent binary token), the attention MACs, no softmax and no scale."""
    model = _model(TWIN).eval()
    inputs = _inputs(pad_from=8)
    tokens = int(inputs["mask"].sum())
    zero_tokens: dict[str, int] = {}
    modules = dict(model.named_modules())
    linears = {n: m for n, m in modules.items() if isinstance(m, LinearBN)
               or isinstance(m, torch.nn.Linear) and not isinstance(modules[n.rpartition(".")[0]], LinearBN)}

    def zeros(name: str, x: torch.Tensor) -> None:
        valid = inputs["mask"].expand(x.shape[:-1])
        zero_tokens[name] = int(((x == 0).all(-1) & valid).sum())

    hooks = [m.register_forward_pre_hook(lambda _m, args, n=n: zeros(n, args[0])) for n, m in linears.items()]
    with torch.no_grad(), count_ops(model) as counts:
        model(**inputs)
    for h in hooks:
        h.remove()
    assert counts.uncounted == {} and counts.tokens == tokens
    assert len(linears) == 2 * 6 + 3  # q, k, v, o, fc1, fc2 per block, the head, embed.state and embed.rtg
    for name, m in linears.items():
        rec = counts.layers[name]
        weight = m.linear.weight if isinstance(m, LinearBN) else m.weight
        d_out, d_in = weight.shape
        assert rec.ann["mac"] == tokens * d_in * d_out, name
        assert rec.ac == 0 and rec.mac == (tokens - zero_tokens[name]) * d_in * d_out, name
    assert sum(zero_tokens.values()) < tokens  # the exception, not the rule
    relus = [n for n, m in modules.items() if isinstance(m, ReLUNeuron)]
    assert len(relus) == 2 * 7 + 1
    width = {n: (TWIN.d_hidden if n.endswith("lif1") else TWIN.d_model) for n in relus}
    assert all(counts.layers[n].kind == "relu" and counts.layers[n].nonlinear == {"relu": tokens * width[n]}
               for n in relus)  # one activation per element of a valid token
    for i in range(TWIN.n_layers):
        core = counts.layers[f"blocks.{i}.core"]
        assert core.ac == 0 and core.mac == core.ann["mac"] > 0 and not core.nonlinear  # no softmax, no scale
    totals = counts.totals()
    assert totals["spikes"] == 0 and set(totals["nonlinear_by_op"]) == {"relu", "mean"}  # mean: the root's, T_s = 1


def test_strl_train_model_ann_variant_spike_driven(tmp_path: Path) -> None:
    """strl-train --model ann --variant spike-driven trains the twin and writes its config."""
    exe = Path(sys.executable).parent
    out = subprocess.run([str(exe / "strl-train"), "--preset", "tiny", "--model", "ann", "--variant", "spike-driven",
                          "--max-steps", "2", "--rollouts", "2", "--rollout-t-max", "10", "--mazes", "40",
                          "--cache-dir", str(tmp_path / "cache"), "--out", str(tmp_path / "twin"), "--format", "json"],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["closed_loop"]["episodes"] == 2
    blob = torch.load(tmp_path / "twin/best.pt", weights_only=True)
    cfg = blob["model_config"]
    assert (cfg["neuron"], cfg["variant"], cfg["t_steps"], cfg["attention_scale"]) == (
        "relu", "spike-driven", 1, "fixed")
