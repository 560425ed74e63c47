"""Reliability v3 (issue 29 items 3-12): refusals before any work, folder locks, full disks, the
compiled kernel without a compiler, baselines, user profiles, checkpoint sizes. Each refusal is
exit 2 with one line on stderr and nothing written; one case per command runs in the fast suite,
the rest of the matrix is marked slow."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[1]
TINY = ["--preset", "tiny", "--mazes", "20", "--max-steps", "1", "--rollouts", "0"]


def _run(argv: list[str], timeout: float = 300, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / argv[0]), *argv[1:]], capture_output=True, text=True, timeout=timeout, **kw)


def _one_line(proc: subprocess.CompletedProcess, needle: str) -> None:
    """Exit 2 and one error line, the last on stderr (progress lines of the work before may precede it)."""
    lines = [ln for ln in proc.stderr.replace("\r", "\n").splitlines() if ln.strip()]
    errors = [ln for ln in lines if "error:" in ln]
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert len(errors) == 1 and errors[0] == lines[-1] and needle in errors[0], proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr


# --------------------------------------------------------------- output paths checked before any work (item 5)
# (command; FILE is a regular file, OUT a fresh folder, CKPT a trained checkpoint), what must not exist after it
OUTPUT_CASES = {
    "train -o FILE/x": (["strl-train", *TINY, "--cache-dir", "OUT/cache", "--out", "OUT/run", "-o", "FILE/x.json"],
                        "OUT/run"),
    "energy --plots FILE/p": (["strl-energy", "report", "CKPT", "--max-trajectories", "1", "-o", "OUT/r.json",
                               "--plots", "FILE/plots"], "OUT/r.json"),
    "export onnx -o FILE/x": (["strl-export", "--to", "onnx", "CKPT", "-o", "FILE/m.onnx"], None),
    "reproduce run --out FILE/g": (["strl-reproduce", "run", "--preset", "tiny", "--seeds", "1", "--out",
                                    "FILE/grid", "-o", "OUT/summary.json"], "OUT/summary.json"),
}
SLOW_OUTPUT_CASES = {
    "train --out FILE": (["strl-train", *TINY, "--cache-dir", "OUT/cache", "--out", "FILE"], "OUT/cache"),
    "energy -o FILE/r": (["strl-energy", "report", "CKPT", "--max-trajectories", "1", "-o", "FILE/r.json"], None),
    "export nir -o FILE/x": (["strl-export", "--to", "nir", "CKPT", "-o", "FILE/m.nir"], None),
    "export netx -o FILE/d": (["strl-export", "--to", "netx", "CKPT", "-o", "FILE/netx"], None),
    "export fixed-point -o FILE": (["strl-export", "--to", "fixed-point", "CKPT", "-o", "FILE"], None),
    "reproduce render -o FILE/x": (["strl-reproduce", "render", "OUT", "-o", "FILE/x.json"], None),
}


def _output_case(args: list[str], absent: str | None, ckpt: Path, tmp_path: Path) -> None:
    (tmp_path / "file").write_text("a regular file\n")
    out = tmp_path / "out"
    out.mkdir()

    def sub(a: str) -> str:
        return a.replace("CKPT", str(ckpt)).replace("FILE", str(tmp_path / "file")).replace("OUT", str(out))

    proc = _run([args[0], *(sub(a) for a in args[1:])])
    _one_line(proc, "file")
    assert (tmp_path / "file").read_text() == "a regular file\n"
    if absent is not None:
        assert not Path(sub(absent)).exists(), f"{absent} written before the refusal"
    assert not any(ln.startswith(("train ", "counting")) for ln in proc.stderr.splitlines())  # no work began


@pytest.mark.parametrize("case", list(OUTPUT_CASES))
def test_output_paths_are_checked_before_any_work(case: str, trained_run: Path, tmp_path: Path) -> None:
    _output_case(*OUTPUT_CASES[case], trained_run / "best.pt", tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("case", list(SLOW_OUTPUT_CASES))
def test_output_paths_are_checked_before_any_work_matrix(case: str, trained_run: Path, tmp_path: Path) -> None:
    _output_case(*SLOW_OUTPUT_CASES[case], trained_run / "best.pt", tmp_path)


# ---------------------------------------------------------------------- --nproc, seeds, every rank's work (3, 12)
def test_nproc_above_the_machine_is_refused_before_anything_forks(tmp_path: Path) -> None:
    cores = len(os.sched_getaffinity(0))
    proc = _run(["strl-train", *TINY, "--nproc", str(cores + 1), "--out", str(tmp_path / "run")], timeout=60)
    _one_line(proc, f"{cores} CPU cores")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("gpus", [0, 1, 2])
def test_nproc_with_cuda_is_bounded_by_the_gpus(gpus: int, monkeypatch) -> None:
    from strl.cliutil import UserError, check_nproc

    monkeypatch.setattr(torch.cuda, "device_count", lambda: gpus)
    check_nproc(1, "cuda")  # one process needs no launcher
    if gpus >= 2:
        check_nproc(2, "cuda:0")
    with pytest.raises(UserError, match=f"has {gpus} GPU"):
        check_nproc(max(gpus + 1, 2), "cuda")


def test_nproc_spike_driven_is_the_readmes_one_line(tmp_path: Path) -> None:
    proc = _run(["strl-train", *TINY, "--variant", "spike-driven", "--nproc", "2", "--out", str(tmp_path / "run")],
                timeout=60)
    _one_line(proc, "spike-driven")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("seed, ok", [(2**63 - 1, True), (2**63, False), (10**30, False)])
def test_seeds_are_bounded_to_what_torch_and_numpy_take(seed: int, ok: bool) -> None:
    import argparse

    import numpy as np

    from strl.cliutil import SEED

    if ok:
        torch.manual_seed(SEED(str(seed)))
        np.random.default_rng([SEED(str(seed)), 1])
    else:
        with pytest.raises(argparse.ArgumentTypeError, match="2\\*\\*63"):
            SEED(str(seed))


@pytest.mark.parametrize("n, batch, world, refused", [(140, 139, 2, True), (140, 1, 2, True), (140, 70, 2, False),
                                                      (142, 70, 2, False), (141, 70, 2, True), (28, 8, 2, False),
                                                      (28, 9, 2, True)])
def test_every_rank_gets_a_trajectory_of_every_batch(n: int, batch: int, world: int, refused: bool) -> None:
    from strl.distributed import check_rank_work
    from strl.errors import ConfigError

    batches = [list(range(s, min(s + batch, n))) for s in range(0, n, batch)]
    starved = any(len(b[r::world]) == 0 for b in batches for r in range(world))  # the ranks' shards, as shard()
    assert starved == refused
    if refused:
        with pytest.raises(ConfigError, match="--nproc"):
            check_rank_work(n, batch, world)
    else:
        check_rank_work(n, batch, world)


def test_a_batch_that_starves_a_rank_is_refused_before_the_ranks_start(tmp_path: Path) -> None:
    # 20 mazes: 14 training trajectories; batch 13 leaves a last batch of 1 for 2 ranks
    proc = _run(["strl-train", *TINY, "--batch-size", "13", "--nproc", "2", "--cache-dir", str(tmp_path / "cache"),
                 "--out", str(tmp_path / "run")])
    _one_line(proc, "fewer than --nproc 2")
    assert not (tmp_path / "run").exists()


# ------------------------------------------------------------------------------ the compiled kernel (item 4)
def test_compiled_kernel_without_a_compiler_trains_eager_saying_so(tmp_path: Path, monkeypatch, capsys) -> None:
    import torch._inductor.cpp_builder as builder
    from torch._inductor.exc import InvalidCxxCompiler

    from strl.checkpoint import load_checkpoint
    from strl.cli import train_main

    def no_compiler() -> str:
        raise InvalidCxxCompiler

    monkeypatch.setattr(builder, "get_cpp_compiler", no_compiler)
    rc = train_main([*TINY, "--lif-kernel", "compiled", "--cache-dir", str(tmp_path / "cache"), "--out",
                     str(tmp_path / "run"), "--format", "json"])
    err = capsys.readouterr().err
    assert rc == 0, err[-2000:]
    assert "needs a C++ compiler" in err and "eager LIF kernel" in err
    assert load_checkpoint(tmp_path / "run" / "last.pt").train_config.lif_kernel == "eager"


# ---------------------------------------------------------------------------------------- baselines (item 6)
def test_a_spiking_baseline_is_refused(trained_run: Path, tmp_path: Path) -> None:
    proc = _run(["strl-energy", "report", str(trained_run / "best.pt"), "--baseline", str(trained_run / "best.pt"),
                 "--max-trajectories", "1", "-o", str(tmp_path / "r.json")])
    _one_line(proc, "spiking")
    assert not (tmp_path / "r.json").exists()


@pytest.mark.slow
def test_spike_driven_and_bidirectional_baselines_are_refused(trained_run: Path, trained_sd_run: Path,
                                                              dataset, tmp_path: Path) -> None:
    from dataclasses import replace

    from strl.checkpoint import load_checkpoint
    from strl.config import TrainConfig
    from strl.train import train

    cfg = replace(load_checkpoint(trained_run / "best.pt").model_config, attention="bidirectional")
    train(cfg, dataset.config, TrainConfig(epochs=1, batch_size=8, max_steps=1, rollouts=0), tmp_path / "bi",
          dataset=dataset, progress=False, evaluate_at_end=False)
    for base in (trained_sd_run / "best.pt", tmp_path / "bi" / "best.pt"):
        proc = _run(["strl-energy", "report", str(trained_run / "best.pt"), "--baseline", str(base),
                     "--max-trajectories", "1"])
        _one_line(proc, "spiking")


def test_verify_with_an_empty_reader_list_is_refused(trained_run: Path, tmp_path: Path) -> None:
    proc = _run(["strl-export", "--to", "nir", str(trained_run / "best.pt"), "-o", str(tmp_path / "m.nir"),
                 "--verify-with", ""])
    _one_line(proc, "--verify-with")
    assert not (tmp_path / "m.nir").exists()


# ------------------------------------------------------------------------------------- user profiles (item 8)
def _user_profile(tmp_path: Path, drop: str) -> Path:
    """cmos45-fp32 copied as `mine`, without its weight_bits and the line `drop` (a regex)."""
    text = (ROOT / "energy" / "data" / "profiles.toml").read_text()
    block = re.search(r"^\[profiles\.cmos45-fp32\].*?(?=^\[profiles\.(?!cmos45-fp32[.\]])|\Z)", text, re.M | re.S)
    assert block is not None
    body = block.group(0).replace("[profiles.cmos45-fp32", "[profiles.mine")
    body = re.sub(r"^weight_bits = .*\n", "", body, flags=re.M)
    if drop:
        body = re.sub(drop, "", body, flags=re.M)
    path = tmp_path / "mine.toml"
    path.write_text("schema_version = 1\n\n" + body)
    return path


def test_a_profile_without_weight_bits_prices_under_the_default_dataflow(trained_run: Path, tmp_path: Path) -> None:
    proc = _run(["strl-energy", "report", str(trained_run / "best.pt"), "--profile-file",
                 str(_user_profile(tmp_path, "")), "--profile", "mine", "--max-trajectories", "1", "--format", "json"])
    assert proc.returncode == 0, proc.stderr[-2000:]
    mine = json.loads(proc.stdout)["energy"]["mine"]
    assert mine["joules_total"] > 0


@pytest.mark.parametrize("drop, field", [(r"^kind = .*\n", "kind"), (r"(?<=^ac = \{) pj = [^,]+,", "'ac'")])
def test_a_profile_missing_a_field_is_one_line_naming_it(drop: str, field: str, tmp_path: Path) -> None:
    from strl.energy.costs import ProfileError, load_profiles

    with pytest.raises(ProfileError, match=field):
        load_profiles([_user_profile(tmp_path, drop)])


# ----------------------------------------------------------------------------------------- folder locks (item 7)
_HOLD = """
import sys, time
from strl.locks import folder_lock
with folder_lock(sys.argv[1]):
    print("held", flush=True)
    time.sleep(60)
"""


def test_a_folder_held_by_another_process_is_refused_and_freed_by_its_death(tmp_path: Path) -> None:
    from strl.locks import FolderBusy, folder_lock

    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(tmp_path / "d")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(FolderBusy, match=f"process {holder.pid}"):
            with folder_lock(tmp_path / "d"):
                pass
    finally:
        holder.kill()
        holder.wait()
        holder.stdout.close()
    with folder_lock(tmp_path / "d"):  # the kernel dropped the dead holder's lock
        assert (tmp_path / "d" / ".strl.lock").read_text().strip() == str(os.getpid())
    assert (tmp_path / "d" / ".strl.lock").read_text() == ""  # a clean release leaves no process id


def test_a_stale_lock_of_a_dead_process_is_recovered_with_a_line(tmp_path: Path, capsys) -> None:
    from strl.locks import LOCK_NAME, folder_lock

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / LOCK_NAME).write_text(f"{dead.pid}\n")
    with folder_lock(tmp_path / "d"):
        pass
    assert f"recovered the lock left by process {dead.pid}" in capsys.readouterr().err


def test_two_trainings_in_one_folder_at_once_the_second_gets_one_line(tmp_path: Path) -> None:
    cache, run = tmp_path / "cache", tmp_path / "run"
    assert _run(["strl-data", "--mazes", "20", "--cache-dir", str(cache)]).returncode == 0
    first = subprocess.Popen([str(BIN / "strl-train"), "--preset", "tiny", "--mazes", "20", "--epochs", "200",
                              "--rollouts", "0", "--cache-dir", str(cache), "--out", str(run)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        lock = run / ".strl.lock"
        for _ in range(600):
            if lock.exists() and lock.read_text().strip() == str(first.pid):
                break
            time.sleep(0.1)
        else:
            pytest.fail("the first training never took its folder's lock")
        second = _run(["strl-train", "--preset", "tiny", "--mazes", "20", "--max-steps", "1", "--rollouts", "0",
                       "--seed", "1", "--cache-dir", str(cache), "--out", str(run)])
        _one_line(second, "in use by another strl command")
    finally:
        first.kill()
        first.wait()


# ------------------------------------------------------------------------------------------ full disks (item 9)
def _enospc(*_a, **_k):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_a_full_disk_is_one_line_naming_the_file_and_the_old_file_stays(tmp_path: Path, monkeypatch, capsys) -> None:
    import strl.files
    from strl.cli import data_main

    out = tmp_path / "data.json"
    out.write_text("the old output\n")
    assert data_main(["--mazes", "20", "--cache-dir", str(tmp_path / "cache")]) == 0  # the cache, while there is room
    capsys.readouterr()
    monkeypatch.setattr(strl.files, "fsync_path", _enospc)
    rc = data_main(["--mazes", "20", "--cache-dir", str(tmp_path / "cache"), "-o", str(out), "--force"])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("strl-data")]
    assert rc == 2
    assert err == [f"strl-data: error: {out}: {os.strerror(errno.ENOSPC)}; any earlier version of the file is "
                   "unchanged"]
    assert out.read_text() == "the old output\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache", "data.json"]  # no temp file left


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_full_disk_during_a_segments_export_keeps_the_old_export(trained_run: Path, tmp_path: Path,
                                                                   monkeypatch) -> None:
    import nir

    from strl.checkpoint import load_checkpoint
    from strl.export.nir.writer import export_nir

    ckpt = load_checkpoint(trained_run / "best.pt")
    out = tmp_path / "export" / "model.nir"
    export_nir(ckpt, out, segments=True)
    before = _digest(tmp_path / "export")
    assert any(k.startswith("model.segments/") for k in before)
    real, calls = nir.write, []

    def fills_up(path, graph):  # the disk fills while the third file (a segment) is written
        calls.append(path)
        if len(calls) == 3:  # each file is built in memory first (strl.files.write_hdf5): a part of it there
            path.write(b"partial") if hasattr(path, "write") else Path(path).write_bytes(b"partial")
            _enospc()
        real(path, graph)

    monkeypatch.setattr(nir, "write", fills_up)
    with pytest.raises(OSError):
        export_nir(ckpt, out, force=True, segments=True)
    assert _digest(tmp_path / "export") == before  # every old file as it was, nothing new beside them
    assert sorted(p.name for p in (tmp_path / "export").iterdir()) == ["model.nir", "model.nir.host.json",
                                                                       "model.segments"]
    monkeypatch.setattr(nir, "write", real)
    shutil.rmtree(tmp_path / "export" / "model.segments")
    (tmp_path / "export" / "model.segments").mkdir()
    (tmp_path / "export" / "model.segments" / "stale.nir").write_text("not ours any more")
    export_nir(ckpt, out, force=True, segments=True)  # the swap: the new set replaces the old folder whole
    assert set(_digest(tmp_path / "export")) == set(before)


# ------------------------------------------------------------------------------- checkpoint sizes (item 11)
_LOAD = """
import resource, sys
from strl.checkpoint import CheckpointError, load_checkpoint
try:
    load_checkpoint(sys.argv[1])
    print("loaded")
except CheckpointError as exc:
    print("refused", str(exc)[:300])
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024)
"""


@pytest.mark.parametrize("field, value", [("max_len", 30_000_000),
                                          pytest.param("d_model", 4_000_000, marks=pytest.mark.slow),
                                          pytest.param("n_layers", 10**6, marks=pytest.mark.slow)])
def test_checkpoint_sizes_are_checked_before_anything_is_allocated(field: str, value: int, trained_run: Path,
                                                                    tmp_path: Path) -> None:
    blob = torch.load(trained_run / "best.pt", weights_only=True)
    blob["model_config"][field] = value
    torch.save(blob, tmp_path / "big.pt")
    control = subprocess.run([sys.executable, "-c", _LOAD, str(trained_run / "best.pt")], capture_output=True,
                             text=True, timeout=300)
    proc = subprocess.run([sys.executable, "-c", _LOAD, str(tmp_path / "big.pt")], capture_output=True, text=True,
                          timeout=300)
    assert control.stdout.startswith("loaded"), control.stderr[-2000:]
    assert proc.stdout.startswith("refused"), proc.stderr[-2000:]
    assert "invalid checkpoint contents" in proc.stdout
    peak, control_peak = int(proc.stdout.split()[-1]), int(control.stdout.split()[-1])
    assert peak < control_peak + 200, (peak, control_peak)  # MiB: nothing the size of the config was allocated


# ---------------------------------------------------------- a real full disk: a small tmpfs where one may mount it
@pytest.fixture()
def small_fs(tmp_path: Path):
    """A 1300 KiB tmpfs (root on Linux); skipped where it cannot be mounted (the injected cases above run there)."""
    where = tmp_path / "fs"
    where.mkdir()
    if not sys.platform.startswith("linux") or os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a small tmpfs needs root on Linux")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1300k", "tmpfs", str(where)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()[:200]}")
    try:
        yield where
    finally:
        subprocess.run(["umount", str(where)], capture_output=True)


def test_a_full_tmpfs_keeps_the_old_segments_export(trained_run: Path, small_fs: Path) -> None:
    out = small_fs / "m.nir"
    first = _run(["strl-export", "--to", "nir", str(trained_run / "best.pt"), "-o", str(out), "--segments"])
    assert first.returncode == 0, first.stderr[-2000:]
    before = _digest(small_fs)
    assert shutil.disk_usage(small_fs).free < sum((small_fs / k).stat().st_size for k in before)  # no room twice
    again = _run(["strl-export", "--to", "nir", str(trained_run / "best.pt"), "-o", str(out), "--segments", "--force"])
    _one_line(again, "No space left on device")
    assert _digest(small_fs) == before
    assert sorted(p.name for p in small_fs.iterdir()) == ["m.nir", "m.nir.host.json", "m.segments"]


def test_training_on_a_full_tmpfs_is_one_line(small_fs: Path, tmp_path: Path) -> None:
    (small_fs / "filler").write_bytes(b"\0" * (shutil.disk_usage(small_fs).free - 16 * 1024))
    proc = _run(["strl-train", *TINY, "--cache-dir", str(tmp_path / "cache"), "--out", str(small_fs / "run")])
    _one_line(proc, "No space left on device")
    assert "best.pt" in proc.stderr or "last.pt" in proc.stderr
    assert sorted(p.name for p in small_fs.iterdir()) == ["filler"]  # no temp file, no half-written checkpoint


def test_an_hdf5_full_disk_error_is_one_line_and_other_runtime_errors_stay_bugs(capsys) -> None:
    from strl.cliutil import run_main

    text = ("Can't decrement id ref count (file write failed: time = Mon Dec 21 21:31:06 2026\n, filename = "
            "'/data/.m.hdf5.x.tmp', file descriptor = 3, errno = 28, error message = 'No space left on device')")

    def full() -> int:
        raise RuntimeError(text)

    assert run_main("strl-x", full) == 2
    assert capsys.readouterr().err == f"strl-x: error: /data/.m.hdf5.x.tmp: {os.strerror(errno.ENOSPC)}\n"

    def h5_oserror() -> int:  # h5py's OSError: no errno of its own, the errno inside a two-line text
        raise OSError(None, text)

    assert run_main("strl-x", h5_oserror) == 2
    assert capsys.readouterr().err == f"strl-x: error: {os.strerror(errno.ENOSPC)}\n"

    def bug() -> int:
        raise RuntimeError("a bug keeps its traceback")

    with pytest.raises(RuntimeError, match="a bug"):
        run_main("strl-x", bug)
