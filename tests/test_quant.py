"""The equal-bit QNN twin (strl.quant): K-bit inputs at every Linear, W-bit weights per output
channel, straight-through gradients, frozen ranges at eval, checkpoints, strl-train and the op counts."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from torch.nn import functional as F

from strl.checkpoint import build_model, load_checkpoint, save_checkpoint
from strl.cli import train_main
from strl.config import DataConfig, ModelConfig, TrainConfig, config_from_dict, get_preset, to_dict
from strl.energy.hooks import count_ops
from strl.energy.report import HIDDEN_KINDS
from strl.errors import ConfigError
from strl.families import FAMILIES, family_of
from strl.quant import QuantLinear, QuantLinearBN, equal_bits, quantize_linears, quantize_weight
from strl.spike_driven import LinearBN
from strl.trajectories import Normalization

FLOAT = ModelConfig(d_model=16, n_layers=2, n_heads=2, d_hidden=32, t_steps=1, max_len=12, neuron="relu")
K, W = 3, 4
QNN = replace(FLOAT, act_bits=K, weight_bits=W)


def _inputs(b: int = 3, s: int = 12, seed: int = 0, lo: float | None = None) -> dict[str, torch.Tensor]:
    """A batch of model inputs; `lo`: states and returns uniform in [lo, lo + 1] instead of normal."""
    g = torch.Generator().manual_seed(seed)
    if lo is None:
        states, rtg = torch.randn(b, s, 2, generator=g), torch.randn(b, s, generator=g)
    else:
        states, rtg = lo + torch.rand(b, s, 2, generator=g), lo + torch.rand(b, s, generator=g)
    return {"states": states, "prev_actions": torch.randint(0, 5, (b, s), generator=g), "rtg": rtg,
            "timesteps": torch.arange(s).expand(b, s).clone(), "mask": torch.ones(b, s, dtype=torch.bool)}


def _model(cfg: ModelConfig = QNN) -> torch.nn.Module:
    torch.manual_seed(0)
    return build_model(cfg)


def _trained(cfg: ModelConfig = QNN, steps: int = 30) -> tuple[torch.nn.Module, list[float]]:
    """The model after `steps` AdamW steps on one fixed batch (random targets), and the losses."""
    model = _model(cfg).train()
    batch, target = _inputs(), torch.randint(0, 4, (3, 12), generator=torch.Generator().manual_seed(1))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(steps):
        loss = F.cross_entropy(model(**batch).flatten(0, 1), target.flatten())
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return model, losses


def _quantised_inputs(model: torch.nn.Module, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Each QuantLinear's quantised input of one forward call, checked to be what it multiplied."""
    seen: dict[str, torch.Tensor] = {}

    def hook(name: str):
        def record(mod: QuantLinear, args: tuple, out: torch.Tensor) -> None:
            xq = mod.quantize_input(args[0]).detach()
            assert torch.equal(out, F.linear(xq, mod.quantized_weight(), mod.bias)), name
            seen[name] = xq
        return record

    handles = [m.register_forward_hook(hook(n)) for n, m in model.named_modules() if isinstance(m, QuantLinear)]
    with torch.no_grad():
        model(**batch)
    for h in handles:
        h.remove()
    return seen


def test_every_linear_is_quantised_at_its_float_twins_path() -> None:
    qnn, twin = _model(), _model(FLOAT)
    linears = {n for n, m in twin.named_modules() if type(m) is torch.nn.Linear}
    assert linears and {n for n, m in qnn.named_modules() if isinstance(m, QuantLinear)} == linears
    assert not any(type(m) is torch.nn.Linear for m in qnn.modules())
    assert "head" in linears and {"embed.state", "embed.rtg"} <= linears
    extra = set(qnn.state_dict()) - set(twin.state_dict())
    assert set(twin.state_dict()) <= set(qnn.state_dict())
    assert extra == {f"{n}.{b}" for n in linears for b in ("act_min", "act_max", "act_updates")}
    for name, p in twin.state_dict().items():  # the same initial weights: QuantLinear takes the Linear's
        assert torch.equal(qnn.state_dict()[name], p), name
    assert family_of(QNN) is FAMILIES["ann"] and FAMILIES["ann"].layers(QNN) == FAMILIES["ann"].layers(FLOAT)


def test_linear_inputs_take_at_most_2_to_the_k_values_after_training() -> None:
    """The issue's acceptance test: over a batch, every Linear input of the trained QNN takes at
    most 2^K distinct values per layer, in eval (frozen ranges) and in training mode."""
    model, _ = _trained()
    for mode in ("eval", "train"):
        getattr(model, mode)()
        seen = _quantised_inputs(model, _inputs(b=8, seed=7))
        assert len(seen) == 15  # W_s, W_r, 2 x (q, k, v, o, fc1, fc2), head
        for name, xq in seen.items():
            levels = xq.unique().numel()
            assert 2 <= levels <= 2 ** K, (mode, name, levels)
    ranges = {n: (float(m.act_min), float(m.act_max)) for n, m in model.named_modules() if isinstance(m, QuantLinear)}
    assert ranges["blocks.0.attn.q_proj"][0] >= 0.0 > ranges["embed.rtg"][0]  # unsigned after a ReLU; signed returns
    xq = _quantised_inputs(model.eval(), _inputs(b=8, seed=7))["blocks.0.mlp.fc2"]  # reads a ReLU: unsigned levels
    assert float(xq.min()) == 0.0


@pytest.mark.parametrize("bits", [2, W, 8])
def test_weights_take_at_most_2_to_the_w_values_per_output_channel(bits: int) -> None:
    model, _ = _trained(replace(QNN, weight_bits=bits), steps=3)
    for name, m in model.named_modules():
        if isinstance(m, QuantLinear):
            wq = m.quantized_weight().detach()
            assert wq.shape == m.weight.shape
            for row in wq:
                assert row.unique().numel() <= 2 ** bits - 1, name  # symmetric: -(2^(W-1) - 1) .. 2^(W-1) - 1
            scale = m.weight.detach().abs().amax(1, keepdim=True) / (2 ** (bits - 1) - 1)
            assert torch.allclose(wq / scale, (wq / scale).round(), atol=1e-4)


def test_straight_through_gradients_reach_every_weight_and_training_reduces_the_loss() -> None:
    model = _model().train()
    loss = model(**_inputs()).square().mean()
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    for name, m in model.named_modules():
        if isinstance(m, QuantLinear):
            assert m.weight.grad.abs().sum() > 0, name
    _, losses = _trained()
    assert losses[-1] < 0.7 * losses[0], losses


def test_eval_freezes_the_ranges_deterministic_causal_and_padding_blind() -> None:
    model, _ = _trained(steps=5)
    model.eval()
    state = {k: v.clone() for k, v in model.state_dict().items()}
    base = _inputs(seed=3)
    ref = model(**base)
    assert torch.equal(model(**base), ref)
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in state.items())  # nothing observed in eval
    changed = {k: v.clone() for k, v in base.items()}
    changed["states"][:, 6:] += 5.0
    out = model(**changed)
    assert torch.equal(out[:, :6], ref[:, :6]) and not torch.equal(out[:, 6:], ref[:, 6:])
    model.train()
    model(**base)
    assert all(int(m.act_updates) == 6 for m in model.modules() if isinstance(m, QuantLinear))


def test_an_unobserved_quantiser_uses_integer_levels() -> None:
    """Before any training batch: scale 1, zero point 0 (torch's observers' default), so the
    bound holds and eval is deterministic even untrained."""
    model = _model().eval()
    for xq in _quantised_inputs(model, _inputs()).values():
        assert xq.unique().numel() <= 2 ** K and torch.equal(xq, xq.round()) and float(xq.min()) >= 0


def test_checkpoint_round_trip_gives_identical_logits(tmp_path: Path) -> None:
    model, _ = _trained(steps=5)
    model.eval()
    path = tmp_path / "qnn.pt"
    save_checkpoint(path, model, QNN, TrainConfig(), DataConfig(n_mazes=10), Normalization(mean=(0.0, 0.0),
                    std=(1.0, 1.0)), {}, {"name": "maze21"})
    ckpt = load_checkpoint(path)  # torch.load(weights_only=True)
    assert (ckpt.model_config.act_bits, ckpt.model_config.weight_bits) == (K, W)
    loaded = ckpt.build_model()
    assert int(loaded.blocks[0].attn.q_proj.act_updates) == 5
    with torch.no_grad():
        assert torch.equal(loaded(**_inputs(seed=4)), model(**_inputs(seed=4)))
    raw = torch.load(path, weights_only=True)
    assert raw["model_config"]["act_bits"] == K and raw["model_config"]["weight_bits"] == W


def test_old_configs_load_as_float_models() -> None:
    old = {k: v for k, v in to_dict(FLOAT).items() if k not in ("act_bits", "weight_bits")}
    cfg = config_from_dict(ModelConfig, old)
    assert cfg == FLOAT and cfg.act_bits is None and cfg.weight_bits is None
    assert not any(isinstance(m, QuantLinear) for m in build_model(cfg).modules())


def _check_counts(cfg: ModelConfig, float_cfg: ModelConfig) -> torch.Tensor:
    """Count a calibrated QNN and its float twin (the same weights) on one batch: no uncounted
    module, the family's graph covered, each QuantLinear(BN) counted exactly as an nn.Linear of its
    shape on its quantised input (so no inner Linear counted twice), and every count that depends
    on shapes alone (dense MACs, the ANN equivalent, bias adds, inputs) the float twin's. A token
    whose quantised input is all 0 or 1 (an all-zero one: small values on the zero level) counts as
    a binary token, as it would in the float twin. Returns the QNN's logits."""
    qnn, twin = _model(cfg), _model(float_cfg)
    qnn.train()
    with torch.no_grad():
        qnn(**_inputs(lo=2.0, seed=1))  # calibrate the ranges
    qnn.eval(), twin.eval()
    batch = _inputs(lo=2.0, seed=2)
    xq = {n: x for n, (x, _) in _quantised_sd(qnn, batch).items()}
    with count_ops(qnn) as cq:
        logits = qnn(**batch)
    with count_ops(twin) as cf:
        twin(**batch)
    assert not cq.uncounted and not cf.uncounted
    fam = family_of(cfg)
    assert fam is family_of(float_cfg)
    assert {n for n, r in cq.layers.items() if r.kind not in HIDDEN_KINDS} == {la.name for la in fam.layers(cfg)}
    assert list(cq.layers) == list(cf.layers)
    fields = ("kind", "dense", "adds", "inputs", "calls")
    for name, rq in cq.layers.items():
        rf = cf.layers[name]
        assert [getattr(rq, f) for f in fields] == [getattr(rf, f) for f in fields], name
        assert rq.ann["mac"] == rf.ann["mac"] and rq.ann.get("add") == rf.ann.get("add"), name
        if name in xq:  # an nn.Linear of the same shape, counted on the same quantised input
            mod = qnn.get_submodule(name)
            lin = torch.nn.Linear(xq[name].shape[-1], mod.out_features, bias=mod.bias is not None)
            with count_ops(lin, time_first=xq[name].dim() == 4) as cl:
                lin(xq[name])
            ref = cl.layers["model"]
            got = [rq.mac, rq.ac, rq.mac_nnz, rq.dense, rq.adds, rq.inputs_nnz, rq.act_values, rq.act_bits]
            assert got == [ref.mac, ref.ac, ref.mac_nnz, ref.dense, ref.adds, ref.inputs_nnz, ref.act_values,
                           ref.act_bits], name
    assert set(xq) == {n for n, r in cq.layers.items() if r.kind == "linear"}
    return logits


def test_counts_have_no_uncounted_modules_and_the_float_twins_macs() -> None:
    """The paper twin's QNN: also its MACs per layer are the float twin's on this batch (states
    and returns in [2, 3]: no quantised token is binary)."""
    _check_counts(QNN, FLOAT)
    qnn, twin = _model(), _model(FLOAT)
    qnn.train()
    with torch.no_grad():
        qnn(**_inputs(lo=2.0, seed=1))
    qnn.eval(), twin.eval()
    with count_ops(qnn) as cq:
        qnn(**_inputs(lo=2.0, seed=2))
    with count_ops(twin) as cf:
        twin(**_inputs(lo=2.0, seed=2))
    for name, rq in cq.layers.items():
        assert (rq.mac, rq.ac) == (cf.layers[name].mac, cf.layers[name].ac), name
    assert cq.totals()["mac"] == cf.totals()["mac"] > 0


def test_equal_bits() -> None:
    assert [equal_bits(t) for t in (1, 2, 3, 4, 7, 8, 15, 16)] == [1, 2, 2, 3, 3, 4, 4, 5]
    with pytest.raises(ConfigError):
        equal_bits(0)


def test_bits_are_refused_on_a_spiking_model_and_out_of_range() -> None:
    spiking = replace(FLOAT, neuron="lif", t_steps=2)
    with pytest.raises(ConfigError, match="spiking model"):
        replace(spiking, act_bits=3)
    with pytest.raises(ConfigError, match="spiking model"):
        replace(spiking, variant="spike-driven", weight_bits=8)
    with pytest.raises(ConfigError, match="Decision Transformer"):
        ModelConfig(kind="dt", act_bits=3)
    for bad in (dict(act_bits=0), dict(weight_bits=1), dict(act_bits=17), dict(act_bits=True), dict(act_bits=2.0)):
        with pytest.raises(ConfigError, match="must be an integer"):
            replace(FLOAT, **bad)
    assert replace(FLOAT, weight_bits=8).act_bits is None  # weights alone: allowed


SD_FLOAT = replace(FLOAT, variant="spike-driven")
SD_QNN = replace(SD_FLOAT, act_bits=K, weight_bits=W)


def _quantised_sd(model: torch.nn.Module, batch: dict[str, torch.Tensor]) -> dict[str, tuple[torch.Tensor, ...]]:
    """Each QuantLinear(BN)'s (quantised input, weight it ran) of one eval call, checked to be what it computed."""
    seen: dict[str, tuple[torch.Tensor, ...]] = {}

    def hook(name: str):
        def record(mod: torch.nn.Module, args: tuple, out: torch.Tensor) -> None:
            xq = mod.quantize_input(args[0]).detach()
            w, b = mod.folded() if isinstance(mod, QuantLinearBN) else (mod.quantized_weight(), mod.bias)
            assert torch.equal(out, F.linear(xq, w, b)), name
            seen[name] = (xq, w.detach())
        return record

    handles = [m.register_forward_hook(hook(n)) for n, m in model.named_modules()
               if isinstance(m, (QuantLinear, QuantLinearBN))]
    with torch.no_grad():
        model(**batch)
    for h in handles:
        h.remove()
    return seen


def test_the_spike_driven_twin_becomes_a_qnn_with_its_folded_linears_quantised() -> None:
    """ann-sd: its LinearBNs become QuantLinearBNs (the folded Linear is the one quantised), the
    rest QuantLinears; after training, in eval, every input takes <= 2^K values and every folded
    weight row <= 2^W - 1; the folded layer equals BN after the quantised Linear (Q_W(s w) = s Q_W(w))."""
    assert family_of(SD_QNN) is FAMILIES["ann-sd"]
    twin = _model(SD_FLOAT)
    model, losses = _trained(SD_QNN, steps=10)
    assert losses[-1] < losses[0]
    inner = {f"{n}.linear" for n, m in twin.named_modules() if type(m) is LinearBN}
    assert set(model.state_dict()) - set(twin.state_dict()) == {
        f"{n}.{b}" for n, m in twin.named_modules() if type(m) in (torch.nn.Linear, LinearBN) and n not in inner
        for b in ("act_min", "act_max", "act_updates")}
    assert not any(type(m) in (torch.nn.Linear, LinearBN) for m in model.modules() if m not in
                   {q.linear for q in model.modules() if isinstance(q, QuantLinearBN)})
    model.eval()
    seen = _quantised_sd(model, _inputs(b=8, seed=7))
    assert len(seen) == 2 + 6 * 2 + 1
    for name, (xq, w) in seen.items():
        assert xq.unique().numel() <= 2 ** K, name
        assert all(row.unique().numel() <= 2 ** W - 1 for row in w), name
    layer = model.blocks[0].q_proj
    x = torch.rand(3, 5, 16)
    bn_after = layer.bn(F.linear(layer.quantize_input(x), quantize_weight(layer.linear.weight, W)), None)
    assert torch.allclose(layer(x, None), bn_after, atol=1e-5)


def test_the_spike_driven_qnn_counts_as_its_float_twin_and_round_trips(tmp_path: Path) -> None:
    logits = _check_counts(SD_QNN, SD_FLOAT)
    qnn = _model(SD_QNN).train()
    with torch.no_grad():
        qnn(**_inputs(lo=2.0, seed=1))
    qnn.eval()
    path = tmp_path / "sd.pt"
    save_checkpoint(path, qnn, SD_QNN, TrainConfig(), DataConfig(n_mazes=10), Normalization(mean=(0.0, 0.0),
                    std=(1.0, 1.0)), {}, {"name": "maze21"})
    with torch.no_grad():
        assert torch.equal(load_checkpoint(path).build_model()(**_inputs(lo=2.0, seed=2)), logits)


def test_an_unknown_folded_linear_is_refused() -> None:
    """A module that runs a weight folded from an inner Linear at inference, of a type
    quantize_linears does not know, would escape quantisation: refused in one line."""

    class Folded(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.linear = torch.nn.Linear(2, 2)

        def folded(self) -> tuple[torch.Tensor, torch.Tensor]:
            return self.linear.weight * 2, self.linear.bias

    with pytest.raises(ConfigError, match="folded"):
        quantize_linears(torch.nn.Sequential(Folded()), 3, 8)


def test_strl_train_refuses_bits_for_a_spiking_model(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    for model in ("strl", "dt"):
        assert train_main(["--model", model, "--act-bits", "3", "--out", str(tmp_path / model)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "ANN twin" in err, err
    assert not (tmp_path / "strl").exists()


def test_strl_train_ann_equal_bits(tmp_path: Path) -> None:
    """strl-train --model ann --act-bits equal trains the QNN twin; the checkpoint records K = 3
    (the tiny preset's spiking T_s = 4) and W = 8, with its observed ranges."""
    exe = Path(sys.executable).parent
    out = subprocess.run([str(exe / "strl-train"), "--preset", "tiny", "--model", "ann", "--act-bits", "equal",
                          "--weight-bits", "8", "--max-steps", "2", "--rollouts", "2", "--rollout-t-max", "10",
                          "--mazes", "40", "--cache-dir", str(tmp_path / "cache"), "--out", str(tmp_path / "qnn"),
                          "--format", "json"], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["closed_loop"]["episodes"] == 2
    blob = torch.load(tmp_path / "qnn/best.pt", weights_only=True)
    t_steps = get_preset("tiny").model.t_steps
    assert t_steps == 4 and blob["model_config"]["act_bits"] == equal_bits(t_steps) == 3
    assert blob["model_config"]["weight_bits"] == 8 and blob["model_config"]["neuron"] == "relu"
    assert int(blob["state_dict"]["blocks.0.attn.q_proj.act_updates"]) >= 1
    ckpt = load_checkpoint(tmp_path / "qnn/best.pt")
    assert isinstance(ckpt.build_model().head, QuantLinear)
