"""Scale-out figures of issue 17: data-parallel training steps per second with 1 and 2 processes
(torchrun, gloo) at one preset, and the Ray executor's overhead against the local one on the same
tiny grid.

    .venv/bin/python benchmarks/bench_scale.py [--preset small] [--steps 12] [--skip-ray]

Training: `strl-train --preset P --max-steps N` with --nproc 1 and 2 on the same global batch,
timed from the per-epoch `seconds` of metrics.json (training only: process start, data and
evaluation excluded). Grid: `run_grid` over a tiny two-model, two-seed grid with the local and
the Ray executor (a local Ray instance), wall time each, energy reports skipped. One run on this
machine, with its load recorded (benchmarks/results/scale.json): on 2 shared cores, 2 processes
cannot be faster than the cores they split.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _results import default_path, machine, write_json  # noqa: E402


def train_seconds(preset: str, steps: int, nproc: int, cache: Path, out: Path) -> dict:
    cmd = [str(Path(sys.executable).parent / "strl-train"), "--preset", preset, "--max-steps",
           str(steps), "--epochs", "1",
           "--rollouts", "1", "--rollout-t-max", "5", "--nproc", str(nproc), "--cache-dir",
           str(cache), "--out", str(out),
           "--no-resume", "--format", "json"]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"error: strl-train --nproc {nproc} failed: {proc.stderr.strip().splitlines()[-1:]}")
    hist = json.loads((out / "metrics.json").read_text())
    secs = sum(h["seconds"] for h in hist)  # the training loop and validation of the epoch
    return {"nproc": nproc, "steps": steps, "train_seconds": secs, "steps_per_second": steps / secs,
            "wall_seconds": wall}


def grid_seconds(executor: str, root: Path) -> float:
    from dataclasses import replace

    from strl.config import get_preset
    from strl.data import load_or_build
    from strl.reports.grid import GridSpec, run_grid

    spec = GridSpec(preset="tiny", seeds=2, models=("strl-causal", "dt"), epochs=1, max_steps=4, mazes=60,
                    t_max=30, rollouts=2,
                    rollout_t_max=10)
    # both time a warm cache
    load_or_build(replace(get_preset("tiny").data, n_mazes=60, t_max=30), root / "cache", progress=False)
    t0 = time.perf_counter()
    run_grid(spec, root / executor, cache_dir=root / "cache", progress=False, energy=None, executor=executor)
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="small")
    p.add_argument("--steps", type=int, default=12)
    p.add_argument("--skip-ray", action="store_true")
    p.add_argument("--out", type=Path, default=default_path("scale"))
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        runs = [train_seconds(args.preset, args.steps, n, tmp / "cache", tmp / f"train{n}") for n in (1, 2)]
        result = {"machine": machine(), "preset": args.preset, "training": runs,
                  "speedup_2_over_1": runs[1]["steps_per_second"] / runs[0]["steps_per_second"]}
        if not args.skip_ray:
            local, on_ray = grid_seconds("local", tmp), grid_seconds("ray", tmp)
            result["grid"] = {"local_seconds": local, "ray_seconds": on_ray, "ray_over_local": on_ray / local,
                              "grid": "tiny, strl-causal and dt, 2 seeds, 4 steps each, no energy reports"}
    write_json(args.out, result)
    print(json.dumps({k: v for k, v in result.items() if k != "machine"}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
