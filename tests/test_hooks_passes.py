"""The counting hooks' cheaper statistics (strl.energy.hooks): the fused binary test that replaced
torch.equal(x * x, x), and the max over micro-steps that replaced (x != 0).any(0) for spike
tensors, give the same answers, edge cases included."""

from __future__ import annotations

import pytest
import torch

from strl.energy.hooks import OpCounts, _all_binary


@pytest.mark.parametrize(("values", "binary"), [
    ([0.0, 1.0, 1.0, 0.0], True), ([0.0, 0.0], True), ([1.0], True),
    ([0.0, 0.5, 1.0], False), ([0.0, 1.0, -1.0], False), ([2.0, 0.0], False),
    ([1.0 - 2.0 ** -24, 1.0, 1.0], False),  # one entry a float32 ulp below 1 among ones: not binary
    ([1e-45, 0.0], False), ([1.0 + 2.0 ** -23], False), ([3e38], False),  # a denormal, an ulp above 1, x^2 = inf
    ([0.5, 0.5], False),  # in [0, 1], sum 1, but two non-zeros
])
def test_all_binary_against_the_definition(values: list[float], binary: bool) -> None:
    x = torch.tensor(values, dtype=torch.float32).reshape(1, -1)
    assert _all_binary(x) == binary == bool(torch.equal(x * x, x))


def test_all_binary_on_a_large_spike_tensor_with_one_graded_entry() -> None:
    x = (torch.rand(4, 64, 100, 32, generator=torch.Generator().manual_seed(0)) < 0.3).float()
    assert _all_binary(x)
    x[3, 63, 99, 31] = 0.999  # a graded value hidden among 800k spikes
    assert not _all_binary(x)
    x[3, 63, 99, 31] = 2.0
    assert not _all_binary(x)


def test_stats_match_the_per_element_definition() -> None:
    g = torch.Generator().manual_seed(1)
    x = (torch.rand(2, 3, 5, 8, generator=g) < 0.4).float()
    x[1, 2, 4] = torch.tensor([0.0, 0.25, 1.0, 0.0, 3.0, 0.0, 0.0, -1.0])  # one real token
    c = OpCounts(time_first=True)
    st = c.stats(x)
    assert torch.equal(st.nnz_tok, (x != 0).sum(-1).float())
    assert torch.equal(st.bin_tok, ((x == 0) | (x == 1)).all(-1))
    assert st.real == [0, 1] and not st.binary


def test_token_reads_of_spikes_match_any_over_micro_steps() -> None:
    """The weight rows a token fetches under reuse: for spike tensors the max over micro-steps,
    as (x != 0).any(0) counted them."""
    from strl.energy.hooks import _token_reads

    g = torch.Generator().manual_seed(2)
    x = (torch.rand(3, 4, 6, 8, generator=g) < 0.3).float()
    mask = torch.rand(4, 6, generator=g) < 0.7
    c = OpCounts()
    c.set_mask(mask)
    st = c.stats(x)
    assert st.bin_tok is None
    rows = ((x != 0).any(0).sum(-1) * mask).sum()
    assert _token_reads(c, st, x) == (int(rows), 0)

