"""strl.lif kernels: the compiled multi-step LIF gives the eager loop's spikes bit for bit, and its
gradients bit for bit where a micro-step holds a multiple of 16 values (every layer of our
models: widths are multiples of 16), else within a few ulp (random inputs, both surrogates,
several leaks, thresholds and T_s); a whole training run is the same run."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
import torch

from strl.checkpoint import load_checkpoint
from strl.config import ModelConfig, TrainConfig
from strl.data import MazeDataset
from strl.errors import ConfigError
from strl.lif import LIF, set_lif_kernel
from strl.train import train


def _run(lif: LIF, x: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    x = x.clone().requires_grad_()
    y = lif(x)
    (y * w).sum().backward()
    return y.detach(), x.grad


@pytest.mark.parametrize("surrogate,slope", [("sigmoid", 4.0), ("arctan", 2.0)])
def test_compiled_kernel_equals_eager_bit_for_bit(compiler: None, surrogate: str, slope: float) -> None:
    g = torch.Generator().manual_seed(0)
    for alpha, theta, t in [(0.5, 1.0, 4), (0.0, 0.3, 1), (0.93, 0.61, 2), (0.73, -0.2, 7)]:
        for shape, exact in (((6, 20, 32), True), ((6, 17, 9), False)):
            x = torch.randn(t, *shape, generator=g) * 1.5
            w = torch.randn(x.shape, generator=g)
            eager, fast = LIF(alpha, theta, surrogate, slope), LIF(alpha, theta, surrogate, slope)
            fast.kernel = "compiled"
            (y0, g0), (y1, g1) = _run(eager, x, w), _run(fast, x, w)
            assert torch.equal(y0, y1), (alpha, theta, t, shape)
            if exact:
                assert torch.equal(g0, g1), (alpha, theta, t, shape)
            else:  # ATen's scalar tail of sigmoid and Inductor's vector code round apart by an ulp
                torch.testing.assert_close(g1, g0)  # float32 tolerances
            assert y1.sum() > 0 and (g1 != 0).any()  # the cases spike and carry gradient
            with torch.no_grad():
                assert torch.equal(fast(x), y0)


def test_training_with_the_compiled_kernel_is_the_same_run(compiler: None, tmp_path: Path, short_dataset: MazeDataset,
                                                          model_cfg: ModelConfig) -> None:
    cfg = TrainConfig(epochs=1, batch_size=8, max_steps=3, rollouts=1, rollout_t_max=5)
    mcfg = replace(model_cfg, max_len=30)
    runs = {k: train(mcfg, short_dataset.config, replace(cfg, lif_kernel=k), tmp_path / k,
                     dataset=short_dataset, progress=False,
                     evaluate_at_end=False) for k in ("eager", "compiled")}
    a, b = (load_checkpoint(runs[k].last) for k in ("eager", "compiled"))
    assert all(torch.equal(a.state_dict[n], b.state_dict[n]) for n in a.state_dict)
    assert runs["eager"].history[0]["train_loss"] == runs["compiled"].history[0]["train_loss"]


def test_unknown_kernel_is_refused() -> None:
    with pytest.raises(ConfigError, match="unknown LIF kernel"):
        set_lif_kernel(torch.nn.Sequential(LIF()), "cuda")
    with pytest.raises(ConfigError, match="lif_kernel"):
        TrainConfig(lif_kernel="fast")  # type: ignore[arg-type]


@pytest.mark.parametrize("alpha,theta", [(0.5, 1.0), (0.0, 0.25), (0.9, -0.5), (0.3, 0.0)])
def test_inference_loop_gives_the_eager_spikes(alpha: float, theta: float) -> None:
    """Without autograd the LIF runs a shorter loop (U > theta, reset by masked_fill); the spikes
    are the training loop's bit for bit, also where U lands exactly on theta."""
    torch.manual_seed(1)
    x = torch.randn(6, 5, 7, 48)
    x[0, :, :, :8] = theta  # exactly at threshold on the first micro-step
    x[:, :, 0, :4] = -0.0
    lif = LIF(alpha, theta)
    with torch.enable_grad():
        ref = lif(x.clone().requires_grad_()).detach()
    with torch.inference_mode():
        fast = lif(x)
    with torch.no_grad():
        plain = lif(x)
    assert torch.equal(fast, ref) and torch.equal(plain, ref) and fast.dtype == ref.dtype


@pytest.mark.parametrize("learn", ["leak", "threshold", "both"])
def test_compiled_kernel_gives_the_learnable_leak_and_threshold_their_eager_gradients(compiler: None,
                                                                                      learn: str) -> None:
    """A learnable leak and threshold (strl/lif.py, `learn`): the compiled kernel's spikes and input
    gradients are the eager loop's bit for bit, and its dL/dw (alpha = sigmoid(w)) and dL/dtheta,
    summed in another order, the eager ones within float32 tolerances."""
    g = torch.Generator().manual_seed(4)
    for alpha, theta, t in [(0.5, 1.0, 4), (0.81, 0.7, 2), (0.3, 1.3, 1)]:
        x = torch.randn(t, 5, 32, generator=g) * 1.5
        w = torch.randn(x.shape, generator=g)
        eager, fast = LIF(alpha, theta, learn=learn), LIF(alpha, theta, learn=learn)
        fast.kernel = "compiled"
        (y0, g0), (y1, g1) = _run(eager, x, w), _run(fast, x, w)
        assert torch.equal(y0, y1) and torch.equal(g0, g1), (alpha, theta, t)
        p0, p1 = dict(eager.named_parameters()), dict(fast.named_parameters())
        names = {"leak": {"leak_logit"}, "threshold": {"threshold"}, "both": {"leak_logit", "threshold"}}[learn]
        assert set(p0) == names
        for name in p0:
            if name == "leak_logit" and t == 1:  # one micro-step: alpha multiplies U_0 = 0 only
                assert p0[name].grad == 0 and p1[name].grad == 0
                continue
            assert p0[name].grad != 0, name
            torch.testing.assert_close(p1[name].grad, p0[name].grad, rtol=1e-5, atol=1e-5)
