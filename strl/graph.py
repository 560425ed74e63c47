"""A model family described once: its layer graph and what it can do (issue 25).

Every consumer that needs to know a model's structure reads this description instead of
restating it: where each layer runs on a neuromorphic target (`strl.partition`, priced by the
energy model and written by the NIR exporter), which layers a host boundary covers, and which
chains of spiking layers a Lava/netx export runs (`strl.export.loihi.netx`). A family's own module
(the module that defines its `forward`) states its graph beside it;
`strl.families.FAMILIES` lists the families.

A `Layer` is one module of the model, by its dotted path (`named_modules`; `ROOT` is the root's
own op), in forward order:
    op      embedding | lif | neuron (a non-spiking activation) | linear | sum | attention |
            layernorm | mean | dropout (the DT's; the identity at inference)
    inputs  the layers whose outputs it reads (edges of the graph; none for the embedding)
    reads   "spikes" (binary events: a synaptic layer fetches only the rows that spiked) or "real"
    place   chip    what a neuromorphic core runs: LIF neurons, spike-fed synaptic layers, and
                    sums of synaptic currents into a neuron (membrane shortcuts)
            graded  a synaptic layer or sum with real-valued input: a core with graded spikes
                    (Loihi 2) runs it; a binary-spike chip leaves it to the host
            host    what no neuromorphic core runs (embeddings, activation x activation products,
                    softmax, LayerNorm, the mean over micro-steps)
    unit    the host boundary a host layer belongs to (the NIR exporter writes one Output/Input
            pair per unit and the partitioned runner executes it as one host op)
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Literal

__all__ = ["CHIP", "GRADED", "HOST", "PLACEMENTS", "OPS", "HOST_OPS", "ROOT", "Layer", "Family", "GraphError"]

CHIP, GRADED, HOST = "chip", "graded", "host"
PLACEMENTS = (CHIP, GRADED, HOST)
OPS = ("embedding", "lif", "neuron", "linear", "sum", "attention", "layernorm", "mean", "dropout")
HOST_OPS = ("embedding", "attention", "layernorm", "mean")  # never on a neuromorphic core
ROOT = "model"  # the root module's own ops (energy.hooks.ROOT_NAME): STRL's mean over micro-steps


class GraphError(ValueError):
    """A layer graph that contradicts itself (a bug in a family's description, not a user error)."""


@dataclass(frozen=True)
class Layer:
    """One layer of a family's graph (see the module docstring for the fields)."""

    name: str
    op: str
    inputs: tuple[str, ...] = ()
    reads: Literal["spikes", "real"] = "real"
    place: Literal["chip", "graded", "host"] = HOST
    unit: str | None = None

    def __post_init__(self) -> None:
        if self.op not in OPS:
            raise GraphError(f"{self.name}: op must be one of {', '.join(OPS)}, got {self.op!r}")
        if self.reads not in ("spikes", "real") or self.place not in PLACEMENTS:
            raise GraphError(f"{self.name}: reads must be spikes|real and place chip|graded|host")
        if self.op == "lif" and self.place != CHIP:
            raise GraphError(f"{self.name}: a LIF runs on the chip")
        if self.op in HOST_OPS and self.place != HOST:
            raise GraphError(f"{self.name}: {self.op} runs on the host")
        if self.op == "linear" and self.place == CHIP and self.reads != "spikes":
            raise GraphError(f"{self.name}: a Linear with real-valued input is graded or host work, not chip")
        if self.unit is not None and self.place != HOST:
            raise GraphError(f"{self.name}: only a host layer belongs to a host unit")


@dataclass(frozen=True)
class Family:
    """One model family: how to recognise its configs, build it and describe it.

    To add one: write the module (its `forward`, and `layers(cfg)` beside it in the same order),
    declare a `Family` there (its `--model`/`--variant` pair and the ModelConfig overrides that
    make a preset's STRL into it; `refuse` for configs it claims but cannot build), list it in
    `strl.families.FAMILIES`, and map each of its own module types to the generic op counter that
    counts it in `counted` (`strl.energy.hooks.GENERIC`; a module none fits registers a counter in
    `strl.energy.hooks.COUNTERS`; an unregistered module is listed as uncounted), and, for a spiking
    family, its fixed-point pass and Lava run in `strl.export.loihi`'s family registry (the NIR
    writer, netx segments and partition follow from the graph; a target it lacks is refused in
    one line). `tests/test_families.py` checks every entry: exactly one family per config,
    causality, padding, binary spikes where it spikes, every counted module in the graph.
    """

    name: str  # the registry key, and the `kind` of a grid row (`strl.reports.grid`) and of `run_config`
    label: str  # how a report names it
    matches: Callable[[Any], bool]  # does a ModelConfig belong to this family?
    build: Callable[[Any], Any]  # ModelConfig -> nn.Module
    layers: Callable[[Any], tuple[Layer, ...]]  # ModelConfig -> the layer graph in forward order
    spiking: bool = True
    data_parallel: str | None = None  # None, or why DDP training (strl.distributed) is refused
    mac_inputs: str = ""  # which Linear layers read real values, in words (the energy report's note)
    model: str = "strl"  # its `strl-train --model` choice
    variant: str = "paper"  # its `strl-train --variant` choice (the architecture; "paper": the paper's)
    # ModelConfig overrides that turn a preset's STRL into this family (`strl.families.run_config`)
    config: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    refuse: Callable[[Any], str | None] = lambda cfg: None  # why a config it claims cannot be built, or None
    # its own module types -> the generic op counter that counts each (energy.hooks.GENERIC)
    counted: Mapping[type, str] = field(default_factory=lambda: MappingProxyType({}))

    def __post_init__(self) -> None:
        if not self.name or not self.label:
            raise GraphError("a family needs a name and a label")
