"""What a study or data source adds to the rendered report (`Section`), and the helpers every part of
the report is built from (Markdown tables, PNG figures, means over seeds, percentages).

Each study or data source declares its own `Section` in its own module; `strl.reports.grid.report_sections`
lists them and `strl.reports.render` renders those that apply, naming none of them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import pandas as pd
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.text import Annotation, Text
from matplotlib.transforms import Bbox

from strl.files import atomic_path
from strl.reports.results import Results
from strl.reports.tables import mean_std

__all__ = ["Section", "md", "figure", "draw_figure", "label_points", "place_labels", "text_box", "LABEL_GID",
           "stat", "acc", "acc_std", "success", "pct", "pts", "dataflows"]

LABEL_GID = "strl-point-label"  # the gid of a point label that `place_labels` moves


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


def _cell(value: object) -> object:
    """A table cell as Markdown text: a `|` in a string (`P(a | x, y, a_prev)`) escaped, so it cannot end
    the cell; numbers pass as they are (tabulate formats them)."""
    return value.replace("|", "\\|") if isinstance(value, str) else value


def md(df: pd.DataFrame) -> str:
    """A table as Markdown (pipes in headers and cells escaped), or a placeholder when it is empty."""
    if df.empty:
        return "_no finished runs_"
    safe = df.apply(lambda col: col.map(_cell)).rename(columns=_cell)
    return safe.to_markdown(index=False, disable_numparse=True)


def draw_figure(draw: Callable, figsize: tuple[float, float] = (6, 4)) -> Figure:
    """A figure of one axes drawn by `draw(ax)` on matplotlib's Agg canvas (no pyplot, no display),
    laid out, with its point labels placed for that layout (`place_labels`)."""
    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    draw(ax)
    fig.tight_layout()
    for a in fig.axes:
        place_labels(a)
    return fig


def figure(path: Path, draw: Callable, figsize: tuple[float, float] = (6, 4)) -> str:
    """Draw one figure (`draw(ax)`, `draw_figure`) into the PNG at `path`; return its file name."""
    fig = draw_figure(draw, figsize)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    return path.name


def label_points(ax: Axes, xs: Sequence[float], ys: Sequence[float], texts: Sequence[str],
                 colors: Sequence[str] | None = None, fontsize: float = 7) -> list[Annotation]:
    """Label each point (x, y) with its text, placed where no label covers another label or a point
    (`place_labels`); a label pushed away from its point is joined to it by a thin line."""
    out = []
    for k, (x, y, text) in enumerate(zip(xs, ys, texts)):
        colour = colors[k] if colors is not None else "black"
        a = ax.annotate(text, (x, y), xytext=(5, 3), textcoords="offset points", fontsize=fontsize, color=colour,
                        gid=LABEL_GID, annotation_clip=False,
                        bbox={"boxstyle": "square,pad=0.05", "facecolor": "white", "edgecolor": "none", "alpha": 0.75},
                        arrowprops={"arrowstyle": "-", "lw": 0.5, "color": colour, "shrinkA": 0, "shrinkB": 4})
        a.set_in_layout(False)  # the labels move after the layout: they must not change it
        out.append(a)
    place_labels(ax)
    return out


def _ring(radius: float) -> list[tuple[float, float, str, str]]:
    """Offsets (points) and alignments of a label around its point, nearest first: right, left, above,
    below, then the diagonals."""
    d = radius * 0.7
    return [(radius, 0, "left", "center"), (-radius, 0, "right", "center"), (0, radius, "center", "bottom"),
            (0, -radius, "center", "top"), (d, d, "left", "bottom"), (d, -d, "left", "top"),
            (-d, d, "right", "bottom"), (-d, -d, "right", "top")]


_RINGS_PT = (6.0, 14.0, 24.0, 36.0, 50.0)  # label distances from the point tried in turn
_POINT_RADIUS_PT = 4.5  # a scatter marker of s ~ 50 (points^2), with a margin


def place_labels(ax: Axes) -> None:
    """Move every point label of `ax` (gid LABEL_GID) to the nearest offset where its box meets no
    label placed before it, no labelled point and no edge of the axes (greedy, in drawing order);
    where none is free, the offset that overlaps least. Call again after the layout changes."""
    labels = [t for t in ax.texts if t.get_gid() == LABEL_GID]
    if not labels:
        return
    fig = ax.figure
    renderer = fig.canvas.get_renderer()
    px = fig.dpi / 72.0
    r = _POINT_RADIUS_PT * px
    taken = [Bbox.from_bounds(x - r, y - r, 2 * r, 2 * r) for x, y in (ax.transData.transform(a.xy) for a in labels)]
    frame = ax.get_window_extent(renderer)
    candidates = [c for radius in _RINGS_PT for c in _ring(radius)]
    for a in labels:
        costs = []
        for cand in candidates:
            cost = _overlap(a, cand, renderer, taken, frame)
            costs.append(cost)
            if cost == 0:
                break
        dx, dy, ha, va = candidates[costs.index(min(costs))]
        _move(a, (dx, dy, ha, va))
        if a.arrow_patch is not None:  # a leader line only for a label away from its point
            a.arrow_patch.set_visible(abs(dx) + abs(dy) > 2 * _RINGS_PT[0])
        taken.append(text_box(a, renderer))


def text_box(a: Text, renderer) -> Bbox:
    """The display box of a text's own glyphs (an annotation's leader line left out)."""
    if isinstance(a, Annotation):
        a.update_positions(renderer)
    return Text.get_window_extent(a, renderer)


def _move(a: Annotation, cand: tuple[float, float, str, str]) -> None:
    a.xyann = cand[:2]
    a.set_horizontalalignment(cand[2])
    a.set_verticalalignment(cand[3])


def _overlap(a: Annotation, cand: tuple[float, float, str, str], renderer, taken: list[Bbox], frame: Bbox) -> float:
    """Pixels of label `a` at `cand` that cover a taken box or lie outside the axes."""
    _move(a, cand)
    box = text_box(a, renderer)
    return (sum(_area(Bbox.intersection(box, t)) for t in taken) + _area(box)
            - _area(Bbox.intersection(box, frame)))


def _area(box: Bbox | None) -> float:
    return 0.0 if box is None else max(box.width, 0.0) * max(box.height, 0.0)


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
