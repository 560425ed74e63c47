"""Speed of export.fixed_point against lava-nc 0.10.0 fixed_pt on the same network and input.

    .venv/bin/python benchmarks/bench_fixed_point.py [--steps 1000] [--width 200] [--layers 3] [--batch 16]
    (or `make bench`; needs `make lava-env`)

Rows 1-2, one input sequence: two Dense + LIF chains of `--layers` layers, `--width` neurons
each, driven by 0/1 spikes at rate 0.2 for `--steps` steps: "strl" uses our LIF's Loihi mapping (du = 4095, dv = 2048, no
bias) and "general" a leaky current and biases (du = 1000, dv = 500). Lava runs once in
.venv-lava (`python -m export.lava_reference --timing`: wall time of `run()`, which includes its
compile and process start, with u, v and spikes copied out per step); ours is the best of
`--repeats` runs of `run_chain(record=True)` (u, v and spikes of every layer and step). The
results are asserted equal bit for bit before any ratio is printed. Besides wall time, the CPU
seconds of each side (Lava: all of its processes, run and stop; ours: process time) give a
ratio that moves less when other jobs share the machine.
Row 3, `--batch` sequences through the "strl" chain: Lava has no batch axis, so it runs them one
after another (the sum of its run times); ours runs them as one (T, B, n) call. This is the
simulator's use (the quantised STRL runs batch x sequence positions at once).
One run, one machine: each ratio is what this run measured, not a distribution.

Recorded (2026-12-13), with numba installed (the compiled LIF loop, `pip install .[fast]`), on
the 2-core machine with no other job running; defaults: 1000 steps, 3 x 200 neurons, bit-exact:
    network   seqs   lava-nc wall   ours wall   ratio    lava-nc CPU   ours CPU   CPU ratio
    strl        1       1.177 s      0.0228 s    52x       2.045 s     0.0228 s     90x
    general     1       1.067 s      0.0210 s    51x       1.880 s     0.0210 s     89x
    strl       16      21.41 s       0.398 s     54x      37.32 s      0.387 s      96x
Without numba (the ufunc loop), on the same machine under load average 7-10 from other jobs:
    strl        1       5.07 s       0.101 s     50x       2.62 s      0.045 s      58x
    general     1       1.72 s       0.173 s     10x       2.49 s      0.077 s      32x
    strl       16      55.3 s        0.836 s     66x      46.9 s       0.398 s     118x
The compiled loop makes ours 4-8x faster than the ufunc loop for one sequence, but the 100x
target against lava-nc is still missed in wall time (about 52x): of our 26 ms, the LIF loops are
about 7 ms, the three matrix products about 6 ms, and input checks, the delay shift and dtype
conversions the rest.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from export.fixed_point import LayerParams, SignMode, run_chain  # noqa: E402
from export.lava_cases import Case, LayerSpec, load_cases, save_cases  # noqa: E402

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


def ours(case: Case, repeats: int, x: np.ndarray | None = None):
    layers = [LayerParams.from_lava(s.weights, vth=s.vth, weight_exp=s.weight_exp, num_weight_bits=s.num_weight_bits,
                                    sign_mode=SignMode(s.sign_mode), du=s.du, dv=s.dv, bias_mant=s.bias_mant,
                                    bias_exp=s.bias_exp) for s in case.layers]
    best, best_cpu, trace = float("inf"), float("inf"), None
    for _ in range(repeats):
        start, cpu = time.perf_counter(), time.process_time()
        trace = run_chain(layers, case.x if x is None else x, delay=True, record=True)
        best, best_cpu = min(best, time.perf_counter() - start), min(best_cpu, time.process_time() - cpu)
    return trace, best, best_cpu


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--width", type=int, default=200)
    parser.add_argument("--layers", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--batch", type=int, default=16, help="sequences in the batched row (0: skip it)")
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args(argv)
    if not LAVA_PY.exists():
        print("error: no .venv-lava; run `make lava-env` first", file=sys.stderr)
        return 2
    cases = [network(name, args.steps, args.width, args.layers) for name in ("strl", "general")]
    cases += [network("strl", args.steps, args.width, args.layers, seed=1 + b) for b in range(args.batch)]
    with tempfile.TemporaryDirectory() as tmp:
        save_cases(cases, Path(tmp) / "in.npz")
        subprocess.run([str(LAVA_PY), "-m", "export.lava_reference", "--timing", str(Path(tmp) / "in.npz"),
                        str(Path(tmp) / "out.npz")], cwd=ROOT, check=True, capture_output=True)
        lava_cases = load_cases(Path(tmp) / "out.npz")
    rows = []
    groups = [("strl", lava_cases[:1]), ("general", lava_cases[1:2])]
    if args.batch:
        groups.append((f"strl x{args.batch}", lava_cases[2:]))
    for label, group in groups:
        x = np.stack([c.x for c in group], axis=1)  # (T, B, n)
        trace, seconds, cpu = ours(group[0], args.repeats, x)
        for b, case in enumerate(group):
            for i, res in enumerate(case.results):  # bit-exact, or no ratio
                assert np.array_equal(trace.u[i][:, b], res["u"]), f"{label}: u differs in layer {i}"
                assert np.array_equal(trace.v[i][:, b], res["v"]), f"{label}: v differs in layer {i}"
                assert np.array_equal(trace.s[i][:, b], res["s"].astype(bool)), f"{label}: s differs in layer {i}"
        lava_s = float(sum(c.lava_run_s for c in group))
        lava_cpu = float(sum(c.lava_cpu_s for c in group))
        spikes = int(sum(int(r["s"].sum()) for c in group for r in c.results))
        rows.append({"network": label, "sequences": len(group), "steps": args.steps, "layers": args.layers,
                     "width": args.width, "spikes": spikes, "lava_s": lava_s, "ours_s": seconds,
                     "speedup": lava_s / seconds, "lava_cpu_s": lava_cpu, "ours_cpu_s": cpu,
                     "cpu_ratio": lava_cpu / cpu, "bit_exact": True})
    print(f"{'network':10} {'seqs':>4} {'steps':>6} {'layers x width':>15} {'spikes':>8} {'lava-nc s':>10} {'ours s':>9} "
          f"{'speedup':>8} {'lava cpu s':>10} {'ours cpu s':>10} {'cpu ratio':>9}")
    for r in rows:
        print(f"{r['network']:10} {r['sequences']:>4} {r['steps']:>6} {str(r['layers']) + ' x ' + str(r['width']):>15} "
              f"{r['spikes']:>8} {r['lava_s']:>10.3f} {r['ours_s']:>9.4f} {r['speedup']:>7.0f}x "
              f"{r['lava_cpu_s']:>10.3f} {r['ours_cpu_s']:>10.4f} {r['cpu_ratio']:>8.0f}x")
    print("u, v and spikes equal bit for bit in every layer, step and sequence")
    if args.json:
        args.json.write_text(json.dumps({"schema_version": 1, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
