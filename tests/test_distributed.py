"""Data-parallel training (issue 17, strl/distributed.py): two CPU processes under torchrun (gloo)
step the parameters as one process with the same global batch and seed does (to float rounding),
only rank 0 writes, and a two-process run killed mid-epoch and resumed ends exactly where an
uninterrupted one does."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from strl.checkpoint import load_checkpoint
from strl.config import DataConfig, ModelConfig, TrainConfig, to_dict
from strl.data import load_or_build
from strl.train import train

WORKER = Path(__file__).parent / "helpers" / "ddp_worker.py"
DATA = DataConfig(n_mazes=40, seed=3, t_max=30)
# 28 train mazes: 4 steps an epoch
TRAIN = TrainConfig(epochs=2, batch_size=8, save_every=2, rollouts=1, rollout_t_max=5)


def _torchrun(tmp: Path, name: str, model: ModelConfig, **extra: object) -> subprocess.CompletedProcess:
    spec = {"data": to_dict(DATA), "model": to_dict(model), "train": to_dict(TRAIN), "out": str(tmp / name),
            "cache": str(tmp / "cache"), **extra}
    (tmp / f"{name}.json").write_text(json.dumps(spec))
    return subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone",
                           "--nproc-per-node", "2", str(WORKER),
                           str(tmp / f"{name}.json")], capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, ModelConfig]:
    tmp = tmp_path_factory.mktemp("ddp")
    dataset, _ = load_or_build(DATA, tmp / "cache", progress=False)
    model = replace(ModelConfig(d_model=16, n_layers=2, n_heads=2, d_hidden=32, t_steps=2), max_len=DATA.t_max)
    train(model, DATA, TRAIN, tmp / "single", dataset=dataset, progress=False, evaluate_at_end=False)
    done = _torchrun(tmp, "ddp", model)
    assert done.returncode == 0, done.stderr[-3000:]
    return tmp, model


def test_two_processes_step_as_one(runs: tuple[Path, ModelConfig]) -> None:
    tmp, _ = runs
    one, two = load_checkpoint(tmp / "single" / "last.pt"), load_checkpoint(tmp / "ddp" / "last.pt")
    assert one.resume["step"] == two.resume["step"] == 8
    for k, v in one.state_dict.items():
        assert torch.allclose(v, two.state_dict[k], rtol=1e-4, atol=1e-5), k
    h1, h2 = (json.loads((tmp / n / "metrics.json").read_text()) for n in ("single", "ddp"))
    assert [h["epoch"] for h in h2] == [1, 2]  # rank 0 alone wrote the history, once per epoch
    for a, b in zip(h1, h2):
        assert a["train_loss"] == pytest.approx(b["train_loss"], rel=1e-4)
        assert a["val_accuracy"] == pytest.approx(b["val_accuracy"], abs=1e-3)
        assert a["train_accuracy"] == pytest.approx(b["train_accuracy"], abs=1e-3)


def test_killed_and_resumed_ends_where_uninterrupted_does(runs: tuple[Path, ModelConfig]) -> None:
    tmp, model = runs
    killed = _torchrun(tmp, "resumed", model, crash_at=7)  # the 7th loss (validation's count too): in epoch 2
    assert killed.returncode != 0
    assert 4 <= load_checkpoint(tmp / "resumed" / "last.pt").resume["step"] < 8  # a resume point before the end
    again = _torchrun(tmp, "resumed", model)
    assert again.returncode == 0, again.stderr[-3000:]
    full, resumed = load_checkpoint(tmp / "ddp" / "last.pt"), load_checkpoint(tmp / "resumed" / "last.pt")
    assert all(torch.equal(full.state_dict[k], resumed.state_dict[k]) for k in full.state_dict)
    h_full, h_res = (json.loads((tmp / n / "metrics.json").read_text()) for n in ("ddp", "resumed"))
    timeless = [[{k: v for k, v in h.items() if k != "seconds"} for h in hist] for hist in (h_full, h_res)]
    assert timeless[0] == timeless[1]


def test_spike_driven_is_refused_under_ddp(tmp_path: Path) -> None:
    model = ModelConfig(d_model=16, n_layers=1, n_heads=2, d_hidden=32, t_steps=2,
                        variant="spike-driven", max_len=DATA.t_max)
    done = _torchrun(tmp_path, "sd", model)
    assert done.returncode != 0 and "spike-driven" in done.stderr


def test_strl_train_nproc_relaunches_under_torchrun(tmp_path: Path) -> None:
    exe = Path(sys.executable).parent / "strl-train"
    out = subprocess.run([str(exe), "--preset", "tiny", "--mazes", "40", "--t-max", "30", "--max-steps",
                          "3", "--epochs", "1",
                          "--batch-size", "8", "--rollouts", "1", "--rollout-t-max", "5", "--nproc", "2", "--cache-dir",
                          str(tmp_path / "cache"), "--out", str(tmp_path / "run"), "--format", "json"],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.count('"best"') == 1  # one rank printed the summary
    assert json.loads(out.stdout)["history"][0]["step"] == 3
    bad = subprocess.run([str(exe), "--preset", "tiny", "--nproc", "0", "--out", str(tmp_path / "x")],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1


# ------------------------------------------------------------------ the launcher as one process (issue 29)
def _nproc_train(tmp_path: Path, *extra: str) -> list[str]:
    exe = Path(sys.executable).parent / "strl-train"
    return [str(exe), "--preset", "tiny", "--mazes", "40", "--t-max", "30", "--batch-size", "8", "--rollouts", "1",
            "--rollout-t-max", "5", "--nproc", "2", "--cache-dir", str(tmp_path / "cache"), "--out",
            str(tmp_path / "run"), *extra]


def _error_lines(stderr: str) -> list[str]:
    return [ln for ln in stderr.replace("\r", "\n").splitlines() if ln.strip() and not ln.startswith(("mazes",))]


def test_a_refusal_on_every_rank_is_one_line_and_the_exit_code_of_one_process(tmp_path: Path) -> None:
    exe = Path(sys.executable).parent / "strl-train"
    first = subprocess.run([str(exe), "--preset", "tiny", "--mazes", "40", "--t-max", "30", "--max-steps", "1",
                            "--rollouts", "0", "--cache-dir", str(tmp_path / "cache"), "--out", str(tmp_path / "run")],
                           capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr[-3000:]
    again = subprocess.run(_nproc_train(tmp_path, "--max-steps", "1", "--lr", "0.01"), capture_output=True, text=True,
                           timeout=600)  # the run folder holds a run with another lr: every rank refuses it
    lines = _error_lines(again.stderr)
    assert again.returncode == 2, again.stderr[-3000:]
    assert len(lines) == 1 and "other settings" in lines[0], again.stderr[-3000:]
    assert "Traceback" not in again.stderr and "ChildFailedError" not in again.stderr


@pytest.mark.slow
def test_ctrl_c_of_a_data_parallel_run_is_one_line_and_130(tmp_path: Path) -> None:
    import os
    import signal
    import time

    proc = subprocess.Popen(_nproc_train(tmp_path, "--epochs", "500"), stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        time.sleep(20)  # the ranks are training
        os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C sends
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err[-3000:]
    assert _error_lines(err)[-1] == "strl-train: interrupted" and "Traceback" not in err, err[-3000:]
    assert "SignalException" not in err


@pytest.mark.slow
def test_the_ranks_die_with_their_launcher(tmp_path: Path) -> None:
    import os
    import signal
    import time

    proc = subprocess.Popen(_nproc_train(tmp_path, "--epochs", "500"), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        ranks: list[int] = []
        for _ in range(600):
            ranks = [int(p) for p in subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True,
                                                    text=True).stdout.split()]
            if len(ranks) == 2:
                break
            time.sleep(0.1)
        assert len(ranks) == 2, "the two ranks never started"
        os.kill(proc.pid, signal.SIGKILL)  # the launcher dies without a word to its ranks
        proc.wait()
        for _ in range(100):
            alive = [r for r in ranks if Path(f"/proc/{r}").exists()
                     and Path(f"/proc/{r}/stat").read_text().split()[2] != "Z"]
            if not alive:
                break
            time.sleep(0.1)
        assert not alive, f"ranks {alive} outlived their launcher"
    finally:
        if proc.poll() is None:
            proc.kill()
