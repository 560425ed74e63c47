"""strl.terminal: tables at the terminal's width (COLUMNS), no name or number cut, prose wrapped
between words, a wide table split into parts that each repeat the columns naming a row."""

from __future__ import annotations

import re

import pytest

from strl.cliutil import render_table
from strl.terminal import FALLBACK_COLUMNS, fit_table, terminal_width, wrap_lines

NAMES = [f"blocks.{i}.attn.{p}_proj" for i in range(3) for p in "qkvo"]


def _lines(text: str) -> list[str]:
    return text.rstrip("\n").splitlines()


def _cells(text: str) -> list[list[str]]:
    """The body rows' cells of every part (rows between the vertical rules)."""
    return [[c.strip() for c in line.strip("│").split("│")] for line in _lines(text) if line.startswith("│")]


def test_width_follows_columns(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COLUMNS", "123")
    assert terminal_width() == 123
    monkeypatch.delenv("COLUMNS")
    assert terminal_width() == FALLBACK_COLUMNS  # pytest captures stdout: no terminal to ask


def test_a_table_that_fits_is_one_part_with_whole_column_names() -> None:
    text = fit_table("t", ["name", "test_accuracy"], [["a", "0.5"], ["b", "0.25"]], width=100)
    assert "(1/" not in text and "test_accuracy" in text
    assert _cells(text) == [["a", "0.5"], ["b", "0.25"]]


@pytest.mark.parametrize("width", [60, 80, 100])
def test_a_wide_table_splits_and_cuts_no_name_or_number(width: int) -> None:
    header = ["name", "kind", *(f"J_per_decision_{k}" for k in range(12))]
    rows = [[n, "linear", *(f"{(i + 1) * (k + 1) * 1.2345e-7:.4g}" for k in range(12))] for i, n in enumerate(NAMES)]
    text = fit_table("per layer", header, rows, width=width)
    assert max(len(line) for line in _lines(text)) <= width
    titles = re.findall(r"per layer \((\d+)/(\d+)\)", text)
    n = int(titles[0][1])
    assert n >= 2 and [int(k) for k, _ in titles] == list(range(1, n + 1))
    cells = _cells(text)
    # every part's rows start with the layer's whole name (the name alone tells the rows apart)
    assert [c[0] for c in cells] == NAMES * n
    # every number once, whole, in its own row
    for i, name in enumerate(NAMES):
        got = [v for c in cells if c[0] == name for v in c[1:]]
        assert got == rows[i][1:], name


def test_rows_named_by_two_columns_repeat_both() -> None:
    header = ["profile", "op", *(f"value_{k}" for k in range(10))]
    rows = [[p, op, *(str(1000000 * k + j) for k in range(10))] for j, (p, op) in
            enumerate((p, op) for p in ("loihi", "truenorth") for op in ("ac", "mac"))]
    text = fit_table("ops", header, rows, width=70)
    cells = _cells(text)
    assert len(cells) > len(rows) and all(len(c) >= 3 for c in cells)
    assert {tuple(c[:2]) for c in cells} == {tuple(r[:2]) for r in rows}


def test_prose_wraps_between_words() -> None:
    basis = "weight reads and activation traffic on both sides (per-token, monolithic memory)"
    text = fit_table("energy", ["profile", "ratio", "basis"], [["cmos45-fp32", "1.062", basis]], width=50)
    assert max(len(line) for line in _lines(text)) <= 50
    words = " ".join(c[2] for c in _cells(text)).split()
    assert words == basis.split()  # every word whole, in order


def test_render_table_follows_the_terminal(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COLUMNS", "60")
    rows = [{"epoch": k, **{f"metric_{j}": 0.123456 * j for j in range(10)}} for k in range(12)]
    text = render_table("training", rows)
    assert max(len(line) for line in _lines(text)) <= 60 and "training (2/" in text
    assert all(f"metric_{j}" in text for j in range(10)) and "0.1235" in text  # names whole, floats at 4 places


def test_wrap_lines_keeps_words_whole() -> None:
    path = "runs/" + "x" * 30 + "/best.pt"
    out = wrap_lines([f"checkpoint {path} (strl, d=32, L=2, T_s=4, causal); data maze21 (state_dim 2)"], width=40)
    assert len(out) > 1 and all(line.startswith("  ") for line in out[1:])
    assert path in out[0] or any(path in line for line in out)
    assert all(len(line) <= 40 for line in out if path not in line)


def test_few_rows_of_many_columns_turn_sideways() -> None:
    """Four profiles and ten long-named measures: a row per measure, a column per profile (one
    table), not ten columns split into parts."""
    profiles = ["cmos45-fp32", "cmos45-int8", "loihi", "truenorth"]
    header = ["profile", *(f"baseline_zero-skip_J_per_decision_{k}" for k in range(10))]
    rows = [[p, *(f"{(i + 1) * (k + 2) * 1e-7:.4g}" for k in range(10))] for i, p in enumerate(profiles)]
    text = fit_table("energy", header, rows, width=100)
    assert "(1/" not in text and max(len(line) for line in _lines(text)) <= 100
    cells = _cells(text)
    assert [c[0] for c in cells] == header[1:]
    assert [c[1:] for c in cells] == [[r[k] for r in rows] for k in range(1, len(header))]
