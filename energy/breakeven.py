"""Break-even: the firing rate, and the number of micro-steps T_s, at which a spiking model costs
what its strongest fair ANN twin costs, per profile, dataflow and memory organisation.

The model, stated (every break-even figure is this model, not a measurement):
- Firing rate: the counts a spike drives scale with the mean firing rate by one factor
  s = r / r_measured: every AC (synaptic events, attention coincidences), the spikes delivered and
  the weight reads of AC work. Everything else stays: MACs on real-valued inputs, neuron updates,
  adds and nonlinear ops, activation traffic (a bit per input, spike or not). Pricing is linear
  in the counts, so E(s) = F + s V with F = E(0) and V = E(1) - F, and the break-even rate is
  r* = r_measured (E_twin - F) / V; there is none when F >= E_twin (the spike-independent work
  alone costs more than the twin). Coincidences of spike x spike products scale about as s^2 in
  truth: linear overstates the spiking model's cost below the measured rate and understates it above.
- T_s at the measured rate: a layer counted once per token (the embedding; STRL's head after the
  mean over micro-steps: one entry in its per-step counts) stays, every other layer's joules scale
  with T_s: E(T) = E_once + T E_step, T* = (E_twin - E_once) / E_step. The firing rate itself
  moves with T_s after retraining (the grid's T_s sweep measures that); here it is held.
- Spikes per synapse per inference: the ACs of the spike-fed Linear layers per decision over their
  synapses (d_in x d_out each), the measure of Dampfhoffer et al. (IEEE TETCI 2023: SNNs compete
  only at 0.15-1.38 spikes per synapse per inference, the ANN at its best). Yan et al. (arXiv
  2409.08290) put the break-even of a T = 5 SNN against a 3-bit QNN at a 5.7-6.4% firing rate.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from strl.energy.costs import CostProfile
from strl.energy.pricing import Pricing, Side, price_layers, price_model

__all__ = ["DAMPFHOFFER_SPIKES_PER_SYNAPSE", "YAN_RATE_T5", "scale_spikes", "spikes_per_synapse", "breakeven_entry",
           "breakeven", "spike_budget"]

DAMPFHOFFER_SPIKES_PER_SYNAPSE = (0.15, 1.38)  # Dampfhoffer et al., IEEE TETCI 2023
YAN_RATE_T5 = (0.057, 0.064)  # Yan et al., arXiv 2409.08290: T = 5 against a 3-bit QNN
SPIKE_COUNTS = ("ac", "spikes", "weight_reads_token_ac")  # the counts that scale with the firing rate


def scale_spikes(side: Side, s: float) -> Side:
    """The side with the counts its spikes drive scaled by s (the module doc's model)."""
    layers = []
    for la in side.layers:
        new = {**la, **{k: la.get(k, 0) * s for k in SPIKE_COUNTS}}
        if "ac" in la.get("per_step", {}):
            new["per_step"] = {**la["per_step"], "ac": [v * s for v in la["per_step"]["ac"]]}
        layers.append(new)
    totals = {**side.totals, **{k: side.totals.get(k, 0) * s for k in (*SPIKE_COUNTS, "ac_attention")}}
    return replace(side, layers=layers, totals=totals)


def _steps(layer: dict[str, Any]) -> int:
    per = layer.get("per_step") or {}
    lengths = [len(v) for v in per.values() if v]
    return max(lengths) if lengths else 0  # 0: not recorded (an element-wise op: it runs per micro-step)


def spikes_per_synapse(side: Side) -> float | None:
    """Mean ACs a synapse of a spike-fed Linear receives per decision (None without one)."""
    fed = [la for la in side.layers if la["kind"] == "linear" and la["ac"] > 0]
    synapses = sum(la["dense"] / (side.tokens * max(_steps(la), 1)) for la in fed) if side.tokens else 0
    return sum(la["ac"] for la in fed) / side.tokens / synapses if synapses else None


def _rate(side: Side) -> float | None:
    return side.totals.get("firing_rate")


def breakeven_entry(side: Side, p: CostProfile, profiles: dict[str, CostProfile], pricing: Pricing,
                    twin_joules_per_decision: float, twin: str, t_steps: int) -> dict[str, Any]:
    """The break-even rate and T_s of one profile under one pricing, against the twin's J per decision."""
    per = lambda e: e[p.name]["joules_per_decision"]  # noqa: E731
    measured = per(price_model(side, [p], profiles, pricing))
    fixed = per(price_model(scale_spikes(side, 0.0), [p], profiles, pricing))
    var = measured - fixed
    rate = _rate(side)
    s_star = (twin_joules_per_decision - fixed) / var if var > 0 else None
    r_star = None if s_star is None or s_star < 0 or rate is None else s_star * rate
    layers = price_layers(side, [p], profiles, pricing)
    once = sum(la["energy_joules"][p.name] for la in layers if t_steps > 1 and _steps(la) == 1) / side.tokens
    step = (measured - once) / t_steps
    t_star = (twin_joules_per_decision - once) / step if step > 0 else None
    return {
        "twin": twin, "twin_joules_per_decision": twin_joules_per_decision, "joules_per_decision": measured,
        "ratio": measured / twin_joules_per_decision if twin_joules_per_decision else None,
        "firing_rate": rate, "breakeven_firing_rate": r_star,
        "spike_free_joules_per_decision": fixed, "spike_joules_per_decision": var,
        "t_steps": t_steps, "breakeven_t_steps": t_star if t_star is None or t_star > 0 else None,
        "verdict": _verdict(measured, twin_joules_per_decision, rate, r_star),
    }


def _verdict(measured: float, twin: float, rate: float | None, r_star: float | None) -> str:
    if r_star is None:
        return "no break-even: the spike-independent work alone costs more than the twin"
    side = "below" if measured < twin else "above"
    return f"fires at {rate:.4f}, {side} the break-even {r_star:.4f}: {'cheaper' if measured < twin else 'dearer'}"


def breakeven(side: Side, chosen: list[CostProfile], profiles: dict[str, CostProfile], pricing: Pricing,
              twins: dict[str, dict[str, tuple[str, float]]], t_steps: int) -> dict[str, dict[str, Any]]:
    """`breakeven[profile][dataflow]` for a spiking side: `twins[dataflow][profile]` is (twin name,
    its J per decision) under that dataflow at the pricing's memory organisation."""
    out: dict[str, dict[str, Any]] = {p.name: {} for p in chosen}
    for dataflow, by_profile in twins.items():
        priced = replace(pricing, dataflow=dataflow)
        for p in chosen:
            if p.name in by_profile and by_profile[p.name][1]:
                name, joules = by_profile[p.name]
                out[p.name][dataflow] = breakeven_entry(side, p, profiles, priced, joules, name, t_steps)
    return {k: v for k, v in out.items() if v}


def spike_budget(side: Side) -> dict[str, Any]:
    """The measured spike budget beside the literature's break-even thresholds (module doc)."""
    return {"firing_rate": _rate(side), "spikes_per_synapse_per_inference": spikes_per_synapse(side),
            "dampfhoffer_spikes_per_synapse": list(DAMPFHOFFER_SPIKES_PER_SYNAPSE),
            "yan_firing_rate_t5": list(YAN_RATE_T5)}
