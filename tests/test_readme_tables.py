"""The generated tables of the README and the docs pages are what their scripts print from the
committed result files (benchmarks/readme_tables.py), so every figure there can be traced to a
file. The `make run` table is not checked against its script: its checkpoints are built by
`make run`, not committed; its block must still have a page."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = ["grid-table", "energy-table", "dataflow-table", "tradeoff-table", "breakeven-table", "sparsity-table",
             "sparsity-headline", "nir-matrix"]
SENTENCES = {"sparsity-headline"}  # generated prose, not a table


def _readme_tables():
    spec = importlib.util.spec_from_file_location("readme_tables", ROOT / "benchmarks" / "readme_tables.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def tables():
    mod = _readme_tables()
    return mod, mod.committed_blocks()


def test_the_committed_blocks_are_the_ones_listed(tables) -> None:
    assert sorted(tables[1]) == sorted(COMMITTED)


@pytest.mark.parametrize("name", COMMITTED)
def test_generated_table_is_its_script_output(tables, name: str) -> None:
    mod, blocks = tables
    pages = mod.homes(name)
    assert pages
    for page in pages:
        assert mod.read_block(page.read_text(), name) == blocks[name], (
            f"{page.relative_to(ROOT)} {name} is stale: run .venv/bin/python benchmarks/readme_tables.py")


def test_the_readme_keeps_one_generated_results_table() -> None:
    mod = _readme_tables()
    readme = (ROOT / "README.md").read_text()
    tables = [n for n in [*COMMITTED, "demo-energy-table"] if n not in SENTENCES]
    held = [n for n in tables if mod.read_block(readme, n) is not None]
    assert held == ["grid-table"]
    assert mod.homes("sparsity-headline") == [ROOT / "README.md"]  # the study's best fair ratio, in words
    assert ROOT / "docs" / "reproduction.md" in mod.homes("grid-table")
    assert mod.homes("demo-energy-table") == [ROOT / "docs" / "energy.md"]


def test_fill_replaces_each_block_and_stale_names_its_page(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    mod = _readme_tables()
    text = "a\n<!-- t:start (note) -->\nold\n<!-- t:end -->\nb\n<!-- t:start -->\nold too\n<!-- t:end -->\n"
    filled = mod.fill(text, {"t": "new", "absent": "x"})
    assert filled == "a\n<!-- t:start (note) -->\nnew\n<!-- t:end -->\nb\n<!-- t:start -->\nnew\n<!-- t:end -->\n"
    (tmp_path / "docs").mkdir()
    (tmp_path / "README.md").write_text("no blocks\n")
    (tmp_path / "docs" / "page.md").write_text(text)
    monkeypatch.setattr(mod, "ROOT", tmp_path)
    monkeypatch.setattr(mod, "README", tmp_path / "README.md")
    monkeypatch.setattr(mod, "DOCS", tmp_path / "docs")
    assert mod.stale({"t": "new"}) == ["t (docs/page.md)"]
    (tmp_path / "docs" / "page.md").write_text(filled)
    assert mod.stale({"t": "new"}) == []
    with pytest.raises(SystemExit, match="has a absent block"):
        mod.homes("absent")
