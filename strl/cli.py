"""Commands `strl-data`, `strl-train` and `strl-eval` (thin: parse, call the library, print)."""

from __future__ import annotations

import argparse
import os
import sys
import time
from contextlib import nullcontext
from dataclasses import replace
from pathlib import Path
from typing import Any, Sequence

from strl.cliutil import (
    COUNT,
    SEED,
    add_batch_size,
    add_cache_dir,
    add_device,
    add_split,
    check_nproc,
    check_output,
    check_writable,
    emit,
    finite_float,
    int_at_least,
    make_parser,
    render_table,
    run_main,
    to_json,
)

__all__ = ["data_main", "train_main", "eval_main", "summary_row"]


def _add_data_options(p) -> None:
    p.add_argument("--preset", default="tiny", help="tiny | small | cpu | paper")
    p.add_argument("--mazes", type=int_at_least(3), default=None, help="number of mazes (default: the preset's)")
    p.add_argument("--data-seed", type=SEED, default=None, help="seed of the maze generator")
    p.add_argument("--t-max", type=COUNT, default=None, help="episode truncation T_max (paper: 100)")
    p.add_argument("--obs", choices=["xy", "xy+walls"], default=None, help="observation: (x, y), or plus 4 wall bits")
    add_cache_dir(p)


def _data_config(args):
    from strl.config import get_preset

    cfg = get_preset(args.preset).data
    over = {k: v for k, v in {"n_mazes": args.mazes, "seed": args.data_seed, "t_max": args.t_max,
                              "obs": args.obs}.items() if v is not None}
    return replace(cfg, **over)


def data_main(argv: Sequence[str] | None = None) -> int:
    from strl.sources import data_command, data_commands

    argv = list(sys.argv[1:] if argv is None else argv)
    command = data_command(argv[0]) if argv else None
    if command is not None:  # `strl-data NAME ...`: a data source's own subcommand (strl.sources)
        return command.main(argv[1:])
    p = make_parser("strl-data", " ".join(["Generate (or find in the cache) the 21x21 maze dataset.",
                                           *(f"`strl-data {c.name} --help`: {c.help}." for c in data_commands())]))
    _add_data_options(p)
    args = p.parse_args(argv)

    def body() -> int:
        from strl.data import load_or_build

        check_output(args.output, args.force)
        cfg = _data_config(args)
        t0 = time.perf_counter()
        ds, path = load_or_build(cfg, args.cache_dir, progress=True)
        out = {
            "path": str(path), "mazes": cfg.n_mazes, "seconds": round(time.perf_counter() - t0, 2),
            **{f"{k}_trajectories": int(len(v)) for k, v in ds.splits.items()},
            "duplicates_removed": ds.duplicates_removed,
            "reached_goal_within_t_max": float((ds.trajectories.path_length <= cfg.t_max).mean()),
        }
        rows = [{"field": k, "value": v} for k, v in out.items()]
        emit(to_json(out) if args.format == "json" else render_table("maze dataset", rows), args.output)
        return 0

    return run_main("strl-data", body)


def train_main(argv: Sequence[str] | None = None) -> int:
    from strl.sources import add_source_options, data_spec_help

    p = make_parser("strl-train", "Train STRL or the Decision Transformer on the maze benchmark.")
    _add_data_options(p)
    p.add_argument("--model", choices=["strl", "dt", "ann"], default="strl",
                   help="strl, the Decision Transformer, or ann: the architecture's ANN twin (each LIF a ReLU, one "
                        "pass; the energy baseline)")
    p.add_argument("--attention", choices=["causal", "bidirectional"], default="causal", help="attention mask")
    p.add_argument("--no-prev-action", action="store_true",
                   help="STRL variant: tokens without the previous action a_{t-1} (not the paper's model)")
    p.add_argument("--attention-scale", choices=["fixed", "learnable"], default=None,
                   help="STRL variant: a learnable gain per head on Q K^T / sqrt(d_h) (learnable; not the paper's "
                        "model; default: the preset's)")
    p.add_argument("--epochs", type=COUNT, default=None, help="passes over the training split (default: the preset's)")
    p.add_argument("--max-steps", type=COUNT, default=None, help="stop after this many optimiser steps")
    add_batch_size(p, None, "trajectories per optimiser step (default: the preset's)")
    p.add_argument("--lr", type=finite_float(above=0.0), default=None,
                   help="AdamW's peak learning rate, annealed by a cosine per step (default: the preset's)")
    p.add_argument("--seed", type=SEED, default=None, help="training seed")
    p.add_argument("--rollouts", type=int_at_least(0), default=None, help="closed-loop episodes on test mazes")
    p.add_argument("--rollout-t-max", type=COUNT, default=None, help="closed-loop horizon")
    p.add_argument("--variant", default="paper",
                   help="the architecture: paper (STRL as the paper builds it), or another model family's "
                        "(strl.families: docs/model.md); an unknown one is refused, naming them")
    p.add_argument("--act-bits", type=_act_bits, default=None, metavar="K|equal",
                   help="the QNN twin (--model ann only): quantisation-aware training with every Linear's input on "
                        "K-bit levels (K >= 1), or equal: ceil(log2(T_s + 1)) bits of the preset's spiking model "
                        "(3 at T_s = 4; strl.quant.equal_bits); default: float")
    p.add_argument("--weight-bits", type=int_at_least(2), default=None, metavar="W",
                   help="the QNN twin's weights on W-bit symmetric levels per output channel (default: 8 with "
                        "--act-bits, else float)")
    p.add_argument("--lif-kernel", choices=["eager", "compiled"], default=None,
                   help="LIF kernel while training: compiled (TorchInductor) gives the same result "
                        "faster (default: eager)")
    p.add_argument("--step-kernel", choices=["eager", "fused"], default="eager",
                   help="the training step: fused compiles it whole, attention through scaled_dot_product_attention "
                        "(TorchInductor; equal to fp32 rounding, faster once compiled; default: eager)")
    p.add_argument("--spike-penalty", type=finite_float(at_least=0.0), default=None, metavar="LAMBDA",
                   help="activity regularisation (strl/activity.py): add LAMBDA x the LIFs' mean firing rate over "
                        "valid tokens to the loss (spiking models only; default 0: off)")
    p.add_argument("--spike-target", type=finite_float(at_least=0.0), default=None, metavar="RATE",
                   help="with --spike-penalty: penalise only firing above RATE, LAMBDA x relu(rate - RATE)")
    p.add_argument("--lif-learn", choices=["none", "leak", "threshold", "both"], default=None,
                   help="spiking variant (strl/lif.py; not the paper's model): learn each LIF layer's leak (PLIF: "
                        "alpha = sigmoid(w)), threshold, or both, from the preset's alpha and theta (default: none)")
    p.add_argument("--out", type=Path, default=Path("runs/train"), help="run folder (resumes from its last.pt)")
    p.add_argument("--no-resume", action="store_true", help="start over even if OUT/last.pt exists")
    p.add_argument("--data", default="maze", help=data_spec_help())
    add_source_options(p)  # each data source's own options (strl.sources)
    p.add_argument("--nproc", type=COUNT, default=1,
                   help="data-parallel processes on this machine (torchrun; gloo on the CPU, NCCL on GPUs: "
                        "strl/distributed.py); the global batch stays --batch-size")
    add_device(p, precision=True)
    args = p.parse_args(argv)

    def body() -> int:
        from strl import distributed
        from strl.activity import check_spike_penalty
        from strl.device import resolve_device
        from strl.families import resolve, run_config
        from strl.locks import folder_lock
        from strl.sources import load_training_data, parse_data_spec, source_options, train_defaults
        from strl.train import train

        check_output(args.output, args.force)
        check_writable(args.out, folder=True)  # the run folder too, before any work
        check_nproc(args.nproc, args.device)  # bounded by the machine, before anything forks
        fam = resolve(args.model, args.variant)  # before the data, as the device: a bad pair is reported at once
        if args.nproc > 1:
            distributed.check_family(fam)  # the README's refusal (the spike-driven STRL), before any rank starts
        check_spike_penalty(fam.spiking, fam.label, args.spike_penalty or 0.0)  # before the data too
        bits = _quant_bits(args)
        if args.lif_learn is not None:
            bits["lif_learn"] = args.lif_learn
        if bits:  # the config refuses bits on a spiking model (lif_learn on a model without LIFs): before the data
            run_config(args.preset, kind=fam.name, model=bits)
        device = resolve_device(args.device)  # before the data: a missing GPU is reported at once
        data_cfg = _data_config(args)
        in_rank = distributed.IN_TORCHRUN in os.environ
        owner = not in_rank or int(os.environ.get("RANK", "0")) == 0  # one process owns the run folder
        with folder_lock(args.out, "run folder") if owner else nullcontext():  # a second run here: one line
            dataset = load_training_data(args.data, data_cfg, args.cache_dir, progress=True, **source_options(args))
            policy = train_defaults(parse_data_spec(args.data)[0], args.preset)
            run = run_config(args.preset, kind=fam.name, attention=args.attention, data=data_cfg,
                             state_dim=dataset.state_dim,
                             train_defaults=policy, epochs=args.epochs, max_steps=args.max_steps,
                             batch_size=args.batch_size, lr=args.lr, seed=args.seed, rollouts=args.rollouts,
                             rollout_t_max=args.rollout_t_max, lif_kernel=args.lif_kernel,
                             spike_penalty=args.spike_penalty, spike_target=args.spike_target)
            if args.nproc > 1 and not in_rank:  # the data is cached: relaunch under torchrun, holding the folder
                distributed.check_rank_work(len(dataset.split("train")), run.train.batch_size, args.nproc)
                return distributed.launch(args.nproc, "strl.cli",
                                          ["train", *_without_nproc(sys.argv[1:] if argv is None else argv)],
                                          held=[args.out], prog="strl-train")
            missing = _no_compiler(device) if run.train.lif_kernel == "compiled" else None
            if missing:  # the eager kernel gives the same numbers: train on, saying so (issue 29)
                if owner:
                    print(f"strl-train: {missing}; training with the eager LIF kernel (the same results, slower)",
                          file=sys.stderr)
                run = replace(run, train=replace(run.train, lif_kernel="eager"))
            over = {"prev_action_input": False, **bits} if args.no_prev_action else dict(bits)
            if args.attention_scale is not None:
                over["attention_scale"] = args.attention_scale
            model_cfg, train_cfg = replace(run.model, **over), replace(run.train, step_kernel=args.step_kernel)
            if args.step_kernel == "fused" and _no_compiler(device):  # the eager step: the same to fp32 rounding
                if owner:
                    print("strl-train: --step-kernel fused needs a C++ compiler (TorchInductor) and none was found; "
                          "training with the eager step", file=sys.stderr)
                train_cfg = replace(train_cfg, step_kernel="eager")
            result = train(model_cfg, data_cfg, train_cfg, args.out, dataset=dataset, cache_dir=args.cache_dir,
                           resume=not args.no_resume,
                           device=device, precision=args.precision)
        distributed.close(distributed.from_env(device))
        if int(os.environ.get("RANK", "0")) != 0:  # the other ranks of a data-parallel run print nothing
            return 0
        print(f"strl-train: best checkpoint {result.best}", file=sys.stderr)
        if args.format == "json":
            emit(to_json({"best": str(result.best), "history": result.history, **result.test}), args.output)
        else:
            tables = _summary(dataset.name, fam.name, result.test)  # the family (ann, spike-driven, ...), not the kind
            emit(render_table(f"{fam.label} training", result.history) + tables, args.output)
        return 0

    return run_main("strl-train", body)


def _no_compiler(device: Any) -> str | None:
    """Why `--lif-kernel compiled` cannot run here (None when it can): TorchInductor compiles the
    CPU kernel with a C++ compiler ($CXX, else g++ or clang++), and without one dies mid-training in
    a Dynamo traceback."""
    if getattr(device, "type", str(device)) != "cpu":
        return None
    try:
        from torch._inductor.cpp_builder import get_cpp_compiler
    except ImportError:  # another torch layout: let TorchInductor say it
        return None
    try:
        get_cpp_compiler()
    except Exception:  # torch._inductor.exc.InvalidCxxCompiler
        return "--lif-kernel compiled needs a C++ compiler (TorchInductor; set $CXX or install g++) and none was found"
    return None


def _act_bits(text: str) -> int | str:
    """An argparse type for --act-bits: "equal", or an integer >= 1."""
    if text == "equal":
        return text
    try:
        return int_at_least(1)(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1 or equal, got {text!r}") from None


def _quant_bits(args) -> dict[str, int]:
    """The QNN twin's ModelConfig fields from --act-bits / --weight-bits ({}: a float model).
    "equal" is the preset's spiking T_s in bits (strl.quant.equal_bits)."""
    from strl.config import get_preset
    from strl.quant import equal_bits

    act, weight = args.act_bits, args.weight_bits
    if act is None and weight is None:
        return {}
    if act == "equal":
        act = equal_bits(get_preset(args.preset).model.t_steps)
    return {"act_bits": act, "weight_bits": 8 if weight is None and act is not None else weight}


def _without_nproc(argv: Sequence[str]) -> list[str]:
    """The command line without its --nproc (a torchrun rank trains; it does not relaunch)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--nproc":
            skip = True
        elif not a.startswith("--nproc="):
            out.append(a)
    return out


def summary_row(name: str, metrics: dict, dataset: str = "maze21") -> dict[str, Any]:
    """The first summary row of a model's metrics on the named data source (default: the grid mazes)."""
    from strl.sources import summary_tables

    return summary_tables(dataset, name, metrics)[0][1]


def _summary(dataset: str, name: str, metrics: dict, first_title: str | None = None) -> str:
    """The data source's summary tables of metrics (`first_title` renames the first), rendered."""
    from strl.sources import summary_tables

    tables = summary_tables(dataset, name, metrics)
    titles = [first_title or t if i == 0 else t for i, (t, _) in enumerate(tables)]
    return "".join(render_table(title, [row]) for title, (_, row) in zip(titles, tables))


def eval_main(argv: Sequence[str] | None = None) -> int:
    p = make_parser("strl-eval", "Evaluate a checkpoint: test-split accuracy, confusion, path fidelity, closed loop.")
    p.add_argument("checkpoint", type=Path, help="checkpoint file (best.pt of a strl-train run)")
    add_split(p, "the split to evaluate (closed loop: on its mazes)")
    p.add_argument("--rollouts", type=int_at_least(0), default=None,
                   help="closed-loop episodes (default: the checkpoint's)")
    p.add_argument("--rollout-t-max", type=COUNT, default=None,
                   help="closed-loop horizon on grid mazes (default: the checkpoint's)")
    p.add_argument("--target-return", type=finite_float(), default=None,
                   help="conditioning return (default: median G_1 of train)")
    p.add_argument("--rollout", choices=("incremental", "full", "check"), default="incremental",
                   help="closed-loop decoding: a causal model decides from cached keys and values while the history "
                        "fits max_len (incremental, the default), or recomputes its window every step (full), or "
                        "does both and reports how their logits compare (check); bidirectional models always recompute")
    add_cache_dir(p)
    add_device(p, precision=True)
    args = p.parse_args(argv)

    def body() -> int:
        from strl.checkpoint import load_checkpoint
        from strl.device import autocast, resolve_device
        from strl.evaluate import evaluate
        from strl.progress import phase_lines
        from strl.sources import dataset_for

        device = resolve_device(args.device)
        check_output(args.output, args.force, args.checkpoint)
        ckpt = load_checkpoint(args.checkpoint)
        over = {k: v for k, v in {"rollouts": args.rollouts, "rollout_t_max": args.rollout_t_max}.items()
                if v is not None}
        ckpt = replace(ckpt, train_config=replace(ckpt.train_config, **over))
        dataset = dataset_for(ckpt, args.cache_dir)
        split = args.split or dataset.held_out
        with phase_lines(), autocast(device, args.precision):  # a line per phase: the split, the closed loop
            metrics = evaluate(dataset, ckpt.build_model(device), ckpt, args.target_return, split, args.rollout)
        result = {"checkpoint": str(args.checkpoint), "kind": ckpt.kind, "attention": ckpt.model_config.attention,
                  "dataset": dataset.name, "split": split, **metrics}
        if args.format == "json":
            emit(to_json(result), args.output)
        else:
            name = f"{ckpt.kind} ({ckpt.model_config.attention})"
            emit(_summary(dataset.name, name, result, f"{split} split and closed loop"), args.output)
        return 0

    return run_main("strl-eval", body)


if __name__ == "__main__":  # `python -m strl.cli train ...`: how `strl-train --nproc N` runs each torchrun rank
    from strl.distributed import IN_TORCHRUN

    _MAINS = {"train": train_main, "eval": eval_main, "data": data_main}
    if len(sys.argv) < 2 or sys.argv[1] not in _MAINS:
        print(f"usage: python -m strl.cli {{{','.join(_MAINS)}}} ...", file=sys.stderr)
        raise SystemExit(2)
    if IN_TORCHRUN in os.environ:  # a rank of `strl-train --nproc N`: it ends when its launcher does
        from strl.distributed import die_with_launcher

        die_with_launcher()
    raise SystemExit(_MAINS[sys.argv[1]](sys.argv[2:]))
