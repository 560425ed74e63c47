"""strl.progress: where stderr is not a terminal a bar writes whole lines (no carriage returns) at
its own pace, phase records become lines only inside `phase_lines`, and `strl-train ... 2> log`
writes a line per epoch and per phase after training."""

from __future__ import annotations

import io
import logging
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from strl.errors import ConfigError
from strl.progress import EVERY_ENV, LOG_EVERY_S, bar, is_terminal, log_every, phase_lines

BIN = Path(sys.executable).parent


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_short_bar_adds_no_line_to_a_log(monkeypatch: pytest.MonkeyPatch) -> None:
    """Work shorter than the interval says nothing in a log (a refusal after it stays one line)."""
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    monkeypatch.delenv(EVERY_ENV, raising=False)
    assert not is_terminal() and log_every() == LOG_EVERY_S
    with bar(total=500, desc="count things", unit="thing") as b:
        for _ in range(500):
            b.update(1)
    assert err.getvalue() == ""


def test_the_interval_comes_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(EVERY_ENV, "2.5")
    assert log_every() == 2.5
    for bad in ("soon", "-1", "inf", "nan"):
        monkeypatch.setenv(EVERY_ENV, bad)
        with pytest.raises(ConfigError, match=EVERY_ENV):
            log_every()


def test_a_bar_in_a_log_writes_each_interval(monkeypatch: pytest.MonkeyPatch) -> None:
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    with bar(total=5, desc="steps", every_s=0.0) as b:
        for _ in range(5):
            b.update(1)
    counts = [re.search(r"(\d)/5", line).group(1) for line in err.getvalue().splitlines()]
    assert counts == ["0", "1", "2", "3", "4", "5"]  # every state once (the close repeats none)


def test_a_bar_past_the_interval_writes_lines_then_its_end(monkeypatch: pytest.MonkeyPatch) -> None:
    import time

    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    with bar(total=8, desc="slow", every_s=0.05) as b:
        for _ in range(8):
            time.sleep(0.03)
            b.update(1)
    counts = [int(re.search(r"(\d)/8", line).group(1)) for line in err.getvalue().splitlines()]
    assert counts and counts[0] > 0 and counts[-1] == 8 and counts == sorted(set(counts))  # no start line


def test_a_bar_on_a_terminal_redraws_and_a_disabled_one_is_silent(monkeypatch: pytest.MonkeyPatch) -> None:
    tty = _Tty()
    monkeypatch.setattr(sys, "stderr", tty)
    assert is_terminal()
    with bar(total=3, desc="steps") as b:
        b.update(3)
    assert "\r" in tty.getvalue()
    quiet = io.StringIO()
    monkeypatch.setattr(sys, "stderr", quiet)
    with bar(total=3, desc="steps", enabled=False) as b:
        b.update(3)
    assert quiet.getvalue() == ""


def test_phase_records_are_lines_only_inside_phase_lines(monkeypatch: pytest.MonkeyPatch) -> None:
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    log = logging.getLogger("strl.some.module")
    log.info("before")
    with phase_lines():
        with phase_lines():  # nested: still one line per record
            log.info("closed loop: 3 episodes")
        log.debug("a detail")
    log.info("after")
    with phase_lines(enabled=False):
        log.info("off")
    assert err.getvalue() == "closed loop: 3 episodes\n"
    assert not any(type(h).__name__ == "_PhaseHandler" for h in logging.getLogger("strl").handlers)


def test_train_writes_a_line_per_epoch_and_phase_to_a_log(tmp_path: Path) -> None:
    """Issue 28: `strl-train ... 2> log` (stderr a file, not a terminal) is never silent: a line
    per epoch, then the phases after training (the test split, the closed loop)."""
    log = tmp_path / "log"
    env = {**os.environ, EVERY_ENV: "0"}  # the bars' lines at every update (the run is seconds long)
    cmd = [str(BIN / "strl-train"), "--preset", "tiny", "--mazes", "40", "--cache-dir", str(tmp_path / "cache"),
           "--epochs", "3", "--rollouts", "2", "--rollout-t-max", "10", "--out", str(tmp_path / "run"),
           "--format", "json", "-o", str(tmp_path / "out.json")]
    with log.open("w") as fh:
        proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=fh, text=True, timeout=600, env=env)
    text = log.read_text()
    assert proc.returncode == 0, text
    assert "\r" not in text
    lines = text.splitlines()
    epochs = [line for line in lines if line.startswith("epoch ")]
    assert [e.split(" ")[1] for e in epochs] == ["1/3", "2/3", "3/3"], text
    assert all("validation loss" in e for e in epochs)
    after = lines[lines.index(epochs[-1]) + 1:]
    assert any(line.startswith("test split: ") for line in after), text
    assert any(line.startswith("closed loop: 2 episodes") for line in after), text
    assert any(line.startswith("train strl:") for line in lines), text  # the bar names the family
    assert any(line.startswith("mazes:") for line in lines), text  # the dataset was built here, with its bar


def test_render_shows_its_steps(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 28: `strl-reproduce render` (a minute on the committed results) said nothing until it
    ended; its bar counts the steps (loading, tables, sections, each model's figures, the pages)."""
    from strl.reports.cli import main
    from strl.reports.grid import GridSpec, run_grid

    spec = GridSpec(preset="tiny", seeds=1, models=("strl-causal",), epochs=1, max_steps=2, mazes=40, t_max=30,
                    rollouts=2, rollout_t_max=20, energy_trajectories=3)
    run_grid(spec, tmp_path, cache_dir=tmp_path / "cache", progress=False, energy=None)
    capsys.readouterr()
    monkeypatch.setenv(EVERY_ENV, "0")
    assert main(["render", str(tmp_path), "--format", "json"]) == 0
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("render:")]
    done, total = re.search(r"(\d+)/(\d+)", lines[-1]).groups()
    assert done == total and int(total) >= 1 + 4  # one model's figures and the four fixed steps
    assert lines[-1].rstrip("]").endswith("reproduction.md and .html")


def test_eval_writes_a_line_per_phase(trained_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                      monkeypatch: pytest.MonkeyPatch) -> None:
    from strl.cli import eval_main

    monkeypatch.setenv(EVERY_ENV, "0")
    assert eval_main([str(trained_run / "best.pt"), "--cache-dir", str(tmp_path / "cache"), "--rollouts", "2",
                      "--format", "json"]) == 0
    err = capsys.readouterr().err.splitlines()
    phases, bars = [line for line in err if "|" not in line], [line for line in err if "|" in line]
    assert [line.split(":")[0] for line in phases] == ["test split", "closed loop"], err
    # the closed loop's bar over its steps (the horizon is the checkpoint's: 20), ended where the episodes ended
    assert bars and all(line.startswith("closed loop:") for line in bars) and "/20 " in bars[-1], err
    logging.getLogger("strl.evaluate").info("after the command")  # no longer listened to
    assert capsys.readouterr().err == ""


def test_the_ann_twin_s_bar_and_table_name_its_family(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 28: the ANN twin's bar said "train strl" (its kind); the bar and the table name the family."""
    from strl.cli import train_main

    monkeypatch.setenv(EVERY_ENV, "0")
    assert train_main(["--model", "ann", "--preset", "tiny", "--mazes", "40", "--cache-dir", str(tmp_path / "cache"),
                       "--max-steps", "1", "--rollouts", "1", "--rollout-t-max", "5",
                       "--out", str(tmp_path / "ann")]) == 0
    captured = capsys.readouterr()
    assert any(line.startswith("train ann:") for line in captured.err.splitlines()), captured.err
    assert "train strl" not in captured.err
    assert "ANN twin (STRL, ReLU, one pass) training" in " ".join(captured.out.split())  # the title may wrap
