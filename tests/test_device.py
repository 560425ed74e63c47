"""Devices and precision (strl.device): --device cpu|cuda|auto, bf16 autocast, checkpoints that
hold CPU tensors only and load anywhere. The tests marked `gpu` run only where torch sees CUDA."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from strl.checkpoint import load_checkpoint
from strl.config import ModelConfig, TrainConfig
from strl.data import MazeDataset
from strl.device import (
    autocast,
    check_precision,
    cpu_flags,
    model_device,
    move_batch,
    native_bf16,
    resolve_device,
    resolve_precision,
)
from strl.errors import ConfigError
from strl.evaluate import evaluate_split, rollout
from strl.train import train
from strl.trajectories import iter_batches

BIN = Path(sys.executable).parent
CUDA = torch.cuda.is_available()
gpu = pytest.mark.skipif(not CUDA, reason="needs a CUDA GPU (torch.cuda.is_available() is False)")


def _tensors(obj: object, path: str = "") -> list[tuple[str, torch.Tensor]]:
    """Every tensor in a nested checkpoint blob, with where it sits."""
    if isinstance(obj, torch.Tensor):
        return [(path, obj)]
    if isinstance(obj, dict):
        return [t for k, v in obj.items() for t in _tensors(v, f"{path}.{k}")]
    if isinstance(obj, (list, tuple)):
        return [t for i, v in enumerate(obj) for t in _tensors(v, f"{path}[{i}]")]
    return []


def _assert_cpu_only(path: Path) -> None:
    blob = torch.load(path, weights_only=True)  # no map_location: each tensor comes back where it was saved
    tensors = _tensors(blob)
    assert blob["state_dict"] and tensors
    bad = [name for name, t in tensors if t.device.type != "cpu"]
    assert not bad, f"{path.name}: tensors saved off the CPU: {bad[:5]}"


# --- resolve_device, autocast ------------------------------------------------------------------
def test_auto_is_cuda_when_present_else_cpu(monkeypatch: pytest.MonkeyPatch) -> None:
    assert resolve_device("auto") == torch.device("cuda" if CUDA else "cpu")
    assert resolve_device("cpu") == torch.device("cpu") and resolve_device(" CPU ") == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto").type == "cuda"


@pytest.mark.parametrize("name", ["cuda", "cuda:0", "CUDA"])
def test_cuda_without_cuda_is_a_one_line_config_error(monkeypatch: pytest.MonkeyPatch, name: str) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ConfigError, match="no CUDA GPU") as err:
        resolve_device(name)
    assert len(str(err.value).splitlines()) == 1


@pytest.mark.parametrize("name", ["gpu", "tpu", "cuda:x", "", "mps"])
def test_unknown_device_refused(name: str) -> None:
    with pytest.raises(ConfigError, match="unknown device"):
        resolve_device(name)


def test_autocast_fp32_is_a_no_op_and_bf16_autocasts() -> None:
    a, b = torch.randn(4, 8), torch.randn(8, 3)
    with autocast("cpu", "fp32"):
        assert not torch.is_autocast_enabled("cpu")
        assert torch.equal(a @ b, a.matmul(b)) and (a @ b).dtype == torch.float32
    with autocast(torch.device("cpu"), "bf16"):  # allowed on the CPU: see strl.device's docstring
        assert (a @ b).dtype == torch.bfloat16
    for bad in ("fp16", "float32", "BF16", "AUTO"):
        with pytest.raises(ConfigError, match="unknown precision"):
            check_precision(bad)
        with pytest.raises(ConfigError, match="unknown precision"):
            autocast("cpu", bad)


# --- precision "auto" ----------------------------------------------------------------------------
ZEN2 = "processor\t: 0\nmodel name\t: AMD EPYC 7B12\nflags\t\t: fpu sse2 avx avx2 fma f16c\n\nprocessor\t: 1\n"
SAPPHIRE = "model name\t: Intel(R) Xeon(R) Platinum 8481C\nflags\t\t: avx2 avx512f avx512_bf16 amx_bf16 amx_tile\n"


def test_cpu_flags_read_the_first_flags_line(tmp_path: Path) -> None:
    info = tmp_path / "cpuinfo"
    info.write_text(ZEN2)
    assert cpu_flags(info) == {"fpu", "sse2", "avx", "avx2", "fma", "f16c"}
    info.write_text("processor\t: 0\nFeatures\t: fp asimd\n")  # an Arm CPU lists "Features", not x86 flags
    assert cpu_flags(info) is None
    assert cpu_flags(tmp_path / "missing") is None


@pytest.mark.parametrize(("cpuinfo", "expected"), [(ZEN2, "fp32"), (SAPPHIRE, "bf16"),
                                                   ("flags\t: avx2 avx512f avx512_bf16\n", "bf16"),
                                                   ("flags\t: avx2 avx512f avx512_vnni\n", "fp32")])
def test_auto_precision_is_bf16_only_with_native_bf16(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                      cpuinfo: str, expected: str) -> None:
    import strl.device as device

    info = tmp_path / "cpuinfo"
    info.write_text(cpuinfo)
    monkeypatch.setattr(device, "CPUINFO", info)
    monkeypatch.setattr(device.cpu_flags, "__defaults__", (info,))
    assert resolve_precision("auto", "cpu") == expected and native_bf16("cpu") == (expected == "bf16")
    assert resolve_precision("fp32", "cpu") == "fp32" and resolve_precision("bf16", "cpu") == "bf16"  # as asked
    with autocast("cpu", "auto"):
        assert torch.is_autocast_enabled("cpu") == (expected == "bf16")


def test_auto_precision_without_cpuinfo_asks_torch(monkeypatch: pytest.MonkeyPatch) -> None:
    import strl.device as device

    monkeypatch.setattr(device, "cpu_flags", lambda: None)
    for amx, avx512_bf16, expected in ((False, False, "fp32"), (True, False, "bf16"), (False, True, "bf16")):
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda v=amx: v)
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda v=avx512_bf16: v)
        assert resolve_precision("auto", "cpu") == expected


def test_auto_precision_on_cuda_follows_torch(monkeypatch: pytest.MonkeyPatch) -> None:
    for supported, expected in ((True, "bf16"), (False, "fp32")):
        monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda v=supported: v)
        assert resolve_precision("auto", torch.device("cuda")) == expected


@pytest.mark.parametrize(("cpuinfo", "expected"), [(ZEN2, "fp32"), (SAPPHIRE, "bf16")])
def test_strl_train_precision_auto_follows_the_cpu(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                   cpuinfo: str, expected: str,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """`strl-train` with no --precision (auto) computes its steps in fp32 on a CPU without native bf16
    and in bf16 with it: the flags are mocked, the precision each optimiser step ran in recorded."""
    import strl.device as device
    import strl.train as train_module
    from strl.cli import train_main

    info = tmp_path / "cpuinfo"
    info.write_text(cpuinfo)
    monkeypatch.setattr(device.cpu_flags, "__defaults__", (info,))
    real, seen = train_module._step, []

    def spy(*args: object, **kwargs: object) -> object:
        seen.append(args[5])  # _step(net, batch, opt, sched, grad_clip, precision, ...)
        return real(*args, **kwargs)

    monkeypatch.setattr(train_module, "_step", spy)
    argv = ["--preset", "tiny", "--mazes", "40", "--max-steps", "2", "--rollouts", "1", "--rollout-t-max", "5",
            "--cache-dir", str(tmp_path / "cache"), "--out", str(tmp_path / "run"), "--format", "json"]
    assert train_main(argv) == 0
    capsys.readouterr()
    assert seen and set(seen) == {expected}


def test_model_device_and_move_batch(dataset: MazeDataset) -> None:
    assert model_device(torch.nn.Identity()) == torch.device("cpu")  # no parameters: the CPU
    assert model_device(torch.nn.Linear(2, 2)) == torch.device("cpu")
    batch = next(iter_batches(dataset.split("test"), dataset.normalization(), 4, 3))
    moved = move_batch(batch, torch.device("cpu"))
    assert moved.keys() == batch.keys() and all(moved[k] is batch[k] for k in batch)  # on the CPU: the same tensors


# --- the commands ------------------------------------------------------------------------------
def _run_without_cuda(cmd: str, *args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": ""}  # torch sees no GPU, on any machine
    return subprocess.run([str(BIN / cmd), *args], capture_output=True, text=True, cwd=cwd, env=env, timeout=600)


@pytest.mark.parametrize("cmd", ["strl-eval", "strl-train", "strl-energy", "strl-reproduce"])
def test_device_cuda_without_a_gpu_is_one_line(cmd: str, trained_run: Path, tmp_path: Path) -> None:
    ckpt = str(trained_run / "best.pt")
    args = {"strl-eval": [ckpt], "strl-train": ["--out", str(tmp_path / "run")], "strl-energy": ["report", ckpt],
            "strl-reproduce": ["run", "--out", str(tmp_path / "grid")]}[cmd]
    out = _run_without_cuda(cmd, *args, "--device", "cuda", "--cache-dir", str(tmp_path / "cache"), cwd=tmp_path)
    assert out.returncode == 2 and out.stdout == ""
    assert len(out.stderr.strip().splitlines()) == 1 and out.stderr.startswith(f"{cmd}: error:"), out.stderr
    assert "CUDA" in out.stderr
    assert not (tmp_path / "run").exists() and not (tmp_path / "grid").exists()  # refused before any work


def test_bad_device_and_precision_names_are_one_line(trained_run: Path, tmp_path: Path) -> None:
    for extra in (["--device", "gpu"], ["--precision", "fp16"]):
        out = _run_without_cuda("strl-eval", str(trained_run / "best.pt"), *extra, cwd=tmp_path)
        assert (out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1
                and out.stderr.startswith("strl-eval: error:"))


def test_eval_device_auto_and_bf16_in_process(trained_run: Path, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    from strl.cli import eval_main

    common = [str(trained_run / "best.pt"), "--cache-dir", str(tmp_path), "--rollouts", "2", "--format", "json"]
    assert eval_main([*common]) == 0
    default = json.loads(capsys.readouterr().out)
    assert eval_main([*common, "--device", "cpu", "--precision", resolve_precision("auto", "cpu")]) == 0
    assert json.loads(capsys.readouterr().out) == default  # the defaults are cpu and auto (this CPU's precision)
    if not CUDA:
        assert eval_main([*common, "--device", "auto"]) == 0
        assert json.loads(capsys.readouterr().out) == default  # auto is the CPU here
    assert eval_main([*common, "--precision", "bf16"]) == 0
    bf16 = json.loads(capsys.readouterr().out)
    assert (bf16["test"]["tokens"] == default["test"]["tokens"]
            and abs(bf16["test"]["accuracy"] - default["test"]["accuracy"]) < 0.2)


# --- training and checkpoints ------------------------------------------------------------------
def test_cpu_checkpoints_hold_cpu_tensors_and_match_the_default(tmp_path: Path, short_dataset: MazeDataset,
                                                                model_cfg: ModelConfig) -> None:
    cfg = TrainConfig(epochs=1, batch_size=8, max_steps=2, rollouts=1, rollout_t_max=5)
    mcfg = replace(model_cfg, max_len=30)
    default = train(mcfg, short_dataset.config, cfg, tmp_path / "default", dataset=short_dataset, progress=False,
                    evaluate_at_end=False)
    explicit = train(mcfg, short_dataset.config, cfg, tmp_path / "cpu", dataset=short_dataset, progress=False,
                     evaluate_at_end=False,
                     device="cpu", precision="fp32")
    for path in (explicit.best, explicit.last):
        _assert_cpu_only(path)
    a, b = load_checkpoint(default.last), load_checkpoint(explicit.last)
    assert all(torch.equal(a.state_dict[k], b.state_dict[k]) for k in a.state_dict)  # device="cpu" is today's behaviour
    assert "cuda_rng" not in b.resume and set(b.resume) == set(a.resume)
    model = b.build_model("cpu")
    assert model_device(model).type == "cpu" and not model.training


def test_bf16_training_keeps_fp32_weights_and_decodes(tmp_path: Path, short_dataset: MazeDataset,
                                                      model_cfg: ModelConfig) -> None:
    cfg = TrainConfig(epochs=1, batch_size=8, max_steps=3, rollouts=2, rollout_t_max=10)
    for kind in ("strl", "dt"):
        mcfg = replace(model_cfg, kind=kind, max_len=30)
        run = train(mcfg, short_dataset.config, cfg, tmp_path / kind, dataset=short_dataset,
                    progress=False, precision="bf16")
        assert run.history[-1]["step"] == 3 and run.test["test"]["tokens"] > 0
        ckpt = load_checkpoint(run.last)
        assert {t.dtype for t in ckpt.state_dict.values()} <= {torch.float32, torch.int64}
        assert all(t.dtype == torch.float32 for name, t in _tensors(ckpt.resume["optimizer"]["state"])
                   if "exp_avg" in name)
        model = ckpt.build_model()
        mazes = [short_dataset.maze(i) for i in short_dataset.split("test").maze_index[:2]]
        with autocast("cpu", "bf16"):  # the DT's fp32 cache takes bf16 keys and values
            res = rollout(model, mazes, ckpt.normalization, short_dataset.config, -1.0, t_max=10,
                          max_len=30, mode="check")
        assert res.decoding_check["steps"] > 0 and math.isfinite(res.decoding_check["max_abs_diff"])


def test_train_refuses_a_bad_device_or_precision_before_any_work(tmp_path: Path, short_dataset: MazeDataset,
                                                                  model_cfg: ModelConfig) -> None:
    cfg = TrainConfig(epochs=1, batch_size=8, max_steps=1)
    with pytest.raises(ConfigError, match="unknown precision"):
        train(model_cfg, short_dataset.config, cfg, tmp_path / "a", dataset=short_dataset,
              progress=False, precision="fp16")
    with pytest.raises(ConfigError, match="unknown device"):
        train(model_cfg, short_dataset.config, cfg, tmp_path / "b", dataset=short_dataset, progress=False, device="gpu")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


# --- on a GPU ----------------------------------------------------------------------------------
@pytest.mark.gpu
@gpu
def test_cuda_bf16_run_loads_on_cpu_with_the_same_accuracy(tmp_path: Path, short_dataset: MazeDataset,
                                                           model_cfg: ModelConfig,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    from strl.cli import eval_main
    from strl.energy.costs import load_profiles, resolve
    from strl.energy.report import build_report

    cfg = TrainConfig(epochs=1, batch_size=8, max_steps=6, rollouts=2, rollout_t_max=10)
    for kind in ("strl", "dt"):
        mcfg = replace(model_cfg, kind=kind, max_len=30)
        run = train(mcfg, short_dataset.config, cfg, tmp_path / kind, dataset=short_dataset,
                    progress=False, device="cuda",
                    precision="bf16")
        for path in (run.best, run.last):
            _assert_cpu_only(path)
        assert "cuda_rng" in load_checkpoint(run.last).resume
        ckpt = load_checkpoint(run.best)
        on_cpu = evaluate_split(ckpt.build_model(), short_dataset.split("test"), ckpt.normalization)
        assert on_cpu["tokens"] == run.test["test"]["tokens"]
        # fp32 on cuda against fp32 on cpu
        assert on_cpu["accuracy"] == pytest.approx(run.test["test"]["accuracy"], abs=0.05)
        with autocast("cuda", "bf16"):
            on_gpu_bf16 = evaluate_split(ckpt.build_model("cuda"), short_dataset.split("test"), ckpt.normalization)
        assert on_gpu_bf16["accuracy"] == pytest.approx(on_cpu["accuracy"], abs=0.1)
        for mode in ("incremental", "check"):  # decoders' caches and masks on the GPU
            argv = [str(run.best), "--cache-dir", str(tmp_path / "cache"), "--rollouts", "2", "--rollout",
                    mode, "--device", "cuda",
                    "--precision", "bf16", "--format", "json"]
            assert eval_main(argv) == 0
            closed = json.loads(capsys.readouterr().out)["closed_loop"]
            assert closed["episodes"] == 2 and (mode == "incremental") == (closed["decoding"] == "incremental")
        profiles = load_profiles()
        reports = [build_report(run.best, "test", profiles, resolve(None, profiles), max_trajectories=4,
                                cache_dir=tmp_path / "cache", device=d) for d in ("cpu", "cuda")]
        assert reports[0].tokens == reports[1].tokens and reports[0].totals["dense"] == reports[1].totals["dense"]
        # spikes may flip at float rounding
        assert reports[1].totals["ac"] == pytest.approx(reports[0].totals["ac"], rel=0.05)


@pytest.mark.gpu
@gpu
def test_a_cuda_run_resumes_on_the_cpu(tmp_path: Path, short_dataset: MazeDataset, model_cfg: ModelConfig,
                                       monkeypatch: pytest.MonkeyPatch) -> None:
    import strl.train as train_module

    cfg = TrainConfig(epochs=2, batch_size=8, save_every=4, rollouts=1, rollout_t_max=5)  # 6 steps per epoch
    for kind in ("strl", "dt"):
        mcfg = replace(model_cfg, kind=kind, dropout=0.1 if kind == "dt" else 0.0, max_len=30)
        real, calls = train_module.masked_loss_and_correct, {"n": 0}

        def crash_at_step_10(*args, calls=calls, real=real):  # noqa: ANN002
            calls["n"] += 1
            if calls["n"] == 10:
                raise KeyboardInterrupt
            return real(*args)

        monkeypatch.setattr(train_module, "masked_loss_and_correct", crash_at_step_10)
        with pytest.raises(KeyboardInterrupt):
            train(mcfg, short_dataset.config, cfg, tmp_path / kind, dataset=short_dataset, progress=False,
                  evaluate_at_end=False,
                  device="cuda")
        monkeypatch.setattr(train_module, "masked_loss_and_correct", real)
        assert load_checkpoint(tmp_path / kind / "last.pt").resume["step"] == 8
        resumed = train(mcfg, short_dataset.config, cfg, tmp_path / kind, dataset=short_dataset, progress=False,
                        evaluate_at_end=False, device="cpu")
        assert [h["step"] for h in resumed.history] == [6, 12]
        _assert_cpu_only(resumed.last)
