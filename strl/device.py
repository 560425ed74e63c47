"""Where a command computes (`--device`) and in what precision (`--precision`).

`resolve_device` turns "cpu" | "cuda" | "auto" into a `torch.device` ("auto": CUDA when torch
sees a GPU, else the CPU) and refuses a CUDA device that is not there with a one-line
`ConfigError`. `autocast` is the context a forward pass (and its loss) runs under: nothing for
"fp32", `torch.autocast(device_type, dtype=torch.bfloat16)` for "bf16" (mixed precision: matrix
products in bf16, weights, optimiser state and reductions such as softmax and the loss in fp32).

"auto" (the commands' default) is bf16 only where the device computes bf16 natively and fp32
everywhere else (`resolve_precision`): a CUDA GPU that torch says supports bf16, or a CPU whose
flags name AVX512-BF16 or AMX-BF16 (`/proc/cpuinfo`; elsewhere torch's own CPU probe). Without
them torch emulates bf16 on the CPU: correct but slower than fp32 (40 steps of the `cpu` preset:
326 s in bf16 against 51-56 s in fp32 on an AVX2-only AMD EPYC), so forcing bf16 there is a loss.
With them a `small` step ran about 3x faster in bf16 on a Xeon with AMX (0.96 s against 3.1 s
per batch of 32 on 2 cores). An explicit "bf16" is still honoured on any CPU (it lets the bf16 path
be tested without a GPU); the library functions' default stays "fp32", whose arithmetic is unchanged.

Devices are a property of a run, never of a checkpoint: checkpoints hold CPU tensors only
(`strl.checkpoint.save_checkpoint`) and load on any device.
"""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext
from pathlib import Path

import torch
from torch import nn

from strl.errors import ConfigError

__all__ = ["DEVICES", "PRECISIONS", "NATIVE_BF16_CPU_FLAGS", "resolve_device", "check_precision", "cpu_flags",
           "native_bf16", "resolve_precision", "autocast", "model_device", "move_batch"]

DEVICES: tuple[str, ...] = ("cpu", "cuda", "auto")
PRECISIONS: tuple[str, ...] = ("auto", "fp32", "bf16")
# /proc/cpuinfo flags of the x86 instructions that compute bf16 products natively (Intel SDM vol. 2: VDPBF16PS,
# TDPBF16PS); without one of them torch converts bf16 to fp32 and back around every product
NATIVE_BF16_CPU_FLAGS: tuple[str, ...] = ("avx512_bf16", "amx_bf16")
CPUINFO = Path("/proc/cpuinfo")


def resolve_device(name: str | torch.device) -> torch.device:
    """The torch device of `--device NAME`: "cpu", "cuda" (or "cuda:N"), or "auto" (CUDA when
    available, else CPU). A CUDA device torch cannot use is a ConfigError, not a CUDA traceback."""
    if isinstance(name, torch.device):
        name = str(name)
    text = str(name).strip().lower()
    if text == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if text == "cpu":
        return torch.device("cpu")
    if text == "cuda" or (text.startswith("cuda:") and text[5:].isdigit()):
        if not torch.cuda.is_available():
            raise ConfigError(f"device {name!r} asked for, but torch sees no CUDA GPU (use --device cpu or auto)")
        device = torch.device(text)
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ConfigError(f"device {name!r} asked for, but torch sees {torch.cuda.device_count()} CUDA GPU(s)")
        return device
    raise ConfigError(f"unknown device {name!r}; choose one of {', '.join(DEVICES)}")


def check_precision(precision: str) -> str:
    """`precision` if it is one of PRECISIONS, else a ConfigError."""
    if precision not in PRECISIONS:
        raise ConfigError(f"unknown precision {precision!r}; choose one of {', '.join(PRECISIONS)}")
    return precision


def cpu_flags(cpuinfo: Path = CPUINFO) -> frozenset[str] | None:
    """The CPU's feature flags as Linux lists them (the first `flags` line of /proc/cpuinfo), or
    None where that file is missing or has none (not Linux, or not x86)."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return None
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "flags":
            return frozenset(value.split())
    return None


def _torch_cpu_bf16() -> bool:
    """torch's own probe (cpuinfo) of AVX512-BF16 or AMX tiles, where /proc/cpuinfo is not there."""
    probes = (getattr(torch.cpu, "_is_avx512_bf16_supported", None), getattr(torch.cpu, "_is_amx_tile_supported", None))
    return any(bool(probe()) for probe in probes if probe is not None)


def native_bf16(device: torch.device | str) -> bool:
    """Whether `device` computes bf16 products natively: a CUDA GPU with bf16 (compute capability
    8.0 and above, as torch reports it), or a CPU with one of NATIVE_BF16_CPU_FLAGS."""
    device = torch.device(device)
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    if device.type != "cpu":
        return False
    flags = cpu_flags()
    if flags is None:
        return _torch_cpu_bf16()
    return any(flag in flags for flag in NATIVE_BF16_CPU_FLAGS)


def resolve_precision(precision: str, device: torch.device | str) -> str:
    """The precision a run computes in: "fp32" or "bf16" as asked, and for "auto" bf16 where the
    device computes it natively (`native_bf16`), else fp32."""
    check_precision(precision)
    if precision != "auto":
        return precision
    return "bf16" if native_bf16(device) else "fp32"


def autocast(device: torch.device | str, precision: str = "fp32") -> AbstractContextManager[object]:
    """The context a forward pass runs under: a no-op for "fp32" (the arithmetic is exactly that
    of code without it), bf16 autocast on the device's type for "bf16" ("auto": `resolve_precision`)."""
    precision = resolve_precision(precision, device)
    if precision == "fp32":
        return nullcontext()
    device_type = torch.device(device).type
    if device_type not in ("cpu", "cuda"):
        raise ConfigError(f"bf16 autocast needs a cpu or cuda device, got {device_type!r}")
    return torch.autocast(device_type, dtype=torch.bfloat16)


def model_device(model: nn.Module) -> torch.device:
    """The device of a model's first parameter (or buffer); the CPU for a model with neither,
    so that inputs are built where the model computes."""
    for tensor in model.parameters():
        return tensor.device
    for tensor in model.buffers():
        return tensor.device
    return torch.device("cpu")


def move_batch(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    """A batch of `strl.trajectories.iter_batches` (CPU tensors) on `device`; on the CPU the very
    same tensors. `non_blocking`: a copy to a GPU may overlap the work queued before it."""
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}
