"""strl.cliutil: user errors are one line and exit 2, bugs keep their traceback; the shared options."""

from __future__ import annotations

import pytest

from strl.cliutil import add_batch_size, add_cache_dir, add_split, make_parser, render_table, run_main
from strl.errors import ConfigError, DataError, StrlError


@pytest.mark.parametrize("exc", [StrlError("bad thing\nsecond line"), ConfigError("bad value"), DataError("bad file"),
                                 FileNotFoundError("x: no such file")])
def test_user_errors_are_one_line_and_exit_2(exc: Exception, capsys: pytest.CaptureFixture[str]) -> None:
    def body() -> int:
        raise exc

    assert run_main("prog", body) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("prog: error: ") and "second line" not in err


@pytest.mark.parametrize("exc", [ValueError("a bug"), KeyError("k"), TypeError("t")])
def test_bugs_keep_their_traceback(exc: Exception) -> None:
    def body() -> int:
        raise exc

    with pytest.raises(type(exc)):
        run_main("prog", body)


def test_shared_options_and_output_help() -> None:
    p = make_parser("prog", "d", output_help="the file to write")
    add_cache_dir(p)
    add_split(p)
    add_batch_size(p, 64)
    args = p.parse_args([])
    assert args.cache_dir is None and args.split is None and args.batch_size == 64 and args.output is None
    assert "the file to write" in p.format_help() and "held-out split" in p.format_help()
    with pytest.raises(SystemExit):
        p.parse_args(["--split", "holdout"])


def test_render_table_formats_floats_and_missing_values() -> None:
    text = render_table("t", [{"name": "a", "x": 0.123456, "y": None}])
    assert "0.1235" in text and "-" in text and "name" in text
