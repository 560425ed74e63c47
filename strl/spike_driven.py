"""The spike-driven STRL (issue 15, `ModelConfig.variant="spike-driven"`): every Linear after the
token embedding sees only spikes. A variant beside the paper's model, which stays the default.

Following the Spike-driven Transformer (Yao et al., NeurIPS 2023, section 3: a spiking neuron
before every synaptic layer, membrane shortcuts, folded normalisation) with Spikformer's spiking
self-attention (Zhou et al., ICLR 2023, eq. 8-9: no softmax, a fixed scale), made causal:

    token    e_t as the paper's (section 4.1); U_0 = repeat(e, T_s)       (the real-valued first layer)
    block    S = LIF(U)
             Q, K, V = LIF(BN(S W_Q)), LIF(BN(S W_K)), LIF(BN(S W_V))
             A = LIF_attn(((Q K^T) * M) V)     M: the causal (or full) mask; Spikformer's scale
                                                s = 0.125 is folded into LIF_attn's threshold theta / s
             U <- U + BN(A W_O)                the membrane shortcut: the stream feeds neurons, never a weight
             U <- U + BN(LIF(BN(LIF(U) W_1)) W_2)
    head     logits = mean_t (LIF(U_L)_t W_out + b_out)   (the head reads spikes, once per micro-step)

Why this attention: Q K^T of spikes counts coincidences (integers), and (Q K^T * M) V sums those
counts over the keys a query sees: accumulates only, with the causal mask applied as in the
paper's model, so the causality tests hold unchanged. SDSA (Yao 2023) sums K * V over all tokens
without a mask; its causal cumulative form would need a running sum per position, which the
fixed-point path cannot bound. BN is `MaskedBatchNorm` (statistics over valid tokens only, so
padding never moves them); at inference `LinearBN` folds it into the Linear's weight and bias, so
a deployed layer is one Linear on spikes. In training the statistics pool the batch's tokens,
future ones included (as BatchNorm does in the Spike-driven Transformer); at inference they are
the running ones and the model is exactly causal (tested as the paper's model is). The STRL-only
variants (`prev_action_input`) apply; the learnable attention gain does not (there is no softmax to sharpen).

Its ANN twin (`ANN_TWIN`, `neuron="relu"`, `strl-train --model ann --variant spike-driven`): the
same modules and parameters with every LIF a ReLU (`strl.model.ReLUNeuron`), one pass
(t_steps = 1), the same folded BatchNorm: this architecture's energy baseline, as
`strl.model.ANN_TWIN` is the paper STRL's. LIF_attn's threshold theta / s has no ReLU analogue,
and the scale itself is no op there: ReLU(s A) W_O = s (ReLU(A) W_O) for s > 0, and o_proj's
BatchNorm divides a positive input scale out (in training exactly but for its eps: BN(s x) with
eps is BN(x) with eps / s^2; at inference once its running statistics have converged to the batch
statistics they estimate). So the twin computes ReLU(A): no multiply, nothing to count (tested).

Constant-time decoding (`SpikeDrivenDecoder`, used by `strl.decode.decoder_for`): with no softmax,
row i of (Q K^T * M) V under the causal mask is q_i (sum_{j <= i} k_j^T v_j) per head and micro-step,
so each block keeps one running (d_h x d_h) sum per head and micro-step, and a decision costs the
same at step 200 as at step 2 (within max_len). Every other layer acts on one token (LIFs over its
micro-steps, LinearBN folded at inference). On spikes the sums are integer counts, exact in fp32 up
to 2^24, so the logits equal the full recompute's bit for bit whatever the BLAS does (tested).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from strl.batchnorm import LinearBN, MaskedBatchNorm
from strl.config import ModelConfig
from strl.errors import ConfigError
from strl.graph import CHIP, HOST, ROOT, Family, Layer
from strl.lif import LIF
from strl.model import ReLUNeuron, ResidualAdd, TokenEmbedding, attention_mask, embed_layers

__all__ = ["SpikeDrivenSTRL", "SpikeAttentionCore", "SpikeDrivenDecoder", "LinearBN", "MaskedBatchNorm", "SSA_SCALE",
           "layers", "FAMILY", "ANN_TWIN"]

SSA_SCALE = 0.125  # Spikformer (Zhou et al., ICLR 2023), spiking self-attention's fixed scale s


class SpikeAttentionCore(nn.Module):
    """(Q K^T * M) V per head and micro-step on spikes: coincidence counts, summed over the keys
    each query sees (M: `allowed`, (B, 1, S, S_k)); no softmax. Output (T_s, B, S, d), integers
    (real values in the ANN twin, whose Q, K, V are ReLU outputs)."""

    def __init__(self, n_heads: int) -> None:
        super().__init__()
        self.n_heads = n_heads

    def describe(self, cfg: ModelConfig) -> tuple[str, str]:
        """(op kind, what it computes): the host op an exporter writes for it (`strl.export.nir.writer`)."""
        mask = "causal" if cfg.attention == "causal" else "bidirectional"
        d_h = cfg.d_model // cfg.n_heads
        return "spike_attention_core", (f"A = (Q K^T * M) V per micro-step and head (heads={cfg.n_heads}, d_h={d_h}) "
                                        f"on spikes: integer coincidence counts, no softmax; M: {mask} over valid "
                                        f"tokens, padded keys never seen; the scale s={SSA_SCALE} is in the "
                                        "next LIF's threshold")

    def forward(self, q: Tensor, k: Tensor, v: Tensor, allowed: Tensor) -> Tensor:
        t, b, s, d = q.shape
        h = self.n_heads
        q, k, v = (x.reshape(t, b, x.shape[2], h, d // h).transpose(2, 3) for x in (q, k, v))  # (T, B, h, S, d_h)
        scores = (q @ k.transpose(-1, -2)).masked_fill(~allowed, 0.0)
        return (scores @ v).transpose(2, 3).reshape(t, b, s, d)


def _lif(cfg: ModelConfig, theta: float | None = None) -> LIF | ReLUNeuron:
    """A LIF with threshold `theta` (default cfg.theta), or the ANN twin's ReLU (`neuron="relu"`;
    it has no threshold, so `theta` does not apply: see the module docstring for LIF_attn's)."""
    if cfg.neuron == "relu":
        return ReLUNeuron()
    return LIF(cfg.alpha, cfg.theta if theta is None else theta, cfg.surrogate, cfg.surrogate_slope,
               learn=cfg.lif_learn)


class SpikeDrivenBlock(nn.Module):
    """One block on the membrane stream U (T_s, B, S, d): attention, then MLP, each added to U."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.in_lif = _lif(cfg)
        self.q_proj, self.k_proj, self.v_proj = LinearBN(d, d), LinearBN(d, d), LinearBN(d, d)
        self.q_lif, self.k_lif, self.v_lif = _lif(cfg), _lif(cfg), _lif(cfg)
        self.core = SpikeAttentionCore(cfg.n_heads)
        self.attn_lif = _lif(cfg, cfg.theta / SSA_SCALE)  # LIF(s A) with theta is LIF(A) with theta / s; twin: ReLU(A)
        self.o_proj = LinearBN(d, d)
        self.res1 = ResidualAdd()
        self.mlp_lif = _lif(cfg)
        self.fc1 = LinearBN(d, cfg.d_hidden)
        self.lif1 = _lif(cfg)
        self.fc2 = LinearBN(cfg.d_hidden, d)
        self.res2 = ResidualAdd()

    def forward(self, u: Tensor, allowed: Tensor, mask: Tensor) -> Tensor:
        s = self.in_lif(u)
        q = self.q_lif(self.q_proj(s, mask))
        k = self.k_lif(self.k_proj(s, mask))
        v = self.v_lif(self.v_proj(s, mask))
        u = self.res1(u, self.o_proj(self.attn_lif(self.core(q, k, v, allowed)), mask))
        h = self.lif1(self.fc1(self.mlp_lif(u), mask))
        return self.res2(u, self.fc2(h, mask))


class SpikeDrivenSTRL(nn.Module):
    """The spike-driven STRL policy (its ANN twin with `neuron="relu"`); `forward` returns action
    logits (B, S, |A|), like STRL's."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        if cfg.kind != "strl" or cfg.variant != "spike-driven":
            raise ConfigError("SpikeDrivenSTRL needs an STRL config with variant 'spike-driven'")
        self.cfg = cfg
        self.embed = TokenEmbedding(cfg)
        self.blocks = nn.ModuleList(SpikeDrivenBlock(cfg) for _ in range(cfg.n_layers))
        self.out_lif = _lif(cfg)
        self.head = nn.Linear(cfg.d_model, cfg.n_actions)

    def forward(self, states: Tensor, prev_actions: Tensor, rtg: Tensor, timesteps: Tensor, mask: Tensor) -> Tensor:
        if states.shape[1] > self.cfg.max_len:
            raise ConfigError(f"sequence length {states.shape[1]} exceeds max_len {self.cfg.max_len}")
        e = self.embed(states, prev_actions, rtg, timesteps)  # (B, S, d)
        u = e.unsqueeze(0).expand(self.cfg.t_steps, *e.shape)  # U_0: the membrane stream
        allowed = attention_mask(mask, self.cfg.attention == "causal")
        for block in self.blocks:
            u = block(u, allowed, mask)
        return self.head(self.out_lif(u)).mean(0)  # the head reads spikes per micro-step


class SpikeDrivenDecoder:
    """Step-by-step causal spike-driven STRL over `episodes` histories, in constant time per step:
    per block, the running sum of k_j^T v_j over the tokens seen, per micro-step and head (fp32:
    integer counts on spikes, exact). Every episode must be stepped once per position, in order
    (as `strl.decode.WindowPolicy` does while the history fits max_len)."""

    def __init__(self, model: SpikeDrivenSTRL, episodes: int) -> None:
        cfg = model.cfg
        if cfg.attention != "causal" or model.training:
            raise ConfigError("the spike-driven decoder needs a causal model in eval mode (BN's running statistics)")
        self.model, self.heads = model, cfg.n_heads
        p = next(model.parameters())
        self.device = p.device
        d_h = cfg.d_model // cfg.n_heads
        shape = (cfg.t_steps, episodes, cfg.n_heads, d_h, d_h)  # S = sum_j k_j^T v_j per micro-step, episode, head
        self.sums = [torch.zeros(shape, device=self.device) for _ in model.blocks]
        self.seen = torch.zeros(episodes, dtype=torch.long, device=self.device)  # tokens summed per episode
        with torch.no_grad():  # each LinearBN's folded (weight, bias), once: `LinearBN.forward` folds them every call
            self.folded = [{name: getattr(block, name).folded() for name in ("q_proj", "k_proj", "v_proj", "o_proj",
                                                                             "fc1", "fc2")} for block in model.blocks]

    def step(self, pos: int, rows: Tensor, states: Tensor, prev_actions: Tensor, rtg: Tensor,
             timesteps: Tensor) -> Tensor:
        """Logits (n, |A|) of the token at window position `pos` for episodes `rows` (inputs (n, 1, ...),
        on the model's device); mirrors `SpikeDrivenSTRL.forward` on that one token."""
        if bool((self.seen[rows] != pos).any()):
            raise ConfigError(f"the spike-driven decoder steps each episode once per position in order (pos {pos})")
        m = self.model
        e = m.embed(states, prev_actions, rtg, timesteps, offset=pos)  # (n, 1, d)
        u = e.unsqueeze(0).expand(m.cfg.t_steps, *e.shape)  # (T_s, n, 1, d)
        for block, acc, w in zip(m.blocks, self.sums, self.folded):  # mirrors SpikeDrivenBlock.forward at inference
            sp = block.in_lif(u)
            q, k, v = (lif(F.linear(sp, *w[name])) for lif, name in ((block.q_lif, "q_proj"), (block.k_lif, "k_proj"),
                                                                     (block.v_lif, "v_proj")))
            a = self._attend(q, k, v, acc, rows)
            u = block.res1(u, F.linear(block.attn_lif(a), *w["o_proj"]))
            h = block.lif1(F.linear(block.mlp_lif(u), *w["fc1"]))
            u = block.res2(u, F.linear(h, *w["fc2"]))
        self.seen[rows] += 1
        return m.head(m.out_lif(u)).mean(0)[:, 0]

    def _attend(self, q: Tensor, k: Tensor, v: Tensor, acc: Tensor, rows: Tensor) -> Tensor:
        """q_t (S + k_t^T v_t) per micro-step and head, S updated in place; the dtype the recompute's
        (Q K^T * M) V has (bf16 under bf16 autocast: the same exact integers, rounded once)."""
        t, n, _, d = q.shape
        out_dtype = torch.get_autocast_dtype(q.device.type) if torch.is_autocast_enabled(q.device.type) else q.dtype
        q, k, v = (x.float().reshape(t, n, self.heads, d // self.heads) for x in (q, k, v))  # (T_s, n, h, d_h)
        with torch.autocast(q.device.type, enabled=False):
            s = acc[:, rows] + k.unsqueeze(-1) * v.unsqueeze(-2)  # (T_s, n, h, d_h, d_h): + k_t^T v_t
            acc[:, rows] = s
            out = (q.unsqueeze(-2) @ s).squeeze(-2)  # (T_s, n, h, d_h)
        return out.reshape(t, n, 1, d).to(out_dtype)


# ------------------------------------------------------------------------ the family description


def layers(cfg: ModelConfig, neuron: bool = True) -> tuple[Layer, ...]:
    """The spike-driven STRL's layer graph in the order of `forward` (strl.graph): every block
    layer on the chip (each Linear reads spikes; the membrane-shortcut sums res1/res2 are synaptic
    input to the next neuron) but the spike-only attention core, which multiplies two
    activations; the head reads out_lif's spikes, and the mean over micro-steps follows it.
    `neuron=False` gives the ANN twin's graph (as `strl.model.layers`): the same layers, each LIF
    a ReLU ("neuron"), every input real, all host work."""
    out = embed_layers(cfg)  # the paper's token embedding (strl.model.TokenEmbedding), on the host
    u = "embed"  # the membrane stream U
    for i in range(cfg.n_layers):
        p = f"blocks.{i}"
        out.append(Layer(f"{p}.in_lif", "lif", (u,), "real", CHIP))
        for w in ("q", "k", "v"):
            out += [Layer(f"{p}.{w}_proj", "linear", (f"{p}.in_lif",), "spikes", CHIP),
                    Layer(f"{p}.{w}_lif", "lif", (f"{p}.{w}_proj",), "real", CHIP)]
        out += [
            Layer(f"{p}.core", "attention", tuple(f"{p}.{w}_lif" for w in "qkv"), "spikes", unit=f"{p}.core"),
            Layer(f"{p}.attn_lif", "lif", (f"{p}.core",), "real", CHIP),
            Layer(f"{p}.o_proj", "linear", (f"{p}.attn_lif",), "spikes", CHIP),
            Layer(f"{p}.res1", "sum", (u, f"{p}.o_proj"), "real", CHIP),
            Layer(f"{p}.mlp_lif", "lif", (f"{p}.res1",), "real", CHIP),
            Layer(f"{p}.fc1", "linear", (f"{p}.mlp_lif",), "spikes", CHIP),
            Layer(f"{p}.lif1", "lif", (f"{p}.fc1",), "real", CHIP),
            Layer(f"{p}.fc2", "linear", (f"{p}.lif1",), "spikes", CHIP),
            Layer(f"{p}.res2", "sum", (f"{p}.res1", f"{p}.fc2"), "real", CHIP),
        ]
        u = f"{p}.res2"
    out += [Layer("out_lif", "lif", (u,), "real", CHIP), Layer("head", "linear", ("out_lif",), "spikes", CHIP),
            Layer(ROOT, "mean", ("head",), unit="head.mean")]
    if neuron:
        return tuple(out)
    return tuple(Layer(la.name, "neuron" if la.op == "lif" else la.op, la.inputs, "real", HOST,
                       la.unit if la.place == HOST else None) for la in out)


def _refuse(cfg: ModelConfig) -> str | None:
    if cfg.attention_scale != "fixed":
        return "it takes the fixed attention scale (no softmax to sharpen)"
    return None


# at inference LinearBN is one Linear (BN folded in); the attention is (Q K^T * M) V, no softmax, no scale
# (the counter decides binary or real per token: the twin's real Q, K, V are MACs); the twin's ReLUs are
# counted by energy.hooks.COUNTERS (strl.model.ReLUNeuron)
_COUNTED = {LinearBN: "linear", SpikeAttentionCore: "attention-spikes", SpikeDrivenSTRL: "mean-of-logits",
            SpikeDrivenBlock: "container"}

FAMILY = Family(
    name="spike-driven", label="spike-driven STRL",
    matches=lambda cfg: cfg.kind == "strl" and cfg.neuron == "lif" and cfg.variant == "spike-driven",
    build=SpikeDrivenSTRL, layers=layers, mac_inputs="the token embedding's projections",
    data_parallel="its BatchNorm statistics would be per rank", variant="spike-driven",
    config={"variant": "spike-driven", "attention_scale": "fixed"}, refuse=_refuse, counted=_COUNTED)
ANN_TWIN = Family(
    name="ann-sd", label="ANN twin (spike-driven STRL, ReLU, one pass)",
    matches=lambda cfg: cfg.kind == "strl" and cfg.neuron == "relu" and cfg.variant == "spike-driven",
    build=SpikeDrivenSTRL, layers=lambda cfg: layers(cfg, neuron=False), spiking=False,
    data_parallel="its BatchNorm statistics would be per rank", model="ann", variant="spike-driven",
    config={"variant": "spike-driven", "neuron": "relu", "t_steps": 1, "attention_scale": "fixed"},
    refuse=_refuse, counted=_COUNTED)
