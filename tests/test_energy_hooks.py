"""energy.hooks: hand-worked counts on toy networks, padding and batching invariance, hook hygiene."""

from __future__ import annotations

import gc
from dataclasses import fields, replace

import pytest
import torch
from torch import nn

from strl.checkpoint import build_model
from strl.config import get_preset
from strl.energy.hooks import ROOT_NAME, CountingError, LayerCounts, OpCounts, count_ops
from strl.lif import LIF
from strl.model import AttentionCore, ResidualAdd, attention_mask


def _linear(d_in: int, d_out: int, weight: list[list[float]] | None = None, bias: bool = False) -> nn.Linear:
    lin = nn.Linear(d_in, d_out, bias=bias)
    with torch.no_grad():
        lin.weight.copy_(torch.tensor(weight) if weight is not None else torch.ones(d_out, d_in))
        if bias:
            lin.bias.fill_(0.5)
    return lin


def test_linear_with_spike_input_counts_ac() -> None:
    lin = _linear(4, 3)
    x = torch.tensor([[1.0, 0, 1, 1], [0, 0, 0, 1]])  # nnz = 4, numel = 8
    with count_ops(lin) as c:
        lin(x)
    r = c.layers[ROOT_NAME]
    assert (r.ac, r.mac, r.mac_nnz, r.dense, r.adds) == (4 * 3, 0, 0, 8 * 3, 0)
    assert (r.inputs, r.inputs_nnz) == (8, 4)


def test_linear_with_real_input_counts_mac_and_nnz_mac() -> None:
    lin = _linear(4, 3, bias=True)
    x = torch.tensor([[0.5, 0, 2, 1], [1.5, 1, 1, 1]])  # not binary: numel 8, nnz 7
    with count_ops(lin) as c:
        lin(x)
    r = c.layers[ROOT_NAME]
    assert (r.ac, r.mac, r.mac_nnz, r.adds) == (0, 8 * 3, 7 * 3, 2 * 3)  # bias: one add per output
    # zero-skipped: the one exact zero input costs no MAC on any of the 3 outputs
    assert r.ann == {"mac": 24, "mac_attention": 0, "mac_nz": 21, "mac_nz_attention": 0, "add": 6, "nonlinear": 0,
                     "act_values": 8}
    assert (r.act_values, r.act_bits) == (8, 0)  # two real tokens of 4 values read


def test_linear_decides_binary_per_token() -> None:
    """A binary token in a real tensor is ACs, the real token MACs: counts never depend on which
    tokens share the call (issue 14)."""
    lin = _linear(4, 3)
    x = torch.tensor([[0.5, 0, 2, 1], [1, 0, 1, 1]])  # token 0 real (nnz 3), token 1 binary (nnz 3)
    with count_ops(lin) as c:
        lin(x)
    r = c.layers[ROOT_NAME]
    assert (r.ac, r.mac, r.mac_nnz, r.dense) == (3 * 3, 4 * 3, 3 * 3, 8 * 3)
    assert (r.act_values, r.act_bits) == (4, 4)  # the real token's 4 words, the spike token's 4 bits
    with count_ops(lin) as one:
        lin(x[:1])
        lin(x[1:])
    r1 = one.layers[ROOT_NAME]
    assert (r1.ac, r1.mac, r1.mac_nnz, r1.dense) == (r.ac, r.mac, r.mac_nnz, r.dense)


def test_linear_then_lif_hand_worked_micro_steps() -> None:
    # W = diag(1.5, 0.6); alpha 0.5, theta 1; inputs over 3 micro-steps: [1,1], [0,1], [1,1]
    # currents [1.5,.6], [0,.6], [1.5,.6]; neuron 0: 1.5 spike, 0, 1.5 spike;
    # neuron 1: .6, .3+.6 = .9, .45+.6 = 1.05 spike -> spikes per step [1, 0, 2]
    net = nn.Sequential(_linear(2, 2, [[1.5, 0.0], [0.0, 0.6]]), LIF(alpha=0.5, theta=1.0))
    x = torch.tensor([[[1.0, 1.0]], [[0.0, 1.0]], [[1.0, 1.0]]])  # (T=3, B=1, 2)
    with count_ops(net, time_first=True) as c:
        out = net(x)
    assert out.squeeze(1).tolist() == [[1, 0], [0, 0], [1, 1]]
    lin, lif = c.layers["0"], c.layers["1"]
    assert lin.per_step["ac"] == [2 * 2, 1 * 2, 2 * 2] and lin.ac == 10 and lin.mac == 0
    assert lif.per_step["spikes"] == [1, 0, 2] and lif.spikes == 3 and lif.resets == 3
    assert (lif.neurons, lif.neuron_updates, lif.neuron_updates_active) == (2, 2 * 3, 5)
    assert lif.firing_rate == pytest.approx(3 / 6)
    assert c.uncounted == {} and ROOT_NAME in c.layers  # the Sequential is a known container


Q = [[1.0, 0], [1, 1], [0, 1]]
K = [[1.0, 1], [0, 1], [1, 0]]
V = [[1.0, 0], [1, 1], [0, 0]]


def _attention(mask: list[bool], q_scale: float = 1.0) -> LayerCounts:
    core = AttentionCore(n_heads=1)
    q, k, v = (torch.tensor(t)[None, None] for t in (Q, K, V))  # (T=1, B=1, S=3, d=2)
    m = torch.tensor([mask])
    with count_ops(core) as c:
        c.set_mask(m)
        core(q * q_scale, k, v, attention_mask(m, causal=True))
    return c.layers[ROOT_NAME]


def test_attention_binary_causal_hand_worked() -> None:
    # causal pairs (i, j <= i): 6. Q K^T coincidences: q0.k0 = 1; q1.k0 = 2, q1.k1 = 1;
    # q2.k0 = 1, q2.k1 = 1, q2.k2 = 0 -> 6. softmax(.) V: nnz(v_j) = 1, 2, 0 seen by 3, 2, 1 queries -> 7.
    r = _attention([True, True, True])
    assert (r.ac, r.mac, r.mac_nnz) == (6 + 7, 0, 0)
    assert r.nonlinear == {"scale": 6, "softmax": 6}
    assert r.dense == 2 * 6 * 2 and r.ann["mac"] == 2 * 6 * 2
    # traffic: 3 queries read once, k_j and v_j once per query that sees j (6 pairs): bits, d = 2 each
    assert (r.act_values, r.act_bits) == (0, (3 + 2 * 6) * 2) and r.ann["act_values"] == (3 + 2 * 6) * 2


def test_attention_padding_counts_nothing() -> None:
    # token 2 padded: pairs (0,0), (1,0), (1,1) = 3; coincidences 1 + 2 + 1 = 4; V: 1 * 2 + 2 * 1 = 4
    r = _attention([True, True, False])
    assert (r.ac, r.mac) == (4 + 4, 0)
    assert r.nonlinear == {"scale": 3, "softmax": 3}


def test_attention_real_queries_are_macs() -> None:
    r = _attention([True, True, True], q_scale=0.5)  # Q not binary: Q K^T is 6 pairs x d = 12 MACs
    assert (r.ac, r.mac, r.mac_nnz) == (7, 12, 6)
    assert (r.act_values, r.act_bits) == (3 * 2, 2 * 6 * 2)  # real queries are words, spike keys and values bits


def test_residual_add_counts_valid_elements_per_micro_step() -> None:
    res = ResidualAdd()
    x = torch.ones(2, 1, 3, 2)  # (T=2, B=1, S=3, d=2)
    with count_ops(res) as c:
        c.set_mask(torch.tensor([[True, True, False]]))
        res(x, x)
    assert c.layers[ROOT_NAME].adds == 2 * 2 * 2  # 2 valid tokens x d=2 x T=2


def _model(kind: str, attention: str = "causal") -> nn.Module:
    cfg = replace(get_preset("tiny").model, kind=kind, d_model=16, n_layers=2, n_heads=2, d_hidden=32, t_steps=3,
                  attention=attention)
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    with torch.no_grad():  # larger weights so that the LIF layers fire
        for p in model.parameters():
            p.mul_(3.0)
    return model


def _batch(lengths: list[int], s: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    b = len(lengths)
    mask = torch.arange(s)[None, :] < torch.tensor(lengths)[:, None]
    return {"states": torch.randn(b, s, 2, generator=g), "prev_actions": torch.randint(0, 5, (b, s), generator=g),
            "rtg": torch.randn(b, s, generator=g), "timesteps": torch.arange(s).expand(b, s).clone(), "mask": mask}


def _rows(batch: dict[str, torch.Tensor], i: int, s: int) -> dict[str, torch.Tensor]:
    return {k: v[i : i + 1, :s] for k, v in batch.items()}


def _count(model: nn.Module, batches: list[dict[str, torch.Tensor]]) -> OpCounts:
    with torch.no_grad(), count_ops(model) as c:
        for b in batches:
            model(**b)
    return c


# Exact zeros of a real-valued activation (a GELU output underflowing to 0.0) may differ by an entry
# between batch shapes, whose matmuls round differently: these counts are compared to 0.1%.
REAL_ZERO_FIELDS = ("inputs_nnz", "mac_nnz")


def _ints(c: OpCounts) -> dict:
    t = c.totals()
    t["ann"] = {k: v for k, v in t["ann"].items() if k not in ("mac_nz", "mac_nz_attention")}  # in _nnz
    return ({k: v for k, v in t.items() if isinstance(v, (int, dict)) and k not in REAL_ZERO_FIELDS}
            | {"tokens": c.tokens, "trajectories": c.trajectories})


def _nnz(c: OpCounts) -> dict[str, int]:
    out = {k: sum(getattr(r, k) for r in c.layers.values()) for k in REAL_ZERO_FIELDS}
    return out | {k: c.totals()["ann"][k] for k in ("mac_nz", "mac_nz_attention")}


def _near(a: OpCounts, b: OpCounts) -> bool:
    na, nb = _nnz(a), _nnz(b)
    return all(abs(na[k] - nb[k]) <= 1e-3 * max(na[k], 1) for k in na)


@pytest.mark.parametrize("kind", ["strl", "dt"])
def test_batch_equals_sum_of_trajectories_and_padding_changes_nothing(kind: str) -> None:
    model = _model(kind)
    lengths = [5, 9, 1, 3]  # a length-1 trajectory: its softmax(.) V output is a V row (binary), alone or not
    batch = _batch(lengths, 12)
    together = _count(model, [batch])
    alone = _count(model, [_rows(batch, i, n) for i, n in enumerate(lengths)])  # unpadded, one at a time
    padded = _count(model, [_rows(batch, i, 12) for i in range(len(lengths))])  # padded to 12, one at a time
    assert _ints(together) == _ints(alone) == _ints(padded)
    assert _near(together, alone) and _near(together, padded)
    if kind == "strl":  # spikes are exact: every count is
        assert _nnz(together) == _nnz(alone) == _nnz(padded)
    assert together.tokens == sum(lengths) and together.trajectories == len(lengths)
    assert _count(model, [batch]).totals() == together.totals()  # counted twice: the same
    drop = dict.fromkeys(("calls", "input_sparsity", *REAL_ZERO_FIELDS), 0)
    ann_drop = dict.fromkeys(("mac_nz", "mac_nz_attention"), 0)  # zero-skipped MACs: exact zeros again
    for name, rec in together.layers.items():
        a, b = rec.to_dict() | drop, alone.layers[name].to_dict() | drop
        if kind == "dt":
            a["ann"], b["ann"] = a["ann"] | ann_drop, b["ann"] | ann_drop
        assert a == b, name


@pytest.mark.parametrize("attention", ["causal", "bidirectional"])
def test_strl_structure_counts(attention: str) -> None:
    model = _model("strl", attention)
    cfg = model.cfg
    lengths = [4, 7]
    seen: dict[str, tuple] = {}
    hook = model.blocks[0].attn.o_proj.register_forward_pre_hook(lambda mod, args: seen.__setitem__("o_proj", args))
    c = _count(model, [_batch(lengths, 8)])
    hook.remove()
    tokens = sum(lengths)
    pairs = sum(n * (n + 1) // 2 for n in lengths) if attention == "causal" else sum(n * n for n in lengths)
    for name, rec in c.layers.items():
        if rec.kind == "lif":
            width = cfg.d_hidden if name.endswith("lif1") else cfg.d_model
            assert rec.neuron_updates == tokens * width * cfg.t_steps, name
        if rec.kind == "attention":
            assert rec.nonlinear == {"scale": pairs * cfg.n_heads * cfg.t_steps,
                                     "softmax": pairs * cfg.n_heads * cfg.t_steps}
            assert rec.dense == 2 * pairs * cfg.d_model * cfg.t_steps
        if rec.kind == "layernorm":
            assert rec.nonlinear == {"layernorm": tokens * cfg.d_model * cfg.t_steps}
    q = c.layers["blocks.0.attn.q_proj"]  # fed by the encoding LIF: spikes, so AC = spikes x d
    assert q.mac == 0 and q.ac == c.layers["encode"].spikes * cfg.d_model
    # softmax(.) V is real except where a query sees one key (a causal first token: its output is
    # that V row, spikes) or only identical spike rows: W_O counts each token by its own kind
    o = c.layers["blocks.0.attn.o_proj"]
    x = seen["o_proj"][0]  # (T_s, B, S, d)
    valid = _batch(lengths, 8)["mask"].expand(x.shape[:-1])
    binary = ((x * x) == x).all(-1) & valid
    assert o.mac == int((valid & ~binary).sum()) * cfg.d_model**2 and o.ac == int(x[binary].sum()) * cfg.d_model
    if attention == "causal":
        assert int(binary.sum()) >= len(lengths) * cfg.t_steps  # every first token, every micro-step
    assert c.layers["embed"].adds == 4 * tokens * cfg.d_model
    assert c.layers[ROOT_NAME].adds == (cfg.t_steps - 1) * tokens * cfg.d_model
    assert c.uncounted == {}


def test_dt_counts_all_mac_and_nothing_uncounted() -> None:
    model = _model("dt")
    c = _count(model, [_batch([6, 2], 6)])
    t = c.totals()
    embedding_ac = sum(r.ac for r in c.layers.values() if r.kind == "embedding")
    assert t["ac"] == embedding_ac and t["mac"] > 0 and t["spikes"] == 0 and c.uncounted == {}
    assert c.layers["blocks.0.attn.qkv"].mac == 3 * 8 * 16 * 48  # 3 tokens per valid step, d 16 -> 3d


def test_unknown_module_is_listed_as_uncounted() -> None:
    net = nn.Sequential(_linear(2, 2), nn.Tanh())
    with count_ops(net) as c:
        net(torch.ones(1, 2))
    assert c.uncounted == {"1": {"name": "1", "type": "Tanh", "calls": 1}}


class _Boom(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        raise RuntimeError("boom")


def _hook_count(model: nn.Module) -> int:
    return sum(len(m._forward_hooks) + len(m._forward_pre_hooks) for m in model.modules())


def test_hooks_removed_after_error_and_keep_no_tensors() -> None:
    net = nn.Sequential(_linear(2, 2), _Boom())
    with pytest.raises(RuntimeError, match="boom"), count_ops(net):
        net(torch.ones(1, 2))
    assert _hook_count(net) == 0
    model = _model("strl")
    c = _count(model, [_batch([3, 5], 5)])
    assert _hook_count(model) == 0
    for f in fields(c):
        assert not isinstance(getattr(c, f.name), torch.Tensor)
    gc.collect()
    referrers = [r for r in gc.get_referrers(c) if isinstance(r, torch.Tensor)]
    assert not referrers and c.mask is None


def test_mask_that_does_not_fit_is_an_error() -> None:
    lin = _linear(2, 2)
    with pytest.raises(CountingError, match="do not match"), count_ops(lin) as c:
        c.set_mask(torch.ones(3, 4, dtype=torch.bool))
        lin(torch.ones(2, 5, 2))


def _attention_reference(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, allowed: torch.Tensor,
                         mask: torch.Tensor) -> int:
    """Slow loops: coincidences sum_c q_ic k_jc plus nnz(v_j), over valid i and allowed (i, j)."""
    t_s, b, s, _ = q.shape
    allowed = allowed.expand(b, 1, s, s)  # the bidirectional mask broadcasts over queries
    total = 0
    for t in range(t_s):
        for bi in range(b):
            for i in range(s):
                for j in range(s):
                    if mask[bi, i] and allowed[bi, 0, i, j]:
                        total += int((q[t, bi, i] * k[t, bi, j]).sum()) + int(v[t, bi, j].sum())
    return total


@pytest.mark.parametrize("pattern", ["causal", "full", "random"])
def test_attention_counts_equal_slow_loops(pattern: str) -> None:
    g = torch.Generator().manual_seed(4)
    q, k, v = ((torch.rand(2, 3, 5, 4, generator=g) < 0.5).float() for _ in range(3))  # (T, B, S, d = 4), 2 heads
    mask = torch.tensor([[1, 1, 1, 1, 1], [1, 1, 1, 0, 0], [1, 0, 0, 0, 0]], dtype=torch.bool)
    if pattern == "random":  # any pattern: the counter falls back to the explicit product
        allowed = (torch.rand(3, 1, 5, 5, generator=g) < 0.6) & mask[:, None, None, :]
    else:
        allowed = attention_mask(mask, causal=pattern == "causal")
    core = AttentionCore(n_heads=2)
    with count_ops(core) as c:
        c.set_mask(mask)
        core(q, k, v, allowed)
    assert c.layers[ROOT_NAME].ac == _attention_reference(q, k, v, allowed, mask)


def test_memory_stays_flat_as_batches_grow() -> None:
    model = _model("strl")
    batches = [_batch([6, 3, 8], 8) for _ in range(6)]

    def live_tensors() -> int:
        gc.collect()
        return sum(type(o) is torch.Tensor for o in gc.get_objects())  # type(): isinstance would poke lazy modules

    with torch.no_grad(), count_ops(model) as c:
        model(**batches[0])
        after_one = live_tensors()
        for b in batches[1:]:
            model(**b)
        assert live_tensors() <= after_one  # the per-call caches do not pile up
    assert c.forward_calls == 6 and not c._stats


@pytest.mark.parametrize("odd", [1.0 - 2.0**-24, 1.0 + 2.0**-23, 1e-45, -1.0, 0.5])
def test_binary_test_is_exact_and_only_looks_at_valid_tokens(odd: float) -> None:
    lin = _linear(3, 2)
    x = torch.tensor([[[1.0, 0.0, 1.0], [1.0, 1.0, 0.0], [odd, 7.0, -3.0]]])  # (B=1, S=3, d=3)
    with count_ops(lin) as c:
        c.set_mask(torch.tensor([[True, True, False]]))  # the odd token is padding
        lin(x)
        c.set_mask(torch.tensor([[True, True, True]]))
        lin(x)
    r = c.layers[ROOT_NAME]
    # first call: the odd token is padding, the valid ones binary -> AC = nnz x d_out;
    # second call: the same two tokens again as ACs, and the odd token (not 0/1 by one ulp) a real one -> MAC
    assert r.ac == 2 * (2 + 2) * 2
    assert (r.mac, r.mac_nnz) == (3 * 2, 3 * 2)


@pytest.mark.parametrize(("kind", "attention"), [("strl", "causal"), ("strl", "bidirectional"), ("dt", "causal")])
def test_prefix_sum_shortcut_equals_explicit_product(kind: str, attention: str,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    model = _model(kind, attention)
    batch = _batch([5, 9, 3], 12)
    fast = _count(model, [batch])
    assert fast._patterns == {}  # dropped on exit
    monkeypatch.setattr(OpCounts, "mask_pattern", lambda self, allowed, mask: None)
    slow = _count(model, [batch])
    assert _ints(fast) == _ints(slow)


def test_ann_twin_counts_macs_and_relu_activations() -> None:
    """The ANN twin: every Linear after the embedding lookups sees real inputs (MACs), a ReLU is one
    activation per element, and its own counts equal its dense-ANN equivalent (one pass already)."""
    cfg = replace(_model("strl").cfg, neuron="relu", t_steps=1)
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    c = _count(model, [_batch([5, 9, 1, 3], 12)])
    assert c.uncounted == {}
    tokens = 18
    relu = [r for r in c.layers.values() if r.kind == "relu"]
    assert len(relu) == 1 + 6 * cfg.n_layers
    for name, r in c.layers.items():
        if r.kind == "linear" and not name.startswith("embed"):
            assert r.ac == 0 or name.endswith("o_proj"), name  # o_proj: a one-key query's softmax V may be binary
    t = c.totals()
    assert t["spikes"] == 0 and t["neuron_updates"] == 0
    widths = cfg.d_model * (1 + 5 * cfg.n_layers) + cfg.d_hidden * cfg.n_layers  # encode; q, k, v, o, mlp2; mlp1
    assert sum(r.nonlinear.get("relu", 0) for r in relu) == tokens * widths


def test_weights_fetched_once_per_token_under_reuse() -> None:
    """The per-token dataflow's reads: a binary token fetches the rows of inputs that spike in any
    micro-step (once for all steps), a real token all d_in x d_out weights; padding fetches nothing."""
    lin = _linear(3, 2)
    # (T_s=2, B=1, S=3, d=3): token 0 spikes on inputs {0} then {0, 2}: rows {0, 2};
    # token 1 is real on step 1; token 2 is padding
    x = torch.tensor([[[[1.0, 0, 0], [0, 0, 1], [1, 1, 1]]], [[[1.0, 0, 1], [0.5, 0, 0], [1, 1, 1]]]])
    with count_ops(lin) as c:
        c.set_mask(torch.tensor([[True, True, False]]))
        lin(x)
    r = c.layers[ROOT_NAME]
    assert (r.weight_reads_token_ac, r.weight_reads_token_mac) == (2 * 2, 3 * 2)
    assert r.ac == (1 + 2 + 1) * 2 and r.mac == 3 * 2  # per op: token 1 binary on step 0 (1 AC row), real on step 1


class _MyLinear(nn.Linear):
    """A subclass of a counted module that is not registered: its forward may count differently."""


class _MyLIF(LIF):
    pass


def test_an_unregistered_subclass_is_uncounted_never_its_parent() -> None:
    """COUNTERS looks up exact types: a subclass of nn.Linear or of LIF is listed in
    counts.uncounted (a silent parent-class count could be wrong), its registered siblings counted."""
    net = nn.Sequential(_linear(2, 3), _MyLinear(3, 3), _MyLIF(0.5, 1.0), LIF(0.5, 1.0))
    with count_ops(net, time_first=True) as c:
        net(torch.ones(2, 1, 2))  # (T_s, B, d): binary input
    assert c.uncounted == {"1": {"name": "1", "type": "_MyLinear", "calls": 1},
                           "2": {"name": "2", "type": "_MyLIF", "calls": 1}}
    assert set(c.layers) == {ROOT_NAME, "0", "3"}  # the Sequential, the nn.Linear and the LIF
    assert c.layers["0"].ac == 2 * 2 * 3 and c.layers["3"].neuron_updates == 2 * 3


class _StepNet(nn.Module):
    """A user's SNN in snnTorch's style: Linear -> snn.Leaky twice, stepped in a Python loop."""

    def __init__(self) -> None:
        import snntorch as snn

        super().__init__()
        torch.manual_seed(0)
        self.fc1, self.lif1 = nn.Linear(4, 3), snn.Leaky(beta=0.5)
        self.fc2, self.lif2 = nn.Linear(3, 2, bias=False), snn.Leaky(beta=0.5)
        with torch.no_grad():
            self.fc1.weight.abs_()  # positive currents: both layers fire
            self.fc2.weight.abs_().mul_(4)
        self.spk1: list[torch.Tensor] = []

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # x (T, B, 4)
        m1, m2, out = self.lif1.init_leaky(), self.lif2.init_leaky(), []
        for t in range(x.shape[0]):
            s1, m1 = self.lif1(self.fc1(x[t]), m1)
            s2, m2 = self.lif2(self.fc2(s1), m2)
            self.spk1.append(s1.detach().clone())
            out.append(s2)
        return torch.stack(out)


def test_a_foreign_per_step_neuron_is_counted_through_counters() -> None:
    """count_ops(counters={snn.Leaky: "neuron-step"}): one update per neuron and call, the spikes the
    neuron returned, and the next Linear's ACs from them; without it the neuron is uncounted."""
    import snntorch as snn

    net = _StepNet().eval()
    x = 3 * torch.rand(6, 2, 4)  # T 6, batch 2
    with torch.no_grad(), count_ops(net, counters={snn.Leaky: "neuron-step"}) as c:
        out = net(x)
    spk1 = torch.stack(net.spk1)
    current1 = net.fc1(x).detach()
    lif1, lif2 = c.layers["lif1"], c.layers["lif2"]
    assert lif1.kind == "lif" and lif1.neurons == 3 and lif1.calls == 6
    assert lif1.neuron_updates == 6 * 2 * 3 and lif1.per_step["neuron_updates"] == [36]
    assert lif1.neuron_updates_active == int((current1 != 0).sum())
    assert lif1.spikes == lif1.resets == int(spk1.sum()) > 0
    assert lif2.spikes == int(out.sum()) > 0
    assert c.layers["fc2"].ac == int(spk1.sum()) * 2 and c.layers["fc2"].mac == 0
    assert c.layers["fc1"].mac == 6 * 2 * 4 * 3 and c.layers["fc1"].ac == 0
    assert set(c.uncounted) == {ROOT_NAME}  # the user's own container stays uncounted, and says so
    assert c.totals()["firing_rate"] == (lif1.spikes + lif2.spikes) / (36 + 6 * 2 * 2)
    net.spk1.clear()
    with torch.no_grad(), count_ops(net) as plain:
        net(x)
    assert {"lif1", "lif2"} <= set(plain.uncounted) and plain.totals()["spikes"] == 0


def test_counters_refuse_an_unknown_generic_name() -> None:
    with pytest.raises(ValueError, match="neuron-step"), count_ops(nn.Linear(2, 2), counters={nn.ReLU: "relu"}):
        pass
