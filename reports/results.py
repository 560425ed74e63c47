"""Load a results folder written by `strl.reports.grid.run_grid` (the renderer computes nothing else)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from strl.errors import DataError

__all__ = ["RunResult", "Results", "load_results", "GRID_KEYS"]

GRID_KEYS = ("preset", "seeds", "models", "model_config", "data_config", "train_config")  # what the renderer reads


@dataclass(frozen=True)
class RunResult:
    model: str
    seed: int
    history: list[dict]
    test: dict  # the data's held-out split (its "split" says which: test on the grids, val for a source without one)
    closed_loop: dict
    energy: dict | None


@dataclass(frozen=True)
class Results:
    root: Path
    grid: dict
    runs: dict[str, list[RunResult]]  # model -> runs over seeds (only finished ones)
    baselines: dict[str, dict]  # obs -> blind baselines
    studies: dict[str, object] = field(default_factory=dict)  # study -> its <study>.json, for each asked and present


def _read(path: Path) -> object:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: not valid JSON ({exc.msg})") from None


def load_results(root: Path, studies: Sequence[str] = ()) -> Results:
    """Read grid.json, baselines-*.json, every finished <model>/seed<k>/ folder and the `<study>.json`
    of each of `studies` that the folder holds (a study's own results, beside the grid's)."""
    root = Path(root)
    if not (root / "grid.json").is_file():
        raise DataError(f"{root}: not a results folder (no grid.json)")
    grid = _read(root / "grid.json")
    missing = [k for k in GRID_KEYS if not isinstance(grid, dict) or k not in grid]
    if missing or not isinstance(grid["models"], dict) or not all(isinstance(m, str) and "/" not in m
                                                                  and m not in (".", "..")
                                                                 for m in grid["models"]):
        what = f"lacks {', '.join(missing)}" if missing else "has a models entry that is not a mapping of row names"
        raise DataError(f"{root / 'grid.json'}: not a grid description ({what})")
    runs: dict[str, list[RunResult]] = {}
    for model in grid["models"]:
        for seed_dir in sorted((root / model).glob("seed*"), key=lambda p: int(p.name[4:])):
            if not (seed_dir / "test_metrics.json").is_file():
                continue
            tm = _read(seed_dir / "test_metrics.json")
            energy = _read(seed_dir / "energy.json") if (seed_dir / "energy.json").is_file() else None
            runs.setdefault(model, []).append(RunResult(
                model, int(seed_dir.name[4:]), _read(seed_dir / "metrics.json"), tm["test"], tm["closed_loop"],
                energy))
    baselines = {p.stem.removeprefix("baselines-"): _read(p) for p in sorted(root.glob("baselines-*.json"))}
    found = {s: _read(root / f"{s}.json") for s in studies if (root / f"{s}.json").is_file()}
    return Results(root, grid, runs, baselines, found)
