"""The paper's STRL (`variant="paper"`) in fixed point: its forward pass and its Lava run.

`FixedPointSTRL(model, quantized)` runs the forward pass of `strl.model.STRL` step for step,
replacing each spiking layer by its Loihi integers from `strl.export.loihi.quantize`:
    dense layers    spikes (0/1) -> Dense (8-bit mantissas, 2^weight_exp) -> LIF, all integers
    graded layers   float current from the host -> a = round(I vth / theta) -> LIF, integers
and keeping in float what Loihi cannot run: the token embeddings, Linears fed by real values
(q/k/v_proj after block 0, o_proj, fc1), softmax attention, LayerNorm, residual sums, the mean
over micro-steps and the head. LIFs run with `delay=False` (the T_s micro-steps stay aligned;
on Lava each Dense adds one step of latency, which shifts spike trains but does not change them).
`NetxSTRL` is the same pass with every LIF on its netx segment (`--to lava`). Both are the
family's entry in `strl.export.loihi.families.FIXED_POINT`; `strl.export.loihi.fixed_strl.compare` runs
any family's pass against the float model.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from strl.export.loihi import A_IN_LIMIT
from strl.export.loihi.fixed_point import Backend, FixedPointOverflowError, dense_current, lif_steps, resolve_backend
from strl.export.loihi.quantize import QuantizedSTRL, QuantLayer
from strl.export.loihi.router import SegmentRouter, SegmentRunner

__all__ = ["FixedPointSTRL", "NetxSTRL"]


class FixedPointSTRL:
    """A quantised STRL; call it like the float model. `spikes` keeps the last call's spikes.

    It runs the float model's own `forward` (nothing here restates the block order) with a hook
    on every quantised LIF that replaces its output by the fixed-point spikes: a dense layer's
    synaptic input is the Lava Dense of the spikes its Linear read (stashed by a hook on the
    Linear), a graded layer's is the host's float current, the LIF's own input, rounded to the
    graded integer a. Everything downstream then computes on the fixed-point spikes.
    `backend` picks the fixed-point simulator's LIF loop (`strl.export.loihi.fixed_point.resolve_backend`)."""

    def __init__(self, model: nn.Module, quantized: QuantizedSTRL, *, backend: Backend = "auto") -> None:
        self.model = model.eval()
        self.q = quantized
        self.backend = resolve_backend(backend)
        self.spikes: dict[str, Tensor] = {}
        self.clipped: dict[str, int] = {}  # graded inputs clipped to |a| <= 2^17, per layer
        self._read: dict[str, Tensor] = {}  # the spikes a dense layer's Linear read this call

    def _lif(self, q: QuantLayer, spikes_in: Tensor | None, current: Tensor) -> Tensor:
        """Spikes (T, B, S, n) of one fixed-point layer: from the spikes its Linear read (dense)
        or from its float input current (graded), both (T, B, S, .)."""
        t, b, s = current.shape[:3]
        if q.kind == "dense":  # spikes in: the Linear runs on chip as a Lava Dense
            a = dense_current(q.params, spikes_in.reshape(t, b * s, -1).to(torch.int64).numpy())
            if a.size and np.abs(a).max() > A_IN_LIMIT:
                raise FixedPointOverflowError(f"{q.lif}: synaptic input exceeds 2^17 (weights too large for vth)")
        else:  # the host computes the current and sends it as graded spikes
            a = np.rint(current.reshape(t, b * s, -1).double().numpy() * q.current_scale)
            self.clipped[q.lif] = self.clipped.get(q.lif, 0) + int((np.abs(a) > A_IN_LIMIT).sum())
            a = np.clip(a, -A_IN_LIMIT, A_IN_LIMIT).astype(np.int64)
        _, _, spikes = lif_steps(q.params, a, record=False, backend=self.backend)
        out = torch.from_numpy(spikes).to(torch.float32).reshape(t, b, s, -1)
        self.spikes[q.lif] = out
        return out

    def _hooks(self) -> list[Any]:
        modules = dict(self.model.named_modules())
        handles = []
        for q in self.q.layers:
            if q.kind == "dense":
                handles.append(modules[q.linear].register_forward_hook(
                    lambda m, inp, out, q=q: self._read.__setitem__(q.lif, inp[0])))
            handles.append(modules[q.lif].register_forward_hook(
                lambda m, inp, out, q=q: self._lif(q, self._read.pop(q.lif, None), inp[0])))
        return handles

    @torch.no_grad()
    def __call__(self, states: Tensor, prev_actions: Tensor, rtg: Tensor, timesteps: Tensor, mask: Tensor) -> Tensor:
        self.spikes, self.clipped, self._read = {}, {}, {}
        handles = self._hooks()
        try:
            return self.model(states, prev_actions, rtg, timesteps, mask)
        finally:
            for h in handles:
                h.remove()


class NetxSTRL(FixedPointSTRL):
    """FixedPointSTRL with every LIF on its netx segment's integers (`strl.export.loihi.netx.netx_segments`),
    run by `runner` (`strl.export.loihi.lava_model.lava_model` builds it)."""

    def __init__(self, model: nn.Module, quantized: QuantizedSTRL, runner: SegmentRunner, segments: Iterable[Any],
                 **kwargs: Any) -> None:
        super().__init__(model, quantized, **kwargs)
        self.router = SegmentRouter(runner, segments)

    def _lif(self, q: QuantLayer, spikes_in: Tensor | None, current: Tensor) -> Tensor:
        if not self.router.covers(q.lif):
            return super()._lif(q, spikes_in, current)
        t, b, s = current.shape[:3]
        a = np.zeros((t, b * s, 0), dtype=np.int64)  # a later layer of a chain: its input stays inside the segment
        if self.router.is_first(q.lif):
            seg = self.router.segments[q.lif]
            if seg.input_kind == "spikes":
                a = spikes_in.reshape(t, b * s, -1).to(torch.int64).numpy()
            else:  # the host's current as graded integers, as netx receives them
                first = seg.layers[0]
                scale = first.params.vth / first.theta
                a = np.clip(np.rint(current.reshape(t, b * s, -1).double().numpy() * scale), -A_IN_LIMIT,
                            A_IN_LIMIT).astype(np.int64)
        out = torch.from_numpy(self.router.run(q.lif, a)).to(torch.float32).reshape(t, b, s, -1)
        self.spikes[q.lif] = out
        return out
