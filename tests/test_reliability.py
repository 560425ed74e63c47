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
    "export nir --verify-with unknown": (["strl-export", "--to", "nir", "CKPT", "-o", "OUT/x.nir", "--verify-with", "brian2"], "brian2"),
    "train --nproc 0": (["strl-train", "--preset", "tiny", "--nproc", "0", "--out", "OUT/run"], "--nproc"),
    "train --out under a file": (["strl-train", "--preset", "tiny", "--mazes", "20", "--max-steps", "1", "--out", "CKPT/run",
                                  "--cache-dir", "OUT/cache"], "in the way"),
    "energy --plots under a file": (["strl-energy", "report", "CKPT", "--max-trajectories", "1", "--plots", "CKPT/plots"], "in the way"),
    "eval --cache-dir under a file": (["strl-eval", "CKPT", "--cache-dir", "CKPT/cache"], "in the way"),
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
    assert not (tmp_path / "out").exists() or not any(p.is_file() for p in (tmp_path / "out").rglob("*") if "cache" not in p.parts)


def _edit(blob: dict, what: str) -> None:
    import torch

    sd = blob["state_dict"]
    first = next(k for k, v in sd.items() if v.is_floating_point())
    if what == "all-nan weights":
        for k, v in sd.items():
            if v.is_floating_point():
                sd[k] = torch.full_like(v, float("nan"))
    elif what == "one nan weight":
        sd[first] = sd[first].clone()
        sd[first].view(-1)[0] = float("nan")
    elif what == "inf weights":
        sd[first] = torch.full_like(sd[first], float("inf"))
    elif what == "nan normalisation mean":
        blob["normalization"]["state_mean"][0] = float("nan")
    elif what == "infinite rtg_scale":
        blob["data_config"]["rtg_scale"] = float("inf")
    elif what == "theta below zero":
        blob["model_config"]["theta"] = -1.0
    elif what == "n_heads 0":
        blob["model_config"]["n_heads"] = 0
    elif what == "t_steps 10**6":
        blob["model_config"]["t_steps"] = 10**6
    elif what == "kind contradicts the config":
        blob["kind"] = "dt"
    else:
        raise AssertionError(what)


EDITS = ["all-nan weights", "one nan weight", "inf weights", "nan normalisation mean", "infinite rtg_scale", "theta below zero",
         "n_heads 0", "t_steps 10**6", "kind contradicts the config"]


@pytest.mark.parametrize("what", EDITS)
def test_edited_checkpoint_is_refused_by_every_command(what: str, trained_run: Path, tmp_path: Path) -> None:
    import torch

    blob = torch.load(trained_run / "best.pt", weights_only=True)
    _edit(blob, what)
    ckpt = tmp_path / "edited.pt"
    torch.save(blob, ckpt)
    for cmd in (["strl-eval", str(ckpt)], ["strl-energy", "report", str(ckpt)],
                ["strl-export", "--to", "onnx", str(ckpt), "-o", str(tmp_path / "m.onnx")]):
        proc = subprocess.run([str(BIN / cmd[0]), *cmd[1:]], capture_output=True, text=True, timeout=300)
        assert proc.returncode == 2, (what, cmd[0], proc.stderr[-500:])
        assert len(proc.stderr.strip().splitlines()) == 1, (what, cmd[0], proc.stderr)
    assert not (tmp_path / "m.onnx").exists()


def test_a_path_recorded_in_a_checkpoint_is_never_a_write_target(trained_run: Path, tmp_path: Path) -> None:
    """The recorded dataset cache file is data: read when it holds the checkpoint's data, never
    written; datasets are built only under --cache-dir / $STRL_CACHE."""
    import os

    import torch

    blob = torch.load(trained_run / "best.pt", weights_only=True)
    elsewhere = tmp_path / "unrelated" / "folder" / "maze-x.npz"
    blob["dataset"]["cache_file"] = str(elsewhere)
    ckpt = tmp_path / "ckpt.pt"
    torch.save(blob, ckpt)
    env = {**os.environ, "STRL_CACHE": str(tmp_path / "cache")}
    proc = subprocess.run([str(BIN / "strl-energy"), "report", str(ckpt), "--max-trajectories", "2", "--format", "json"],
                          capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-500:]
    assert not (tmp_path / "unrelated").exists()
    assert any((tmp_path / "cache").glob("maze-*.npz"))


@pytest.mark.parametrize("grid", ["[1, 2, 3]", "{}", '{"preset": "tiny", "seeds": 1, "models": [], "model_config": {}, '
                                  '"data_config": {}, "train_config": {}}',
                                  '{"preset": "tiny", "seeds": 1, "models": {"../x": {}}, "model_config": {}, "data_config": {}, '
                                  '"train_config": {}}', "not json"])
def test_render_refuses_a_malformed_grid_json(grid: str, tmp_path: Path) -> None:
    (tmp_path / "grid.json").write_text(grid)
    proc = subprocess.run([str(BIN / "strl-reproduce"), "render", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert not (tmp_path / "reproduction.md").exists()
