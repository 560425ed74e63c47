"""Every command's --help: each argument has a help text, and a default is stated once (argparse's
"(default: X)" is not added after a help that states its own, nor as "(default: None)")."""

from __future__ import annotations

import argparse
import re
from collections.abc import Callable, Iterator

import pytest

from strl.cli import data_main, eval_main, train_main
from strl.demo import main as demo_main
from strl.energy.cli import main as energy_main
from strl.export.cli import main as export_main
from strl.reports.cli import main as reproduce_main

MAINS: dict[str, tuple[Callable[..., int], list[str]]] = {
    "strl-data": (data_main, []), "strl-data maze2d": (data_main, ["maze2d"]), "strl-train": (train_main, []),
    "strl-eval": (eval_main, ["x.pt"]), "strl-energy": (energy_main, ["report", "x.pt"]),
    "strl-export": (export_main, ["--to", "nir", "x.pt"]), "strl-reproduce": (reproduce_main, ["render", "r"]),
    "python -m strl.demo": (demo_main, []),
}


class _Parsed(Exception):
    def __init__(self, parser: argparse.ArgumentParser) -> None:
        self.parser = parser


def _parser(name: str, monkeypatch: pytest.MonkeyPatch) -> argparse.ArgumentParser:
    """The parser a command builds (caught at its parse_args, before anything runs)."""
    main, argv = MAINS[name]

    def caught(self: argparse.ArgumentParser, args: object = None, namespace: object = None) -> None:
        raise _Parsed(self)

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", caught)
    with pytest.raises(_Parsed) as got:
        main(argv)
    return got.value.parser


def _parsers(parser: argparse.ArgumentParser) -> Iterator[argparse.ArgumentParser]:
    """The parser and each of its subcommands' parsers."""
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in dict.fromkeys(action.choices.values()):
                yield from _parsers(sub)


@pytest.mark.parametrize("name", list(MAINS))
def test_every_argument_has_help_and_one_default(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    for parser in _parsers(_parser(name, monkeypatch)):
        missing = [a.dest for a in parser._actions
                   if not isinstance(a, argparse._SubParsersAction) and not (a.help or "").strip()]
        assert missing == [], f"{parser.prog}: arguments without help: {missing}"
        text = re.sub(r"\s+", " ", parser.format_help())
        assert "(default: None)" not in text, parser.prog
        formatter = parser._get_formatter()
        for action in parser._actions:
            if action.help in (None, argparse.SUPPRESS):
                continue
            template = formatter._get_help_string(action)  # the help and what argparse appends to it
            own = template.replace(" (default: %(default)s)", "")
            assert not (own != template and "default" in own.lower()), f"{parser.prog}: {template}"
