"""The one float LIF neuron of the project (paper eq. 3-4) and its surrogate gradients.

Multi-step, time-first: input current `I` of shape (T_s, ...), per micro-step
    U <- alpha * U + I_t ;  S_t = H(U - theta)  (a spike when U > theta) ;  U <- U * (1 - S_t)
i.e. a hard reset to 0. The state starts at 0 on every forward call and carries only across the
T_s micro-steps. H has a surrogate derivative in backward:
    sigmoid: k * sig(k x) * (1 - sig(k x))           (slope k, default 4)
    arctan:  (k / 2) / (1 + (pi / 2 * k * x)^2)      (SpikingJelly's ATan, default k = 2)
Every spiking layer in strl is an instance of `LIF`, so hooks and exporters find them by type.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor, nn

from strl.errors import ConfigError

__all__ = ["LIF", "spike", "SURROGATES"]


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


class LIF(nn.Module):
    """Multi-step leaky integrate-and-fire layer with hard reset to zero (paper eq. 3-4).

    Args:
        alpha: leak factor in [0, 1) (our default 0.5; the paper gives none).
        theta: firing threshold (our default 1.0).
        surrogate: "sigmoid" or "arctan", the derivative used for H in backward.
        slope: steepness of the surrogate.
    Input and output: (T_s, ...) time-first; output spikes are exactly 0.0 or 1.0.
    """

    def __init__(self, alpha: float = 0.5, theta: float = 1.0, surrogate: str = "sigmoid", slope: float = 4.0) -> None:
        super().__init__()
        if not 0.0 <= alpha < 1.0:
            raise ConfigError(f"alpha must lie in [0, 1), got {alpha}")
        if surrogate not in SURROGATES:
            raise ConfigError(f"unknown surrogate {surrogate!r}; choose one of {', '.join(SURROGATES)}")
        self.alpha = float(alpha)
        self.theta = float(theta)
        self.surrogate = surrogate
        self.slope = float(slope)

    def forward(self, current: Tensor) -> Tensor:
        u = torch.zeros_like(current[0])
        out = []
        for i_t in current:  # micro-steps
            u = self.alpha * u + i_t
            s = spike(u - self.theta, self.surrogate, self.slope)
            out.append(s)
            u = u * (1.0 - s)  # hard reset to 0
        return torch.stack(out)

    def extra_repr(self) -> str:
        return f"alpha={self.alpha}, theta={self.theta}, surrogate={self.surrogate}, slope={self.slope}"
