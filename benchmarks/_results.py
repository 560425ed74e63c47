"""What every benchmark writes beside its numbers: the machine it ran on, and one atomic JSON write.

`machine()` records the facts a reader needs to judge a timing (cores, threads, load, versions,
date, commit); `write_json(path, obj)` writes through `strl.files` (the project's one atomic
write), so a reader never sees half a file. Results go to `benchmarks/results/<name>.json`
by default (`default_path`), the files the README's benchmark tables cite.
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

from strl import files

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"

__all__ = ["machine", "write_json", "default_path", "RESULTS"]


def _version(dist: str) -> str | None:
    mod = sys.modules.get(dist)
    if mod is not None and getattr(mod, "__version__", None):
        return str(mod.__version__)
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.rstrip("\n") if out.returncode == 0 else None


def machine(packages: tuple[str, ...] = ("torch", "numpy", "numba"), **extra: Any) -> dict[str, Any]:
    """CPU count, usable cores, threads, load average, Python and package versions, UTC date, commit."""
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        usable = os.cpu_count()
    torch_mod = sys.modules.get("torch")
    status = _git("status", "--porcelain", "--untracked-files=no")  # tracked files that differ from the commit
    facts: dict[str, Any] = {
        "date_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "cpu_count": os.cpu_count(),
        "usable_cores": usable,
        "load_average_1m_5m_15m": [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None,
        "torch_threads": torch_mod.get_num_threads() if torch_mod is not None else None,
        "omp_num_threads_env": os.environ.get("OMP_NUM_THREADS"),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "packages": {p: _version(p) for p in packages},
        "git_commit": _git("rev-parse", "HEAD"),
        "git_modified_files": None if status is None else [line[3:] for line in status.splitlines()],
        "argv": [Path(sys.argv[0]).name, *sys.argv[1:]],
    }
    facts.update(extra)
    return facts


def default_path(name: str) -> Path:
    return RESULTS / f"{name}.json"


def write_json(path: str | Path, obj: Any) -> Path:
    """Write `obj` as indented JSON, atomically (`strl.files.write_json`); returns the path."""
    files.write_json(path, obj)
    return Path(path)
