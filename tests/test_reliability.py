"""Hostile and careless inputs (issue 18), table-driven over the installed commands: each case
gives exit 2 with one line on stderr and leaves its inputs as they were."""

from __future__ import annotations

import hashlib
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent

# (command and arguments; CKPT is a copy of a trained checkpoint, OUT its own path), what stderr names
CASES = {
    "eval -o CKPT": (["strl-eval", "CKPT", "-o", "CKPT"], "overwrite the input"),
    "energy -o CKPT": (["strl-energy", "report", "CKPT", "-o", "CKPT"], "overwrite the input"),
    "export --force -o CKPT": (["strl-export", "--to", "onnx", "CKPT", "-o", "CKPT", "--force"], "overwrite the input"),
    "export nir --verify-with unknown": (["strl-export", "--to", "nir", "CKPT", "-o", "OUT/x.nir", "--verify-with", "spyx"], "spyx"),
    "train --nproc 0": (["strl-train", "--preset", "tiny", "--nproc", "0", "--out", "OUT/run"], "--nproc"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_refused_in_one_line_and_inputs_untouched(case: str, trained_run: Path, tmp_path: Path) -> None:
    args, needle = CASES[case]
    ckpt = tmp_path / "ckpt.pt"
    shutil.copy(trained_run / "best.pt", ckpt)
    before = hashlib.sha256(ckpt.read_bytes()).hexdigest()
    argv = [str(BIN / args[0])] + [a.replace("CKPT", str(ckpt)).replace("OUT", str(tmp_path / "out")) for a in args[1:]]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], proc.stderr
    assert hashlib.sha256(ckpt.read_bytes()).hexdigest() == before
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").rglob("*"))
