"""Speed of export.loihi.fixed_point against lava-nc 0.10.0 fixed_pt on the same network and input.

    .venv/bin/python benchmarks/bench_fixed_point.py [--steps 1000] [--width 200] [--layers 3] [--batch 16]
        [--ufunc] [--json PATH | --no-json]
    (or `make bench`; needs `make lava-env`)

Rows 1-2, one input sequence: two Dense + LIF chains of `--layers` layers, `--width` neurons
each, driven by 0/1 spikes at rate 0.2 for `--steps` steps: "strl" uses our LIF's Loihi mapping
(du = 4095, dv = 2048, no bias) and "general" a leaky current and biases (du = 1000, dv = 500).
Row 3, `--batch` sequences through the "strl" chain: Lava has no batch axis, so it runs them one
after another (the sum of its times); ours runs them as one (T, B, n) call, the simulator's use
(the quantised STRL runs batch x sequence positions at once).

Lava runs once in .venv-lava (`python -m strl.export.loihi.lava.reference --timing`), as `run(1 step)`,
which compiles and starts its processes, then `run(T - 1 steps)`; u, v and spikes are copied
out per step. Ours is `run_chain(record=True)` (u, v and spikes of every layer and step). The
results are asserted equal bit for bit before any ratio is printed. Two comparisons:
  steady state  Lava's T - 1 steps after the start against our best of `--repeats` warm calls
                of all T steps (so the ratio is slightly understated);
  from cold     Lava's whole run() against our first call in a fresh process (imports excluded),
                once with numba's cache (NUMBA_CACHE_DIR) empty, which compiles the kernel, and
                once with it filled, as every run after the first on a machine is.
One run, one machine: each ratio is what this run measured, not a distribution.

The results (machine facts, every repeat's seconds, Lava's timings, the ratios) go to
benchmarks/results/fixed_point.json (with --ufunc: fixed_point_ufunc.json) unless --json names
another file or --no-json is given; the fixed-point speed table of docs/deploying.md is those files'. The
figures recorded here before those files existed (2026-12-13, quiet machine: 281x/248x/295x
steady state, 5.1x/6.6x/68x from cold) are in git history; the JSON files are the record now.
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
sys.path.insert(0, str(ROOT / "benchmarks"))  # _results

from _results import default_path, machine, write_json  # noqa: E402

from strl.export.loihi.fixed_point import LayerParams, SignMode, resolve_backend, run_chain  # noqa: E402
from strl.export.loihi.lava.cases import TIMING_FIELDS, Case, LayerSpec, load_cases, save_cases  # noqa: E402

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


def ours(case: Case, repeats: int, x: np.ndarray, backend: str):
    """Best of `repeats` warm calls: (trace, best wall seconds, every call's seconds)."""
    layers = layer_params(case)
    # warm-up: numba compiles (or loads) on the first call
    run_chain(layers, x, delay=True, record=True, backend=backend)
    times, trace = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        trace = run_chain(layers, x, delay=True, record=True, backend=backend)
        times.append(time.perf_counter() - start)
    return trace, min(times), times


COLD = """
import sys, time
import numpy as np
sys.path.insert(0, {bench!r})
from bench_fixed_point import layer_params
from strl.export.loihi.fixed_point import run_chain
from strl.export.loihi.lava.cases import load_cases
cases = load_cases({path!r})[{lo}:{hi}]
x = np.stack([c.x for c in cases], axis=1)
layers = layer_params(cases[0])
start = time.perf_counter()
run_chain(layers, x, delay=True, record=True, backend={backend!r})
print(time.perf_counter() - start)
"""


def ours_cold(path: Path, lo: int, hi: int, cache_dir: Path, backend: str) -> float:
    """Wall seconds of the first `run_chain` call in a fresh process, imports excluded.

    numba keeps the compiled kernel in `cache_dir` (NUMBA_CACHE_DIR): the first process with an
    empty one pays the compile, later ones load it.
    """
    code = COLD.format(bench=str(ROOT / "benchmarks"), path=str(path), lo=lo, hi=hi, backend=backend)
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
    parser.add_argument("--json", type=Path, default=None,
                        help="write the results here (default: benchmarks/results/fixed_point.json, or "
                             "fixed_point_ufunc.json with --ufunc)")
    parser.add_argument("--no-json", action="store_true", help="print only")
    args = parser.parse_args(argv)
    if args.json is None:
        args.json = default_path("fixed_point_ufunc" if args.ufunc else "fixed_point")
    backend = resolve_backend("ufunc" if args.ufunc else "auto")  # "auto": numba where installed
    print(f"our simulator: {'numba kernel' if backend == 'numba' else 'numpy ufunc loop'}")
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
        subprocess.run([str(LAVA_PY), "-m", "strl.export.loihi.lava.reference", "--timing", str(Path(tmp) / "in.npz"),
                        str(Path(tmp) / "out.npz")], cwd=ROOT, check=True, capture_output=True)
        lava_results = load_cases(Path(tmp) / "out.npz")
        for label, (lo, hi) in zip(labels, bounds):
            group = lava_results[lo:hi]
            x = np.stack([c.x for c in group], axis=1)  # (T, B, n)
            trace, seconds, all_seconds = ours(group[0], args.repeats, x, backend)
            for b, case in enumerate(group):
                for i, res in enumerate(case.results):  # bit-exact, or no ratio
                    assert np.array_equal(trace.u[i][:, b], res["u"]), f"{label}: u differs in layer {i}"
                    assert np.array_equal(trace.v[i][:, b], res["v"]), f"{label}: v differs in layer {i}"
                    assert np.array_equal(trace.s[i][:, b], res["s"].astype(bool)), f"{label}: s differs in layer {i}"
            compiling = (ours_cold(Path(tmp) / "in.npz", lo, hi, Path(tmp) / f"numba{lo}", backend)
                         if backend == "numba" else None)
            cold = ours_cold(Path(tmp) / "in.npz", lo, hi, Path(tmp) / f"numba{lo}", backend)
            lava = {name: float(sum(getattr(c, name) for c in group)) for name in TIMING_FIELDS}
            spikes = int(sum(int(r["s"].sum()) for c in group for r in c.results))
            rows.append({"network": label, "sequences": len(group), "steps": args.steps, "layers": args.layers,
                         "width": args.width, "spikes": spikes, "bit_exact": True,
                         "lava_steady_s": lava["lava_steady_s"], "ours_s": seconds, "ours_s_all": all_seconds,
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
              + (", numba cache full / empty" if backend == "numba" else ""))
        cold_cols = (["lava_s", "ours_cold_s", "cold_speedup"]
                     + (["ours_compile_s", "compile_speedup"] if backend == "numba" else []))
        print(table[cold_cols].to_string())
    print("u, v and spikes equal bit for bit in every layer, step and sequence")
    if not args.no_json:
        out = {"schema_version": 2, "benchmark": "bench_fixed_point",
               "machine": machine(packages=("numpy", "numba"), lava_python=str(LAVA_PY),
                                  lava_packages=_lava_versions()),
               "settings": {"steps": args.steps, "width": args.width, "layers": args.layers, "repeats": args.repeats,
                            "batch": args.batch, "simulator": "numba kernel" if backend == "numba"
                            else "numpy ufunc loop",
                            "steady_state": "Lava steps 2..T after a 1-step run() against our best of "
                                            "`repeats` warm calls",
                            "from_cold": "Lava's whole run() against our first call in a fresh process, numba cache "
                                         "full (ours_cold_s) / empty (ours_compile_s)"},
               "rows": rows}
        print(f"wrote {write_json(args.json, out)}", file=sys.stderr)
    return 0


def _lava_versions() -> dict[str, str | None]:
    code = ("import importlib.metadata as m, platform, json\n"
            "def v(d):\n    try: return m.version(d)\n    except m.PackageNotFoundError: return None\n"
            "print(json.dumps({'python': platform.python_version(), 'lava-nc': v('lava-nc'), 'numpy': v('numpy')}))")
    try:
        out = subprocess.run([str(LAVA_PY), "-c", code], capture_output=True, text=True, check=True, timeout=60)
        return json.loads(out.stdout)
    except (OSError, subprocess.SubprocessError, ValueError):
        return {}


if __name__ == "__main__":
    raise SystemExit(main())
