"""Pricing counted models: joules per profile from exact counts, under one stated set of
assumptions (`Pricing`: the dataflow, the memory organisation and how an ANN is priced).

Pure arithmetic on counts (no model runs here), so a saved report can be priced again under other
assumptions from the counts it holds (`strl-energy reprice`), and the break-even search
(`strl.energy.breakeven`) prices the same counts many times.

ANN pricing (`Pricing.ann`, every ANN side alike: the twin or DT checkpoint, and a one-pass model's
own network):
    zero-skip  an exact-zero operand costs no MAC, and a zero input fetches no weight row, per token,
               as a silent spike input does on the spiking side (sparse accelerators: Cnvlutin,
               Albericio et al., ISCA 2016; EIE, Han et al., ISCA 2016). Counted from the tensors
               (`strl.energy.hooks`, `mac_nz`). The default: the ANN at its best
    dense      every synaptic op a MAC, every weight read (the comparison most SNN papers make)
Activations are read in full either way (a zero-skipping engine still reads its inputs to find
the zeros).

A QNN (an ANN twin trained at K-bit activations and W-bit weights, `strl.quant`) is priced at its
own widths where the column's ANN runs on an integer datapath (a profile of at most 8 weight bits:
cmos45-int8): its ops scaled from that profile by Horowitz's 45 nm pairs (ISSCC 2014, fig. 1.1.9:
int8 add 0.03 / int32 add 0.1 pJ, about linear in bits; int8 mult 0.2 / int32 mult 3.1 pJ, about
quadratic, 0.2 x 16 = 3.2): from a b-bit profile, a K x W multiply costs its multiply x K W / b^2
(the MAC less the add), an add its add x max(K, W) / b, a nonlinear element stays at the
profile's, weights are read at W bits and activations moved at K bits (`qnn_profile`). On a
float datapath (cmos45-fp32, and the fp32 host of Loihi and TrueNorth) 3-bit values make no
multiply cheaper: the QNN is priced as that profile prices any ANN, so every column compares
the spiking model and the QNN on the same arithmetic.

A spiking model's own network priced as a dense ANN (`dense_same_network`) is always dense: its
micro-steps give no ANN activations to skip.

On a chip with a host (Loihi, TrueNorth) the counts are completed from the family's layer graph
(`chip_layers`), as the chip runs the partition:
    fan-out     a chip synaptic layer whose output reaches k neuron groups through membrane sums
                (a membrane-shortcut stream: a block's o_proj and fc2 feed up to four later groups)
                needs k sets of synapses: (k - 1) x its ACs more, on the chip
    host->chip  a host layer's real values reach each chip neuron group they feed (directly or
                through chip sums) as graded messages: one chip AC per neuron and micro-step of
                that group (its neuron updates: every value of a real stream is sent)
    chip adds   a chip layer's adds (a bias, converging currents of a sum) are part of its
                neurons' updates and synaptic events on the chip: not charged again as host adds
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from strl.energy.costs import CostProfile, OpCost, op_counts, price
from strl.energy.dataflow import ACTIVATION_PJ_PER_BIT, DATAFLOWS, MEMORIES, memory_for, profile_width
from strl.errors import ConfigError

__all__ = ["ANN_PRICINGS", "QNN_BASE", "qnn_profile", "qnn_bits", "integer_datapath", "Pricing", "Side",
           "layer_op_counts", "ann_op_counts", "energy_entry", "chip_layers", "price_layers", "price_model",
           "price_ann", "memory_summary", "basis", "ratio"]

ANN_PRICINGS = ("zero-skip", "dense")
SYNAPTIC = ("linear", "embedding")
QNN_BASE = "cmos45-int8"  # the integer profile a QNN's ops are scaled from in the tests and the docs
FLOAT_BITS = 32  # a width a QNN leaves float (act_bits or weight_bits None) is priced as 32 bits
INTEGER_BITS = 8  # a profile storing weights at this many bits or fewer has an integer datapath


def qnn_bits(cfg: Any) -> tuple[int, int] | None:
    """(K, W) of a QNN config (strl.quant: `act_bits`, `weight_bits`), None for a float model."""
    k, w = getattr(cfg, "act_bits", None), getattr(cfg, "weight_bits", None)
    if k is None and w is None:
        return None
    return (k or FLOAT_BITS), (w or FLOAT_BITS)


def qnn_profile(base: CostProfile, act_bits: int, weight_bits: int) -> CostProfile:
    """`base` (an integer profile of b = base.weight_bits bits) scaled to K-bit activations and
    W-bit weights by the module doc's rule."""
    k, w, b = act_bits, weight_bits, base.weight_bits or INTEGER_BITS
    mult0, add0 = base.ops["mac"].pj - base.ops["add"].pj, base.ops["add"].pj
    mult, add = mult0 * k * w / b**2, add0 * max(k, w) / b
    rule = (f"Horowitz, ISSCC 2014, scaled from {base.name} ({b} bit): multiply {mult0:g} pJ x {k}x{w}/{b}^2, "
            f"add {add0:g} pJ x {max(k, w)}/{b}")
    ops = dict(base.ops)
    for op in ("ac", "ac_attention", "add"):
        ops[op] = OpCost(add, f"pJ per {max(k, w)}-bit add", rule)
    ops["mac"] = OpCost(mult + add, f"pJ per {k}-bit x {w}-bit MAC", rule)
    ops["weight_read"] = OpCost(base.ops["weight_read"].pj * w / b, f"pJ per {w}-bit weight",
                                f"{base.ops['weight_read'].source}, scaled to {w} bits")
    return CostProfile(f"{base.name}-a{k}w{w}", f"{base.description}, at {k}-bit activations x {w}-bit weights "
                       "(a QNN)", "cmos", ops, (*base.assumptions, f"ops scaled: {rule}"), None, "derived", w,
                       True, False, False)


def integer_datapath(profile: CostProfile) -> bool:
    """A profile whose ANN arithmetic is integer (weights at INTEGER_BITS or fewer): where a QNN's
    narrow widths make its ops cheaper."""
    return profile.weight_bits is not None and profile.weight_bits <= INTEGER_BITS


@dataclass(frozen=True)
class Pricing:
    """The assumptions a report is priced under (printed in every report)."""

    dataflow: str = "per-token"
    memory: str = "monolithic"
    ann: str = "zero-skip"

    def __post_init__(self) -> None:
        for name, value, allowed in (("dataflow", self.dataflow, DATAFLOWS), ("memory", self.memory, MEMORIES),
                                     ("ANN pricing", self.ann, ANN_PRICINGS)):
            if value not in allowed:
                raise ConfigError(f"unknown {name} {value!r}; choose one of {', '.join(allowed)}")

    def to_dict(self) -> dict[str, str]:
        return {"dataflow": self.dataflow, "memory": self.memory, "ann": self.ann}


@dataclass
class Side:
    """One counted model, as pricing needs it: its report layers (`LayerCounts.to_dict()` with the
    partition's `placement`), totals (`OpCounts.totals()`, with `ann`), tokens and trajectories
    counted, and stored parameters (the weight bytes its memory holds)."""

    layers: list[dict[str, Any]]
    totals: dict[str, Any]
    tokens: int
    trajectories: int
    n_params: int
    spiking: bool
    extra: dict[str, Any] = field(default_factory=dict)  # what the report keeps of it (checkpoint, policy, ...)


def ratio(a: float | None, b: float | None) -> float | None:
    return a / b if a is not None and b else None


def layer_op_counts(layer: dict[str, Any]) -> dict[str, int]:
    """OP_KINDS counts of one layer entry of the report."""
    att = layer["kind"] == "attention"
    return op_counts({**layer, "ac_attention": layer["ac"] if att else 0, "mac_attention": layer["mac"] if att else 0})


def ann_op_counts(ann: dict[str, int], pricing: str = "dense") -> dict[str, int]:
    """OP_KINDS counts of an ANN (`ann`: hooks' ANN_FIELDS): its MACs, dense or zero-skipped, and
    the weights its non-attention MACs read (a skipped zero input fetches no weight row)."""
    if pricing == "zero-skip":
        mac, att = ann["mac_nz"], ann["mac_nz_attention"]
    else:
        mac, att = ann["mac"], ann["mac_attention"]
    return {"mac": mac, "add": ann["add"], "nonlinear": ann["nonlinear"], "weight_read": mac - att}


def energy_entry(counts: dict[str, int], profile: CostProfile, profiles: dict[str, CostProfile], tokens: int,
                 trajectories: int, weight_read: tuple[int, float] | None = None, host_ac: int = 0,
                 activation_read: tuple[int, float] | None = None) -> dict[str, Any]:
    priced = price(counts, profile, profiles, weight_read, host_ac, activation_read)
    return {
        "profile": profile.name,
        "joules_total": priced["joules_total"],
        "joules_per_decision": priced["joules_total"] / tokens if tokens else None,
        "joules_per_trajectory": priced["joules_total"] / trajectories if trajectories else None,
        "joules_chip": priced["joules_chip"],
        "joules_host": priced["joules_host"],
        "breakdown": priced["breakdown"],
    }


def _owner(profile: CostProfile, profiles: dict[str, CostProfile]) -> CostProfile:
    """Where MAC work runs (and CMOS reads are priced): the profile itself, or its host."""
    return profile if profile.mac_on_chip else profiles[profile.host]  # CostProfile guarantees the host


def _memory(profile: CostProfile, profiles: dict[str, CostProfile], n_params: int, memory: str):
    owner = _owner(profile, profiles)
    return memory_for(n_params, profile_width(profile, profiles), memory, owner.ops["mac"].pj)


def reads_priced(reads: tuple[int, int], profile: CostProfile, profiles: dict[str, CostProfile], n_params: int,
                 pricing: Pricing) -> tuple[int, float] | None:
    """The weight_read line from (reads of chip work, reads of host work): (reads, pJ each) of the
    CMOS-side work; None under the `profile` dataflow (the profile's own price). A neuromorphic
    chip's figures are all-in: only its host's reads are charged."""
    if pricing.dataflow == "profile":
        return None
    chip_reads, host_reads = reads
    mem = _memory(profile, profiles, n_params, pricing.memory)
    return (host_reads + (0 if profile.all_in else chip_reads)), mem.pj_per_read


def _layer_reads(layer: dict[str, Any], dataflow: str) -> tuple[int, int]:
    """(reads of AC work, reads of MAC work) of one report layer under a dataflow."""
    if layer["kind"] not in SYNAPTIC or dataflow in ("none", "profile"):
        return 0, 0
    if dataflow == "per-op":
        return layer["ac"], layer["mac"]
    return layer["weight_reads_token_ac"], layer["weight_reads_token_mac"]


def _on_host(layer: dict[str, Any], graded_spikes: bool) -> bool:
    """The partition's placement (strl.partition) on a chip with (or without) graded spikes."""
    place = layer.get("placement", "host")
    return place == "host" or (place == "graded" and not graded_spikes)


def _placed(layer: dict[str, Any], dataflow: str, graded_spikes: bool) -> tuple[int, tuple[int, int]]:
    """(ACs that are host work, (reads of chip work, reads of host work)) of a layer."""
    ac_reads, mac_reads = _layer_reads(layer, dataflow)
    if layer["kind"] in SYNAPTIC and _on_host(layer, graded_spikes):
        return layer["ac"], (0, ac_reads + mac_reads)
    return 0, (ac_reads, mac_reads)


def _traffic(layers: list[dict[str, Any]], profile: CostProfile, profiles: dict[str, CostProfile],
             dataflow: str) -> tuple[int, float] | None:
    """(bits, pJ per bit) of activation traffic charged on a profile (energy.dataflow): every layer
    on CMOS; on an all-in profile only the host work."""
    if dataflow in ("none", "profile"):
        return None
    width = profile_width(profile, profiles)
    bits = sum(la.get("act_values", 0) * width + la.get("act_bits", 0) for la in layers
               if not profile.all_in or _on_host(la, profile.graded_spikes))
    return bits, ACTIVATION_PJ_PER_BIT


def _chip(place: str, graded_spikes: bool) -> bool:
    return place == "chip" or (place == "graded" and graded_spikes)


def _groups(name: str, readers: dict[str, list[Any]], place: dict[str, str], graded_spikes: bool) -> list[str]:
    """The chip LIF groups a layer's output reaches, directly or through chip sums."""
    out: list[str] = []
    for la in readers.get(name, []):
        if la.op == "lif":
            out.append(la.name)
        elif la.op == "sum" and _chip(place.get(la.name, "host"), graded_spikes):
            out += [g for g in _groups(la.name, readers, place, graded_spikes) if g not in out]
    return out


def chip_layers(layers: list[dict[str, Any]], graph: tuple[Any, ...] | None, p: CostProfile
                ) -> tuple[list[dict[str, Any]], dict[str, int]]:
    """The layers as a chip with a host runs them (module doc): fan-out ACs on the synaptic layer,
    host-to-chip messages as ACs on the receiving group, chip adds dropped; unchanged on a profile
    without a host or without a graph. Returns the layers and the totals of each correction."""
    done = {"fan_out_acs": 0, "host_to_chip_acs": 0, "chip_adds_inside": 0}
    if p.host is None or not graph:
        return layers, done
    by_name = {la["name"]: dict(la) for la in layers}
    place = {name: la.get("placement", "host") for name, la in by_name.items()}
    readers: dict[str, list[Any]] = {}
    for node in graph:
        for src in node.inputs:
            readers.setdefault(src, []).append(node)
    for node in graph:
        la = by_name.get(node.name)
        if la is None:
            continue
        groups = _groups(node.name, readers, place, p.graded_spikes)
        on_chip = _chip(place.get(node.name, "host"), p.graded_spikes)
        if on_chip and node.op == "linear" and len(groups) > 1:
            extra = (len(groups) - 1) * la["ac"]
            la["ac"] += extra
            done["fan_out_acs"] += extra
        if not on_chip and node.op != "lif":
            for g in groups:
                msgs = by_name[g]["neuron_updates"] if g in by_name else 0
                by_name[g]["ac"] = by_name[g]["ac"] + msgs
                done["host_to_chip_acs"] += msgs
        if on_chip and la.get("adds"):
            done["chip_adds_inside"] += la["adds"]
            la["adds"] = 0
    return [by_name[la["name"]] for la in layers], done


def _chip_totals(totals: dict[str, Any], done: dict[str, int]) -> dict[str, Any]:
    extra = done["fan_out_acs"] + done["host_to_chip_acs"]
    return {**totals, "ac": totals["ac"] + extra, "adds": totals["adds"] - done["chip_adds_inside"]}


def _price_layers_on(layers: list[dict[str, Any]], totals: dict[str, Any], p: CostProfile,
                     profiles: dict[str, CostProfile], tokens: int, n_traj: int, n_params: int,
                     pricing: Pricing, graph: tuple[Any, ...] | None = None) -> dict[str, Any]:
    layers, done = chip_layers(layers, graph, p)
    totals = _chip_totals(totals, done)
    parts = [_placed(la, pricing.dataflow, p.graded_spikes) for la in layers]
    host_ac = sum(x[0] for x in parts)
    reads = (sum(x[1][0] for x in parts), sum(x[1][1] for x in parts))
    entry = energy_entry(op_counts(totals), p, profiles, tokens, n_traj, reads_priced(reads, p, profiles, n_params,
                         pricing), host_ac, _traffic(layers, p, profiles, pricing.dataflow))
    if p.host is not None and graph:
        entry["chip_completion"] = done
    return entry


def price_layers(side: Side, chosen: list[CostProfile], profiles: dict[str, CostProfile],
                 pricing: Pricing) -> list[dict[str, Any]]:
    """The side's layer entries, each with its joules on every chosen profile (`energy_joules`)."""
    graph = side.extra.get("graph")
    on = {p.name: chip_layers(side.layers, graph, p)[0] for p in chosen}
    out = []
    for i, layer in enumerate(side.layers):
        joules = {}
        for p in chosen:
            la = on[p.name][i]
            h_ac, reads = _placed(la, pricing.dataflow, p.graded_spikes)
            joules[p.name] = price(layer_op_counts(la), p, profiles, reads_priced(reads, p, profiles, side.n_params,
                                   pricing), h_ac, _traffic([la], p, profiles, pricing.dataflow))["joules_total"]
        out.append({**layer, "energy_joules": joules})
    return out


def price_model(side: Side, chosen: list[CostProfile], profiles: dict[str, CostProfile],
                pricing: Pricing) -> dict[str, dict[str, Any]]:
    """The side's counts as counted (ACs for spike inputs, MACs for real ones), per chosen profile."""
    return {p.name: _price_layers_on(side.layers, side.totals, p, profiles, side.tokens, side.trajectories,
                                     side.n_params, pricing, side.extra.get("graph")) for p in chosen}


def basis(profile: CostProfile, pricing: Pricing) -> str:
    """On what terms a spiking model on `profile` meets an ANN on CMOS, in words (every ANN row says it)."""
    if pricing.dataflow in ("none", "profile") and profile.all_in:
        return ("not like for like: the chip's all-in figures (memory inside) against a compute-only ANN "
                f"(--dataflow {pricing.dataflow})")
    if pricing.dataflow == "none":
        return "compute only on both sides (no weight reads, no activation traffic)"
    if pricing.dataflow == "profile":
        return "each profile's own weight_read price"
    return f"weight reads and activation traffic on both sides ({pricing.dataflow}, {pricing.memory} memory)"


def price_ann(ann: dict[str, int], chosen: list[CostProfile], profiles: dict[str, CostProfile], tokens: int,
              n_traj: int, model_energy: dict[str, dict[str, Any]], n_params: int, pricing: Pricing,
              ann_pricing: str, bits: tuple[int, int] | None = None) -> dict[str, Any]:
    """An ANN's counts (`ann`: hooks' ANN_FIELDS) priced on each profile's CMOS side (where MACs run)
    under `ann_pricing` and the pricing's dataflow and memory (one pass: per-op and per-token
    agree), with the model's ratio to it and the terms of that ratio; a QNN (`bits` = (K, W)) on
    `qnn_profile` on every column."""
    counts = ann_op_counts(ann, ann_pricing)
    reads = (0, 0) if pricing.dataflow in ("none", "profile") else (0, counts["weight_read"])
    energy = {}
    qnns = {}
    for p in chosen:
        on = _owner(p, profiles)
        if bits and integer_datapath(on):
            on = qnns.setdefault(on.name, qnn_profile(on, *bits))
        width = bits[0] if bits and on.origin == "derived" else profile_width(on, profiles)  # an activation word
        act = (None if pricing.dataflow in ("none", "profile")
               else (ann.get("act_values", 0) * width, ACTIVATION_PJ_PER_BIT))
        entry = energy_entry(counts, on, profiles, tokens, n_traj, reads_priced(reads, on, profiles, n_params, pricing),
                             0, act)
        entry["priced_on"] = on.name
        entry["model_over_ann"] = ratio(model_energy[p.name]["joules_per_decision"], entry["joules_per_decision"])
        entry["basis"] = basis(p, pricing)
        energy[p.name] = entry
    # counts.mac: the MACs priced (zero-skipped or dense); mac_dense beside it
    out = {"pricing": ann_pricing, "counts": {**dict(ann), "mac": counts["mac"], "mac_dense": ann["mac"]},
           "energy": energy}
    if bits:
        out["bits"] = {"act_bits": bits[0], "weight_bits": bits[1],
                       "profiles": {name: q.to_dict() for name, q in qnns.items()}}
    return out


def memory_summary(chosen: list[CostProfile], profiles: dict[str, CostProfile], n_params: int,
                   pricing: Pricing) -> dict[str, Any]:
    """The dataflow, memory organisation and, per profile, where the weights live."""
    out: dict[str, Any] = {"name": pricing.dataflow, "memory_organisation": pricing.memory,
                           "parameters": n_params, "memory": {}}
    if pricing.dataflow != "profile":
        for p in chosen:
            out["memory"][p.name] = _memory(p, profiles, n_params, pricing.memory).to_dict()
    return out
