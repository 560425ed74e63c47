"""The one float LIF neuron of the project (paper eq. 3-4) and its surrogate gradients.

Multi-step, time-first: input current `I` of shape (T_s, ...), per micro-step
    U <- alpha * U + I_t ;  S_t = H(U - theta)  (a spike when U > theta) ;  U <- U * (1 - S_t)
i.e. a hard reset to 0. The state starts at 0 on every forward call and carries only across the
T_s micro-steps. H has a surrogate derivative in backward:
    sigmoid: k * sig(k x) * (1 - sig(k x))           (slope k, default 4)
    arctan:  (k / 2) / (1 + (pi / 2 * k * x)^2)      (SpikingJelly's ATan, default k = 2)
Every spiking layer in strl is an instance of `LIF`, so hooks and exporters find them by type.

Two kernels compute the same numbers (`LIF.kernel`, set per model by `set_lif_kernel`):
- "eager" (the default, and the reference the tests compare with): the loop below, one autograd
  graph of elementwise ops per micro-step.
- "compiled": `_MultiStepLIF`, one autograd node over all T_s micro-steps whose forward and
  backward are each one `torch.compile`d loop (fused elementwise kernels; shapes dynamic).
  Forward keeps only the potentials h_t before reset; backward runs the recursion by hand,
      dL/dh_t = dL/dU_t (1 - S_t) + (dL/dS_t - dL/dU_t h_t) sg'(h_t - theta),
      dL/dI_t = dL/dh_t,   dL/dU_{t-1} = alpha dL/dh_t      (h_t = alpha U_{t-1} + I_t),
  with the products and sums autograd forms through the eager loop, in its order. Spikes equal
  the eager kernel's exactly; gradients too wherever a micro-step holds a multiple of 16 values
  (every layer of our models), else within an ulp of the sigmoid surrogate (ATen's scalar tail
  and Inductor's vector code round apart; tests/test_lif.py). Needs a C++ compiler for
  TorchInductor; the first call of a process compiles (seconds, then cached on disk).
Without autograd (evaluation, rollouts, energy counting) the eager kernel runs `_infer_steps`,
the same recursion in 4 ops a micro-step instead of 7, with the same spikes bit for bit.

Learnable leak and threshold (`LIF(learn=...)`, ModelConfig.lif_learn; an option beside the paper's
fixed neuron, off by default): one scalar per layer each.
    "leak":      alpha = sigmoid(w), w initialised to logit(alpha) (PLIF: Fang et al., ICCV 2021,
                 "Incorporating Learnable Membrane Time Constant to Enhance Learning of Spiking
                 Neural Networks", eq. 9; their k(a) = sigmoid(a) is our alpha);
    "threshold": theta a parameter initialised to the config's, used as max(theta, THETA_MIN) so a
                 layer can never fire on nothing (the learnable threshold of LTMD, Wang et al.,
                 CVPR 2022, per layer);
    "both":      the two.
`LIF.alpha` and `LIF.theta` stay plain floats (the values in use), so every reader of a layer's
leak or threshold (exporters, energy hooks) sees the learned ones. The compiled kernel's backward
adds the two scalars' gradients from the same recursion (`_param_grads`):
    dL/dtheta = -sum_t g_t,  g_t = dL/dh_t - alpha dL/dh_{t+1} (1 - S_t)  (the surrogate's share of dL/dh_t),
    dL/dalpha = sum_t dL/dh_t U_{t-1}      (U_{t-1} = h_{t-1} (1 - S_{t-1}), U_0 = 0),
equal to the eager kernel's to float rounding (their sums run in another order).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Literal

import torch
from torch import Tensor, nn

from strl.config import LIF_LEARN
from strl.errors import ConfigError

__all__ = ["LIF", "spike", "SURROGATES", "KERNELS", "LEARN", "THETA_MIN", "set_lif_kernel"]

Kernel = Literal["eager", "compiled"]
KERNELS: tuple[str, ...] = ("eager", "compiled")
Learn = Literal["none", "leak", "threshold", "both"]
LEARN = LIF_LEARN  # which of alpha, theta a LIF learns (module docstring)
THETA_MIN = 1e-3  # floor of a learnable threshold: theta <= 0 would fire on every input (and maps to no Loihi vth)
Scalar = float | Tensor  # a LIF's alpha or theta: a float, or a 0-dim tensor when learnable


def _sigmoid_grad(x: Tensor, k: float) -> Tensor:
    sig = torch.sigmoid(k * x)
    return k * sig * (1 - sig)


def _arctan_grad(x: Tensor, k: float) -> Tensor:
    return (k / 2) / (1 + (math.pi / 2 * k * x) ** 2)


SURROGATES: dict[str, Callable[[Tensor, float], Tensor]] = {
    "sigmoid": _sigmoid_grad,
    "arctan": _arctan_grad,
}


class _Spike(torch.autograd.Function):
    """H(x) forward; the named surrogate derivative backward."""

    @staticmethod
    def forward(ctx, x: Tensor, slope: float, grad_fn: Callable[[Tensor, float], Tensor]) -> Tensor:  # type: ignore[override]
        ctx.save_for_backward(x)
        ctx.slope, ctx.grad_fn = slope, grad_fn
        return (x > 0).to(x.dtype)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None, None]:  # type: ignore[override]
        (x,) = ctx.saved_tensors
        return grad * ctx.grad_fn(x, ctx.slope), None, None


def spike(x: Tensor, surrogate: str = "sigmoid", slope: float = 4.0) -> Tensor:
    """Heaviside H(x) (0 at x = 0) with the named surrogate derivative."""
    try:
        grad_fn = SURROGATES[surrogate]
    except KeyError:
        raise ConfigError(f"unknown surrogate {surrogate!r}; choose one of {', '.join(SURROGATES)}") from None
    return _Spike.apply(x, slope, grad_fn)


def _forward_steps(current: Tensor, alpha: Scalar, theta: Scalar) -> tuple[Tensor, Tensor]:
    """Spikes and the potentials h_t before reset, (T, ...) each: the eager loop's arithmetic."""
    u = torch.zeros_like(current[0])
    spikes, hs = [], []
    for t in range(current.shape[0]):
        u = alpha * u + current[t]
        hs.append(u)
        s = (u - theta > 0).to(current.dtype)
        spikes.append(s)
        u = u * (1.0 - s)
    return torch.stack(spikes), torch.stack(hs)


def _infer_steps(current: Tensor, alpha: Scalar, theta: Scalar) -> Tensor:
    """Spikes without autograd, in fewer ops than the eager loop and with its potentials: U starts
    at 0 (so U_1 = I_1), S_t = U > theta (which is U - theta > 0 in IEEE floats) and the reset
    writes 0 where U * (1 - S) gives +-0; identical spikes (tests/test_lif.py)."""
    u = current[0]
    spikes = []
    for t in range(current.shape[0]):
        if t:
            u = u * alpha + current[t]
        s = u > theta
        spikes.append(s)
        u = u.masked_fill(s, 0.0)
    return torch.stack(spikes).to(current.dtype)


def _backward_steps(grad_spikes: Tensor, h: Tensor, alpha: Scalar, theta: Scalar, slope: float,
                    surrogate: str) -> Tensor:
    """dL/dI from dL/dS and h, formed as autograd forms it through the eager loop."""
    sg = SURROGATES[surrogate]
    last = h.shape[0] - 1
    grads = [grad_spikes[last] * sg(h[last] - theta, slope)]  # U after the last reset feeds nothing
    for t in range(last - 1, -1, -1):
        grad_v = grads[-1] * alpha  # dL/dU_t after reset, from h_{t+1} = alpha U_t + I
        keep = 1.0 - (h[t] - theta > 0).to(h.dtype)
        grad_s = grad_spikes[t] - grad_v * h[t]  # S_t feeds the output and the reset U_t = h_t (1 - S_t)
        grads.append(grad_v * keep + grad_s * sg(h[t] - theta, slope))
    return torch.stack(grads[::-1])


def _param_grads(grad_h: Tensor, h: Tensor, alpha: Tensor, theta: Tensor) -> tuple[Tensor, Tensor]:
    """(dL/dalpha, dL/dtheta) of one LIF from dL/dh and h, (T, ...) each (module docstring)."""
    fired = (h - theta > 0).to(h.dtype)
    g = grad_h.clone()
    g[:-1] -= alpha * grad_h[1:] * (1.0 - fired[:-1])
    d_alpha = (grad_h[1:] * (h[:-1] * (1.0 - fired[:-1]))).sum()
    return d_alpha, -g.sum()


@functools.cache
def _compiled() -> tuple[Callable[..., tuple[Tensor, Tensor]], Callable[..., Tensor]]:
    """The two loops compiled by TorchInductor (once per process; shapes dynamic)."""
    return torch.compile(_forward_steps, dynamic=True), torch.compile(_backward_steps, dynamic=True)


class _MultiStepLIF(torch.autograd.Function):
    """All T_s micro-steps in one autograd node, forward and backward compiled."""

    @staticmethod
    def forward(ctx, current: Tensor, alpha: Scalar, theta: Scalar, slope: float, surrogate: str) -> Tensor:  # type: ignore[override]
        # detached: Dynamo would read a non-leaf's .grad
        a, th = (v.detach() if isinstance(v, Tensor) else v for v in (alpha, theta))
        spikes, h = _compiled()[0](current.detach(), a, th)
        ctx.save_for_backward(h)
        ctx.alpha, ctx.theta, ctx.slope, ctx.surrogate = a, th, slope, surrogate
        ctx.learned = (isinstance(alpha, Tensor), isinstance(theta, Tensor))
        return spikes

    @staticmethod
    def backward(ctx, grad_spikes: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        (h,) = ctx.saved_tensors
        grad = _compiled()[1](grad_spikes.contiguous(), h, ctx.alpha, ctx.theta, ctx.slope, ctx.surrogate)
        d_alpha = d_theta = None
        if any(ctx.learned):
            d_alpha, d_theta = _param_grads(grad, h, torch.as_tensor(ctx.alpha), torch.as_tensor(ctx.theta))
        return grad, d_alpha if ctx.learned[0] else None, d_theta if ctx.learned[1] else None, None, None


class LIF(nn.Module):
    """Multi-step leaky integrate-and-fire layer with hard reset to zero (paper eq. 3-4).

    Args:
        alpha: leak factor in [0, 1) (our default 0.5; the paper gives none).
        theta: firing threshold (our default 1.0).
        surrogate: "sigmoid" or "arctan", the derivative used for H in backward.
        slope: steepness of the surrogate.
        learn: which of alpha and theta are parameters ("none", "leak", "threshold", "both"; module
            docstring); alpha and theta are then their initial values. A learnable leak needs alpha > 0.
    Input and output: (T_s, ...) time-first; output spikes are exactly 0.0 or 1.0.
    """

    def __init__(self, alpha: float = 0.5, theta: float = 1.0, surrogate: str = "sigmoid", slope: float = 4.0,
                 learn: str = "none") -> None:
        super().__init__()
        if not 0.0 <= alpha < 1.0:
            raise ConfigError(f"alpha must lie in [0, 1), got {alpha}")
        if surrogate not in SURROGATES:
            raise ConfigError(f"unknown surrogate {surrogate!r}; choose one of {', '.join(SURROGATES)}")
        if learn not in LEARN:
            raise ConfigError(f"unknown LIF learn {learn!r}; choose one of {', '.join(LEARN)}")
        if learn in ("leak", "both") and alpha <= 0.0:
            raise ConfigError("a learnable leak needs alpha > 0 (alpha = sigmoid(w) never reaches 0)")
        if learn in ("threshold", "both") and theta < THETA_MIN:
            raise ConfigError(f"a learnable threshold starts at theta >= {THETA_MIN}, got {theta}")
        self.learn = learn
        self._alpha, self._theta = float(alpha), float(theta)  # the fixed values (unused where learnable)
        if learn in ("leak", "both"):
            self.leak_logit = nn.Parameter(torch.tensor(math.log(alpha / (1.0 - alpha))))  # alpha = sigmoid(w)
        if learn in ("threshold", "both"):
            self.threshold = nn.Parameter(torch.tensor(float(theta)))
        self.surrogate = surrogate
        self.slope = float(slope)
        self.kernel: Kernel = "eager"  # how forward computes (module docstring); never the result

    def _alpha_in_use(self) -> Scalar:
        return torch.sigmoid(self.leak_logit) if self.learn in ("leak", "both") else self._alpha

    def _theta_in_use(self) -> Scalar:
        return self.threshold.clamp_min(THETA_MIN) if self.learn in ("threshold", "both") else self._theta

    @property
    def alpha(self) -> float:
        """The leak in use (the learned one where `learn` has it), as a float."""
        a = self._alpha_in_use()
        return float(a.detach()) if isinstance(a, Tensor) else a

    @property
    def theta(self) -> float:
        """The threshold in use (the learned one, floored at THETA_MIN, where `learn` has it), as a float."""
        th = self._theta_in_use()
        return float(th.detach()) if isinstance(th, Tensor) else th

    def forward(self, current: Tensor) -> Tensor:
        alpha, theta = self._alpha_in_use(), self._theta_in_use()
        if self.kernel == "compiled" and not torch.jit.is_tracing():
            if torch.is_grad_enabled() and (current.requires_grad or self.learn != "none"):
                return _MultiStepLIF.apply(current, alpha, theta, self.slope, self.surrogate)
            return _compiled()[0](current, *(v.detach() if isinstance(v, Tensor) else v for v in (alpha, theta)))[0]
        if not torch.is_grad_enabled():
            return _infer_steps(current, alpha, theta)
        u = torch.zeros_like(current[0])
        out = []
        for i_t in current:  # micro-steps
            u = alpha * u + i_t
            s = spike(u - theta, self.surrogate, self.slope)
            out.append(s)
            u = u * (1.0 - s)  # hard reset to 0
        return torch.stack(out)

    def extra_repr(self) -> str:
        return (f"alpha={self.alpha}, theta={self.theta}, surrogate={self.surrogate}, slope={self.slope}"
                + (f", learn={self.learn}" if self.learn != "none" else ""))


def set_lif_kernel(model: nn.Module, kernel: str) -> nn.Module:
    """Run every LIF of model with the named kernel ("eager" or "compiled"); returns model."""
    if kernel not in KERNELS:
        raise ConfigError(f"unknown LIF kernel {kernel!r}; choose one of {', '.join(KERNELS)}")
    for mod in model.modules():
        if isinstance(mod, LIF):
            mod.kernel = kernel  # type: ignore[assignment]
    return model
