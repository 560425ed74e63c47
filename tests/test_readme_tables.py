"""The README's generated tables are what their scripts print from the committed result files
(benchmarks/readme_tables.py), so every figure there can be traced to a file. The `make run`
table is not checked: its checkpoints are built by `make run`, not committed."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _readme_tables():
    spec = importlib.util.spec_from_file_location("readme_tables", ROOT / "benchmarks" / "readme_tables.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("name", ["grid-table", "energy-table", "dataflow-table", "tradeoff-table", "nir-matrix"])
def test_readme_table_is_its_script_output(name: str) -> None:
    mod = _readme_tables()
    assert mod.read_block((ROOT / "README.md").read_text(), name) == mod.committed_blocks()[name], (
        f"README {name} is stale: run .venv/bin/python benchmarks/readme_tables.py")
