"""Regenerate reports/results/maze2d.json: D4RL maze2d-umaze-v1 rebuilt with the D4RL recipe, tiny
STRL trained on it and driven in MuJoCo, beside D4RL's own controller and the paper's Table 3.

    .venv/bin/python benchmarks/maze2d_runs.py [--work runs/maze2d] [-o reports/results/maze2d.json]
        [--steps 1000000] [--seed 0] [--epochs 2] [--long-epochs 6] [--rollouts 100]
        [--expert-episodes 100] [--speed-steps 100000] [--max-steps N] [--fresh]

What it runs, in order (the commands are docs/maze2d.md's; the JSON records each as it ran it):
  1. `strl-data maze2d --steps 1000000 --seed 0 -o WORK/maze2d-umaze-gen.hdf5 --format json`:
     the file, its summary (episodes, lengths, action histogram, ties) and the generator's time.
  2. In-process generator speed on `--speed-steps` steps, and D4RL's waypoint controller in
     closed loop over `--expert-episodes` evaluation episodes, continuous and with its actions
     discretised to unit forces (library calls: there is no command for these).
  3. `OMP_NUM_THREADS=1 strl-train --preset tiny --data maze2d:FILE ... --format json` for four
     runs: (x, y) and (x, y, goal) causal, (x, y) bidirectional, `--epochs` each, and (x, y)
     causal for `--long-epochs`; each ends with the validation split and `--rollouts` MuJoCo
     episodes of 300 steps (strl-train's own final evaluation of its best checkpoint).
  4. Blind baselines on the validation tokens (repeat the previous action; the majority action).
  5. The JSON, written atomically, in the schema of the committed file (plus `wall_seconds`).
A finished step is not run again (its output under WORK is reused) unless `--fresh`.

Cost at the committed settings, measured 2026-12-16 on the shared 2-core machine (load average
about 1 at the end; `wall_seconds` in reports/results/maze2d.json): 1,457 s (24 min) in all --
the 1M-step file 28 s, the four runs 279, 283, 270 and 589 s (one torch thread each), each
run's final evaluation (the validation split and 100 MuJoCo episodes) included; the rest under
10 s. An earlier run on a busier machine took 1,646 s.
A smoke run to a temporary folder:
    .venv/bin/python benchmarks/maze2d_runs.py --work /tmp/m2d --out /tmp/m2d/maze2d.json \\
        --steps 20000 --epochs 1 --long-epochs 0 --max-steps 20 --rollouts 4 --expert-episodes 4 --speed-steps 2000
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))  # _results

from _results import machine, write_json  # noqa: E402

# Paper Table 3 (seed/000_628dcb6e1a6694d0.txt, tab:d4rl_epoch_metrics) and its text (99.55% / 99.59%).
PAPER_TABLE3 = {
    "source": "seed/000_628dcb6e1a6694d0.txt, tab:d4rl_epoch_metrics (STRL, d=256, L=6, T=4, 20 epochs)",
    "columns": ["train_loss", "train_accuracy", "val_loss", "val_accuracy"],
    "epochs": {"1": [0.1406, 0.9532, 0.0758, 0.9716], "5": [0.0432, 0.9832, 0.0328, 0.9883],
               "10": [0.0246, 0.9907, 0.0214, 0.992]},
    "final_text": {"train_accuracy": 0.9955, "val_accuracy": 0.9959},
}
TASK = ("maze2d-umaze-v1, regenerated with strl's maze2d generator (D4RL recipe, MuJoCo); the real D4RL "
        "file was not available")


def _command(name: str) -> str:
    """An installed command of this project: beside this interpreter first, else on PATH."""
    here = Path(sys.executable).parent / name
    found = str(here) if here.exists() else shutil.which(name)
    if not found:
        raise SystemExit(f"error: {name} is not installed (pip install -e '.[maze2d]')")
    return found


def _rel(path: Path) -> Path:
    """`path` relative to the repository when it lies inside it (commands run there)."""
    return path.relative_to(ROOT) if path.is_relative_to(ROOT) else path


def _run(argv: list[str], log: Path) -> float:
    """Run one command (stderr, i.e. progress, to `log`); its wall seconds. Exit on failure."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    print("+", _display(argv), flush=True)
    t0 = time.perf_counter()
    with log.open("w") as err:
        proc = subprocess.run(argv, cwd=ROOT, env=env, stderr=err, stdout=subprocess.DEVNULL)
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"error: {Path(argv[0]).name} exited {proc.returncode}; see {log}")
    return seconds


def _display(argv: list[str]) -> str:
    """A command as docs/maze2d.md writes it: the installed name, not its full path."""
    return " ".join([Path(argv[0]).name, *argv[1:]])


def _done(marker: Path, argv: list[str], fresh: bool) -> dict | None:
    """The saved record of a finished step run with the same command, else None."""
    if fresh or not marker.is_file():
        return None
    rec = json.loads(marker.read_text())
    return rec if rec.get("command") == _display(argv) else None


def generate_file(args: argparse.Namespace, work: Path) -> tuple[Path, dict]:
    path = work / "maze2d-umaze-gen.hdf5"
    summary = work / "generate.json"
    argv = [_command("strl-data"), "maze2d", "--steps", str(args.steps), "--seed",
            str(args.seed), "-o", str(_rel(path)),
            "--format", "json"]
    rec = _done(work / "generate.done.json", argv, args.fresh) if path.is_file() and summary.is_file() else None
    if rec is None:
        path.unlink(missing_ok=True)
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        print("+", _display(argv), flush=True)
        t0 = time.perf_counter()
        with summary.open("w") as out, (work / "generate.log").open("w") as err:
            proc = subprocess.run(argv, cwd=ROOT, env=env, stdout=out, stderr=err)
        seconds = time.perf_counter() - t0
        if proc.returncode != 0:
            raise SystemExit(f"error: strl-data maze2d exited {proc.returncode}; see {work / 'generate.log'}")
        rec = {"command": _display(argv), "wall_seconds": round(seconds, 2)}
        write_json(work / "generate.done.json", rec)
    return path, {**json.loads(summary.read_text()), **rec}


def generator_speed(steps: int, seed: int) -> dict:
    from strl.maze2d.generator import generate

    t0 = time.perf_counter()
    generate(steps, seed=seed)
    seconds = time.perf_counter() - t0
    return {"steps": steps, "seconds": round(seconds, 2), "steps_per_second": round(steps / seconds, 1),
            "load_average_1m": round(os.getloadavg()[0], 2),
            "call": f"generate({steps}, seed={seed}) from the maze2d generator module, one Python process, timed"}


def expert_reference(episodes: int, seed: int) -> dict:
    from strl.maze2d.env import expert_closed_loop
    from strl.maze2d.reader import REF_MAX_SCORE, REF_MIN_SCORE

    return {"ref_min_score": REF_MIN_SCORE, "ref_max_score": REF_MAX_SCORE,
            "expert_continuous": expert_closed_loop(episodes=episodes, seed=seed).to_dict(),
            "expert_discretised_unit_force": expert_closed_loop(episodes=episodes, seed=seed, discrete=True).to_dict()}


def blind_baselines_val(path: Path) -> dict:
    from strl.baselines import blind_baselines
    from strl.maze2d.reader import Maze2dConfig, build_maze2d

    ds = build_maze2d(Maze2dConfig(path=str(path)))
    b = blind_baselines(ds.split("train"), ds.split("val"))
    return {"repeat_previous_action (majority at t=0)": b["repeat"], "majority_action": b["majority"]}


def train_run(name: str, extra: list[str], args: argparse.Namespace, data: Path, work: Path) -> dict:
    import torch

    out = work / name
    out.mkdir(parents=True, exist_ok=True)
    argv = [_command("strl-train"), "--preset", "tiny", "--data", f"maze2d:{data}", *extra,
            "--rollouts", str(args.rollouts),
            *(["--max-steps", str(args.max_steps)] if args.max_steps else []),
            "--out", str(_rel(out)), "--no-resume", "--format", "json", "-o", str(_rel(out / "train.json"))]
    rec = _done(out / "done.json", argv, args.fresh)
    if rec is None:
        # a rerun's -o (strl-train refuses an existing one without --force)
        (out / "train.json").unlink(missing_ok=True)
        seconds = _run(argv, out / "train.log")
        rec = {"command": _display(argv), "wall_seconds": round(seconds, 2)}
        write_json(out / "done.json", rec)
    result = json.loads((out / "train.json").read_text())
    ckpt = torch.load(out / "best.pt", map_location="cpu", weights_only=True)
    return {
        "model_config": ckpt["model_config"], "train_config": ckpt["train_config"], "dataset": ckpt["dataset"],
        "history": result["history"], "val": result["test"], "closed_loop": result["closed_loop"],
        "best_epoch": result["best_epoch"], "wall_seconds": rec["wall_seconds"],
        "_command": "OMP_NUM_THREADS=1 " + rec["command"],
    }


def findings(runs: dict, base: dict, ref: dict, short: str | None, long: str | None, epochs: int,
             long_epochs: int) -> dict:
    out = {}
    if short in runs and long in runs:
        a, b = runs[short], runs[long]
        sa, sb = a["closed_loop"]["success_rate"], b["closed_loop"]["success_rate"]
        out["open_vs_closed_loop"] = (
            f"val accuracy {'rises' if b['val']['accuracy'] >= a['val']['accuracy'] else 'falls'} "
            f"{100 * a['val']['accuracy']:.1f}% -> {100 * b['val']['accuracy']:.1f}% ({epochs} -> {long_epochs} "
            f"epochs) while closed-loop success {'falls' if sb < sa else 'rises' if sb > sa else 'stays'} "
            f"{100 * sa:.0f}% -> {100 * sb:.0f}%")
    rep = base["repeat_previous_action (majority at t=0)"]
    gains = [100 * (r["val"]["accuracy"] - rep) for r in runs.values()]
    if gains:
        beats = f"beats it by {min(gains):.1f}-{max(gains):.1f} points" if min(gains) > 0 else \
            f"is {min(gains):+.1f} to {max(gains):+.1f} points from it"
        out["blind_baseline"] = (f"repeating the previous action gets {100 * rep:.1f}% of validation "
                                 f"tokens; tiny STRL {beats}")
    e = ref["expert_continuous"]
    out["expert_scale"] = (f"D4RL's waypoint controller scores {e['normalized_score']:.1f} (return "
                           f"{e['mean_return']:.1f}) in this environment, "
                           f"{'above' if e['mean_return'] > ref['ref_max_score'] else 'below'} D4RL's REF_MAX "
                           f"{ref['ref_max_score']} return")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", type=Path, default=Path("runs/maze2d"),
                   help="folder for the file, runs and logs (relative: to the repository)")
    p.add_argument("-o", "--out", type=Path, default=Path("reports/results/maze2d.json"))
    p.add_argument("--steps", type=int, default=1_000_000, help="env steps of the regenerated file (D4RL: 1e6)")
    p.add_argument("--seed", type=int, default=0, help="generator seed")
    p.add_argument("--epochs", type=int, default=2, help="epochs of the three short runs")
    p.add_argument("--long-epochs", type=int, default=6, help="epochs of the long (x, y) run (0: skip it)")
    p.add_argument("--rollouts", type=int, default=100, help="MuJoCo episodes per trained model")
    p.add_argument("--expert-episodes", type=int, default=100)
    p.add_argument("--speed-steps", type=int, default=100_000, help="in-process generator timing (0: skip)")
    p.add_argument("--max-steps", type=int, default=None, help="cap the optimiser steps of every run (smoke tests)")
    p.add_argument("--fresh", action="store_true", help="run every step again, even if WORK holds its output")
    args = p.parse_args(argv)
    work = args.work if args.work.is_absolute() else ROOT / args.work
    work.mkdir(parents=True, exist_ok=True)
    out_path = args.out if args.out.is_absolute() else ROOT / args.out
    started = time.perf_counter()
    wall: dict[str, float] = {}

    data, summary = generate_file(args, work)
    wall["generate"] = summary["wall_seconds"]
    dataset = {k: summary[k] for k in ("steps", "episodes", "mean_episode_length",
                                       "max_episode_length", "one_step_episodes",
                                       "reached_goal_fraction", "action_ties_fraction", "actions_within_t_max",
                                       "train_episodes", "val_episodes")}
    speed = {"1M_steps_cli" if args.steps == 1_000_000 else f"{args.steps}_steps_cli":
             {"seconds": summary["generate_seconds"], "steps_per_second": summary["steps_per_second"]}}
    if args.speed_steps:
        t0 = time.perf_counter()
        speed[f"{args.speed_steps // 1000}k_steps_in_process" if args.speed_steps >= 1000
              else f"{args.speed_steps}_steps_in_process"] = \
            generator_speed(args.speed_steps, args.seed)
        wall["generator_speed"] = round(time.perf_counter() - t0, 2)
    speed["note"] = "one Python process; speed varies 3-4x with the other jobs on the shared 2-core machine"

    t0 = time.perf_counter()
    ref = expert_reference(args.expert_episodes, 0)
    wall["expert_reference"] = round(time.perf_counter() - t0, 2)

    short = {"tiny-xy": ["--maze2d-obs", "xy", "--epochs", str(args.epochs)],
             "tiny-xy-goal": ["--maze2d-obs", "xy+goal", "--epochs", str(args.epochs)],
             "tiny-xy-bidirectional": ["--attention", "bidirectional", "--epochs", str(args.epochs)]}
    long_name = f"tiny-xy-{args.long_epochs}ep" if args.long_epochs else None
    specs = {**short, **({long_name: ["--epochs", str(args.long_epochs)]} if long_name else {})}
    here = Path(__file__).resolve()
    commands = {"all": " ".join(["python", str(_rel(here)), *sys.argv[1:]]), "generate": summary["command"]}
    runs = {}
    for name, extra in specs.items():
        runs[name] = train_run(name, extra, args, _rel(data), work)
        commands[f"train {name}"] = runs[name].pop("_command")
        wall[f"train {name}"] = runs[name].pop("wall_seconds")

    t0 = time.perf_counter()
    base = blind_baselines_val(data)
    wall["blind_baselines"] = round(time.perf_counter() - t0, 2)
    wall["this_invocation"] = round(time.perf_counter() - started, 2)
    # reused steps count their recorded time
    wall["total"] = round(sum(v for k, v in wall.items() if k != "this_invocation"), 2)
    commands["speed_and_expert"] = "library calls inside benchmarks/maze2d_runs.py (generator_speed, expert_reference)"
    facts = machine(packages=("torch", "numpy", "mujoco", "h5py"))
    result = {
        "schema_version": 1,
        "task": TASK,
        "machine": {"cpu_cores": facts["cpu_count"], "shared_with_other_jobs": True,
                    "torch": facts["packages"]["torch"],
                    "python": facts["python"],
                    "note": "timings on the shared 2-core CPU; one torch thread per training (OMP_NUM_THREADS=1); "
                            f"load average at the end {facts['load_average_1m_5m_15m']}",
                    "details": facts},
        "commands": commands,
        "dataset": dataset,
        "generator_speed": speed,
        "d4rl_reference": ref,
        "paper_table3": PAPER_TABLE3,
        "runs": runs,
        "blind_baselines_val": base,
        "findings": findings(runs, base, ref, "tiny-xy", long_name, args.epochs, args.long_epochs),
        "wall_seconds": wall,
    }
    print(f"wrote {write_json(out_path, result)} (steps {wall['total']:.0f} s, this invocation "
          f"{wall['this_invocation']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
