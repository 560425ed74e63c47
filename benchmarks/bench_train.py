"""Training-step speed and memory of STRL, as ratios against two peers in the same run (issue 12).

    .venv/bin/python benchmarks/bench_train.py [--presets tiny small] [--batch 32] [--seq 100]
        [--steps 5] [--repeats 3] [--threads 2] [--json benchmarks/results/train.json]

One optimiser step = forward, masked cross-entropy, backward, gradient clipping, AdamW, on a
random batch of B sequences of length S (all positions valid). Three builds of the same network,
each run in its own fresh process so that its peak memory is its own:
  strl          the project's LIF with the compiled kernel (`set_lif_kernel(model, "compiled")`:
                one autograd node over the T_s micro-steps, forward and backward compiled)
  strl-fused    the whole step compiled (`set_step_kernel(model, "fused")`, `strl-train --step-kernel
                fused`): one TorchInductor graph over forward and backward, attention through
                scaled_dot_product_attention, the LIF loops fused inside it; equal to fp32 rounding
  eager         the eager kernel (a Python loop of autograd ops per micro-step: the reference
                the tests compare with, and all the project had before)
  strl-bf16     the compiled kernel under bf16 autocast (`strl-train --precision bf16`): mixed
                precision, so NOT the same arithmetic; its distance from fp32 is recorded, and
                its speed needs native bf16 (AVX512-BF16 / AMX; these Xeons have both)
  spikingjelly  every LIF replaced by SpikingJelly's multi-step `LIFNode` (step_mode="m",
                torch backend, decay_input=False, tau = 1 / (1 - alpha), hard reset to 0,
                Sigmoid surrogate of the same slope, detach_reset=False): the same neuron
Before timing, each build's first-step loss and gradients are checked equal to the project's
(bit for bit for the eager kernel; SpikingJelly's to float rounding), so the ratios compare the
same arithmetic. Time: the best of `--repeats` rounds of `--steps` steps after one warm-up step, over `--passes`
fresh processes per build run in turn (A B C D A B C D), so that a slow spell of this shared
machine does not land on one build only; every pass's time is kept in the file.
FLOP fraction: the matrix-product FLOPs of one step (torch.utils.flop_counter) over the
compiled step's time, against the machine's own 2048^2 fp32 matmul rate measured in the same
worker process (issue 12's `train_flop_fraction_of_matmul`).
Memory: the process's peak RSS (for `strl` it includes TorchInductor's compilation, which the
first step pays), and its growth during the timed steps.
Needs `spikingjelly` (install with --no-deps, plus loguru); without it that row is skipped.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import torch
from torch import nn

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))  # _results

from _results import default_path, machine, write_json  # noqa: E402

from strl.checkpoint import build_model  # noqa: E402
from strl.config import run_config  # noqa: E402
from strl.device import autocast  # noqa: E402
from strl.evaluate import masked_loss_and_correct  # noqa: E402
from strl.lif import LIF, set_lif_kernel  # noqa: E402
from strl.model import set_step_kernel  # noqa: E402

VARIANTS = ("strl", "eager", "spikingjelly", "strl-bf16", "strl-fused")


class _SpikingJellyLIF(nn.Module):
    """SpikingJelly's multi-step LIFNode in place of one of our LIFs (state reset every call)."""

    def __init__(self, lif: LIF) -> None:
        super().__init__()
        from spikingjelly.activation_based import neuron, surrogate

        if lif.surrogate != "sigmoid":
            raise ValueError("the SpikingJelly build maps the sigmoid surrogate only")
        self.node = neuron.LIFNode(tau=1.0 / (1.0 - lif.alpha), decay_input=False, v_threshold=lif.theta, v_reset=0.0,
                                   surrogate_function=surrogate.Sigmoid(alpha=lif.slope),
                                   detach_reset=False, step_mode="m")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.node.reset()
        return self.node(x)


def _precision(variant: str) -> str:
    return "bf16" if variant.endswith("bf16") else "fp32"


def build(preset: str, variant: str) -> nn.Module:
    """The preset's causal STRL with its LIFs as the variant implements them (seed 0)."""
    torch.manual_seed(0)
    model = build_model(run_config(preset).model)
    if variant in ("strl", "strl-bf16"):
        set_lif_kernel(model, "compiled")
    for name, mod in list(model.named_modules()):
        if isinstance(mod, LIF) and variant == "spikingjelly":
            parent, _, child = name.rpartition(".")
            setattr(model.get_submodule(parent) if parent else model, child, _SpikingJellyLIF(mod))
    return set_step_kernel(model, "fused") if variant == "strl-fused" else model


def batch(cfg, b: int, s: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    return {"states": torch.randn(b, s, cfg.state_dim, generator=g),
            "prev_actions": torch.randint(0, cfg.n_actions + 1, (b, s), generator=g),
            "rtg": torch.randn(b, s, generator=g), "timesteps": torch.arange(s).expand(b, s).clone(),
            "mask": torch.ones(b, s, dtype=torch.bool), "actions": torch.randint(0, cfg.n_actions, (b, s), generator=g)}


def step(model: nn.Module, opt: torch.optim.Optimizer, bt: dict[str, torch.Tensor], precision: str = "fp32") -> float:
    with autocast("cpu", precision):
        loss, _ = masked_loss_and_correct(model(bt["states"], bt["prev_actions"], bt["rtg"],
                                                bt["timesteps"], bt["mask"]),
                                          bt["actions"], bt["mask"])
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    opt.step()
    return float(loss.detach())


def _grads(preset: str, variant: str, bt: dict[str, torch.Tensor]) -> tuple[float, list[torch.Tensor]]:
    model = build(preset, variant)
    with autocast("cpu", _precision(variant)):
        loss, _ = masked_loss_and_correct(model(bt["states"], bt["prev_actions"], bt["rtg"],
                                                bt["timesteps"], bt["mask"]),
                                          bt["actions"], bt["mask"])
    loss.backward()
    return float(loss.detach()), [p.grad.clone() for p in model.parameters() if p.grad is not None]


def check_same(preset: str, variant: str, b: int, s: int) -> dict:
    """The variant's first loss and gradients against the project's LIF."""
    bt = batch(run_config(preset).model, b, s)
    l0, g0 = _grads(preset, "strl", bt)
    l1, g1 = _grads(preset, variant, bt)
    diff = max(float((a - c).abs().max()) for a, c in zip(g0, g1))
    exact = l0 == l1 and all(torch.equal(a, c) for a, c in zip(g0, g1))
    if variant == "eager" and not exact:
        raise AssertionError(f"{preset}: the eager LIF's gradients differ from the compiled one's (max {diff:.3g})")
    if variant == "strl-bf16":  # mixed precision: not the same arithmetic; say how far it is, do not pretend
        scale = max(float(a.abs().max()) for a in g0)
        return {"loss_equal": l0 == l1, "loss_abs_diff": abs(l0 - l1), "grads_bit_identical": exact,
                "max_abs_grad_diff": diff, "max_abs_grad_diff_relative": diff / scale}
    if diff > 1e-4 * max(float(a.abs().max()) for a in g0):
        raise AssertionError(f"{preset}: {variant}'s gradients differ from strl's by {diff:.3g}")
    return {"loss_equal": l0 == l1, "grads_bit_identical": exact, "max_abs_grad_diff": diff}


def worker(preset: str, variant: str, b: int, s: int, steps: int, repeats: int, threads: int) -> dict:
    """Run in a fresh process: time `repeats` rounds of `steps` steps; peak RSS above the start."""
    torch.set_num_threads(threads)
    model = build(preset, variant)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-4)
    bt = batch(run_config(preset).model, b, s)
    precision = _precision(variant)
    t0 = time.perf_counter()
    step(model, opt, bt, precision)  # warm-up (allocator, AdamW state, compilation)
    first = time.perf_counter() - t0
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    rounds = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            step(model, opt, bt, precision)
        rounds.append((time.perf_counter() - t0) / steps)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    out = {"seconds_per_step": min(rounds), "rounds": rounds, "first_step_seconds": first, "peak_rss_mb": peak / 1024,
           "rss_growth_mb": (peak - rss0) / 1024,
           "profile_self_cpu_share": profile_shares(model, opt, bt, steps, precision)}
    if variant in ("strl", "strl-fused"):
        flops = step_flops(preset, bt)
        dense = matmul_flops_per_second()
        out.update({"flops_per_step": flops, "achieved_gflops": flops / min(rounds) / 1e9,
                    "matmul_2048_gflops": dense / 1e9,
                    "train_flop_fraction_of_matmul": flops / min(rounds) / dense})
    return out


def step_flops(preset: str, bt: dict[str, torch.Tensor]) -> int:
    """Matrix-product FLOPs of one step, forward and backward (torch.utils.flop_counter, on the
    eager build: the same products; elementwise work is not counted, as is the convention)."""
    from torch.utils.flop_counter import FlopCounterMode

    model = build(preset, "eager")
    with FlopCounterMode(display=False) as counter:
        loss, _ = masked_loss_and_correct(model(bt["states"], bt["prev_actions"], bt["rtg"],
                                                bt["timesteps"], bt["mask"]),
                                          bt["actions"], bt["mask"])
        loss.backward()
    return int(counter.get_total_flops())


def matmul_flops_per_second(n: int = 2048, repeats: int = 5) -> float:
    """This machine's dense fp32 matmul rate, n x n by n x n, best of `repeats` (same threads)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b  # warm-up
    best = min(_timed(lambda: a @ b) for _ in range(repeats))
    return 2 * n**3 / best


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _op(key: str) -> str:
    return "compiled LIF kernels" if key.startswith("## Call CompiledFxGraph") else key


def profile_shares(model: nn.Module, opt: torch.optim.Optimizer, bt: dict[str, torch.Tensor], steps: int,
                   precision: str = "fp32") -> dict[str, float]:
    """Share of self CPU time per op over `steps` steps (torch.profiler), the top 12: what bounds a step."""
    from torch.profiler import profile

    with profile() as prof:
        for _ in range(steps):
            step(model, opt, bt, precision)
    shares: dict[str, float] = {}
    for e in prof.key_averages():
        shares[_op(e.key)] = shares.get(_op(e.key), 0.0) + e.self_cpu_time_total
    total = sum(shares.values()) or 1.0
    return {k: round(v / total, 4) for k, v in sorted(shares.items(), key=lambda kv: -kv[1])[:12]}


def _spawn(preset: str, variant: str, args: argparse.Namespace) -> dict:
    cmd = [sys.executable, __file__, "--worker", preset, variant, "--batch", str(args.batch), "--seq", str(args.seq),
           "--steps", str(args.steps), "--repeats", str(args.repeats), "--threads", str(args.threads)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=3600)
    if out.returncode != 0:
        raise RuntimeError(f"{preset}/{variant} failed: {out.stderr.strip().splitlines()[-1:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _have_spikingjelly() -> bool:
    try:
        import spikingjelly.activation_based.neuron  # noqa: F401
    except ImportError:
        return False
    return True


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", nargs="+", default=["tiny", "small"])
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--seq", type=int, default=100)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--passes", type=int, default=2, help="fresh processes per variant, interleaved; the best is kept")
    p.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS),
                   help="the builds to run (default: all; strl, the ratios' base, is always run)")
    p.add_argument("--json", type=Path, default=default_path("train"))
    p.add_argument("--worker", nargs=2, metavar=("PRESET", "VARIANT"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(*args.worker, args.batch, args.seq, args.steps, args.repeats, args.threads)))
        return 0
    variants = [v for v in VARIANTS if (v == "strl" or v in args.variants) and (v != "spikingjelly"
                                                                               or _have_spikingjelly())]
    rows = {}
    for preset in args.presets:
        row: dict = {}
        # the variants in turn, `passes` times: a slow spell of the machine hits all of them
        for _ in range(args.passes):
            for v in variants:
                run = _spawn(preset, v, args)
                if v not in row or run["seconds_per_step"] < row[v]["seconds_per_step"]:
                    row[v] = {**run, "passes_seconds_per_step": [*row.get(v, {}).get("passes_seconds_per_step", []),
                                                                 run["seconds_per_step"]]}
                else:
                    row[v]["passes_seconds_per_step"].append(run["seconds_per_step"])
        for v in variants[1:]:
            row[v]["same_as_strl"] = check_same(preset, v, min(args.batch, 8), min(args.seq, 50))
        for ours in (x for x in ("strl", "strl-bf16", "strl-fused") if x in row):
            prefix = {"strl": "", "strl-bf16": "bf16_", "strl-fused": "fused_"}[ours]
            for v in (x for x in ("eager", "spikingjelly", "strl") if x in row and x != ours):
                row[f"{prefix}train_step_speedup_vs_{v}"] = row[v]["seconds_per_step"] / row[ours]["seconds_per_step"]
                row[f"{prefix}peak_rss_ratio_vs_{v}"] = row[ours]["peak_rss_mb"] / row[v]["peak_rss_mb"]
        rows[preset] = row
        ratios = ", ".join(f"{k} {v:.2f}x" for k, v in row.items() if "train_step" in k)
        fracs = ", ".join(f"{v} {row[v]['train_flop_fraction_of_matmul']:.1%}" for v in ("strl", "strl-fused")
                          if v in row)
        print(f"{preset}: strl {row['strl']['seconds_per_step'] * 1e3:.1f} ms/step; {ratios}; "
              f"of matmul FLOP/s: {fracs}")
    out = {"schema_version": 1, "benchmark": "bench_train", "machine": machine(("torch", "numpy", "spikingjelly")),
           "settings": {"batch": args.batch, "seq": args.seq, "steps": args.steps, "repeats": args.repeats,
                        "threads": args.threads, "variants": variants,
                        "passes": args.passes},
           "presets": rows}
    print(f"wrote {write_json(args.json, out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
