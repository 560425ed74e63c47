"""What every benchmark writes beside its numbers: the machine it ran on, and one atomic JSON write.

`machine()` records the facts a reader needs to judge a timing (cores, threads, load, versions,
date, commit, and under "cpu" the CPU model, its vector and bf16 flags and the BLAS torch calls:
the same ratio moves with the CPU, so a figure holds only with the machine it was measured on);
`write_json(path, obj)` writes through `strl.files` (the project's one atomic write), so a reader
never sees half a file. Results go to `benchmarks/results/<name>.json` by default (`default_path`),
the files the docs' benchmark tables cite (docs/speed.md, energy.md, deploying.md).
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
from strl.device import cpu_flags, native_bf16

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"

__all__ = ["machine", "cpu_facts", "write_json", "default_path", "RESULTS", "CPU_FLAGS"]

# the x86 flags that decide a kernel's speed here: vector width (AVX2 256-bit, AVX-512), integer dot products
# (VNNI) and native bf16 (AVX512-BF16, AMX); Intel SDM vol. 1 ch. 15-18, as Linux names them in /proc/cpuinfo
CPU_FLAGS: tuple[str, ...] = ("avx2", "fma", "avx512f", "avx512bw", "avx512vl", "avx512_vnni", "avx512_bf16",
                              "avx512_fp16", "amx_tile", "amx_bf16", "amx_int8")
_BLAS_KEYS = ("BLAS_INFO", "LAPACK_INFO", "USE_MKL", "USE_MKLDNN", "USE_OPENMP")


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


def _cpuinfo_field(key: str) -> str | None:
    """The first `key : value` of /proc/cpuinfo (None off Linux): a KVM guest's model name may be only
    "AMD EPYC", so its family and model numbers (AMD: family 25 is Zen 3 and Zen 4) are recorded too."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return None
    for line in text.splitlines():
        name, _, value = line.partition(":")
        if name.strip() == key:
            return value.strip()
    return None


def cpu_facts() -> dict[str, Any]:
    """The CPU model, which of CPU_FLAGS it has, torch's CPU capability (the widest vector ISA its
    kernels dispatch to), whether bf16 is native (`strl.device.native_bf16`), and the BLAS and
    oneDNN builds torch calls (from `torch.__config__.show()`)."""
    import numpy as np
    import torch

    flags = cpu_flags()
    shown = torch.__config__.show()
    settings = dict(item.strip().split("=", 1) for item in shown.split("Build settings:", 1)[-1].split(",")
                    if "=" in item)
    libs = [line.strip(" -") for line in shown.splitlines() if "Math Kernel Library" in line or "MKL-DNN" in line
            or "OpenBLAS" in line or "oneDNN" in line]
    numpy_blas = None
    try:
        numpy_blas = {k: v.get("name") for k, v in np.show_config(mode="dicts")["Build Dependencies"].items()
                      if k in ("blas", "lapack")}
    except (TypeError, KeyError, AttributeError):  # numpy < 1.26 prints only
        pass
    return {"model": _cpuinfo_field("model name") or platform.processor() or None,
            "vendor": _cpuinfo_field("vendor_id"), "family": _cpuinfo_field("cpu family"),
            "model_number": _cpuinfo_field("model"),
            "flags": None if flags is None else {f: f in flags for f in CPU_FLAGS},
            "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "native_bf16": native_bf16("cpu"),
            "torch_blas": {k: settings.get(k) for k in _BLAS_KEYS}, "torch_libraries": libs,
            "numpy_blas": numpy_blas}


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
        "cpu": cpu_facts(),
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
