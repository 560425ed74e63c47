"""The docs as a user meets them: the README is a short front door, every docs page is in the
site's navigation, the Python API page's code runs as written, and every page a help text, an
output or a docstring names ships."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
SOURCES = ("strl", "energy", "export", "reports")


def python_blocks(page: Path) -> list[str]:
    """The ```python fenced blocks of a Markdown page, in order."""
    return re.findall(r"^```python\n(.*?)^```", page.read_text(), flags=re.S | re.M)


def test_readme_is_a_front_door() -> None:
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 250
    quickstart = readme.split("## Quickstart", 1)[1].split("\n## ", 1)[0]
    commands = re.search(r"```bash\n(.*?)```", quickstart, flags=re.S).group(1).splitlines()
    assert [c.split()[0] for c in commands] == ["make", "source", "strl-eval"]  # three commands, in this order
    assert "source .venv/bin/activate" in commands[1]
    for page in re.findall(r"\]\((docs/[^)#]+)", readme):
        assert (ROOT / page).is_file(), page


def test_every_docs_page_is_in_the_nav_and_the_nav_names_only_pages() -> None:
    nav = re.findall(r"^\s+- [^:]+: (\S+\.md)$", (ROOT / "mkdocs.yml").read_text(), flags=re.M)
    assert sorted(nav) == sorted(p.name for p in DOCS.glob("*.md"))


def _references() -> list[tuple[str, str]]:
    """(file, text) of every README / DESIGN.md / docs page reference in the shipped sources."""
    out = []
    for folder in SOURCES:
        for path in sorted((ROOT / folder).rglob("*")):
            if path.suffix not in (".py", ".toml", ".css", ".md") or "results" in path.parts:
                continue
            for m in re.finditer(r"README[^)\n]*|DESIGN\.md|docs/[\w.-]+\.md", path.read_text()):
                out.append((str(path.relative_to(ROOT)), m.group(0)))
    return out


def test_sources_cite_only_pages_that_ship() -> None:
    refs = _references()
    assert refs, "no references found: the scan is broken"
    assert not [r for r in refs if "DESIGN.md" in r[1]]  # the design notes ship as docs/design.md
    assert not [r for r in refs if r[1].startswith("README:")]  # README sections moved to docs/ pages
    for where, ref in refs:
        if ref.startswith("docs/"):
            assert (ROOT / ref).is_file(), f"{where} cites {ref}, which does not exist"


_FACTS = """
import json as _json
print("FACTS " + _json.dumps({
    "lif1_kind": counts.layers["lif1"].kind, "lif1_spikes": counts.layers["lif1"].spikes,
    "fc1_ac": counts.layers["fc1"].ac, "fc2_ac": counts.layers["fc2"].ac, "uncounted": list(counts.uncounted),
    "report_profiles": sorted(report.energy)}))
"""


def test_the_api_page_runs_as_written(tmp_path: Path) -> None:
    """Every python block of docs/api.md, in order, in one fresh interpreter started in an empty folder
    (so only the installed package is importable, not the repository's folders)."""
    pytest.importorskip("snntorch")
    blocks = python_blocks(DOCS / "api.md")
    assert len(blocks) == 3
    env = {**os.environ, "STRL_CACHE": str(tmp_path / "cache")}
    env.pop("PYTHONPATH", None)
    run = subprocess.run([sys.executable, "-c", "\n".join(blocks) + _FACTS], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    facts = json.loads(run.stdout.rsplit("FACTS ", 1)[1])
    # the snnTorch model: both Leaky layers counted, fc2's ACs are lif1's spikes times its 4 outputs
    assert facts["lif1_kind"] == "lif" and facts["lif1_spikes"] > 0
    assert facts["fc2_ac"] == facts["lif1_spikes"] * 4 and facts["fc1_ac"] == 0
    assert facts["uncounted"] == ["model"]
    assert facts["report_profiles"] == ["cmos45-fp32", "loihi"]
    assert "onnx verified: True" in run.stdout
    assert (tmp_path / "api-demo" / "strl.nir").is_file() and (tmp_path / "api-demo" / "fixed-point").is_dir()
