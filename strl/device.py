"""Where a command computes (`--device`) and in what precision (`--precision`).

`resolve_device` turns "cpu" | "cuda" | "auto" into a `torch.device` ("auto": CUDA when torch
sees a GPU, else the CPU) and refuses a CUDA device that is not there with a one-line
`ConfigError`. `autocast` is the context a forward pass (and its loss) runs under: nothing for
"fp32", `torch.autocast(device_type, dtype=torch.bfloat16)` for "bf16" (mixed precision: matrix
products in bf16, weights, optimiser state and reductions such as softmax and the loss in fp32).

bf16 is allowed on the CPU too, on purpose: CPU autocast is supported by torch, and on CPUs with
native bf16 (AVX512-BF16 / AMX, e.g. this project's Xeon machines) a `small` training step ran
about 3x faster than fp32 (0.96 s against 3.1 s per batch of 32 on 2 cores); on CPUs without it
torch emulates bf16 and it is slower, but still correct. It also lets the bf16 path be tested
without a GPU. The default everywhere stays "cpu" and "fp32", whose arithmetic is unchanged.

Devices are a property of a run, never of a checkpoint: checkpoints hold CPU tensors only
(`strl.checkpoint.save_checkpoint`) and load on any device.
"""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext

import torch
from torch import nn

from strl.errors import ConfigError

__all__ = ["DEVICES", "PRECISIONS", "resolve_device", "check_precision", "autocast", "model_device", "move_batch"]

DEVICES: tuple[str, ...] = ("cpu", "cuda", "auto")
PRECISIONS: tuple[str, ...] = ("fp32", "bf16")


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


def autocast(device: torch.device | str, precision: str = "fp32") -> AbstractContextManager[object]:
    """The context a forward pass runs under: a no-op for "fp32" (the arithmetic is exactly that
    of code without it), bf16 autocast on the device's type for "bf16"."""
    check_precision(precision)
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
