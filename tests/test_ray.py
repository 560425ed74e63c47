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


# issue 29: an --address fails fast, in one line, before any work, and leaves no Ray process behind


def _closed_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _processes_with(marker: str) -> list[int]:
    """Processes whose environment holds `marker` (inherited by everything the command started)."""
    found = []
    for env in Path("/proc").glob("[0-9]*/environ"):
        try:
            if marker.encode() in env.read_bytes():
                found.append(int(env.parent.name))
        except OSError:  # gone meanwhile, or not ours
            pass
    return found


def test_reproduce_run_refuses_an_unreachable_address_in_one_line(tmp_path: Path) -> None:
    """`strl-reproduce run --executor ray --address` of a closed loopback port: exit 2, one line, no
    file in --out, no Ray process left, long before any time limit."""
    import os
    import subprocess
    import sys
    import time
    import uuid

    marker = f"STRL_RAY_TEST={uuid.uuid4().hex}"
    out = tmp_path / "out"
    exe = str(Path(sys.executable).with_name("strl-reproduce"))
    t0 = time.monotonic()
    res = subprocess.run([exe, "run", "--executor", "ray", "--address", f"127.0.0.1:{_closed_port()}", "--preset",
                          "tiny", "--models", "dt", "--seeds", "1", "--out", str(out)], capture_output=True, text=True,
                         env={**os.environ, marker.split("=")[0]: marker.split("=")[1]}, timeout=120)
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and "cannot connect" in res.stderr, res.stderr
    assert time.monotonic() - t0 < 60 and not out.exists()
    assert _processes_with(marker) == []


BAD_ADDRESSES = [("not an address", "not a Ray address"), ("127.0.0.1:99999", "not in 1..65535"),
                 ("http://127.0.0.1:6379", "the only scheme is ray://"), ("999.1.1.1:6379", "neither a host name"),
                 ("127.0.0.1:", "not a Ray address"), (":6379", "not a Ray address"),
                 ("[::1]:1", "cannot connect"), ("localhost:{closed}", "cannot connect")]


@pytest.mark.slow
@pytest.mark.parametrize(("address", "says"), BAD_ADDRESSES)
def test_a_bad_address_is_one_line_before_any_work(tmp_path: Path, address: str, says: str) -> None:
    from strl.errors import StrlError

    with pytest.raises(StrlError, match=says) as err:
        run_grid(SPEC, tmp_path / "out", cache_dir=tmp_path / "cache", progress=False, energy=None, executor="ray",
                 address=address.format(closed=_closed_port()), connect_timeout=2.0)
    assert "\n" not in str(err.value) and not (tmp_path / "out").exists() and not (tmp_path / "cache").exists()
    assert not ray.is_initialized()


@pytest.mark.slow
def test_a_silent_or_foreign_listener_is_refused_within_the_time_limit() -> None:
    """A port that accepts and says nothing: refused after the connect timeout; one that answers in
    another protocol (HTTP/1.1): refused at once. Ray is never started."""
    import socket
    import threading
    import time

    from strl.errors import StrlError
    from strl.reports.executors import check_address

    with socket.socket() as silent, socket.socket() as foreign:
        for s in (silent, foreign):
            s.bind(("127.0.0.1", 0))
            s.listen(4)

        def answer() -> None:
            conn, _ = foreign.accept()
            with conn:
                conn.sendall(b"HTTP/1.1 400 Bad Request\r\n\r\n")

        threading.Thread(target=answer, daemon=True).start()
        t0 = time.monotonic()
        with pytest.raises(StrlError, match=r"no answer within 1\.5 s"):
            check_address(f"127.0.0.1:{silent.getsockname()[1]}", 1.5)
        assert 1.4 < time.monotonic() - t0 < 10
        with pytest.raises(StrlError, match="does not speak gRPC"):
            check_address(f"127.0.0.1:{foreign.getsockname()[1]}", 5.0)
    assert not ray.is_initialized()


def test_a_ray_client_address_without_ray_client_is_one_line() -> None:
    import importlib.util

    from strl.errors import StrlError
    from strl.reports.executors import check_address

    if importlib.util.find_spec("grpc") is not None:
        pytest.skip("ray[client] is installed here")
    with pytest.raises(StrlError, match=r"needs the Ray Client packages \(pip install 'ray\[client\]'\)"):
        check_address(f"ray://127.0.0.1:{_closed_port()}")


def test_ray_init_refusals_are_one_line_and_shut_ray_down(monkeypatch: pytest.MonkeyPatch) -> None:
    """Ray's own refusals (a cluster's authentication) become one line, and a half-started Ray is shut down."""
    from strl.errors import StrlError
    from strl.reports import executors

    calls = []

    def refuse(**kwargs) -> None:
        calls.append(kwargs)
        raise ray.exceptions.AuthenticationError("Token authentication failed: the token does not match\nmore")

    monkeypatch.setattr(ray, "init", refuse)
    monkeypatch.setattr(ray, "is_initialized", lambda: bool(calls))
    monkeypatch.setattr(ray, "shutdown", lambda: calls.append("shutdown"))
    with pytest.raises(StrlError) as err:
        executors._init(ray, "127.0.0.1:6379", None)
    assert str(err.value) == ("Ray at 127.0.0.1:6379: authentication failed (Token authentication failed: the token "
                              "does not match)")
    assert calls[-1] == "shutdown"


@pytest.mark.slow
def test_the_probe_passes_a_real_ray_head() -> None:
    """check_address accepts a real Ray head's GCS address (a local instance started here)."""
    from strl.reports.executors import check_address

    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        gcs = ray.get_runtime_context().gcs_address
        assert check_address(gcs, 10.0).port == int(gcs.rsplit(":", 1)[1])
    finally:
        if started:
            ray.shutdown()
