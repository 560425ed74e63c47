"""Tables and text that fit the terminal they are printed on.

The width is the terminal's (`COLUMNS`, else the size of the terminal stdout is on: Python's
`shutil.get_terminal_size`), `FALLBACK_COLUMNS` where there is none (a pipe, a file). A table
never cuts a token: a name (a layer, a profile, a path) or a number stays on one line whole, a
column whose cells hold spaces (prose: a basis, a verdict) wraps between words, and a column
name stays whole. A table too wide for the width is split into parts, each repeating the columns
that name a row (a layer's name; a profile and an op) beside as many of the other columns as fit.
"""

from __future__ import annotations

import io
import shutil
import textwrap
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from rich.console import Console
from rich.table import Table

__all__ = ["FALLBACK_COLUMNS", "terminal_width", "fit_table", "wrap_lines"]

FALLBACK_COLUMNS = 100  # no terminal to ask: the width the tables are made readable at
_MIN_COLUMNS = 40  # narrower than this, a table of names and numbers cannot be laid out at all
_RULE = 3  # rich's default box: each column adds its two padding spaces and one rule
_EDGE = 1  # and the table its closing rule


def terminal_width() -> int:
    """The terminal's width in characters (COLUMNS first), FALLBACK_COLUMNS without one."""
    return max(_MIN_COLUMNS, shutil.get_terminal_size((FALLBACK_COLUMNS, 24)).columns)


@dataclass(frozen=True)
class _Column:
    """A column's text and the widths it can take: `least` keeps every token whole, `most` puts
    every cell on one line."""

    header: str
    cells: tuple[str, ...]

    @property
    def prose(self) -> bool:  # a name or cells with spaces wrap between their words
        return any(" " in c for c in (self.header, *self.cells))

    @property
    def numeric(self) -> bool:
        return all(_is_number(c) for c in self.cells)

    @property
    def least(self) -> int:
        if self.prose:
            return max(*(len(w) for c in (self.header, *self.cells) for w in c.split()), 1)
        return max(len(self.header), *(len(c) for c in self.cells), 1)  # a column name is whole: what one greps for

    @property
    def most(self) -> int:
        return max(self.least, len(self.header), *(len(c) for c in self.cells))


def _is_number(text: str) -> bool:
    if text in ("-", ""):
        return True
    try:
        float(text)
    except ValueError:
        return False
    return True


def _span(widths: Iterable[int]) -> int:
    widths = list(widths)
    return sum(widths) + _RULE * len(widths) + _EDGE


def _key(columns: Sequence[_Column]) -> int:
    """How many leading columns name a row: the fewest leading text columns whose cells tell every
    row apart (a layer's name; a profile and an op), else all leading text columns (at least one)."""
    n = 0
    while n < len(columns) and not columns[n].numeric:
        n += 1
        if len(set(zip(*(c.cells for c in columns[:n])))) == len(columns[0].cells):
            return n
    return max(n, 1)


def _parts(columns: Sequence[_Column], width: int) -> list[list[int]]:
    """The columns of each part: the row's name (`_key`), then as many of the other columns (in
    order) as fit beside it at their least widths; one part when everything fits. The parts are
    as even as their number allows (the narrowest budget that needs no more parts than `width`)."""
    key = _key(columns)
    if _span(c.least for c in columns) <= width or len(columns) <= key + 1:
        return [list(range(len(columns)))]
    parts = _packed(columns, key, width)
    for budget in range(_span(c.least for c in columns[:key]), width):
        even = _packed(columns, key, budget)
        if len(even) <= len(parts):
            return even
    return parts


def _packed(columns: Sequence[_Column], key: int, budget: int) -> list[list[int]]:
    """Greedy parts within `budget` characters, each led by the key columns (a column too wide for
    any part gets one of its own)."""
    head = list(range(key))
    parts: list[list[int]] = [list(head)]
    for i in range(key, len(columns)):
        if len(parts[-1]) > key and _span(columns[j].least for j in [*parts[-1], i]) > budget:
            parts.append(list(head))
        parts[-1].append(i)
    return parts


def _widths(columns: Sequence[_Column], width: int) -> list[int]:
    """Each column's width: its least, and the room left given to the prose columns, up to their most."""
    widths = [c.least for c in columns]
    room = width - _span(widths)
    for i, c in enumerate(columns):
        if room > 0 and c.most > widths[i]:
            grow = min(room, c.most - widths[i])
            widths[i] += grow
            room -= grow
    return widths


def _render(title: str, columns: Sequence[_Column], width: int) -> str:
    """One table; a title wider than the table goes on its own lines above it (rich would wrap it
    to the table's width)."""
    widths = _widths(columns, width)
    above = "" if len(title) <= _span(widths) else "\n".join(wrap_lines([title], width)) + "\n"
    table = Table(title=None if above else title)
    for c, w in zip(columns, widths):
        table.add_column(c.header, width=w, justify="right" if c.numeric else "left",
                         no_wrap=not c.prose, overflow="fold")
    for row in zip(*(c.cells for c in columns)):
        table.add_row(*row)
    console = Console(width=max(width, _span(widths)), file=io.StringIO(), force_terminal=False, color_system=None,
                      record=True)  # recorded, not printed
    console.print(table)
    return above + console.export_text()


def fit_table(title: str, header: Sequence[str], rows: Sequence[Sequence[str]], width: int | None = None) -> str:
    """A table of text cells as plain text at most `width` wide (default: the terminal's), split
    into titled parts "(1/n)" when it does not fit, or turned on its side (a row per column, a
    column per row) when that needs fewer parts (a few profiles, many measures); no name or number
    is ever cut. A token wider than the width itself (a very long path) keeps its line long
    rather than lose characters."""
    width = terminal_width() if width is None else width
    if not header:
        return _render(title, [], width)
    columns = [_Column(h, tuple(r[i] for r in rows)) for i, h in enumerate(header)]
    parts = _parts(columns, width)
    if len(parts) > 1 and _key(columns) == 1 and len(set(columns[0].cells)) == len(rows):
        side = _sideways(columns)
        if len(_parts(side, width)) < len(parts):
            columns, parts = side, _parts(side, width)
    if len(parts) == 1:
        return _render(title, columns, width)
    return "".join(_render(f"{title} ({k}/{len(parts)})", [columns[i] for i in part], width)
                   for k, part in enumerate(parts, start=1))


def _sideways(columns: Sequence[_Column]) -> list[_Column]:
    """The table transposed: the first column's name over the other columns' names, then one
    column per row, named by the row's first cell."""
    first, rest = columns[0], columns[1:]
    return [_Column(first.header, tuple(c.header for c in rest)),
            *(_Column(name, tuple(c.cells[r] for c in rest)) for r, name in enumerate(first.cells))]


def wrap_lines(lines: Iterable[str], width: int | None = None, indent: str = "  ") -> list[str]:
    """Lines wrapped between words to at most `width` (default: the terminal's), each continuation
    indented; words (paths, names) are never broken."""
    width = terminal_width() if width is None else width
    out: list[str] = []
    for line in lines:
        out += textwrap.wrap(line, width, subsequent_indent=indent, break_long_words=False,
                             break_on_hyphens=False) or [""]
    return out
