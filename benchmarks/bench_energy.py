"""Cost of counting: energy.hooks.count_ops against plain inference, and against NeuroBench 2.3.0's
hooks doing its (smaller) share of the same work, on the same model and batches.

    .venv/bin/python benchmarks/bench_energy.py [--preset tiny] [--kind strl dt] [--batches 2] [--batch 64]
        [--repeats 7] [--threads 1] [--json PATH | --no-json]
    (or `make bench`)

The results (machine facts, every repeat's seconds, the best, the ratios) go to
benchmarks/results/energy.json unless --json names another file or --no-json is given; the
counting-overhead figures of docs/energy.md are that file's (the defaults: --batches 2 --repeats 7 --threads 1).

The model is the preset's STRL (or DT) with random weights scaled so that the LIF layers fire;
the batches are `--batches` x `--batch` sequences of length max_len with random valid lengths
(masked). Rows, each the best of `--repeats` interleaved runs over all batches under
torch.no_grad():
  plain        model(...) alone
  strl-energy  inside `with count_ops(model)`: every op docs/energy.md lists, attention included
  neurobench   NeuroBench's TorchModel hooks (+ LIF as activation module) with SynapticOperations
               and ActivationSparsity computed and hooks reset after every batch, as its Benchmark.run
               does; it sees only the Linear layers and LIF outputs (no attention, softmax,
               LayerNorm, residuals) and keeps every hooked input tensor until the reset.
One run, one machine (2 shared cores here): each ratio is what this run measured.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))  # _results

from _results import default_path, machine, write_json  # noqa: E402

from strl.checkpoint import build_model  # noqa: E402
from strl.config import get_preset  # noqa: E402
from strl.energy.hooks import count_ops  # noqa: E402
from strl.lif import LIF  # noqa: E402


def make_batches(cfg, n: int, b: int, seed: int = 0) -> list[dict[str, torch.Tensor]]:
    g = torch.Generator().manual_seed(seed)
    s = cfg.max_len
    out = []
    for _ in range(n):
        lengths = torch.randint(10, s + 1, (b, 1), generator=g)
        out.append({
            "states": torch.randn(b, s, cfg.state_dim, generator=g),
            "prev_actions": torch.randint(0, cfg.n_actions + 1, (b, s), generator=g),
            "rtg": torch.randn(b, s, generator=g), "timesteps": torch.arange(s).expand(b, s).clone(),
            "mask": torch.arange(s)[None, :] < lengths,
        })
    return out


def plain(model, batches) -> None:
    for bt in batches:
        model(**bt)


def ours(model, batches) -> dict:
    with count_ops(model) as c:
        for bt in batches:
            model(**bt)
    return c.totals()


def neurobench_hooks(model, batches):
    from neurobench.metrics.workload import ActivationSparsity, SynapticOperations
    from neurobench.models import TorchModel

    nb = TorchModel(model)
    nb.add_activation_module(LIF)
    nb.register_hooks()
    syn, sparsity = SynapticOperations(), ActivationSparsity()
    try:
        for bt in batches:
            preds = model(**bt)
            data = (bt["states"], bt["mask"])
            syn(nb, preds, data)
            sparsity(nb, preds, data)
            nb.reset_hooks()
        return syn.compute()
    finally:
        nb.cleanup_hooks()


def bench_kind(args: argparse.Namespace, kind: str) -> dict:
    cfg = replace(get_preset(args.preset).model, kind=kind)
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    with torch.no_grad():
        for prm in model.parameters():
            prm.mul_(2.0)
    batches = make_batches(cfg, args.batches, args.batch)
    runs = {"plain": plain, "strl-energy": ours, "neurobench": neurobench_hooks}
    times: dict[str, list[float]] = {name: [] for name in runs}
    with torch.no_grad():
        plain(model, batches[:1])  # warm-up
        for _ in range(args.repeats):
            for name, fn in runs.items():
                t0 = time.perf_counter()
                fn(model, batches)
                times[name].append(time.perf_counter() - t0)
    best = {name: min(ts) for name, ts in times.items()}
    tokens = int(sum(bt["mask"].sum() for bt in batches))
    rows = [{"method": n, "seconds": round(s, 4), "seconds_all": [round(t, 4) for t in times[n]],
             "ratio_vs_plain": round(s / best["plain"], 3)} for n, s in best.items()]
    result = {"preset": args.preset, "kind": kind, "batches": args.batches, "batch": args.batch, "tokens": tokens,
              "repeats": args.repeats, "threads": torch.get_num_threads(), "rows": rows,
              "strl_energy_over_neurobench": round(best["strl-energy"] / best["neurobench"], 3)}
    print(f"{args.preset} {kind}: {args.batches} batches x {args.batch} sequences ({tokens} valid tokens), "
          f"best of {args.repeats}, torch threads {torch.get_num_threads()}")
    for r in rows:
        print(f"  {r['method']:12s} {r['seconds']:8.3f} s   {r['ratio_vs_plain']:.2f}x plain")
    print(f"  strl-energy / neurobench = {result['strl_energy_over_neurobench']:.2f}")
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="tiny")
    p.add_argument("--kind", nargs="+", choices=["strl", "dt"], default=["strl", "dt"], help="one run per model kind")
    p.add_argument("--batches", type=int, default=2)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    p.add_argument("--json", type=Path, default=default_path("energy"),
                   help="write the results here (default: %(default)s)")
    p.add_argument("--no-json", action="store_true", help="print only")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    runs = [bench_kind(args, kind) for kind in args.kind]
    if not args.no_json:
        out = {"schema_version": 2, "benchmark": "bench_energy",
               "machine": machine(packages=("torch", "numpy", "neurobench")),
               "settings": {"preset": args.preset, "batches": args.batches, "batch": args.batch,
                            "repeats": args.repeats, "threads": torch.get_num_threads(),
                            "timing": "best of repeats, interleaved, torch.no_grad()"},
               "runs": runs}
        print(f"wrote {write_json(args.json, out)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
