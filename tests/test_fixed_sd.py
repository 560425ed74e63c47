"""export.loihi.fixed_sd: the spike-driven STRL in Loihi integers. On a model whose weights lie on the
integer grid (and whose float arithmetic is therefore exact) every population's spikes equal
the float model's bit for bit; on a trained-like model the quantisation report and the stream's
shared threshold hold what Loihi can."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from strl.checkpoint import build_model
from strl.config import ModelConfig
from strl.export.loihi.fixed_sd import (
    FixedPointSpikeDriven,
    QuantizedSpikeDriven,
    quantize_dense_at,
    quantize_spike_driven,
    stream_vth,
)
from strl.export.loihi.fixed_strl import compare, fixed_point_model
from strl.export.loihi.quantize import QuantizationError
from strl.lif import LIF
from strl.spike_driven import LinearBN, MaskedBatchNorm

UNIT = 2.0**-8  # the weight step at vth 4096, weight_exp 4, theta 1: 2^4 / 4096, even mantissas -> 2^-7 grid


def _cfg(**over: object) -> ModelConfig:
    base = ModelConfig(d_model=16, n_layers=2, n_heads=2, d_hidden=32, t_steps=3, theta=1.0, alpha=0.5,
                       variant="spike-driven",
                       max_len=10)
    return replace(base, **over)


def _on_grid(shape: tuple[int, ...], g: torch.Generator, scale: float = UNIT) -> torch.Tensor:
    """Even mantissas in [-254, 254] times `scale`, with the largest one present (it fixes vth)."""
    w = 2 * torch.randint(-127, 128, shape, generator=g).double()
    w.view(-1)[0] = 254
    return (w * scale).float()


def _grid_model(cfg: ModelConfig) -> torch.nn.Module:
    """A spike-driven STRL whose every weight is on the Loihi grid, BatchNorm the exact identity
    (running var + eps == 1, mean 0, gain 1, shift 0) and embedding tables on a 2^-10 grid."""
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, MaskedBatchNorm):
                var = torch.full_like(m.running_var, 1.0 - m.eps)
                assert torch.all(var + m.eps == 1.0)
                m.running_var.copy_(var), m.running_mean.zero_(), m.weight.fill_(1.0), m.bias.zero_()
            if isinstance(m, LinearBN):
                m.linear.weight.copy_(_on_grid(tuple(m.linear.weight.shape), g))
        e = model.embed
        for table in (e.prev_action.weight, e.timestep.weight, e.position):
            table.copy_(torch.randint(-600, 1500, table.shape, generator=g).float() * 2.0**-10)
        e.state.weight.zero_(), e.rtg.weight.zero_()  # states and returns would give off-grid products
    return model


def _inputs(cfg: ModelConfig, b: int = 3, s: int = 10) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(5)
    mask = torch.ones(b, s, dtype=torch.bool)
    mask[1, 6:] = False
    return {"states": torch.randn(b, s, cfg.state_dim, generator=g),
            "prev_actions": torch.randint(0, cfg.n_actions + 1, (b, s), generator=g),
            "rtg": torch.randn(b, s, generator=g), "timesteps": torch.arange(s).expand(b, s).clone(), "mask": mask}


@torch.no_grad()
def test_grid_model_is_bit_exact() -> None:
    cfg = _cfg()
    model = _grid_model(cfg)
    q = quantize_spike_driven(model)
    assert all(s.params.vth == 4096 and s.params.weight_exp == 4 for s in q.stream)
    assert all(r.get("weight_max_abs_error", 0.0) == 0.0 for r in q.report_rows())
    ours: dict[str, torch.Tensor] = {}
    hooks = [m.register_forward_hook(lambda mod, i, o, name=name: ours.__setitem__(name, o))
             for name, m in model.named_modules() if isinstance(m, LIF)]
    x = _inputs(cfg)
    logits = model(**x)
    for h in hooks:  # the fixed-point pass runs the model's own forward: these would record its float LIFs too
        h.remove()
    fixed = FixedPointSpikeDriven(model, q)
    out = fixed(**x)
    assert set(fixed.spikes) == set(ours)
    for name, s in ours.items():
        assert torch.equal(fixed.spikes[name], s), f"{name}: fixed-point spikes differ"
        assert 0.02 < float(s.mean()) < 0.9, f"{name}: a silent or saturated layer makes the check vacuous"
    assert torch.equal(out, logits)
    report = compare(model, q, [{**x, "actions": logits.argmax(-1)}])
    assert report.action_agreement == 1.0 and report.min_spike_agreement == 1.0


def test_dispatch_and_backends_agree() -> None:
    cfg = _cfg()
    model = _grid_model(cfg)
    q = quantize_spike_driven(model)
    assert isinstance(q, QuantizedSpikeDriven) and isinstance(fixed_point_model(model, q), FixedPointSpikeDriven)
    x = _inputs(cfg)
    fast, slow = FixedPointSpikeDriven(model, q, backend="numba"), FixedPointSpikeDriven(model, q, backend="ufunc")
    assert torch.equal(fast(**x), slow(**x))


def test_stream_threshold_shrinks_for_large_biases_and_refuses_the_impossible() -> None:
    assert stream_vth([np.array([0.5, -1.0])], 1.0) == 4096  # 1.0 theta x 64 x 4096 fits 4095 << 7
    assert stream_vth([np.array([11.7])], 1.0) == 512  # BatchNorm folding can give biases of several theta
    with pytest.raises(QuantizationError, match="bias"):
        stream_vth([np.array([1e6])], 1.0)
    mant, exp, report = quantize_dense_at(np.array([[0.99, -0.5]]), 1.0, 4096)
    assert exp == 4 and abs(mant).max() <= 254 and report["weight_max_abs_error"] <= report["weight_step"] / 2
    with pytest.raises(QuantizationError, match="cannot be held"):
        quantize_dense_at(np.array([[1e4]]), 1.0, 4096)


def test_save_writes_every_population_and_stream_dense(tmp_path) -> None:
    q = quantize_spike_driven(_grid_model(_cfg()))
    files = q.save(tmp_path)
    z = np.load(files[0])
    for name in [layer.lif for layer in q.layers] + [s.linear for s in q.stream]:
        assert f"{name}/weights" in z and f"{name}/vth" in z
    with pytest.raises(Exception, match="exists"):
        q.save(tmp_path)


def _nir_integer_runner(record: dict[str, torch.Tensor]):
    """A segment runner of `strl.export.nir.run` for a quantized graph, from its NIR parameters alone:
    Affine, LIF (forward Euler, r and v_leak honoured, hard reset) and Scale, after which the host
    rounds what it sends to the graded integer a (clipped to 2^17), as the Scale's metadata says."""
    import nir

    def run(segment, x: torch.Tensor) -> torch.Tensor:
        x = x.double()
        for name in segment.nodes:
            node = segment.graph.nodes[name]
            if isinstance(node, nir.Scale):
                x = torch.clamp(torch.round(x * torch.from_numpy(node.scale)), -(2**17), 2**17)
            elif isinstance(node, nir.Affine):
                x = x @ torch.from_numpy(node.weight).double().T + torch.from_numpy(node.bias).double()
            elif isinstance(node, nir.LIF):
                k = float(segment.graph.metadata["dt"]) / torch.from_numpy(node.tau)
                r, leak = torch.from_numpy(node.r), torch.from_numpy(node.v_leak)
                vth, v_reset = torch.from_numpy(node.v_threshold), torch.from_numpy(node.v_reset)
                v, out = torch.zeros_like(x[0]), []
                for i_t in x:
                    v = v + k * (leak - v + r * i_t)
                    s = (v > vth).double()
                    out.append(s)
                    v = torch.where(s > 0, v_reset, v)
                x = torch.stack(out)
                record[name] = x.float()
            else:
                raise AssertionError(f"{name}: unexpected node {type(node).__name__}")
        return x

    return run


@torch.no_grad()
def test_quantized_nir_graph_runs_as_the_fixed_point_model() -> None:
    """`strl-export --to nir --quantized` describes the integer model: its graph, run from its NIR
    parameters (`strl.export.nir.run.run_partitioned`, the host ops in torch), gives every population's
    fixed-point spikes bit for bit, stream biases (v_leak) included. On this grid model every
    bias is a multiple of 64 v units and T_s = 3, so Lava's truncated decay never drops a bit."""
    pytest.importorskip("nir")
    from strl.export.nir.run import HostRunner, run_partitioned
    from strl.export.nir.writer import quantized_graph

    cfg = _cfg()
    model = _grid_model(cfg)
    g = torch.Generator().manual_seed(11)
    for m in model.modules():  # folded biases on a 2^-12 grid: b 64 vth / theta is a multiple of 64
        if isinstance(m, MaskedBatchNorm):
            m.bias.copy_(torch.randint(-300, 301, m.bias.shape, generator=g).float() * 2.0**-12)
    q = quantize_spike_driven(model)
    assert all(s.params.vth == 4096 for s in q.stream)
    assert any(layer.params.bias_mant.any() for layer in q.layers if layer.linear == "stream")
    fixed = FixedPointSpikeDriven(model, q)
    x = _inputs(cfg)
    logits = fixed(**x)
    spikes: dict[str, torch.Tensor] = {}
    out, _ = run_partitioned(quantized_graph(model), x, HostRunner(model), _nir_integer_runner(spikes))
    assert set(spikes) == set(fixed.spikes)
    for name, s in fixed.spikes.items():
        assert torch.equal(spikes[name], s), f"{name}: the NIR graph's spikes differ from the fixed-point model's"
        assert 0.02 < float(s.mean()) < 0.9, f"{name}: a silent or saturated layer makes the check vacuous"
    torch.testing.assert_close(out.float(), logits, rtol=0, atol=1e-5)
