"""The NIR compatibility matrix of docs/deploying.md, measured: every installed reader of export/nir/readers.py
on the segments of a checkpoint's export (the paper STRL of `make run`, and a spike-driven one
when given), through `strl-export --to nir --verify-with`.

    make readers-env   # .venv-readers: every reader of export/nir/readers.py (Spyx brings JAX)
    .venv-readers/bin/python benchmarks/nir_matrix.py [--checkpoint runs/demo/strl-causal/best.pt]
        [--spike-driven CKPT] [--limit 8] [--out benchmarks/results/nir_matrix.json]

Writes the JSON (each reader's per-segment verdicts, the machine facts) and prints the Markdown
table: model, how bias-free layers are written (`--bias-free`), reader, version, segments imported /
run / spike-exact, the whole graph's verdict and the segments that are not exact. Readers that are
not installed here are listed as such, never guessed.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import tempfile
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _results import machine, write_json  # noqa: E402

from strl.export.cli import main as export_main  # noqa: E402
from strl.export.nir.readers import READERS  # noqa: E402


def measure(ckpt: Path, readers: list[str], limit: int, cache_dir: Path | None, bias_free: str) -> dict:
    """The --verify-with report of one checkpoint (exit 1, some segment not exact, is a result too)."""
    with tempfile.TemporaryDirectory() as tmp:
        args = ["--to", "nir", str(ckpt), "-o", str(Path(tmp) / "m.nir"), "--verify-with", ",".join(readers),
                "--bias-free", bias_free, "--limit", str(limit), "--format", "json"]
        args += ["--cache-dir", str(cache_dir)] if cache_dir else []
        out, err = io.StringIO(), io.StringIO()
        with redirect_stdout(out), redirect_stderr(err):
            rc = export_main(args)
    if rc not in (0, 1):
        raise SystemExit(f"error: strl-export failed on {ckpt}: {err.getvalue().strip()}")
    return json.loads(out.getvalue())["verify_with"]


# Why a reader is not exact, read from its importer's source (the versions the matrix names). A
# cause stated here is checked by the matrix itself: the reader's row shows the mismatch it predicts.
CAUSES: dict[str, str] = {
    "snntorch": "-",
    "norse": "-",
    "nirtorch": "`nir_interpreter.py` `_default_map_affine` sets `module.weight.bias`, not `module.bias`: every Affine "
                "keeps torch's random bias; `--bias-free linear` rescues only the bias-free layers (our LIF for it "
                "follows the NIR equations)",
    "sinabs": "`sinabs/nir.py` maps `nir.LIF` to `LIFSqueeze(tau_mem=tau)`: tau read in time steps (decay "
              "exp(-1/tau)), `r` ignored, trunc(v / v_threshold) spikes a step (MultiSpike), each subtracting the "
              "threshold (tested); pins nir <= 1.0.4 (installed with --no-deps on nir 1.0.8)",
    "rockpool": "`rockpool/nn/modules/torch/nir.py` reads `node.tau_mem` of a `nir.LIF`, which has `tau`; pins nir <= "
                "1.0.4 (installed with --no-deps on nir 1.0.8)",
    "spyx": "`spyx.nn.LIF` spikes from the membrane before this step's input (one step late), subtracts the threshold, "
            "ignores `r`; builds only the chain from `input` to `output`; JAX's float32 matmul rounds "
            "differently from torch's",
}
NOT_ON_PYPI = ("the NIR project's Lava converter (`paper/nir_to_lava.py` in neuromorphs/NIR) is a script, not a "
               "package, so it is not measured; our Lava path is `--to netx` / `--to lava` (docs/deploying.md)")


def _not_exact(segments: dict[str, dict]) -> str:
    """The segments that are not exact, summarised: each distinct error, the range of spike agreement,
    and the largest output difference of those whose spikes agree."""
    bad = {s: r for s, r in segments.items() if not r["exact"]}
    if not bad:
        return "-"
    parts = []
    errors = sorted({r["error"] for r in bad.values() if r["error"]})
    parts += [f"{sum(r['error'] == e for r in bad.values())} fail: {e}" for e in errors]
    agree = [r["spike_agreement"] for r in bad.values() if not r["error"] and r["spike_agreement"] is not None
             and r["spike_agreement"] < 1]
    if agree:
        parts.append(f"{len(agree)} with spike agreement {min(agree):.3f}-{max(agree):.3f}")
    rest = [s for s, r in bad.items() if not r["error"] and (r["spike_agreement"] is None or r["spike_agreement"] == 1)]
    if rest:
        diffs = [bad[s].get("output_max_abs_diff") for s in rest]
        worst = max((d for d in diffs if d is not None), default=None)
        parts.append(f"{', '.join(rest)}: output differs" + (f" (max {worst:.2g})" if worst is not None else ""))
    return "; ".join(parts)


def render(results: dict[str, dict], missing: list[str]) -> str:
    lines = ["| model | bias-free layers | reader | version | segments imported / run / spike-exact | whole graph | "
             "not exact | cause (its source) |",
             "|---|---|---|---|---|---|---|---|"]
    for key, report in results.items():
        model, bias_free = key.rsplit(" / ", 1)
        for name, r in report.items():
            counts = f"{r['imported']} / {r['ran']} / {r['exact']} of {r['segments_total']}"
            cause = CAUSES.get(name, "-") if r["exact"] != r["segments_total"] else "-"
            lines.append(f"| {model} | {bias_free} | {name} | {r['version']} | {counts} | {r['whole_graph']} | "
                         f"{_not_exact(r['segments'])} | {cause} |")
    if missing:
        lines.append(f"\nnot installed here, not measured: {', '.join(missing)} (`make readers-env` "
                     "installs every reader)")
    lines.append(f"\nNot measured: {NOT_ON_PYPI}.")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", type=Path, default=ROOT / "runs" / "demo" / "strl-causal" / "best.pt")
    p.add_argument("--spike-driven", type=Path, default=None, help="a spike-driven STRL checkpoint to measure too")
    p.add_argument("--cache-dir", type=Path, default=None)
    p.add_argument("--limit", type=int, default=8)
    p.add_argument("--bias-free", nargs="+", default=["affine", "linear"], choices=["affine", "linear"],
                   help="the export's --bias-free settings to measure")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "nir_matrix.json")
    args = p.parse_args(argv)
    installed = [n for n, r in READERS.items() if r.version() is not None]
    missing = [n for n in READERS if n not in installed]
    models = {"paper STRL": args.checkpoint, **({"spike-driven STRL": args.spike_driven} if args.spike_driven else {})}
    cache = args.cache_dir or (args.checkpoint.parents[1] / "cache"
                               if (args.checkpoint.parents[1] / "cache").is_dir() else None)
    results = {f"{name} / {bf}": measure(ck, installed, args.limit, cache, bf) for name, ck in models.items()
               for bf in args.bias_free}
    write_json(args.out, {"machine": machine(),
                          "checkpoints": {k: str(v) for k, v in models.items()}, "limit": args.limit,
                          "results": results, "not_installed": missing})
    print(render(results, missing))
    return 0


if __name__ == "__main__":
    sys.exit(main())
