"""The spiking feed-forward segments of STRL as lava-dl netx HDF5 files (h5py only).

A netx file describes a chain of layers that lava-dl's `netx.hdf5.Network` turns into Lava
processes (docs/deploying.md):
    /layer/0/{type="input", shape}  the input: spikes, or graded integers (load the file with
                                    `netx.hdf5.Network(path, input_message_bits=24)` then)
    /layer/<i>/type                 "dense"
    /layer/<i>/shape                (n,)
    /layer/<i>/weight               (n_out, n_in) integers, dense only (netx finds sign mode,
                                    weight bits and exponent itself: `optimize_weight_bits`)
    /layer/<i>/bias                 (n,) integers: bias_mant, with bias_exp fixed at 6 by netx
    /layer/<i>/neuron/{type="CUBA", iDecay, vDecay, vThMant, refDelay, gradedSpike}
netx builds `LIF(vth=vThMant, du=iDecay - 1, dv=vDecay, bias_exp=6)`, so we write
iDecay = du + 1 = 4096 (no current memory: our LIF has none) and vDecay = dv.

Which segments. Every LIF of the model runs in a segment, read from its family's layer graph
(`strl.graph`, `netx_segments`): a chain of LIFs, each fed by a Linear reading the spikes of the
one before it, is one file; a LIF whose input the host (or the membrane stream's integer sum)
computes starts a segment with graded input. For the paper's STRL (tiny preset, 2 blocks: 11
files, 13 LIFs):
    encode                  input (graded: the embedding e, a = round(e vth / theta)) -> identity dense -> LIF
    blocks.0.attn.{q,k,v}   input (`encode`'s binary spikes) -> dense q/k/v_proj -> LIF
    blocks.<i>.attn.{q,k,v} (i > 0) input (graded: X W + b of the host, X = Z + Y real) -> identity dense -> LIF
    blocks.<i>.attn.o       input (graded: A W_O of the host) -> identity dense -> o_lif
    blocks.<i>.mlp          input (graded: fc1(Z) from the host) -> identity dense -> lif1 -> dense fc2 -> lif2
and for a membrane-stream family every population (in_lif, attn_lif, mlp_lif -> fc1 -> lif1, out_lif
graded; q/k/v behind their dense from in_lif's spikes). (netx's own "input" layer with a neuron
takes its input only through the bias, so a graded-input LIF sits behind an identity dense, exactly
as `strl.export.loihi.quantize` models it.) A graded-input file runs only when loaded with
`netx.hdf5.Network(path, input_message_bits=24)`: with netx's default of binary input messages
its neurons receive nothing and stay silent (the file's `strl` attribute says "graded";
`strl.export.loihi.lava.netx_run` reads it).
Parameters. netx has no weight exponent of its own and fixes bias_exp = 6, so `strl.export.loihi.quantize`'s
per-layer weight_exp does not carry over bit for bit. We quantise each dense layer on the grid
netx holds, with the same rules otherwise (8-bit even mixed-sign mantissas, max|W| -> 254,
dv = round(4096 (1 - alpha)) by `strl.export.loihi.quantize.leak_to_dv`, du = 4095):
    vth = floor(254 theta / max|W|)   (weight_exp = 0; one mantissa unit is theta / vth)
    bias_mant = round(b vth / theta)  (added to v as bias_mant << 6, i.e. b in units of 64 v)
and graded input layers keep the fixed-point model's own vth (`strl.export.loihi.quantize.GRADED_VTH` for the
paper's STRL; the stream's and the attention LIF's in a membrane-stream family) and bias (bias_exp 6:
exact when the fixed-point bias has bias_exp >= 6, else re-rounded, the error in the report). The resulting
`LayerParams` are what our fixed-point simulator runs; tests/test_export_netx.py checks Lava's netx on the
written file against it bit for bit (u, v and spikes of every layer, every step).

Time. In STRL a neuron's state lives for the T_s micro-steps of one token and is reset before
the next. A netx network run over many steps keeps its state (that is how the tests drive it:
one long integer sequence, compared step by step). To run tokens back to back as STRL does,
feed them as one stream of T_s steps per token and load with
`Network(path, reset_interval=T_s, reset_offset=1)` (`NETX_RESET_OFFSET`; lava-dl's LIFReset,
whose offset netx moves one step later per layer to follow the Dense delays): layer i's spikes
for token k, micro-step j, then appear at stream step k T_s + i + 1 + j, equal bit for bit to the
token run alone from a fresh state (tests/test_export_netx.py). With netx's default offset 0 the
resets land one step early and only 42-67% of the spikes agree. The recipe is in the file's
`strl` attribute (`per_token_reset`).

Lava side: `strl.export.loihi.lava.netx_run` (`python -m strl.export.loihi.lava.netx_run NET.h5 IN.npz OUT.npz`, in
the Python 3.10 Lava environment) loads a written file with lava-dl's `netx.hdf5.Network`, runs
it in lava-nc's fixed_pt models and records each layer's u, v and spikes after every step.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from strl.export.loihi import (
    BIAS_MANT_MAX,
    BIAS_MANT_MIN,
    DU_NO_MEMORY,
    MIXED_WEIGHT_MAX_EVEN,
    NETX_BIAS_EXP,
    NETX_IDECAY_OFFSET,
    VTH_MAX,
    WEIGHT_RANGE_MIXED,
)
from strl.export.loihi.families import fixed_point_family
from strl.export.loihi.fixed_point import Backend, LayerParams, SignMode, run_chain
from strl.export.loihi.quantize import QuantizationError, QuantLayer, checked_dense, leak_to_dv
from strl.families import family_of
from strl.files import write_hdf5
from strl.graph import CHIP

# Network(..., reset_interval=T_s, reset_offset=1): per-token resets aligned (tested against Lava)
NETX_RESET_OFFSET = 1

__all__ = ["NETX_RESET_OFFSET", "NetxLayer", "NetxSegment", "netx_dense", "netx_segments", "write_netx", "read_netx",
           "run_fixed", "export_netx"]



@dataclass(frozen=True, eq=False)
class NetxLayer:
    """One netx dense layer (synapse + CUBA neuron) standing for one LIF of the model."""

    lif: str  # the model's LIF this layer stands for
    params: LayerParams
    theta: float
    report: dict[str, Any]


@dataclass(frozen=True, eq=False)
class NetxSegment:
    name: str
    layers: tuple[NetxLayer, ...]
    input_kind: str  # "spikes" (binary, from `source`) | "graded" (integer current from the host)
    source: str
    t_steps: int  # micro-steps per token: the neuron state's lifetime in STRL

    @property
    def n_in(self) -> int:
        return self.layers[0].params.n_in


def netx_dense(weight: np.ndarray, bias: np.ndarray | None, theta: float,
               alpha: float) -> tuple[LayerParams, dict[str, Any]]:
    """A dense layer on the grid netx holds (weight_exp 0, bias_exp 6); see the module docstring."""
    w, m = checked_dense(weight, theta)
    vth = VTH_MAX if m == 0 else math.floor(MIXED_WEIGHT_MAX_EVEN * theta / m)
    if vth < 1:
        raise QuantizationError(f"max|W| / theta = {m / theta:.3g} exceeds 254: not representable "
                                "with netx's weight_exp 0")
    vth = min(vth, VTH_MAX)
    unit = theta / vth
    mant = np.clip(2 * np.rint(w / (2 * unit)), WEIGHT_RANGE_MIXED[0], MIXED_WEIGHT_MAX_EVEN).astype(np.int64)
    report: dict[str, Any] = {"vth": vth, "weight_step": 2 * unit,
                              "weight_max_abs_error": float(np.abs(mant * unit - w).max())}
    n = w.shape[0]
    if bias is None:
        bm = np.zeros(n, dtype=np.int64)
    else:
        target = np.rint(np.asarray(bias, dtype=np.float64) * vth / theta)
        report["biases_clipped"] = int(((target < BIAS_MANT_MIN) | (target > BIAS_MANT_MAX)).sum())
        bm = np.clip(target, BIAS_MANT_MIN, BIAS_MANT_MAX).astype(np.int64)
        report["bias_max_abs_error"] = float(np.abs(bm * unit - bias).max())
    params = LayerParams(weights=mant, vth=vth, weight_exp=0, sign_mode=SignMode.MIXED,
                         du=DU_NO_MEMORY, dv=leak_to_dv(alpha),
                         bias_mant=bm, bias_exp=np.full(n, NETX_BIAS_EXP, dtype=np.int64))
    return params, report


def _graded_layer(q: QuantLayer) -> NetxLayer:
    """A LIF fed by the host's graded integers, as the fixed-point model quantised it: an
    identity Dense into the population. netx fixes bias_exp = 6, so a population bias
    (a membrane stream's folded biases) is carried as bias_mant << (bias_exp - 6) where
    that is exact, and otherwise re-rounded to bias_exp 6 (the error is in the report)."""
    p = q.params
    n = p.n_out
    exact = p.bias_mant << np.maximum(p.bias_exp - NETX_BIAS_EXP, 0)
    report: dict[str, Any] = {"vth": p.vth, "current_scale": p.vth / q.theta}
    if not p.bias_mant.any() or (np.all(p.bias_exp >= NETX_BIAS_EXP) and np.all(np.abs(exact) <= BIAS_MANT_MAX)):
        bm = exact.astype(np.int64)
    else:
        value = p.bias_mant * 2.0 ** p.bias_exp.astype(np.float64)  # the bias in units of v
        target = np.rint(value / 2.0**NETX_BIAS_EXP)
        bm = np.clip(target, BIAS_MANT_MIN, BIAS_MANT_MAX).astype(np.int64)
        report["bias_v_max_abs_error"] = float(np.abs(bm * 2.0**NETX_BIAS_EXP - value).max())
        report["biases_clipped"] = int((bm != target).sum())
    params = LayerParams(weights=np.eye(n, dtype=np.int64), vth=p.vth, sign_mode=SignMode.EXCITATORY, du=p.du, dv=p.dv,
                         bias_mant=bm, bias_exp=np.full(n, NETX_BIAS_EXP, dtype=np.int64), graded=True)
    return NetxLayer(q.lif, params, q.theta, report)


def _dense_layer(name: str, linear: Any, lif: Any) -> NetxLayer:
    """A spike-fed Linear (a LinearBN folds its normalisation first) and its LIF on netx's grid."""
    linear = linear.folded_linear() if hasattr(linear, "folded_linear") else linear
    w = linear.weight.detach().double().numpy()
    b = None if linear.bias is None else linear.bias.detach().double().numpy()
    params, report = netx_dense(w, b, lif.theta, lif.alpha)
    return NetxLayer(name, params, lif.theta, report)


def _segment_name(lifs: list[str]) -> str:
    """blocks.0.attn.q_lif -> blocks.0.attn.q; a chain is named by its layers' common prefix
    (blocks.0.mlp.lif1 + lif2 -> blocks.0.mlp) unless its first LIF is named x_lif (-> x)."""
    if lifs[0].endswith("_lif"):
        return lifs[0][: -len("_lif")]
    parts = [name.split(".") for name in lifs]
    common = [p[0] for p in zip(*parts) if len(set(p)) == 1]
    return ".".join(common) or lifs[0]


def netx_segments(model: Any, quantized: Any = None) -> list[NetxSegment]:
    """Every LIF of a spiking model in netx segments, read from its family's layer graph
    (`strl.graph`): a LIF whose Linear reads the spikes of a LIF with no other reader extends
    that LIF's segment (a chain: lif1 -> fc2 -> lif2); a LIF whose Linear reads the spikes of
    a LIF with several readers (encode -> q/k/v_proj) starts a segment with spike input; any
    other LIF (fed by the host: the embedding, the attention core, a graded Linear, a
    membrane-stream sum) starts a segment with graded input, on the fixed-point model's own
    integers (`quantized`, default: `strl.export.loihi.families.fixed_point_family(cfg).quantize(model)`)."""
    cfg = model.cfg
    graph = {la.name: la for la in family_of(cfg).layers(cfg)}
    readers: dict[str, int] = {}
    for la in graph.values():
        for src in la.inputs:
            readers[src] = readers.get(src, 0) + 1
    q = quantized if quantized is not None else fixed_point_family(cfg).quantize(model)
    modules = dict(model.named_modules())
    chains: list[list[NetxLayer]] = []
    meta: list[tuple[str, str]] = []  # (input kind, source) per chain
    tail: dict[str, int] = {}  # LIF -> the chain it ends
    for la in (la for la in graph.values() if la.op == "lif"):
        src = graph[la.inputs[0]]
        pre = src.inputs[0] if src.op == "linear" and src.reads == "spikes" and src.inputs else None
        if pre is not None and graph[pre].op == "lif":
            layer = _dense_layer(la.name, modules[src.name], modules[la.name])
            if pre in tail and readers[pre] == 1:
                i = tail.pop(pre)
                chains[i].append(layer)
                tail[la.name] = i
                continue
            chains.append([layer])
            meta.append(("spikes", pre))
        else:
            chains.append([_graded_layer(q.layer(la.name))])
            # a stream sum is on chip
            meta.append(("graded", f"{'integer sum' if src.place == CHIP else 'host'}: {src.name}"))
        tail[la.name] = len(chains) - 1
    segs = [NetxSegment(_segment_name([nl.lif for nl in c]), tuple(c), kind, source, cfg.t_steps)
            for c, (kind, source) in zip(chains, meta)]
    if len({s.name for s in segs}) != len(segs):
        raise ValueError(f"netx segment names collide: {[s.name for s in segs]}")
    return segs


# --------------------------------------------------------------------------------- the HDF5 file


def _string(group: Any, key: str, value: str) -> None:
    group.create_dataset(key, (1,), f"S{max(10, len(value))}", [value.encode("ascii")])  # as slayer writes it


def write_netx(segment: NetxSegment, path: Path) -> None:
    """Write one segment as a netx HDF5 file at path (the caller makes it atomic)."""
    import h5py

    def build(buf: Any) -> None:
        with h5py.File(buf, "w") as f:
            layer = f.create_group("layer")
            g = layer.create_group("0")  # shape-only input layer: the network's input port
            _string(g, "type", "input")
            g.create_dataset("shape", data=np.array([segment.n_in]))
            for i, nl in enumerate(segment.layers, start=1):
                p = nl.params
                g = layer.create_group(str(i))
                _string(g, "type", "dense")
                g.create_dataset("shape", data=np.array([p.n_out]))
                g.create_dataset("weight", data=p.weights.astype(np.int16), compression="gzip")  # |w| <= 256
                if p.bias_mant.any():
                    g.create_dataset("bias", data=p.bias_mant.astype(np.int16))  # 13-bit
                n = g.create_group("neuron")
                _string(n, "type", "CUBA")
                for key, value in (("iDecay", p.du + NETX_IDECAY_OFFSET), ("vDecay", p.dv),
                                   ("vThMant", p.vth), ("refDelay", 1)):
                    n.create_dataset(key, data=np.int64(value))
                n.create_dataset("gradedSpike", data=np.bool_(False))
            f.attrs["strl"] = json.dumps({"segment": segment.name, "input": segment.input_kind,
                                          "source": segment.source, "layers": [nl.lif for nl in segment.layers],
                                          "t_steps": segment.t_steps,
                                          "per_token_reset": {"reset_interval": segment.t_steps,
                                                              "reset_offset": NETX_RESET_OFFSET,
                                                              "output_delay_per_layer": 1}})

    write_hdf5(path, build)  # in memory, then one plain write (a full disk is an OSError, not a libhdf5 crash)


def read_netx(path: Path) -> list[dict[str, Any]]:
    """The layers of a netx file as plain dicts (for checks; netx itself reads with NetDict)."""
    import h5py

    out = []
    with h5py.File(path, "r") as f:
        for key in sorted(f["layer"], key=int):
            g = f["layer"][key]
            d: dict[str, Any] = {"type": g["type"][0].decode("ascii"), "shape": g["shape"][()].tolist()}
            for k in ("weight", "bias"):
                if k in g:
                    d[k] = g[k][()]
            if "neuron" in g:
                d["neuron"] = {k: (v[0].decode("ascii") if k == "type" else v[()].item()) for k,
                               v in g["neuron"].items()}
            out.append(d)
    return out


# ------------------------------------------------------------------------ our fixed-point model


def run_fixed(segment: NetxSegment, x: np.ndarray, *, backend: Backend = "auto") -> list[dict[str, np.ndarray]]:
    """Our fixed-point simulator on a segment: x (T, n_in) or (T, B, n_in) integers; per layer
    {u, v, s} of shape (T, [B,] n), with Lava's one-step delay in every dense layer."""
    trace = run_chain([nl.params for nl in segment.layers], x, delay=True, backend=backend)
    squeeze = np.asarray(x).ndim == 2
    return [{"u": u[:, 0] if squeeze else u, "v": v[:, 0] if squeeze else v,
             "s": (s[:, 0] if squeeze else s).astype(np.int64)}
            for u, v, s in zip(trace.u, trace.v, trace.s)]


# -------------------------------------------------------------------------------------- export


def export_netx(ckpt: Any, out: Path, force: bool = False) -> dict[str, Any]:
    """`strl-export --to netx CKPT -o DIR`: one `<segment>.net` file per segment plus netx.json."""
    from strl.export.output import OutputError, atomic_output, check_targets

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: exists and is not a folder (netx writes one file per segment into a folder)")
    model = ckpt.build_model()
    segs = netx_segments(model)
    files = [out / f"{s.name}.net" for s in segs]
    manifest = out / "netx.json"
    for p in [*files, manifest]:
        if p.exists() and not force:
            raise OutputError(f"{p}: exists (use --force to overwrite)")
    check_targets([*files, manifest], force)
    written: list[Path] = []
    try:
        for s, p in zip(segs, files):
            with atomic_output(p, force) as tmp:
                write_netx(s, tmp)
            written.append(p)
        info = {"format": "lava-dl netx hdf5", "neuron": "CUBA (iDecay = du + 1 = 4096, vDecay = dv), bias_exp 6",
                "segments": [{"name": s.name, "file": p.name, "input": s.input_kind, "source": s.source,
                              "layers": [{"lif": nl.lif, "shape": list(nl.params.weights.shape),
                                          "vth": nl.params.vth, "dv": nl.params.dv, **nl.report} for nl in s.layers]}
                             for s, p in zip(segs, files)]}
        with atomic_output(manifest, force) as tmp:
            tmp.write_text(json.dumps(info, indent=2) + "\n")
        written.append(manifest)
    except BaseException:
        for p in written:
            p.unlink(missing_ok=True)
        raise
    return {"output": str(out), "files": len(written), "bytes": sum(p.stat().st_size for p in written),
            "segments": len(segs), "synapses": int(sum(nl.params.weights.size for s in segs for nl in s.layers)),
            "neurons": int(sum(nl.params.n_out for s in segs for nl in s.layers))}
