"""The README's energy tables are what their scripts print from the committed result files, so
a figure in the README can always be traced to a file (benchmarks/energy_table.py,
benchmarks/energy_dataflows.py; the `make run` table is not checked: its checkpoints are built
by `make run`, not committed)."""

from __future__ import annotations

import contextlib
import importlib.util
import io
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _block(marker: str) -> str:
    m = re.search(rf"<!-- {marker}:start[^>]*-->\n(.*?)\n<!-- {marker}:end -->", (ROOT / "README.md").read_text(), flags=re.S)
    assert m, f"README has no {marker} block"
    return m.group(1).strip()


def test_energy_table_is_the_committed_reports() -> None:
    mod = _script("energy_table")
    printed = mod.render(mod.table(ROOT / "reports" / "results", "strl-causal", "dt", "ann"))
    assert _block("energy-table") == printed.rsplit("\nfiles: ", 1)[0].strip()


def test_dataflow_table_is_the_committed_reports() -> None:
    mod = _script("energy_dataflows")
    out = ROOT / "reports" / "results" / "energy-dataflows"
    if not all((out / df / m / "seed0" / "energy.json").is_file() for df in mod.DATAFLOWS for m in mod.MODELS):
        pytest.fail("reports/results/energy-dataflows is incomplete (run benchmarks/energy_dataflows.py)")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert mod.main([]) == 0
    assert _block("dataflow-table") == buf.getvalue().strip()
