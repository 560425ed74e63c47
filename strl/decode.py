"""Incremental causal decoding: a causal STRL or DT decides step t from per-layer caches of the
earlier steps' keys and values instead of recomputing its whole window.

Why it is exact: under the causal mask token j sees only tokens 1..j, so its keys and values in
every layer are the same whether computed at step j or recomputed at step t > j, and the newest
token's row of a full recompute attends to every cached key with nothing masked. The step below
therefore runs the very modules of `STRL.forward` / `DecisionTransformer.forward` on the new
token(s) only:
- STRL: the new token's K and V spikes, per micro-step, are appended to each block's cache
  (stored as bool: spikes are exactly 0 or 1); its query attends over the cache (eq. 7).
- spike-driven STRL (`strl.spike_driven.SpikeDrivenDecoder`): no softmax, so each block keeps the
  running sum of k_j^T v_j per micro-step and head instead of the keys and values: a step costs
  the same at any position (integer counts on spikes: equal to the recompute bit for bit).
- DT: tokens are (G_t, s_t, a_t); a_t is unknown until step t + 1, so step t feeds a_{t-1}, G_t,
  s_t (the full recompute also hides a_t from s_t) and caches their per-layer K and V.
The same numbers come out as long as a matrix product's row does not depend on how many rows
are computed with it. MKL's default sgemm does not promise that (at K = 1024 a row differs in
the last bit for M <= 128); its strict conditional-numerical-reproducibility mode
(`MKL_CBWR=AVX512,STRICT` or `AUTO,STRICT`, set before the process's first product) does, and
then STRL's logits equal the full recompute's with `torch.equal` (tests/test_decode.py). The
DT's stay within float rounding even then: on its first two steps ATen computes the small
batched attention products with its own kernel, not MKL's, and a cached key carries that last
bit. Without strict mode both agree to float rounding (measured: at most 3.6e-7, no action
changed); `strl-eval --rollout full` keeps the recompute, and `--rollout check` runs both and
reports how they compare.

Devices: the caches, masks and row indices live on the model's device (`strl.device.model_device`);
`WindowPolicy` moves the window's inputs there and its logits stay there (callers take `.cpu()`).
Under bf16 autocast the DT's cache stays fp32 and holds the bf16 keys and values exactly.

Limits, stated rather than hidden: a bidirectional model cannot decode incrementally (every
token sees later ones), so it always recomputes. Once a history outgrows `max_len`, the window
slides: every token changes position (STRL's p) or context (both models), so each step past
`max_len` is a full recompute of the last `max_len` steps, exactly as before.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import torch
from torch import Tensor, nn

from strl.device import model_device
from strl.dt import DecisionTransformer
from strl.errors import ConfigError
from strl.families import family_of
from strl.model import STRL
from strl.spike_driven import SpikeDrivenDecoder, SpikeDrivenSTRL
from strl.trajectories import Normalization, PolicyWindow

__all__ = ["ROLLOUT_MODES", "STRLDecoder", "DTDecoder", "decoder_for", "WindowPolicy"]

RolloutMode = Literal["incremental", "full", "check"]
ROLLOUT_MODES: tuple[str, ...] = ("incremental", "full", "check")


class STRLDecoder:
    """Step-by-step causal STRL over `episodes` histories; caches K, V spikes per block."""

    def __init__(self, model: STRL, episodes: int) -> None:
        cfg = model.cfg
        self.model = model
        shape = (cfg.t_steps, episodes, cfg.max_len, cfg.d_model)
        self.device = model_device(model)
        self.dtype = torch.bool if family_of(cfg).spiking else torch.float32  # the ANN twin's K, V are real
        self.keys = [torch.zeros(shape, dtype=self.dtype, device=self.device) for _ in model.blocks]
        self.values = [torch.zeros(shape, dtype=self.dtype, device=self.device) for _ in model.blocks]

    def step(self, pos: int, rows: Tensor, states: Tensor, prev_actions: Tensor, rtg: Tensor,
             timesteps: Tensor) -> Tensor:
        """Logits (n, |A|) of the token at window position `pos` for episodes `rows` (inputs (n, 1, ...),
        all on the model's device)."""
        m = self.model
        e = m.embed(states, prev_actions, rtg, timesteps, offset=pos)  # (n, 1, d)
        x = m.encode(e.unsqueeze(0).expand(m.cfg.t_steps, *e.shape))  # (T_s, n, 1, d)
        allowed = torch.ones(len(rows), 1, 1, pos + 1, dtype=torch.bool, device=self.device)
        for block, kc, vc in zip(m.blocks, self.keys, self.values):  # mirrors STRLBlock.forward
            a = block.attn
            q = a.q_lif(a.q_proj(x))
            kc[:, rows, pos] = a.k_lif(a.k_proj(x))[:, :, 0].to(self.dtype)
            vc[:, rows, pos] = a.v_lif(a.v_proj(x))[:, :, 0].to(self.dtype)
            k, v = (c[:, rows, : pos + 1].to(x.dtype) for c in (kc, vc))
            z = block.norm(block.res1(x, a.o_lif(a.o_proj(a.core(q, k, v, allowed)))))
            x = block.res2(z, block.mlp(z))
        return m.head(x.mean(0))[:, 0]


class DTDecoder:
    """Step-by-step Decision Transformer over `episodes` histories; caches K, V per block."""

    def __init__(self, model: DecisionTransformer, episodes: int) -> None:
        cfg = model.cfg
        self.model = model
        shape = (episodes, cfg.n_heads, 3 * cfg.max_len, cfg.d_model // cfg.n_heads)
        self.device = model_device(model)
        self.keys = [torch.zeros(shape, device=self.device) for _ in model.blocks]
        self.values = [torch.zeros(shape, device=self.device) for _ in model.blocks]

    def step(self, pos: int, rows: Tensor, states: Tensor, prev_actions: Tensor, rtg: Tensor,
             timesteps: Tensor) -> Tensor:
        """Logits (n, |A|) from the s token at window position `pos`: feeds a_{pos-1} (now known), G, s."""
        m = self.model
        time = m.embed_timestep(timesteps)  # (n, 1, d)
        tokens = [m.embed_return(rtg.unsqueeze(-1)) + time, m.embed_state(states) + time]
        if pos > 0:  # the previous step's action token, with the previous step's timestep
            tokens.insert(0, m.embed_action(prev_actions) + m.embed_timestep(timesteps - 1))
        x = m.drop(m.embed_ln(torch.cat(tokens, dim=1)))  # (n, 2 or 3, d)
        # the new tokens fill cache slots [first, 3 pos + 2); keys run to 3 (pos + 1), the full
        # recompute's row length, with slot 3 pos + 2 (a_pos, unknown yet) masked as it masks it
        first, last = 3 * pos + 2 - len(tokens), 3 * pos + 3
        causal = torch.ones(len(tokens), last, dtype=torch.bool, device=self.device).tril(first)
        for block, kc, vc in zip(m.blocks, self.keys, self.values):  # mirrors GPT2Block.forward
            x = x + self._attend(block.attn, block.ln_1(x), kc, vc, rows, first, last, causal)
            x = x + block.mlp(block.ln_2(x))
        return m.predict_action(m.ln_f(x)[:, -1])

    @staticmethod
    def _attend(attn: nn.Module, x: Tensor, kc: Tensor, vc: Tensor, rows: Tensor, first: int, last: int,
                causal: Tensor) -> Tensor:
        """CausalSelfAttention.forward for the new tokens against the cached ones."""
        b, s, d = x.shape
        h = attn.n_heads
        q, k, v = (t.reshape(b, s, h, d // h).transpose(1, 2) for t in attn.qkv(x).split(d, dim=-1))  # (n, h, s, d_h)
        # bf16 autocast: exact
        kc[rows, :, first : first + s], vc[rows, :, first : first + s] = k.to(kc.dtype), v.to(vc.dtype)
        keys, values = kc[rows, :, :last], vc[rows, :, :last]
        scores = (q @ keys.transpose(-1, -2) / math.sqrt(d // h)).masked_fill(~causal, float("-inf"))
        out = attn.drop(torch.softmax(scores, dim=-1)) @ values
        return attn.drop(attn.proj(out.transpose(1, 2).reshape(b, s, d)))


def decoder_for(model: nn.Module, episodes: int) -> STRLDecoder | DTDecoder | SpikeDrivenDecoder | None:
    """The incremental decoder of a causal STRL, DT or spike-driven STRL (its running sums: constant
    time per step); None for a bidirectional model (it cannot decode incrementally) or a model of
    another kind, the spike-driven ANN twin included (its real-valued sums would only agree with the
    recompute to float rounding; it recomputes)."""
    if getattr(getattr(model, "cfg", None), "attention", None) != "causal":
        return None
    if isinstance(model, STRL):
        return STRLDecoder(model, episodes)
    if isinstance(model, DecisionTransformer):
        return DTDecoder(model, episodes)
    if isinstance(model, SpikeDrivenSTRL) and family_of(model.cfg).spiking:
        return SpikeDrivenDecoder(model, episodes)
    return None


class WindowPolicy:
    """A model deciding from a `PolicyWindow`.

    mode "incremental": a causal model decides from its decoder's caches while the history fits
    `max_len`, by recomputing the window otherwise (and a bidirectional model always recomputes);
    "full": always recomputes; "check": decides as "full" and runs the decoder beside it,
    recording in `check` how the two logits compare on every step it served.
    """

    def __init__(self, model: nn.Module, window: PolicyWindow, norm: Normalization, max_len: int,
                 mode: str = "incremental") -> None:
        if mode not in ROLLOUT_MODES:
            raise ConfigError(f"unknown rollout mode {mode!r}; choose one of {', '.join(ROLLOUT_MODES)}")
        self.model, self.window, self.norm, self.max_len, self.mode = model, window, norm, max_len, mode
        self.device = model_device(model)
        self.decoder = decoder_for(model, window.states.shape[0]) if mode != "full" else None
        self.check = {"steps": 0, "unequal_steps": 0, "action_mismatches": 0, "max_abs_diff": 0.0}

    @property
    def incremental(self) -> bool:
        return self.decoder is not None and self.mode == "incremental"

    def logits(self, t: int, rows: np.ndarray) -> Tensor:
        """Logits (n, |A|) of step t for episodes `rows` (observe step t first), on the model's device."""
        if self.decoder is None or t >= self.max_len:
            return self._full(t, rows)
        fast = self.decoder.step(t, torch.from_numpy(rows).to(self.device), *self._inputs(t, rows, 1)[:4])
        if self.mode == "incremental":
            return fast
        full = self._full(t, rows)
        c = self.check
        c["steps"] += 1
        c["unequal_steps"] += int(not torch.equal(fast, full))
        c["action_mismatches"] += int((fast.argmax(-1) != full.argmax(-1)).sum())
        c["max_abs_diff"] = max(c["max_abs_diff"], float((fast - full).abs().max()) if fast.numel() else 0.0)
        return full

    def _inputs(self, t: int, rows: np.ndarray, max_len: int) -> tuple[Tensor, ...]:
        """The window's inputs (CPU tensors) on the model's device; on the CPU the same tensors."""
        return tuple(x.to(self.device, non_blocking=True) for x in self.window.inputs(t, rows, self.norm, max_len))

    def _full(self, t: int, rows: np.ndarray) -> Tensor:
        return self.model(*self._inputs(t, rows, self.max_len))[:, -1]
