"""Training (paper section 5): AdamW, cosine annealing per step, gradient clipping, masked CE.

`train(...)` is the importable entry point: it builds (or loads from the cache) the dataset,
trains for `epochs`, writes per-epoch train/val loss and accuracy as `metrics.csv` and
`metrics.json`, keeps `best.pt` by validation accuracy and a rolling `last.pt` with optimiser,
scheduler and position, so that a rerun in the same folder resumes where it stopped. At the end
the best checkpoint is evaluated on the test split and in closed loop (`test_metrics.json`).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

from strl.checkpoint import atomic_write, build_model, load_checkpoint, save_checkpoint
from strl.config import DataConfig, ModelConfig, TrainConfig
from strl.data import MazeDataset, load_or_build, to_batch
from strl.evaluate import _trim, evaluate_split, masked_loss_and_correct

__all__ = ["TrainResult", "train", "final_evaluation", "write_json"]


@dataclass(frozen=True)
class TrainResult:
    out_dir: Path
    best: Path
    last: Path
    history: list[dict]
    test: dict


def write_json(path: Path, obj: object) -> None:
    atomic_write(path, lambda fh: fh.write(json.dumps(obj, indent=2).encode()))


def _save_history(out_dir: Path, history: list[dict]) -> None:
    write_json(out_dir / "metrics.json", history)
    atomic_write(out_dir / "metrics.csv", lambda fh: fh.write(pd.DataFrame(history).to_csv(index=False).encode()))


def train(
    model_cfg: ModelConfig,
    data_cfg: DataConfig,
    train_cfg: TrainConfig,
    out_dir: Path,
    *,
    dataset: MazeDataset | None = None,
    cache_dir: Path | None = None,
    resume: bool = True,
    progress: bool = True,
    evaluate_at_end: bool = True,
) -> TrainResult:
    """Train one model in out_dir (resuming from out_dir/last.pt when it exists)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if dataset is None:
        dataset, _ = load_or_build(data_cfg, cache_dir, progress=progress)
    if model_cfg.state_dim != dataset.state_dim:
        raise ValueError(f"model state_dim {model_cfg.state_dim} does not match the data's {dataset.state_dim} (obs={data_cfg.obs})")
    norm = dataset.normalization()
    train_set, val_set = dataset.split("train"), dataset.split("val")
    info = dataset.info()

    torch.manual_seed(train_cfg.seed)
    model = build_model(model_cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)
    steps_per_epoch = math.ceil(len(train_set) / train_cfg.batch_size)
    total = steps_per_epoch * train_cfg.epochs
    if train_cfg.max_steps is not None:
        total = min(total, train_cfg.max_steps)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=total)
    step, history, best_acc = 0, [], -1.0
    last, best = out_dir / "last.pt", out_dir / "best.pt"
    resumed: dict | None = None
    if resume and last.exists():
        previous = load_checkpoint(last)
        resumed = previous.resume
        missing = {"optimizer", "scheduler", "step", "history", "best_val_accuracy", "torch_rng"} - set(resumed or {})
        if missing:
            raise ValueError(f"{last}: no usable resume state (missing {', '.join(sorted(missing))}); rerun with --no-resume")
        model.load_state_dict(previous.state_dict)
        opt.load_state_dict(resumed["optimizer"])
        sched.load_state_dict(resumed["scheduler"])
        torch.set_rng_state(resumed["torch_rng"])
        step, history, best_acc = resumed["step"], resumed["history"], resumed["best_val_accuracy"]

    def save_last(epoch_losses: list[float], epoch_correct: int, epoch_tokens: int) -> None:
        save_checkpoint(last, model, model_cfg, train_cfg, data_cfg, norm, {"history": history}, info, resume={
            "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "step": step, "history": history,
            "best_val_accuracy": best_acc, "epoch_losses": epoch_losses, "epoch_correct": epoch_correct, "epoch_tokens": epoch_tokens,
            "torch_rng": torch.get_rng_state(),
        })

    bar = tqdm(total=total, initial=step, desc=f"train {model_cfg.kind}", unit="batch", disable=None if progress else True)
    while step < total:
        epoch, k0 = divmod(step, steps_per_epoch)
        order = np.random.default_rng([train_cfg.seed, epoch]).permutation(len(train_set))
        losses = list(resumed["epoch_losses"]) if resumed else []
        correct = resumed["epoch_correct"] if resumed else 0
        tokens = resumed["epoch_tokens"] if resumed else 0
        resumed = None
        t0 = time.perf_counter()
        model.train()
        for k in range(k0, steps_per_epoch):
            b = _trim(to_batch(train_set.subset(order[k * train_cfg.batch_size : (k + 1) * train_cfg.batch_size]), norm, model_cfg.n_actions))
            logits = model(b["states"], b["prev_actions"], b["rtg"], b["timesteps"], b["mask"])
            loss, c = masked_loss_and_correct(logits, b["actions"], b["mask"])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), train_cfg.grad_clip)
            opt.step()
            sched.step()
            step += 1
            losses.append(float(loss.detach()))
            correct, tokens = correct + int(c), tokens + int(b["mask"].sum())
            bar.update(1)
            bar.set_postfix(epoch=epoch + 1, loss=f"{losses[-1]:.3f}")
            if step >= total:
                break
            if step % train_cfg.save_every == 0 and k + 1 < steps_per_epoch:
                save_last(losses, correct, tokens)  # a mid-epoch resume point
        val = evaluate_split(model, val_set, norm, model_cfg.n_actions, train_cfg.eval_batch_size)
        history.append({
            "epoch": epoch + 1, "step": step, "lr": sched.get_last_lr()[0],
            "train_loss": float(np.mean(losses)), "train_loss_std": float(np.std(losses)), "train_accuracy": correct / max(tokens, 1),
            "val_loss": val["loss"], "val_accuracy": val["accuracy"], "seconds": time.perf_counter() - t0,
        })
        if val["accuracy"] > best_acc:
            best_acc = val["accuracy"]
            save_checkpoint(best, model, model_cfg, train_cfg, data_cfg, norm, {"history": history, "best_epoch": epoch + 1}, info)
        _save_history(out_dir, history)
        save_last([], 0, 0)
    bar.close()
    test = final_evaluation(best, dataset) if evaluate_at_end else {}
    if test:
        write_json(out_dir / "test_metrics.json", test)
    return TrainResult(out_dir, best, last, history, test)


def final_evaluation(best: Path, dataset: MazeDataset) -> dict:
    """The dataset's own evaluation of the best checkpoint (grid mazes: test split and closed-loop
    rollouts; maze2d: validation split and MuJoCo closed loop); stored in the checkpoint too."""
    ckpt = load_checkpoint(best)
    model = ckpt.build_model()
    result = {**dataset.evaluate(model, ckpt), "best_epoch": ckpt.metrics.get("best_epoch")}
    save_checkpoint(best, model, ckpt.model_config, ckpt.train_config, ckpt.data_config, ckpt.normalization, {**ckpt.metrics, **result}, ckpt.dataset)
    return result
