"""reports.sweep: each point trains for the asked steps, lands in sweep.json, and a rerun resumes."""

from __future__ import annotations

import json
from pathlib import Path

from strl.reports.sweep import SweepPoint, run_sweep

TINY = {"d_model": 16, "n_heads": 2, "d_hidden": 32, "n_layers": 1, "t_steps": 2}


def test_sweep_rows_and_resume(tmp_path: Path) -> None:
    points = (SweepPoint("a", TINY), SweepPoint("b", {**TINY, "attention_scale": "learnable"}))
    path = run_sweep(tmp_path, points[:1], steps=5, mazes=120, cache_dir=tmp_path / "cache")
    first = json.loads(path.read_text())["rows"]
    assert [r["name"] for r in first] == ["a"] and first[0]["history"][-1]["step"] == 5
    assert first[0]["model_config"]["attention"] == "bidirectional"
    run_sweep(tmp_path, points, steps=5, mazes=120, cache_dir=tmp_path / "cache")  # "a" is not trained again
    rows = json.loads(path.read_text())["rows"]
    assert [r["name"] for r in rows] == ["a", "b"] and rows[0] == first[0]
    assert rows[1]["model_config"]["attention_scale"] == "learnable" and (tmp_path / "sweep.png").stat().st_size > 0
    run_sweep(tmp_path, (SweepPoint("c", TINY, mazes=90, train={"lr": 2e-3}),), steps=5, mazes=120,
              cache_dir=tmp_path / "cache")
    last = json.loads(path.read_text())["rows"][-1]
    assert (last["name"], last["mazes"], last["train_overrides"]) == ("c", 90, {"lr": 2e-3})
