"""Export times and file sizes of `strl-export` for `tiny`- and `paper`-sized STRL models.

    .venv/bin/python benchmarks/bench_export.py [--presets tiny paper] [--repeats 3] [--format table|json]
        [--json PATH | --no-json]

Per preset, an STRL with the preset's architecture and random initial weights (export cost
does not depend on training) is saved as a checkpoint, loaded once, and exported to every
target through the same library calls as `strl-export`: nir, nir --segments, nir --quantized,
onnx (with its onnx.checker pass), netx. Reported: wall seconds of the export call (best of
--repeats; checkpoint loading excluded, its time is a row of its own) and bytes written. Then,
as a ratio against a named peer, onnxruntime (1 thread) against torch eager (this process's
threads) on one forward pass of a batch of 8 sequences of 100 steps, and the partition summary.
One run, one machine: each number is what this run measured, not a distribution.

The results (machine facts, every repeat's seconds, the best, sizes, ratios, partition) go to
benchmarks/results/export.json unless --json names another file or --no-json is given; the
export table of docs/deploying.md is that file's (the defaults: --presets tiny paper --repeats 3).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))  # _results

from _results import default_path, machine, write_json  # noqa: E402

from strl.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from strl.config import get_preset  # noqa: E402
from strl.export.loihi.netx import export_netx  # noqa: E402
from strl.export.nir.writer import build_graph, export_nir, partition_summary  # noqa: E402
from strl.export.onnx import INPUT_NAMES, _session, export_onnx, to_onnx_bytes  # noqa: E402
from strl.model import STRL  # noqa: E402
from strl.trajectories import Normalization  # noqa: E402


def make_checkpoint(preset: str, out: Path) -> Path:
    p = get_preset(preset)
    cfg = replace(p.model, max_len=p.data.t_max)
    torch.manual_seed(0)
    model = STRL(cfg)
    path = out / f"{preset}.pt"
    save_checkpoint(path, model, cfg, p.train, p.data, Normalization((10.0, 10.0), (5.0, 5.0)), {},
                    {"note": "random init"})
    return path


def timed(fn, repeats: int) -> tuple[float, Any, list[float]]:
    """(best seconds, last result, every repeat's seconds)."""
    times, result = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return min(times), result, times


def bench_preset(preset: str, repeats: int, work: Path) -> dict[str, Any]:
    path = make_checkpoint(preset, work)
    load_s, ckpt, _ = timed(lambda: load_checkpoint(path), 1)
    cfg = ckpt.model_config
    rows: list[dict[str, Any]] = [{"preset": preset, "target": "checkpoint load", "seconds": round(load_s, 3),
                                   "bytes": path.stat().st_size, "files": 1}]
    jobs = {
        "nir": lambda d: export_nir(ckpt, d / "m.nir", force=True),
        "nir --segments": lambda d: export_nir(ckpt, d / "s.nir", force=True, segments=True),
        "nir --quantized": lambda d: export_nir(ckpt, d / "q.nir", force=True, quantized=True),
        "onnx": lambda d: export_onnx(ckpt, d / "m.onnx", force=True),
        "netx": lambda d: export_netx(ckpt, d / "netx", force=True),
    }
    for name, job in jobs.items():
        seconds, summary, times = timed(lambda job=job: job(work / preset), repeats)
        rows.append({"preset": preset, "target": name, "seconds": round(seconds, 3),
                     "seconds_all": [round(t, 3) for t in times],
                     "bytes": summary["bytes"], "files": summary.get("files", 1)})
    model = ckpt.build_model()
    b, s = 8, min(100, cfg.max_len)
    g = torch.Generator().manual_seed(0)
    feeds = {"states": torch.randn(b, s, cfg.state_dim, generator=g),
             "prev_actions": torch.randint(0, 5, (b, s), generator=g),
             "rtg": torch.randn(b, s, generator=g), "timesteps": torch.arange(s).expand(b, s).clone(),
             "mask": torch.ones(b, s, dtype=torch.bool)}
    sess = _session(to_onnx_bytes(model))
    with torch.no_grad():
        torch_s, ref, torch_all = timed(lambda: model(*(feeds[k] for k in INPUT_NAMES)), max(repeats, 3))
    ort_s, (got,), ort_all = timed(lambda: sess.run(["logits"], {k: v.numpy() for k, v in feeds.items()}),
                                   max(repeats, 3))
    return {
        "preset": preset,
        "model": {"d_model": cfg.d_model, "n_layers": cfg.n_layers, "d_hidden": cfg.d_hidden, "t_steps": cfg.t_steps,
                  "parameters": sum(p.numel() for p in model.parameters())},
        "exports": rows,
        "forward_batch": f"{b}x{s}",
        "torch_forward_s": round(torch_s, 4),
        "torch_forward_s_all": [round(t, 4) for t in torch_all],
        "onnxruntime_forward_s": round(ort_s, 4),
        "onnxruntime_forward_s_all": [round(t, 4) for t in ort_all],
        "onnxruntime_over_torch_time": round(ort_s / torch_s, 3),
        "onnx_max_abs_logit_diff": float((torch.from_numpy(got) - ref).abs().max()),
        "partition": partition_summary(build_graph(model)),
    }


def render(results: list[dict[str, Any]]) -> str:
    lines = ["| preset | target | seconds | bytes | files |", "|---|---|---|---|---|"]
    for r in results:
        lines += [f"| {x['preset']} | {x['target']} | {x['seconds']:.3f} | {x['bytes']:,} | {x['files']} |"
                  for x in r["exports"]]
    lines.append("")
    for r in results:
        p = r["partition"]
        lines.append(f"{r['preset']} ({r['model']['parameters']:,} parameters): onnxruntime/torch forward time on "
                     f"{r['forward_batch']} = {r['onnxruntime_over_torch_time']} (max |logit diff| "
                     f"{r['onnx_max_abs_logit_diff']:.2g}); on chip {p['neurons_on_chip']:,} neurons, "
                     f"{p['synapses_on_chip']:,} synapses ({p['synapses_spike_fed']:,} spike-fed, "
                     f"{p['synapses_graded_fed']:,} graded-fed), {p['host_ops']} host ops "
                     f"{json.dumps(p['host_ops_by_kind'])}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["tiny", "paper"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--format", choices=["table", "json"], default="table")
    ap.add_argument("--json", type=Path, default=default_path("export"),
                    help="write the results here (default: %(default)s)")
    ap.add_argument("--no-json", action="store_true", help="print only")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="strl_bench_export_") as tmp:
        results = [bench_preset(p, args.repeats, Path(tmp)) for p in args.presets]
    print(json.dumps(results, indent=2) if args.format == "json" else render(results))
    if not args.no_json:
        out = {"schema_version": 2, "benchmark": "bench_export",
               "machine": machine(packages=("torch", "numpy", "onnx", "onnxruntime", "nir")),
               "settings": {"presets": args.presets, "repeats": args.repeats,
                            "timing": "best of repeats per export target"},
               "presets": results}
        print(f"wrote {write_json(args.json, out)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
