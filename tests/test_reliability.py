"""Hostile and careless inputs (issue 18), table-driven over the installed commands: each case
gives exit 2 with one line on stderr and leaves its inputs as they were."""

from __future__ import annotations

import hashlib
import re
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
    "export nir --verify-with unknown": (["strl-export", "--to", "nir", "CKPT", "-o", "OUT/x.nir",
                                          "--verify-with", "brian2"], "brian2"),
    "train --nproc 0": (["strl-train", "--preset", "tiny", "--nproc", "0", "--out", "OUT/run"], "--nproc"),
    "train --out under a file": (["strl-train", "--preset", "tiny", "--mazes", "20", "--max-steps",
                                  "1", "--out", "CKPT/run",
                                  "--cache-dir", "OUT/cache"], "in the way"),
    "energy --plots under a file": (["strl-energy", "report", "CKPT", "--max-trajectories", "1", "--plots",
                                     "CKPT/plots"], "in the way"),
    "eval --cache-dir under a file": (["strl-eval", "CKPT", "--cache-dir", "CKPT/cache"], "in the way"),
    "eval -o under a file": (["strl-eval", "CKPT", "-o", "CKPT/report.json"], "in the way"),
    "data -o under a file": (["strl-data", "--mazes", "20", "--cache-dir", "OUT/cache", "-o", "CKPT/data.json"],
                             "in the way"),
    # one overwrite rule: an existing -o is replaced only with --force
    "eval -o existing": (["strl-eval", "CKPT", "-o", "EXISTING"], "--force"),
    "energy -o existing": (["strl-energy", "report", "CKPT", "-o", "EXISTING"], "--force"),
    "data -o existing": (["strl-data", "--mazes", "20", "--cache-dir", "OUT/cache", "-o", "EXISTING"], "--force"),
    "maze2d -o existing": (["strl-data", "maze2d", "--steps", "5", "-o", "EXISTING"], "--force"),
    # arguments: counts >= 1, seeds >= 0, finite numbers
    "eval --target-return nan": (["strl-eval", "CKPT", "--target-return", "nan"], "--target-return"),
    "eval --rollouts -1": (["strl-eval", "CKPT", "--rollouts", "-1"], "--rollouts"),
    "eval --rollout-t-max 0": (["strl-eval", "CKPT", "--rollout-t-max", "0"], "--rollout-t-max"),
    "train --lr inf": (["strl-train", "--preset", "tiny", "--lr", "inf", "--out", "OUT/run"], "--lr"),
    "train --rollouts -1": (["strl-train", "--preset", "tiny", "--rollouts", "-1", "--out", "OUT/run"], "--rollouts"),
    "train --rollout-t-max 0": (["strl-train", "--preset", "tiny", "--rollout-t-max", "0", "--out", "OUT/run"],
                                "--rollout-t-max"),
    "train --seed -1": (["strl-train", "--preset", "tiny", "--seed", "-1", "--out", "OUT/run"], "--seed"),
    "train --batch-size 0": (["strl-train", "--preset", "tiny", "--batch-size", "0", "--out", "OUT/run"],
                             "--batch-size"),
    "energy --max-trajectories 0": (["strl-energy", "report", "CKPT", "--max-trajectories", "0"], "--max-trajectories"),
    "reproduce --threads -1": (["strl-reproduce", "run", "--threads", "-1", "--out", "OUT/grid"], "--threads"),
    "reproduce --energy-trajectories 0": (["strl-reproduce", "run", "--energy-trajectories", "0", "--out", "OUT/grid"],
                                          "--energy-trajectories"),
    "reproduce --cpus-per-run nan": (["strl-reproduce", "run", "--cpus-per-run", "nan", "--out", "OUT/grid"],
                                     "--cpus-per-run"),
    "export --reader-timeout inf": (["strl-export", "--to", "nir", "CKPT", "-o", "OUT/x.nir",
                                     "--verify-with", "snntorch",
                                     "--reader-timeout", "inf"], "--reader-timeout"),
    # sizes checked against memory before allocating
    "data --mazes 10**12": (["strl-data", "--mazes", str(10**12), "--cache-dir", "OUT/cache"], "needs about"),
    "data --t-max 10**9": (["strl-data", "--t-max", str(10**9), "--cache-dir", "OUT/cache"], "needs about"),
    "maze2d --steps 10**12": (["strl-data", "maze2d", "--steps", str(10**12), "-o", "OUT/m.hdf5"], "needs about"),
    "train --mazes 10**12": (["strl-train", "--preset", "tiny", "--mazes", str(10**12), "--cache-dir",
                              "OUT/cache", "--out", "OUT/run"],
                             "needs about"),
    # a file that fails its own check is never left behind
    "maze2d --steps 5": (["strl-data", "maze2d", "--steps", "5", "-o", "OUT/m.hdf5"], "nothing written"),
    # profile files: numbers only, finite, in range
    "energy profile pj = true": (["strl-energy", "report", "CKPT", "--profile-file", "PROFILE:true"], "pj must be"),
    "energy profile pj = 1e308": (["strl-energy", "report", "CKPT", "--profile-file", "PROFILE:1e308"], "pj must be"),
    "energy profile pj = nan": (["strl-energy", "report", "CKPT", "--profile-file", "PROFILE:nan"], "pj must be"),
    "energy profile pj = -1": (["strl-energy", "report", "CKPT", "--profile-file", "PROFILE:-1.0"], "pj must be"),
    "energy profile host = 'yes'": (["strl-energy", "report", "CKPT", "--profile-file", "PROFILE:HOST"],
                                    "host must be"),
}


def _profile(tmp_path: Path, value: str) -> Path:
    """A user profile file, a copy of the built-in Loihi profile under another name with one edit:
    its `ac` priced at `value`, or (HOST) its `mac` marked host = "yes"."""
    text = (Path(__file__).resolve().parents[1] / "energy" / "data" / "profiles.toml").read_text()
    block = re.search(r"^\[profiles\.loihi\].*?(?=^\[profiles\.(?!loihi[.\]])|\Z)", text, re.M | re.S)
    assert block is not None
    body = block.group(0).replace("[profiles.loihi", "[profiles.mine")
    if value == "HOST":
        body = re.sub(r"^mac = \{.*$", 'mac = { host = "yes", unit = "x", source = "y" }', body, flags=re.M)
    else:
        body = re.sub(r"^ac = \{ pj = [^,]+,", f"ac = {{ pj = {value},", body, flags=re.M)
    path = tmp_path / f"profile-{abs(hash(value))}.toml"
    path.write_text("schema_version = 1\n\n" + body)
    return path


def _arg(a: str, ckpt: Path, tmp_path: Path) -> str:
    if a.startswith("PROFILE:"):
        return str(_profile(tmp_path, a.split(":", 1)[1]))
    return (a.replace("CKPT", str(ckpt)).replace("OUT", str(tmp_path / "out"))
            .replace("EXISTING", str(tmp_path / "existing.json")))


@pytest.mark.parametrize("case", list(CASES))
def test_refused_in_one_line_and_inputs_untouched(case: str, trained_run: Path, tmp_path: Path) -> None:
    args, needle = CASES[case]
    ckpt = tmp_path / "ckpt.pt"
    shutil.copy(trained_run / "best.pt", ckpt)
    before = hashlib.sha256(ckpt.read_bytes()).hexdigest()
    (tmp_path / "existing.json").write_text("mine\n")
    argv = [str(BIN / args[0])] + [_arg(a, ckpt, tmp_path) for a in args[1:]]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], proc.stderr
    assert hashlib.sha256(ckpt.read_bytes()).hexdigest() == before
    assert (tmp_path / "existing.json").read_text() == "mine\n"
    assert not (tmp_path / "out").exists() or not any(p.is_file() for p in (tmp_path / "out").rglob("*")
                                                      if "cache" not in p.parts)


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


EDITS = ["all-nan weights", "one nan weight", "inf weights", "nan normalisation mean",
         "infinite rtg_scale", "theta below zero",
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
    proc = subprocess.run([str(BIN / "strl-energy"), "report", str(ckpt), "--max-trajectories",
                           "2", "--format", "json"],
                          capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-500:]
    assert not (tmp_path / "unrelated").exists()
    assert any((tmp_path / "cache").glob("maze-*.npz"))


@pytest.mark.parametrize("grid", ["[1, 2, 3]", "{}", '{"preset": "tiny", "seeds": 1, "models": [], "model_config": {}, '
                                  '"data_config": {}, "train_config": {}}',
                                  '{"preset": "tiny", "seeds": 1, "models": {"../x": {}}, "model_config": {}, '
                                  '"data_config": {}, "train_config": {}}', "not json"])
def test_render_refuses_a_malformed_grid_json(grid: str, tmp_path: Path) -> None:
    (tmp_path / "grid.json").write_text(grid)
    proc = subprocess.run([str(BIN / "strl-reproduce"), "render", str(tmp_path)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert not (tmp_path / "reproduction.md").exists()


def test_a_valid_user_profile_is_accepted(trained_run: Path, tmp_path: Path) -> None:
    """The control of the profile cases above: the same copy with a sane price is a profile."""
    import json

    path = _profile(tmp_path, "0.5")
    proc = subprocess.run([str(BIN / "strl-energy"), "report", str(trained_run / "best.pt"),
                           "--profile-file", str(path),
                           "--profile", "mine", "--max-trajectories", "1", "--format", "json"], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-500:]
    assert "mine" in json.loads(proc.stdout)["energy"]


def _train(out: Path, cache: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "strl-train"), "--preset", "tiny", "--mazes", "20", "--max-steps",
                           "1", "--rollouts", "0",
                           "--cache-dir", str(cache), "--out", str(out), "--format", "json", *extra],
                          capture_output=True, text=True, timeout=300)


def test_a_run_folder_refuses_a_rerun_with_other_settings(tmp_path: Path) -> None:
    """A run folder holds what made it (last.pt's configs): a rerun with other data or settings is
    refused with the difference named (resuming would train the old run on new data and append
    duplicate epochs), unless --no-resume; a folder holding only a foreign best.pt is refused too."""
    import torch

    run, cache = tmp_path / "run", tmp_path / "cache"
    assert _train(run, cache).returncode == 0
    history = (run / "metrics.json").read_text()
    for extra, named in ((("--mazes", "30"), "data.n_mazes 20 -> 30"), (("--lr", "0.002"), "train.lr"),
                         (("--model", "dt"), "model.kind")):
        proc = _train(run, cache, *extra)
        assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1 and named in proc.stderr, proc.stderr
        assert (run / "metrics.json").read_text() == history
    assert _train(run, cache).returncode == 0  # the same settings resume (nothing left to do)
    assert (run / "metrics.json").read_text() == history
    proc = _train(run, cache, "--mazes", "30", "--no-resume")
    assert proc.returncode == 0, proc.stderr
    assert torch.load(run / "last.pt", weights_only=True)["data_config"]["n_mazes"] == 30
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    shutil.copy(run / "best.pt", foreign / "best.pt")
    before = hashlib.sha256((foreign / "best.pt").read_bytes()).hexdigest()
    proc = _train(foreign, cache)
    assert proc.returncode == 2 and "no last.pt" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert hashlib.sha256((foreign / "best.pt").read_bytes()).hexdigest() == before


def test_a_save_killed_midway_leaves_no_temp_file_behind(tmp_path: Path) -> None:
    """The temp file a kill leaves beside last.pt (atomic_path's `.last.pt.*.tmp`) is removed
    when training next starts in the folder."""
    run, cache = tmp_path / "run", tmp_path / "cache"
    assert _train(run, cache).returncode == 0
    stale = [run / ".last.pt.abc123.tmp", run / ".metrics.json.x.tmp"]
    for p in stale:
        p.write_bytes(b"half a checkpoint")
    assert _train(run, cache).returncode == 0
    assert not any(p.exists() for p in stale) and not list(run.glob(".*.tmp"))


def _break(path: Path, how: str) -> None:
    import numpy as np

    if how == "truncated":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif how == "empty":
        path.write_bytes(b"")
    else:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        if how == "nan states":
            arrays["traj_states"] = arrays["traj_states"].copy()
            arrays["traj_states"][0, 0, 0] = np.nan
        elif how == "wrong shape":
            arrays["traj_actions"] = arrays["traj_actions"][:, :-1]
        elif how == "split index out of range":
            arrays["split_test"] = arrays["split_test"].copy()
            arrays["split_test"][0] = 10**6
        elif how == "action out of range":
            arrays["traj_actions"] = arrays["traj_actions"].copy()
            arrays["traj_actions"][0, 0] = 7
        with path.open("wb") as fh:
            np.savez(fh, **arrays)


@pytest.mark.parametrize("how", ["truncated", "empty", "nan states", "wrong shape", "split index out of range",
                                 "action out of range"])
def test_a_broken_cache_entry_is_rebuilt_with_a_notice(how: str, tmp_path: Path) -> None:
    import json

    cache = tmp_path / "cache"
    run = lambda: subprocess.run(  # noqa: E731
        [str(BIN / "strl-data"), "--mazes", "20", "--cache-dir", str(cache), "--format", "json"],
        capture_output=True, text=True, timeout=300)
    first = run()
    assert first.returncode == 0, first.stderr
    entry = Path(json.loads(first.stdout)["path"])
    good = entry.read_bytes()
    _break(entry, how)
    again = run()
    assert again.returncode == 0, again.stderr
    notice = [line for line in again.stderr.splitlines() if "rebuilding the broken dataset cache entry" in line]
    assert len(notice) == 1 and str(entry) in notice[0]
    assert entry.read_bytes() == good  # rebuilt as it was (the generator is deterministic)


def _children(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if int((p / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(p.name))
            except (OSError, ValueError, IndexError):
                pass
    return out


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from /proc")
def test_killing_strl_data_leaves_no_pool_worker_behind(tmp_path: Path) -> None:
    """`strl-data` builds a large dataset in a process pool; killed with SIGKILL (it cannot tell
    its workers), the workers notice within a second and exit instead of waiting forever."""
    import os
    import signal
    import time

    proc = subprocess.Popen([str(BIN / "strl-data"), "--mazes", "40000", "--cache-dir", str(tmp_path)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers: list[int] = []
    deadline = time.monotonic() + 60
    while len(workers) < 2 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.2)
        workers = _children(proc.pid)
    assert len(workers) >= 2, "the pool never started"
    time.sleep(0.5)
    workers = _children(proc.pid)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 10
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = [w for w in workers if _alive(w)]
    for w in left:
        os.kill(w, signal.SIGKILL)
    assert not left, f"pool workers still alive 10 s after the kill: {left}"


# --- the default run keeps one case per command; the whole matrix runs under `make test-slow` ---
# (applied here, after every case is defined, so cases added above join the matrix unmarked)
def _slow_after_first(test: object, key: object) -> None:
    """Mark every parametrized case of `test` `slow` but the first one of each `key(value)`."""
    marks = test.pytestmark  # type: ignore[attr-defined]
    i = next(i for i, m in enumerate(marks) if m.name == "parametrize")
    argname, values = marks[i].args[:2]
    seen: set[object] = set()
    params = []
    for v in values:
        k = key(v)  # type: ignore[operator]
        params.append(v if k not in seen else pytest.param(v, marks=pytest.mark.slow))
        seen.add(k)
    marks[i] = pytest.mark.parametrize(argname, params, **marks[i].kwargs).mark


_slow_after_first(test_refused_in_one_line_and_inputs_untouched, lambda case: CASES[case][0][0])  # per command
_slow_after_first(test_edited_checkpoint_is_refused_by_every_command, lambda what: "every command")
_slow_after_first(test_render_refuses_a_malformed_grid_json, lambda grid: "render")
_slow_after_first(test_a_broken_cache_entry_is_rebuilt_with_a_notice, lambda how: "strl-data")
