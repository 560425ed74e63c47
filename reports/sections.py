"""What a study or data source adds to the rendered report (`Section`), and the helpers every part of
the report is built from (Markdown tables, PNG figures, means over seeds, percentages).

Each study or data source declares its own `Section` in its own module; `strl.reports.grid.report_sections`
lists them and `strl.reports.render` renders those that apply, naming none of them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pandas as pd

from strl.files import atomic_path
from strl.reports.results import Results
from strl.reports.tables import mean_std

__all__ = ["Section", "md", "figure", "stat", "acc", "acc_std", "success", "pct", "pts", "dataflows"]


def _no_lines(results: Results) -> list[str]:
    return []


def _no_parts(results: Results, figs: Path) -> list[str]:
    return []


@dataclass(frozen=True)
class Section:
    """One study's or data source's part of the report. `applies` says whether a results folder holds
    what it reports; where it does, `summary` gives its lines of "What the numbers mean",
    `among_tables` its Markdown parts after the grid's closed-loop table, and `parts` its own
    sections after the grid's tables (figures written into `figs`). `study` names a
    `<study>.json` at the folder's top that `load_results` reads into `Results.studies`, checked
    against `study_schema` (a JSON Schema, `strl.reports.schema`; None: any object)."""

    name: str
    applies: Callable[[Results], bool]
    parts: Callable[[Results, Path], list[str]] = _no_parts
    summary: Callable[[Results], list[str]] = _no_lines
    among_tables: Callable[[Results], list[str]] = _no_lines
    study: str | None = None
    study_schema: dict | None = None


def md(df: pd.DataFrame) -> str:
    """A table as Markdown, or a placeholder when it is empty."""
    return df.to_markdown(index=False, disable_numparse=True) if not df.empty else "_no finished runs_"


def figure(path: Path, draw: Callable, figsize: tuple[float, float] = (6, 4)) -> str:
    """Draw one figure (`draw(ax)`) into the PNG at `path` (off-screen: the Agg backend); return its file name."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=figsize)
    draw(ax)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path.name


def stat(results: Results, model: str, get: Callable) -> tuple[float, float] | None:
    """Mean and std over a model's finished runs of `get(run)`; None without runs."""
    runs = results.runs.get(model)
    return mean_std([get(r) for r in runs]) if runs else None


def acc(results: Results, model: str) -> float | None:
    st = stat(results, model, lambda r: r.test["accuracy"])
    return st[0] if st else None


def acc_std(results: Results, model: str) -> float:
    st = stat(results, model, lambda r: r.test["accuracy"])
    return st[1] if st else 0.0


def success(results: Results, model: str) -> float | None:
    st = stat(results, model, lambda r: r.closed_loop["success_rate"])
    return st[0] if st else None


def pct(v: float | None) -> str:
    return "n/a" if v is None else f"{100 * v:.2f}%"


def pts(a: float, b: float) -> str:
    return f"{100 * (a - b):+.1f} points"


def dataflows(results: Results) -> list[str]:
    """The dataflows the folder's energy reports were priced under."""
    return sorted({r.energy.get("dataflow", {}).get("name", "profile") for runs in results.runs.values()
                   for r in runs if r.energy})
