"""A learnable leak and threshold per LIF layer (ModelConfig.lif_learn, strl/lif.py): they change under
training, round-trip through a checkpoint, leave the energy counts alone, and every exporter writes
each layer's learned alpha and theta (float NIR, the quantisers of both spiking families); models
without LIFs refuse the option in one line."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from strl.checkpoint import build_model, load_checkpoint
from strl.config import ModelConfig, TrainConfig
from strl.data import MazeDataset
from strl.errors import ConfigError
from strl.lif import LIF, THETA_MIN
from strl.train import train


def _lifs(model: torch.nn.Module) -> dict[str, LIF]:
    return {n: m for n, m in model.named_modules() if isinstance(m, LIF)}


def _spread(model: torch.nn.Module) -> dict[str, tuple[float, float]]:
    """Give every LIF its own leak and threshold, as training would (distinct per layer, off the
    config's 0.5 and 1.0); returns name -> (alpha, theta) in use."""
    with torch.no_grad():
        for i, lif in enumerate(_lifs(model).values()):
            if lif.learn in ("leak", "both"):
                lif.leak_logit.fill_(math.log(0.3 + 0.04 * i) - math.log(0.7 - 0.04 * i))
            if lif.learn in ("threshold", "both"):
                lif.threshold.mul_(0.8 + 0.03 * i)
    return {n: (m.alpha, m.theta) for n, m in _lifs(model).items()}


def _batch(cfg: ModelConfig, b: int = 3, s: int = 8) -> list[torch.Tensor]:
    """Random model inputs (states, prev_actions, rtg, timesteps, mask), the last sequence padded after 5."""
    g = torch.Generator().manual_seed(2)
    mask = torch.ones(b, s, dtype=torch.bool)
    mask[-1, 5:] = False
    return [torch.randn(b, s, cfg.state_dim, generator=g), torch.randint(0, cfg.n_actions + 1, (b, s), generator=g),
            torch.randn(b, s, generator=g), torch.arange(s).expand(b, s).clone(), mask]


def test_lif_exposes_the_values_it_uses() -> None:
    lif = LIF(0.5, 1.0, learn="both")
    assert (lif.alpha, lif.theta) == (0.5, 1.0)  # sigmoid(logit(0.5)) and the initial threshold, exactly
    assert {n for n, _ in lif.named_parameters()} == {"leak_logit", "threshold"}
    with torch.no_grad():
        lif.leak_logit.fill_(2.0), lif.threshold.fill_(-3.0)
    assert lif.alpha == pytest.approx(1 / (1 + math.exp(-2.0))) and lif.theta == pytest.approx(THETA_MIN)  # floored
    x = torch.full((3, 4), 0.4)  # U = 0.4 then 0.4 alpha + 0.4 > THETA_MIN: the floored threshold fires at once
    assert lif(x).sum() == 12
    assert list(LIF(0.5, 1.0).parameters()) == [] and LIF(0.5, 1.0, learn="leak").theta == 1.0
    with pytest.raises(ConfigError, match="learnable leak needs alpha > 0"):
        LIF(0.0, 1.0, learn="leak")
    with pytest.raises(ConfigError, match="unknown LIF learn"):
        LIF(learn="tau")


def test_eager_gradients_reach_the_leak_and_threshold() -> None:
    """Autograd through the eager loop reaches both parameters, with the signs a loss that rewards
    spikes must give: a higher threshold fires less (loss up), a longer memory (alpha up) fires more."""
    torch.manual_seed(0)
    lif = LIF(0.5, 1.0, learn="both")
    x = torch.rand(4, 64) * 1.2
    (-lif(x).sum()).backward()
    assert lif.threshold.grad > 0  # more threshold, fewer spikes, larger loss
    assert lif.leak_logit.grad < 0  # more leak memory (alpha up), more spikes, smaller loss


def test_config_and_cli_refuse_the_option_without_lifs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ConfigError, match="the Decision Transformer has no LIF"):
        ModelConfig(kind="dt", lif_learn="both")
    with pytest.raises(ConfigError, match="ANN twin .* has no LIF"):
        ModelConfig(neuron="relu", t_steps=1, lif_learn="threshold")
    with pytest.raises(ConfigError, match="lif_learn must be one of"):
        ModelConfig(lif_learn="tau")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="needs alpha > 0"):
        ModelConfig(alpha=0.0, lif_learn="leak")
    from strl.cli import train_main

    rc = train_main(["--preset", "tiny", "--model", "ann", "--lif-learn", "both", "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "error: " in err[0] and "has no LIF" in err[0]
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("variant", ["paper", "spike-driven"])
def test_learned_values_change_under_training_and_round_trip(tmp_path: Path, short_dataset: MazeDataset,
                                                             model_cfg: ModelConfig, variant: str) -> None:
    """Three optimiser steps under a spike penalty move every layer's leak and threshold off their
    initial values; the checkpoint holds them and a model rebuilt from it uses them."""
    cfg = replace(model_cfg, max_len=30, variant=variant, lif_learn="both",
                  **({"attention_scale": "fixed"} if variant == "spike-driven" else {}))
    tcfg = TrainConfig(epochs=1, batch_size=8, max_steps=3, rollouts=1, rollout_t_max=5, spike_penalty=4.0)
    run = train(cfg, short_dataset.config, tcfg, tmp_path / "run", dataset=short_dataset, progress=False,
                evaluate_at_end=False)
    ckpt = load_checkpoint(run.last)
    assert ckpt.model_config.lif_learn == "both"
    model = ckpt.build_model()
    fresh = _lifs(build_model(cfg))
    for name, lif in _lifs(model).items():
        assert lif.alpha != fresh[name].alpha and lif.theta != fresh[name].theta, name
        assert lif.alpha == float(torch.sigmoid(ckpt.state_dict[f"{name}.leak_logit"]))
        assert lif.theta == float(ckpt.state_dict[f"{name}.threshold"].clamp_min(THETA_MIN))


def test_energy_counts_do_not_depend_on_the_option(model_cfg: ModelConfig) -> None:
    """At equal leak and threshold the learnable model's counts are the fixed one's (the hooks count
    tensors, never parameters); with other learned values the counts follow the spikes."""
    from strl.energy.hooks import count_ops

    cfg = replace(model_cfg, variant="spike-driven", attention_scale="fixed")
    torch.manual_seed(0)
    fixed = build_model(cfg).eval()
    learn = build_model(replace(cfg, lif_learn="both")).eval()
    learn.load_state_dict(fixed.state_dict(), strict=False)
    args = _batch(cfg)
    def counted(m: torch.nn.Module) -> dict[str, dict]:
        with torch.no_grad(), count_ops(m) as c:
            m(*args)
        return {name: layer.to_dict() for name, layer in c.layers.items()}

    base = counted(fixed)
    assert counted(learn) == base and sum(la["spikes"] for la in base.values()) > 0
    _spread(learn)
    assert counted(learn) != base


@torch.no_grad()
def test_float_nir_writes_each_layer_s_learned_values_and_reproduces_the_spikes(model_cfg: ModelConfig) -> None:
    from strl.export.nir import run as nir_run
    from strl.export.nir import writer as enir

    cfg = replace(model_cfg, variant="spike-driven", attention_scale="fixed", lif_learn="both", max_len=30)
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    for p in model.parameters():
        if p.dim() == 2:
            p.mul_(4.0)  # every layer active
    used = _spread(model)
    exported = enir.build_graph(model)
    nodes = exported.graph.nodes
    for name, (alpha, theta) in used.items():
        node = nodes[name]
        assert node.metadata["alpha"] == alpha
        np.testing.assert_allclose(node.tau, enir.DT_S / (1 - alpha))
        np.testing.assert_allclose(node.v_threshold, theta * (1 - alpha))
    batch = dict(zip(("states", "prev_actions", "rtg", "timesteps", "mask"), _batch(cfg), strict=True))
    ours: dict[str, torch.Tensor] = {}
    for name, m in _lifs(model).items():
        m.register_forward_hook(lambda mod, i, o, name=name: ours.__setitem__(name, o))
    logits = model(*batch.values())
    theirs: dict[str, torch.Tensor] = {}
    out, _ = nir_run.run_partitioned(exported, batch, nir_run.HostRunner(model),
                                     lambda seg, x: nir_run.reference_segment_runner(seg, x, theirs))
    for name in ours:
        assert torch.equal(theirs[name], ours[name]), name
    assert sum(float(v.sum()) for v in ours.values()) > 100
    assert torch.equal(out, logits)


@torch.no_grad()
def test_quantisers_hold_each_layer_s_learned_leak_and_threshold(model_cfg: ModelConfig) -> None:
    """The paper STRL's and the spike-driven STRL's fixed-point forms: every population's dv is its
    own learned alpha's, its threshold its own theta's (a stream population's within half a vth step
    of the stream's unit, reported as theta_error); alpha_error is against the layer's own leak."""
    from strl.export.loihi.fixed_sd import quantize_spike_driven
    from strl.export.loihi.quantize import leak_to_dv, quantize_model

    torch.manual_seed(0)
    paper = build_model(replace(model_cfg, lif_learn="both")).eval()
    used = _spread(paper)
    q = quantize_model(paper)
    assert {layer.lif for layer in q.layers} == set(used)
    for layer, row in zip(q.layers, q.report_rows(), strict=True):
        alpha, theta = used[layer.lif]
        assert layer.params.dv == leak_to_dv(alpha) and layer.theta == theta and layer.alpha == alpha
        assert row["alpha_error"] <= 0.5 / 4096
    assert len({layer.params.dv for layer in q.layers}) > 1  # not one config-wide leak

    sd = build_model(replace(model_cfg, variant="spike-driven", attention_scale="fixed", lif_learn="both")).eval()
    used = _spread(sd)
    qs = quantize_spike_driven(sd)
    assert {layer.lif for layer in qs.layers} == set(used)
    unit = qs.layer("blocks.0.in_lif").theta / qs.layer("blocks.0.in_lif").params.vth
    for layer in qs.layers:
        alpha, theta = used[layer.lif]
        assert layer.params.dv == leak_to_dv(alpha), layer.lif
        if layer.linear == "stream":
            assert abs(layer.theta - theta) <= unit / 2 + 1e-12, layer.lif
            assert layer.report.get("theta_error", 0.0) == pytest.approx(abs(layer.theta - theta), abs=1e-15)
            assert layer.current_scale == pytest.approx(1 / unit, rel=1e-12)
        else:
            assert layer.theta == theta, layer.lif
    assert len({layer.params.vth for layer in qs.layers if layer.linear == "stream"}) > 1


@pytest.mark.parametrize("variant", ["paper", "spike-driven"])
def test_onnx_carries_each_layer_s_learned_values(model_cfg: ModelConfig, variant: str) -> None:
    """The ONNX file (micro-steps unrolled) holds the learned leak and threshold: onnxruntime gives the
    model's logits, and they differ from the same weights' under the config's fixed values."""
    pytest.importorskip("onnxruntime")
    from strl.export.onnx import run_onnx, to_onnx_bytes

    cfg = replace(model_cfg, variant=variant, lif_learn="both", max_len=30,
                  **({"attention_scale": "fixed"} if variant == "spike-driven" else {}))
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    _spread(model)
    args = _batch(cfg)
    with torch.no_grad():
        ours = model(*args).numpy()
        fixed = build_model(replace(cfg, lif_learn="none")).eval()
        fixed.load_state_dict(model.state_dict(), strict=False)
        other = fixed(*args).numpy()
    names = ("states", "prev_actions", "rtg", "timesteps", "mask")
    theirs = run_onnx(to_onnx_bytes(model), {n: a.numpy() for n, a in zip(names, args, strict=True)})
    np.testing.assert_allclose(theirs, ours, rtol=1e-4, atol=1e-5)
    assert not np.allclose(other, ours, rtol=1e-4, atol=1e-5)
