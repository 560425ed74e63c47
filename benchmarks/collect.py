"""Fold every benchmark's result file into one `benchmarks/results.json` and a Markdown table.

    .venv/bin/python benchmarks/collect.py      (make bench runs it last)

Reads `benchmarks/results/{train_paper,train,train_fused_amd_epyc,decode,decode_spike_driven,data,energy,
fixed_point}.json`
(each written by its own script, with the machine and commit it ran on; `decode_spike_driven.json`
is a `bench_decode.py --models spike-driven` run, whose rows join decode.json's, and
`fixed_point_amd_epyc.json` and `energy_amd_epyc.json` runs of their scripts on an AMD EPYC,
whose rows replace the Xeon's; `train_paper.json` is a `bench_train.py --presets tiny small paper` run, whose tiny and
small rows a later `train.json` replaces;
`train_fused_amd_epyc.json` adds only its `--step-kernel fused` rows) and writes, under self-explaining keys,
every figure issue 12 asks for, each with the file, commit and date it came from:
  train_step_speedup_vs_spikingjelly, train_step_speedup_vs_reference, train_flop_fraction_of_matmul,
  closed_loop_speedup_vs_recompute, decisions_per_second, maze_50k_seconds,
  counting_overhead_vs_inference, fixed_point_speedup_vs_lava.
A missing source file leaves its figures out and says so under `missing`; nothing is invented.
`benchmarks/results.md` is the same content as tables (pandas), which docs/speed.md links.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))  # _results

from _results import RESULTS, machine, write_json  # noqa: E402

from strl import files  # noqa: E402


def _load(name: str) -> dict[str, Any] | None:
    path = RESULTS / f"{name}.json"
    return json.loads(path.read_text()) if path.is_file() else None


def _source(name: str, blob: dict[str, Any]) -> dict[str, Any]:
    m = blob.get("machine", {})
    commit = m.get("git_commit")
    return {"file": f"benchmarks/results/{name}.json", "commit": commit[:10] if commit else None,
            "modified_files": len(m.get("git_modified_files") or []), "date_utc": m.get("date_utc"),
            "cores": m.get("usable_cores"), "torch": (m.get("packages") or {}).get("torch"),
            "threads": m.get("torch_threads"),
            "load_1m": (m.get("load_average_1m_5m_15m") or [None])[0],
            # the CPU each figure was measured on (files older than the "cpu" facts name only the processor)
            "cpu": (m.get("cpu") or {}).get("model") or m.get("processor"),
            "native_bf16": (m.get("cpu") or {}).get("native_bf16")}


def train_figures(blob: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {"train_step_speedup_vs_spikingjelly": {}, "train_step_speedup_vs_reference": {},
                           "train_flop_fraction_of_matmul": {}}
    for preset, row in blob["presets"].items():
        strl = row["strl"]
        for key, peer in (("train_step_speedup_vs_spikingjelly", "spikingjelly"),
                          ("train_step_speedup_vs_reference", "eager")):
            if peer in row:
                out[key][preset] = {"ratio": round(row[f"train_step_speedup_vs_{peer}"], 2),
                                    "strl_s_per_step": round(strl["seconds_per_step"], 4),
                                    "peer_s_per_step": round(row[peer]["seconds_per_step"], 4),
                                    "strl_peak_rss_mb": round(strl["peak_rss_mb"]),
                                    "peer_peak_rss_mb": round(row[peer]["peak_rss_mb"])}
        if "train_flop_fraction_of_matmul" in strl:
            out["train_flop_fraction_of_matmul"][preset] = {
                "fraction": round(strl["train_flop_fraction_of_matmul"], 3),
                "gflop_per_step": round(strl["flops_per_step"] / 1e9, 1),
                "achieved_gflops": round(strl["achieved_gflops"], 1),
                "matmul_2048_gflops": round(strl["matmul_2048_gflops"], 1)}
        fused = row.get("strl-fused")
        if fused is not None and "eager" in row:  # --step-kernel fused, a row of its own
            out["train_step_speedup_vs_reference"][f"{preset} fused"] = {
                "ratio": round(row["fused_train_step_speedup_vs_eager"], 2),
                "strl_s_per_step": round(fused["seconds_per_step"], 4),
                "peer_s_per_step": round(row["eager"]["seconds_per_step"], 4),
                "strl_peak_rss_mb": round(fused["peak_rss_mb"]), "peer_peak_rss_mb": round(row["eager"]["peak_rss_mb"])}
            if "achieved_gflops" in fused:
                # against the higher matmul rate either process measured in the run: a process that measured
                # its own rate low (load) would otherwise inflate its fraction
                rate = max(fused["matmul_2048_gflops"], strl.get("matmul_2048_gflops", 0.0))
                out["train_flop_fraction_of_matmul"][f"{preset} fused"] = {
                    "fraction": round(fused["achieved_gflops"] / rate, 3),
                    "gflop_per_step": round(fused["flops_per_step"] / 1e9, 1),
                    "achieved_gflops": round(fused["achieved_gflops"], 1), "matmul_2048_gflops": round(rate, 1)}
    return out


def fused_train_figures(blob: dict[str, Any]) -> dict[str, Any]:
    """Only the `--step-kernel fused` rows of a bench_train.py run (its other rows stay those of train.json)."""
    return {key: {row: v for row, v in rows.items() if row.endswith(" fused")}
            for key, rows in train_figures(blob).items()}


def decode_figures(blob: dict[str, Any]) -> dict[str, Any]:
    speed, rate = {}, {}
    for r in blob["rows"]:
        key = f"{r['preset']} {r['model']} max_len {r['max_len']}"
        speed[key] = {"ratio": r["closed_loop_speedup_vs_recompute"], "horizon": r["horizon"],
                      "episodes": r["episodes"],
                      "steps_decoded_incrementally": r["steps_decoded_incrementally"],
                      "same_outcome": r["same_outcome"],
                      **({"check": r["check"]} if "check" in r else {})}
        rate[key] = {"incremental": r["decisions_per_second_incremental"],
                     "full_recompute": r["decisions_per_second_full"]}
    return {"closed_loop_speedup_vs_recompute": speed, "decisions_per_second": rate}


def data_figures(blob: dict[str, Any]) -> dict[str, Any]:
    r = blob["rows"][0]
    return {"maze_50k_seconds": {"seconds": r.get("maze_50k_seconds"),
                                 "workers": max(int(k) for k in r["seconds_by_workers"]),
                                 "parallel_speedup_vs_one_process": r["parallel_speedup_vs_one_process"],
                                 "cache_load_s": r["cache_load_s"]}}


def energy_figures(blob: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for run in blob["runs"]:
        rows = {x["method"]: x for x in run["rows"]}
        out[f"{run['preset']} {run['kind']}"] = {m: rows[m]["ratio_vs_plain"] for m in rows if m != "plain"}
    return {"counting_overhead_vs_inference": out}


def fixed_point_figures(blob: dict[str, Any]) -> dict[str, Any]:
    return {"fixed_point_speedup_vs_lava": {r["network"]: {"steady_state": round(r["speedup"], 1),
                                                           "from_cold": round(r["cold_speedup"], 1),
                                                           "bit_exact": r["bit_exact"]} for r in blob["rows"]}}


SOURCES = {"train_paper": train_figures, "train": train_figures, "train_fused_amd_epyc": fused_train_figures,
           "decode": decode_figures,
           "decode_spike_driven": decode_figures, "data": data_figures,
           "energy": energy_figures, "energy_amd_epyc": energy_figures,
           "fixed_point": fixed_point_figures, "fixed_point_amd_epyc": fixed_point_figures}


def collect() -> dict[str, Any]:
    figures: dict[str, Any] = {}
    sources, missing = {}, []
    for name, fold in SOURCES.items():
        blob = _load(name)
        if blob is None:
            missing.append(f"benchmarks/results/{name}.json")
            continue
        # a later source's rows replace an earlier one's (train after train_paper)
        for key, value in fold(blob).items():
            if key in figures and isinstance(value, dict):
                merged = {**figures[key]["values"], **value}
                sources_of = {**figures[key]["row_sources"], **{row: name for row in value}}
                figures[key] = {"source": name, "values": merged, "row_sources": sources_of}
            else:
                figures[key] = {"source": name, "values": value,
                                "row_sources": {row: name for row in value} if isinstance(value, dict) else {}}
        sources[name] = _source(name, blob)
    return {"schema_version": 1, "collected_on": machine(), "sources": sources, "missing": missing, "figures": figures}


def markdown(result: dict[str, Any]) -> str:
    parts = ["# Benchmark results", "",
             "Every figure is a ratio against a named peer measured in the same run (`make bench`), on the machine and "
             "commit of its source file. Written by `benchmarks/collect.py` from `benchmarks/results/*.json`.", ""]
    src = pd.DataFrame.from_dict(result["sources"], orient="index")
    parts += ["## Sources", "", src.to_markdown(), ""]
    for key, fig in result["figures"].items():
        flat = {name: _flat(v) for name, v in fig["values"].items()}
        names = sorted(set(fig["row_sources"].values()) or {fig["source"]})
        parts += [f"## `{key}`", "", "from " + ", ".join(f"`{result['sources'][n]['file']}`" for n in names), "",
                  pd.DataFrame.from_dict(flat, orient="index").to_markdown() if flat else "(none)", ""]
    if result["missing"]:
        parts += ["Missing (not run): " + ", ".join(result["missing"]), ""]
    return "\n".join(parts)


def _flat(v: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(v, dict):
        return {prefix or "value": v}
    out: dict[str, Any] = {}
    for k, x in v.items():
        out.update(_flat(x, f"{prefix}{k}.") if isinstance(x, dict) else {f"{prefix}{k}": x})
    return out


def main() -> None:
    result = collect()
    write_json(ROOT / "benchmarks" / "results.json", result)
    files.write_text(ROOT / "benchmarks" / "results.md", markdown(result))
    print(f"wrote benchmarks/results.json and benchmarks/results.md ({len(result['figures'])} figures; missing: "
          f"{result['missing']})")


if __name__ == "__main__":
    main()
