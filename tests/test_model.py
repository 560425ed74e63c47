from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from strl.checkpoint import build_model
from strl.config import ModelConfig
from strl.dt import DecisionTransformer
from strl.lif import LIF
from strl.model import STRL


def _inputs(b: int = 3, s: int = 12, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(b, s, dtype=torch.bool)
    mask[0, 8:] = False  # one padded trajectory
    return {
        "states": torch.randn(b, s, 2, generator=g) * 2,
        "prev_actions": torch.randint(0, 5, (b, s), generator=g),
        "rtg": torch.randn(b, s, generator=g) * 3,
        "timesteps": torch.arange(s).expand(b, s).clone(),
        "mask": mask,
    }


def test_lif_hand_worked() -> None:
    lif = LIF(alpha=0.5, theta=1.0)
    current = torch.tensor([[0.6], [0.6], [0.6], [2.0], [1.0]])
    # u: 0.6 -> 0.9 -> 1.05 spike (reset 0) -> 2.0 spike -> 1.0 (not > theta)
    assert lif(current).flatten().tolist() == [0.0, 0.0, 1.0, 1.0, 0.0]


@pytest.mark.parametrize("surrogate", ["sigmoid", "arctan"])
def test_lif_spikes_are_binary_and_gradient_flows(surrogate: str) -> None:
    lif = LIF(surrogate=surrogate)
    x = (torch.randn(4, 50) * 2).requires_grad_()
    out = lif(x)
    assert set(out.unique().tolist()) <= {0.0, 1.0}
    out.sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0


def test_lif_refuses_bad_parameters() -> None:
    with pytest.raises(ValueError):
        LIF(alpha=1.0)
    with pytest.raises(ValueError):
        LIF(surrogate="relu")


def test_strl_spikes_are_binary(model_cfg: ModelConfig) -> None:
    model = STRL(model_cfg)
    outs = []
    hooks = [m.register_forward_hook(lambda _m, _i, o: outs.append(o)) for m in model.modules() if isinstance(m, LIF)]
    logits = model(**_inputs())
    for h in hooks:
        h.remove()
    assert logits.shape == (3, 12, 4)
    n_lif = 1 + model_cfg.n_layers * 6  # encoder + q, k, v, o, mlp1, mlp2 per block
    assert len(outs) == n_lif
    for o in outs:
        assert o.shape[0] == model_cfg.t_steps
        assert set(o.unique().tolist()) <= {0.0, 1.0}


def _kind(model_cfg: ModelConfig, kind: str, **over: object) -> ModelConfig:
    """strl, dt, or ann: STRL's ANN twin (each LIF a ReLU, one pass)."""
    if kind == "ann":
        return replace(model_cfg, kind="strl", neuron="relu", t_steps=1, **over)
    return replace(model_cfg, kind=kind, **over)


@pytest.mark.parametrize("kind", ["strl", "dt", "ann"])
def test_causal_future_does_not_leak(model_cfg: ModelConfig, kind: str) -> None:
    model = build_model(_kind(model_cfg, kind)).eval()
    base = _inputs()
    ref = model(**base)
    t = 5
    for name in ("states", "prev_actions", "rtg"):
        changed = {k: v.clone() for k, v in base.items()}
        if name == "prev_actions":
            changed[name][:, t + 1 :] = (changed[name][:, t + 1 :] + 1) % 5
        else:
            changed[name][:, t + 1 :] += 5.0
        out = model(**changed)
        assert torch.equal(out[:, : t + 1], ref[:, : t + 1]), name
        assert not torch.equal(out[:, t + 1 :], ref[:, t + 1 :]), name


@pytest.mark.parametrize("kind", ["strl", "dt"])
def test_bidirectional_sees_the_future(model_cfg: ModelConfig, kind: str) -> None:
    model = build_model(replace(model_cfg, kind=kind, attention="bidirectional", theta=0.2)).eval()
    base = _inputs()
    changed = {k: v.clone() for k, v in base.items()}
    changed["states"][:, 6:] += 5.0
    assert not torch.equal(model(**changed)[:, :6], model(**base)[:, :6])


@pytest.mark.parametrize("kind", ["strl", "dt"])
def test_padding_changes_nothing(model_cfg: ModelConfig, kind: str) -> None:
    model = build_model(replace(model_cfg, kind=kind, attention="bidirectional")).eval()
    base = _inputs()
    changed = {k: v.clone() for k, v in base.items()}
    changed["states"][0, 8:] = 99.0  # padded positions of trajectory 0
    assert torch.equal(model(**changed)[0, :8], model(**base)[0, :8])
    alone = {k: v[:1, :8] for k, v in base.items()}
    assert torch.allclose(model(**alone)[0], model(**base)[0, :8], atol=1e-5)


@pytest.mark.parametrize("kind", ["strl", "dt"])
def test_gradients_reach_every_parameter(model_cfg: ModelConfig, kind: str) -> None:
    torch.manual_seed(0)
    cfg = replace(model_cfg, kind=kind, theta=0.2)  # a low threshold so that every layer fires
    model = build_model(cfg)
    inputs = _inputs(b=4, s=12)
    inputs["prev_actions"][:, -1] = torch.arange(4)  # every action embedding row is used
    model(**inputs).pow(2).sum().backward()
    unused = ("embed.timestep", "embed_timestep", "embed.prev_action", "embed_action")
    used = {n for n, _ in model.named_parameters() if not n.startswith(unused)}
    for name, p in model.named_parameters():
        if name in used:
            assert p.grad is not None and p.grad.abs().sum() > 0, name
    emb = model.embed.timestep.weight.grad if kind == "strl" else model.embed_timestep.weight.grad
    assert emb[:12].abs().sum(1).gt(0).all() and emb[12:].abs().sum() == 0  # only the looked-up rows


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="divisible"):
        ModelConfig(d_model=30, n_heads=4)
    with pytest.raises(ValueError, match="attention"):
        ModelConfig(attention="sideways")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="kind"):
        STRL(ModelConfig(kind="dt"))
    with pytest.raises(ValueError, match="kind"):
        DecisionTransformer(ModelConfig(kind="strl"))


def test_sequence_longer_than_window_refused(model_cfg: ModelConfig) -> None:
    model = STRL(replace(model_cfg, max_len=10))
    with pytest.raises(ValueError, match="max_len"):
        model(**_inputs(s=12))


@pytest.mark.parametrize(("surrogate", "expected"), [("sigmoid", 4.0 * 0.25), ("arctan", 4.0 / 2)])
def test_surrogate_derivative_at_threshold(surrogate: str, expected: float) -> None:
    lif = LIF(alpha=0.5, theta=1.0, surrogate=surrogate, slope=4.0)
    x = torch.tensor([[1.0]], requires_grad=True)  # U = theta exactly: H'(0) is the surrogate's peak
    lif(x).sum().backward()
    assert x.grad is not None and float(x.grad) == pytest.approx(expected)


@pytest.mark.parametrize("d,heads", [(64, 4), (32, 2), (256, 8)])
def test_attention_scaling_is_the_papers_bit_for_bit(d: int, heads: int) -> None:
    """AttentionCore scales the queries when sqrt(d_h) is a power of two (exact, and cheaper);
    scores, outputs and gradients equal softmax(Q K^T / sqrt(d_h) + mask) V computed as written."""
    import math

    from strl.model import AttentionCore, attention_mask

    torch.manual_seed(0)
    q, k, v = ((torch.rand(3, 2, 20, d) > 0.6).float().requires_grad_() for _ in range(3))
    allowed = attention_mask(torch.ones(2, 20, dtype=torch.bool), causal=True)

    def as_written(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        t, b, s, _ = q.shape
        q, k, v = (x.reshape(t, b, s, heads, d // heads).transpose(2, 3) for x in (q, k, v))
        scores = (q @ k.transpose(-1, -2) / math.sqrt(d // heads)).masked_fill(~allowed, float("-inf"))
        return (torch.softmax(scores, -1) @ v).transpose(2, 3).reshape(t, b, s, d)

    w = torch.randn(3, 2, 20, d)
    outs, grads = [], []
    for fn in (AttentionCore(heads), as_written):
        out = fn(q, k, v, allowed) if isinstance(fn, AttentionCore) else fn(q, k, v)
        (g,) = torch.autograd.grad((out * w).sum(), [q])
        outs.append(out.detach())
        grads.append(g)
    assert torch.equal(outs[0], outs[1]) and torch.equal(grads[0], grads[1])


def test_variant_without_previous_action_ignores_it(model_cfg: ModelConfig) -> None:
    from strl.energy.hooks import count_ops

    cfg = replace(model_cfg, prev_action_input=False, attention="bidirectional")
    torch.manual_seed(0)
    model = STRL(cfg).eval()
    assert model.embed.prev_action is None and not any("prev_action" in k for k in model.state_dict())
    b, s = 2, 7
    states, rtg = torch.randn(b, s, cfg.state_dim), torch.randn(b, s)
    t, mask = torch.arange(s).expand(b, s), torch.ones(b, s, dtype=torch.bool)
    one = model(states, torch.zeros(b, s, dtype=torch.long), rtg, t, mask)
    other = model(states, torch.randint(0, cfg.n_actions + 1, (b, s)), rtg, t, mask)
    assert torch.equal(one, other)
    with torch.no_grad(), count_ops(model) as counts:
        model(states, torch.zeros(b, s, dtype=torch.long), rtg, t, mask)
    assert counts.layers["embed"].adds == 3 * b * s * cfg.d_model  # four terms summed


def test_variant_with_learnable_attention_gain(model_cfg: ModelConfig) -> None:
    torch.manual_seed(0)
    fixed = STRL(model_cfg)
    torch.manual_seed(0)
    learn = STRL(replace(model_cfg, attention_scale="learnable"))
    gains = [k for k in learn.state_dict() if k.endswith("core.gain")]
    assert len(gains) == model_cfg.n_layers
    b, s = 2, 9
    inputs = (torch.randn(b, s, model_cfg.state_dim), torch.randint(0, 5, (b, s)), torch.randn(b, s),
              torch.arange(s).expand(b, s), torch.ones(b, s, dtype=torch.bool))
    out = learn(*inputs)
    assert torch.equal(out, fixed(*inputs))  # the gain starts at 1: the paper's logits
    out.sum().backward()
    assert all(learn.get_parameter(k).grad is not None for k in gains)


def test_variants_are_strl_only() -> None:
    with pytest.raises(ValueError, match="STRL variants"):
        ModelConfig(kind="dt", prev_action_input=False)
    with pytest.raises(ValueError, match="attention_scale"):
        ModelConfig(attention_scale="huge")  # type: ignore[arg-type]


def test_cpu_preset_variants_apply_to_strl_only() -> None:
    """The cpu preset's learnable attention gain is an STRL variant: the DT of the same preset
    takes the paper's fixed scale (and the previous action), and overrides reach the model."""
    from strl.config import run_config

    strl = run_config("cpu", kind="strl", attention="bidirectional", model={"prev_action_input": False})
    dt = run_config("cpu", kind="dt")
    assert strl.model.attention_scale == "learnable" and strl.model.prev_action_input is False
    assert dt.model.attention_scale == "fixed" and dt.model.prev_action_input and dt.model.dropout == 0.1
    assert strl.model.n_heads == dt.model.n_heads == 1 and strl.train.max_steps == 1320


def test_ann_twin_is_strl_with_relu_and_one_pass(model_cfg: ModelConfig) -> None:
    """Issue 14: the trained baseline is the same architecture with every LIF a ReLU, T_s = 1."""
    from strl.families import run_config
    from strl.model import ReLUNeuron

    twin = build_model(_kind(model_cfg, "ann")).eval()
    snn = build_model(model_cfg)
    assert not any(isinstance(m, LIF) for m in twin.modules())
    assert sum(isinstance(m, ReLUNeuron) for m in twin.modules()) == sum(isinstance(m, LIF) for m in snn.modules())
    assert [n for n, _ in twin.named_parameters()] == [n for n, _ in snn.named_parameters()]  # the same weights
    out = twin(**_inputs())
    assert out.shape == (3, 12, 4) and torch.isfinite(out).all()
    with pytest.raises(ValueError, match="one pass"):
        replace(model_cfg, neuron="relu")  # t_steps 4
    with pytest.raises(ValueError, match="STRL variants"):
        replace(model_cfg, kind="dt", neuron="relu", t_steps=1)
    cfg = run_config("cpu", kind="ann").model
    assert (cfg.kind, cfg.neuron, cfg.t_steps, cfg.attention_scale) == ("strl", "relu", 1, "learnable")
