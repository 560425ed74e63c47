"""The whole STRL with its netx segments run in Lava: `strl-export --to lava CKPT -o DIR`.

`NetxSTRL` is `export.fixed_strl.FixedPointSTRL` (host ops in float, every other spiking layer
in our bit-exact fixed point) whose netx segments (block 0's q/k/v, every MLP: `export.netx`)
run through a segment runner on their netx integers:
  * `lava_runner()`: lava-nc 0.10.0 via lava-dl's netx in the Python 3.10 environment
    (`make lava-env`), one subprocess per segment call (`python -m export.lava.netx_run`).
    Tokens stream back to back, T_s steps each, with the per-token reset recipe
    (`reset_interval=T_s, reset_offset=NETX_RESET_OFFSET`); layer i of token k, micro-step j, is
    read at stream step k T_s + i + 1 + j (tests/test_export_netx.py proves the recipe).
  * `simulator_runner()`: our simulator on the same integers, each token from a fresh state.
Both give the same spikes bit for bit, so the Lava run reproduces the simulator's actions
exactly; against the float model it agrees as the fixed-point path does (its quantisation:
`export.quantize` for the non-netx layers, netx's grid for the segments).
"""

from __future__ import annotations

import json
import os
import subprocess
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from export.fixed_point import run_chain
from export.fixed_strl import FixedPointSTRL
from export.loihi import A_IN_LIMIT
from export.netx import NETX_RESET_OFFSET, NetxSegment, netx_segments, write_netx
from export.quantize import GRADED_VTH, QuantizedSTRL, QuantLayer
from strl.errors import StrlError

__all__ = ["NetxSTRL", "SegmentRunner", "lava_runner", "simulator_runner", "lava_python", "compare_runs"]

ROOT = Path(__file__).resolve().parents[1]
SegmentRunner = Callable[[NetxSegment, np.ndarray], list[np.ndarray]]  # (segment, x (tokens, T_s, n_in)) -> spikes per layer


def simulator_runner() -> SegmentRunner:
    """Our fixed-point simulator: every token from a fresh state, no delays."""

    def run(seg: NetxSegment, x: np.ndarray) -> list[np.ndarray]:
        trace = run_chain([nl.params for nl in seg.layers], x.transpose(1, 0, 2), delay=False)
        return [s.transpose(1, 0, 2).astype(bool) for s in trace.s]  # (tokens, T_s, n) each

    return run


def lava_python() -> Path:
    """The Python 3.10 Lava environment's interpreter ($STRL_LAVA_PYTHON or .venv-lava)."""
    path = Path(os.environ.get("STRL_LAVA_PYTHON", ROOT / ".venv-lava" / "bin" / "python"))
    if not path.is_file():
        raise StrlError(f"no Lava environment at {path} (run `make lava-env`, or set STRL_LAVA_PYTHON)")
    return path


def lava_runner(workdir: Path, python: Path | None = None, timeout: float = 3600) -> SegmentRunner:
    """lava-nc via lava-dl netx: the segment's file and its token stream go to `workdir`, one
    subprocess runs it with the per-token reset recipe, the recorded spikes come back."""
    py = python or lava_python()
    calls = {"n": 0}

    def run(seg: NetxSegment, x: np.ndarray) -> list[np.ndarray]:
        tokens, t_s, n_in = x.shape
        depth = len(seg.layers)
        stream = np.concatenate([x.reshape(tokens * t_s, n_in), np.zeros((depth, n_in), dtype=x.dtype)])  # flush the delays
        calls["n"] += 1
        net = workdir / f"{seg.name}.net"  # the segment's netx file (the same integers on every call)
        stem = f"{calls['n']:03d}-{seg.name}"
        src, dst = workdir / f"{stem}.in.npz", workdir / f"{stem}.out.npz"
        write_netx(seg, net)
        np.savez(src, x=stream.astype(np.int64))
        proc = subprocess.run([str(py), "-m", "export.lava.netx_run", "--reset-interval", str(t_s), "--reset-offset",
                               str(NETX_RESET_OFFSET), str(net), str(src), str(dst)], capture_output=True, text=True, cwd=ROOT,
                              timeout=timeout)
        if proc.returncode != 0:
            last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
            raise StrlError(f"Lava failed on segment {seg.name}: {last}")
        with np.load(dst) as out:
            spikes = [out[f"l{i}_s"][i + 1: i + 1 + tokens * t_s].reshape(tokens, t_s, -1).astype(bool) for i in range(depth)]
        src.unlink(), dst.unlink()  # the streams are large; the netx files stay
        return spikes

    return run


class NetxSTRL(FixedPointSTRL):
    """FixedPointSTRL with the netx segments' layers on their netx integers, run by `runner`."""

    def __init__(self, model: nn.Module, quantized: QuantizedSTRL, runner: SegmentRunner, segments: Iterable[NetxSegment] | None = None,
                 **kwargs: Any) -> None:
        super().__init__(model, quantized, **kwargs)
        self.runner = runner
        self.segments = {s.layers[0].lif: s for s in (segments if segments is not None else netx_segments(model))}
        self._later: dict[str, Tensor] = {}  # spikes of a segment's later layers, computed with its first

    def _lif(self, q: QuantLayer, x: Tensor, linear: nn.Module) -> Tensor:
        if q.lif in self._later:
            out = self._later.pop(q.lif)
            self.spikes[q.lif] = out
            return out
        seg = self.segments.get(q.lif)
        if seg is None:
            return super()._lif(q, x, linear)
        t, b, s = x.shape[:3]
        if seg.input_kind == "spikes":
            a = x.to(torch.int64)
        else:  # the host's current as graded integers, as netx receives them
            current = linear(x).double()
            a = torch.clamp(torch.round(current * (GRADED_VTH / seg.layers[0].theta)), -A_IN_LIMIT, A_IN_LIMIT).to(torch.int64)
        tokens = a.permute(1, 2, 0, 3).reshape(b * s, t, -1).numpy()  # token-major, T_s steps each
        outs = self.runner(seg, tokens)
        for layer, spikes in zip(seg.layers, outs):
            value = torch.from_numpy(spikes).to(torch.float32).reshape(b, s, t, -1).permute(2, 0, 1, 3).contiguous()
            if layer is seg.layers[0]:
                self.spikes[layer.lif] = value
                first = value
            else:
                self._later[layer.lif] = value
        return first


@torch.no_grad()
def compare_runs(model: nn.Module, quantized: QuantizedSTRL, batches: Iterable[dict[str, Tensor]], runners: dict[str, SegmentRunner]
                 ) -> dict[str, Any]:
    """Float model and a NetxSTRL per runner on the same batches: action agreement of each with
    the float model and with each other, accuracy, and the logits' largest difference between runners."""
    names = list(runners)
    stats = {n: {"same_as_float": 0, "correct": 0} for n in names}
    pair = {"same_actions": 0, "max_abs_logit_diff": 0.0}
    tokens = correct_float = 0
    fixed = {n: NetxSTRL(model, quantized, r) for n, r in runners.items()}
    for b in batches:
        args = (b["states"], b["prev_actions"], b["rtg"], b["timesteps"], b["mask"])
        valid = b["mask"]
        ref = model(*args).argmax(-1)
        logits = {n: f(*args) for n, f in fixed.items()}
        for n, lg in logits.items():
            stats[n]["same_as_float"] += int((lg.argmax(-1) == ref)[valid].sum())
            stats[n]["correct"] += int((lg.argmax(-1) == b["actions"])[valid].sum())
        if len(names) > 1:
            a, c = logits[names[0]], logits[names[1]]
            pair["same_actions"] += int((a.argmax(-1) == c.argmax(-1))[valid].sum())
            pair["max_abs_logit_diff"] = max(pair["max_abs_logit_diff"], float((a - c)[valid].abs().max()) if valid.any() else 0.0)
        correct_float += int((ref == b["actions"])[valid].sum())
        tokens += int(valid.sum())
    n_tok = max(tokens, 1)
    out: dict[str, Any] = {"tokens": tokens, "float_accuracy": correct_float / n_tok}
    for n in names:
        out[n] = {"action_agreement_with_float": stats[n]["same_as_float"] / n_tok, "accuracy": stats[n]["correct"] / n_tok}
    if len(names) > 1:
        out[f"{names[0]}_vs_{names[1]}"] = {"action_agreement": pair["same_actions"] / n_tok,
                                            "max_abs_logit_diff": pair["max_abs_logit_diff"]}
    return out


def export_lava(ckpt: Any, out_dir: Path, *, force: bool = False, limit: int | None = 16, split: str | None = None,
                batch_size: int = 64, cache_dir: Path | None = None, with_simulator: bool = True) -> dict[str, Any]:
    """`strl-export --to lava`: run the whole model with its netx segments in Lava on `split`
    (default the held-out one, at most `limit` trajectories), beside our simulator on the same
    integers; write out_dir/lava_run.json (and the netx files Lava ran, under out_dir/lava)."""
    from export.fixed_strl import verify_batches
    from export.output import atomic_output, check_targets
    from export.quantize import quantize_model

    out_dir = Path(out_dir)
    report_path = out_dir / "lava_run.json"
    check_targets([report_path], force)
    py = lava_python()
    model = ckpt.build_model()
    q = quantize_model(model)
    name, split, batches = verify_batches(ckpt, split, limit, batch_size, cache_dir)
    work = out_dir / "lava"
    work.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out_dir, prefix=".lava-") as tmp:
        runners = {"lava": lava_runner(Path(tmp), py)}
        if with_simulator:
            runners["simulator"] = simulator_runner()
        result = compare_runs(model, q, batches, runners)
        for f in Path(tmp).glob("*.net"):  # what Lava ran, kept for inspection
            f.replace(work / f.name)
    summary = {"dataset": name, "split": split, "limit": limit, "reset": {"reset_interval": model.cfg.t_steps,
               "reset_offset": NETX_RESET_OFFSET}, **result}
    with atomic_output(report_path, force) as tmp_path:
        tmp_path.write_text(json.dumps(summary, indent=2) + "\n")
    return {"folder": str(out_dir), "report": str(report_path), **summary}
