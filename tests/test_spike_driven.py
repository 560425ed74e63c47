"""The spike-driven STRL (issue 15, strl/spike_driven.py): every Linear after the token embedding
reads only spikes, it is causal at inference, BN folds into its Linear, and it trains."""

from __future__ import annotations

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
from strl.spike_driven import LinearBN, MaskedBatchNorm, SpikeDrivenSTRL


def _cfg(**over: object) -> ModelConfig:
    base = ModelConfig(d_model=16, n_layers=2, n_heads=2, d_hidden=32, t_steps=3, theta=0.5,
                       variant="spike-driven", max_len=12)
    return replace(base, **over)


def _inputs(b: int = 3, s: int = 12) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return {"states": torch.randn(b, s, 2, generator=g), "prev_actions": torch.randint(0, 5, (b, s), generator=g),
            "rtg": torch.randn(b, s, generator=g), "timesteps": torch.arange(s).expand(b, s).clone(),
            "mask": torch.ones(b, s, dtype=torch.bool)}


def _trained_a_little(cfg: ModelConfig) -> SpikeDrivenSTRL:
    """A model whose BN running statistics have moved (a few train-mode passes), then eval."""
    torch.manual_seed(0)
    model = build_model(cfg)
    model.train()
    with torch.no_grad():
        for _ in range(3):
            model(**_inputs())
    return model.eval()


def test_every_linear_after_the_embedding_reads_spikes() -> None:
    model = _trained_a_little(_cfg())
    seen: dict[str, torch.Tensor] = {}
    hooks = [m.register_forward_pre_hook(lambda mod, args, n=n: seen.__setitem__(n, args[0]))
             for n, m in model.named_modules() if isinstance(m, (LinearBN, torch.nn.Linear))
             and not n.startswith("embed")]
    out = model(**_inputs())
    for h in hooks:
        h.remove()
    assert out.shape == (3, 12, 4) and torch.isfinite(out).all()
    assert len(seen) == 2 * 6 + 1  # q, k, v, o, fc1, fc2 per block, and the head
    for name, x in seen.items():
        assert set(x.unique().tolist()) <= {0.0, 1.0}, name
    assert any(x.sum() > 0 for x in seen.values())  # it spikes


@pytest.mark.parametrize("attention", ["causal", "bidirectional"])
def test_causal_at_inference_and_bidirectional_sees_the_future(attention: str) -> None:
    model = _trained_a_little(_cfg(attention=attention))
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
        if attention == "causal":
            assert torch.equal(out[:, : t + 1], ref[:, : t + 1]), name
        assert not torch.equal(out[:, t + 1 :], ref[:, t + 1 :]), name
    if attention == "bidirectional":
        changed = {k: v.clone() for k, v in base.items()}
        changed["states"][:, 6:] += 5.0
        assert not torch.equal(model(**changed)[:, :6], ref[:, :6])


def test_batchnorm_folds_into_the_linear_and_ignores_padding() -> None:
    layer = LinearBN(4, 3)
    x = torch.randn(2, 2, 5, 4)
    mask = torch.tensor([[True] * 5, [True, True, False, False, False]])
    layer.train()
    with torch.no_grad():
        layer(x, mask)
        padded = x.clone()
        padded[:, 1, 2:] = 1e6  # padding: never in the statistics
        other = LinearBN(4, 3)
        other.load_state_dict({k: v for k, v in layer.state_dict().items() if "running" not in k}, strict=False)
        other.train()
        other(padded, mask)
    assert (torch.allclose(layer.bn.running_mean, other.bn.running_mean)
            and torch.allclose(layer.bn.running_var, other.bn.running_var))
    layer.eval()
    scale, shift = layer.bn.scale_shift()
    assert torch.allclose(layer(x, mask), layer.linear(x) * scale + shift, atol=1e-6)  # one folded Linear


def test_batchnorm_training_equals_torch_batchnorm_on_the_valid_tokens() -> None:
    """The mask-weighted statistics are BatchNorm's over the valid tokens of every micro-step:
    same output on those tokens, same running statistics, same gradients."""
    torch.manual_seed(0)
    x = (torch.randn(3, 2, 5, 4) * 2 + 1).requires_grad_()
    mask = torch.tensor([[True] * 5, [True, True, False, False, False]])
    ours, ref = MaskedBatchNorm(4), torch.nn.BatchNorm1d(4)
    with torch.no_grad():
        ours.weight.copy_(torch.tensor([0.5, 1.0, 1.5, 2.0])), ours.bias.copy_(torch.tensor([0.1, -0.2, 0.3, 0.0]))
        ref.weight.copy_(ours.weight), ref.bias.copy_(ours.bias)
    y = ours(x, mask)[:, mask]
    x_ref = x.detach().clone().requires_grad_()
    y_ref = ref(x_ref[:, mask].reshape(-1, 4)).reshape(y.shape)
    assert torch.allclose(y, y_ref, atol=1e-5)
    assert (torch.allclose(ours.running_mean, ref.running_mean, atol=1e-6)
            and torch.allclose(ours.running_var, ref.running_var, atol=1e-5))
    g = torch.randn_like(y)
    (y * g).sum().backward(), (y_ref * g).sum().backward()
    assert torch.allclose(x.grad, x_ref.grad, atol=1e-5)


def test_counts_no_mac_and_no_softmax_inside_the_blocks() -> None:
    """The energy counter on the variant: the blocks are all ACs (spike inputs), the attention core
    has no softmax or scale, and nothing is uncounted; MACs remain in the embedding only."""
    model = _trained_a_little(_cfg())
    with torch.no_grad(), count_ops(model) as c:
        model(**_inputs())
    assert c.uncounted == {}
    for name, rec in c.layers.items():
        if name.startswith("blocks.") or name == "head":
            assert rec.mac == 0, name
        if rec.kind == "attention":
            assert rec.nonlinear == {} and rec.ac > 0
    assert sum(r.mac for n, r in c.layers.items() if n.startswith("embed")) > 0


def test_run_config_and_refusals() -> None:
    cfg = run_config("cpu", kind="spike-driven").model
    assert (cfg.variant, cfg.attention_scale, cfg.kind) == ("spike-driven", "fixed", "strl")
    # the family checks what it claims; a variant no family has is refused where a model is built
    with pytest.raises(ValueError, match="fixed attention scale"):
        family_of(replace(cfg, attention_scale="learnable"))
    with pytest.raises(ValueError, match="variant='magic'"):
        build_model(replace(cfg, variant="magic"))
    with pytest.raises(ValueError, match="one architecture"):
        family_of(replace(cfg, kind="dt", prev_action_input=True))


def test_strl_train_variant_and_export(tmp_path: Path) -> None:
    """strl-train --variant spike-driven writes a checkpoint that strl-export writes as NIR (with
    segments), as ONNX (verified against torch on the held-out split) and in fixed point (verified:
    every population compared), as netx files (every LIF) and as the quantized NIR graph."""
    exe = Path(sys.executable).parent
    out = subprocess.run([str(exe / "strl-train"), "--preset", "tiny", "--variant", "spike-driven",
                          "--mazes", "40", "--cache-dir",
                          str(tmp_path / "cache"), "--max-steps", "2", "--rollouts", "2",
                          "--rollout-t-max", "10", "--out",
                          str(tmp_path / "sd"), "--format", "json"], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["closed_loop"]["episodes"] == 2
    ckpt = str(tmp_path / "sd/best.pt")
    blob = torch.load(ckpt, weights_only=True)
    assert blob["model_config"]["variant"] == "spike-driven"

    def export(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([str(exe / "strl-export"), *args, ckpt, "--format", "json"], capture_output=True,
                              text=True, timeout=600)

    nir_out = export("--to", "nir", "--segments", "-o", str(tmp_path / "sd.nir"))
    assert nir_out.returncode == 0, nir_out.stderr
    summary = json.loads(nir_out.stdout)
    assert summary["synapses_graded_fed"] == 0 and summary["host_ops_by_kind"]["spike_attention_core"] == 2
    onnx_out = export("--to", "onnx", "--verify", "--cache-dir", str(tmp_path / "cache"), "-o",
                      str(tmp_path / "sd.onnx"))
    assert onnx_out.returncode == 0, onnx_out.stderr
    assert json.loads(onnx_out.stdout)["verified"] is True
    fixed = export("--to", "fixed-point", "--verify", "--cache-dir", str(tmp_path / "cache"),
                   "-o", str(tmp_path / "fp"))
    assert fixed.returncode == 0, fixed.stderr
    verify = json.loads(fixed.stdout)["verify"]
    populations = {row["layer"] for row in json.loads(fixed.stdout)["layers"] if row["kind"] != "stream-dense"}
    # 7 per block and out_lif
    assert verify["tokens"] > 0 and set(verify["layers"]) == populations and len(populations) == 15
    netx_out = export("--to", "netx", "-o", str(tmp_path / "netx"))
    assert netx_out.returncode == 0, netx_out.stderr
    # 6 per block, out
    assert json.loads(netx_out.stdout)["segments"] == 13 and len(list((tmp_path / "netx").glob("*.net"))) == 13
    quantized = export("--to", "nir", "--quantized", "-o", str(tmp_path / "q.nir"))
    assert quantized.returncode == 0, quantized.stderr
    assert json.loads(quantized.stdout)["quantized"] is True and (tmp_path / "q.nir").is_file()


def test_trains_under_bf16_autocast() -> None:
    """bf16 mixed precision (strl.device): the BN statistics stay fp32 and a step's gradients are finite."""
    torch.manual_seed(0)
    model = build_model(_cfg()).train()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(**_inputs())
    out.float().square().mean().backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    assert model.blocks[0].q_proj.bn.running_mean.dtype == torch.float32


def test_strl_eval_rollout_check_reports_equal_actions(trained_sd_run: Path, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    """`strl-eval --rollout check` on a trained spike-driven STRL: the running-sum decoder served
    every step and its logits and actions equal the recompute's; incremental is the default."""
    from strl.cli import eval_main

    common = [str(trained_sd_run / "best.pt"), "--cache-dir", str(tmp_path), "--rollouts", "3", "--precision", "fp32",
              "--format", "json"]
    assert eval_main([*common, "--rollout", "check"]) == 0
    check = json.loads(capsys.readouterr().out)["closed_loop"]
    assert check["decoding_check"]["steps"] > 0
    assert check["decoding_check"]["unequal_steps"] == 0 and check["decoding_check"]["action_mismatches"] == 0
    assert eval_main(common) == 0
    fast = json.loads(capsys.readouterr().out)["closed_loop"]
    assert fast["decoding"] == "incremental" and fast["success_rate"] == check["success_rate"]
