"""The whole model with every LIF run in Lava: `strl-export --to lava CKPT -o DIR`.

Each family's Lava run (the `lava` entry of `strl.export.loihi.families.FIXED_POINT`: for the paper's STRL
`strl.export.loihi.fixed_paper.NetxSTRL`) is its fixed-point forward pass (host ops in float) with every
LIF in a netx segment (`strl.export.loihi.netx.netx_segments`, read from the family's layer graph;
graded-input ones included), routed by `strl.export.loihi.router.SegmentRouter` to a segment runner on
their netx integers:
  * `lava_runner()`: lava-nc 0.10.0 via lava-dl's netx in the Python 3.10 environment
    (`make lava-env`), one subprocess per segment call (`python -m strl.export.loihi.lava.netx_run`).
    Tokens stream back to back, T_s steps each, with the per-token reset recipe
    (`reset_interval=T_s, reset_offset=NETX_RESET_OFFSET`); layer i of token k, micro-step j, is
    read at stream step k T_s + i + 1 + j (tests/test_export_netx.py proves the recipe).
  * `simulator_runner()`: our simulator on the same integers, each token from a fresh state.
Both give the same spikes bit for bit, so the Lava run reproduces the simulator's logits
exactly; against the float model it agrees as the fixed-point path does (its quantisation:
the fixed-point model's for graded-input LIFs, netx's grid for spike-fed Dense layers). What
stays outside Lava: the host ops, and in a membrane-stream family the stream's sums of the
o_proj / fc2 Dense currents (our bit-exact Dense; a netx file is a chain, and a stream
population reads several Dense layers). `lava_run.json` records `lif_layers_in_lava` (the LIFs
whose spikes came from lava-nc in this run) beside `lif_layers_total` (the family's graph).
"""

from __future__ import annotations

import json
import os
import subprocess
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from strl.errors import StrlError
from strl.export.loihi.families import FixedPointFamily, fixed_point_family
from strl.export.loihi.fixed_paper import NetxSTRL
from strl.export.loihi.fixed_point import run_chain
from strl.export.loihi.netx import NETX_RESET_OFFSET, NetxSegment, netx_segments, write_netx
from strl.export.loihi.router import SegmentRouter, SegmentRunner
from strl.families import family_of

__all__ = ["SegmentRouter", "NetxSTRL", "lava_model", "SegmentRunner", "lava_runner", "simulator_runner",
           "lava_python", "compare_runs", "export_lava"]

ROOT = Path(__file__).resolve().parents[2]  # the project root in a source checkout (where .venv-lava is)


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
        raise StrlError(f"no Lava environment at {path} (run `make lava-env`, or set STRL_LAVA_PYTHON to a "
                        "Python 3.10 with lava-nc, lava-dl and this package installed with --no-deps)")
    return path


def lava_runner(workdir: Path, python: Path | None = None, timeout: float = 3600) -> SegmentRunner:
    """lava-nc via lava-dl netx: the segment's file and its token stream go to `workdir`, one
    subprocess runs it with the per-token reset recipe, the recorded spikes come back."""
    py = python or lava_python()
    workdir = Path(workdir).absolute()  # the subprocess runs in the repository, not in the caller's folder
    calls = {"n": 0}

    def run(seg: NetxSegment, x: np.ndarray) -> list[np.ndarray]:
        tokens, t_s, n_in = x.shape
        depth = len(seg.layers)
        # flush the delays
        stream = np.concatenate([x.reshape(tokens * t_s, n_in), np.zeros((depth, n_in), dtype=x.dtype)])
        calls["n"] += 1
        net = workdir / f"{seg.name}.net"  # the segment's netx file (the same integers on every call)
        stem = f"{calls['n']:03d}-{seg.name}"
        src, dst = workdir / f"{stem}.in.npz", workdir / f"{stem}.out.npz"
        write_netx(seg, net)
        np.savez(src, x=stream.astype(np.int64))
        proc = subprocess.run([str(py), "-m", "strl.export.loihi.lava.netx_run", "--reset-interval",
                               str(t_s), "--reset-offset",
                               str(NETX_RESET_OFFSET), str(net), str(src), str(dst)],
                              capture_output=True, text=True, cwd=ROOT,
                              timeout=timeout)
        if proc.returncode != 0:
            last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
            raise StrlError(f"Lava failed on segment {seg.name}: {last}")
        with np.load(dst) as out:
            spikes = [out[f"l{i}_s"][i + 1: i + 1 + tokens * t_s].reshape(tokens, t_s, -1).astype(bool)
                      for i in range(depth)]
        src.unlink(), dst.unlink()  # the streams are large; the netx files stay
        return spikes

    return run


def lava_model(model: nn.Module, quantized: Any, runner: SegmentRunner,
               segments: Iterable[NetxSegment] | None = None) -> Any:
    """The fixed-point forward pass of a model's family with its netx segments (default: all of
    them, `netx_segments`) run by `runner` (the family's `lava` entry in `FIXED_POINT`)."""
    entry = _lava_entry(model.cfg)
    return entry.lava(model, quantized, runner, segments if segments is not None else netx_segments(model, quantized))


def _lava_entry(cfg: Any, where: str = "") -> FixedPointFamily:
    """cfg's `FixedPointFamily`; a family without a Lava run is refused in one line (prefixed by `where`)."""
    entry = fixed_point_family(cfg)
    if entry.lava is None:
        raise StrlError(f"{where}the {family_of(cfg).label} has no Lava run")
    return entry


@torch.no_grad()
def compare_runs(model: nn.Module, quantized: Any, batches: Iterable[dict[str, Tensor]],
                 runners: dict[str, SegmentRunner],
                 segments: list[NetxSegment] | None = None) -> dict[str, Any]:
    """Float model and the Lava-run model per runner on the same batches: action agreement of each with
    the float model and with each other, accuracy, and the logits' largest difference between runners."""
    names = list(runners)
    stats = {n: {"same_as_float": 0, "correct": 0, "spikes": 0} for n in names}
    pair = {"same_actions": 0, "max_abs_logit_diff": 0.0}
    tokens = correct_float = 0
    segs = segments if segments is not None else netx_segments(model, quantized)
    fixed = {n: lava_model(model, quantized, r, segs) for n, r in runners.items()}
    for b in batches:
        args = (b["states"], b["prev_actions"], b["rtg"], b["timesteps"], b["mask"])
        valid = b["mask"]
        ref = model(*args).argmax(-1)
        logits = {n: f(*args) for n, f in fixed.items()}
        for n, lg in logits.items():
            stats[n]["same_as_float"] += int((lg.argmax(-1) == ref)[valid].sum())
            stats[n]["correct"] += int((lg.argmax(-1) == b["actions"])[valid].sum())
            stats[n]["spikes"] += int(sum(float(sp.sum()) for sp in fixed[n].spikes.values()))  # padding included
        if len(names) > 1:
            a, c = logits[names[0]], logits[names[1]]
            pair["same_actions"] += int((a.argmax(-1) == c.argmax(-1))[valid].sum())
            pair["max_abs_logit_diff"] = max(pair["max_abs_logit_diff"], float((a - c)[valid].abs().max())
                                             if valid.any() else 0.0)
        correct_float += int((ref == b["actions"])[valid].sum())
        tokens += int(valid.sum())
    n_tok = max(tokens, 1)
    out: dict[str, Any] = {"tokens": tokens, "float_accuracy": correct_float / n_tok}
    for n in names:
        out[n] = {"action_agreement_with_float": stats[n]["same_as_float"] / n_tok,
                  "accuracy": stats[n]["correct"] / n_tok,
                  "lif_layers_run": len(fixed[n].router.ran), "spikes": stats[n]["spikes"]}
    if len(names) > 1:
        out[f"{names[0]}_vs_{names[1]}"] = {"action_agreement": pair["same_actions"] / n_tok,
                                            "max_abs_logit_diff": pair["max_abs_logit_diff"]}
    return out


def export_lava(ckpt: Any, out_dir: Path, *, force: bool = False, limit: int | None = 16, split: str | None = None,
                batch_size: int = 64, cache_dir: Path | None = None, with_simulator: bool = True) -> dict[str, Any]:
    """`strl-export --to lava`: run the whole model with its netx segments in Lava on `split`
    (default the held-out one, at most `limit` trajectories), beside our simulator on the same
    integers; write out_dir/lava_run.json (and the netx files Lava ran, under out_dir/lava)."""
    from strl.export.loihi.fixed_strl import verify_batches
    from strl.export.output import atomic_output, check_targets

    out_dir = Path(out_dir)
    report_path = out_dir / "lava_run.json"
    check_targets([report_path], force)
    py = lava_python()
    model = ckpt.build_model()
    fam = family_of(model.cfg)
    q = _lava_entry(model.cfg, f"{ckpt.path}: ").quantize(model)
    segs = netx_segments(model, q)
    name, split, batches = verify_batches(ckpt, split, limit, batch_size, cache_dir)
    work = out_dir / "lava"
    work.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out_dir, prefix=".lava-") as tmp:
        runners = {"lava": lava_runner(Path(tmp), py)}
        if with_simulator:
            runners["simulator"] = simulator_runner()
        result = compare_runs(model, q, batches, runners, segs)
        for f in Path(tmp).glob("*.net"):  # what Lava ran, kept for inspection
            f.replace(work / f.name)
    lifs = [la.name for la in fam.layers(model.cfg) if la.op == "lif"]
    summary = {"dataset": name, "split": split, "limit": limit, "family": fam.name,
               "reset": {"reset_interval": model.cfg.t_steps, "reset_offset": NETX_RESET_OFFSET},
               "lif_layers_in_lava": result["lava"]["lif_layers_run"], "lif_layers_total": len(lifs),
               "segments": [{"name": s.name, "input": s.input_kind, "source": s.source,
                             "lifs": [nl.lif for nl in s.layers]}
                            for s in segs], **result}
    with atomic_output(report_path, force) as tmp_path:
        tmp_path.write_text(json.dumps(summary, indent=2) + "\n")
    return {"folder": str(out_dir), "report": str(report_path), **summary}
