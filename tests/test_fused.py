"""The fused training step (`set_step_kernel(model, "fused")`, `strl-train --step-kernel fused`):
attention through scaled_dot_product_attention and the whole forward and backward compiled as one
graph give the eager model's logits and loss trajectory to fp32 rounding, causal and bidirectional,
with padded keys; and the option is refused by name when unknown.

Tolerances: the fused step computes the same products, but the softmax and the fused elementwise
kernels sum in another order, so values differ by float32 rounding (a few ulp, ~1e-6 relative).
A LIF turns a current into a spike by a threshold, so a rounding difference exactly at theta could
flip a spike; none does in these seeded cases (that is checked: the logits agree to 1e-5). Over
steps, AdamW's normalised updates carry the rounding on, so the loss trajectory is compared to
1e-4 relative."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
import torch

from strl.checkpoint import build_model, load_checkpoint
from strl.config import ModelConfig, TrainConfig
from strl.data import MazeDataset
from strl.errors import ConfigError
from strl.evaluate import masked_loss_and_correct
from strl.model import AttentionCore, set_step_kernel
from strl.train import train


def _batch(cfg: ModelConfig, b: int = 6, s: int = 12) -> dict[str, torch.Tensor]:
    """A random batch whose sequences have different lengths (right-padded, as strl.data pads)."""
    g = torch.Generator().manual_seed(1)
    lengths = torch.tensor([s, s - 3, 5, s, 1, s - 1])[:b]
    mask = torch.arange(s)[None, :] < lengths[:, None]
    return {"states": torch.randn(b, s, cfg.state_dim, generator=g) * 2.0,
            "prev_actions": torch.randint(0, cfg.n_actions + 1, (b, s), generator=g),
            "rtg": torch.randn(b, s, generator=g), "timesteps": torch.arange(s).expand(b, s).clone(),
            "mask": mask, "actions": torch.randint(0, cfg.n_actions, (b, s), generator=g)}


def _pair(cfg: ModelConfig) -> tuple[torch.nn.Module, torch.nn.Module]:
    torch.manual_seed(0)
    eager = build_model(cfg)
    fused = build_model(cfg)
    fused.load_state_dict(eager.state_dict())
    return eager, set_step_kernel(fused, "fused")  # the compiled step module over fused's parameters


def _logits(model: torch.nn.Module, bt: dict[str, torch.Tensor]) -> torch.Tensor:
    return model(bt["states"], bt["prev_actions"], bt["rtg"], bt["timesteps"], bt["mask"])


def _losses(model: torch.nn.Module, bt: dict[str, torch.Tensor], steps: int) -> list[float]:
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=1e-4)
    out = []
    for _ in range(steps):
        loss, _ = masked_loss_and_correct(_logits(model, bt), bt["actions"], bt["mask"])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        out.append(float(loss.detach()))
    return out


# TorchDynamo itself instantiates an autograd.Function while tracing one (torch's warning, not ours)
@pytest.mark.filterwarnings("ignore:.*should not be instantiated:DeprecationWarning")
@pytest.mark.parametrize("attention,scale", [("causal", "fixed"), ("bidirectional", "learnable")])
def test_fused_step_gives_the_eager_logits_and_losses(compiler: None, model_cfg: ModelConfig, attention: str,
                                                      scale: str) -> None:
    """Logits to 1e-5 and 4 AdamW steps' losses to 1e-4 relative (module docstring), parameters after them."""
    cfg = replace(model_cfg, attention=attention, attention_scale=scale)
    eager, fused = _pair(cfg)
    assert all(m.kernel == "sdpa" for m in fused.modules() if isinstance(m, AttentionCore))
    bt = _batch(cfg)
    valid = bt["mask"]
    with torch.no_grad():
        l0, l1 = _logits(eager, bt), _logits(fused, bt)
    assert l0[valid].std() > 0  # the model is not constant
    torch.testing.assert_close(l1[valid], l0[valid], rtol=1e-5, atol=1e-5)
    steps = 4
    loss0, loss1 = _losses(eager, bt, steps), _losses(fused, bt, steps)
    assert loss0[-1] != loss0[0]  # it trains
    torch.testing.assert_close(torch.tensor(loss1), torch.tensor(loss0), rtol=1e-4, atol=1e-6)
    for (name, p0), p1 in zip(eager.named_parameters(), fused.parameters()):
        torch.testing.assert_close(p1, p0, rtol=1e-3, atol=1e-5, msg=name)


def test_fused_attention_core_equals_eager_under_the_mask(compiler: None) -> None:
    """The sdpa core alone (compiled: eagerly it computes the reference path): the eager core's output on
    random spikes, causal and bidirectional, padded, with a learnable gain."""
    g = torch.Generator().manual_seed(2)
    t, b, s, d = 2, 3, 9, 16
    q, k, v = ((torch.rand(t, b, s, d, generator=g) < 0.4).float() for _ in range(3))
    mask = torch.arange(s)[None, :] < torch.tensor([9, 4, 1])[:, None]
    from strl.model import attention_mask

    for causal in (True, False):
        allowed = attention_mask(mask, causal)
        core = AttentionCore(2, learnable_scale=True)
        with torch.no_grad():
            core.gain.copy_(torch.tensor([0.7, 1.9]))
        ref = core(q, k, v, allowed)
        core.kernel = "sdpa"
        assert torch.equal(core(q, k, v, allowed), ref)  # eagerly: the reference path, bit for bit
        got = torch.compile(core)(q, k, v, allowed)
        torch.testing.assert_close(got[:, mask], ref[:, mask], rtol=1e-6, atol=1e-6)


def test_unknown_step_kernel_is_refused(model_cfg: ModelConfig) -> None:
    with pytest.raises(ConfigError, match="step kernel"):
        set_step_kernel(build_model(model_cfg), "fast")
    with pytest.raises(ConfigError, match="step_kernel"):
        TrainConfig(step_kernel="fast")  # type: ignore[arg-type]


@pytest.mark.filterwarnings("ignore:.*should not be instantiated:DeprecationWarning")
def test_training_with_the_fused_step_is_the_eager_run(compiler: None, tmp_path: Path, short_dataset: MazeDataset,
                                                       model_cfg: ModelConfig) -> None:
    """strl.train with step_kernel="fused": the eager run's epoch loss and checkpoint to fp32 rounding
    (padded batches of the maze data, causal), and the checkpoint's parameter names are the eager model's."""
    cfg = TrainConfig(epochs=1, batch_size=8, max_steps=3, rollouts=1, rollout_t_max=5)
    mcfg = replace(model_cfg, max_len=30)
    runs = {k: train(mcfg, short_dataset.config, replace(cfg, step_kernel=k), tmp_path / k,
                     dataset=short_dataset, progress=False, evaluate_at_end=False) for k in ("eager", "fused")}
    a, b = (load_checkpoint(runs[k].last) for k in ("eager", "fused"))
    assert b.train_config.step_kernel == "fused" and a.state_dict.keys() == b.state_dict.keys()
    for n in a.state_dict:
        torch.testing.assert_close(b.state_dict[n], a.state_dict[n], rtol=1e-3, atol=1e-5, msg=n)
    la, lb = (runs[k].history[0]["train_loss"] for k in ("eager", "fused"))
    assert lb == pytest.approx(la, rel=1e-4)
