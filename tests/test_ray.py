"""The grid on Ray (issue 17, reports/executors.py): a local Ray instance (2 CPUs) runs a tiny
two-seed grid, each (model, seed) a task, into the files the local executor writes, with the
same results; a failing run is retried once and then reported in one error."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

ray = pytest.importorskip("ray")

from strl.reports.executors import RayRunError, run_on_ray  # noqa: E402
from strl.reports.grid import GridSpec, run_grid  # noqa: E402

SPEC = GridSpec(preset="tiny", seeds=2, models=("strl-causal", "dt"), epochs=1, max_steps=2, mazes=40,
                t_max=30, rollouts=2,
                rollout_t_max=10)


def _results(root: Path) -> dict[str, dict]:
    return {str(p.relative_to(root)): json.loads(p.read_text()) for p in sorted(root.glob("*/seed*/test_metrics.json"))}


def test_ray_grid_equals_local_grid(tmp_path: Path) -> None:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as each Ray task (num_cpus=1) runs: one thread, the same arithmetic
    try:
        run_grid(SPEC, tmp_path / "local", cache_dir=tmp_path / "cache", progress=False, energy=None)
    finally:
        torch.set_num_threads(threads)
    run_grid(SPEC, tmp_path / "ray", cache_dir=tmp_path / "cache", progress=False, energy=None, executor="ray")
    local, on_ray = _results(tmp_path / "local"), _results(tmp_path / "ray")
    assert len(local) == 4 and local.keys() == on_ray.keys()
    for key in local:
        a, b = local[key], on_ray[key]
        assert a["test"]["accuracy"] == pytest.approx(b["test"]["accuracy"], abs=1e-9), key
        assert a["test"]["loss"] == pytest.approx(b["test"]["loss"], rel=1e-6), key
        assert a["closed_loop"]["success_rate"] == b["closed_loop"]["success_rate"], key
    grid = json.loads((tmp_path / "ray" / "grid.json").read_text())
    assert set(grid["models"]) == {"strl-causal", "dt"} and grid["seeds"] == 2
    again = run_grid(SPEC, tmp_path / "ray", cache_dir=tmp_path / "cache", progress=False, energy=None, executor="ray")
    assert _results(again) == on_ray  # finished runs are skipped


def _fails(log: Path, name: str, seed: int) -> str:
    with open(log / f"attempts-{name}", "a") as fh:  # one line per attempt
        fh.write("x\n")
    if name == "bad":
        raise ValueError(f"run {name} cannot start")
    return f"{name}/{seed}"


def test_failed_run_is_retried_then_reported(tmp_path: Path) -> None:
    import sys
    from functools import partial

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import a test module
    with pytest.raises(RayRunError, match=r"1 of 2 runs failed on Ray after a retry: bad/seed0: .*cannot start"):
        run_on_ray([("good", 0), ("bad", 0)], partial(_fails, tmp_path), progress=False, num_cpus=2)
    assert ((tmp_path / "attempts-bad").read_text().count("x") == 2
            and (tmp_path / "attempts-good").read_text().count("x") == 1)
