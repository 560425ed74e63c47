"""STRL as a NIR graph (PyPI `nir`): the spiking part as NIR nodes, the rest as host boundaries.

NIR has no primitive for an activation x activation matmul, softmax, LayerNorm, a mean over
time or a table lookup (docs/deploying.md). So the graph holds what NIR can express and marks
the rest as explicit host boundaries: every host op reads named `Output` nodes (`to_host.<op>...`)
and writes named `Input` nodes (`from_host.<op>`); the graph metadata and a JSON sidecar describe
each host op, its inputs and outputs.

    NIR node            from                         per micro-step (dt = DT_S)
    Affine              every nn.Linear but embed's  y = W x + b  (a bias-free layer: b = 0,
                                                     metadata bias "none (zero)")
    LIF                 every strl.lif.LIF           tau = dt / (1 - alpha), r = 1, v_leak = 0,
                                                     v_threshold = theta (1 - alpha), v_reset = 0 (hard reset),
                                                     per-neuron float64 arrays of shape (N,)
    converging edges    ResidualAdd (res1, res2)     a node's input is the sum of its in-edges,
                                                     added in edge order (the order torch adds them)
    host ops            embed (lookups and real-valued projections), blocks.<i>.attn.core
                        (softmax(QK^T/sqrt(d_h) + mask) V), blocks.<i>.norm (LayerNorm),
                        head.mean (mean over the T_s micro-steps, before the head Affine)

With tau = dt/(1-alpha) and r = 1 the forward-Euler NIR LIF, v <- v + dt/tau (v_leak - v + r I),
is v <- alpha v + (1 - alpha) I: v is (1 - alpha) times our U, so the threshold is theta (1 - alpha)
(the portable convention of issue 16: a reader that ignores r, as Norse was found to, reads the
same neuron; the older r = tau/dt, threshold theta form relied on every reader honouring r;
the tests read every segment with snnTorch and Norse, export.nir.readers with any reader). snnTorch 1.0.0's
`import_from_nir` hard-codes dt = 1e-4 s, so DT_S is 1e-4 s (recorded in the metadata, as is
the reset mode); the spikes equal ours exactly (tested at alpha 0.5, 0.73 and 0.2).

Segments (`--segments`) are the graph's maximal non-branching chains of NIR nodes: each has one
input (the sum of its first node's in-edges, supplied by the host) and one output, the unit
any NIR reader runs (snnTorch's importer takes one Input and one Output). A block's spiking
MLP (fc1, lif1, fc2, lif2) is one; the residual stream's fan-out and sums are where chains end.

`--quantized` writes the Loihi integers of the model's family instead (`quantized_graph`; its
quantiser in `strl.export.loihi.families`): each LIF in units of its synaptic input a, in the same
portable convention (r = 1, threshold vth_mant (1 - alpha), leak from dv; du, dv, vth_mant in its
metadata; a population that holds its own bias, as a membrane stream does, has
v_leak = (bias_mant << bias_exp) / 64); a spike-fed Linear as mantissa * 2^weight_exp (the
mantissas, weight_exp, sign mode and bias mantissa/exponent in its metadata); a host-fed Linear
scaled by vth / theta, its output rounded by the host to the graded integer a; a LIF the host
feeds directly (encode) behind a `nir.Scale` node `<lif>.input_scale` holding the units a per
unit of the host's value (vth / theta), which scales only the host's in-edges (on-chip currents
into the same LIF are in units of a already). NIR's float LIF has no integer truncation, so the
file describes the integer model; `strl.export.loihi.fixed_point` runs it bit-exactly.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from torch import nn

from strl.errors import ConfigError
from strl.export.loihi import ACT_SHIFT, DECAY_UNITY
from strl.export.output import OutputError, atomic_output, check_targets
from strl.families import family_of
from strl.files import current_umask, fsync_path, write_hdf5
from strl.graph import ROOT, Layer
from strl.lif import LIF
from strl.partition import CHIP, GRADED, host_units, partition

__all__ = [
    "DT_S",
    "RESET_MODE",
    "BIAS_FREE",
    "FORMAT",
    "HostOp",
    "Segment",
    "ExportedGraph",
    "build_graph",
    "graph_segments",
    "partition_summary",
    "host_ops_from_metadata",
    "quantized_graph",
    "write_nir",
    "export_nir",
]

DT_S = 1e-4  # seconds per LIF micro-step; snnTorch 1.0.0 import_nir.py hard-codes dt = 1e-4
RESET_MODE = "zero"  # hard reset to v_reset = 0 (strl/lif.py)
FORMAT = "strl-nir/1"


@dataclass(frozen=True)
class HostOp:
    """An op that runs on the host: reads `inputs` (Output nodes; each the sum of its in-edges,
    in edge order, or model inputs for `embed`) and writes `outputs` (Input nodes)."""

    name: str
    kind: str
    description: str
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    params: dict[str, list[int]] = field(default_factory=dict)  # checkpoint state_dict key -> shape

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "kind": self.kind, "description": self.description,
                "inputs": list(self.inputs), "outputs": list(self.outputs), "params": self.params}


@dataclass(frozen=True)
class Segment:
    """A maximal non-branching chain of NIR nodes; its input is the sum of `sources`."""

    name: str
    nodes: tuple[str, ...]
    sources: tuple[str, ...]  # whole-graph nodes whose outputs are summed (edge order) into nodes[0]
    consumers: tuple[str, ...]  # whole-graph nodes that read nodes[-1]
    graph: Any  # nir.NIRGraph: Input "input" -> nodes -> Output "output"


@dataclass(frozen=True)
class ExportedGraph:
    graph: Any  # nir.NIRGraph of the whole model
    host_ops: tuple[HostOp, ...]
    quantized: bool


# ---------------------------------------------------------------------------- building the graph


def _lif_node(n: int, lif: LIF, metadata: dict[str, Any] | None = None) -> Any:
    """The portable convention (issue 16): r = 1 and the threshold scaled by dt / tau = 1 - alpha,
    so v = (1 - alpha) U of our LIF; readers that ignore r or assume another dt still agree."""
    import nir

    tau = DT_S / (1.0 - lif.alpha)
    return nir.LIF(
        tau=np.full(n, tau, dtype=np.float64),
        r=np.ones(n, dtype=np.float64),
        v_leak=np.zeros(n, dtype=np.float64),
        v_threshold=np.full(n, lif.theta * (1.0 - lif.alpha), dtype=np.float64),
        v_reset=np.zeros(n, dtype=np.float64),
        metadata={"alpha": lif.alpha, "dt": DT_S, "reset": RESET_MODE, **(metadata or {})},
    )


BIAS_FREE = ("affine", "linear")  # how a bias-free layer is written (`strl-export --bias-free`)


def _affine(weight: np.ndarray, bias: np.ndarray | None, metadata: dict[str, Any], bias_free: str = "affine") -> Any:
    """Every synaptic layer as nir.Affine, a bias-free one with a zero bias (issue 16: Sinabs drops
    a bias-free nir.Linear; y = W x + 0 is W x exactly), marked `bias: none` in its metadata; with
    bias_free="linear" a bias-free layer is a nir.Linear (nirtorch 2.6's generic Affine mapping
    leaves torch's random bias in place: benchmarks/nir_matrix.py)."""
    import nir

    if bias is None and bias_free == "linear":
        return nir.Linear(weight=weight, metadata=metadata)
    if bias is None:
        bias, metadata = np.zeros(weight.shape[0], dtype=np.float32), {**metadata, "bias": "none (zero)"}
    return nir.Affine(weight=weight, bias=bias, metadata=metadata)


def _linear_node(linear: nn.Linear, metadata: dict[str, Any] | None = None, bias_free: str = "affine") -> Any:
    w = linear.weight.detach().cpu().numpy().astype(np.float32)
    bias = None if linear.bias is None else linear.bias.detach().cpu().numpy().astype(np.float32)
    return _affine(w, bias, dict(metadata or {}), bias_free)


class _Builder:
    """Collects nodes, edges and host ops in the order torch computes them."""

    def __init__(self) -> None:
        self.nodes: dict[str, Any] = {}
        self.edges: list[tuple[str, str]] = []
        self.host_ops: list[HostOp] = []

    def node(self, name: str, node: Any, *sources: str) -> str:
        self.nodes[name] = node
        self.edges += [(s, name) for s in sources]
        return name

    def host(self, op: HostOp, sources: dict[str, tuple[str, ...]], widths: dict[str, int]) -> None:
        """Add a host op: Output nodes for its inputs (fed by `sources`), Input nodes for its outputs."""
        import nir

        for port in op.inputs:
            if port in sources:
                self.node(port, nir.Output(output_type={"output": np.array([widths[port]])}), *sources[port])
        for port in op.outputs:
            self.node(port, nir.Input(input_type={"input": np.array([widths[port]])}))
        self.host_ops.append(op)


def _params(model: nn.Module, prefix: str) -> dict[str, list[int]]:
    return {f"{prefix}.{k}": list(v.shape) for k, v in model.get_submodule(prefix).state_dict().items()}


def build_graph(model: nn.Module, weights: Callable[[str, nn.Linear], Any] | None = None,
                lif_node: Callable[[str, LIF, int], Any] | None = None, quantized: bool = False,
                bias_free: str = "affine", input_scale: Callable[[str], Any] | None = None) -> ExportedGraph:
    """A spiking model as a NIR graph with host boundaries (see the module docstring), read from
    its family's layer graph (`strl.graph`): a node per chip or graded layer, converging edges for
    a sum that is not host work, one host op per host unit.

    `weights(name, linear)` and `lif_node(name, lif, n)` build the nodes; the defaults write the
    float parameters. `strl.export.nir.quantized_graph` passes integer ones, and `input_scale(lif)`,
    the Scale node between a host output and a LIF it feeds directly (encode), so the units the
    host must send are in the graph.
    """
    import nir

    cfg = model.cfg
    if bias_free not in BIAS_FREE:
        raise ValueError(f"bias_free must be one of {BIAS_FREE}, got {bias_free!r}")
    fam = family_of(cfg)
    if not fam.spiking:
        raise ValueError(f"the {fam.label} has no spiking neurons to write as NIR")
    mk_linear = weights or (lambda name, lin: _linear_node(lin, bias_free=bias_free))
    mk_lif = lif_node or (lambda name, lif, n: _lif_node(n, lif))
    b = _Builder()
    graph = fam.layers(cfg)
    handle = _walk(b, model, graph, mk_linear, mk_lif, input_scale)
    b.node("logits", nir.Output(output_type={"output": np.array([cfg.n_actions])}), *handle[graph[-1].name])
    _check_partition(cfg, b)
    metadata = _graph_metadata(model, b.host_ops, quantized)
    return ExportedGraph(nir.NIRGraph(nodes=b.nodes, edges=b.edges, metadata=metadata), tuple(b.host_ops), quantized)


def _width(module: nn.Module, inputs: list[int], d_model: int) -> int:
    """A layer's output width: a synaptic layer's out_features, else its input's (the embedding: d)."""
    return int(getattr(module, "out_features", 0)) or (inputs[0] if inputs else d_model)


def _walk(b: "_Builder", model: nn.Module, graph: tuple[Layer, ...], mk_linear: Callable, mk_lif: Callable,
          input_scale: Callable | None) -> dict[str, tuple[str, ...]]:
    """Write every layer in forward order; returns each layer's handle: the NIR nodes whose summed
    output (edge order) is that layer's output (a non-host sum is the concatenation of its inputs'
    handles: the converging edges into each consumer; a host layer's handle is its unit's Input)."""
    modules = dict(model.named_modules())
    modules[ROOT] = model
    d = model.cfg.d_model
    handle: dict[str, tuple[str, ...]] = {}
    width: dict[str, int] = {}
    units: dict[str, list[Layer]] = {}
    for la in graph:
        if la.unit is not None:
            units.setdefault(la.unit, []).append(la)
    for la in graph:
        mod = modules[la.name]
        width[la.name] = _width(mod, [width[i] for i in la.inputs if i in width], d)
        if la.unit is not None:
            handle[la.name] = (f"from_host.{la.unit}",)
            if la is units[la.unit][-1]:  # the unit's last layer: all its inputs are written
                _host_unit(b, model, modules, la.unit, units[la.unit], handle, width)
        elif la.op == "sum":
            handle[la.name] = tuple(h for i in la.inputs for h in handle[i])
        elif la.op == "lif":
            src = handle[la.inputs[0]]
            host = tuple(h for h in src if h.startswith("from_host."))
            if input_scale is not None and host:  # the host's values only: on-chip currents are in a already
                src = (b.node(f"{la.name}.input_scale", input_scale(la.name), *host),
                       *(h for h in src if h not in host))
            handle[la.name] = (b.node(la.name, mk_lif(la.name, mod, width[la.name]), *src),)
        elif la.op == "linear":
            lin = mod.folded_linear() if hasattr(mod, "folded_linear") else mod  # a normalisation folds into its Linear
            handle[la.name] = (b.node(la.name, mk_linear(la.name, lin), *handle[la.inputs[0]]),)
        else:
            raise ValueError(f"{la.name}: no NIR form for a chip or graded {la.op!r} layer")
    return handle


def _host_unit(b: "_Builder", model: nn.Module, modules: dict[str, nn.Module], unit: str, members: list[Layer],
               handle: dict[str, tuple[str, ...]], width: dict[str, int]) -> None:
    """One host op: Output ports for the unit's inputs from outside it (one per input of an
    attention core, named q/k/v; otherwise one port summing them), an Input port for its output."""
    cfg = model.cfg
    inside = {la.name for la in members}
    external = [i for la in members for i in la.inputs if i not in inside]
    principal = next((la for la in members if la.name == unit), members[-1])
    mod = modules[principal.name]
    out_port = f"from_host.{unit}"
    sources: dict[str, tuple[str, ...]] = {}
    if principal.op == "attention":
        sources = {f"to_host.{unit}.{i.rsplit('.', 1)[-1].removesuffix('_lif')}": handle[i] for i in external}
    elif external:
        sources = {f"to_host.{unit}": tuple(h for i in external for h in handle[i])}
    widths = {**{port: width[external[0]] for port in sources}, out_port: width[principal.name]}
    kind, text = _host_description(cfg, principal, mod, unit, [la.name for la in members if la.op == "sum"] or external)
    inputs = tuple(sources) or ("states", "prev_actions", "rtg", "timesteps")  # the embedding reads the model's inputs
    # the embedding's and LayerNorm's
    params = _params(model, principal.name) if principal.op in ("sum", "layernorm") else {}
    b.host(HostOp(unit, kind, text, inputs, (out_port,), params), sources, widths)


def _host_description(cfg: Any, principal: Layer, mod: nn.Module, unit: str, reads: list[str]) -> tuple[str, str]:
    """(kind, description) of a host op: the module's own `describe`, or by op (LayerNorm, mean);
    `reads` names what the op's input is (a sum inside the unit, or the layers feeding it)."""
    what = ", ".join(reads)
    if hasattr(mod, "describe"):
        return mod.describe(cfg)
    if principal.op == "layernorm":
        return "layer_norm", (f"Z = LayerNorm(X + A') over d={cfg.d_model} (eps={mod.eps}); its input is {what}: the "
                              f"sum of the in-edges of to_host.{unit} in edge order")
    if principal.op == "mean":
        return "mean_over_micro_steps", (f"m = (1/T_s) sum_t x_t over the T_s={cfg.t_steps} micro-steps of the output "
                                         f"of {what} (the sum of the in-edges of to_host.{unit}); valid once, "
                                         "after the last micro-step")
    raise ValueError(f"{principal.name}: no host-op description for a {principal.op!r} layer ({type(mod).__name__})")


def _check_partition(cfg: Any, b: "_Builder") -> None:
    """The graph follows strl.partition, the one partition the energy model prices too: its host
    ops are the partition's host units, its NIR nodes the chip and graded modules."""
    import nir

    place = partition(cfg)
    if [op.name for op in b.host_ops] != [name for name, _ in host_units(cfg)]:
        raise AssertionError(f"host ops {[op.name for op in b.host_ops]} differ from strl.partition's host units")
    compute = [n for n, node in b.nodes.items() if not isinstance(node, (nir.Input, nir.Output))]
    # a LIF's input scale is the LIF's
    off = [n for n in compute if place.get(n.removesuffix(".input_scale")) not in (CHIP, GRADED)]
    if off:
        raise AssertionError(f"NIR nodes {off} are not chip or graded modules in strl.partition")


def _graph_metadata(model: nn.Module, host_ops: list[HostOp], quantized: bool) -> dict[str, Any]:
    cfg = model.cfg
    return {
        "format": FORMAT,
        "dt": DT_S,
        "reset": RESET_MODE,
        "t_steps": cfg.t_steps,
        "time": "each graph step is one LIF micro-step; a token runs T_s micro-steps; neuron state is "
                "reset per token sequence",
        "edge_sum": "a node's input is the sum of its in-edges, added in edge order",
        "quantized": "yes" if quantized else "no",
        "model_config": json.dumps({k: getattr(cfg, k) for k in cfg.__dataclass_fields__}, sort_keys=True),
        "host_ops": json.dumps([op.to_dict() for op in host_ops]),
        # strl.partition: chip, graded (real-valued input) or host per module
        "partition": json.dumps(partition(model.cfg)),
    }


def host_ops_from_metadata(graph: Any) -> list[dict[str, Any]]:
    """The host-op descriptions stored in a graph's metadata."""
    return json.loads(graph.metadata["host_ops"])


# ------------------------------------------------------------------------------------ segments


def _is_compute(node: Any) -> bool:
    import nir

    return not isinstance(node, (nir.Input, nir.Output))


def graph_segments(exported: ExportedGraph) -> list[Segment]:
    """The maximal non-branching chains of NIR nodes, each as its own one-in, one-out graph."""
    import nir

    g = exported.graph
    preds: dict[str, list[str]] = {n: [] for n in g.nodes}
    succs: dict[str, list[str]] = {n: [] for n in g.nodes}
    for s, t in g.edges:
        succs[s].append(t)
        preds[t].append(s)

    def continues(n: str) -> str | None:  # the next node of n's chain, if any
        if len(succs[n]) != 1:
            return None
        nxt = succs[n][0]
        return nxt if _is_compute(g.nodes[nxt]) and len(preds[nxt]) == 1 else None

    starts = [n for n, node in g.nodes.items() if _is_compute(node)
              and not (len(preds[n]) == 1 and _is_compute(g.nodes[preds[n][0]]) and continues(preds[n][0]) == n)]
    segments = []
    for start in starts:
        chain = [start]
        while (nxt := continues(chain[-1])) is not None:
            chain.append(nxt)
        first, last = g.nodes[chain[0]], g.nodes[chain[-1]]
        nodes = {"input": nir.Input(input_type={"input": np.array(first.input_type["input"])})}
        nodes.update({n: g.nodes[n] for n in chain})
        nodes["output"] = nir.Output(output_type={"output": np.array(last.output_type["output"])})
        edges = [("input", chain[0]), *zip(chain, chain[1:]), (chain[-1], "output")]
        name = _segment_name(chain)
        meta = {**{k: g.metadata[k] for k in ("format", "dt", "reset", "t_steps", "quantized")},
                "segment": name, "sources": json.dumps(preds[chain[0]]), "consumers": json.dumps(succs[chain[-1]])}
        segments.append(Segment(name, tuple(chain), tuple(preds[chain[0]]), tuple(succs[chain[-1]]),
                                nir.NIRGraph(nodes=nodes, edges=[tuple(e) for e in edges], metadata=meta)))
    return segments


def _segment_name(chain: list[str]) -> str:
    """A chain's name: its one node, or the modules' common path and what the chain computes
    (blocks.0.attn.q, blocks.0.mlp; blocks.0.q, blocks.0.attn, head)."""
    if len(chain) == 1:
        return chain[0]
    common = ".".join(os.path.commonprefix([c.split(".") for c in chain]))
    if not common:  # no shared path (out_lif -> head): the chain's output names it
        return chain[-1]
    first = chain[0].rsplit(".", 1)[-1]
    for suffix in ("_proj", "_lif"):
        if first.endswith(suffix):
            return f"{common}.{first.removesuffix(suffix)}"
    return common


# ---------------------------------------------------------------------------- partition summary


def partition_summary(exported: ExportedGraph) -> dict[str, Any]:
    """Neurons and synapses on chip (NIR nodes), ops on the host, per micro-step and per token."""
    import nir

    g = exported.graph
    preds: dict[str, list[str]] = {n: [] for n in g.nodes}
    for s, t in g.edges:
        preds[t].append(s)
    neurons = sum(int(n.v_threshold.size) for n in g.nodes.values() if isinstance(n, nir.LIF))
    n_lif = sum(isinstance(n, nir.LIF) for n in g.nodes.values())
    spike_fed = graded_fed = 0
    n_syn_layers = 0
    for name, node in g.nodes.items():
        if isinstance(node, (nir.Linear, nir.Affine)):
            n_syn_layers += 1
            if all(isinstance(g.nodes[p], nir.LIF) for p in preds[name]):
                spike_fed += int(node.weight.size)
            else:
                graded_fed += int(node.weight.size)
    t_s = int(g.metadata["t_steps"])
    host_kinds: dict[str, int] = {}
    for op in exported.host_ops:
        host_kinds[op.kind] = host_kinds.get(op.kind, 0) + 1
    return {
        "lif_layers": n_lif,
        "neurons_on_chip": neurons,
        "synapse_layers": n_syn_layers,
        "synapses_on_chip": spike_fed + graded_fed,
        "synapses_spike_fed": spike_fed,
        "synapses_graded_fed": graded_fed,
        "neuron_updates_per_token": neurons * t_s,
        "host_ops": len(exported.host_ops),
        "host_ops_by_kind": host_kinds,
        "host_boundary_nodes": sum(isinstance(n, (nir.Input, nir.Output)) and k != "logits"
                                   for k, n in g.nodes.items()),
        "note": "synapses_graded_fed are Linear layers whose input is real-valued (host outputs, residual sums): "
                "on chip only as graded spikes (Loihi 2); the energy model prices them as host MACs "
                "(docs/energy.md)",
    }


# --------------------------------------------------------------------------------------- writing


def write_nir(exported: ExportedGraph, out: Path, force: bool = False, segments: bool = False,
              summary: dict[str, Any] | None = None) -> list[Path]:
    """Write the whole graph, its JSON sidecar (`<out>.host.json`) and optionally each segment
    (`<stem>.segments/<name>.nir`). Returns the written paths. Nothing is left half-written and an
    earlier export is never lost (issue 29: a full disk during `--segments --force` over an
    export deleted the old one): every file is written beside its target first (the segments into
    a new folder beside the old), and only when all are written are they swapped into place; on any
    failure before that the new files are removed and the old export stays as it was."""
    import nir

    out = Path(out)
    sidecar = out.with_name(out.name + ".host.json")
    seg_dir = out.with_name(out.stem + ".segments")
    segs = graph_segments(exported) if segments else []
    targets = [out, sidecar, *(seg_dir / f"{s.name}.nir" for s in segs)]
    check_targets(targets, force)
    if segs and not force and seg_dir.is_dir() and any(seg_dir.iterdir()):
        raise OutputError(f"{seg_dir}: exists (use --force to replace it)")
    side = {
        "format": FORMAT,
        "nir_file": out.name,
        "dt": DT_S,
        "reset": RESET_MODE,
        "quantized": exported.quantized,
        "edge_sum": exported.graph.metadata["edge_sum"],
        "host_ops": [op.to_dict() for op in exported.host_ops],
        "segments": [{"name": s.name, "nodes": list(s.nodes), "sources": list(s.sources),
                      "consumers": list(s.consumers),
                      "file": f"{seg_dir.name}/{s.name}.nir"} for s in segs],
        "partition": summary if summary is not None else partition_summary(exported),
    }
    new_dir: Path | None = None
    try:
        with ExitStack() as renames:  # each temp file is renamed onto its target when the block ends
            tmp = renames.enter_context(atomic_output(out, force))
            write_hdf5(tmp, lambda buf: nir.write(buf, exported.graph))  # in memory, one plain write
            tmp = renames.enter_context(atomic_output(sidecar, force))
            tmp.write_text(json.dumps(side, indent=2) + "\n")
            if segs:
                new_dir = Path(tempfile.mkdtemp(dir=seg_dir.parent, prefix=f".{seg_dir.name}.", suffix=".tmp"))
                for s, t in zip(segs, targets[2:]):
                    write_hdf5(new_dir / t.name, lambda buf, g=s.graph: nir.write(buf, g))
                    fsync_path(new_dir / t.name)
        if new_dir is not None:
            _swap_folder(new_dir, seg_dir)
            new_dir = None
    finally:
        if new_dir is not None:
            shutil.rmtree(new_dir, ignore_errors=True)
    return targets


def _swap_folder(new: Path, target: Path) -> None:
    """Put the folder `new` in the place of `target` by renames (the old one is removed only once
    the new one is in place), with the mode a plain mkdir gives."""
    os.chmod(new, 0o777 & ~current_umask())
    if not target.exists():
        os.rename(new, target)
        return
    old = target.with_name(f".{target.name}.{os.getpid()}.old")
    os.rename(target, old)
    try:
        os.rename(new, target)
    except BaseException:
        os.rename(old, target)
        raise
    shutil.rmtree(old, ignore_errors=True)


def export_nir(ckpt: Any, out: Path, force: bool = False, segments: bool = False, quantized: bool = False,
               bias_free: str = "affine") -> dict[str, Any]:
    """`strl-export --to nir`: write the checkpoint's STRL as NIR; return the summary."""
    model = ckpt.build_model()
    check_targets([Path(out), Path(out).with_name(Path(out).name + ".host.json")], force)
    exported = quantized_graph(model) if quantized else build_graph(model, bias_free=bias_free)
    summary = partition_summary(exported)
    paths = write_nir(exported, Path(out), force=force, segments=segments, summary=summary)
    return {"files": len(paths), "output": str(out), "bytes": sum(p.stat().st_size for p in paths),
            "quantized": quantized, "segments": len(paths) - 2, **summary}


def quantized_graph(model: nn.Module) -> ExportedGraph:
    """The graph with the Loihi integers of the model's family (see the module docstring): its
    quantiser (`strl.export.loihi.families.FIXED_POINT`) gives each LIF and Linear by graph name
    (`strl.export.loihi.quantize.NirIntegers`); a family without them is refused in one line.

    Units: every LIF's v is Lava's v / 64, i.e. in units of its synaptic input a. A spike-fed
    ("dense") Linear holds mantissa * 2^weight_exp (exact) and the bias (bias_mant << bias_exp) / 64,
    or no bias where the populations it feeds hold it (their v_leak, (bias_mant << bias_exp) / 64);
    a host-fed ("graded") Linear holds W * vth / theta, whose output the host rounds to the graded
    integer a; a layer the quantiser leaves in float (the head) stays float (host)."""
    from strl.export.loihi.families import fixed_point_family
    from strl.export.loihi.quantize import NirIntegers

    q = fixed_point_family(model.cfg).quantize(model)
    if not isinstance(q, NirIntegers):
        raise ConfigError(f"the {family_of(model.cfg).label}'s fixed-point form has no quantized NIR graph "
                          "(its quantiser gives no nir_lif / nir_linear)")

    def lif_node(name: str, lif: LIF, n: int) -> Any:
        import nir

        ql = q.nir_lif(name)
        p = ql.params
        alpha = 1.0 - p.dv / DECAY_UNITY
        tau = DT_S / (1.0 - alpha) if alpha < 1 else np.inf
        meta = {"alpha": alpha, "dt": DT_S, "reset": RESET_MODE, "kind": ql.kind, "vth_mant": p.vth, "du": p.du,
                "dv": p.dv, "current_scale": ql.current_scale, **ql.metadata,
                "lava": "PyLifModelBitAcc: v = trunc(v (4096 - dv) / 4096) + (a << 6) + (bias_mant << bias_exp); "
                        "spike if v > vth << 6; this node's v is (1 - alpha) times that v / 64 (r = 1, the "
                        "portable convention)"}
        v_leak = np.zeros(n)
        if ql.bias:  # the population's own bias: v gains (bias_mant << bias_exp) / 64 a units per step
            v_leak = p.effective_bias / float(1 << ACT_SHIFT)
            meta.update(bias_mant=p.bias_mant.astype(np.int32), bias_exp=p.bias_exp.astype(np.int32),
                        bias="v_leak = (bias_mant << bias_exp) / 64: v <- alpha v + (1 - alpha) (v_leak + a)")
        return nir.LIF(tau=np.full(n, tau), r=np.ones(n), v_leak=v_leak,
                       v_threshold=np.full(n, p.vth * (1.0 - alpha)),
                       v_reset=np.zeros(n), metadata=meta)

    def weights(name: str, linear: nn.Linear) -> Any:
        ql = q.nir_linear(name)
        if ql is None:  # the head: float, on the host
            return _linear_node(linear, {"quantized": "no (host)"})
        if ql.kind == "dense":
            p = ql.params
            w = (p.weights * 2.0**p.weight_exp).astype(np.float32)
            meta = {"kind": "dense", "weight_mant": p.weights.astype(np.int32), "weight_exp": p.weight_exp,
                    "sign_mode": p.sign_mode.name, "num_weight_bits": p.num_weight_bits, **ql.metadata}
            if linear.bias is None:
                return _affine(w, None, meta)
            if not ql.bias:  # the populations it feeds hold its bias
                return _affine(w, np.zeros(w.shape[0], dtype=np.float32),
                               {**meta, "bias": "zero: held by the populations it feeds (their v_leak)"})
            meta.update(bias_mant=p.bias_mant.astype(np.int32), bias_exp=p.bias_exp.astype(np.int32))
            return _affine(w, (p.effective_bias / float(1 << ACT_SHIFT)).astype(np.float32), meta)
        scale = ql.current_scale
        meta = {"kind": "graded", "current_scale": scale, **ql.metadata,
                "host_rounding": "the host computes W x + b and sends a = clip(round(.), +-2^17) as a graded spike"}
        w = (linear.weight.detach().double().numpy() * scale).astype(np.float32)
        bias = None if linear.bias is None else (linear.bias.detach().double().numpy() * scale).astype(np.float32)
        return _affine(w, bias, meta)

    def input_scale(name: str) -> Any:
        import nir

        ql = q.nir_lif(name)
        return nir.Scale(scale=np.full(ql.params.n_out, ql.current_scale, dtype=np.float64),
                         metadata={"current_scale": ql.current_scale,
                                   "host_rounding": "the host sends a = clip(round(current_scale x), "
                                                    "+-2^17) as a graded spike"})

    return build_graph(model, weights=weights, lif_node=lif_node, quantized=True, input_scale=input_scale)
