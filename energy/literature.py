"""The energy convention of most SNN papers, computed from our exact counts, to sit beside them.

Spikformer (Zhou et al., ICLR 2023, eq. 17 and its appendix) and the Spike-driven Transformer
(Yao et al., NeurIPS 2023, section 5 and its appendix) report

    E = E_MAC x FLOPs(first layer) + E_AC x SOPs(rest),   E_MAC = 4.6 pJ, E_AC = 0.9 pJ (45 nm, Horowitz 2014)

with SOPs summed over the T time steps (a SOP: one synaptic op on a non-zero input), attention
products counted as ACs, and normalisation, softmax, neuron updates, spikes and memory ignored;
the ANN is E_MAC x its FLOPs. Here the first layer is the token embedding (every synaptic layer
whose dotted name starts with "embed"), priced at its dense op count; SOPs(rest) are every other
synaptic layer's ACs plus its non-zero-input MACs (`mac_nnz`), all priced as ACs, as the formula
does whatever the input. The ANN side is E_MAC x the dense twin's MACs (attention included).
This is what a reader compares a paper's figure with; the honest count is the profile table.
"""

from __future__ import annotations

from typing import Any

__all__ = ["E_MAC_PJ", "E_AC_PJ", "FORMULA", "CITATION", "literature_energy"]

E_MAC_PJ = 4.6  # Horowitz, ISSCC 2014, fig. 1.1.9: 32-bit float mult 3.7 + add 0.9 pJ (45 nm)
E_AC_PJ = 0.9  # Horowitz, ISSCC 2014: 32-bit float add 0.9 pJ
FORMULA = "E = E_MAC x FLOPs(first layer) + E_AC x SOPs(rest); E_MAC 4.6 pJ, E_AC 0.9 pJ"
CITATION = ("Zhou et al., Spikformer, ICLR 2023; Yao et al., Spike-driven Transformer, NeurIPS 2023 "
            "(SOPs summed over time steps; attention as ACs; normalisation, softmax, neurons and memory ignored)")
SYNAPTIC_KINDS = ("linear", "embedding", "attention")


def literature_energy(layers: list[dict[str, Any]], ann_macs: int, tokens: int, spiking: bool = True) -> dict[str, Any]:
    """The formula's joules per decision for a model's report layers, and for its dense ANN twin
    (`ann_macs`); `spiking=False` (the DT, the ANN twin) prices every op as the ANN does: E_MAC x FLOPs."""
    synaptic = [la for la in layers if la["kind"] in SYNAPTIC_KINDS]
    first = [la for la in synaptic if la["name"].startswith("embed")]
    rest = [la for la in synaptic if not la["name"].startswith("embed")]
    flops_first = sum(la["dense"] for la in first)
    if spiking:
        sops = sum(la["ac"] + la["mac_nnz"] for la in rest)
        joules = (E_MAC_PJ * flops_first + E_AC_PJ * sops) * 1e-12
    else:
        sops = 0
        joules = E_MAC_PJ * ann_macs * 1e-12
    ann = E_MAC_PJ * ann_macs * 1e-12
    per = (lambda j: j / tokens) if tokens else (lambda j: None)  # noqa: E731
    return {
        "formula": FORMULA, "citation": CITATION, "first_layer": [la["name"] for la in first],
        "first_layer_flops": flops_first, "sops": sops, "ann_flops": ann_macs,
        "joules_per_decision": per(joules), "ann_joules_per_decision": per(ann),
        "model_over_ann": joules / ann if ann else None,
    }
