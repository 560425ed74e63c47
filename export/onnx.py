"""STRL as one ONNX graph: the whole model, the T_s micro-steps unrolled, the attention mask inside.

    inputs   states (B, S, d_s) float32 (normalised), prev_actions (B, S) int64, rtg (B, S) float32,
             timesteps (B, S) int64, mask (B, S) bool         (batch and sequence length dynamic)
    output   logits (B, S, |A|) float32

The LIF loop over the T_s micro-steps is a Python loop in `strl.lif.LIF`, so tracing unrolls it:
each micro-step is its own Mul/Add/Greater/Cast chain. The spike is `x > 0` cast to float (the
surrogate gradient is a backward-only thing and does not appear). The causal mask is built in
the graph from the sequence length (Trilu), so it holds for any S up to max_len. We use torch's
TorchScript-based exporter (`dynamo=False`), which needs no extra package; opset 17.

`verify` runs onnxruntime and torch on the held-out split (test; val for maze2d) and compares logits on valid tokens:
the contract is max |diff| <= 1e-5 and identical argmax actions.
"""

from __future__ import annotations

import io
import warnings
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from export.output import VerificationError, atomic_output, check_targets
from strl.sources import dataset_for
from strl.trajectories import Normalization, Trajectories, iter_batches

__all__ = ["VerificationError", "OPSET", "INPUT_NAMES", "LOGITS_TOL", "to_onnx_bytes", "export_onnx", "verify_onnx"]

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


def to_onnx_bytes(model: nn.Module) -> bytes:
    """The serialised, checked ONNX model (onnx.checker.check_model with full checks)."""
    import onnx

    model = model.eval()
    buf = io.BytesIO()
    dyn = {name: {0: "batch", 1: "sequence"} for name in INPUT_NAMES}
    dyn["logits"] = {0: "batch", 1: "sequence"}
    with warnings.catch_warnings():  # the TorchScript exporter announces its deprecation; we chose it on purpose
        warnings.simplefilter("ignore")
        torch.onnx.export(_Wrapped(model), _example(model), buf, input_names=list(INPUT_NAMES), output_names=["logits"],
                          dynamic_axes=dyn, opset_version=OPSET, dynamo=False, do_constant_folding=True)
    proto = onnx.load_from_string(buf.getvalue())
    cfg = model.cfg
    proto.doc_string = (f"strl {cfg.kind}: d_model={cfg.d_model} layers={cfg.n_layers} attention={cfg.attention}"
                        + (f" T_s={cfg.t_steps}, micro-steps unrolled" if cfg.kind == "strl" else ""))
    onnx.checker.check_model(proto, full_check=True)
    return proto.SerializeToString()


def _session(data: bytes) -> Any:
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.log_severity_level = 3
    return ort.InferenceSession(data, sess_options=opts, providers=["CPUExecutionProvider"])


@torch.no_grad()
def verify_onnx(data: bytes, model: nn.Module, traj: Trajectories, norm: Normalization, batch_size: int = 64) -> dict[str, Any]:
    """onnxruntime vs torch on trajectories: max |logit diff| and argmax agreement on valid tokens."""
    sess = _session(data)
    model = model.eval()
    max_diff, tokens, same = 0.0, 0, 0
    for b in iter_batches(traj, norm, model.cfg.n_actions, batch_size):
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
                dataset: Any = None) -> dict[str, Any]:
    """`strl-export --to onnx`: write the checked ONNX file; with verify, compare on the held-out split.

    A failed verification raises VerificationError after the file is written, so the caller sees
    both the file and the numbers that failed."""
    out = Path(out)
    check_targets([out], force)
    model = ckpt.build_model()
    data = to_onnx_bytes(model)
    with atomic_output(out, force) as tmp:
        tmp.write_bytes(data)
    summary: dict[str, Any] = {"output": str(out), "bytes": out.stat().st_size, "opset": OPSET,
                               "t_steps_unrolled": model.cfg.t_steps if model.cfg.kind == "strl" else None}
    if verify:
        dataset = dataset_for(ckpt, cache_dir) if dataset is None else dataset
        result = {"verify_split": dataset.held_out, "verify_dataset": dataset.name,
                  **verify_onnx(data, model, dataset.split(dataset.held_out), ckpt.normalization)}
        summary.update(result)
        if not result["verified"]:
            raise VerificationError(f"onnx verification failed: max |logit diff| {result['max_abs_logit_diff']:.3g} "
                             f"(limit {LOGITS_TOL}), argmax agreement {result['argmax_agreement']:.6f}")
    return summary
