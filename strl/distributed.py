"""Data-parallel training with PyTorch DDP under `torchrun` (issue 17): `strl-train --nproc N`.

One process per rank, gloo on the CPU and NCCL on GPUs. The global batch is the configured one:
each step's `batch_size` trajectories (the same epoch permutation on every rank, seeded per
epoch as on one process) are dealt out by rank (`shard`: trajectory j of the batch to rank
j mod N). The loss is the global token mean, sum over this rank's valid tokens divided by the
tokens of all ranks, times N because DDP averages the gradients over ranks, so a step moves the
parameters as one process stepping the whole batch would (to float rounding: tested against a
single process). Rank 0 alone validates, evaluates, writes checkpoints, metrics and logs; the
others wait at a barrier. Every rank resumes from the same last.pt.

Limits, stated: a family whose `data_parallel` names a reason (BatchNorm statistics per rank) is refused;
a model with dropout (the DT) trains correctly but not bit-like a single process (each rank
draws its own dropout masks).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from strl.errors import ConfigError
from strl.families import family_of

__all__ = ["Ranks", "from_env", "shard", "all_sum", "barrier", "wrap", "check_family", "check_rank_work", "close",
           "launch", "report_rank_error", "die_with_launcher", "IN_TORCHRUN"]

IN_TORCHRUN = "TORCHELASTIC_RUN_ID"  # set by torchrun in every rank's environment


@dataclass(frozen=True)
class Ranks:
    """This process's place: rank, world size, local rank (its GPU on a multi-GPU machine)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world > 1


def from_env(device: torch.device) -> Ranks:
    """The ranks torchrun set (WORLD_SIZE, RANK, LOCAL_RANK), the process group initialised; one
    process otherwise. gloo on the CPU, NCCL on CUDA."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Ranks()
    if not dist.is_available():
        raise ConfigError("this torch build has no torch.distributed")
    ranks = Ranks(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo", rank=ranks.rank, world_size=world)
    return ranks


def shard(batch: np.ndarray, ranks: Ranks) -> np.ndarray:
    """This rank's trajectories of one global batch (indices): j mod world == rank."""
    return batch[ranks.rank :: ranks.world] if ranks.enabled else batch


def all_sum(value: float, ranks: Ranks, device: torch.device) -> float:
    """A number summed over the ranks (itself on one process)."""
    if not ranks.enabled:
        return value
    t = torch.tensor([float(value)], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return float(t.item())


def barrier(ranks: Ranks) -> None:
    if ranks.enabled:
        dist.barrier()


def wrap(model: nn.Module, ranks: Ranks, device: torch.device) -> nn.Module:
    """The model under DistributedDataParallel (rank 0's parameters broadcast), or itself."""
    if not ranks.enabled:
        return model
    check_family(family_of(model.cfg))  # type: ignore[arg-type]
    from torch.nn.parallel import DistributedDataParallel

    return DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)


def check_family(fam: Any) -> None:
    """Refuse (one line) data parallelism for a family whose `data_parallel` names why it does not hold."""
    if fam.data_parallel is not None:
        raise ConfigError(f"data-parallel training of the {fam.label} is not supported ({fam.data_parallel}); "
                          "train it on one process")


def check_rank_work(n_train: int, batch_size: int, world: int) -> None:
    """Every rank gets at least one trajectory of every global batch (issue 29), or the run is
    refused: a rank without one would step on an empty batch. The batches of an epoch are full
    ones of `batch_size` and a last one of `n_train mod batch_size`."""
    if world <= 1:
        return
    if batch_size < world:
        raise ConfigError(f"--batch-size {batch_size} is smaller than --nproc {world}: some processes would get "
                          "no trajectory; use a batch of at least one trajectory per process")
    last = n_train % batch_size
    if 0 < last < world:
        raise ConfigError(f"the last batch of each epoch holds {last} of the {n_train} training trajectories, fewer "
                          f"than --nproc {world}: some processes would get none; choose a --batch-size whose "
                          f"remainder is 0 or at least {world}")


def close(ranks: Ranks) -> None:
    if ranks.enabled and dist.is_initialized():
        dist.destroy_process_group()


RANK_ERRORS = "STRL_RANK_ERRORS"  # where ranks other than 0 leave their one-line error (the launcher shows one)
LAUNCHER_PID = "STRL_LAUNCHER_PID"  # the launcher each rank must die with


def report_rank_error(line: str) -> None:
    """A rank's one-line error: rank 0 prints it; every rank also leaves it where the launcher looks
    (`RANK_ERRORS`), so that the launcher prints another rank's line only when rank 0 printed none
    (rank 0 may be stopped by the launcher after printing, its exit code then a signal's)."""
    rank = os.environ.get("RANK", "0")
    if rank == "0":
        print(line, file=sys.stderr)
    folder = os.environ.get(RANK_ERRORS)
    if folder and os.path.isdir(folder):
        with open(os.path.join(folder, f"rank-{rank}.txt"), "w", encoding="utf-8") as fh:
            fh.write(line + "\n")
    elif rank != "0":
        print(line, file=sys.stderr)


def die_with_launcher() -> None:
    """Make this rank end when its launcher does (issue 29: after `kill -9` of `strl-train --nproc 2`
    both ranks trained on and wrote the run folder): Linux's prctl(PR_SET_PDEATHSIG, SIGKILL), then
    a check that the launcher did not die before it was set. Elsewhere, nothing."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    pr_set_pdeathsig = 1
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(pr_set_pdeathsig, signal.SIGKILL, 0, 0, 0)
    launcher = os.environ.get(LAUNCHER_PID)
    if launcher and launcher.isdigit() and os.getppid() != int(launcher):  # it died before prctl took effect
        os._exit(1)


def launch(nproc: int, module: str, argv: Sequence[str], held: Sequence[os.PathLike[str] | str] = (),
           prog: str = "strl") -> int:
    """Run `python -m module argv` as nproc ranks on this machine, with torchrun's own launcher
    (`torch.distributed.run`, standalone rendezvous) in this process; return the exit code one
    process would give: 0, the failing rank's (2 for a refusal, printed once), or 130 on Ctrl-C
    (one line, no torchrun banner or traceback). `held`: folders this process holds locked for the
    ranks (`strl.locks`). Each rank dies with this process (`die_with_launcher`)."""
    import logging
    import tempfile

    from torch.distributed.elastic.multiprocessing.api import SignalException
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError
    from torch.distributed.run import parse_args, run

    from strl.locks import HELD_ENV

    if nproc < 1:
        raise ConfigError(f"--nproc must be >= 1, got {nproc}")
    quiet = [logging.getLogger(n) for n in list(logging.root.manager.loggerDict)  # each sets its own level
             if n.startswith(("torch.distributed.elastic", "torch.distributed.run", "torch.distributed.launcher"))]
    levels = [lg.level for lg in quiet]
    saved = {k: os.environ.get(k) for k in (RANK_ERRORS, LAUNCHER_PID, HELD_ENV)}
    with tempfile.TemporaryDirectory(prefix="strl-ranks-") as errors:
        os.environ[RANK_ERRORS], os.environ[LAUNCHER_PID] = errors, str(os.getpid())
        os.environ[HELD_ENV] = os.pathsep.join(
            [*filter(None, [saved[HELD_ENV]]), *(str(Path(h).resolve()) for h in held)])
        for lg in quiet:
            lg.setLevel(logging.CRITICAL)  # its warnings and the failure banner: the one line below says it
        try:
            run(parse_args(["--standalone", f"--nproc-per-node={nproc}", "-m", module, *argv]))
            return 0
        except (SignalException, KeyboardInterrupt):
            print(f"{prog}: interrupted", file=sys.stderr)
            return 130
        except ChildFailedError as exc:
            return _rank_failure(exc, errors, prog)
        finally:
            for lg, level in zip(quiet, levels):
                lg.setLevel(level)
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v


def _rank_failure(exc: Any, errors: str, prog: str) -> int:
    """The exit code of a failed launch (a rank's positive code, rank 0's first: 2 for a refusal),
    and its one line where rank 0 printed none: the first other rank's, else what stopped."""
    failures = dict(exc.failures)  # global rank -> ProcessFailure
    said = sorted(os.listdir(errors))
    if "rank-0.txt" not in said:
        if said:
            with open(os.path.join(errors, said[0]), encoding="utf-8") as fh:
                print(fh.read().strip(), file=sys.stderr)
        else:
            rank, f = min(failures.items())
            how = f"exit code {f.exitcode}" if f.exitcode > 0 else f"signal {-f.exitcode}"
            print(f"{prog}: error: data-parallel process {rank} stopped ({how})", file=sys.stderr)
    codes = [f.exitcode for _, f in sorted(failures.items()) if f.exitcode > 0]
    return int(codes[0]) if codes else 1
