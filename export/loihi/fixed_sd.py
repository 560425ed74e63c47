"""The spike-driven STRL (strl/spike_driven.py) in Loihi integers, and its fixed-point forward pass.

Every LIF of the variant is one Lava-style LIF population (`strl.export.loihi.fixed_point.LayerParams`,
du = 4095, dv from alpha as `strl.export.loihi.quantize`), and every Linear after the embedding reads
spikes, so it runs as a Lava Dense (8-bit mixed-sign mantissas x 2^weight_exp, BatchNorm folded
into it). Three kinds of population:
  * "dense"   q/k/v_lif and lif1: one Dense feeds them (q/k/v_proj, fc1); vth, weight_exp and the
              folded bias as `strl.export.loihi.quantize` maps a spike-fed layer.
  * "stream"  in_lif, mlp_lif and out_lif read the membrane stream U = e + sum of the o_proj and
              fc2 currents so far. Loihi sums the synaptic input of every Dense into a
              population, so all of them share one threshold, vth = 4096 (`STREAM_VTH`, lower when
              the populations' biases need it: `stream_vth`): each
              o_proj / fc2 Dense is quantised at that vth (its own weight_exp, `quantize_dense_at`),
              the token embedding e arrives from the host as a graded spike a = round(e vth / theta),
              and the folded biases of the Dense layers feeding the stream so far add up to the
              population's bias. One o_proj / fc2 current feeds every later stream population.
  * "graded"  attn_lif reads the host's attention core, (Q K^T * M) V on spikes: integer
              coincidence counts c. Its threshold theta / s (the SSA scale s folded in) maps to
              vth = round(2^k theta / s), so a = c 2^k is exact, with the largest k whose
              bound max_len x d_h x 2^k stays within |a| <= 2^17 (`attention_vth`).
Each population's leak and threshold are its LIF's own (learned ones where ModelConfig.lif_learn has
them). The stream's current unit is theta_0 / vth with theta_0 the first stream population's
(blocks.0.in_lif) threshold; a stream population of another threshold theta_i gets
vth_i = round(vth theta_i / theta_0) (the threshold it realises, theta_0 vth_i / vth, and the
difference in its report as `theta_error`; none where all are equal, as with fixed neurons).
The host keeps the embedding, the attention core and the head (float, on out_lif's spikes, then
the mean over micro-steps). LIFs run without the Dense delay, as `strl.export.loihi.fixed_paper` does. The
primitives are the bit-exact Dense and LIF of `strl.export.loihi.fixed_point`. `NetxSpikeDriven` runs every
population on its netx segment (`--to lava`; the stream's Dense sums stay in our bit-exact Dense:
a netx file is a chain), and `nir_lif` / `nir_linear` give the integers of the quantised NIR graph
(`strl-export --to nir --quantized`). The family's entry in `strl.export.loihi.families.FIXED_POINT`
names all of them.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from strl.config import ModelConfig, to_dict
from strl.export.loihi import (
    A_IN_LIMIT,
    ACT_SHIFT,
    BIAS_EXP_MAX,
    BIAS_MANT_MAX,
    DU_NO_MEMORY,
    MIXED_WEIGHT_MAX_EVEN,
    VTH_MAX,
    WEIGHT_EXP_MAX,
    WEIGHT_EXP_MIN,
    WEIGHT_RANGE_MIXED,
)
from strl.export.loihi.fixed_point import (
    Backend,
    FixedPointOverflowError,
    LayerParams,
    SignMode,
    dense_current,
    lif_steps,
    resolve_backend,
)
from strl.export.loihi.quantize import (
    FORMAT_VERSION,
    TARGET_VTH,
    NirLif,
    NirLinear,
    QuantizationError,
    QuantLayer,
    SpikingLayer,
    checked_dense,
    leak_to_dv,
    params_arrays,
    quantize_bias,
    quantize_spike_fed,
    write_fixed_point,
)
from strl.export.loihi.router import SegmentRouter, SegmentRunner
from strl.lif import LIF

__all__ = ["STREAM_VTH", "stream_vth", "StreamDense", "QuantizedSpikeDriven", "FixedPointSpikeDriven",
           "NetxSpikeDriven", "quantize_spike_driven",
           "quantize_dense_at", "attention_vth"]

STREAM_VTH = TARGET_VTH  # the largest shared threshold mantissa of the stream populations (current step theta / 4096)
BIAS_V_MAX = BIAS_MANT_MAX << BIAS_EXP_MAX  # the largest bias a LIF holds, in units of v


def stream_vth(bias_sums: list[np.ndarray], theta: float) -> int:
    """The stream populations' shared vth: STREAM_VTH, or the largest power of two below it at
    which every population's bias (the folded biases of the Dense layers feeding it so far)
    fits the 13-bit mantissa << 7, |b| 64 vth / theta <= 4095 x 2^7 (BatchNorm folding can make
    them several theta); the current step theta / vth grows as vth shrinks."""
    top = max((float(np.abs(b).max()) for b in bias_sums if b.size), default=0.0)
    if top == 0.0:
        return STREAM_VTH
    fits = BIAS_V_MAX * theta / ((1 << ACT_SHIFT) * top)
    if fits < 1:
        raise QuantizationError(f"a stream bias of {top:.3g} theta exceeds what a Loihi bias holds at any threshold")
    return int(min(STREAM_VTH, 2 ** math.floor(math.log2(fits))))


@dataclass(frozen=True, eq=False)
class StreamDense:
    """An o_proj or fc2 Dense whose current joins the membrane stream (`params.vth` is STREAM_VTH)."""

    linear: str
    params: LayerParams
    report: dict[str, Any]


def quantize_dense_at(weight: np.ndarray, theta: float, vth: int) -> tuple[np.ndarray, int, dict[str, Any]]:
    """(mantissas, weight_exp, error report) of float weights W feeding a population of threshold
    theta whose vth is given: the smallest weight_exp in -8..7 whose even 8-bit mantissas hold max|W|."""
    w, m = checked_dense(weight, theta)
    exp = WEIGHT_EXP_MIN
    if m > 0:
        exp = max(WEIGHT_EXP_MIN, math.ceil(math.log2(m * vth / (MIXED_WEIGHT_MAX_EVEN * theta))))
        while exp <= WEIGHT_EXP_MAX and m / (2.0**exp * theta / vth) > MIXED_WEIGHT_MAX_EVEN:
            exp += 1
        if exp > WEIGHT_EXP_MAX:
            raise QuantizationError(f"max|W| / theta = {m / theta:.3g} cannot be held at vth {vth} with 8-bit "
                                    "weights and weight_exp <= 7")
    unit = 2.0**exp * theta / vth
    mant = np.clip(2 * np.rint(w / (2 * unit)), WEIGHT_RANGE_MIXED[0], MIXED_WEIGHT_MAX_EVEN).astype(np.int64)
    err = mant * unit - w
    report = {"weight_step": 2 * unit, "weight_max_abs_error": float(np.abs(err).max()),
              "weight_rel_rms_error": float(np.sqrt((err**2).mean() / max((w**2).mean(), 1e-300)))}
    return mant, exp, report


def attention_vth(theta_attn: float, max_len: int, d_head: int) -> tuple[int, int]:
    """(vth, k) of the attention LIF: counts c <= max_len d_h arrive as a = c 2^k, so 2^k is the
    largest power of two with max_len d_h 2^k <= 2^17, and vth = round(2^k theta_attn)."""
    k = max(0, math.floor(math.log2(A_IN_LIMIT / max(max_len * d_head, 1))))
    vth = round(2.0**k * theta_attn)
    if not 1 <= vth <= VTH_MAX:
        raise QuantizationError(f"attention threshold {theta_attn:.3g} x 2^{k} does not fit a 17-bit vth")
    return vth, k


def _population(n: int, vth: int, alpha: float, bias: np.ndarray | None,
                theta: float) -> tuple[LayerParams, dict[str, Any]]:
    """A LIF population fed through an identity graded Dense (its inputs summed by the caller)."""
    report: dict[str, Any] = {"current_step": theta / vth}
    bm, be = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
    if bias is not None:
        v_scale = (1 << ACT_SHIFT) * vth / theta
        bm, be, clipped = quantize_bias(bias, v_scale)
        report["bias_max_abs_error"] = float(np.abs((bm * 2.0**be) / v_scale - bias).max())
        report["biases_clipped"] = clipped
    params = LayerParams(weights=np.eye(n, dtype=np.int64), vth=vth, sign_mode=SignMode.EXCITATORY, du=DU_NO_MEMORY,
                         dv=leak_to_dv(alpha), bias_mant=bm, bias_exp=be, graded=True)
    return params, report


@dataclass(frozen=True)
class QuantizedSpikeDriven:
    """The integer parameters of one spike-driven STRL: its LIF populations in forward order and
    the stream's Dense layers; `attention_shift[block]` is k of a = c 2^k."""

    model_config: ModelConfig
    layers: tuple[QuantLayer, ...]
    stream: tuple[StreamDense, ...]
    attention_shift: dict[str, int] = field(default_factory=dict)

    def layer(self, lif: str) -> QuantLayer:
        for q in self.layers:
            if q.lif == lif:
                return q
        raise KeyError(f"no quantised layer {lif!r}")

    def dense(self, linear: str) -> StreamDense:
        for s in self.stream:
            if s.linear == linear:
                return s
        raise KeyError(f"no stream Dense {linear!r}")

    def nir_lif(self, name: str) -> NirLif:
        """`NirIntegers` (`strl.export.loihi.quantize`): a population's integers. A stream population
        holds the summed biases of the stream Dense layers before it (the node's v_leak) and reads
        the embedding as a = round(e vth / theta); attn_lif reads the counts c as a = c 2^k."""
        q = self.layer(name)
        if q.kind == "dense":
            return NirLif("dense", q.params, q.current_scale)
        if "count_shift" in q.report:
            k = int(q.report["count_shift"])
            return NirLif("graded", q.params, float(2**k),
                          metadata={"count_shift": k, "input": "the attention core's coincidence counts c as "
                                                                "a = c 2^count_shift (exact)"})
        return NirLif("graded", q.params, q.current_scale, bias=True,
                      metadata={"population": "stream", "input": "the host's embedding e as a = round(e vth / "
                                "theta) plus the integer currents of every o_proj / fc2 Dense before it"})

    def nir_linear(self, name: str) -> NirLinear | None:
        """`NirIntegers`: q/k/v_proj and fc1 as their Dense (bias folded into it), o_proj and fc2
        as stream Dense layers (their biases are the stream populations'); the head None (host)."""
        for q in self.layers:
            if q.kind == "dense" and q.linear == name:
                return NirLinear("dense", q.params)
        for sd in self.stream:
            if sd.linear == name:
                return NirLinear("dense", sd.params, bias=False,
                                 metadata={"stream": "its current joins the membrane stream of every later stream "
                                                     "population, at their shared vth"})
        return None

    def report_rows(self) -> list[dict[str, Any]]:
        rows = [{**q.describe(), **q.report} for q in self.layers]
        rows += [{"layer": s.linear, "kind": "stream-dense", "linear": s.linear, "shape": list(s.params.weights.shape),
                  "vth": s.params.vth, "weight_exp": s.params.weight_exp, "du": "-", "dv": "-", **s.report}
                 for s in self.stream]
        return rows

    def save(self, out_dir: Path, force: bool = False) -> list[Path]:
        """fixed_point.npz (`<name>/<field>` as export.loihi.quantize writes them, for populations and
        stream Dense layers alike) and fixed_point.json, atomically; refuses existing files unless force."""
        arrays: dict[str, np.ndarray] = {}
        for name, p in [(q.lif, q.params) for q in self.layers] + [(s.linear, s.params) for s in self.stream]:
            arrays.update(params_arrays(name, p))
        manifest = {
            "format_version": FORMAT_VERSION, "variant": "spike-driven",
            "target": "lava-nc 0.10.0 Loihi2SimCfg(select_tag='fixed_pt'): Dense + LIF; a stream population sums every "
                      "stream Dense connected to it and the host's graded embedding",
            "model_config": to_dict(self.model_config),
            "layers": [{"lif": q.lif, "linear": q.linear, "kind": q.kind, "theta": q.theta,
                        "current_scale": q.current_scale}
                       for q in self.layers],
            "stream": [s.linear for s in self.stream], "attention_shift": self.attention_shift,
            "report": self.report_rows(),
        }
        return write_fixed_point(out_dir, arrays, manifest, force)


def _check_lifs(model: nn.Module, known: set[str]) -> None:
    for name, module in model.named_modules():
        if isinstance(module, LIF) and name not in known:
            raise QuantizationError(f"no fixed-point mapping for the LIF {name!r}; add it to export.loihi.fixed_sd")


@torch.no_grad()
def quantize_spike_driven(model: nn.Module) -> QuantizedSpikeDriven:
    """Quantise every population and Dense of a spike-driven STRL (see the module docstring)."""
    cfg: ModelConfig = model.cfg  # type: ignore[assignment]
    d = cfg.d_model
    modules = dict(model.named_modules())
    theta = model.blocks[0].in_lif.theta  # the stream's unit: theta / vth (module docstring)
    # the stream's Dense layers, in order
    feeding = [b.o_proj if k == 0 else b.fc2 for b in model.blocks for k in (0, 1)]
    sums = np.cumsum([layer.folded()[1].detach().double().numpy() for layer in feeding], axis=0)
    vth = stream_vth(list(sums), theta)
    layers: list[QuantLayer] = []
    stream: list[StreamDense] = []
    shifts: dict[str, int] = {}
    stream_bias = np.zeros(d)

    def stream_lif(name: str) -> None:
        lif = modules[name]
        vth_i = vth if lif.theta == theta else round(vth * lif.theta / theta)
        if not 1 <= vth_i <= VTH_MAX:
            raise QuantizationError(f"{name}: threshold {lif.theta:.3g} is {lif.theta / theta:.3g}x the stream's "
                                    f"{theta:.3g}, beyond a 17-bit vth at the stream's current step")
        theta_i = theta if vth_i == vth else theta * vth_i / vth  # the threshold the integers realise
        params, report = _population(d, vth_i, lif.alpha, stream_bias.copy() if stream_bias.any() else None, theta_i)
        if theta_i != lif.theta:
            report["theta_error"] = abs(theta_i - lif.theta)
        layers.append(QuantLayer(name, "stream", "graded", params, theta_i, report, lif.alpha))

    def stream_dense(name: str, layer: nn.Module) -> None:
        w, b = (t.detach().double().numpy() for t in layer.folded())
        mant, exp, report = quantize_dense_at(w, theta, vth)
        stream.append(StreamDense(name,
                                  LayerParams(weights=mant, vth=vth, weight_exp=exp, sign_mode=SignMode.MIXED), report))
        stream_bias[:] += b

    for i, block in enumerate(model.blocks):
        p = f"blocks.{i}"
        stream_lif(f"{p}.in_lif")
        for w in ("q", "k", "v"):
            spec = SpikingLayer(f"{p}.{w}_lif", f"{p}.{w}_proj", True)
            layers.append(quantize_spike_fed(spec, getattr(block, f"{w}_proj").folded_linear(),
                                             getattr(block, f"{w}_lif")))
        attn_vth, k = attention_vth(block.attn_lif.theta, cfg.max_len, d // cfg.n_heads)
        params, report = _population(d, attn_vth, block.attn_lif.alpha, None, block.attn_lif.theta)
        layers.append(QuantLayer(f"{p}.attn_lif", f"{p}.core", "graded", params, block.attn_lif.theta,
                                 {**report, "count_shift": k}, block.attn_lif.alpha))
        shifts[p] = k
        stream_dense(f"{p}.o_proj", block.o_proj)
        stream_lif(f"{p}.mlp_lif")
        layers.append(quantize_spike_fed(SpikingLayer(f"{p}.lif1", f"{p}.fc1", True),
                                         block.fc1.folded_linear(), block.lif1))
        stream_dense(f"{p}.fc2", block.fc2)
    stream_lif("out_lif")
    _check_lifs(model, {q.lif for q in layers})
    return QuantizedSpikeDriven(cfg, tuple(layers), tuple(stream), shifts)


class FixedPointSpikeDriven:
    """A quantised spike-driven STRL; call it like the float model. `spikes` keeps the last call's
    spikes per LIF, `clipped` the graded inputs clipped to |a| <= 2^17 (the embedding's).

    It runs the float model's own `forward` (nothing here restates the block order) with hooks
    that keep the membrane stream in integers: the embedding's output becomes the graded integer
    a_e, every stream Dense (o_proj, fc2) returns its Lava Dense current, so each residual sum
    adds integers (exact in float32: |U| stays far below 2^24); every population's output
    becomes its fixed-point spikes, from the spikes its Dense read (q/k/v_lif, lif1), the stream
    (in_lif, mlp_lif, out_lif) or the attention core's coincidence counts c as a = c 2^k."""

    def __init__(self, model: nn.Module, quantized: QuantizedSpikeDriven, *, backend: Backend = "auto") -> None:
        self.model = model.eval()
        self.q = quantized
        self.backend = resolve_backend(backend)
        self.spikes: dict[str, Tensor] = {}
        self.clipped: dict[str, int] = {}
        self._read: dict[str, Tensor] = {}  # the spikes a dense population's Linear read this call

    def _run(self, lif: str, a: np.ndarray, shape: tuple[int, ...]) -> tuple[np.ndarray, Tensor]:
        """Spikes of one population for its total input a (T, N, n) int64: (bool array, float tensor of `shape`)."""
        if a.size and np.abs(a).max() > A_IN_LIMIT:
            raise FixedPointOverflowError(f"{lif}: synaptic input exceeds 2^17 (the stream outgrew its vth)")
        _, _, s = lif_steps(self.q.layer(lif).params, a, record=False, backend=self.backend)
        out = torch.from_numpy(s).to(torch.float32).reshape(*shape[:3], -1)
        self.spikes[lif] = out
        return s, out

    def _dense(self, lif: str, x: np.ndarray, shape: tuple[int, ...]) -> tuple[np.ndarray, Tensor]:
        """Spikes of a population fed through its Dense by the spikes x (T, N, n_in) of another."""
        return self._run(lif, dense_current(self.q.layer(lif).params, x), shape)

    def _population(self, q: QuantLayer, x: Tensor) -> Tensor:
        """The fixed-point spikes of population q whose input is x (T, B, S, n): the spikes its Dense
        read (dense), the integer stream (stream populations) or the coincidence counts (attn_lif)."""
        t, b, s = x.shape[:3]
        a = x.reshape(t, b * s, -1).to(torch.int64).numpy()
        if q.kind == "dense":
            return self._dense(q.lif, a, (t, b, s))[1]
        if "count_shift" in q.report:  # attn_lif: a = c 2^k (the stream populations read the integer stream as is)
            a = a << q.report["count_shift"]
        return self._run(q.lif, a, (t, b, s))[1]

    def _embedding(self, e: Tensor) -> Tensor:
        """The embedding e as the stream's graded integers a_e = round(e vth / theta), clipped (the
        stream's unit: its first population's, blocks.0.in_lif)."""
        a_e = np.rint(e.double().numpy() * self.q.layer("blocks.0.in_lif").current_scale)
        self.clipped["embed"] = int((np.abs(a_e) > A_IN_LIMIT).sum())
        return torch.from_numpy(np.clip(a_e, -A_IN_LIMIT, A_IN_LIMIT)).to(torch.float32)

    def _stream_current(self, params: LayerParams, x: Tensor) -> Tensor:
        """A stream Dense's integer current for the spikes x (T, B, S, n_in), as float32."""
        t, b, s = x.shape[:3]
        a = dense_current(params, x.reshape(t, b * s, -1).to(torch.int64).numpy())
        return torch.from_numpy(a).to(torch.float32).reshape(t, b, s, -1)

    def _hooks(self) -> list[Any]:
        modules = dict(self.model.named_modules())
        handles = [modules["embed"].register_forward_hook(lambda m, inp, out: self._embedding(out))]
        for sd in self.q.stream:
            handles.append(modules[sd.linear].register_forward_hook(
                lambda m, inp, out, p=sd.params: self._stream_current(p, inp[0])))
        for q in self.q.layers:
            if q.kind == "dense":
                handles.append(modules[q.linear].register_forward_hook(
                    lambda m, inp, out, q=q: self._read.__setitem__(q.lif, inp[0])))
            handles.append(modules[q.lif].register_forward_hook(
                lambda m, inp, out, q=q: self._population(q, self._read.pop(q.lif, inp[0]))))
        return handles

    @torch.no_grad()
    def __call__(self, states: Tensor, prev_actions: Tensor, rtg: Tensor, timesteps: Tensor, mask: Tensor) -> Tensor:
        self.spikes, self.clipped, self._read = {}, {}, {}
        handles = self._hooks()
        try:  # the head reads out_lif's fixed-point spikes, then the mean over micro-steps (host)
            return self.model(states, prev_actions, rtg, timesteps, mask)
        finally:
            for h in handles:
                h.remove()


class NetxSpikeDriven(FixedPointSpikeDriven):
    """FixedPointSpikeDriven with every LIF on its netx segment's integers, run by `runner` (`--to lava`;
    `strl.export.loihi.lava_model.lava_model` builds it).
    The membrane stream's Dense currents (o_proj, fc2) are summed in integers by our bit-exact
    Dense before they reach a stream population: a netx file is a chain, and a stream
    population reads the embedding and every o_proj / fc2 current before it."""

    def __init__(self, model: nn.Module, quantized: QuantizedSpikeDriven, runner: SegmentRunner,
                 segments: Iterable[Any], **kwargs: Any) -> None:
        super().__init__(model, quantized, **kwargs)
        self.router = SegmentRouter(runner, segments)

    def _spikes(self, lif: str, x: np.ndarray, shape: tuple[int, ...]) -> tuple[np.ndarray, Tensor]:
        s = self.router.run(lif, x)
        out = torch.from_numpy(s).to(torch.float32).reshape(*shape[:3], -1)
        self.spikes[lif] = out
        return s, out

    def _run(self, lif: str, a: np.ndarray, shape: tuple[int, ...]) -> tuple[np.ndarray, Tensor]:
        if not self.router.covers(lif):
            return super()._run(lif, a, shape)
        if a.size and np.abs(a).max() > A_IN_LIMIT:
            raise FixedPointOverflowError(f"{lif}: synaptic input exceeds 2^17 (the stream outgrew its vth)")
        return self._spikes(lif, a, shape)

    def _dense(self, lif: str, x: np.ndarray, shape: tuple[int, ...]) -> tuple[np.ndarray, Tensor]:
        if not self.router.covers(lif):
            return super()._dense(lif, x, shape)
        return self._spikes(lif, x.astype(np.int64), shape)
