"""STRL: the spiking transformer for offline RL (paper section 4), read top to bottom.

Shapes are time-first, (T_s, B, S, d): T_s LIF micro-steps, batch, sequence, width.
    token   e_t = W_s s~_t + W_a onehot(a_{t-1}) + W_r G_t + E_t(t) + p_t        (section 4.1)
    encode  X = LIF(repeat(e, T_s))                                               (multi-step expansion)
    block   Q, K, V = LIF(X W_Q), LIF(X W_K), LIF(X W_V)                          (eq. 5-6)
            A = softmax(Q K^T / sqrt(d/h) + mask) V ;  A' = LIF(A W_O)            (eq. 7)
            Z = LayerNorm(X + A') ;  Y = LIF(LIF(Z W_1 + b_1) W_2 + b_2) ;  out = Z + Y
    head    logits = W_out mean_T(X^(L)) + b_out                                  (eq. 8)
The mask is causal by default (the policy is pi(a_t | s_1:t, a_1:t-1, G_1:t, t_1:t), eq. 17);
`attention="bidirectional"` lets every token see the whole trajectory, which is what the
paper's 99.64% needs (docs/model.md). Padded keys are always masked.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from strl.config import ModelConfig
from strl.errors import ConfigError
from strl.graph import CHIP, GRADED, HOST, ROOT, Family, Layer
from strl.lif import LIF, set_lif_kernel

__all__ = ["STRL", "TokenEmbedding", "AttentionCore", "ResidualAdd", "ReLUNeuron", "attention_mask",
           "make_lif", "layers", "set_step_kernel", "STEP_KERNELS",
           "embed_layers",
           "FAMILY", "ANN_TWIN"]


class ReLUNeuron(nn.Module):
    """The ANN twin's neuron (`ModelConfig.neuron="relu"`): max(0, x) where STRL has a LIF."""

    def forward(self, x: Tensor) -> Tensor:
        return torch.relu(x)


def make_lif(cfg: ModelConfig) -> nn.Module:
    """The model's neuron: the paper's LIF, or a ReLU in the ANN twin."""
    if cfg.neuron == "relu":
        return ReLUNeuron()
    return LIF(cfg.alpha, cfg.theta, cfg.surrogate, cfg.surrogate_slope, learn=cfg.lif_learn)


def attention_mask(mask: Tensor, causal: bool) -> Tensor:
    """Boolean (B, 1, S, S) mask, True where query i may attend to key j."""
    allowed = mask[:, None, None, :]  # padded keys are never seen
    if causal:
        s = mask.shape[1]
        allowed = allowed & torch.ones(s, s, dtype=torch.bool, device=mask.device).tril()
    return allowed


class TokenEmbedding(nn.Module):
    """One token per step: the sum of state, previous-action, return-to-go, timestep and position."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.state = nn.Linear(cfg.state_dim, cfg.d_model, bias=False)  # W_s
        # W_a onehot(.), index |A| = "no action"; absent in the variant without the previous action
        self.prev_action = nn.Embedding(cfg.n_actions + 1, cfg.d_model) if cfg.prev_action_input else None
        self.rtg = nn.Linear(1, cfg.d_model, bias=False)  # W_r
        self.timestep = nn.Embedding(cfg.max_timestep, cfg.d_model)  # E_t
        self.position = nn.Parameter(torch.zeros(cfg.max_len, cfg.d_model))  # p
        nn.init.normal_(self.position, std=0.02)

    def describe(self, cfg: ModelConfig) -> tuple[str, str]:
        """(op kind, what it computes): the host op an exporter writes for it (`strl.export.nir.writer`)."""
        return "token_embedding", ("e = W_s s~ + W_a[a_prev] + W_r G + E_t[t] + p[pos] (real-valued projections and "
                                   f"table lookups), the same e on each of the T_s={cfg.t_steps} micro-steps")

    def forward(self, states: Tensor, prev_actions: Tensor, rtg: Tensor, timesteps: Tensor, offset: int = 0) -> Tensor:
        """Tokens (B, S, d) for window positions offset .. offset + S - 1 (offset > 0: incremental decoding)."""
        s = states.shape[1]
        if self.prev_action is None:
            return (self.state(states) + self.rtg(rtg.unsqueeze(-1)) + self.timestep(timesteps)
                    + self.position[offset : offset + s])
        return (
            self.state(states)
            + self.prev_action(prev_actions)
            + self.rtg(rtg.unsqueeze(-1))
            + self.timestep(timesteps)
            + self.position[offset : offset + s]
        )  # (B, S, d)


class AttentionCore(nn.Module):
    """softmax(Q K^T / sqrt(d_h) + mask) V per head and micro-step; the host op of the block.

    A module of its own so that energy hooks see its spike inputs and exporters mark it as a
    host boundary. Inputs: queries (T_s, B, S, d) and keys, values (T_s, B, S_k, d) spikes
    (S_k = S, except when `strl.decode` feeds one new query against cached keys), `allowed`
    (B, 1, S, S_k); output (T_s, B, S, d).

    `kernel` says how forward computes, never what: "eager" (the default and the reference) the
    products and softmax below; "sdpa", inside a compiled graph only (`set_step_kernel`'s fused
    step), `torch.nn.functional.scaled_dot_product_attention` on strided views (T_s B, h, S, d_h)
    of the (T_s, B, S, d) inputs, `allowed` as its boolean attn_mask and 1 / sqrt(d_h) as its scale
    (the learnable gain folded into Q): the same arithmetic to fp32 rounding (the softmax sums in
    another order). Called eagerly (evaluation, rollouts, counting on the training model) an "sdpa"
    core computes the reference path, so those numbers stay the eager ones bit for bit.
    """

    def __init__(self, n_heads: int, learnable_scale: bool = False) -> None:
        super().__init__()
        self.n_heads = n_heads
        self.kernel: Literal["eager", "sdpa"] = "eager"
        # the variant attention_scale="learnable": logits g_h Q K^T / sqrt(d_h), g_h starting at 1
        self.gain = nn.Parameter(torch.ones(n_heads)) if learnable_scale else None

    def describe(self, cfg: ModelConfig) -> tuple[str, str]:
        """(op kind, what it computes): the host op an exporter writes for it (`strl.export.nir.writer`)."""
        mask = "causal" if cfg.attention == "causal" else "bidirectional"
        return "spiking_attention_core", ("A = softmax(Q K^T / sqrt(d_h) + mask) V per micro-step and head "
                                          f"(heads={cfg.n_heads}, d_h={cfg.d_model // cfg.n_heads}); mask: {mask} over "
                                          "valid tokens, padded keys never seen")

    def forward(self, q: Tensor, k: Tensor, v: Tensor, allowed: Tensor) -> Tensor:
        t, b, s, d = q.shape
        h = self.n_heads
        if self.kernel == "sdpa" and torch.compiler.is_compiling():
            # (T_s B, h, S, d_h) views, no copies; 4-D, which TorchInductor's attention lowering takes
            q, k, v = (x.reshape(t * b, x.shape[2], h, d // h).transpose(1, 2) for x in (q, k, v))
            if self.gain is not None:
                q = q * self.gain[:, None, None]
            mask = allowed.expand(t, b, 1, s, k.shape[2]).reshape(t * b, 1, s, k.shape[2])
            out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=1.0 / math.sqrt(d // h))
            return out.transpose(1, 2).reshape(t, b, s, d)
        q, k, v = (x.reshape(t, b, x.shape[2], h, d // h).transpose(2, 3) for x in (q, k, v))  # (T, B, h, S, d_h)
        root = math.sqrt(d // h)
        if root == 2 ** round(math.log2(root)):  # a power of two: q / root is exact, and S_k / d_h times less work
            scores = (q / root) @ k.transpose(-1, -2)  # (T, B, h, S, S_k), bit for bit q @ k^T / root
        else:
            scores = q @ k.transpose(-1, -2) / root
        if self.gain is not None:
            scores = scores * self.gain[:, None, None]
        scores = scores.masked_fill(~allowed, float("-inf"))
        out = torch.softmax(scores, dim=-1) @ v  # (T, B, h, S, d_h)
        return out.transpose(2, 3).reshape(t, b, s, d)


class ResidualAdd(nn.Module):
    """x + y, as a module so that energy hooks count residual additions."""

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        return x + y


class SpikingSelfAttention(nn.Module):
    """Spiking Q, K, V (eq. 5-6), softmax attention (eq. 7), then LIF(A W_O)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.q_proj, self.k_proj, self.v_proj = (nn.Linear(d, d, bias=cfg.qkv_bias) for _ in range(3))
        self.q_lif, self.k_lif, self.v_lif = make_lif(cfg), make_lif(cfg), make_lif(cfg)
        self.core = AttentionCore(cfg.n_heads, cfg.attention_scale == "learnable")
        self.o_proj = nn.Linear(d, d, bias=cfg.qkv_bias)
        self.o_lif = make_lif(cfg)

    def forward(self, x: Tensor, allowed: Tensor) -> Tensor:
        q = self.q_lif(self.q_proj(x))
        k = self.k_lif(self.k_proj(x))
        v = self.v_lif(self.v_proj(x))
        return self.o_lif(self.o_proj(self.core(q, k, v, allowed)))


class SpikingMLP(nn.Module):
    """Y = LIF(LIF(Z W_1 + b_1) W_2 + b_2)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.fc1 = nn.Linear(cfg.d_model, cfg.d_hidden)
        self.lif1 = make_lif(cfg)
        self.fc2 = nn.Linear(cfg.d_hidden, cfg.d_model)
        self.lif2 = make_lif(cfg)

    def forward(self, z: Tensor) -> Tensor:
        return self.lif2(self.fc2(self.lif1(self.fc1(z))))


class STRLBlock(nn.Module):
    """Z = LayerNorm(X + A') ; output Z + Y."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.attn = SpikingSelfAttention(cfg)
        self.res1 = ResidualAdd()
        self.norm = nn.LayerNorm(cfg.d_model)
        self.mlp = SpikingMLP(cfg)
        self.res2 = ResidualAdd()

    def forward(self, x: Tensor, allowed: Tensor) -> Tensor:
        z = self.norm(self.res1(x, self.attn(x, allowed)))
        return self.res2(z, self.mlp(z))


class STRL(nn.Module):
    """The spiking transformer policy; `forward` returns action logits (B, S, |A|)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        if cfg.kind != "strl":
            raise ConfigError(f"STRL needs a config of kind 'strl', got {cfg.kind!r}")
        self.cfg = cfg
        self.embed = TokenEmbedding(cfg)
        self.encode = make_lif(cfg)
        self.blocks = nn.ModuleList(STRLBlock(cfg) for _ in range(cfg.n_layers))
        self.head = nn.Linear(cfg.d_model, cfg.n_actions)

    def forward(self, states: Tensor, prev_actions: Tensor, rtg: Tensor, timesteps: Tensor, mask: Tensor) -> Tensor:
        """states (B, S, d_s) normalised; prev_actions, timesteps (B, S) long; rtg (B, S); mask (B, S) bool."""
        if states.shape[1] > self.cfg.max_len:
            raise ConfigError(f"sequence length {states.shape[1]} exceeds max_len {self.cfg.max_len}")
        e = self.embed(states, prev_actions, rtg, timesteps)  # (B, S, d)
        x = self.encode(e.unsqueeze(0).expand(self.cfg.t_steps, *e.shape))  # (T_s, B, S, d) spikes
        allowed = attention_mask(mask, self.cfg.attention == "causal")
        for block in self.blocks:
            x = block(x, allowed)
        return self.head(x.mean(0))  # (B, S, |A|)


STEP_KERNELS: tuple[str, ...] = ("eager", "fused")


def set_step_kernel(model: nn.Module, kernel: str) -> nn.Module:
    """The module a training step calls for model under the named kernel (TrainConfig.step_kernel).

    "eager": model itself (the reference). "fused": `torch.compile(model)`, sharing model's
    parameters (checkpoints and evaluation keep using model, uncompiled), with every attention core
    through scaled_dot_product_attention ("sdpa" above) and every LIF on its eager loop, which the
    graph takes in (the compiled LIF kernel's own autograd node would split it): TorchInductor
    fuses the LIF micro-steps, masks, residual sums and LayerNorms around the products, forward and
    backward (AOTAutograd). Equal to the eager step to fp32 rounding (tests/test_fused.py); needs a
    C++ compiler; the first step compiles (tens of seconds), a new batch shape once more."""
    if kernel not in STEP_KERNELS:
        raise ConfigError(f"unknown step kernel {kernel!r}; choose one of {', '.join(STEP_KERNELS)}")
    if kernel == "eager":
        return model
    set_lif_kernel(model, "eager")
    for mod in model.modules():
        if isinstance(mod, AttentionCore):
            mod.kernel = "sdpa"
    return torch.compile(model)


# ------------------------------------------------------------------------ the family description


def embed_layers(cfg: ModelConfig) -> list[Layer]:
    """The token embedding: table lookups and real projections summed on the host (section 4.1)."""
    subs = ["state", "rtg", "timestep"] + (["prev_action"] if cfg.prev_action_input else [])
    return [Layer("embed", "sum", tuple(f"embed.{s}" for s in subs), unit="embed")] + [
        Layer(f"embed.{s}", "embedding", unit="embed") for s in subs]


def layers(cfg: ModelConfig, neuron: bool = True) -> tuple[Layer, ...]:
    """STRL's layer graph in the order of `forward` (strl.graph). Block 0 reads the encoding
    LIF's spikes; later blocks read Z + Y, which is real (Z is), so their q/k/v_proj are graded;
    o_proj reads softmax(Q K^T) V and fc1 the LayerNorm output: graded too; the residual sum res1
    is the LayerNorm's input (host), res2 sums Z and spikes (graded); the head reads the host's mean.
    `neuron=False` gives the ANN twin's graph: the same layers, each LIF a ReLU, all host work."""
    out = embed_layers(cfg) + [Layer("encode", "lif", ("embed",), "real", CHIP)]
    x = "encode"
    for i in range(cfg.n_layers):
        p, fed = f"blocks.{i}", ("spikes", CHIP) if i == 0 else ("real", GRADED)
        for w in ("q", "k", "v"):
            out += [Layer(f"{p}.attn.{w}_proj", "linear", (x,), *fed),
                    Layer(f"{p}.attn.{w}_lif", "lif", (f"{p}.attn.{w}_proj",), "real", CHIP)]
        out += [
            Layer(f"{p}.attn.core", "attention", tuple(f"{p}.attn.{w}_lif" for w in "qkv"), "spikes",
                  unit=f"{p}.attn.core"),
            Layer(f"{p}.attn.o_proj", "linear", (f"{p}.attn.core",), "real", GRADED),
            Layer(f"{p}.attn.o_lif", "lif", (f"{p}.attn.o_proj",), "real", CHIP),
            Layer(f"{p}.res1", "sum", (x, f"{p}.attn.o_lif"), unit=f"{p}.norm"),
            Layer(f"{p}.norm", "layernorm", (f"{p}.res1",), unit=f"{p}.norm"),
            Layer(f"{p}.mlp.fc1", "linear", (f"{p}.norm",), "real", GRADED),
            Layer(f"{p}.mlp.lif1", "lif", (f"{p}.mlp.fc1",), "real", CHIP),
            Layer(f"{p}.mlp.fc2", "linear", (f"{p}.mlp.lif1",), "spikes", CHIP),
            Layer(f"{p}.mlp.lif2", "lif", (f"{p}.mlp.fc2",), "real", CHIP),
            Layer(f"{p}.res2", "sum", (f"{p}.norm", f"{p}.mlp.lif2"), "real", GRADED),
        ]
        x = f"{p}.res2"
    out += [Layer(ROOT, "mean", (x,), unit="head.mean"), Layer("head", "linear", (ROOT,), "real", GRADED)]
    if neuron:
        return tuple(out)
    return tuple(Layer(la.name, "neuron" if la.op == "lif" else la.op, la.inputs, "real", HOST, la.unit
                       if la.place == HOST else None)
                 for la in out)


FAMILY = Family(
    name="strl", label="STRL", matches=lambda cfg: cfg.kind == "strl" and cfg.neuron == "lif"
    and cfg.variant == "paper",
    build=STRL, layers=layers,
    mac_inputs="embeddings, post-LayerNorm Z, softmax(QK^T)V, block inputs Z + Y")
ANN_TWIN = Family(
    name="ann", label="ANN twin (STRL, ReLU, one pass)",
    matches=lambda cfg: cfg.kind == "strl" and cfg.neuron == "relu" and cfg.variant == "paper",
    build=STRL, layers=lambda cfg: layers(cfg, neuron=False), spiking=False,
    model="ann", config={"neuron": "relu", "t_steps": 1})
