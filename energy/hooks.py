"""Exact operation counting with forward hooks: `with count_ops(model) as counts: model(...)`.

Every count comes from the tensors of the call (docs/energy.md), never from a rate times a
dense size. Per call and per micro-step:
    Linear        per token: a binary input token (every entry 0 or 1, x*x == x): AC = nnz(x_t) * d_out;
                  any other token: MAC = d_in * d_out, and MAC_nnz = nnz(x_t) * d_out
                  bias (if any): one add per output element
    attention     Q K^T, per allowed (causal, unpadded) query-key pair: the coincident (1, 1) channels
                  (AC) when q_i and k_j are both binary tokens, else MAC = d; softmax(.) V per key j:
                  AC = nnz(v_j) * (valid queries that see key j) for a binary v_j, else MAC = d per
                  such query; scale and softmax: one nonlinear op per allowed score, per head
Binary or real is decided per token (issue 14), so a count never depends on which trajectories
share a batch (a length-1 trajectory makes its own softmax(.) V output binary, and only its own).
    LIF           neurons * T_s updates (active = non-zero input current), spikes (= hard resets)
    LayerNorm     one nonlinear op per element;  GELU and the ANN twin's ReLU likewise (an activation,
                  as the dense-ANN equivalent of a LIF counts it)
    residual add  numel adds; the token embedding's 5-term sum 4 adds per element
    Embedding     a lookup, counted as onehot @ W: AC = d_out per index
Only valid tokens count: the model's `mask` argument (B, S) is captured by a pre-hook on the
root module on every call (or set with `counts.set_mask`); a sequence of k * S tokens (the
Decision Transformer's interleaved G, s, a) uses the mask repeated k times per step. A leading
dimension beyond (B, S) is the micro-step dimension.
Each record also carries its ANN equivalent (`ann`): the same op in one pass with every synaptic
op a MAC (a LIF becomes one activation per neuron). A module type with no counter in
`COUNTERS` is listed in `counts.uncounted`, never counted as zero. Hooks keep no tensors; they
are removed in `finally`, also after an error.
"""

from __future__ import annotations

import inspect
import weakref
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

from strl.dt import CausalSelfAttention, DecisionTransformer, GPT2Block
from strl.families import FAMILIES
from strl.lif import LIF
from strl.model import (
    STRL,
    AttentionCore,
    ReLUNeuron,
    ResidualAdd,
    SpikingMLP,
    SpikingSelfAttention,
    STRLBlock,
    TokenEmbedding,
    attention_mask,
)
from strl.quant import QuantLinear, QuantLinearBN

__all__ = ["LayerCounts", "OpCounts", "TensorStats", "CountingError", "count_ops", "COUNTERS", "ROOT_NAME",
           "NONLINEAR_OPS", "ANN_FIELDS"]

ROOT_NAME = "model"  # the dotted path reported for the root module's own ops
NONLINEAR_OPS = ("softmax", "scale", "layernorm", "gelu", "relu", "mean", "dropout")
STEP_FIELDS = ("ac", "mac", "spikes", "neuron_updates")
# the op as an ANN runs it, one pass: dense MACs, and `mac_nz` those with no exact-zero operand (what a
# zero-skipping ANN accelerator runs: no MAC and no weight row for a zero input); both counted from
# the tensors of a one-pass model (a spiking model's micro-steps give no ANN zeros: its mac_nz is dense)
ANN_FIELDS = ("mac", "mac_attention", "mac_nz", "mac_nz_attention", "add", "nonlinear", "act_values")


class CountingError(RuntimeError):
    """A tensor whose token dimensions do not match the current mask, or NaN activations."""


@dataclass
class LayerCounts:
    """Exact counts of one module (dotted path), summed over calls. `neurons` is per pass."""

    name: str
    kind: str
    calls: int = 0
    neurons: int = 0
    neuron_updates: int = 0
    neuron_updates_active: int = 0
    spikes: int = 0
    resets: int = 0
    inputs: int = 0  # valid input elements seen by a synaptic layer (all passes)
    inputs_nnz: int = 0
    dense: int = 0  # synaptic ops if every input were non-zero
    ac: int = 0
    mac: int = 0
    mac_nnz: int = 0
    # weights a token needs once, reused over its T_s micro-steps (the per-token dataflow,
    # energy.dataflow): the rows of inputs non-zero in any micro-step x d_out for a token binary on
    # every step (AC work), d_in x d_out for any other token (MAC work)
    weight_reads_token_ac: int = 0
    weight_reads_token_mac: int = 0
    # activation traffic (energy.dataflow): inputs a synaptic layer or the attention core reads,
    # per valid token and micro-step, as real values (one word each) or spike bits (a bitmap)
    act_values: int = 0
    act_bits: int = 0
    adds: int = 0
    nonlinear: dict[str, int] = field(default_factory=dict)
    ann: dict[str, int] = field(default_factory=lambda: dict.fromkeys(ANN_FIELDS, 0))
    per_step: dict[str, list[int]] = field(default_factory=dict)

    def step(self, name: str, values: list[int]) -> None:
        """Add per-micro-step values of a STEP_FIELDS quantity (and its total)."""
        setattr(self, name, getattr(self, name) + sum(values))
        cur = self.per_step.get(name)
        if cur is None or len(cur) != len(values):
            if cur is not None and len(cur) not in (0, len(values)):
                raise CountingError(f"{self.name}: calls with {len(cur)} and {len(values)} micro-steps")
            self.per_step[name] = list(values)
        else:
            self.per_step[name] = [a + b for a, b in zip(cur, values)]

    def add_nonlinear(self, op: str, n: int) -> None:
        self.nonlinear[op] = self.nonlinear.get(op, 0) + n

    @property
    def nonlinear_total(self) -> int:
        return sum(self.nonlinear.values())

    @property
    def firing_rate(self) -> float | None:
        return self.spikes / self.neuron_updates if self.neuron_updates else None

    def to_dict(self) -> dict[str, Any]:
        rate = self.firing_rate
        return {
            "name": self.name, "kind": self.kind, "calls": self.calls, "neurons": self.neurons,
            "spikes": self.spikes, "firing_rate": rate, "sparsity": None if rate is None else 1.0 - rate,
            "neuron_updates": self.neuron_updates, "neuron_updates_active": self.neuron_updates_active,
            "resets": self.resets, "inputs": self.inputs, "inputs_nnz": self.inputs_nnz,
            "input_sparsity": 1.0 - self.inputs_nnz / self.inputs if self.inputs else None,
            "dense": self.dense, "ac": self.ac, "mac": self.mac, "mac_nnz": self.mac_nnz, "adds": self.adds,
            "weight_reads_token_ac": self.weight_reads_token_ac, "weight_reads_token_mac": self.weight_reads_token_mac,
            "act_values": self.act_values, "act_bits": self.act_bits,
            "nonlinear": self.nonlinear_total, "nonlinear_by_op": dict(self.nonlinear), "ann": dict(self.ann),
            "per_step": {k: list(v) for k, v in self.per_step.items()},
        }


@dataclass
class OpCounts:
    """What `count_ops` yields: layers in first-call order, uncounted modules, valid tokens."""

    layers: dict[str, LayerCounts] = field(default_factory=dict)
    uncounted: dict[str, dict[str, Any]] = field(default_factory=dict)
    tokens: int = 0  # valid (unpadded) decisions seen by the root module
    trajectories: int = 0  # sequences with at least one valid token
    forward_calls: int = 0
    time_first: bool = False  # without a mask: is dim 0 of every tensor the micro-step?
    _mask: Tensor | None = None
    _mask_cache: dict[int, tuple[Tensor, int]] = field(default_factory=dict)
    _stats: dict[int, tuple[weakref.ref, "TensorStats", int]] = field(default_factory=dict)
    _patterns: dict[tuple[int, int], tuple[weakref.ref, str | None]] = field(default_factory=dict)

    @property
    def mask(self) -> Tensor | None:
        """The (B, S) validity mask of the current call (None: every token is valid)."""
        return self._mask

    def set_mask(self, mask: Tensor | None) -> None:
        self._mask = None if mask is None else mask.detach().to(torch.bool)
        self._mask_cache = {}
        self._stats = {}
        self._patterns = {}

    def mask_pattern(self, allowed: Tensor, mask: Tensor) -> str | None:
        """"causal" or "full" when `allowed` is that attention mask of the token mask `mask`, else None."""
        key = (id(allowed), id(mask))
        hit = self._patterns.get(key)
        if hit is not None and hit[0]() is allowed:
            return hit[1]
        pattern = None
        if allowed.dim() == 4:
            for name, causal in (("full", False), ("causal", True)):
                ref = attention_mask(mask, causal)
                if allowed.shape == ref.shape and torch.equal(allowed, ref):
                    pattern = name
                    break
        patterns = self._patterns
        self._patterns[key] = (weakref.ref(allowed, lambda _, k=key, d=patterns: d.pop(k, None)), pattern)
        return pattern

    def stats(self, x: Tensor) -> "TensorStats":
        """Valid-token statistics of an activation (..., d), computed once per tensor and call.

        The entry is dropped when the tensor is freed (a weak reference) and at the next mask, so
        nothing outlives the forward call. Binary means every valid entry is 0 or 1, tested
        exactly as x * x == x (in floating point too: x^2 rounds to x only for 0 and 1).
        """
        key = id(x)
        hit = self._stats.get(key)
        if hit is not None and hit[0]() is x and hit[2] == x._version:  # same tensor, not modified in place
            return hit[1]
        m, time, n_tok = self.valid(x.shape[:-1])
        if x.dtype == torch.bool:
            x = x.to(torch.float32)
        if _all_binary(x):
            bin_tok, nnz_tok = None, x.sum(-1)  # every token binary; nnz of a 0/1 token is its sum (exact below 2^24)
        else:
            nnz_tok = x.sign().abs_().sum(-1)  # |sign(x)| is 1 on every non-zero entry (NaN: refused by per_step)
            bin_tok = (x * x == x).all(-1)  # per token: all entries 0 or 1
        nnz = self.per_step(nnz_tok, m, time)
        if bin_tok is None:
            nnz_bin, real = nnz, [0] * len(nnz)
        else:
            nnz_bin = self.per_step(nnz_tok * bin_tok, m, time)
            real = self.per_step((~bin_tok).to(torch.float32), m, time)
        st = TensorStats(m, time, n_tok, x.shape[0] if time else 1, x.shape[-1], nnz_tok, nnz, not any(real),
                         bin_tok, nnz_bin, real)
        stats = self._stats
        self._stats[key] = (weakref.ref(x, lambda _, k=key, d=stats: d.pop(k, None)), st, x._version)
        return st

    def layer(self, name: str, kind: str) -> LayerCounts:
        rec = self.layers.get(name)
        if rec is None:
            rec = self.layers[name] = LayerCounts(name, kind)
        return rec

    # --- token validity -------------------------------------------------------------------
    def valid(self, token_shape: torch.Size) -> tuple[Tensor | None, bool, int]:
        """(mask broadcastable to token_shape or None, whether dim 0 is the micro-step, valid tokens per step)."""
        m = self._mask
        if m is None:
            time = self.time_first and len(token_shape) >= 2
            per_step = 1
            for n in token_shape[1:] if time else token_shape:
                per_step *= int(n)
            return None, time, per_step
        b, s = m.shape
        if len(token_shape) in (2, 3) and token_shape[-2] == b and token_shape[-1] % s == 0 and token_shape[-1] > 0:
            k = token_shape[-1] // s
            if k not in self._mask_cache:
                mk = m if k == 1 else m.repeat_interleave(k, dim=1)
                self._mask_cache[k] = (mk, int(mk.sum()))
            mk, n = self._mask_cache[k]
            return mk, len(token_shape) == 3, n
        raise CountingError(f"token dimensions {tuple(token_shape)} do not match the mask {tuple(m.shape)}")

    def per_step(self, per_token: Tensor, mask: Tensor | None, time: bool) -> list[int]:
        """Sum a per-token quantity over valid tokens, one value per micro-step."""
        if per_token.is_floating_point():
            per_token = per_token.to(torch.float64)  # exact integer sums
        if mask is not None:
            per_token = per_token * mask
        sums = per_token.reshape(per_token.shape[0], -1).sum(1).tolist() if time else [float(per_token.sum())]
        if any(v != v for v in sums):
            raise CountingError("non-finite (NaN) activations: counts would be meaningless")
        return [int(v) for v in sums]

    def any_valid(self, per_token: Tensor, mask: Tensor | None) -> bool:
        if mask is not None:
            per_token = per_token & mask
        return bool(per_token.any())

    def totals(self) -> dict[str, Any]:
        """Sums over layers of every count, plus firing rate and activation sparsity of the LIF layers."""
        keys = ("neurons", "neuron_updates", "neuron_updates_active", "spikes", "resets", "dense", "ac",
                "mac", "mac_nnz", "adds",
                "weight_reads_token_ac", "weight_reads_token_mac", "act_values", "act_bits")
        out: dict[str, Any] = {k: sum(getattr(r, k) for r in self.layers.values()) for k in keys}
        by_op: dict[str, int] = {}
        ann = dict.fromkeys(ANN_FIELDS, 0)
        for r in self.layers.values():
            for op, n in r.nonlinear.items():
                by_op[op] = by_op.get(op, 0) + n
            for k in ann:
                ann[k] += r.ann.get(k, 0)
        out["ac_attention"] = sum(r.ac for r in self.layers.values() if r.kind == "attention")
        out["mac_attention"] = sum(r.mac for r in self.layers.values() if r.kind == "attention")
        out["nonlinear"] = sum(by_op.values())
        out["nonlinear_by_op"] = by_op
        out["firing_rate"] = out["spikes"] / out["neuron_updates"] if out["neuron_updates"] else None
        out["activation_sparsity"] = None if out["firing_rate"] is None else 1.0 - out["firing_rate"]
        out["ann"] = ann
        return out


def _all_binary(x: Tensor) -> bool:
    """Whether every entry of x is 0 or 1: x - x * x is exactly 0 there and non-zero on any other
    value (in floats too: x^2 rounds to x only for 0 and 1; a NaN stays NaN), so the largest
    |x - x * x| is 0. One fused pass (addcmul) and one reduction, against the product, the
    comparison and the equality test of x * x == x (about 2.6x faster on a spike tensor)."""
    return x.numel() == 0 or bool(torch.addcmul(x, x, x, value=-1.0).abs_().amax() == 0)


@dataclass(frozen=True)
class TensorStats:
    """What the counters need of one activation tensor: validity, micro-steps, nnz, binary or not."""

    mask: Tensor | None  # broadcastable to the token dims, None: all valid
    time: bool  # dim 0 is the micro-step
    n_tok: int  # valid tokens per micro-step
    steps: int
    width: int  # the last dimension
    nnz_tok: Tensor  # non-zeros per token (token dims), for products with other per-token counts
    nnz: list[int]  # non-zeros over valid tokens, per micro-step
    binary: bool  # every valid token binary
    bin_tok: Tensor | None  # per token (token dims): all entries 0 or 1; None: every token is
    nnz_bin: list[int]  # non-zeros over valid binary tokens, per micro-step
    real: list[int]  # valid tokens that are not binary, per micro-step

    def binary_tokens(self) -> Tensor:
        """The per-token binary flag as 0.0 / 1.0 (token dims)."""
        if self.bin_tok is None:
            return torch.ones(self.nnz_tok.shape, dtype=torch.float32, device=self.nnz_tok.device)
        return self.bin_tok.to(torch.float32)


Counter = Callable[[OpCounts, LayerCounts, nn.Module, tuple, dict, Any], None]


# --- counters ---------------------------------------------------------------------------------
def _linear(c: OpCounts, rec: LayerCounts, module: nn.Linear, args: tuple, kwargs: dict, out: Any) -> None:
    st = c.stats(args[0])
    d_in, d_out = st.width, module.out_features
    dense = [st.n_tok * d_in * d_out] * st.steps
    rec.inputs += st.n_tok * d_in * st.steps
    rec.inputs_nnz += sum(st.nnz)
    rec.dense += sum(dense)
    rec.step("ac", [n * d_out for n in st.nnz_bin])  # binary tokens: one AC per spike and output
    rec.step("mac", [r * d_in * d_out for r in st.real])  # real tokens: dense MACs
    rec.mac_nnz += (sum(st.nnz) - sum(st.nnz_bin)) * d_out
    rec.act_values += sum(st.real) * d_in  # the layer's input: a word per value of a real token,
    rec.act_bits += (st.n_tok * st.steps - sum(st.real)) * d_in  # a bit per input of a spike token
    rec.ann["act_values"] += st.n_tok * d_in
    rows_ac, tokens_mac = _token_reads(c, st, args[0])
    rec.weight_reads_token_ac += rows_ac * d_out
    rec.weight_reads_token_mac += tokens_mac * d_in * d_out
    rec.ann["mac"] += st.n_tok * d_in * d_out
    rec.ann["mac_nz"] += sum(st.nnz) * d_out if st.steps == 1 else st.n_tok * d_in * d_out
    if module.bias is not None:
        rec.adds += st.n_tok * d_out * st.steps
        rec.ann["add"] += st.n_tok * d_out


def _token_reads(c: OpCounts, st: TensorStats, x: Tensor) -> tuple[int, int]:
    """(input rows non-zero in any micro-step, summed over valid tokens binary on every step;
    valid tokens real on some step): the weights each token fetches once under reuse."""
    if x.dtype == torch.bool:
        x = x.to(torch.float32)
    if st.bin_tok is None:  # every token 0/1: a row is non-zero in some micro-step where the max over them is 1
        real = torch.zeros(st.nnz_tok.shape[1:] if st.time else st.nnz_tok.shape, dtype=torch.bool, device=x.device)
        rows = (x.amax(0) if st.time else x).sum(-1, dtype=torch.int64)
    else:
        # a row is non-zero in some micro-step where its largest |x| is (a float max: no boolean any, 30x slower)
        nz, real = (x.abs().amax(0) != 0, st.bin_tok.logical_not().any(0)) if st.time else (x != 0, ~st.bin_tok)
        rows = nz.sum(-1)  # token dims without the micro-step: (B, S) or (B, k S), as the mask
    valid = torch.ones_like(real) if st.mask is None else st.mask.expand(rows.shape)
    return int((rows * (valid & ~real)).sum()), int((valid & real).sum())


def _embedding(c: OpCounts, rec: LayerCounts, module: nn.Embedding, args: tuple, kwargs: dict, out: Any) -> None:
    idx = args[0]
    m, time, n_tok = c.valid(idx.shape)
    steps = idx.shape[0] if time else 1
    ops = [n_tok * module.embedding_dim] * steps  # onehot @ W: nnz = 1 per index
    rec.dense += sum(ops)
    rec.inputs += n_tok * module.num_embeddings * steps
    rec.inputs_nnz += n_tok * steps
    rec.step("ac", ops)
    rec.step("mac", [0] * steps)
    rec.weight_reads_token_ac += n_tok * module.embedding_dim  # one row per index, once
    rec.act_values += n_tok * steps  # the index
    rec.ann["act_values"] += n_tok
    rec.ann["mac"] += n_tok * module.embedding_dim
    rec.ann["mac_nz"] += n_tok * module.embedding_dim  # one-hot input: a lookup


def _lif(c: OpCounts, rec: LayerCounts, module: LIF, args: tuple, kwargs: dict, out: Tensor) -> None:
    current = args[0]  # (T_s, ..., d)
    m, time, n_tok = c.valid(current.shape[:-1])
    if not time:
        raise CountingError(f"{rec.name}: a LIF input needs a leading micro-step dimension, got {tuple(current.shape)}")
    steps = current.shape[0]
    neurons = n_tok * current.shape[-1]
    rec.neurons += neurons
    rec.step("neuron_updates", [neurons] * steps)
    rec.neuron_updates_active += sum(c.per_step(current.sign().abs_().sum(-1), m, time))  # non-zero input current
    spikes = c.stats(out).nnz  # cached for the layers that read these spikes
    rec.step("spikes", spikes)
    rec.resets += sum(spikes)  # hard reset after every spike
    rec.ann["nonlinear"] += neurons  # the ANN has one activation per neuron


def _neuron_step(c: OpCounts, rec: LayerCounts, module: nn.Module, args: tuple, kwargs: dict, out: Any) -> None:
    """A foreign spiking neuron called once per time step (snnTorch's `snn.Leaky`, a Norse cell, ...):
    its first argument is the input current (..., d), its output the spikes, or a tuple that starts with
    them (`spk, mem = lif(cur, mem)`). Each call updates every neuron once (a leading micro-step
    dimension under `time_first` gives one update per step); `neurons` is the layer's width."""
    current = args[0]
    spikes = out[0] if isinstance(out, (tuple, list)) else out
    m, time, n_tok = c.valid(current.shape[:-1])
    steps = current.shape[0] if time else 1
    updates = n_tok * current.shape[-1]
    rec.neurons = max(rec.neurons, int(current.shape[-1]))
    rec.step("neuron_updates", [updates] * steps)
    rec.neuron_updates_active += sum(c.per_step(current.sign().abs_().sum(-1), m, time))  # non-zero input current
    n_spikes = c.stats(spikes).nnz  # cached for the layers that read these spikes
    rec.step("spikes", n_spikes)
    rec.resets += sum(n_spikes)  # a reset (to zero or by subtraction) after every spike
    rec.ann["nonlinear"] += updates  # the ANN has one activation per neuron and call


def _elementwise(op: str, per_element: int = 1) -> Counter:
    def count(c: OpCounts, rec: LayerCounts, module: nn.Module, args: tuple, kwargs: dict, out: Any) -> None:
        x = args[0]
        m, time, n_tok = c.valid(x.shape[:-1])
        steps = x.shape[0] if time else 1
        n = n_tok * x.shape[-1] * per_element
        if op == "add":
            rec.adds += n * steps
            rec.ann["add"] += n
        else:
            rec.add_nonlinear(op, n * steps)
            rec.ann["nonlinear"] += n

    return count


def _dropout(c: OpCounts, rec: LayerCounts, module: nn.Dropout, args: tuple, kwargs: dict, out: Any) -> None:
    if module.training and module.p > 0:  # identity in eval mode: no op
        _elementwise("dropout")(c, rec, module, args, kwargs, out)


def attention_counts(c: OpCounts, rec: LayerCounts, q: Tensor, k: Tensor, v: Tensor, allowed: Tensor, n_heads: int,
                     scale_ops: int = 1, softmax: bool = True) -> None:
    """Q K^T, scale, softmax and softmax(.) V over the allowed pairs of valid queries; q, k, v (..., B, S, d).

    Heads split the channels and share the mask, so the coincidences of all heads are
    sum_{i, c} nz(q)[i, c] * (see @ nz(k))[i, c], with see[i, j] = query i is valid and may see key j.
    """
    sq, sk, sv = c.stats(q), c.stats(k), c.stats(v)
    steps, d = sq.steps, sq.width
    qn, kn = (t if s.binary else t.ne(0).to(torch.float32) for t, s in ((q, sq), (k, sk)))
    qb, kb, vb = sq.binary_tokens(), sk.binary_tokens(), sv.binary_tokens()
    # one pass over the keys: see @ [nz(k) of binary keys | nz(k) | binary keys]
    keys = torch.cat([kn * kb[..., None], kn, kb[..., None]], dim=-1)
    pairs, seen_by, see_k = _allowed_pairs(c, allowed, sq.mask, keys)
    sums = lambda t: t.reshape(steps, -1).sum(1, dtype=torch.float64).round().to(torch.int64).tolist()  # noqa: E731
    co_bin = sums((qn * see_k[..., :d]).sum(-1) * qb)  # coincidences of binary (q_i, k_j) pairs
    co_all = sums(qn * see_k[..., d : 2 * d])
    pairs_bin = sums(see_k[..., 2 * d] * qb)  # allowed pairs with both tokens binary
    av_bin = c.per_step(sv.nnz_tok * vb * seen_by, None, sv.time)
    av_all = c.per_step(sv.nnz_tok * seen_by, None, sv.time)
    v_real = c.per_step((1.0 - vb) * seen_by, None, sv.time)  # (query, real key) pairs
    rec.dense += 2 * pairs * d * steps
    # traffic: each valid query reads its q once, and k_j, v_j once per query that sees key j
    q_real = sum(sq.real)
    k_real_pairs = sum(c.per_step((1.0 - kb) * seen_by, None, sk.time))
    v_real_pairs = sum(v_real)
    all_pairs = pairs * steps
    rec.act_values += (q_real + k_real_pairs + v_real_pairs) * d
    rec.act_bits += (sq.n_tok * steps - q_real + 2 * all_pairs - k_real_pairs - v_real_pairs) * d
    rec.ann["act_values"] += (sq.n_tok + 2 * pairs) * d
    rec.step("ac", [a + b for a, b in zip(co_bin, av_bin)])
    rec.step("mac", [(pairs - pb + vr) * d for pb, vr in zip(pairs_bin, v_real)])
    rec.mac_nnz += sum(co_all) - sum(co_bin) + sum(av_all) - sum(av_bin)
    rec.ann["mac"] += 2 * pairs * d
    rec.ann["mac_attention"] += 2 * pairs * d
    # zero-skipped: q_c k_c with both non-zero, and w_ij v_jc with v_jc non-zero (the weights w_ij of
    # allowed pairs taken as non-zero: a softmax's are)
    nz = sum(co_all) + sum(av_all) if steps == 1 else 2 * pairs * d
    rec.ann["mac_nz"] += nz
    rec.ann["mac_nz_attention"] += nz
    if not softmax:  # spike-only attention ("attention-spikes"): no scale (folded into a threshold), no softmax
        return
    rec.add_nonlinear("scale", scale_ops * pairs * n_heads * steps)  # scale_ops 2: 1/sqrt(d_h) and a learnable gain
    rec.add_nonlinear("softmax", pairs * n_heads * steps)
    rec.ann["nonlinear"] += (1 + scale_ops) * pairs * n_heads


def _allowed_pairs(c: OpCounts, allowed: Tensor, m: Tensor | None, kn: Tensor) -> tuple[int, Tensor, Tensor]:
    """(allowed pairs of valid queries, valid queries that see each key (B, S_k), see @ kn).

    When `allowed` is exactly the causal or full mask of the valid tokens (strl.model.attention_mask,
    checked once per mask tensor), all three follow from prefix counts and prefix sums, exactly
    and in O(S d); any other mask takes the explicit (B, S, S) product.
    """
    pattern = c.mask_pattern(allowed, m) if m is not None else None
    if pattern is None:
        see = allowed[:, 0] if m is None else allowed[:, 0] & m[:, :, None]  # (B, S_q, S_k)
        return int(see.sum()), see.sum(1), see.to(kn.dtype) @ kn
    ml = m.to(torch.int64)
    n = ml.sum(1, keepdim=True)  # (B, 1) valid tokens
    km = kn * m[..., None]  # valid keys
    if pattern == "causal":  # query i sees the valid keys j <= i
        before = ml.cumsum(1)  # valid tokens up to and including position i
        return int((ml * before).sum()), ml * (n - before + 1), km.cumsum(-2) * m[..., None]
    return int((n * n).sum()), ml * n, km.sum(-2, keepdim=True) * m[..., None]


def _attention_core(c: OpCounts, rec: LayerCounts, module: AttentionCore, args: tuple, kwargs: dict, out: Any) -> None:
    q, k, v, allowed = args
    attention_counts(c, rec, q, k, v, allowed, module.n_heads, 1 if module.gain is None else 2)


def _spike_attention(c: OpCounts, rec: LayerCounts, module: nn.Module, args: tuple, kwargs: dict, out: Any) -> None:
    """(Q K^T * M) V on spikes, called as (q, k, v, allowed) by a module with `n_heads`: no softmax."""
    q, k, v, allowed = args
    attention_counts(c, rec, q, k, v, allowed, module.n_heads, softmax=False)


def _logit_mean(c: OpCounts, rec: LayerCounts, module: nn.Module, args: tuple, kwargs: dict, out: Tensor) -> None:
    """A root whose logits (`out`) are the mean of the head's over `module.cfg.t_steps` micro-steps:
    (T_s - 1) adds and one scale per logit."""
    m, _, n_tok = c.valid(out.shape[:-1])
    n = n_tok * module.cfg.n_actions
    rec.adds += (module.cfg.t_steps - 1) * n
    rec.add_nonlinear("mean", n)


def _dt_attention(c: OpCounts, rec: LayerCounts, module: CausalSelfAttention, args: tuple,
                  kwargs: dict, out: Any) -> None:
    x, allowed = args
    # Recompute q, k, v without calling the hooked qkv module (its own hook counts the projection).
    q, k, v = torch.nn.functional.linear(x, module.qkv.weight, module.qkv.bias).split(x.shape[-1], dim=-1)
    attention_counts(c, rec, q, k, v, allowed, module.n_heads)


def _token_embedding(c: OpCounts, rec: LayerCounts, module: TokenEmbedding, args: tuple, kwargs: dict,
                     out: Tensor) -> None:
    terms = 5 if module.prev_action is not None else 4  # without the previous action: 4 terms
    _elementwise("add", per_element=terms - 1)(c, rec, module, (out,), kwargs, out)


def _gpt2_block(c: OpCounts, rec: LayerCounts, module: GPT2Block, args: tuple, kwargs: dict, out: Tensor) -> None:
    _elementwise("add", per_element=2)(c, rec, module, (out,), kwargs, out)  # two residual adds


def _strl_root(c: OpCounts, rec: LayerCounts, module: STRL, args: tuple, kwargs: dict, out: Tensor) -> None:
    """The mean over the T_s micro-steps before the head: (T_s - 1) adds and one scale per element."""
    m, _, n_tok = c.valid(out.shape[:-1])
    n = n_tok * module.cfg.d_model
    rec.adds += (module.cfg.t_steps - 1) * n
    rec.add_nonlinear("mean", n)  # the ANN runs one pass and needs no mean


def _dt_root(c: OpCounts, rec: LayerCounts, module: DecisionTransformer, args: tuple, kwargs: dict,
             out: Tensor) -> None:
    """Each of the 3 tokens of a step gets the timestep embedding added."""
    m, _, n_tok = c.valid(out.shape[:-1])
    n = 3 * n_tok * module.cfg.d_model
    rec.adds += n
    rec.ann["add"] += n


def _no_ops(c: OpCounts, rec: LayerCounts, module: nn.Module, args: tuple, kwargs: dict, out: Any) -> None:
    """A pure container: its forward only calls children, which count themselves."""


def _quant_linear(c: OpCounts, rec: LayerCounts, module: QuantLinear | QuantLinearBN, args: tuple, kwargs: dict,
                  out: Any) -> None:
    """The QNN's Linear (strl.quant), counted as nn.Linear on the K-bit input it multiplies (its
    frozen levels: nothing observed); its bit widths are the checkpoint's act_bits / weight_bits."""
    _linear(c, rec, module, (module.quantize_input(args[0]),), kwargs, out)


# The op-counter registry: module type -> (record kind, counter), looked up by exact type.
# To add one:
#   1. write `_name(c, rec, module, args, kwargs, out)`: count from the call's tensors
#      (docs/energy.md), valid tokens only (`c.mask`), with the ANN equivalent in `rec.ann`; keep no tensors;
#   2. register the class here (or, for a model family's own module doing a generic op, name the op in
#      its Family.counted: GENERIC below); a subclass of a counted class registers too (its forward may
#      differ: unregistered, it is listed in `counts.uncounted`, never counted as its parent);
#   3. a pure container whose forward only calls its children gets `_no_ops`;
#   4. a hand-worked count on a toy module in tests/test_energy_hooks.py; in a model family, its
#      layer (with its placement) in the family's graph (strl.graph, strl.families).
COUNTERS: dict[type[nn.Module], tuple[str, Counter]] = {
    nn.Linear: ("linear", _linear),
    QuantLinear: ("linear", _quant_linear),
    QuantLinearBN: ("linear", _quant_linear),
    nn.Embedding: ("embedding", _embedding),
    LIF: ("lif", _lif),
    nn.LayerNorm: ("layernorm", _elementwise("layernorm")),
    nn.GELU: ("gelu", _elementwise("gelu")),
    ReLUNeuron: ("relu", _elementwise("relu")),
    nn.Dropout: ("dropout", _dropout),
    nn.Identity: ("identity", _no_ops),
    ResidualAdd: ("residual", _elementwise("add")),
    AttentionCore: ("attention", _attention_core),
    CausalSelfAttention: ("attention", _dt_attention),
    TokenEmbedding: ("embedding-sum", _token_embedding),
    GPT2Block: ("block-residuals", _gpt2_block),
    STRL: ("mean-over-steps", _strl_root),
    DecisionTransformer: ("embedding-time-add", _dt_root),
    SpikingSelfAttention: ("container", _no_ops),
    SpikingMLP: ("container", _no_ops),
    STRLBlock: ("container", _no_ops),
    nn.Sequential: ("container", _no_ops),
    nn.ModuleList: ("container", _no_ops),
}


# The generic op counters a family maps its own module types to (`strl.graph.Family.counted`), by
# name: a family whose modules each do one of these needs no counter of its own here.
GENERIC: dict[str, tuple[str, Counter]] = {
    "linear": ("linear", _linear),  # a synaptic layer called on its input, with `weight`/`out_features`, `bias`
    "attention-spikes": ("attention", _spike_attention),  # (Q K^T * M) V on spikes, no softmax
    "mean-of-logits": ("mean-over-steps", _logit_mean),  # the root: logits averaged over the micro-steps
    "container": ("container", _no_ops),  # its forward only calls its children
    "neuron-step": ("lif", _neuron_step),  # a foreign spiking neuron called once per time step (count_ops' counters)
}


def _family_counters() -> dict[type[nn.Module], tuple[str, Counter]]:
    """The families' own module types and the generic counter each declares (checked: a name that is
    not in GENERIC, or a type COUNTERS already holds, is a bug in the family's description)."""
    out: dict[type[nn.Module], tuple[str, Counter]] = {}
    for fam in FAMILIES.values():
        for cls, name in fam.counted.items():
            if name not in GENERIC or cls in COUNTERS or out.get(cls, GENERIC.get(name)) != GENERIC.get(name):
                raise CountingError(f"family {fam.name}: {cls.__name__} -> {name!r} (generic counters: "
                                    f"{', '.join(GENERIC)}; a type in COUNTERS is counted there, and two "
                                    "families must agree on a type they share)")
            out[cls] = GENERIC[name]
    return out


FAMILY_COUNTERS = _family_counters()


def _counter_for(module: nn.Module) -> tuple[str, Counter] | None:
    """The counter of a module's exact type (COUNTERS, then the families' declared ones); None
    (uncounted) for any other, subclasses included."""
    return COUNTERS.get(type(module)) or FAMILY_COUNTERS.get(type(module))


def _mask_argument(model: nn.Module) -> Callable[[tuple, dict], Tensor | None] | None:
    try:
        sig = inspect.signature(model.forward)
    except (TypeError, ValueError):
        return None
    if "mask" not in sig.parameters:
        return None

    def get(args: tuple, kwargs: dict) -> Tensor | None:
        return sig.bind_partial(*args, **kwargs).arguments.get("mask")

    return get


def _extra_counters(counters: Mapping[type[nn.Module], str] | None) -> dict[type[nn.Module], tuple[str, Counter]]:
    """A user's module types -> the GENERIC counter named for each (checked)."""
    out: dict[type[nn.Module], tuple[str, Counter]] = {}
    for cls, name in (counters or {}).items():
        if not (isinstance(cls, type) and issubclass(cls, nn.Module)) or name not in GENERIC:
            raise ValueError(f"counters maps an nn.Module type to one of {', '.join(GENERIC)}; got {cls!r} -> {name!r}")
        out[cls] = GENERIC[name]
    return out


@contextmanager
def count_ops(model: nn.Module, time_first: bool = False,
              counters: Mapping[type[nn.Module], str] | None = None) -> Iterator[OpCounts]:
    """Count every op of every forward call of `model` while the block runs.

    The root module's `mask` argument, when its forward has one, sets the valid tokens of each
    call; otherwise `counts.set_mask(mask)` does (no mask: every token is valid, and with
    `time_first` dim 0 is the micro-step). `counters` names a GENERIC counter for module types of
    another library, by exact type (`{snntorch.Leaky: "neuron-step"}`: a model of your own, counted
    as ours are); they take precedence over COUNTERS. Hooks are removed on exit, also after an error.
    """
    counts = OpCounts(time_first=time_first)
    handles = []
    get_mask = _mask_argument(model)
    extra = _extra_counters(counters)

    def root_pre(module: nn.Module, args: tuple, kwargs: dict) -> None:
        if get_mask is not None:
            mask = get_mask(args, kwargs)
            if mask is not None:
                counts.set_mask(mask)
        counts.forward_calls += 1
        if counts.mask is not None:
            counts.tokens += int(counts.mask.sum())
            counts.trajectories += int(counts.mask.any(1).sum())

    def make_hook(path: str, module: nn.Module):
        entry = extra.get(type(module)) or _counter_for(module)
        if entry is None:
            def uncounted(mod: nn.Module, args: tuple, kwargs: dict, out: Any) -> None:
                rec = counts.uncounted.setdefault(path, {"name": path, "type": type(mod).__name__, "calls": 0})
                rec["calls"] += 1
            return uncounted
        kind, fn = entry

        def hook(mod: nn.Module, args: tuple, kwargs: dict, out: Any) -> None:
            with torch.no_grad():
                rec = counts.layer(path, kind)
                rec.calls += 1
                fn(counts, rec, mod, args, kwargs, out)

        return hook

    try:
        handles.append(model.register_forward_pre_hook(root_pre, with_kwargs=True))
        for path, module in model.named_modules():
            handles.append(module.register_forward_hook(make_hook(path or ROOT_NAME, module), with_kwargs=True))
        yield counts
    finally:
        for h in handles:
            h.remove()
        counts.set_mask(None)  # drops the per-call caches too
