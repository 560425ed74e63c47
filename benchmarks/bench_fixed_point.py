"""Speed of export.fixed_point against lava-nc 0.10.0 fixed_pt on the same network and input.

    .venv/bin/python benchmarks/bench_fixed_point.py [--steps 1000] [--width 200] [--layers 3] [--batch 16]
    (or `make bench`; needs `make lava-env`)

Rows 1-2, one input sequence: two Dense + LIF chains of `--layers` layers, `--width` neurons
each, driven by 0/1 spikes at rate 0.2 for `--steps` steps: "strl" uses our LIF's Loihi mapping
(du = 4095, dv = 2048, no bias) and "general" a leaky current and biases (du = 1000, dv = 500).
Row 3, `--batch` sequences through the "strl" chain: Lava has no batch axis, so it runs them one
after another (the sum of its times); ours runs them as one (T, B, n) call, the simulator's use
(the quantised STRL runs batch x sequence positions at once).

Lava runs once in .venv-lava (`python -m export.lava.reference --timing`), as `run(1 step)`,
which compiles and starts its processes, then `run(T - 1 steps)`; u, v and spikes are copied
out per step. Ours is `run_chain(record=True)` (u, v and spikes of every layer and step). The
results are asserted equal bit for bit before any ratio is printed. Two comparisons:
  steady state  Lava's T - 1 steps after the start against our best of `--repeats` warm calls
                of all T steps (so the ratio is slightly understated);
  from cold     Lava's whole run() against our first call in a fresh process (imports excluded),
                once with numba's cache (NUMBA_CACHE_DIR) empty, which compiles the kernel, and
                once with it filled, as every run after the first on a machine is.
One run, one machine: each ratio is what this run measured, not a distribution.

Recorded (2026-12-13) on the 2-core machine with no other job running, numba installed (the
`fast` extra, which make installs), defaults (1000 steps, 3 x 200 neurons), bit-exact:
    network  seqs   spikes | steady: lava-nc   ours     ratio | cold: lava-nc  ours (cached / compiling)
    strl        1   179560 |         1.232 s  4.38 ms    281x |       1.528 s  0.297 s  5.1x / 1.05 s 1.5x
    general     1   354453 |         1.281 s  5.17 ms    248x |       1.439 s  0.218 s  6.6x / 0.99 s 1.5x
    strl x16   16  2885651 |        20.67 s   70.0 ms    295x |       23.86 s  0.349 s   68x / 1.19 s  20x
Other runs on the same quiet machine gave 310x and 365x for the single "strl" sequence. From
cold, our first call is mostly numba loading (0.2-0.3 s) or compiling (about 1 s) the kernel;
Lava's start-up is 0.3 s of its 1.5 s, the rest is its steps. The ufunc loop (`--ufunc`, what
runs without numba) gave 36x, 20x and 57x steady state in the same session.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import export.fixed_point as fp  # noqa: E402
from export.fixed_point import LayerParams, SignMode, run_chain  # noqa: E402
from export.lava.cases import TIMING_FIELDS, Case, LayerSpec, load_cases, save_cases  # noqa: E402

LAVA_PY = ROOT / ".venv-lava" / "bin" / "python"


def network(name: str, steps: int, width: int, n_layers: int, seed: int = 0) -> Case:
    rng = np.random.default_rng(0)  # the same weights for every seed; the seed picks the input
    du, dv, bias = (4095, 2048, 0) if name == "strl" else (1000, 500, 200)
    layers = [
        LayerSpec(weights=rng.integers(-60, 64, (width, width)) * 2, weight_exp=0, num_weight_bits=8,
                  sign_mode=int(SignMode.MIXED), du=du, dv=dv, vth=400,
                  bias_mant=np.full(width, bias), bias_exp=np.zeros(width, dtype=np.int64))
        for _ in range(n_layers)
    ]
    x = (np.random.default_rng(seed + 1).random((steps, width)) < 0.2).astype(np.int64)
    return Case(x=x, graded=False, layers=layers, flavour=name)


def layer_params(case: Case) -> list[LayerParams]:
    return [LayerParams.from_lava(s.weights, vth=s.vth, weight_exp=s.weight_exp, num_weight_bits=s.num_weight_bits,
                                  sign_mode=SignMode(s.sign_mode), du=s.du, dv=s.dv, bias_mant=s.bias_mant,
                                  bias_exp=s.bias_exp) for s in case.layers]


def ours(case: Case, repeats: int, x: np.ndarray):
    """Best of `repeats` warm calls: (trace, wall seconds)."""
    layers = layer_params(case)
    run_chain(layers, x, delay=True, record=True)  # warm-up: numba compiles (or loads) on the first call
    best, trace = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        trace = run_chain(layers, x, delay=True, record=True)
        best = min(best, time.perf_counter() - start)
    return trace, best


COLD = """
import sys, time
import numpy as np
sys.path.insert(0, {bench!r})
from bench_fixed_point import layer_params
from export.fixed_point import run_chain
from export.lava.cases import load_cases
import export.fixed_point as fp
fp.USE_COMPILED = fp.USE_COMPILED and {compiled}
cases = load_cases({path!r})[{lo}:{hi}]
x = np.stack([c.x for c in cases], axis=1)
layers = layer_params(cases[0])
start = time.perf_counter()
run_chain(layers, x, delay=True, record=True)
print(time.perf_counter() - start)
"""


def ours_cold(path: Path, lo: int, hi: int, cache_dir: Path) -> float:
    """Wall seconds of the first `run_chain` call in a fresh process, imports excluded.

    numba keeps the compiled kernel in `cache_dir` (NUMBA_CACHE_DIR): the first process with an
    empty one pays the compile, later ones load it.
    """
    code = COLD.format(bench=str(ROOT / "benchmarks"), path=str(path), lo=lo, hi=hi, compiled=fp.USE_COMPILED)
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache_dir)}
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, capture_output=True, text=True, env=env)
    return float(proc.stdout.split()[-1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--width", type=int, default=200)
    parser.add_argument("--layers", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--batch", type=int, default=16, help="sequences in the batched row (0: skip it)")
    parser.add_argument("--ufunc", action="store_true", help="time the numpy ufunc loop, not the numba kernel")
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args(argv)
    if args.ufunc:
        fp.USE_COMPILED = False
    print(f"our simulator: {'numba kernel' if fp.USE_COMPILED else 'numpy ufunc loop'}")
    if not LAVA_PY.exists():
        print("error: no .venv-lava; run `make lava-env` first", file=sys.stderr)
        return 2
    cases = [network(name, args.steps, args.width, args.layers) for name in ("strl", "general")]
    cases += [network("strl", args.steps, args.width, args.layers, seed=1 + b) for b in range(args.batch)]
    bounds = [(0, 1), (1, 2)] + ([(2, 2 + args.batch)] if args.batch else [])
    labels = ["strl", "general"] + ([f"strl x{args.batch}"] if args.batch else [])
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        save_cases(cases, Path(tmp) / "in.npz")
        subprocess.run([str(LAVA_PY), "-m", "export.lava.reference", "--timing", str(Path(tmp) / "in.npz"),
                        str(Path(tmp) / "out.npz")], cwd=ROOT, check=True, capture_output=True)
        lava_results = load_cases(Path(tmp) / "out.npz")
        for label, (lo, hi) in zip(labels, bounds):
            group = lava_results[lo:hi]
            x = np.stack([c.x for c in group], axis=1)  # (T, B, n)
            trace, seconds = ours(group[0], args.repeats, x)
            for b, case in enumerate(group):
                for i, res in enumerate(case.results):  # bit-exact, or no ratio
                    assert np.array_equal(trace.u[i][:, b], res["u"]), f"{label}: u differs in layer {i}"
                    assert np.array_equal(trace.v[i][:, b], res["v"]), f"{label}: v differs in layer {i}"
                    assert np.array_equal(trace.s[i][:, b], res["s"].astype(bool)), f"{label}: s differs in layer {i}"
            compiling = ours_cold(Path(tmp) / "in.npz", lo, hi, Path(tmp) / f"numba{lo}") if fp.USE_COMPILED else None
            cold = ours_cold(Path(tmp) / "in.npz", lo, hi, Path(tmp) / f"numba{lo}")
            lava = {name: float(sum(getattr(c, name) for c in group)) for name in TIMING_FIELDS}
            spikes = int(sum(int(r["s"].sum()) for c in group for r in c.results))
            rows.append({"network": label, "sequences": len(group), "steps": args.steps, "layers": args.layers,
                         "width": args.width, "spikes": spikes, "bit_exact": True,
                         "lava_steady_s": lava["lava_steady_s"], "ours_s": seconds,
                         "speedup": lava["lava_steady_s"] / seconds,
                         "lava_s": lava["lava_run_s"], "ours_cold_s": cold, "cold_speedup": lava["lava_run_s"] / cold,
                         **({} if compiling is None else
                            {"ours_compile_s": compiling, "compile_speedup": lava["lava_run_s"] / compiling})})
    table = pd.DataFrame(rows).set_index("network")
    with pd.option_context("display.width", 200, "display.float_format", "{:.4g}".format):
        print("steady state: Lava steps 2..T after a 1-step run() that compiles and starts it; ours warm, best of"
              f" {args.repeats}")
        print(table[["sequences", "spikes", "lava_steady_s", "ours_s", "speedup"]].to_string())
        print("from cold: Lava's whole run(); ours the first call of a fresh process"
              + (", numba cache full / empty" if fp.USE_COMPILED else ""))
        cold_cols = ["lava_s", "ours_cold_s", "cold_speedup"] + (["ours_compile_s", "compile_speedup"] if fp.USE_COMPILED else [])
        print(table[cold_cols].to_string())
    print("u, v and spikes equal bit for bit in every layer, step and sequence")
    if args.json:
        args.json.write_text(json.dumps({"schema_version": 1, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
