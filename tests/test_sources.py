"""strl.sources: which data a checkpoint belongs to (`dataset_for`), and the commands that use it.

A maze2d-trained checkpoint must be counted (`strl-energy report`) and verified (`strl-export
--to fixed-point --verify`) on its own maze2d data, never on grid mazes; a checkpoint whose data
file is gone is refused with one line naming it.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from strl.checkpoint import load_checkpoint
from strl.config import DataConfig
from strl.data import load_or_build, save_dataset
from strl.errors import DataError
from strl.sources import dataset_for

BIN = Path(sys.executable).parent


def test_grid_checkpoint_finds_its_mazes(trained_run: Path, dataset, tmp_path: Path) -> None:
    ckpt = load_checkpoint(trained_run / "best.pt")
    ds = dataset_for(ckpt, tmp_path)
    assert ds.name == "maze21" and ds.held_out == "test" and ds.config == ckpt.data_config
    assert np.array_equal(ds.trajectories.actions, dataset.trajectories.actions)


def test_recorded_cache_file_is_read_only_when_it_holds_the_config(trained_run: Path, tmp_path: Path) -> None:
    ckpt = load_checkpoint(trained_run / "best.pt")
    other, _ = load_or_build(DataConfig(n_mazes=12, seed=9), tmp_path / "elsewhere")
    recorded = tmp_path / "elsewhere" / "recorded.npz"
    save_dataset(other, recorded)
    ds = dataset_for(replace(ckpt, dataset={**ckpt.dataset, "cache_file": str(recorded)}), tmp_path / "cache")
    assert ds.config == ckpt.data_config  # another dataset at the recorded path is not used
    assert len(list((tmp_path / "elsewhere").iterdir())) == 2  # and nothing is written there
    same = tmp_path / "mine" / "same.npz"
    save_dataset(ds, same)
    again = dataset_for(replace(ckpt, dataset={**ckpt.dataset, "cache_file": str(same)}))
    assert again.cache_file == str(same)


def test_unknown_dataset_is_refused(trained_run: Path) -> None:
    ckpt = load_checkpoint(trained_run / "best.pt")
    with pytest.raises(DataError, match="unknown dataset 'atari'"):
        dataset_for(replace(ckpt, dataset={"name": "atari"}))


@pytest.fixture(scope="module")
def maze2d_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A tiny STRL trained by `strl-train` on a small generated maze2d file with the goal observed
    (state_dim 4, where grid mazes have 2); returns (file, best.pt)."""
    pytest.importorskip("mujoco", reason="the maze2d extra (pip install '.[maze2d]') is not installed")
    from strl.maze2d.generator import generate, write_d4rl

    root = tmp_path_factory.mktemp("maze2d")
    path = root / "m.hdf5"
    write_d4rl(path, generate(1500, seed=4))
    out = subprocess.run([str(BIN / "strl-train"), "--preset", "tiny", "--data", f"maze2d:{path}", "--maze2d-obs", "xy+goal",
                          "--max-steps", "2", "--rollouts", "1", "--out", str(root / "run"), "--cache-dir", str(root / "cache"),
                          "--format", "json"], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    return path, root / "run" / "best.pt"


def _val_tokens(path: Path) -> int:
    from strl.maze2d.reader import Maze2dConfig, build_maze2d

    return int(build_maze2d(Maze2dConfig(path=str(path), obs="xy+goal")).split("val").mask.sum())


def test_energy_report_counts_maze2d_checkpoint_on_maze2d(maze2d_run: tuple[Path, Path], tmp_path: Path) -> None:
    path, best = maze2d_run
    out = subprocess.run([str(BIN / "strl-energy"), "report", str(best), "--format", "json", "--cache-dir", str(tmp_path)],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["dataset"]["name"] == "maze2d" and report["dataset"]["state_dim"] == 4
    assert report["split"] == "val" and report["tokens"] == _val_tokens(path)
    assert not list(tmp_path.iterdir())  # no grid mazes were built


def test_fixed_point_verify_runs_on_maze2d(maze2d_run: tuple[Path, Path], tmp_path: Path) -> None:
    path, best = maze2d_run
    out = subprocess.run([str(BIN / "strl-export"), "--to", "fixed-point", str(best), "-o", str(tmp_path / "fx"), "--verify",
                          "--format", "json", "--cache-dir", str(tmp_path / "cache")], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    verify = json.loads(out.stdout)["verify"]
    assert verify["dataset"] == "maze2d" and verify["split"] == "val" and verify["tokens"] == _val_tokens(path)
    assert not (tmp_path / "cache").exists()


def test_checkpoint_whose_data_is_gone_is_refused_in_one_line(maze2d_run: tuple[Path, Path], tmp_path: Path) -> None:
    path, best = maze2d_run
    ckpt = load_checkpoint(best)
    moved = replace(ckpt, dataset={**ckpt.dataset, "path": str(tmp_path / "gone.hdf5"),
                                   "config": {**ckpt.dataset["config"], "path": str(tmp_path / "gone.hdf5")}})
    with pytest.raises(DataError, match="gone.hdf5 is missing"):
        dataset_for(moved)
    from strl.maze2d.generator import generate, write_d4rl

    other = tmp_path / "other.hdf5"
    write_d4rl(other, generate(600, seed=5))
    swapped = replace(ckpt, dataset={**ckpt.dataset, "config": {**ckpt.dataset["config"], "path": str(other)}})
    with pytest.raises(DataError, match="no longer holds the maze2d data"):
        dataset_for(swapped)
    for cmd in (["strl-energy", "report", str(best)], ["strl-eval", str(best)]):
        path.rename(tmp_path / "away.hdf5")
        try:
            out = subprocess.run([str(BIN / cmd[0]), *cmd[1:]], capture_output=True, text=True, timeout=300)
        finally:
            (tmp_path / "away.hdf5").rename(path)
        assert out.returncode == 2 and out.stderr.count("\n") == 1 and str(path) in out.stderr, out.stderr
