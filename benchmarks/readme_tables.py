"""Fill the generated tables of the README and the docs pages from the committed result files, in place.

    .venv/bin/python benchmarks/readme_tables.py [--check]

Each table sits between `<!-- NAME:start ... -->` and `<!-- NAME:end -->`, in README.md or a page
under docs/ (one block may sit in several of them), and is the output of one script: grid-table
(benchmarks/grid_table.py; README.md and docs/reproduction.md), energy-table (energy_table.py),
dataflow-table (energy_dataflows.py, seed 0 of the grid), tradeoff-table (tradeoff_table.py),
breakeven-table (breakeven_table.py), sparsity-table and sparsity-headline (sparsity_table.py), nir-matrix
(nir_matrix.py's committed JSON) and, when `runs/demo` holds the `make run` checkpoints,
demo-energy-table (energy_dataflows.py --run-dir runs/demo). `--check` changes nothing and
exits 1 if a committed-file table differs (tests/test_readme_tables.py runs the same check).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"
RESULTS = ROOT / "reports" / "results"


def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"_readme_{name}", ROOT / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _printed(main, argv: list[str]) -> str:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        main(argv)
    return buf.getvalue().strip()


def committed_blocks() -> dict[str, str]:
    """The tables that come from committed files only (checked by the tests)."""
    energy = _script("energy_table")
    matrix = _script("nir_matrix")
    m = json.loads((ROOT / "benchmarks" / "results" / "nir_matrix.json").read_text())
    return {
        "grid-table": _script("grid_table").render(RESULTS),
        "energy-table": energy.render(energy.table(RESULTS, "strl-causal", "dt", "ann"))
                              .rsplit("\nfiles: ", 1)[0].strip(),
        "dataflow-table": _printed(_script("energy_dataflows").main, []),
        "tradeoff-table": _script("tradeoff_table").render(RESULTS),
        "breakeven-table": _script("breakeven_table").render(RESULTS),
        "sparsity-table": _script("sparsity_table").render(RESULTS / "sparsity"),
        "sparsity-headline": _script("sparsity_table").headline(RESULTS / "sparsity"),
        "nir-matrix": matrix.render(m["results"], m["not_installed"]),
    }


def blocks() -> dict[str, str]:
    out = committed_blocks()
    if (ROOT / "runs" / "demo" / "ann" / "best.pt").is_file():
        out["demo-energy-table"] = _printed(_script("energy_dataflows").main,
                                            ["--run-dir", str(ROOT / "runs" / "demo")])
    return out


def pages() -> list[Path]:
    """The files that may hold generated blocks: the README and every docs page."""
    return [README, *sorted(DOCS.glob("*.md"))]


def read_block(text: str, name: str) -> str | None:
    m = re.search(rf"<!-- {name}:start[^>]*-->\n(.*?)\n?<!-- {name}:end -->", text, flags=re.S)
    return m.group(1).strip() if m else None


def homes(name: str) -> list[Path]:
    """The pages holding block `name` (at least one, or SystemExit)."""
    found = [p for p in pages() if read_block(p.read_text(), name) is not None]
    if not found:
        raise SystemExit(f"error: neither README.md nor docs/*.md has a {name} block")
    return found


def fill(text: str, tables: dict[str, str]) -> str:
    """text with every block of `tables` it holds replaced by its body."""
    for name, body in tables.items():
        pattern = rf"(<!-- {name}:start[^>]*-->)\n.*?(<!-- {name}:end -->)"
        text = re.sub(pattern, lambda m, body=body: f"{m.group(1)}\n{body}\n{m.group(2)}", text, flags=re.S)
    return text


def stale(tables: dict[str, str]) -> list[str]:
    """`NAME (page)` for every block whose page holds other text than its script prints."""
    out = []
    for name, body in tables.items():
        for page in homes(name):
            if read_block(page.read_text(), name) != body:
                out.append(f"{name} ({page.relative_to(ROOT)})")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true")
    args = p.parse_args(argv)
    if args.check:
        out = stale(committed_blocks())
        print("stale: " + ", ".join(out) if out else "generated tables are up to date")
        return 1 if out else 0
    sys.path.insert(0, str(ROOT))
    from strl.files import write_text

    tables = blocks()
    for name in tables:
        homes(name)  # every block has a page
    for page in pages():
        text = page.read_text()
        new = fill(text, tables)
        if new != text:
            write_text(page, new)
            print(f"filled {page.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
