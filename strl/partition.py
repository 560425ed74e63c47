"""Where each part of a model runs on a neuromorphic target: one partition, shared by the energy
model (which prices host work at the host's CMOS costs) and the NIR exporter (which writes host
work as explicit boundaries), so the two never disagree (issue 14).

Placements of the STRL modules (dotted paths as `named_modules` gives them; the root is `model`):
    chip    spike-fed synaptic layers and the LIF neurons: what a neuromorphic core runs
    graded  a synaptic layer or sum whose input is real-valued (a host op's output, or a sum with
            one): a NIR Affine node (or converging edges) that a core with graded spikes (Loihi 2)
            can run, and host work on a binary-spike chip (Loihi 2018, TrueNorth: our profiles)
    host    what no neuromorphic core runs: the embedding (table lookups, real projections, the
            token sum), the attention core (activation x activation products, softmax), LayerNorm
            and the residual sum feeding it, the mean over the T_s micro-steps (the root)
The spike-driven variant (strl/spike_driven.py) places every block layer on the chip (all of
them read spikes; the membrane-shortcut sums are synaptic input to the next neuron) but the
spike-only attention core, which multiplies two activations; its head reads spikes.
The DT and the ANN twin have no spiking neurons: every module is host work.
"""

from __future__ import annotations

from strl.config import ModelConfig

__all__ = ["CHIP", "GRADED", "HOST", "PLACEMENTS", "partition", "host_units", "runs_on_host"]

CHIP, GRADED, HOST = "chip", "graded", "host"
PLACEMENTS = (CHIP, GRADED, HOST)
ROOT = "model"  # energy.hooks.ROOT_NAME: the root module's own ops (STRL: the mean over micro-steps)


def _strl(cfg: ModelConfig) -> dict[str, str]:
    out = {ROOT: HOST, "embed": HOST, "embed.state": HOST, "embed.rtg": HOST, "embed.timestep": HOST, "encode": CHIP}
    if cfg.prev_action_input:
        out["embed.prev_action"] = HOST
    for i in range(cfg.n_layers):
        p = f"blocks.{i}"
        fed = CHIP if i == 0 else GRADED  # block 0 reads the encoding LIF's spikes; later ones Z + Y (Z is real)
        for w in ("q", "k", "v"):
            out[f"{p}.attn.{w}_proj"] = fed
            out[f"{p}.attn.{w}_lif"] = CHIP
        out.update({
            f"{p}.attn.core": HOST, f"{p}.attn.o_proj": GRADED, f"{p}.attn.o_lif": CHIP,
            f"{p}.res1": HOST, f"{p}.norm": HOST,
            f"{p}.mlp.fc1": GRADED, f"{p}.mlp.lif1": CHIP, f"{p}.mlp.fc2": CHIP, f"{p}.mlp.lif2": CHIP,
            f"{p}.res2": GRADED,
        })
    out["head"] = GRADED  # reads the host's mean
    return out


def _spike_driven(cfg: ModelConfig) -> dict[str, str]:
    out = {ROOT: HOST, "embed": HOST, "embed.state": HOST, "embed.rtg": HOST, "embed.timestep": HOST, "out_lif": CHIP, "head": CHIP}
    if cfg.prev_action_input:
        out["embed.prev_action"] = HOST
    for i in range(cfg.n_layers):
        p = f"blocks.{i}"
        out.update({f"{p}.{m}": CHIP for m in ("in_lif", "q_proj", "k_proj", "v_proj", "q_lif", "k_lif", "v_lif", "attn_lif",
                                               "o_proj", "res1", "mlp_lif", "fc1", "lif1", "fc2", "res2")})
        out[f"{p}.core"] = HOST
    return out


def partition(cfg: ModelConfig) -> dict[str, str]:
    """Placement of every counted module of a model built from cfg (containers omitted)."""
    if cfg.kind != "strl" or cfg.neuron != "lif":
        return {}  # an ANN: runs_on_host says host for every module
    return _spike_driven(cfg) if cfg.variant == "spike-driven" else _strl(cfg)


def runs_on_host(cfg: ModelConfig, module: str, graded_spikes: bool = False) -> bool:
    """Whether a module's work is host work on a chip with (or without) graded spikes."""
    place = partition(cfg).get(module, HOST)
    return place == HOST or (place == GRADED and not graded_spikes)


def host_units(cfg: ModelConfig) -> list[tuple[str, tuple[str, ...]]]:
    """The host boundaries of a STRL, in compute order, as the NIR exporter writes them: (name,
    the modules it covers). The residual sum res1 is the LayerNorm unit's input; the root's
    mean over micro-steps is `head.mean` (before the head in the paper's model, after it in the
    spike-driven one, whose head reads spikes)."""
    units: list[tuple[str, tuple[str, ...]]] = [("embed", tuple(m for m in partition(cfg) if m == "embed" or m.startswith("embed.")))]
    if cfg.variant == "spike-driven":  # the attention cores; the mean over micro-steps follows the head
        return units + [(f"blocks.{i}.core", (f"blocks.{i}.core",)) for i in range(cfg.n_layers)] + [("head.mean", (ROOT,))]
    for i in range(cfg.n_layers):
        units += [(f"blocks.{i}.attn.core", (f"blocks.{i}.attn.core",)), (f"blocks.{i}.norm", (f"blocks.{i}.res1", f"blocks.{i}.norm"))]
    return units + [("head.mean", (ROOT,))]
