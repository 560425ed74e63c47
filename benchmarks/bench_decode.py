"""Closed-loop decoding speed: incremental (strl.decode) against the full-window recompute (issue 12).

    .venv/bin/python benchmarks/bench_decode.py [--presets tiny paper] [--episodes 16 4]
        [--models strl dt] [--horizon 200] [--repeats 1] [--threads 2]
        [--json benchmarks/results/decode.json]
    .venv/bin/python benchmarks/bench_decode.py --presets tiny --episodes 16 --models spike-driven
        --repeats 3 --json benchmarks/results/decode_spike_driven.json      (make bench runs both)

For each preset and model (causal STRL, DT, spike-driven STRL), greedy grid-maze rollouts of `--horizon` steps on
held-out mazes, timed once with `mode="incremental"` and once with `mode="full"` in the same
process, at two windows:
  max_len = the preset's (100, the paper protocol's window): steps past 100 slide the window
            and must recompute it (strl.decode docstring), so this bounds the ratio;
  max_len = horizon: the whole rollout fits the caches.
The models are untrained (random weights, seed 0; STRL's spiking rates then differ from a trained
model's, its dense arithmetic does not), so the policies rarely reach a goal and every episode
runs the whole horizon. The spike-driven STRL decodes from running sums of k_j^T v_j (constant
time per step, `strl.spike_driven.SpikeDrivenDecoder`); untrained at theta 1 its attention LIFs
stay silent, so it runs at theta 0.3 (every layer fires), and its rows always carry the check
and assert that no logit and no action differs. With `--repeats N` the two modes are timed in
turn (A B A B ...) and each keeps its best, so a slow spell of this shared machine hits both.
A third rollout in mode "check" (tiny only: it costs a recompute) records
whether the two decoders' logits agree on every step (`torch.equal`) and whether any action
differs. `decisions_per_second` = episodes x steps / rollout seconds (model and environment).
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
from strl.config import DataConfig  # noqa: E402
from strl.data import build_dataset  # noqa: E402
from strl.evaluate import rollout  # noqa: E402
from strl.families import run_config  # noqa: E402


def _time_rollout(model: torch.nn.Module, ds, episodes: int, horizon: int, max_len: int,
                  mode: str) -> tuple[float, object]:
    mazes = [ds.maze(int(i)) for i in ds.split("test").maze_index[:episodes]]
    t0 = time.perf_counter()
    res = rollout(model, mazes, ds.normalization(), ds.config, target_return=-20.0, t_max=horizon,
                  max_len=max_len, mode=mode)
    return time.perf_counter() - t0, res


def measure(preset: str, kind: str, episodes: int, horizon: int, ds, check: bool, repeats: int = 1) -> list[dict]:
    rows = []
    over = {"theta": 0.3} if kind == "spike-driven" else {}  # see the module docstring
    check = check or kind == "spike-driven"
    for max_len in sorted({run_config(preset, kind=kind).model.max_len, horizon}):
        run = run_config(preset, kind=kind, state_dim=ds.state_dim)
        cfg = replace(run.model, max_len=max_len, **over)
        torch.manual_seed(0)
        model = build_model(cfg).eval()
        _time_rollout(model, ds, 1, 3, max_len, "incremental")  # warm-up (allocator, first calls)
        times: dict[str, list[float]] = {"incremental": [], "full": []}
        results = {}
        for _ in range(repeats):  # A B A B: a slow spell of the machine hits both modes
            for mode in times:
                seconds, results[mode] = _time_rollout(model, ds, episodes, horizon, max_len, mode)
                times[mode].append(round(seconds, 3))
        fast, full = results["incremental"], results["full"]
        fast_s, full_s = min(times["incremental"]), min(times["full"])
        decisions = episodes * horizon
        row = {"preset": preset, "model": f"{kind} (causal)", "d_model": cfg.d_model, "n_layers": cfg.n_layers,
               "max_len": max_len, "horizon": horizon, "episodes": episodes,
               "steps_decoded_incrementally": min(max_len, horizon),
               "incremental_s": fast_s, "full_recompute_s": full_s, "repeats_s": times,
               "closed_loop_speedup_vs_recompute": round(full_s / fast_s, 2),
               "decisions_per_second_incremental": round(decisions / fast_s, 1),
               "decisions_per_second_full": round(decisions / full_s, 1),
               "same_outcome": (fast.success_rate, fast.spl) == (full.success_rate, full.spl)}
        if over:
            row["model_overrides"] = over
        if check:
            row["check"] = _time_rollout(model, ds, episodes, horizon, max_len, "check")[1].decoding_check
        if kind == "spike-driven" and (row["check"]["action_mismatches"] or row["check"]["unequal_steps"]
                                       or not row["same_outcome"]):
            raise SystemExit(f"spike-driven decoding differs from the recompute: {row['check']}")
        rows.append(row)
        print(row, flush=True)
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", nargs="+", default=["tiny", "paper"])
    p.add_argument("--episodes", nargs="+", type=int, default=[16, 4], help="episodes per preset, in order")
    p.add_argument("--models", nargs="+", default=["strl", "dt"], help="model families (spike-driven: its own file)")
    p.add_argument("--horizon", type=int, default=200)
    p.add_argument("--repeats", type=int, default=1, help="timings per mode, interleaved; the best is kept")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", type=Path, default=default_path("decode"))
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    ds = build_dataset(DataConfig(n_mazes=60, seed=11), workers=1)
    rows = []
    for preset, episodes in zip(args.presets, args.episodes + args.episodes[-1:] * len(args.presets)):
        for kind in args.models:
            rows += measure(preset, kind, episodes, args.horizon, ds, check=preset == "tiny", repeats=args.repeats)
    write_json(args.json, {"benchmark": "closed-loop decoding, incremental vs full recompute", "machine": machine(),
                           "rows": rows})
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
