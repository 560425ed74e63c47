"""strl-export's command line: labelled summaries that fit the terminal, a relative -o that works
from any folder, and a failed export that leaves no empty folder behind."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from strl.export.cli import _render, main
from strl.locks import LOCK_NAME
from strl.progress import EVERY_ENV

BIN = Path(sys.executable).parent


def test_summary_rows_name_every_field(monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 28: `--to nir` printed its values in a column squeezed beside a field column of width
    0; each row now reads field and value, whatever the value's length, within COLUMNS."""
    monkeypatch.setenv("COLUMNS", "80")
    note = ("synapses_graded_fed are Linear layers whose input is real-valued (host outputs, residual sums): "
            "on chip only as graded spikes")
    summary = {"target": "nir", "output": "runs/x/strl.nir", "bytes": 445422, "host_ops_by_kind": {"layer_norm": 2},
               "note": note}
    text = _render(summary, "table")
    lines = text.splitlines()
    assert max(len(line) for line in lines) <= 80
    rows = [[c.strip() for c in line.strip("│").split("│")] for line in lines if line.startswith("│")]
    fields = [r[0] for r in rows if r[0]]
    assert fields == list(summary)
    assert rows[fields.index("bytes")][1] == "445422" and rows[fields.index("output")][1] == "runs/x/strl.nir"
    value = " ".join(r[1] for r in rows[fields.index("note"):])
    assert value.split() == note.split()


def _fake_lava(tmp_path: Path) -> Path:
    """A stand-in for the Lava interpreter: it runs in the repository (as the real one does) and says
    whether the segment's files it was given can be found from there."""
    fake = tmp_path / "fake-lava-python"
    fake.write_text('#!/bin/sh\nif [ -f "$7" ] && [ -f "$8" ]; then echo "fake lava: inputs found" >&2; exit 3; fi\n'
                    'echo "error: $7: no such file" >&2\nexit 1\n')
    fake.chmod(fake.stat().st_mode | stat.S_IXUSR)
    return fake


def test_lava_with_a_relative_output_from_another_folder(trained_run: Path, tmp_path: Path) -> None:
    """Issue 28 item 9: `strl-export --to lava -o REL` run outside the repository handed Lava paths
    relative to the caller's folder (Lava runs in the repository: "no such file"), and the failure
    left an empty folder. The files now reach Lava, and a failed run leaves no folder."""
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {**os.environ, "STRL_LAVA_PYTHON": str(_fake_lava(tmp_path))}
    proc = subprocess.run([str(BIN / "strl-export"), "--to", "lava", str(trained_run / "best.pt"), "-o", "lava_out",
                           "--limit", "1", "--cache-dir", str(tmp_path / "cache")],
                          cwd=work, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert "fake lava: inputs found" in proc.stderr and "no such file" not in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert not (work / "lava_out").exists()  # nothing was written: no empty folder either
    assert [p.name for p in work.iterdir()] == []


def test_a_failed_export_keeps_a_folder_that_was_there(trained_run: Path, tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """The clean-up removes only the empty folders the failed run made: an existing -o folder and
    the files in it stay."""
    out = tmp_path / "mine"
    out.mkdir()
    (out / "keep.txt").write_text("mine\n")
    monkeypatch.setenv("STRL_LAVA_PYTHON", str(_fake_lava(tmp_path)))
    rc = main(["--to", "lava", str(trained_run / "best.pt"), "-o", str(out), "--force", "--limit", "1",
               "--cache-dir", str(tmp_path / "cache")])
    assert rc == 2 and "fake lava" in capsys.readouterr().err
    left = sorted(p.name for p in out.iterdir() if p.name != LOCK_NAME)  # the folder's lock stays with it
    assert left == ["keep.txt"] and (out / "keep.txt").read_text() == "mine\n"


def test_onnx_verify_shows_progress(trained_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 28: `--to onnx --verify` ran its comparison without a word; its bar (stderr not a
    terminal: lines, here at every update) names what it does and ends at the split's batch count."""
    monkeypatch.setenv(EVERY_ENV, "0")
    assert main(["--to", "onnx", str(trained_run / "best.pt"), "-o", str(tmp_path / "m.onnx"), "--verify",
                 "--cache-dir", str(tmp_path / "cache"), "--format", "json"]) == 0
    captured = capsys.readouterr()
    lines = [line for line in captured.err.splitlines() if line.startswith("verify onnx:")]
    assert lines and "\r" not in captured.err
    done, total = lines[-1].split("|")[-1].split()[0].split("/")
    assert done == total and int(total) >= 1


def test_fixed_point_verify_shows_progress(trained_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    """`--to fixed-point --verify` (make run's last minute and a half) had no word either."""
    monkeypatch.setenv(EVERY_ENV, "0")
    assert main(["--to", "fixed-point", str(trained_run / "best.pt"), "-o", str(tmp_path / "fp"), "--verify",
                 "--limit", "5", "--batch-size", "2", "--cache-dir", str(tmp_path / "cache"), "--format", "json"]) == 0
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("verify fixed point:")]
    assert lines and lines[-1].split("|")[-1].split()[0] == "3/3"  # 5 trajectories, 2 a batch
