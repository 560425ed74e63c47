"""Load a results folder written by `strl.reports.grid.run_grid` (the renderer computes nothing else).

Every file is checked on load against its schema (`strl.reports.schema`: sizes, depth, types, the
fields the readers use), so a hand-edited or truncated folder is refused in one line before anything
is rendered or written."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

from strl.errors import DataError
from strl.reports import schema

__all__ = ["RunResult", "Results", "load_results"]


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


_SEED = re.compile(r"seed(0|[1-9][0-9]{0,5})")  # <row>/seed<k>/: k a plain number, as run_grid writes it


def load_results(root: Path, studies: Sequence[str] | Mapping[str, dict | None] = ()) -> Results:
    """Read grid.json, baselines-*.json, every finished <model>/seed<k>/ folder and the `<study>.json`
    of each of `studies` that the folder holds (a study's own results, beside the grid's), each checked
    against its schema (`studies` a mapping: study -> schema, None for any object)."""
    root = Path(root)
    if not (root / "grid.json").is_file():
        raise DataError(f"{root}: not a results folder (no grid.json)")
    grid = schema.load_json(root / "grid.json", schema.GRID)
    runs: dict[str, list[RunResult]] = {}
    for model in grid["models"]:
        seeds = [p for p in (root / model).glob("seed*") if _SEED.fullmatch(p.name) and p.is_dir()]
        for seed_dir in sorted(seeds, key=lambda p: int(p.name[4:])):
            if not (seed_dir / "test_metrics.json").is_file():
                continue
            tm = schema.load_json(seed_dir / "test_metrics.json", schema.TEST_METRICS)
            energy = (schema.load_json(seed_dir / "energy.json", schema.ENERGY)
                      if (seed_dir / "energy.json").is_file() else None)
            history = schema.load_json(seed_dir / "metrics.json", schema.METRICS)
            runs.setdefault(model, []).append(RunResult(model, int(seed_dir.name[4:]), history, tm["test"],
                                                        tm["closed_loop"], energy))
    baselines = {p.stem.removeprefix("baselines-"): schema.load_json(p, schema.BASELINES)
                 for p in sorted(root.glob("baselines-*.json"))}
    wanted = studies if isinstance(studies, Mapping) else dict.fromkeys(studies)
    found = {s: schema.load_json(root / f"{s}.json", sch or schema.STUDY) for s, sch in wanted.items()
             if (root / f"{s}.json").is_file()}
    return Results(root, grid, runs, baselines, found)
