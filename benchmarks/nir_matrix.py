"""The README's NIR compatibility matrix, measured: every installed reader of export/readers.py
on the segments of a checkpoint's export (the paper STRL of `make run`, and a spike-driven one
when given), through `strl-export --to nir --verify-with`.

    .venv/bin/python benchmarks/nir_matrix.py [--checkpoint runs/demo/strl-causal/best.pt]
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

from export.cli import main as export_main  # noqa: E402
from export.readers import READERS  # noqa: E402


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


def _why(row: dict) -> str:
    if row["error"]:
        return row["error"]
    if row["spike_agreement"] is not None and row["spike_agreement"] < 1:
        return f"spike agreement {row['spike_agreement']:.3f}"
    return "output differs"


def render(results: dict[str, dict], missing: list[str]) -> str:
    lines = ["| model | bias-free layers | reader | version | segments imported / run / spike-exact | whole graph | not exact |",
             "|---|---|---|---|---|---|---|"]
    for key, report in results.items():
        model, bias_free = key.rsplit(" / ", 1)
        for name, r in report.items():
            bad = [f"{s} ({_why(row)})" for s, row in r["segments"].items() if not row["exact"]]
            counts = f"{r['imported']} / {r['ran']} / {r['exact']} of {r['segments_total']}"
            lines.append(f"| {model} | {bias_free} | {name} | {r['version']} | {counts} | {r['whole_graph']} | {', '.join(bad) or '-'} |")
    if missing:
        lines.append(f"\nnot installed here, not measured: {', '.join(missing)}")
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
    cache = args.cache_dir or (args.checkpoint.parents[1] / "cache" if (args.checkpoint.parents[1] / "cache").is_dir() else None)
    results = {f"{name} / {bf}": measure(ck, installed, args.limit, cache, bf) for name, ck in models.items() for bf in args.bias_free}
    write_json(args.out, {"machine": machine(), "checkpoints": {k: str(v) for k, v in models.items()}, "limit": args.limit,
                          "results": results, "not_installed": missing})
    print(render(results, missing))
    return 0


if __name__ == "__main__":
    sys.exit(main())
