"""Training (paper section 5): AdamW, cosine annealing per step, gradient clipping, masked CE.

`train(...)` is the importable entry point: it builds (or loads from the cache) the dataset,
trains for `epochs`, writes per-epoch train/val loss and accuracy as `metrics.csv` and
`metrics.json` (a spiking model's rows also hold its training firing rate and activity penalty,
`strl.activity`), keeps `best.pt` by validation accuracy and a rolling `last.pt` with optimiser,
scheduler and position (`ResumeState`), so that a rerun in the same folder resumes where it
stopped, bit for bit. At the end the best checkpoint is evaluated by the dataset's evaluator
(`strl.evaluate`; grid mazes: test split and closed loop) into `test_metrics.json`.

`device` and `precision` (`strl.device`) say where and how the run computes, not what it is:
they are arguments of `train`, never part of `TrainConfig`, so no checkpoint records a machine.
The model is built (and initialised) on the CPU, then moved; every batch is moved to it; the
forward pass and the loss run under the precision's autocast ("bf16": mixed precision), the
optimiser and the weights stay fp32, and the per-epoch validation runs under the same autocast.
The final evaluation of `best.pt` runs in fp32 on the device, as `strl-eval best.pt` does.
Checkpoints are saved with CPU tensors, and a run may resume on another device than the one
that wrote its `last.pt` (the optimiser state follows its parameters' device).
"""

from __future__ import annotations

import logging
import math
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from strl.activity import SpikeCollector, check_spike_penalty, lif_modules, penalty_term
from strl.checkpoint import CheckpointError, build_model, load_checkpoint, save_checkpoint
from strl.config import DataConfig, ModelConfig, TrainConfig, to_dict
from strl.data import load_or_build
from strl.device import autocast, model_device, move_batch, resolve_device, resolve_precision
from strl.distributed import Ranks, all_sum, barrier, check_rank_work, from_env, shard, wrap
from strl.errors import ConfigError
from strl.evaluate import evaluate, evaluate_split, masked_loss_and_correct
from strl.files import remove_stale_temps, write_json, write_text
from strl.lif import set_lif_kernel
from strl.locks import folder_lock
from strl.model import set_step_kernel
from strl.progress import bar, is_terminal, phase_lines
from strl.sources import Dataset
from strl.trajectories import iter_batches, model_inputs, to_batch, trim_batch

__all__ = ["TrainResult", "ResumeState", "train", "final_evaluation"]

_log = logging.getLogger(__name__)  # one line per epoch and phase while a command shows progress (strl.progress)


@dataclass(frozen=True)
class TrainResult:
    out_dir: Path
    best: Path
    last: Path
    history: list[dict]
    test: dict


@dataclass
class ResumeState:
    """Where training stands: the position, the history so far, and the running sums of the
    current epoch (empty at an epoch boundary). Stored in `last.pt` with optimiser, scheduler
    and torch RNG state."""

    step: int = 0
    history: list[dict] = field(default_factory=list)
    best_val_accuracy: float = -1.0
    epoch_losses: list[float] = field(default_factory=list)
    epoch_correct: int = 0
    epoch_tokens: int = 0
    # a spiking model's firing over the epoch's valid tokens (strl.activity), and its penalty terms
    epoch_spikes: float = 0.0
    epoch_updates: float = 0.0
    epoch_penalties: list[float] = field(default_factory=list)

    def end_epoch(self) -> None:
        self.epoch_losses, self.epoch_correct, self.epoch_tokens = [], 0, 0
        self.epoch_spikes, self.epoch_updates, self.epoch_penalties = 0.0, 0.0, []

    @classmethod
    def load(cls, last: Path, model: nn.Module, opt: torch.optim.Optimizer, sched: Any,
             previous: Any | None = None) -> "ResumeState":
        """Restore model, optimiser, scheduler and RNG from last.pt (or its loaded `previous`);
        refuse one without resume state. The model must already be on its device (the optimiser
        state is cast to its parameters')."""
        previous = previous if previous is not None else load_checkpoint(last)
        blob = previous.resume or {}
        missing = {"optimizer", "scheduler", "step", "history", "best_val_accuracy", "torch_rng"} - set(blob)
        if missing:
            raise CheckpointError(f"{last}: no usable resume state (missing {', '.join(sorted(missing))}); "
                                  "rerun with --no-resume")
        model.load_state_dict(previous.state_dict)
        opt.load_state_dict(blob["optimizer"])
        sched.load_state_dict(blob["scheduler"])
        torch.set_rng_state(blob["torch_rng"])
        device = model_device(model)
        if "cuda_rng" in blob and device.type == "cuda":  # dropout on the GPU draws from its own generator
            torch.cuda.set_rng_state(blob["cuda_rng"], device)
        return cls(blob["step"], blob["history"], blob["best_val_accuracy"], list(blob.get("epoch_losses", [])),
                   blob.get("epoch_correct", 0), blob.get("epoch_tokens", 0), blob.get("epoch_spikes", 0.0),
                   blob.get("epoch_updates", 0.0), list(blob.get("epoch_penalties", [])))

    def to_blob(self, opt: torch.optim.Optimizer, sched: Any, device: torch.device | None = None) -> dict[str, Any]:
        """The resume state to store (save_checkpoint moves its tensors to the CPU); on a CUDA
        device also that device's RNG state."""
        blob = {**asdict(self), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                "torch_rng": torch.get_rng_state()}
        if device is not None and device.type == "cuda":
            blob["cuda_rng"] = torch.cuda.get_rng_state(device)
        return blob


# Settings that change only the final evaluation or how fast the same numbers come (strl.lif: the
# compiled kernel gives the eager one's results): a resumed run may change them.
RESUMABLE_CHANGES = frozenset({"train.rollouts", "train.rollout_t_max", "train.lif_kernel", "train.step_kernel",
                               "train.eval_batch_size"})


def settings_difference(previous: Any, model_cfg: ModelConfig, data_cfg: DataConfig,
                        train_cfg: TrainConfig) -> list[str]:
    """What differs between the run a checkpoint records and the one asked for, as
    'data.n_mazes 200 -> 300'; empty when the run may be resumed."""
    pairs = {"model": (previous.model_config, model_cfg), "data": (previous.data_config, data_cfg),
             "train": (previous.train_config, train_cfg)}
    out = []
    for room, (old, new) in pairs.items():
        a, b = to_dict(old), to_dict(new)
        for key in sorted(set(a) | set(b)):
            if a.get(key) != b.get(key) and f"{room}.{key}" not in RESUMABLE_CHANGES:
                out.append(f"{room}.{key} {a.get(key)!r} -> {b.get(key)!r}")
    return out


def _resumable(out_dir: Path, model_cfg: ModelConfig, data_cfg: DataConfig, train_cfg: TrainConfig) -> Any | None:
    """The run folder's last.pt when it holds this run, None when there is nothing to resume.
    Refused (one line): a best.pt with no last.pt beside it (not a run of ours to resume, and
    training would overwrite it), and a last.pt made with other settings (resuming it would
    train the old run on the new settings and append duplicate epochs to its history)."""
    last, best = out_dir / "last.pt", out_dir / "best.pt"
    if not last.exists():
        if best.exists():
            raise ConfigError(f"{out_dir}: holds a best.pt but no last.pt to resume from; use another --out, "
                              "or --no-resume to replace it")
        return None
    previous = load_checkpoint(last)
    diff = settings_difference(previous, model_cfg, data_cfg, train_cfg)
    if diff:
        raise ConfigError(f"{out_dir}: its run was made with other settings ({'; '.join(diff)}); use another --out, "
                          "or --no-resume to start over")
    return previous


def _save_history(out_dir: Path, history: list[dict]) -> None:
    write_json(out_dir / "metrics.json", history)
    write_text(out_dir / "metrics.csv", pd.DataFrame(history).to_csv(index=False))


@dataclass(frozen=True)
class _Activity:
    """The firing of one step (strl.activity): spikes and neuron updates over the valid tokens of
    all ranks, and the penalty term added to the loss (0.0 when off)."""

    spikes: float
    updates: float
    penalty: float


def _step(model: nn.Module, batch: dict[str, torch.Tensor], opt: torch.optim.Optimizer, sched: Any, clip: float,
          precision: str = "fp32", ranks: Ranks | None = None, lifs: list[nn.Module] | None = None,
          train_cfg: TrainConfig | None = None) -> tuple[float, int, int, _Activity | None]:
    """One optimiser step (forward and loss under the precision's autocast, backward and the
    update outside it); returns the cross-entropy, the number of correct tokens and of tokens, over
    all ranks, and the LIFs' firing (None without `lifs`). Data-parallel (strl.distributed): this
    rank's token sum over the global token count, times the world size that DDP's gradient
    averaging divides by (the activity penalty likewise: `_penalty`). With train_cfg.spike_penalty
    > 0 the loss gains the activity term (`strl.activity`), counted in the graph; at 0 the spikes
    are counted without autograd and the loss is the cross-entropy alone."""
    ranks = ranks or Ranks()
    mask = batch["mask"]
    lam = train_cfg.spike_penalty if train_cfg is not None else 0.0
    collector = SpikeCollector(lifs, mask, grad=lam > 0) if lifs else None
    with autocast(mask.device, precision):
        if collector is None:
            logits = model(*model_inputs(batch))
        else:
            with collector:
                logits = model(*model_inputs(batch))
        if ranks.enabled:
            tokens = int(all_sum(float(mask.sum()), ranks, mask.device))
            loss_sum = F.cross_entropy(logits[mask].float(), batch["actions"][mask], reduction="sum")
            loss = loss_sum * (ranks.world / max(tokens, 1))
            correct = (logits.argmax(-1) == batch["actions"])[mask].sum()
        else:
            loss, correct = masked_loss_and_correct(logits, batch["actions"], mask)
            tokens = int(mask.sum())
    penalty = None
    if collector is not None and lam > 0:
        penalty = _penalty(collector, lam, train_cfg.spike_target, ranks)
        objective = loss + penalty
    else:
        objective = loss
    opt.zero_grad(set_to_none=True)
    objective.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
    opt.step()
    sched.step()
    activity = None
    if collector is not None:
        spikes, updates = (float(x.detach()) for x in collector.totals())
        if ranks.enabled:
            spikes, updates = all_sum(spikes, ranks, mask.device), all_sum(updates, ranks, mask.device)
        value = 0.0 if penalty is None else float(penalty.detach())
        if penalty is not None and ranks.enabled:  # the term of the global rate, as on one process
            value = float(penalty_term(torch.tensor(spikes / max(updates, 1.0)), lam, train_cfg.spike_target))
        activity = _Activity(spikes, updates, value)
    if ranks.enabled:
        return (all_sum(float(loss_sum.detach()), ranks, mask.device) / max(tokens, 1),
                int(all_sum(float(correct), ranks, mask.device)), tokens, activity)
    return float(loss.detach()), int(correct), tokens, activity


def _penalty(collector: SpikeCollector, lam: float, target: float | None, ranks: Ranks) -> torch.Tensor:
    """The activity term of this forward pass (fp32, outside autocast). Data-parallel: this rank's
    spikes over the global neuron updates, times the world size (as the cross-entropy), so that
    DDP's gradient average is the global rate's; the target's hinge is decided on the global rate."""
    if not ranks.enabled:
        return penalty_term(collector.rate(), lam, target)
    spikes, updates = collector.totals()
    total = all_sum(float(updates), ranks, updates.device)
    share = spikes * (ranks.world / max(total, 1.0))
    if target is None:
        return lam * share
    over = all_sum(float(spikes.detach()), ranks, updates.device) / max(total, 1.0) > target
    return lam * share if over else lam * share * 0.0


def _rank_batches(train_set: Any, norm: Any, n_actions: int, batch_size: int, order: np.ndarray, ranks: Ranks):
    """This rank's share of each global batch (strl.distributed.shard); a rank left without a
    trajectory (a last batch smaller than the world) gets one with every token masked out."""
    for start in range(0, len(order), batch_size):
        idx = shard(order[start : start + batch_size], ranks)
        batch = to_batch(train_set.subset(idx if len(idx) else order[start : start + 1]), norm, n_actions)
        if not len(idx):
            batch["mask"] = torch.zeros_like(batch["mask"])
        yield trim_batch(batch)


@dataclass(frozen=True)
class _Run:
    """What a training run fixes before its first step: its settings, data, model (`net` is the
    model, or its DDP wrapper over the ranks), optimiser, schedule length and where it computes."""

    model_cfg: ModelConfig
    data_cfg: DataConfig
    train_cfg: TrainConfig
    out_dir: Path
    train_set: Any
    val_set: Any
    norm: Any
    info: Any
    model: nn.Module
    net: nn.Module
    opt: torch.optim.Optimizer
    sched: Any
    dev: torch.device
    precision: str
    ranks: Ranks
    steps_per_epoch: int
    total: int

    @property
    def last(self) -> Path:
        return self.out_dir / "last.pt"

    @property
    def best(self) -> Path:
        return self.out_dir / "best.pt"


def train(
    model_cfg: ModelConfig,
    data_cfg: DataConfig,
    train_cfg: TrainConfig,
    out_dir: Path,
    *,
    dataset: Dataset | None = None,
    cache_dir: Path | None = None,
    resume: bool = True,
    progress: bool = True,
    evaluate_at_end: bool = True,
    device: str | torch.device = "cpu",
    precision: str = "fp32",
) -> TrainResult:
    """Train one model in out_dir (resuming from out_dir/last.pt when it exists), on `device`
    ("cpu", "cuda", "auto") in `precision` ("fp32", "bf16" autocast, or "auto": bf16 where the
    device computes it natively, else fp32; `strl.device.resolve_precision`)."""
    dev = resolve_device(device)
    precision = resolve_precision(precision, dev)  # "auto": bf16 where the device computes it natively
    dev, ranks = _process_device(dev)
    _check_activity(model_cfg, train_cfg)
    out_dir = Path(out_dir)
    # this call owns the run folder (issue 29): a second run into it is refused in one line (strl.locks);
    # strl-train, which holds it already, enters it again; the other ranks of a data-parallel run follow rank 0
    with folder_lock(out_dir, "run folder") if ranks.main else nullcontext():
        dataset = _checked_dataset(dataset, model_cfg, data_cfg, cache_dir, progress)
        norm = dataset.normalization()
        train_set, val_set = dataset.split("train"), dataset.split("val")
        check_rank_work(len(train_set), train_cfg.batch_size, ranks.world)  # no rank steps on an empty batch
        info = dataset.info()

        torch.manual_seed(train_cfg.seed)
        # initialised on the CPU, then moved
        model = set_lif_kernel(build_model(model_cfg), train_cfg.lif_kernel).to(dev)
        opt = torch.optim.AdamW(model.parameters(), lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)
        steps_per_epoch, total = _schedule_length(train_cfg, len(train_set))
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=total)
        state = _start_state(out_dir, model, opt, sched, model_cfg, data_cfg, train_cfg, resume, ranks)
        net = wrap(model, ranks, dev)  # the model itself on one process; DDP over the ranks otherwise
        net = set_step_kernel(net, train_cfg.step_kernel)  # "fused": the step compiled whole (model stays eager)
        run = _Run(model_cfg, data_cfg, train_cfg, out_dir, train_set, val_set, norm, info, model, net, opt, sched, dev,
                   precision, ranks, steps_per_epoch, total)
        with phase_lines(progress and ranks.main):  # stderr not a terminal: a line per epoch and per phase
            _train_epochs(run, state, progress)
            test = _final_evaluation(run, dataset) if evaluate_at_end and ranks.main else {}
        barrier(ranks)
        if test:
            write_json(out_dir / "test_metrics.json", test)
        return TrainResult(out_dir, run.best, run.last, state.history, test)


def _check_activity(model_cfg: ModelConfig, train_cfg: TrainConfig) -> None:
    """A spike penalty on a model family without spiking neurons is refused (one line)."""
    if train_cfg.spike_penalty:
        from strl.families import family_of

        fam = family_of(model_cfg)
        check_spike_penalty(fam.spiking, fam.label, train_cfg.spike_penalty)


def _process_device(dev: torch.device) -> tuple[torch.device, Ranks]:
    """This process's ranks (strl.distributed) and device: under data parallelism on CUDA, the
    GPU of its local rank."""
    ranks = from_env(dev)
    if ranks.enabled and dev.type == "cuda":  # one GPU per process
        dev = torch.device("cuda", ranks.local_rank)
        torch.cuda.set_device(dev)
    return dev, ranks


def _checked_dataset(dataset: Dataset | None, model_cfg: ModelConfig, data_cfg: DataConfig, cache_dir: Path | None,
                     progress: bool) -> Dataset:
    """The given dataset, or data_cfg's built (or loaded from the cache); refused when its state
    size is not the model's."""
    if dataset is None:
        dataset, _ = load_or_build(data_cfg, cache_dir, progress=progress)
    if model_cfg.state_dim != dataset.state_dim:
        raise ConfigError(f"model state_dim {model_cfg.state_dim} does not match the data's {dataset.state_dim} "
                          f"(obs={data_cfg.obs})")
    return dataset


def _schedule_length(train_cfg: TrainConfig, n_train: int) -> tuple[int, int]:
    """(steps per epoch, total steps): every epoch's batches, cut at max_steps when it is set."""
    steps_per_epoch = math.ceil(n_train / train_cfg.batch_size)
    total = steps_per_epoch * train_cfg.epochs
    if train_cfg.max_steps is not None:
        total = min(total, train_cfg.max_steps)
    return steps_per_epoch, total


def _start_state(out_dir: Path, model: nn.Module, opt: torch.optim.Optimizer, sched: Any, model_cfg: ModelConfig,
                 data_cfg: DataConfig, train_cfg: TrainConfig, resume: bool, ranks: Ranks) -> ResumeState:
    """Where the run starts: the folder's last.pt restored into model, optimiser and scheduler
    when it holds this run (and `resume`), else step 0."""
    if ranks.main:  # a kill mid-save leaves a temp file beside its target; this run is the folder's one writer
        for name in ("last.pt", "best.pt", "metrics.json", "metrics.csv"):
            remove_stale_temps(out_dir / name)
    previous = _resumable(out_dir, model_cfg, data_cfg, train_cfg) if resume else None
    return ResumeState.load(out_dir / "last.pt", model, opt, sched, previous) if previous is not None else ResumeState()


def _train_epochs(run: _Run, state: ResumeState, progress: bool) -> None:
    """Train from state.step to run.total; after each epoch, validate and save (rank 0), and save
    last.pt."""
    from strl.families import family_of

    steps = bar(total=run.total, initial=state.step, desc=f"train {family_of(run.model_cfg).name}", unit="batch",
                enabled=progress and run.ranks.main)
    while state.step < run.total:
        epoch, k0 = divmod(state.step, run.steps_per_epoch)
        t0 = time.perf_counter()
        _train_steps(run, state, steps, epoch, k0)
        if run.ranks.main:  # validation, the best checkpoint and the history: rank 0 alone
            steps.set_postfix(epoch=epoch + 1, phase="validation", refresh=is_terminal())  # a log: the epoch's line
            _close_epoch(run, state, epoch, t0)
            _log.info(_epoch_line(state.history[-1], math.ceil(run.total / run.steps_per_epoch)))
        state.end_epoch()
        _save_last(run, state)
        barrier(run.ranks)
    steps.close()


def _epoch_line(row: dict[str, Any], epochs: int) -> str:
    """An epoch's row of the history as one line of the log."""
    rate = f", firing rate {row['train_spike_rate']:.4f}" if "train_spike_rate" in row else ""
    return (f"epoch {row['epoch']}/{epochs} (step {row['step']}): train loss {row['train_loss']:.4f}, accuracy "
            f"{row['train_accuracy']:.4f}{rate}; validation loss {row['val_loss']:.4f}, accuracy "
            f"{row['val_accuracy']:.4f}; {row['seconds']:.1f} s")


def _final_evaluation(run: _Run, dataset: Dataset) -> dict:
    """final_evaluation of the run's best.pt, between a line that says it starts and one with its result."""
    t0 = time.perf_counter()
    _log.info(f"final evaluation of {run.best} ({dataset.name}: the held-out split, then the closed loop)")
    result = final_evaluation(run.best, dataset, run.dev)
    found = ", ".join(f"{k} {v:.4f}" for k, v in _headline(result).items())
    _log.info(f"final evaluation done in {time.perf_counter() - t0:.1f} s" + (f": {found}" if found else ""))
    return result


def _headline(result: dict) -> dict[str, float]:
    """The evaluation's accuracy and closed-loop success, where it has them (the log line's numbers)."""
    found = {"test accuracy": (result.get("test") or {}).get("accuracy"),
             "closed-loop success": (result.get("closed_loop") or {}).get("success_rate")}
    return {k: float(v) for k, v in found.items() if isinstance(v, (int, float))}


def _train_steps(run: _Run, state: ResumeState, steps: tqdm, epoch: int, k0: int) -> None:
    """The epoch's optimiser steps from its batch k0 on (a resumed epoch skips the batches done),
    until the epoch ends or the run reaches run.total; a resume point every save_every steps."""
    tc = run.train_cfg
    order = np.random.default_rng([tc.seed, epoch]).permutation(len(run.train_set))
    run.model.train()
    rest = order[k0 * tc.batch_size :]
    n_actions = run.model_cfg.n_actions
    batches = (_rank_batches(run.train_set, run.norm, n_actions, tc.batch_size, rest, run.ranks) if run.ranks.enabled
               else iter_batches(run.train_set, run.norm, n_actions, tc.batch_size, order=rest))
    lifs = lif_modules(run.model)  # none in an ANN twin or the DT: no firing to count
    for k, batch in enumerate(batches, start=k0):
        batch = move_batch(batch, run.dev)
        loss, correct, tokens, activity = _step(run.net, batch, run.opt, run.sched, tc.grad_clip, run.precision,
                                                run.ranks, lifs, tc)
        state.step += 1
        state.epoch_losses.append(loss)
        state.epoch_correct += correct
        state.epoch_tokens += tokens
        if activity is not None:
            state.epoch_spikes += activity.spikes
            state.epoch_updates += activity.updates
            state.epoch_penalties.append(activity.penalty)
        steps.update(1)
        steps.set_postfix(epoch=epoch + 1, loss=f"{loss:.3f}", refresh=False)  # drawn at the bar's own pace
        if state.step >= run.total:
            break
        if state.step % tc.save_every == 0 and k + 1 < run.steps_per_epoch:
            _save_last(run, state)  # a mid-epoch resume point


def _close_epoch(run: _Run, state: ResumeState, epoch: int, t0: float) -> None:
    """Validate (under the run's autocast), keep best.pt when validation accuracy improved, and
    write the history."""
    with autocast(run.dev, run.precision):
        _end_epoch(state, run.model, run.val_set, run.norm, run.model_cfg, run.train_cfg, epoch, run.sched, t0)
    if state.history[-1]["val_accuracy"] > state.best_val_accuracy:
        state.best_val_accuracy = state.history[-1]["val_accuracy"]
        save_checkpoint(run.best, run.model, run.model_cfg, run.train_cfg, run.data_cfg, run.norm,
                        {"history": state.history, "best_epoch": epoch + 1}, run.info)
    _save_history(run.out_dir, state.history)


def _save_last(run: _Run, state: ResumeState) -> None:
    """Write last.pt with the resume state (rank 0 alone)."""
    if run.ranks.main:
        save_checkpoint(run.last, run.model, run.model_cfg, run.train_cfg, run.data_cfg, run.norm,
                        {"history": state.history}, run.info, resume=state.to_blob(run.opt, run.sched, run.dev))


def _end_epoch(state: ResumeState, model: nn.Module, val_set: Any, norm: Any, model_cfg: ModelConfig,
               train_cfg: TrainConfig,
               epoch: int, sched: Any, t0: float) -> None:
    """Validate and append the epoch's row to the history. `train_loss` is the cross-entropy; a
    spiking model's row adds `train_spike_rate` (total spikes over total neuron updates of its LIFs
    on the epoch's valid training tokens) and `train_spike_penalty` (the mean penalty term, which
    the objective adds to the cross-entropy; 0.0 when off)."""
    val = evaluate_split(model, val_set, norm, model_cfg.n_actions, train_cfg.eval_batch_size)
    losses = state.epoch_losses
    row = {
        "epoch": epoch + 1, "step": state.step, "lr": sched.get_last_lr()[0],
        "train_loss": float(np.mean(losses)), "train_loss_std": float(np.std(losses)),
        "train_accuracy": state.epoch_correct / max(state.epoch_tokens, 1),
    }
    if state.epoch_penalties:  # counted on this epoch's steps: a spiking model
        row["train_spike_rate"] = state.epoch_spikes / max(state.epoch_updates, 1.0)
        row["train_spike_penalty"] = float(np.mean(state.epoch_penalties))
    state.history.append({**row, "val_loss": val["loss"], "val_accuracy": val["accuracy"],
                          "seconds": time.perf_counter() - t0})


def final_evaluation(best: Path, dataset: Dataset, device: str | torch.device = "cpu") -> dict:
    """The dataset's own evaluation of the best checkpoint (`strl.evaluate.evaluate`, fp32 on
    `device`); stored in the checkpoint too."""
    ckpt = load_checkpoint(best)
    model = ckpt.build_model(resolve_device(device))
    result = {**evaluate(dataset, model, ckpt), "best_epoch": ckpt.metrics.get("best_epoch")}
    save_checkpoint(best, model, ckpt.model_config, ckpt.train_config, ckpt.data_config, ckpt.normalization,
                    {**ckpt.metrics, **result}, ckpt.dataset)
    return result
