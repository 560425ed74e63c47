"""The built wheel (issue 28 item 7): it installs into a clean virtual environment, its commands run
there, it ships LICENSE, py.typed and the cost profiles, and it claims no generic top-level import
name (`import energy`, `import export`, `import reports` fail; `strl.energy` and co. import).

The clean venv has no pip and no packages of its own: the wheel goes in with `pip --python` and
`--no-deps`, and the dependencies (torch, numpy, ...) come from this interpreter's site-packages
through a plain path line in a .pth file, which adds the folder but runs none of its .pth files, so
the source tree's editable finder never loads. Every check runs from an empty cwd."""

from __future__ import annotations

import site
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = ("strl-data", "strl-train", "strl-eval", "strl-energy", "strl-export", "strl-reproduce")
PACKAGES = ("strl", "strl/maze2d", "strl/energy", "strl/export", "strl/export/loihi", "strl/export/loihi/lava",
            "strl/export/nir", "strl/reports")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", str(ROOT),
                    "-w", str(out)], check=True, capture_output=True, text=True, timeout=600)
    (whl,) = out.glob("strl_snn-*.whl")
    return whl


@pytest.fixture(scope="module")
def venv(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    env = tmp_path_factory.mktemp("venv") / "env"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(env)], check=True, timeout=120)
    py = env / "bin" / "python"
    purelib = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                  check=True, capture_output=True, text=True).stdout.strip())
    deps = [p for p in {sysconfig.get_paths()["purelib"], *site.getsitepackages()} if Path(p).is_dir()]
    (purelib / "_deps.pth").write_text("".join(f"{p}\n" for p in deps))  # path lines only: no editable finder
    subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "-q", "--no-deps", "--no-index",
                    str(wheel)], check=True, capture_output=True, text=True, timeout=600)
    return env


def test_the_wheel_ships_license_markers_and_profiles(wheel: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    for pkg in PACKAGES:
        assert f"{pkg}/py.typed" in names, pkg
    assert "strl/energy/data/profiles.toml" in names
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    assert not any(n.split("/")[0] in ("energy", "export", "reports") for n in names)


def test_the_installed_commands_run_and_no_generic_name_is_claimed(venv: Path, tmp_path: Path) -> None:
    cwd = tmp_path / "empty"
    cwd.mkdir()
    py = str(venv / "bin" / "python")
    code = ("import strl, strl.energy, strl.export, strl.reports\n"
            "from strl.energy.costs import load_profiles\n"
            "assert 'loihi' in load_profiles()  # the package data, read through the installed name\n"
            "print(strl.__file__)")
    where = subprocess.run([py, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=300)
    assert where.returncode == 0, where.stderr
    assert Path(where.stdout.strip()).is_relative_to(venv)  # the wheel's copy, not the source tree
    for name in ("energy", "export", "reports"):
        gone = subprocess.run([py, "-c", f"import {name}"], cwd=cwd, capture_output=True, text=True, timeout=300)
        assert gone.returncode != 0 and "ModuleNotFoundError" in gone.stderr, name
    for cmd in COMMANDS:
        done = subprocess.run([str(venv / "bin" / cmd), "--help"], cwd=cwd, capture_output=True, text=True,
                              timeout=300)
        assert done.returncode == 0 and "usage:" in done.stdout, (cmd, done.stderr[-2000:])
    # a command that does work: a small maze dataset, from the installed package alone
    data = subprocess.run([str(venv / "bin" / "strl-data"), "--mazes", "20", "--cache-dir", str(tmp_path / "cache"),
                           "--format", "json"], cwd=cwd, capture_output=True, text=True, timeout=300)
    assert data.returncode == 0, data.stderr[-2000:]
    assert "\"mazes\": 20" in data.stdout
