"""The activity-regularisation study (issue 27, reports/sparsity.py): a grid row's TrainConfig overrides,
the section on a few two-step runs, the target's arithmetic and the Pareto points."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import pytest

from strl.errors import ConfigError
from strl.reports import grid, sparsity
from strl.reports.grid import GRID_MODELS, GridSpec, run_grid, run_one
from strl.reports.render import render
from strl.reports.results import load_results

STUDY = ("sd-walls-t1-l0", "sd-walls-t1-l8", "ann-sd-walls", "qnn-sd-walls-a1")


def _captured_train(monkeypatch: pytest.MonkeyPatch, spec: GridSpec, name: str, tmp_path: Path):
    seen = {}
    monkeypatch.setattr(grid, "train", lambda model, data, train_cfg, run_dir, **kw: seen.setdefault("cfg", train_cfg))
    run_one(spec, tmp_path, None, None, "cpu", "fp32", name, 0, dataset=SimpleNamespace(state_dim=6))
    return seen["cfg"]


def _captured_model(monkeypatch: pytest.MonkeyPatch, spec: GridSpec, name: str, tmp_path: Path):
    seen = {}
    monkeypatch.setattr(grid, "train", lambda model, data, train_cfg, run_dir, **kw: seen.setdefault("cfg", model))
    run_one(spec, tmp_path, None, None, "cpu", "fp32", name, 0, dataset=SimpleNamespace(state_dim=6))
    return seen["cfg"]


def test_a_row_s_train_overrides_reach_train_config(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """A row's "train" overrides reach its TrainConfig, over the grid's own; rows without any keep the
    preset's; only the study's rows carry one; an unknown field is refused in one line."""
    spec = GridSpec(preset="tiny", seeds=1, models=("sd-walls-t2-l8", "ann-sd-walls"), epochs=3, rollouts=7)
    cfg = _captured_train(monkeypatch, spec, "sd-walls-t2-l8", tmp_path)
    assert (cfg.spike_penalty, cfg.epochs, cfg.rollouts, cfg.seed) == (8.0, 3, 7, 0)
    twin = _captured_train(monkeypatch, spec, "ann-sd-walls", tmp_path)
    assert (twin.spike_penalty, twin.epochs) == (0.0, 3)
    assert {m for m, s in GRID_MODELS.items() if "train" in s} == {
        f"sd-walls-t{t}-l{lam}" for t in (1, 2, 4) for lam in (0, 2, 8, 32)} | {
        f"sd-walls-t{t}-l{lam}-learn" for t in (1, 2) for lam in (2, 8)} | {
        f"sd-walls-t2-l2-learn-{learn}" for learn in ("leak", "threshold")}
    assert GRID_MODELS["sd-walls-t1-l8-learn"] == {**GRID_MODELS["sd-walls-t1-l8"],
                                                   "model": {"t_steps": 1, "lif_learn": "both"}}
    learn = _captured_model(monkeypatch, spec, "sd-walls-t2-l2-learn", tmp_path)
    assert (learn.lif_learn, learn.t_steps, learn.variant) == ("both", 2, "spike-driven")
    assert GRID_MODELS["sd-walls-t4-l32"] == {"kind": "spike-driven", "attention": "causal", "obs": "xy+walls",
                                              "model": {"t_steps": 4}, "train": {"spike_penalty": 32.0}}
    assert [GRID_MODELS[f"qnn-sd-walls-a{k}"]["model"] for k in (1, 2)] == [
        {"act_bits": 1, "weight_bits": 8}, {"act_bits": 2, "weight_bits": 8}]
    monkeypatch.setitem(GRID_MODELS, "bad-row", {**GRID_MODELS["sd-walls-t1-l2"], "train": {"spike_rate": 1.0}})
    with pytest.raises(ConfigError, match="bad-row: unknown TrainConfig override"):
        GridSpec(preset="tiny", models=("bad-row",))


@pytest.fixture(scope="module")
def study_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two-step runs of two study points at T_s 1 (penalty 0 and 8) and their twins, real energy reports."""
    out = tmp_path_factory.mktemp("sparsity")
    spec = GridSpec(preset="tiny", seeds=1, models=STUDY, epochs=1, max_steps=2, mazes=40, t_max=30, rollouts=2,
                    rollout_t_max=20, energy_trajectories=3)
    run_grid(spec, out, cache_dir=out / "cache", progress=False)
    return out


def test_the_penalty_trains_and_grid_json_records_it(study_dir: Path) -> None:
    hist = {m: json.loads((study_dir / m / "seed0" / "metrics.json").read_text()) for m in STUDY[:2]}
    assert hist["sd-walls-t1-l0"][-1]["train_spike_penalty"] == 0.0
    assert hist["sd-walls-t1-l8"][-1]["train_spike_penalty"] > 0.0
    g = json.loads((study_dir / "grid.json").read_text())
    assert g["models"]["sd-walls-t1-l8"]["train"] == {"spike_penalty": 8.0}


def test_the_section_prices_each_point_against_its_strongest_fair_twin(study_dir: Path, tmp_path: Path) -> None:
    """Rendered: the section, its two Pareto figures and study.json (the same numbers as study_numbers);
    each point's twin the cheaper of the float and the equal-bit QNN twin, the ratio its repriced J over
    the twin's, `met` exactly the target's arithmetic, and the break-even at 0.5x on the same line."""
    import shutil

    from strl.energy.dataflow import MEMORIES
    from strl.energy.pricing import Pricing
    from strl.reports.breakeven_study import twin_priced
    from strl.reports.repricing import repriced

    root = tmp_path / "study"
    shutil.copytree(study_dir, root, ignore=shutil.ignore_patterns("*.pt", "cache"))
    text = render(root).read_text()
    assert "## Activity regularisation" in text and "Target (a spiking policy at" in text
    for q in sparsity.TARGET["profiles"]:
        png = root / "figures" / f"sparsity-pareto-{q}.png"
        assert f"(figures/{png.name})" in text and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    results = load_results(root)
    numbers = sparsity.study_numbers(results)
    assert json.loads((root / "study.json").read_text()) == json.loads(json.dumps(numbers))
    pts = {p["model"]: p for p in numbers["points"]}
    assert list(pts) == ["sd-walls-t1-l0", "sd-walls-t1-l8"]
    assert [(p["t_steps"], p["spike_penalty"]) for p in pts.values()] == [(1, 0.0), (1, 8.0)]
    for name, p in pts.items():
        rep = results.runs[name][0].energy
        assert p["firing_rate"] == rep["totals"]["firing_rate"]
        assert p["success"] == results.runs[name][0].closed_loop["success_rate"]
        for memory in MEMORIES:
            pricing = Pricing("per-token", memory, "zero-skip")
            twins = {t: twin_priced(results, t, pricing) for t in ("ann-sd-walls", "qnn-sd-walls-a1")}
            entry = p["memory"][memory]
            for q, e in entry["profiles"].items():
                t = min(twins, key=lambda t: twins[t][q])
                assert (e["twin"], e["twin_joules"]) == (t, twins[t][q])
                j = repriced(rep, pricing)["energy"][q]["joules_per_decision"]
                assert e["ratio"] == pytest.approx(j / twins[t][q], rel=1e-12)
                assert {c: v["ratio"] for c, v in e["candidates"].items()} == pytest.approx(
                    {c: j / twins[c][q] for c in twins}, rel=1e-12)
                gap = 100 * (p["success"] - results.runs[t][0].closed_loop["success_rate"])
                assert e["success_gap_points"] == pytest.approx(gap, abs=1e-8)
                assert e["met"] == (e["ratio"] <= 0.5 and e["success_gap_points"] >= -3.0)
                # one seed: r - r*(1x) and r*(1x) - r*(0.5x) are r (F + V - E) / V and r E / (2 V)
                r, r1, r05 = p["firing_rate"], e["breakeven"]["firing_rate"], e["breakeven_at_target"]["firing_rate"]
                if r1 is not None and r05 is not None:
                    assert (r - r1) / (r1 - r05) == pytest.approx(2 * (e["ratio"] - 1), rel=1e-6, abs=1e-9)
                assert (r05 is None) == (e["breakeven_at_target"]["spike_free_over_target"] >= 1)
            assert entry["met"] == all(entry["profiles"][q]["met"] for q in sparsity.TARGET["profiles"])
    v = numbers["verdict"]
    assert v["met_by_memory"] == {m: [n for n, p in pts.items() if p["memory"][m]["met"]] for m in MEMORIES}
    for q, b in v["best"].items():
        assert b["ratio"] == min(p["memory"]["monolithic"]["profiles"][q]["ratio"] for p in pts.values())
    table = sparsity.points_table(numbers)
    assert list(table["model"]) == list(pts) and "loihi: / twin (monolithic, banked-32k, banked-8k, resident)" in table
    assert {t["model"] for t in numbers["twins"]} == {"ann-sd-walls", "qnn-sd-walls-a1"}


def test_the_target_is_met_exactly_when_ratio_and_success_gap_satisfy_it() -> None:
    meets, gap = sparsity.meets, sparsity._gap
    assert meets(0.5, -3.0) and meets(0.1, 10.0) and meets(0.5, gap(0.47, 0.50))  # 3 points exactly, in floats
    assert not meets(0.5 + 1e-12, 0.0) and not meets(0.4, -3.01) and not meets(0.4, gap(0.46, 0.50))
    assert gap(0.47, 0.50) == -3.0


def _pt(model: str, ratios: dict[str, dict[str, float]], gap: float, success: float = 0.6) -> dict:
    """A synthetic point: per memory, per target profile, the ratio (the success gap the same everywhere)."""
    memory = {}
    for m, by in ratios.items():
        profiles = {q: {"twin": "tw", "ratio": r, "twin_success": success - gap / 100, "success_gap_points": gap,
                        "met": sparsity.meets(r, gap),
                        "breakeven_at_target": {"firing_rate": 0.01, "t_steps": 1.5, "spike_free_over_target": 0.5}}
                    for q, r in by.items()}
        memory[m] = {"met": all(sparsity.meets(r, gap) for r in by.values()) and len(by) == 2, "profiles": profiles}
    return {"model": model, "t_steps": 4, "spike_penalty": 8.0, "firing_rate": 0.1, "success": success,
            "memory": memory}


def test_the_verdict_names_what_is_missed_and_by_how_much() -> None:
    both = {"cmos45-int8": 0.45, "loihi": 0.5}
    met = _pt("a", {"monolithic": {"cmos45-int8": 0.9, "loihi": 1.2}, "resident": both}, -2.0)
    v = sparsity.verdict([met])
    assert v["met_anywhere"] and not v["met_headline"] and v["met_by_memory"]["resident"] == ["a"]
    assert "met (resident: a)" in sparsity._met_words(v)
    near = _pt("b", {"monolithic": {"cmos45-int8": 0.6, "loihi": 0.45}}, -1.0)
    far_success = _pt("c", {"monolithic": {"cmos45-int8": 0.3, "loihi": 0.3}}, -4.0)
    v = sparsity.verdict([near, far_success])
    assert not v["met_anywhere"] and v["closest"]["model"] == "b"  # c is cheaper but misses the success margin
    assert v["best"]["cmos45-int8"]["model"] == "c"
    int8 = v["closest"]["profiles"]["cmos45-int8"]
    assert not int8["energy_met"] and int8["over_target"] == pytest.approx(1.2) and int8["success_met"]
    words = sparsity._met_words(v)
    assert "missed: 1.20x the 0.5x target" in words and "fire at 0.010" in words and "T_s 1.50" in words
    v = sparsity.verdict([far_success])
    assert "missed by 1.0 points" in sparsity._met_words(v)


def test_a_cheaper_twin_that_fails_the_task_is_named_with_the_ratio_to_the_better_one() -> None:
    pt = _pt("sd-walls-t1-l8", {"monolithic": {"cmos45-int8": 3.0, "loihi": 2.0}}, 26.0, success=0.26)
    pt["t_steps"] = 1
    for q, r in (("cmos45-int8", 0.25), ("loihi", 0.22)):
        e = pt["memory"]["monolithic"]["profiles"][q]
        e["twin"] = "qnn-a1"
        e["candidates"] = {"qnn-a1": {"ratio": e["ratio"], "success": 0.0}, "ann": {"ratio": r, "success": 0.67}}
    (line,) = sparsity.weaker_twin_lines([pt])
    assert line.startswith("- At T_s 1 the cheaper twin qnn-a1 closes the loop in 0.0% of episodes")
    assert "sd-walls-t1-l8 cmos45-int8 0.25x (success -41.0 points)" in line and "loihi 0.22x" in line
    for e in pt["memory"]["monolithic"]["profiles"].values():
        e["candidates"]["ann"]["success"] = 0.03  # within the margin: no line
    assert sparsity.weaker_twin_lines([pt]) == []


def test_pareto_points_keep_what_nothing_dominates() -> None:
    def pt(name: str, j: float, s: float) -> dict:
        return {"model": name, "t_steps": 2, "spike_penalty": 2.0, "firing_rate": 0.1, "success": s,
                "joules": {"loihi": j}, "memory": {}}

    pts = [pt("cheap", 1.0, 0.5), pt("good", 2.0, 0.7), pt("dominated", 3.0, 0.6), pt("tie", 2.0, 0.7)]
    twins = [{"model": "twin", "joules": {"loihi": 0.5}, "success": 0.4},
             {"model": "dear-twin", "joules": {"loihi": 4.0}, "success": 0.7}]
    got = {p["name"]: p for p in sparsity.pareto_points(pts, twins, "loihi")}
    assert {n for n, p in got.items() if p["front"]} == {"cheap", "good", "tie", "twin"}
    assert got["twin"]["twin"] and not got["cheap"]["twin"] and got["cheap"]["breakeven_firing_rate"] is None
    assert sparsity.pareto_points(pts, twins, "cmos45-int8") == []


def test_a_learnable_point_is_compared_with_the_fixed_one_at_its_t_s_and_penalty() -> None:
    """learn_lines: each point whose LIFs learn leak and threshold beside the fixed point of the same
    (T_s, penalty), its firing rate, success and ratios after the fixed one's; none without a partner."""
    fixed = _pt("sd-walls-t4-l8", {"monolithic": {"cmos45-int8": 1.2, "loihi": 1.5}}, -1.0, success=0.6)
    learn = _pt("sd-walls-t4-l8-learn", {"monolithic": {"cmos45-int8": 0.9, "loihi": 1.1}}, -2.0, success=0.55)
    learn.update(lif_learn="both", firing_rate=0.08)
    for p in (fixed, learn):
        p["seeds"] = 1
    (line,) = sparsity.learn_lines([fixed, learn])
    assert line.startswith("- Learnable leak and threshold at T_s 4, penalty 8 (sd-walls-t4-l8 -> sd-walls-t4-l8-learn")
    assert "firing rate 0.100 -> 0.080" in line and "success 60.0% -> 55.0%" in line
    assert "cmos45-int8 1.20x -> 0.90x; loihi 1.50x -> 1.10x" in line
    learn["spike_penalty"] = 2.0
    assert sparsity.learn_lines([fixed, learn]) == []
