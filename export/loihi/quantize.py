"""Quantise the spiking layers of a trained STRL into Loihi integers (docs/deploying.md).

Every `strl.lif.LIF` of the model becomes one Lava-style LIF population (`LayerParams`):
    du = 4095                 no current memory: u is this step's synaptic input (our LIF has none)
    dv = round(4096 (1 - alpha)), at most 4095 (alpha = 0.5 gives 2048, exact)
    vth                       threshold mantissa: a spike when v > vth << 6 stands for U > theta
so one float unit of current is `scale = vth / theta` units of the synaptic input a (and
64 vth / theta units of v). Two kinds of layer, by what feeds them:
  * "dense": a Linear fed by spikes (block 0's q/k/v_proj, every mlp.fc2) runs on chip as a
    Lava Dense. Its weights become 8-bit mixed-sign mantissas (even integers in [-256, 254],
    Lava's mixed mode at 8 bits) times 2^weight_exp: with m = max|W| we take, over
    weight_exp in -8..7, vth = floor(254 * 2^weight_exp * theta / m) nearest 4096 (in log2)
    within [1, 2^17 - 1]; then one mantissa unit is 2^weight_exp theta / vth, max|W| maps to at
    most 254 and W is rounded to the nearest even mantissa. A Linear bias b becomes the LIF's
    bias: b * 64 vth / theta = bias_mant << bias_exp with the smallest bias_exp in 0..7 whose
    13-bit mantissa holds it (else clipped, and counted).
  * "graded": a LIF fed by a host op (embeddings, attention output, LayerNorm output, residual
    sums) gets the float current from the host as a graded spike through an identity Dense:
    a = round(I * vth / theta), clipped to |a| <= 2^17; vth = 4096 (`GRADED_VTH`), i.e. a
    current step of theta / 4096 and a range of 32 theta.
alpha and theta are each LIF's own (`LIF.alpha`, `LIF.theta`): the learned ones where the model
learns them (ModelConfig.lif_learn), so a learned leak or threshold is what the integers hold.
The per-layer report gives the quantisation error of weights, biases and leak. Weights exactly
on the grid, alpha = 0.5 and a power-of-two vth (theta = 1) quantise without error; see
tests/test_quantize.py for the spike trains that then agree bit for bit.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

from strl.config import ModelConfig, to_dict
from strl.errors import StrlError
from strl.export.loihi import (
    A_IN_LIMIT,
    ACT_SHIFT,
    BIAS_EXP_MAX,
    BIAS_EXP_MIN,
    BIAS_MANT_MAX,
    BIAS_MANT_MIN,
    DECAY_MAX,
    DECAY_UNITY,
    DU_NO_MEMORY,
    MIXED_WEIGHT_MAX_EVEN,
    VTH_MAX,
    WEIGHT_EXP_MAX,
    WEIGHT_EXP_MIN,
    WEIGHT_RANGE_MIXED,
)
from strl.export.loihi.fixed_point import LayerParams, SignMode
from strl.families import family_of
from strl.lif import LIF

__all__ = [
    "QuantizationError",
    "GRADED_VTH",
    "TARGET_VTH",
    "SpikingLayer",
    "QuantLayer",
    "QuantizedSTRL",
    "NirLif",
    "NirLinear",
    "NirIntegers",
    "spiking_layers",
    "checked_dense",
    "quantize_dense",
    "quantize_bias",
    "quantize_spike_fed",
    "params_arrays",
    "write_fixed_point",
    "leak_to_dv",
    "quantize_model",
    "FORMAT_VERSION",
]


class QuantizationError(StrlError, ValueError):
    """A model (or layer) that has no Loihi fixed-point form: an unknown layer, a threshold or
    weights that the 8-bit mantissas, exponents and thresholds cannot hold."""


FORMAT_VERSION = 1
GRADED_VTH = 4096  # threshold mantissa of host-fed LIFs: current step theta/4096, range +-32 theta
TARGET_VTH = 4096  # dense layers pick the weight_exp whose vth lands nearest this (v range +-32 theta)


@dataclass(frozen=True)
class SpikingLayer:
    """A LIF of the model and the Linear that feeds it; `spike_fed` means the Linear runs on chip."""

    lif: str
    linear: str
    spike_fed: bool


def spiking_layers(model: nn.Module) -> list[SpikingLayer]:
    """Every LIF of an STRL in forward order, with its feeding Linear (dotted module paths), read
    from the family's layer graph (`strl.graph`): a LIF whose input is a Linear reading spikes
    (block 0's q/k/v_proj, fed by `encode`; every mlp.fc2, fed by mlp.lif1) is spike-fed and the
    Linear runs on chip; the others read real values from the host. A LIF of the model that the
    graph does not know (the model changed) is an error, never silently left in float.
    """
    cfg: ModelConfig = model.cfg  # type: ignore[assignment]
    graph = {la.name: la for la in family_of(cfg).layers(cfg)}
    table = []
    for la in graph.values():
        if la.op == "lif":
            src = graph[la.inputs[0]]
            table.append(SpikingLayer(la.name, src.name, src.op == "linear" and src.reads == "spikes"))
    modules = dict(model.named_modules())
    known = {layer.lif for layer in table}
    for name, module in modules.items():
        if isinstance(module, LIF) and name not in known:
            raise QuantizationError(f"no fixed-point mapping for the LIF {name!r}: its family's layer "
                                    "graph does not list it")
    for layer in table:
        if not isinstance(modules.get(layer.lif), LIF):
            raise QuantizationError(f"expected a LIF at {layer.lif!r} in the model")
        if layer.spike_fed and not isinstance(modules.get(layer.linear), nn.Linear):
            raise QuantizationError(f"expected a Linear at {layer.linear!r} in the model")
    return table


def leak_to_dv(alpha: float) -> int:
    """dv = round(4096 (1 - alpha)), clipped to the 12-bit field (alpha = 0 cannot be exact)."""
    if not 0.0 <= alpha < 1.0:
        raise QuantizationError(f"alpha must lie in [0, 1), got {alpha}")
    return min(round(DECAY_UNITY * (1.0 - alpha)), DECAY_MAX)


def checked_dense(weight: np.ndarray, theta: float) -> tuple[np.ndarray, float]:
    """(W as float64, max|W|) after refusing a threshold or weights Loihi cannot map."""
    if theta <= 0:
        raise QuantizationError(f"theta must be > 0 to map onto a Loihi threshold, got {theta}")
    w = np.asarray(weight, dtype=np.float64)
    if not np.all(np.isfinite(w)):
        raise QuantizationError("weights must be finite")
    return w, float(np.abs(w).max())


def quantize_dense(weight: np.ndarray, theta: float) -> tuple[np.ndarray, int, int]:
    """(mantissas, weight_exp, vth) for float weights W (n_out, n_in) feeding a LIF of threshold theta."""
    w, m = checked_dense(weight, theta)
    if m == 0.0:
        return np.zeros(w.shape, dtype=np.int64), 0, TARGET_VTH
    best: tuple[float, int, int] | None = None
    for exp in range(WEIGHT_EXP_MIN, WEIGHT_EXP_MAX + 1):
        vth = math.floor(MIXED_WEIGHT_MAX_EVEN * 2.0**exp * theta / m)
        if 1 <= vth <= VTH_MAX:
            dist = abs(math.log2(vth) - math.log2(TARGET_VTH))
            if best is None or dist < best[0]:
                best = (dist, exp, vth)
    if best is None:
        raise QuantizationError(f"max|W| / theta = {m / theta:.3g} cannot be held with 8-bit weights, weight_exp "
                                "-8..7 and vth < 2^17")
    _, exp, vth = best
    unit = 2.0**exp * theta / vth  # float value of one mantissa unit
    mant = 2 * np.rint(w / (2 * unit))  # nearest even: the mixed-mode 8-bit grid
    return np.clip(mant, WEIGHT_RANGE_MIXED[0], MIXED_WEIGHT_MAX_EVEN).astype(np.int64), exp, vth


def quantize_bias(bias: np.ndarray, v_scale: float) -> tuple[np.ndarray, np.ndarray, int]:
    """(bias_mant, bias_exp, n_clipped) with bias_mant << bias_exp ~ bias * v_scale, per neuron."""
    target = np.asarray(bias, dtype=np.float64) * v_scale
    exp = np.full(target.shape, BIAS_EXP_MIN, dtype=np.int64)
    for e in range(BIAS_EXP_MIN, BIAS_EXP_MAX + 1):  # smallest exponent whose 13-bit mantissa holds the value
        exp = np.where(np.abs(np.rint(target / 2.0**exp)) > BIAS_MANT_MAX, e, exp)
    mant = np.rint(target / 2.0**exp)
    clipped = int((np.abs(mant) > BIAS_MANT_MAX).sum())
    return np.clip(mant, BIAS_MANT_MIN, BIAS_MANT_MAX).astype(np.int64), exp, clipped


@dataclass(frozen=True, eq=False)
class QuantLayer:
    """One LIF population in Loihi integers, the feeding Linear's name, and its error report."""

    lif: str
    linear: str
    kind: str  # "dense" (Linear on chip, spike input) or "graded" (host current as graded spikes)
    params: LayerParams
    theta: float
    report: dict[str, Any]
    # the float LIF's leak (its own: a learned one where ModelConfig.lif_learn has it); None: the config's alpha
    alpha: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("dense", "graded"):
            raise QuantizationError(f"{self.lif}: kind must be 'dense' or 'graded', got {self.kind!r}")
        if not self.theta > 0:
            raise QuantizationError(f"{self.lif}: theta must be > 0, got {self.theta}")
        if self.kind == "graded" and not self.params.graded:
            raise QuantizationError(f"{self.lif}: a graded layer needs graded=True parameters")

    def describe(self) -> dict[str, Any]:
        """The report row's fields of this layer (its error report is added by the caller)."""
        p = self.params
        return {"layer": self.lif, "kind": self.kind, "linear": self.linear,
                "shape": list(p.weights.shape), "vth": p.vth,
                "weight_exp": p.weight_exp, "du": p.du, "dv": p.dv}

    @property
    def current_scale(self) -> float:
        """Units of the synaptic input a per float unit of current: vth / theta."""
        return self.params.vth / self.theta


@dataclass(frozen=True, eq=False)
class NirLif:
    """What a quantised NIR graph (`strl.export.nir.writer.quantized_graph`) writes for one LIF: its
    integers, the units a of what the host sends it, and whether the population holds its bias."""

    kind: str  # "dense" (its Linear runs on chip, spikes in) | "graded" (graded spikes in)
    params: LayerParams
    current_scale: float  # a units per unit of the host value feeding it (its `input_scale` Scale node)
    bias: bool = False  # True: bias_mant << bias_exp is the population's own (the node's v_leak, / 64)
    metadata: dict[str, Any] = field(default_factory=dict)  # the family's own fields


@dataclass(frozen=True, eq=False)
class NirLinear:
    """What a quantised NIR graph writes for one Linear: "dense" (on chip, spikes in: the mantissas
    x 2^weight_exp of `params`, its bias from `params` unless `bias` is False, when the populations
    it feeds hold it) or "graded" (host-fed: W and b x `current_scale`, rounded by the host)."""

    kind: str
    params: LayerParams | None = None  # dense
    current_scale: float = 1.0  # graded
    bias: bool = True
    metadata: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class NirIntegers(Protocol):
    """A family's quantised form as `quantized_graph` reads it, by the names of its layer graph."""

    def nir_lif(self, name: str) -> NirLif:
        """The integers of the LIF `name`."""
        ...

    def nir_linear(self, name: str) -> NirLinear | None:
        """The integers of the Linear `name`; None for a float layer the host runs (the head)."""
        ...


def quantize_spike_fed(spec: SpikingLayer, linear: nn.Linear, lif: LIF) -> QuantLayer:
    """A spike-fed Linear and its LIF as one Lava Dense + LIF population (kind \"dense\")."""
    w = linear.weight.detach().double().numpy()
    mant, exp, vth = quantize_dense(w, lif.theta)
    unit = 2.0**exp * lif.theta / vth
    err = mant * unit - w
    v_scale = (1 << ACT_SHIFT) * vth / lif.theta  # v units per float unit of current
    report: dict[str, Any] = {
        "weight_step": 2 * unit,
        "weight_max_abs_error": float(np.abs(err).max()),
        "weight_rel_rms_error": float(np.sqrt((err**2).mean() / max((w**2).mean(), 1e-300))),
        "weights_clipped": int((np.abs(np.rint(w / (2 * unit)) * 2) > -WEIGHT_RANGE_MIXED[0]).sum()),
    }
    if linear.bias is not None:
        b = linear.bias.detach().double().numpy()
        bm, be, clipped = quantize_bias(b, v_scale)
        report["bias_max_abs_error"] = float(np.abs((bm * 2.0**be) / v_scale - b).max())
        report["biases_clipped"] = clipped
    else:
        bm, be = np.zeros(mant.shape[0], dtype=np.int64), np.zeros(mant.shape[0], dtype=np.int64)
    dv = leak_to_dv(lif.alpha)
    params = LayerParams(weights=mant, vth=vth, weight_exp=exp, sign_mode=SignMode.MIXED, du=DU_NO_MEMORY, dv=dv,
                         bias_mant=bm, bias_exp=be, graded=False)
    return QuantLayer(spec.lif, spec.linear, "dense", params, lif.theta, report, lif.alpha)


def _graded_layer(spec: SpikingLayer, lif: LIF, n: int) -> QuantLayer:
    if lif.theta <= 0:
        raise QuantizationError(f"{spec.lif}: theta must be > 0 to map onto a Loihi threshold, got {lif.theta}")
    params = LayerParams(weights=np.eye(n, dtype=np.int64), vth=GRADED_VTH, sign_mode=SignMode.EXCITATORY,
                         du=DU_NO_MEMORY, dv=leak_to_dv(lif.alpha), graded=True)
    report = {"current_step": lif.theta / GRADED_VTH, "current_range": A_IN_LIMIT * lif.theta / GRADED_VTH}
    return QuantLayer(spec.lif, spec.linear, "graded", params, lif.theta, report, lif.alpha)


def _width(model: nn.Module, spec: SpikingLayer) -> int:
    modules = dict(model.named_modules())
    lin = modules.get(spec.linear)
    return int(lin.out_features) if isinstance(lin, nn.Linear) else int(model.cfg.d_model)  # type: ignore[union-attr]


@dataclass(frozen=True)
class QuantizedSTRL:
    """The integer parameters of every spiking layer of one STRL, in forward order."""

    model_config: ModelConfig
    layers: tuple[QuantLayer, ...]

    def __post_init__(self) -> None:
        names = [layer.lif for layer in self.layers]
        if len(set(names)) != len(names):
            raise QuantizationError("duplicate layer names")

    def layer(self, lif: str) -> QuantLayer:
        for layer in self.layers:
            if layer.lif == lif:
                return layer
        raise KeyError(f"no quantised layer {lif!r}")

    def nir_lif(self, name: str) -> NirLif:
        """`NirIntegers`: a LIF as its population (a Dense's bias is the Linear node's)."""
        q = self.layer(name)
        return NirLif(q.kind, q.params, q.current_scale)

    def nir_linear(self, name: str) -> NirLinear | None:
        """`NirIntegers`: a spike-fed Linear as its Dense, a host-fed one scaled to a; the head None."""
        for q in self.layers:
            if q.linear == name:
                return NirLinear("dense", q.params) if q.kind == "dense" else NirLinear("graded",
                                                                                        current_scale=q.current_scale)
        return None

    def report_rows(self) -> list[dict[str, Any]]:
        return [{**q.describe(), "alpha_error": abs((1 - q.params.dv / DECAY_UNITY)
                                                    - (self.model_config.alpha if q.alpha is None else q.alpha)),
                 **q.report}
                for q in self.layers]

    def save(self, out_dir: Path, force: bool = False) -> list[Path]:
        """Write fixed_point.npz (integers) and fixed_point.json (manifest and report), atomically.

        Keys of the npz: `<lif>/<field>` for field in weights (n_out, n_in), bias_mant, bias_exp
        (n_out,), vth, weight_exp, num_weight_bits, du, dv, sign_mode; `LayerParams(**fields)`
        rebuilds each layer (graded layers hold an identity Dense). Refuses existing files
        unless force.
        """
        arrays: dict[str, np.ndarray] = {}
        for q in self.layers:
            arrays.update(params_arrays(q.lif, q.params))
        manifest = {
            "format_version": FORMAT_VERSION,
            "target": "lava-nc 0.10.0 Loihi2SimCfg(select_tag='fixed_pt'): Dense (sign_mode numbered as "
                      "lava SignMode) + LIF",
            "model_config": to_dict(self.model_config),
            "layers": [{"lif": q.lif, "linear": q.linear, "kind": q.kind, "theta": q.theta,
                        "current_scale": q.current_scale} for q in self.layers],
            "report": self.report_rows(),
        }
        return write_fixed_point(out_dir, arrays, manifest, force)


def params_arrays(name: str, p: LayerParams) -> dict[str, np.ndarray]:
    """The npz entries `<name>/<field>` of one layer's integers (int32), as fixed_point.npz holds them."""
    arrays = {f"{name}/{f}": np.asarray(getattr(p, f), dtype=np.int32) for f in ("weights", "bias_mant", "bias_exp")}
    arrays.update({f"{name}/{f}": np.array(getattr(p, f), dtype=np.int32)
                   for f in ("vth", "weight_exp", "num_weight_bits", "du", "dv")})
    arrays[f"{name}/sign_mode"] = np.array(int(p.sign_mode), dtype=np.int32)
    return arrays


def write_fixed_point(out_dir: Path, arrays: dict[str, np.ndarray], manifest: dict[str, Any],
                      force: bool = False) -> list[Path]:
    """Write out_dir/fixed_point.npz and fixed_point.json atomically; refuses existing files unless force."""
    from strl.export.output import atomic_output, check_targets

    out_dir = Path(out_dir)
    npz, js = out_dir / "fixed_point.npz", out_dir / "fixed_point.json"
    check_targets([npz, js], force)
    with atomic_output(npz, force) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)
    with atomic_output(js, force) as tmp:
        tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    return [npz, js]


@torch.no_grad()
def quantize_model(model: nn.Module) -> QuantizedSTRL:
    """Quantise every spiking layer of an STRL (see the module docstring for the mapping)."""
    modules = dict(model.named_modules())
    layers = []
    for spec in spiking_layers(model):
        lif = modules[spec.lif]
        if spec.spike_fed:
            layers.append(quantize_spike_fed(spec, modules[spec.linear], lif))  # type: ignore[arg-type]
        else:
            layers.append(_graded_layer(spec, lif, _width(model, spec)))  # type: ignore[arg-type]
    return QuantizedSTRL(model.cfg, tuple(layers))  # type: ignore[arg-type]
