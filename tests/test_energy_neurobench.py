"""Cross-check against NeuroBench 2.3.0 where it overlaps: on a Linear + LIF network our effective
AC, nnz-based MAC, dense ops and activation sparsity equal NeuroBench's Effective_ACs,
Effective_MACs, Dense and ActivationSparsity. (NeuroBench cannot see matmuls, attention,
softmax or LayerNorm; those have their own hand-worked tests in test_energy_hooks.py.)"""

from __future__ import annotations

import pytest
import torch

# NeuroBench 2.3.0 comes from `make venv` (pip --no-deps neurobench==2.3.0 snntorch==1.0.0)
from neurobench.benchmarks import Benchmark
from neurobench.metrics.workload import ActivationSparsity, SynapticOperations
from neurobench.models import TorchModel
from torch import nn
from torch.utils.data import DataLoader, TensorDataset

from strl.energy.hooks import count_ops
from strl.lif import LIF


class LinearLIF(nn.Module):
    """Linear + LIF layers on (B, T, F) input (NeuroBench's layout), run time-first inside."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.fc1, self.lif1 = nn.Linear(8, 16), LIF(0.5, 1.0)
        self.fc2, self.lif2 = nn.Linear(16, 12, bias=False), LIF(0.5, 1.0)
        self.fc3, self.lif3 = nn.Linear(12, 4), LIF(0.5, 1.0)
        with torch.no_grad():
            for p in self.parameters():
                p.mul_(4.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.transpose(0, 1)  # (T, B, F)
        x = self.lif1(self.fc1(x))
        x = self.lif2(self.fc2(x))
        return self.lif3(self.fc3(x)).transpose(0, 1)


def test_linear_lif_counts_equal_neurobench() -> None:
    net = LinearLIF().eval()
    g = torch.Generator().manual_seed(2)
    x = torch.relu(torch.randn(10, 5, 8, generator=g))  # (B=10, T=5, F=8), real-valued with zeros
    y = torch.zeros(10, dtype=torch.long)
    loader = DataLoader(TensorDataset(x, y), batch_size=4)  # batches of 4, 4, 2
    wrapped = TorchModel(net)
    wrapped.add_activation_module(LIF)  # NeuroBench finds only the activation types it is told about
    with torch.no_grad():
        results = Benchmark(wrapped, loader, [], [], [[], [SynapticOperations, ActivationSparsity]]).run(quiet=True)
    with torch.no_grad(), count_ops(net, time_first=True) as counts:
        for xb, _ in loader:
            net(xb)
    t = counts.totals()
    ops = results["SynapticOperations"]
    assert t["spikes"] > 0 and t["mac"] > t["mac_nnz"] > 0 and t["ac"] > 0  # all three regimes are exercised
    n = len(x)  # NeuroBench reports per sample
    assert t["ac"] / n == pytest.approx(ops["Effective_ACs"], rel=1e-12)
    assert t["mac_nnz"] / n == pytest.approx(ops["Effective_MACs"], rel=1e-12)
    assert t["dense"] / n == pytest.approx(ops["Dense"], rel=1e-12)
    assert t["activation_sparsity"] == pytest.approx(results["ActivationSparsity"], rel=1e-12)
    assert counts.layers["fc1"].mac == 10 * 5 * 8 * 16  # ours also gives the numel-based MAC (docs/energy.md)
    assert list(counts.uncounted) == ["model"]  # the custom root forward is unknown to the counter: listed, not zero
