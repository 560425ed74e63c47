"""STRL as one ONNX graph: the whole model, the T_s micro-steps unrolled, the attention mask inside.

    inputs   states (B, S, d_s) float32 (normalised), prev_actions (B, S) int64, rtg (B, S) float32,
             timesteps (B, S) int64, mask (B, S) bool         (batch and sequence length dynamic)
    output   logits (B, S, |A|) float32

The LIF loop over the T_s micro-steps is a Python loop in `strl.lif.LIF`, so tracing unrolls it:
each micro-step is its own Mul/Add/Greater/Cast chain. The spike is `x > 0` cast to float (the
surrogate gradient is a backward-only thing and does not appear). The causal mask is built in
the graph from the sequence length (Trilu), so it holds for any S up to max_len. We use torch's
TorchScript-based exporter (`dynamo=False`), which needs no extra package; opset 17.

`verify` runs onnxruntime and torch on the data source's held-out split and compares logits on valid tokens:
the contract is max |diff| <= 1e-5 and identical argmax actions.

The file describes itself (issue 16): `metadata_props` hold the model config, the input
normalisation (states are fed as (s - mean) / std, returns-to-go divided by rtg_scale), T_s,
max_len, the strl version and the source checkpoint's sha256 (`strl.*` keys, `onnx_metadata`).
ONNX has no assertion op, so a sequence longer than max_len fails inside the graph with a shape
error; `run_onnx` checks the length first and says so in one line.
"""

from __future__ import annotations

import hashlib
import io
import json
import warnings
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from strl import __version__
from strl.config import to_dict
from strl.errors import ConfigError
from strl.export.output import VerificationError, atomic_output, check_targets
from strl.sources import dataset_for
from strl.trajectories import Normalization, Trajectories, iter_batches

__all__ = ["VerificationError", "OPSET", "INPUT_NAMES", "LOGITS_TOL", "to_onnx_bytes", "export_onnx",
           "verify_onnx", "onnx_metadata",
           "read_metadata", "run_onnx"]

OPSET = 17
INPUT_NAMES = ("states", "prev_actions", "rtg", "timesteps", "mask")
LOGITS_TOL = 1e-5  # the contract for onnxruntime vs torch


class _Wrapped(nn.Module):
    """The model's forward with positional inputs (ONNX export needs one signature)."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, states: Tensor, prev_actions: Tensor, rtg: Tensor, timesteps: Tensor, mask: Tensor) -> Tensor:
        return self.model(states, prev_actions, rtg, timesteps, mask)


def _example(model: nn.Module, b: int = 2, s: int = 5) -> tuple[Tensor, ...]:
    cfg = model.cfg
    s = min(s, cfg.max_len)
    return (torch.zeros(b, s, cfg.state_dim), torch.full((b, s), cfg.n_actions, dtype=torch.long),
            torch.zeros(b, s), torch.arange(s).expand(b, s).clone(), torch.ones(b, s, dtype=torch.bool))


def onnx_metadata(ckpt: Any) -> dict[str, str]:
    """What a reader needs to feed the graph and trace it back: `strl.*` metadata_props."""
    cfg = ckpt.model_config
    digest = hashlib.sha256(Path(ckpt.path).read_bytes()).hexdigest() if Path(ckpt.path).is_file() else ""
    return {
        "strl.version": __version__, "strl.kind": cfg.kind,
        "strl.model_config": json.dumps(to_dict(cfg), sort_keys=True),
        "strl.normalization": json.dumps(ckpt.normalization.to_dict(), sort_keys=True),
        "strl.inputs": "states: (s - mean) / std of strl.normalization; rtg: G / rtg_scale; prev_actions: a_{t-1}, "
                       f"{cfg.n_actions} at t = 0; timesteps: t; mask: valid steps",
        "strl.t_steps": str(cfg.t_steps if cfg.kind == "strl" else 1), "strl.max_len": str(cfg.max_len),
        "strl.checkpoint_sha256": digest,
    }


def read_metadata(data: bytes) -> dict[str, str]:
    """The `strl.*` metadata_props of a serialised ONNX model."""
    import onnx

    return {p.key: p.value for p in onnx.load_from_string(data).metadata_props if p.key.startswith("strl.")}


def run_onnx(data: bytes, inputs: dict[str, Any]) -> Any:
    """Logits from onnxruntime, refusing in one line a sequence longer than the file's max_len."""
    meta = read_metadata(data)
    s = inputs["states"].shape[1]
    if "strl.max_len" in meta and s > int(meta["strl.max_len"]):
        raise ConfigError(f"sequence length {s} exceeds the model's max_len {meta['strl.max_len']}; feed the last "
                          f"{meta['strl.max_len']} steps (a sliding window)")
    (logits,) = _session(data).run(["logits"], inputs)
    return logits


def to_onnx_bytes(model: nn.Module, metadata: dict[str, str] | None = None) -> bytes:
    """The serialised, checked ONNX model (onnx.checker.check_model with full checks), with
    `metadata` as metadata_props."""
    import onnx

    model = model.eval()
    buf = io.BytesIO()
    dyn = {name: {0: "batch", 1: "sequence"} for name in INPUT_NAMES}
    dyn["logits"] = {0: "batch", 1: "sequence"}
    with warnings.catch_warnings():  # the TorchScript exporter announces its deprecation; we chose it on purpose
        warnings.simplefilter("ignore")
        # the wrapper in eval mode: the exporter restores the mode it found, and a wrapper left in train mode
        # would put the model back into training (BatchNorm on batch statistics) after the export
        torch.onnx.export(_Wrapped(model).eval(), _example(model), buf, input_names=list(INPUT_NAMES),
                          output_names=["logits"],
                          dynamic_axes=dyn, opset_version=OPSET, dynamo=False, do_constant_folding=True)
    proto = onnx.load_from_string(buf.getvalue())
    cfg = model.cfg
    proto.doc_string = (f"strl {cfg.kind}: d_model={cfg.d_model} layers={cfg.n_layers} attention={cfg.attention}"
                        + (f" T_s={cfg.t_steps}, micro-steps unrolled" if cfg.kind == "strl" else ""))
    for key, value in (metadata or {}).items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(proto, full_check=True)
    return proto.SerializeToString()


def _session(data: bytes) -> Any:
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.log_severity_level = 3
    return ort.InferenceSession(data, sess_options=opts, providers=["CPUExecutionProvider"])


@torch.no_grad()
def verify_onnx(data: bytes, model: nn.Module, traj: Trajectories, norm: Normalization,
                batch_size: int = 64, progress: bool = False) -> dict[str, Any]:
    """onnxruntime vs torch on trajectories: max |logit diff| and argmax agreement on valid tokens
    (`progress`: a bar over the batches, strl.progress)."""
    from strl.progress import bar

    sess = _session(data)
    model = model.eval()
    max_diff, tokens, same = 0.0, 0, 0
    batches = iter_batches(traj, norm, model.cfg.n_actions, batch_size)
    for b in bar(batches, total=-(-len(traj) // batch_size), desc="verify onnx", unit="batch", enabled=progress):
        ref = model(*(b[k] for k in INPUT_NAMES))
        (got,) = sess.run(["logits"], {k: b[k].numpy() for k in INPUT_NAMES})
        got = torch.from_numpy(got)
        m = b["mask"]
        max_diff = max(max_diff, float((got[m] - ref[m]).abs().max())) if m.any() else max_diff
        tokens += int(m.sum())
        same += int((got.argmax(-1) == ref.argmax(-1))[m].sum())
    return {"verify_trajectories": len(traj), "verify_tokens": tokens, "max_abs_logit_diff": max_diff,
            "argmax_agreement": same / max(tokens, 1),
            "verified": bool(max_diff <= LOGITS_TOL and same == tokens)}


def export_onnx(ckpt: Any, out: Path, force: bool = False, verify: bool = False, cache_dir: Path | None = None,
                dataset: Any = None, progress: bool = False) -> dict[str, Any]:
    """`strl-export --to onnx`: write the checked ONNX file; with verify, compare on the held-out split
    (`progress`: a bar over its batches).

    A failed verification raises VerificationError after the file is written, so the caller sees
    both the file and the numbers that failed."""
    out = Path(out)
    check_targets([out], force)
    model = ckpt.build_model()
    data = to_onnx_bytes(model, onnx_metadata(ckpt))
    with atomic_output(out, force) as tmp:
        tmp.write_bytes(data)
    summary: dict[str, Any] = {"output": str(out), "bytes": out.stat().st_size, "opset": OPSET,
                               "t_steps_unrolled": model.cfg.t_steps if model.cfg.kind == "strl" else None}
    if verify:
        dataset = dataset_for(ckpt, cache_dir) if dataset is None else dataset
        result = {"verify_split": dataset.held_out, "verify_dataset": dataset.name,
                  **verify_onnx(data, model, dataset.split(dataset.held_out), ckpt.normalization,
                                progress=progress)}
        summary.update(result)
        if not result["verified"]:
            raise VerificationError(f"onnx verification failed: max |logit diff| {result['max_abs_logit_diff']:.3g} "
                             f"(limit {LOGITS_TOL}), argmax agreement {result['argmax_agreement']:.6f}")
    return summary
