"""Frozen configuration dataclasses, the presets `tiny`, `small` and `paper`, and the one
function that turns a preset and a few choices into the configs of a run (`run_config`).

Every constructor takes one of these; checkpoints store them as plain dicts (`asdict`) so a
model rebuilds from the file alone.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, Literal

from strl.errors import ConfigError

MAX_T_STEPS = 64  # micro-steps per token; the paper uses 4, and an edited checkpoint must not run until killed
# which of a LIF's leak and threshold are learnt, per layer (strl/lif.py: PLIF's alpha = sigmoid(w), a theta parameter)
LIF_LEARN: tuple[str, ...] = ("none", "leak", "threshold", "both")
MAX_BITS = 16  # act_bits / weight_bits (strl.quant): 2^16 levels, far beyond any width of interest, exact in float32

__all__ = [
    "ModelConfig",
    "LIF_LEARN",
    "check_bits",
    "DataConfig",
    "TrainConfig",
    "Preset",
    "PRESETS",
    "get_preset",
    "RunConfig",
    "run_config",
    "config_from_dict",
    "to_dict",
]

N_ACTIONS = 4  # left, right, up, down (docs/model.md)


def check_bits(act_bits: int | None, weight_bits: int | None) -> None:
    """A QNN's bit widths (strl.quant): None (float) or an integer, act_bits 1 .. MAX_BITS and
    weight_bits 2 .. MAX_BITS (symmetric weights need a sign and one magnitude bit)."""
    for name, bits, lo in (("act_bits", act_bits, 1), ("weight_bits", weight_bits, 2)):
        if bits is not None and (isinstance(bits, bool) or not isinstance(bits, int) or not lo <= bits <= MAX_BITS):
            raise ConfigError(f"{name} must be an integer in {lo} .. {MAX_BITS} (or None: float), got {bits!r}")


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of STRL (paper section 4) or of the Decision Transformer baseline.

    The paper gives L = 6, d = 256 and T_s = 4 only. Our choices where it is silent:
    n_heads = 8, d_hidden = 4 d, alpha = 0.5, theta = 1.0, sigmoid surrogate with slope 4,
    no bias on W_Q/W_K/W_V/W_O (eq. 5 writes X W), biases on the MLP (eq. after 7).
    Two STRL variants sit beside the paper's model, off by default (issue 13): a token without the
    previous action (`prev_action_input=False`), and a learnable gain per head on the attention
    logits (`attention_scale="learnable"`: with binary Q and K, Q K^T / sqrt(d_h) is at most
    sqrt(d_h), which may keep softmax from focusing on one key; not in the paper).
    The ANN twin (issue 14, `neuron="relu"`): the same architecture with each LIF replaced by a
    ReLU, one pass (t_steps = 1): the trained dense baseline that the energy report compares a
    spiking policy with. `variant` names the architecture ("paper": the paper's STRL); each other
    one is a model family's (`strl.families`), which checks the rest of the config.
    """

    kind: Literal["strl", "dt"] = "strl"
    state_dim: int = 2
    n_actions: int = N_ACTIONS
    d_model: int = 256
    n_layers: int = 6
    n_heads: int = 8  # our choice: the paper does not give the head count
    d_hidden: int = 1024  # our choice: 4 d; the paper does not give d_hidden
    t_steps: int = 4  # T_s, micro-steps of the multi-step LIF (paper: T = 4)
    alpha: float = 0.5  # LIF leak factor (paper eq. 3); our choice, not given in the paper
    theta: float = 1.0  # LIF threshold (paper eq. 4); our choice, not given in the paper
    surrogate: Literal["sigmoid", "arctan"] = "sigmoid"
    surrogate_slope: float = 4.0
    attention: Literal["causal", "bidirectional"] = "causal"
    max_len: int = 100  # positions of the learnable positional embedding p (paper: T_max)
    max_timestep: int = 1000  # size of the timestep embedding table E_t
    qkv_bias: bool = False
    dropout: float = 0.0  # DT only (kzl/decision-transformer uses 0.1); STRL has no dropout
    # Variants beside the paper's model (issue 13), off by default:
    prev_action_input: bool = True  # False: STRL's token drops W_a onehot(a_{t-1}) (isolates the leak it carries)
    # "learnable": a gain per head on Q K^T / sqrt(d_h), a deviation
    attention_scale: Literal["fixed", "learnable"] = "fixed"
    neuron: Literal["lif", "relu"] = "lif"  # "relu": the ANN twin (one pass, t_steps 1), not a spiking model
    variant: str = "paper"  # the architecture: "paper", or another family's (strl.families.VARIANTS)
    # The QNN twin (strl.quant): an ANN twin trained with every Linear's input fake-quantised to
    # act_bits and its weight to weight_bits (symmetric per output channel); None: float (the default)
    act_bits: int | None = None
    weight_bits: int | None = None
    # A learnable leak and/or threshold per LIF layer (strl/lif.py; issue 27, a lever for fewer spikes):
    # "leak" alpha = sigmoid(w) (PLIF, Fang et al., ICCV 2021), "threshold" theta a parameter, "both";
    # alpha and theta above are then the initial values. "none": the paper's fixed neuron (the default).
    # At t_steps 1 the leak multiplies the zero start state only: it gets no gradient and stays put.
    lif_learn: Literal["none", "leak", "threshold", "both"] = "none"

    def __post_init__(self) -> None:
        if self.kind not in ("strl", "dt"):
            raise ConfigError(f"kind must be 'strl' or 'dt', got {self.kind!r}")
        if self.attention not in ("causal", "bidirectional"):
            raise ConfigError(f"attention must be 'causal' or 'bidirectional', got {self.attention!r}")
        if self.surrogate not in ("sigmoid", "arctan"):
            raise ConfigError(f"surrogate must be 'sigmoid' or 'arctan', got {self.surrogate!r}")
        if self.attention_scale not in ("fixed", "learnable"):
            raise ConfigError(f"attention_scale must be 'fixed' or 'learnable', got {self.attention_scale!r}")
        if self.kind == "dt" and (not self.prev_action_input or self.attention_scale != "fixed"
                                  or self.neuron != "lif"):
            raise ConfigError("prev_action_input, attention_scale and neuron are STRL variants; "
                              "the DT has none of them")
        if self.neuron not in ("lif", "relu"):
            raise ConfigError(f"neuron must be 'lif' or 'relu', got {self.neuron!r}")
        if not isinstance(self.variant, str) or not self.variant:
            raise ConfigError(f"variant must be an architecture's name (strl.families.VARIANTS), got {self.variant!r}")
        if self.neuron == "relu" and self.t_steps != 1:
            raise ConfigError(f"the ANN twin (neuron='relu') runs one pass: t_steps must be 1, got {self.t_steps}")
        for name in ("state_dim", "n_actions", "d_model", "n_layers", "n_heads", "d_hidden", "t_steps", "max_len"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.d_model % self.n_heads:
            raise ConfigError(f"d_model={self.d_model} is not divisible by n_heads={self.n_heads}")
        if not 0.0 <= self.alpha < 1.0:
            raise ConfigError(f"alpha must lie in [0, 1), got {self.alpha}")
        # a spike is U > theta: theta <= 0 fires on nothing at all
        if not (math.isfinite(self.theta) and self.theta > 0):
            raise ConfigError(f"theta must be a finite number > 0, got {self.theta}")
        if self.t_steps > MAX_T_STEPS:
            raise ConfigError(f"t_steps must be <= {MAX_T_STEPS} (micro-steps per token), got {self.t_steps}")
        # a QNN is an ANN twin's (a spiking model's activations are spikes already; the DT is no twin)
        check_bits(self.act_bits, self.weight_bits)
        if (self.act_bits is not None or self.weight_bits is not None) and (self.kind != "strl"
                                                                            or self.neuron != "relu"):
            model = "the Decision Transformer" if self.kind == "dt" else f"a spiking model (neuron={self.neuron!r})"
            raise ConfigError(f"act_bits and weight_bits quantise an ANN twin (neuron='relu', strl-train --model ann); "
                              f"{model} takes none")
        if self.lif_learn not in LIF_LEARN:
            raise ConfigError(f"lif_learn must be one of {', '.join(LIF_LEARN)}, got {self.lif_learn!r}")
        if self.lif_learn != "none" and (self.kind != "strl" or self.neuron != "lif"):
            model = "the Decision Transformer" if self.kind == "dt" else "the ANN twin (neuron='relu')"
            raise ConfigError(f"lif_learn={self.lif_learn!r} learns a LIF's leak or threshold; {model} has no LIF")
        if self.lif_learn in ("leak", "both") and self.alpha <= 0:
            raise ConfigError("lif_learn with a learnable leak needs alpha > 0 (alpha = sigmoid(w) never reaches 0)")


@dataclass(frozen=True)
class DataConfig:
    """The 21x21 maze dataset (paper section 5): mazes, truncation and the split by layout."""

    n_mazes: int = 50_000
    size: int = 21
    t_max: int = 100  # episode truncation; ~40% of 21x21 expert paths are longer than 100
    seed: int = 0
    split: tuple[float, float, float] = (0.70, 0.15, 0.15)
    obs: Literal["xy", "xy+walls"] = "xy"
    step_reward: float = -0.1
    goal_reward: float = 1.0
    # G_t is divided by this before W_r (the Decision Transformer's `scale`); the paper is silent.
    # 10 brings the maze returns (-9.9 .. 1) to about unit scale, so that W_r G does not swamp
    # the state and action terms of the token before the encoding LIF.
    rtg_scale: float = 10.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rtg_scale) and self.rtg_scale > 0):
            raise ConfigError(f"rtg_scale must be a finite number > 0, got {self.rtg_scale}")
        if self.size < 5 or self.size % 2 == 0:
            raise ConfigError(f"maze size must be odd and >= 5, got {self.size}")
        if self.n_mazes < 3:
            raise ConfigError(f"n_mazes must be >= 3 (one per split), got {self.n_mazes}")
        if abs(sum(self.split) - 1.0) > 1e-9 or min(self.split) <= 0:
            raise ConfigError(f"split fractions must be positive and sum to 1, got {self.split}")
        if self.obs not in ("xy", "xy+walls"):
            raise ConfigError(f"obs must be 'xy' or 'xy+walls', got {self.obs!r}")
        if self.t_max < 1:
            raise ConfigError(f"t_max must be >= 1, got {self.t_max}")

    @property
    def state_dim(self) -> int:
        return 2 if self.obs == "xy" else 6


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation (paper section 5): AdamW lr 1e-3, wd 1e-4, cosine, clip 1.0, batch 32, 10 epochs."""

    lr: float = 1e-3
    weight_decay: float = 1e-4
    batch_size: int = 32
    epochs: int = 10
    grad_clip: float = 1.0
    seed: int = 0
    max_steps: int | None = None  # stop after this many optimiser steps in total (tests, smoke runs)
    eval_batch_size: int = 256
    rollouts: int = 100  # closed-loop episodes on held-out test mazes
    rollout_t_max: int = 200  # closed-loop horizon (>= 200, docs/model.md)
    save_every: int = 100  # optimiser steps between rolling last.pt saves (resume points)
    # How the LIFs compute while training (strl.lif): "eager" or "compiled" (TorchInductor; the
    # same spikes and, at our layer widths, the same gradients bit for bit; faster once compiled).
    lif_kernel: Literal["eager", "compiled"] = "eager"
    # How the whole step computes (strl.model.set_step_kernel): "eager" (the reference), or "fused":
    # attention through scaled_dot_product_attention, forward and backward compiled as one graph
    # (equal to fp32 rounding; overrides lif_kernel, whose LIF loop it compiles inside the graph).
    step_kernel: Literal["eager", "fused"] = "eager"
    # Activity regularisation (strl.activity): lambda times the LIFs' firing rate over valid tokens
    # added to the loss (0: off, today's training); with spike_target, lambda * relu(rate - target).
    spike_penalty: float = 0.0
    spike_target: float | None = None

    def __post_init__(self) -> None:
        if self.lif_kernel not in ("eager", "compiled"):
            raise ConfigError(f"lif_kernel must be 'eager' or 'compiled', got {self.lif_kernel!r}")
        if self.step_kernel not in ("eager", "fused"):
            raise ConfigError(f"step_kernel must be 'eager' or 'fused', got {self.step_kernel!r}")
        if not (isinstance(self.spike_penalty, (int, float)) and math.isfinite(self.spike_penalty)
                and self.spike_penalty >= 0):
            raise ConfigError(f"spike_penalty must be a finite number >= 0, got {self.spike_penalty}")
        if self.spike_target is not None:
            if not (isinstance(self.spike_target, (int, float)) and 0.0 <= self.spike_target <= 1.0):
                raise ConfigError(f"spike_target must be a firing rate in [0, 1], got {self.spike_target}")
            if not self.spike_penalty:
                raise ConfigError("spike_target needs a spike_penalty > 0 (the weight of the target term)")
        for name in ("lr", "grad_clip"):  # inf and nan fail this too
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ConfigError(f"{name} must be a finite number > 0, got {getattr(self, name)}")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ConfigError(f"weight_decay must be a finite number >= 0, got {self.weight_decay}")
        for name in ("batch_size", "epochs", "eval_batch_size", "rollout_t_max", "save_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.rollouts < 0:
            raise ConfigError(f"rollouts must be >= 0, got {self.rollouts}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ConfigError(f"max_steps must be >= 1, got {self.max_steps}")


@dataclass(frozen=True)
class Preset:
    """A named bundle of the three configs."""

    model: ModelConfig
    data: DataConfig
    train: TrainConfig = field(default_factory=TrainConfig)


# The cpu preset's peak learning rate (the paper's 1e-3 elsewhere), from the sweep's third round:
# in 2,000 cosine steps, 1e-3 ends at 96.9% (bf16), 2e-3 at 99.64% and 3e-3 at 99.74%, the last
# passing 99% by step 594; a higher peak keeps the rate up while the model learns to read.
LR_CPU = 3e-3

PRESETS: dict[str, Preset] = {
    # tiny: trains in a few minutes on 2 CPU cores; used by tests and `make run`.
    "tiny": Preset(
        model=ModelConfig(d_model=32, n_layers=2, n_heads=2, d_hidden=64, t_steps=4),
        data=DataConfig(n_mazes=2000),
        train=TrainConfig(epochs=10, rollouts=50),
    ),
    # small: a CPU-sized run (tens of minutes on 2 cores).
    "small": Preset(
        model=ModelConfig(d_model=64, n_layers=2, n_heads=4, d_hidden=256, t_steps=4),
        data=DataConfig(n_mazes=5000),
        train=TrainConfig(epochs=5, rollouts=100),
    ),
    # cpu: the reproduction preset (issue 13), chosen by the sweep in reports/results/sweep (sweep.png):
    # an STRL whose bidirectional model reaches the paper's >= 99% per-step validation accuracy
    # within a CPU budget (a run is 4-7 minutes on one core; the grid's rows take about 26 minutes
    # per seed on 2 cores, measured with other work on the machine). One head
    # (d_h 64: a binary-Q-K logit is at most sqrt(d_h)) and a learnable gain per head on the logits
    # (`attention_scale`, a deviation from the paper: without it 85.5% in 2,000 steps); d 32 stays
    # at 78.5% even with both. 20 epochs of 66 steps on 3,000 mazes; the same step cap (1,320) on
    # the D4RL data. The sweep's fourth round found L 1 (99.57%) and 1,500 mazes (99.59%) enough too.
    # The DT takes the paper's fixed scale (`run_config`).
    "cpu": Preset(
        model=ModelConfig(d_model=64, n_layers=2, n_heads=1, d_hidden=256, t_steps=4, attention_scale="learnable"),
        data=DataConfig(n_mazes=3000),
        train=TrainConfig(epochs=20, max_steps=1320, lr=LR_CPU, rollouts=100, lif_kernel="compiled"),
    ),
    # paper: the paper's exact hyperparameters (L = 6, d = 256, T_s = 4, 50,000 mazes, 10 epochs).
    "paper": Preset(model=ModelConfig(), data=DataConfig(), train=TrainConfig()),
}


def get_preset(name: str) -> Preset:
    """Return a preset by name, with a clear error for an unknown one."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}") from None


@dataclass(frozen=True)
class RunConfig:
    """The three configs of one training run."""

    model: ModelConfig
    data: DataConfig
    train: TrainConfig


def run_config(preset: str, *, kind: str = "strl", attention: str = "causal", data: DataConfig | None = None,
               state_dim: int | None = None, train_defaults: dict[str, Any] | None = None,
               model: dict[str, Any] | None = None, **train: Any) -> RunConfig:
    """The per-run policy, in one place (used by `strl-train`, `make run` and the grid):
    the preset's configs with the model kind and attention; dropout 0.1 for the DT (as
    kzl/decision-transformer), none for STRL; `max_len` = the data's `t_max` (one position per
    trajectory step); `state_dim` of the data (default: the grid observation's); `train_defaults`:
    the data source's run policy under this preset (`strl.sources.train_defaults`, e.g. 20 epochs on
    D4RL data alone under `paper`), which `train` overrides beat. The DT takes none
    of the STRL-only variants (`prev_action_input`, `attention_scale`) a preset may set. `kind` is
    "strl" or "dt"; `strl.families.run_config` takes any family by name (the ANN twin, ...).
    `model` holds ModelConfig overrides and `train` TrainConfig overrides; a None value keeps the preset's."""
    if kind not in ("strl", "dt"):
        raise ConfigError(f"kind must be 'strl' or 'dt', got {kind!r} "
                          "(a model family by name: strl.families.run_config)")
    p = get_preset(preset)
    data = p.data if data is None else data
    over = {k: v for k, v in train.items() if v is not None}
    for key, value in (train_defaults or {}).items():
        over.setdefault(key, value)
    base = p.model if kind == "strl" else replace(p.model, kind="dt", prev_action_input=True, attention_scale="fixed")
    cfg = replace(base, kind=kind, attention=attention, state_dim=data.state_dim if state_dim is None else state_dim,
                  dropout=0.1 if kind == "dt" else 0.0, max_len=data.t_max, **(model or {}))
    return RunConfig(cfg, data, replace(p.train, **over))


def config_from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Rebuild a config dataclass from its `asdict` form, refusing unknown keys."""
    names = {f.name for f in fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ConfigError(f"unknown {cls.__name__} fields: {', '.join(sorted(unknown))}")
    kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
    return cls(**kwargs)


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain-type dict of a config (tuples become lists for JSON and weights_only loading)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(cfg).items()}
