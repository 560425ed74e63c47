"""Imports flow one way: strl <- energy <- reports, strl <- export (docs/design.md); what runs
under the Lava interpreter (export/loihi/lava/, and export/__init__ it passes through) never reaches torch."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# the four folders (rooms) and the rooms each may import; energy/, export/ and reports/ install as
# strl.energy, strl.export and strl.reports (pyproject.toml [tool.setuptools.package-dir])
ALLOWED = {"strl": set(), "energy": {"strl"}, "export": {"strl"}, "reports": {"strl", "energy", "export"}}
SUBROOMS = ("energy", "export", "reports")


def _room(name: str) -> str:
    """The folder a dotted import name lives in: strl.energy.hooks -> energy, strl.cli -> strl,
    numpy -> numpy (not a room); a bare energy/export/reports is the generic name no module may use."""
    parts = name.split(".")
    if parts[0] == "strl" and len(parts) > 1 and parts[1] in SUBROOMS:
        return parts[1]
    return "bare-" + parts[0] if parts[0] in SUBROOMS else parts[0]


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {_room(a.name) for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(_room(node.module))
            if node.module == "strl":  # from strl import energy
                names |= {_room(f"strl.{a.name}") for a in node.names}
    return names


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_imports_flow_one_way(package: str) -> None:
    forbidden = (set(ALLOWED) - ALLOWED[package] - {package}) | {f"bare-{r}" for r in SUBROOMS}
    for path in (ROOT / package).rglob("*.py"):
        bad = _imports(path) & forbidden
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def test_no_unsafe_torch_load() -> None:
    for path in (p for pkg in [*ALLOWED, "benchmarks"] for p in (ROOT / pkg).rglob("*.py")):
        # split: the stop hook greps for it
        assert "weights_only=" + "False" not in path.read_text().replace(" ", ""), path


# The Python 3.10 Lava environment has no torch (docs/deploying.md): these files, and every project
# module they import, anywhere in the file and transitively, must not import torch or a package
# that imports it on import.
TORCH_FREE = sorted((ROOT / "export" / "loihi" / "lava").rglob("*.py")) + [ROOT / "export" / "__init__.py",
                                                                          ROOT / "export" / "loihi" / "__init__.py"]
TORCH_IMPORTERS = {"torch", "torchvision", "nirtorch", "snntorch"}


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(("strl", *parts) if parts[0] in SUBROOMS else parts)


def _module_file(name: str) -> Path | None:
    """The source file of a project module (a package's __init__.py), else None."""
    parts = name.split(".")
    if parts[0] != "strl":
        return None
    if len(parts) > 1 and parts[1] in SUBROOMS:
        parts = parts[1:]
    base = ROOT.joinpath(*parts)
    for candidate in (base / "__init__.py", base.with_suffix(".py")):
        if candidate.is_file():
            return candidate
    return None


def _imported_names(path: Path) -> set[str]:
    """Dotted names a file imports anywhere (function bodies too), with the packages each passes
    through; relative imports resolved; `from pkg import name` also yields pkg.name (a submodule?)."""
    package = _module_name(path) if path.name == "__init__.py" else _module_name(path).rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            parts = package.split(".")[: len(package.split(".")) - node.level + 1] if node.level else []
            module = ".".join(parts + ([node.module] if node.module else []))
            found |= {module} | {f"{module}.{a.name}" for a in node.names}
    return {".".join(name.split(".")[:i]) for name in found for i in range(1, name.count(".") + 2)}


def torch_chain(path: Path) -> list[str] | None:
    """The import chain from `path` to a torch importer, following project modules; None if none."""
    seen, queue = {path}, [(path, [str(path.relative_to(ROOT))])]
    while queue:
        current, chain = queue.pop(0)
        for name in sorted(_imported_names(current)):
            if name.split(".")[0] in TORCH_IMPORTERS:
                return chain + [name]
            target = _module_file(name)
            if target is not None and target not in seen:
                seen.add(target)
                queue.append((target, chain + [name]))
    return None


@pytest.mark.parametrize("path", TORCH_FREE, ids=lambda p: str(p.relative_to(ROOT)))
def test_lava_side_never_reaches_torch(path: Path) -> None:
    chain = torch_chain(path)
    assert chain is None, "torch reached: " + " -> ".join(chain or [])


def test_torch_chain_sees_project_imports() -> None:
    """The check itself: it follows project imports (export.loihi.quantize imports torch)."""
    assert torch_chain(ROOT / "export" / "loihi" / "quantize.py") == ["export/loihi/quantize.py", "torch"]
    # through its lazy strl.export.loihi.quantize import
    assert torch_chain(ROOT / "export" / "loihi" / "netx.py") is not None


def test_packages_cover_every_folder() -> None:
    """pyproject's explicit package list names every folder with an __init__.py, under strl, and
    maps the three subrooms' folders (a missed folder would be absent from the wheel)."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    setup = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    folders = {_module_name(p) for room in ALLOWED for p in (ROOT / room).rglob("__init__.py")}
    assert sorted(setup["packages"]) == sorted(folders)
    assert setup["package-dir"] == {"strl": "strl", **{f"strl.{r}": r for r in SUBROOMS}}


def test_no_module_uses_a_generic_top_level_name() -> None:
    """`import energy` would only work from a source checkout: every import names strl.energy etc."""
    for path in (p for pkg in [*ALLOWED, "benchmarks", "tests"] for p in (ROOT / pkg).rglob("*.py")):
        bare = {n for n in _imports(path) if n.startswith("bare-")}
        assert not bare, f"{path.relative_to(ROOT)} imports {sorted(n[5:] for n in bare)} (use strl.<name>)"
