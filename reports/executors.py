"""Where the grid's runs execute: `run_on_ray` makes each (model, seed) a Ray task (issue 17).

Each task calls `strl.reports.grid.run_one` with its CPU and GPU resources declared, so Ray places
it on any node of the cluster (`address`; a local Ray instance when none is given) and the
files land where the local executor writes them (the results folder must be on a file system
every node sees). A task that fails is retried once (`max_retries=1, retry_exceptions=True`);
one that fails again is reported, after the others finish, in one error naming each failed run.
Progress is a tqdm bar over the finished tasks. `ray` is an optional extra (`pip install
strl[ray]`): the local executor needs nothing.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from tqdm import tqdm

from strl.errors import StrlError

__all__ = ["run_on_ray", "RayRunError"]


class RayRunError(StrlError, RuntimeError):
    """One or more grid runs failed on Ray after their retry."""


def _call(run: Callable[..., Any], name: str, seed: int) -> Any:
    """The task body: Ray's remote needs a plain function, `run` may be a partial."""
    return run(name, seed)


def run_on_ray(jobs: Sequence[tuple[str, int]], run: Callable[..., Any], *,
               address: str | None = None, cpus: float = 1.0,
               gpus: float = 0.0, progress: bool = True, num_cpus: int | None = None) -> list[str]:
    """Run `run(name, seed)` for every job as a Ray task; returns the run folders. `num_cpus`
    sizes a local instance (ignored with an `address`)."""
    try:
        import ray
    except ImportError:
        raise StrlError("--executor ray needs the ray package (pip install 'strl[ray]')") from None
    if not jobs:
        return []
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, num_cpus=None if address else num_cpus, include_dashboard=False, log_to_driver=False,
                 configure_logging=False)
    try:
        task = ray.remote(num_cpus=cpus, num_gpus=gpus, max_retries=1, retry_exceptions=True)(_call)
        shared = ray.put(run)
        refs = {task.remote(shared, name, seed): (name, seed) for name, seed in jobs}
        done, failed = [], []
        pending = list(refs)
        with tqdm(total=len(refs), desc="grid on ray", unit="run", disable=None if progress else True) as bar:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                for ref in ready:
                    try:
                        done.append(ray.get(ref))
                    except Exception as exc:  # noqa: BLE001 - reported for every run, after the others
                        name, seed = refs[ref]
                        failed.append(
                            f"{name}/seed{seed}: "
                            f"{str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__}")
                    bar.update(1)
        if failed:
            raise RayRunError(f"{len(failed)} of {len(refs)} runs failed on Ray after a retry: " + "; ".join(failed))
        return done
    finally:
        if started:
            ray.shutdown()
