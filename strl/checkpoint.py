"""The one checkpoint format and its one loader.

A checkpoint is a dict of plain types and tensors: `format_version`, `kind` (strl | dt),
`model_config`, `train_config`, `data_config`, `state_dict`, `normalization`, `metrics`,
`dataset` (plus `resume` state in the rolling `last.pt`). Every tensor in it is a CPU tensor,
whatever device trained the model, so a checkpoint loads anywhere (`Checkpoint.build_model(device)`
moves the model where it is to run). It is written atomically (temp file, then rename) and read
only with `torch.load(..., map_location="cpu", weights_only=True)`, so a pickle that would run
code is refused before anything runs. Anything that is not a checkpoint of ours raises
`CheckpointError` with a one-line message.
"""

from __future__ import annotations

import io
import os
import pickle
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from strl.config import DataConfig, ModelConfig, TrainConfig, config_from_dict, to_dict
from strl.errors import StrlError
from strl.files import atomic_write
from strl.memory import require_memory
from strl.trajectories import Normalization

__all__ = ["FORMAT_VERSION", "Checkpoint", "CheckpointError", "save_checkpoint", "load_checkpoint", "build_model",
           "to_cpu"]

FORMAT_VERSION = 1
_REQUIRED = ("format_version", "kind", "model_config", "train_config", "data_config", "state_dict", "normalization",
             "metrics", "dataset")


class CheckpointError(StrlError, ValueError):
    """A file that is not a readable strl checkpoint of this format version."""


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint with its configs rebuilt."""

    path: Path
    kind: str
    model_config: ModelConfig
    train_config: TrainConfig
    data_config: DataConfig
    state_dict: dict[str, torch.Tensor]
    normalization: Normalization
    metrics: dict[str, Any]
    dataset: dict[str, Any]
    resume: dict[str, Any] | None = None

    def build_model(self, device: torch.device | str = "cpu") -> nn.Module:
        """The model in eval mode with the checkpoint's weights, on `device` (default the CPU)."""
        model = build_model(self.model_config)
        model.load_state_dict(self.state_dict)
        return model.to(device).eval()


def build_model(cfg: ModelConfig) -> nn.Module:
    """The model of cfg's family (`strl.families.FAMILIES` lists them); with `act_bits` or
    `weight_bits` set, its QNN twin: every nn.Linear a `strl.quant.QuantLinear` (whose running
    input range is part of the state_dict, so a checkpoint restores it)."""
    from strl.families import family_of

    model = family_of(cfg).build(cfg)
    if cfg.act_bits is not None or cfg.weight_bits is not None:
        from strl.quant import quantize_linears

        model = quantize_linears(model, cfg.act_bits, cfg.weight_bits)
    return model


def to_cpu(obj: Any) -> Any:
    """obj with every tensor in it (nested dicts, lists, tuples) on the CPU; CPU tensors are kept
    as they are, so a CPU run saves exactly what it saved before."""
    if isinstance(obj, torch.Tensor):
        return obj.cpu()
    if isinstance(obj, dict):
        return {k: to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_cpu(v) for v in obj)
    return obj


def save_checkpoint(
    path: Path,
    model: nn.Module,
    model_config: ModelConfig,
    train_config: TrainConfig,
    data_config: DataConfig,
    normalization: Normalization,
    metrics: dict[str, Any],
    dataset: dict[str, Any],
    resume: dict[str, Any] | None = None,
) -> None:
    blob: dict[str, Any] = {
        "format_version": FORMAT_VERSION,
        "kind": model_config.kind,
        "model_config": to_dict(model_config),
        "train_config": to_dict(train_config),
        "data_config": to_dict(data_config),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "normalization": normalization.to_dict(),
        "metrics": metrics,
        "dataset": dataset,
    }
    if resume is not None:
        blob["resume"] = to_cpu(resume)  # optimiser state lives on the training device
    buf = io.BytesIO()  # serialised in memory first: torch's zip writer reports a full disk as a bare RuntimeError
    torch.save(blob, buf)  # ("unexpected pos ..."); a plain write of the bytes raises OSError ENOSPC, named by path
    atomic_write(path, lambda fh: fh.write(buf.getbuffer()))


# the first bytes of the files a user may give by mistake, and what each is
_MAGIC = ((b"\x89HDF\r\n\x1a\n", "HDF5 (as NIR graphs and netx networks are)"),
          (b"\x93NUMPY", "a NumPy .npy array"))


def _looks_like(path: Path) -> str | None:
    """What a file that torch.save did not write looks like (HDF5, ONNX, text, ...), from its first
    bytes; None for a pickle or a torch archive (what torch refused in it is then the reason)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(4096)
    except OSError:
        return None
    if not head:
        return "an empty file"
    if head.startswith(b"\x80"):  # a pickle (torch's legacy format): not ours to name
        return None
    for magic, what in _MAGIC:
        if head.startswith(magic):
            return what
    if head.startswith(b"PK\x03\x04"):
        return _zip_kind(path)
    if head[0] == 0x08 and 1 <= head[1] <= 0x20 and head[2] in (0x12, 0x1A, 0x3A):  # ONNX ModelProto: ir_version,
        return "ONNX (an exported model)"  # then producer_name, producer_version or graph
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError as exc:  # binary, or text whose 4096th byte falls inside a character
        text = head[: exc.start].decode("utf-8") if exc.start >= len(head) - 3 else None
    if text is None or "\x00" in text:
        return "binary data of no format known here"
    return "JSON text" if text.lstrip().startswith(("{", "[")) else "text"


def _zip_kind(path: Path) -> str | None:
    """A zip that holds no torch archive's data.pkl: a NumPy .npz or another zip (None: torch's)."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
    except (zipfile.BadZipFile, OSError):
        return "a zip archive cut short or damaged (a checkpoint whose writing was interrupted?)"
    if any(n.endswith("data.pkl") for n in names):
        return None
    if names and all(n.endswith(".npy") for n in names):
        return "a NumPy .npz archive"
    return "a zip archive that torch.save did not write"


def _load_failure(path: Path, exc: BaseException) -> str:
    """Why torch.load refused a file, in our words. A file of another kind (HDF5, ONNX, text, an
    .npz) is named for what it looks like. A pickle that needs more than tensors and plain
    containers (a class, a function: code a full unpickle would run) gets our sentence, not
    torch's advice on how such a file "can still be loaded", which is the one thing to avoid."""
    kind = _looks_like(path)
    if kind is not None:
        return f"not a PyTorch checkpoint at all: it looks like {kind}"
    if isinstance(exc, pickle.UnpicklingError) or "weights only load failed" in str(exc).lower():
        return ("it holds Python objects beyond tensors, which only a full unpickle (that can run code) would "
                "build; nothing was run")
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(exc)).strip()  # no terminal colour codes
    return f"{type(exc).__name__}: {text.splitlines()[0][:160]}" if text else type(exc).__name__


def load_checkpoint(path: str | os.PathLike[str]) -> Checkpoint:
    """Load and validate a checkpoint; raise CheckpointError (one line) for anything else."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such file")
    if not path.is_file():
        raise CheckpointError(f"{path}: not a file")
    try:
        with warnings.catch_warnings():  # torch warns about old pickle protocols; the refusal below says it all
            warnings.simplefilter("ignore")
            blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated zip, random bytes, a pickle with code: all refused
        raise CheckpointError(f"{path}: not a strl checkpoint ({_load_failure(path, exc)})") from None
    if not isinstance(blob, dict) or not all(k in blob for k in _REQUIRED):
        raise CheckpointError(f"{path}: not a strl checkpoint (missing keys)")
    if blob["format_version"] != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format {blob['format_version']!r} is not supported "
                              f"(expected {FORMAT_VERSION})")
    if blob["kind"] not in ("strl", "dt"):
        raise CheckpointError(f"{path}: unknown model kind {blob['kind']!r}")
    try:
        ckpt = Checkpoint(
            path=path,
            kind=blob["kind"],
            model_config=config_from_dict(ModelConfig, blob["model_config"]),
            train_config=config_from_dict(TrainConfig, blob["train_config"]),
            data_config=config_from_dict(DataConfig, blob["data_config"]),
            state_dict=blob["state_dict"],
            normalization=Normalization.from_dict(blob["normalization"]),
            metrics=blob["metrics"],
            dataset=blob["dataset"],
            resume=blob.get("resume"),
        )
        _check_sizes(path, ckpt.model_config, ckpt.state_dict)  # before anything is allocated
        build_model(ckpt.model_config).load_state_dict(ckpt.state_dict)
    except CheckpointError:
        raise
    except (TypeError, ValueError, KeyError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: invalid checkpoint contents ({str(exc).splitlines()[0][:160]})") from None
    _check_finite(path, ckpt)
    return ckpt


def _check_sizes(path: Path, cfg: ModelConfig, state_dict: Any) -> None:
    """Refuse a config whose sizes (max_len, d_model, n_layers, ...) do not describe the weights
    the file holds, before any memory is allocated for them (issue 29: a 220 KB checkpoint with
    max_len = 3e7 took 3.9 GB before it was refused). The model is built on torch's meta device
    (shapes, no storage); every tensor it would hold must have the file's shape, and the whole
    must fit this machine's memory (`strl.memory.require_memory`)."""
    if not isinstance(state_dict, dict):
        raise CheckpointError(f"{path}: invalid checkpoint contents (its state_dict is not a dict)")
    if cfg.n_layers > max(len(state_dict), 1):  # every layer holds weights: no meta build of a million blocks
        raise CheckpointError(f"{path}: invalid checkpoint contents (its config's n_layers {cfg.n_layers} does not "
                              f"match its {len(state_dict)} weight tensors)")
    with torch.device("meta"):
        meta = build_model(cfg)
    for key, want in meta.state_dict().items():
        got = state_dict.get(key)
        if torch.is_tensor(got) and tuple(got.shape) != tuple(want.shape):
            raise CheckpointError(f"{path}: invalid checkpoint contents (its config does not match its weights: "
                                  f"{key} is {tuple(want.shape)} by the config, {tuple(got.shape)} in the file)")
    tensors = [*meta.parameters(), *meta.buffers()]
    require_memory(sum(t.numel() * t.element_size() for t in tensors), f"{path}: the model its config describes")


def _check_finite(path: Path, ckpt: Checkpoint) -> None:
    """Refuse NaN or infinite weights and normalisation (they pass every shape check, then poison
    every number computed from them) and a top-level kind the config contradicts."""
    if ckpt.kind != ckpt.model_config.kind:
        raise CheckpointError(f"{path}: its kind {ckpt.kind!r} contradicts its model config's "
                              f"{ckpt.model_config.kind!r}")
    bad = [k for k, v in ckpt.state_dict.items() if torch.is_tensor(v) and v.is_floating_point()
           and not torch.isfinite(v).all()]
    if bad:
        raise CheckpointError(f"{path}: non-finite values (NaN or inf) in "
                              f"{', '.join(bad[:3])}{' ...' if len(bad) > 3 else ''}")
    norm = ckpt.normalization.to_dict()
    if not all(np.isfinite(np.asarray(v, dtype=np.float64)).all() for v in norm.values()
               if isinstance(v, (list, float, int))):
        raise CheckpointError(f"{path}: non-finite values in its state normalisation")
