"""Run an exported STRL as its partition: host ops in torch, NIR segments by a runner.

`run_partitioned(exported, batch, host, run_segment)` schedules the graph of `strl.export.nir.writer`:
every host op (`HostRunner`: the model's own embedding, attention cores, LayerNorms and the
mean over micro-steps) and every NIR segment (by default `reference_segment_runner`, forward
Euler from the NIR parameters alone; the tests pass snnTorch's importer, or any reader's) in
dependency order, and returns the logits. It is how a deployment that splits the model between
a neuromorphic chip and a host computes, and the check that the written graph is the model.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn

from strl.export.nir.writer import ExportedGraph, Segment, graph_segments, host_ops_from_metadata
from strl.model import attention_mask

__all__ = ["HostRunner", "SegmentRunner", "reference_segment_runner", "run_partitioned"]


class HostRunner:
    """The host ops of an exported spiking model, run with the model's own torch modules."""

    def __init__(self, model: nn.Module) -> None:
        self.model = model.eval()

    def __call__(self, op: dict[str, Any], inputs: list[Tensor], batch: dict[str, Tensor]) -> Tensor:
        m, t_s = self.model, self.model.cfg.t_steps
        if op["kind"] == "token_embedding":
            e = m.embed(batch["states"], batch["prev_actions"], batch["rtg"], batch["timesteps"])
            return e.unsqueeze(0).expand(t_s, *e.shape)
        if op["kind"].endswith("attention_core"):  # any family's attention core: the module's forward(q, k, v, allowed)
            allowed = attention_mask(batch["mask"], m.cfg.attention == "causal")
            return m.get_submodule(op["name"])(*inputs, allowed)
        if op["kind"] == "layer_norm":
            return m.get_submodule(op["name"])(inputs[0])
        if op["kind"] == "mean_over_micro_steps":
            return inputs[0].mean(0, keepdim=True)  # one step: the head reads it once
        raise ValueError(f"unknown host op kind {op['kind']!r}")


SegmentRunner = Callable[[Segment, Tensor], Tensor]  # (segment, input (T, ..., n)) -> output (T, ..., m)


def reference_segment_runner(segment: Segment, x: Tensor, record: dict[str, Tensor] | None = None) -> Tensor:
    """Run a float segment from its NIR parameters alone (forward Euler with the recorded dt);
    `record` receives each LIF node's spikes by node name."""
    import nir

    for name in segment.nodes:
        node = segment.graph.nodes[name]
        if isinstance(node, (nir.Linear, nir.Affine)):
            bias = torch.from_numpy(node.bias) if isinstance(node, nir.Affine) else None
            x = torch.nn.functional.linear(x, torch.from_numpy(node.weight), bias)
        elif isinstance(node, nir.LIF):
            dt = float(segment.graph.metadata["dt"])
            alpha = torch.from_numpy(1.0 - dt / node.tau).float()
            gain = torch.from_numpy(node.r * dt / node.tau).float()
            theta, v_reset = torch.from_numpy(node.v_threshold).float(), torch.from_numpy(node.v_reset).float()
            u, out = torch.zeros_like(x[0]), []
            for i_t in x:
                u = alpha * u + gain * i_t
                s = (u > theta).to(x.dtype)
                out.append(s)
                u = torch.where(s > 0, v_reset, u)
            x = torch.stack(out)
            if record is not None:
                record[name] = x
        else:
            raise ValueError(f"segment {segment.name}: cannot run node {name} of type {type(node).__name__}")
    return x


def run_partitioned(exported: ExportedGraph, batch: dict[str, Tensor], host: HostRunner,
                    run_segment: SegmentRunner = reference_segment_runner) -> tuple[Tensor, dict[str, Tensor]]:
    """Run the whole model as host ops + NIR segments; return logits (B, S, |A|) and the value of
    every graph node. Each segment and host op runs over all T_s micro-steps in turn (no value
    crosses back to an earlier micro-step, so this equals stepping the whole graph per micro-step)."""
    g = exported.graph
    preds: dict[str, list[str]] = {n: [] for n in g.nodes}
    for s, t in g.edges:
        preds[t].append(s)
    values: dict[str, Tensor] = {}

    def summed(names: list[str]) -> Tensor:
        total = values[names[0]]
        for n in names[1:]:
            total = total + values[n]
        return total

    segments = {s.nodes[0]: s for s in graph_segments(exported)}
    host_by_output = {o: op for op in host_ops_from_metadata(g) for o in op["outputs"]}
    pending = [n for n in g.nodes if n in segments or n in host_by_output or n == "logits"]
    while pending:  # every producer appears before its consumers after a few passes
        progressed = False
        for n in list(pending):
            if n in host_by_output:
                op = host_by_output[n]
                ins = [p for p in op["inputs"] if p in g.nodes]
                if not all(all(p in values for p in preds[i]) for i in ins):
                    continue
                values[n] = host(op, [summed(preds[i]) for i in ins], batch)
            elif n == "logits":
                if not all(p in values for p in preds[n]):
                    continue
                values[n] = summed(preds[n])
            else:
                seg = segments[n]
                if not all(p in values for p in seg.sources):
                    continue
                out = run_segment(seg, summed(list(seg.sources)))
                values[seg.nodes[-1]] = out
            pending.remove(n)
            progressed = True
        if not progressed:
            raise ValueError(f"graph cannot be scheduled; stuck at {pending[:3]}")
    return values["logits"][0], values

