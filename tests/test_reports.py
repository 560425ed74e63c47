"""The grid runner and the renderer (issue 6)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from strl.reports import tables
from strl.reports.grid import GridSpec, run_grid
from strl.reports.render import render
from strl.reports.results import load_results

PROFILES = ("cmos45-fp32", "loihi")


def _fake_energy(ckpt: Path, out: Path, n: int, cache_dir: Path | None) -> None:
    """A stand-in energy report with the fields the renderer reads, in strl-energy's JSON layout
    (the real command is tested in test_energy_*; test_render_with_a_real_energy_report runs it)."""
    assert ckpt.is_file()
    e = {p: {"joules_per_decision": 1e-9 * (k + 1)} for k, p in enumerate(PROFILES)}
    ann = {p: {"joules_per_decision": 4e-9 * (k + 1)} for k, p in enumerate(PROFILES)}
    out.write_text(json.dumps({"energy": e, "ann_baseline": {"dense_same_network": {"energy": ann}},
                               "trajectories": n}))


@pytest.fixture(scope="module")
def grid_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("grid")
    spec = GridSpec(preset="tiny", seeds=2, models=("strl-causal", "dt"), epochs=1, max_steps=2, mazes=40,
                    t_max=30, rollouts=2,
                    rollout_t_max=20, energy_trajectories=3)
    run_grid(spec, out, cache_dir=out / "cache", progress=False, energy=_fake_energy)
    return out


def test_grid_writes_expected_files(grid_dir: Path) -> None:
    assert (grid_dir / "grid.json").is_file() and (grid_dir / "baselines-xy.json").is_file()
    for model in ("strl-causal", "dt"):
        for seed in (0, 1):
            run = grid_dir / model / f"seed{seed}"
            for name in ("metrics.json", "metrics.csv", "test_metrics.json", "energy.json", "best.pt"):
                assert (run / name).is_file(), run / name
    a = json.loads((grid_dir / "strl-causal/seed0/metrics.json").read_text())
    b = json.loads((grid_dir / "strl-causal/seed1/metrics.json").read_text())
    assert a[0]["train_loss"] != b[0]["train_loss"]  # seeds differ


def test_grid_skips_finished_runs(grid_dir: Path) -> None:
    stamps = {p: p.stat().st_mtime_ns for p in grid_dir.glob("*/seed*/test_metrics.json")}
    calls: list[Path] = []
    spec = GridSpec(preset="tiny", seeds=2, models=("strl-causal", "dt"), epochs=1, max_steps=2, mazes=40,
                    t_max=30, rollouts=2,
                    rollout_t_max=20, energy_trajectories=3)
    run_grid(spec, grid_dir, cache_dir=grid_dir / "cache", progress=False, energy=lambda c, o, n, d: calls.append(c))
    assert calls == []  # energy.json present: not recomputed
    assert {p: p.stat().st_mtime_ns for p in grid_dir.glob("*/seed*/test_metrics.json")} == stamps


def test_unknown_model_refused() -> None:
    with pytest.raises(ValueError, match="unknown grid model"):
        GridSpec(models=("strl-huge",))


def test_render_numbers_equal_fixture_json(grid_dir: Path) -> None:
    md = render(grid_dir)
    text = md.read_text()
    html = md.with_suffix(".html").read_text()
    for section in ("What the numbers mean", "Table 2", "Closed loop", "Blind baselines",
                    "Energy per decision", "Table 1"):
        assert section in text and section in html
    results = load_results(grid_dir)
    t2 = tables.test_table(results).set_index("model")
    for model in ("strl-causal", "dt"):
        accs = [json.loads((grid_dir / model / f"seed{s}/test_metrics.json").read_text())["test"]["accuracy"]
                for s in (0, 1)]
        mean = 100 * sum(accs) / 2
        assert t2.loc[model, "test acc"].startswith(f"{mean:.2f} ±")
        assert f"{mean:.2f} ±" in text
    hist = json.loads((grid_dir / "dt/seed0/metrics.json").read_text())
    t1 = tables.epoch_table(results, "dt")
    # one epoch: it is the end of training, beside the paper's last epoch (the same fraction of training)
    assert len(t1) == len(hist) and t1.loc[0, "paper epoch"] == 10 and t1.loc[0, "paper val acc"] == "99.64%"
    base = json.loads((grid_dir / "baselines-xy.json").read_text())
    assert f"{100 * base['repeat']:.2f}%" in text
    assert "0.250" in text  # energy model / ANN ratio of the stand-in reports
    figures = re.findall(r"\(figures/([^)]+\.png)\)", text)
    assert len(figures) >= 2 * 3 + 1 + len(PROFILES)
    for name in figures:
        png = grid_dir / "figures" / name
        assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 1000


def test_render_maze2d_section(grid_dir: Path, tmp_path: Path) -> None:
    import shutil

    root = tmp_path / "with-maze2d"
    shutil.copytree(grid_dir, root, ignore=shutil.ignore_patterns("*.pt", "cache"))
    hist = [{"epoch": 1, "train_loss": 0.5, "train_accuracy": 0.861, "val_loss": 0.3, "val_accuracy": 0.9241}]
    (root / "maze2d.json").write_text(json.dumps({
        "task": "maze2d fixture", "blind_baselines_val": {"repeat": 0.92},
        "d4rl_reference": {"expert": {"normalized_score": 142.7}},
        "runs": {"tiny-xy": {"history": hist, "best_epoch": 1,
                             "closed_loop": {"success_rate": 0.48, "normalized_score": -7.0}}},
    }))
    text = render(root).read_text()
    assert "paper Table 3" in text and "92.41%" in text and "97.16%" in text and "-7.0" in text and "142.7" in text


def test_render_renders_a_declared_section(grid_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A study declared as a `Section` reaches the report with no change to the renderer: its line of
    the interpretation, its part among the grid's tables, its own section and its <study>.json."""
    import shutil

    from strl.reports import render as render_module
    from strl.reports.grid import report_sections
    from strl.reports.sections import Section

    root = tmp_path / "with-study"
    shutil.copytree(grid_dir, root, ignore=shutil.ignore_patterns("*.pt", "cache"))
    (root / "toy.json").write_text(json.dumps({"value": 7}))
    toy = Section("toy", applies=lambda r: "toy" in r.studies, study="toy",
                  summary=lambda r: [f"- toy line {r.studies['toy']['value']}"],
                  among_tables=lambda r: ["## Toy table"], parts=lambda r, figs: ["## Toy study"])
    monkeypatch.setattr(render_module, "report_sections", lambda: [*report_sections(), toy])
    text = render(root).read_text()
    order = ["## What the numbers mean", "- toy line 7", "## Table 2", "## Closed loop", "## Toy table",
             "## Blind baselines", "## Toy study", "## Figures 2 and 3"]
    assert [text.index(h) for h in order] == sorted(text.index(h) for h in order)


def test_report_modules_name_no_source_or_family() -> None:
    """The renderer, the results reader, the command and the paper's numbers reach the maze2d source
    and the spike-driven family only through their declared sections and grid rows."""
    names = re.compile(r"maze2d|spike.driven|spikedriven", re.IGNORECASE)
    for name in ("render.py", "results.py", "cli.py", "paper.py", "sections.py", "plots.py"):
        assert not names.search((Path(__file__).resolve().parents[1] / "reports" / name).read_text()), name


def test_render_refuses_non_results_folder(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="not a results folder"):
        render(tmp_path)


def test_reproduce_cli_render(grid_dir: Path, tmp_path: Path) -> None:
    import subprocess
    import sys

    exe = str(Path(sys.executable).with_name("strl-reproduce"))
    ok = subprocess.run([exe, "render", str(grid_dir), "--format", "json"], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert Path(json.loads(ok.stdout)["report"]).is_file()
    bad = subprocess.run([exe, "render", str(tmp_path)], capture_output=True, text=True)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1


def test_render_with_a_real_energy_report(grid_dir: Path, tmp_path: Path) -> None:
    import shutil

    from strl.reports.grid import energy_report_json

    root = tmp_path / "real-energy"
    shutil.copytree(grid_dir, root)
    shutil.rmtree(root / "strl-causal" / "seed1")  # one seed, so the table shows its number as is
    run = root / "strl-causal" / "seed0"
    (run / "energy.json").unlink()
    energy_report_json(run / "best.pt", run / "energy.json", 2, root / "cache")
    report = json.loads((run / "energy.json").read_text())
    text = render(root).read_text()
    per_decision = report["energy"]["loihi"]["joules_per_decision"]
    assert report["trajectories"] == 2 and f"{per_decision:.3e}" in text


def test_aligned_epochs_compare_equal_fractions_of_training() -> None:
    assert tables.aligned_epochs(30) == [(3 * k, k) for k in range(1, 11)]
    assert tables.aligned_epochs(5) == [(1, 2), (2, 4), (3, 6), (4, 8), (5, 10)]
    assert tables.aligned_epochs(1) == [(1, 10)]


SMALL = dict(preset="tiny", seeds=1, epochs=1, max_steps=2, mazes=40, t_max=30, rollouts=2, rollout_t_max=20,
             energy_trajectories=3)


def test_grid_calls_over_disjoint_models_share_one_folder(tmp_path: Path) -> None:
    """Two runs into one folder (e.g. one per core) leave grid.json with the union of their
    models; a run with another preset, config or precision is refused, naming what differs."""
    run_grid(GridSpec(models=("dt",), **SMALL), tmp_path, cache_dir=tmp_path / "cache", progress=False, energy=None)
    old = json.loads((tmp_path / "grid.json").read_text())
    del old["model_config"]["neuron"]  # a folder written before a field existed: the field's default is no difference
    (tmp_path / "grid.json").write_text(json.dumps(old))
    run_grid(GridSpec(models=("strl-bidirectional-noprev",), **SMALL), tmp_path,
             cache_dir=tmp_path / "cache", progress=False,
             energy=None)
    grid = json.loads((tmp_path / "grid.json").read_text())
    assert list(grid["models"]) == ["strl-bidirectional-noprev", "dt"] and grid["overrides"]["max_steps"] == 2
    ckpt = torch.load(tmp_path / "strl-bidirectional-noprev/seed0/best.pt", weights_only=True)
    assert ckpt["model_config"]["prev_action_input"] is False and ckpt["model_config"]["attention"] == "bidirectional"
    results = load_results(tmp_path)
    assert set(results.runs) == {"dt", "strl-bidirectional-noprev"}
    assert tables.test_table(results).set_index("model").loc["strl-bidirectional-noprev", "previous action"] == "no"
    with pytest.raises(ValueError, match="different grid.*precision"):
        run_grid(GridSpec(models=("dt",), **SMALL), tmp_path, cache_dir=tmp_path / "cache", progress=False, energy=None,
                 precision="bf16")


def test_grid_maze2d_rows_score_the_validation_split(tmp_path: Path) -> None:
    """maze2d-* rows train on the maze2d file, are scored on its validation split and in MuJoCo
    closed loop, and render in their own table (Table 3)."""
    pytest.importorskip("mujoco")
    from strl.maze2d.generator import generate, write_d4rl

    path = tmp_path / "m2d.hdf5"
    write_d4rl(path, generate(3000, seed=5))
    spec = GridSpec(models=("maze2d-strl-causal",), maze2d=path, **SMALL)
    run_grid(spec, tmp_path / "out", cache_dir=tmp_path / "cache", progress=False, energy=None)
    tm = json.loads((tmp_path / "out/maze2d-strl-causal/seed0/test_metrics.json").read_text())
    assert tm["test"]["split"] == "val" and "normalized_score" in tm["closed_loop"]
    assert (tmp_path / "out/baselines-maze2d.json").is_file()
    text = render(tmp_path / "out").read_text()
    assert "Table 3: maze2d" in text and f"{100 * tm['test']['accuracy']:.2f} ±" in text
    assert f"{tm['closed_loop']['normalized_score']:.4f} ±" in text


def test_energy_table_prices_each_row_against_its_trained_twin(tmp_path: Path) -> None:
    """Issue 14: a grid row's joules beside the trained ANN twin's (`ann`), whose accuracy is printed too."""
    run_grid(GridSpec(models=("strl-causal", "ann"), **SMALL), tmp_path, cache_dir=tmp_path / "cache", progress=False,
             energy=_fake_energy)
    ckpt = torch.load(tmp_path / "ann/seed0/best.pt", weights_only=True)
    assert ckpt["model_config"]["neuron"] == "relu" and ckpt["model_config"]["t_steps"] == 1
    results = load_results(tmp_path)
    table = tables.energy_table(results).set_index(["model", "profile"])
    row = table.loc[("strl-causal", "loihi")]
    twin_acc = json.loads((tmp_path / "ann/seed0/test_metrics.json").read_text())["test"]["accuracy"]
    assert row["trained ANN twin J"] == f"{8e-9:.3e}" and row["model / trained twin"] == "0.250"
    assert row["twin test acc"].startswith(f"{100 * twin_acc:.2f} ±")
    assert row["twin"] == "ann" and row["twin same architecture"] == "yes" and row["twin ANN pricing"] == "dense"
    assert table.loc[("ann", "loihi"), "trained ANN twin J"] == "-"  # the twin is not priced against itself
    assert "Against its trained ANN twin" in render(tmp_path).read_text()


COMMITTED = Path(__file__).resolve().parents[1] / "reports" / "results"


@pytest.mark.skipif(not (COMMITTED / "grid.json").is_file(), reason="no committed reproduction")
def test_committed_report_is_its_json_rendered(tmp_path: Path) -> None:
    """The committed reproduction (issue 13): rendering its JSON again gives the committed report
    word for word, and its numbers are the JSON's (test accuracy, closed-loop success, energy)."""
    import shutil

    root = tmp_path / "results"
    shutil.copytree(COMMITTED, root, ignore=shutil.ignore_patterns("*.pt", "figures", "reproduction.*"))
    text = render(root).read_text()
    committed = (COMMITTED / "reproduction.md").read_text()
    assert text.replace(str(root), "reports/results") == committed
    results = load_results(root)
    t2 = tables.test_table(results).set_index("model")
    for model in tables.maze_models(results):
        runs = sorted((root / model).glob("seed*/test_metrics.json"))
        accs = [json.loads(p.read_text())["test"]["accuracy"] for p in runs]
        succ = [json.loads(p.read_text())["closed_loop"]["success_rate"] for p in runs]
        assert t2.loc[model, "test acc"] == tables.fmt(accs, True) and int(t2.loc[model, "seeds"]) == len(runs)
        assert tables.fmt(succ, True) in committed
        energies = [json.loads(p.read_text())["energy"]["loihi"]["joules_per_decision"]
                    for p in sorted((root / model).glob("seed*/energy.json"))]
        if energies:
            assert f"{tables.mean_std(energies)[0]:.3e} ±" in committed
    base = json.loads((root / "baselines-xy.json").read_text())
    assert f"{100 * base['table']:.2f}%" in committed


class _Tags:
    """Every start tag and attribute of an HTML document (html.parser)."""

    def __init__(self, text: str) -> None:
        from html.parser import HTMLParser

        self.tags: list[tuple[str, list[tuple[str, str | None]]]] = []
        parser = HTMLParser()
        parser.handle_starttag = lambda tag, attrs: self.tags.append((tag, attrs))  # type: ignore[method-assign]
        parser.feed(text)

    def live_markup(self) -> list[str]:
        bad = []
        for tag, attrs in self.tags:
            if tag in ("script", "iframe", "object", "embed", "svg", "style"):
                bad.append(tag)
            bad += [f"{tag}[{k}]" for k, v in attrs if k.startswith("on")
                    or (v or "").strip().lower().startswith("javascript:")]
            if tag == "img":
                bad += [f"img[src={v}]" for k, v in attrs if k == "src" and not (v or "").startswith("figures/")]
        return bad


def _body(page: str) -> str:
    """A page after its <head> (which holds the reports' own inlined stylesheet, not data)."""
    return page.split("</head>", 1)[-1]


HOSTILE = "<script>alert(1)</script><img src=x onerror=alert(2)>"


def test_rendered_report_of_hostile_strings_has_no_live_markup(grid_dir: Path, tmp_path: Path) -> None:
    """Issue 18: strings from grid.json reach the report as text, never as markup."""
    import shutil

    root = tmp_path / "hostile"
    shutil.copytree(grid_dir, root, ignore=shutil.ignore_patterns("*.pt", "cache"))
    grid = json.loads((root / "grid.json").read_text())
    grid["preset"] = HOSTILE
    grid["models"]["strl-causal"]["attention"] = HOSTILE
    grid["models"]["dt"]["obs"] = HOSTILE
    (root / "grid.json").write_text(json.dumps(grid))
    md = render(root).read_text()
    page = (root / "reproduction.html").read_text()
    assert "<script" not in md and "&lt;script&gt;" in page or "&lt;script>" in page
    assert _Tags(_body(page)).live_markup() == []
    assert "alert(1)" in page  # the string is there, as text


def test_energy_report_of_a_hostile_path_has_no_live_markup(trained_run: Path, tmp_path: Path) -> None:
    import shutil

    from strl.energy.costs import load_profiles, resolve
    from strl.energy.render import render as render_energy
    from strl.energy.report import build_report

    ckpt = tmp_path / "<img src=x onerror=alert(1)>.pt"
    shutil.copy(trained_run / "best.pt", ckpt)
    profiles = load_profiles()
    rep = build_report(ckpt, None, profiles, resolve(["loihi"], profiles), max_trajectories=2)
    import markdown

    for page in (_body(render_energy(rep, "html")), markdown.markdown(render_energy(rep, "md"), extensions=["tables"])):
        assert _Tags(page).live_markup() == [] and "onerror=alert(1)" in page.replace("&lt;", "<").replace("&gt;", ">")


# issue 26: the ANN at its best, each model against its own architecture's twin, reprice, break-even

def _energy_report(pricing: dict | None, zero_skip: bool) -> dict:
    dense = {"energy": {"loihi": {"joules_per_decision": 4e-9}}}
    zs = {"energy": {"loihi": {"joules_per_decision": 3e-9}}} if zero_skip else None
    rep = {"energy": {"loihi": {"joules_per_decision": 2e-9}},
           "ann_baseline": {"dense_same_network": dense, "zero_skip_same_network": zs}}
    return rep | ({"pricing": pricing, "schema_version": 3} if pricing else {"schema_version": 2})


def test_ann_energy_is_the_zero_skipped_network_where_the_report_was_priced_so() -> None:
    zs = {"dataflow": "per-token", "memory": "monolithic", "ann": "zero-skip"}
    assert tables.ann_energy(_energy_report(zs, True))["loihi"]["joules_per_decision"] == 3e-9
    assert tables.ann_pricing(_energy_report(zs, True)) == "zero-skip"
    for rep in (_energy_report(zs | {"ann": "dense"}, True), _energy_report(zs, False), _energy_report(None, False)):
        assert tables.ann_energy(rep)["loihi"]["joules_per_decision"] == 4e-9 and tables.ann_pricing(rep) == "dense"
    assert tables.dense_ann_energy(_energy_report(zs, True))["loihi"]["joules_per_decision"] == 4e-9
    assert tables.pricing_label([_energy_report(zs, True)]) == "per-token, monolithic memory, ANN zero-skip"
    assert tables.pricing_of(_energy_report(None, False))["ann"] == "dense"  # a schema-2 report had a dense ANN


def _synthetic_results(models: dict[str, dict], with_runs: tuple[str, ...]):
    from strl.reports.results import Results, RunResult

    grid = {"models": models}
    runs = {m: [RunResult(m, 0, [], {"accuracy": 0.9}, {"success_rate": 0.5}, None)] for m in with_runs}
    return Results(Path("."), grid, runs, {})


def test_twin_of_a_spike_driven_row_is_its_own_architecture_s_twin_when_it_has_runs() -> None:
    from strl.reports.grid import GRID_MODELS

    names = ("strl-causal-walls", "sd-causal-walls", "sd-causal", "ann-walls", "ann", "ann-sd-walls", "dt-walls")
    models = {m: GRID_MODELS.get(m) or {"kind": "ann-sd", "attention": "causal", "obs": "xy+walls"} for m in names}
    full = _synthetic_results(models, names)
    assert tables.twin_info(full, "sd-causal-walls") == {"twin": "ann-sd-walls", "same_architecture": True,
                                                         "label": "ann-sd-walls"}
    assert tables.twin_info(full, "strl-causal-walls")["twin"] == "ann-walls"
    assert tables.twin_info(full, "strl-causal-walls")["same_architecture"]
    for row in ("ann-sd-walls", "ann-walls", "dt-walls"):
        assert tables.twin_of(full, row) is None
    # sd-causal's own twin (ann-sd) has no runs: the paper STRL's twin, labelled another architecture
    info = tables.twin_info(full, "sd-causal")
    assert info["twin"] == "ann" and not info["same_architecture"] and "another architecture" in info["label"]
    assert tables.is_twin_row(full, "ann-sd-walls") and not tables.is_twin_row(full, "sd-causal-walls")


def _copy_run(model: str, seed: int, dest: Path, as_model: str | None = None) -> None:
    import shutil

    shutil.copytree(COMMITTED / model / f"seed{seed}", dest / (as_model or model) / f"seed{seed}",
                    ignore=shutil.ignore_patterns("*.pt"))


STUDY_RUNS = ("sd-causal-walls", "strl-causal-walls", "ann-walls")


@pytest.fixture(scope="module")
def study_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small results folder of committed reports (seed 0): the spike-driven and the paper STRL with
    walls, the paper STRL's twin, and as the spike-driven STRL's own twin a stand-in copy of
    ann-walls' seed (a row named ann-sd-walls: the study must pick it by name)."""
    if not all((COMMITTED / m / "seed0" / "energy.json").is_file() for m in STUDY_RUNS):
        pytest.skip("no committed reproduction")
    root = tmp_path_factory.mktemp("study")
    grid = json.loads((COMMITTED / "grid.json").read_text())
    grid["models"] = {m: grid["models"][m] for m in STUDY_RUNS}
    grid["models"]["ann-sd-walls"] = {"kind": "ann-sd", "attention": "causal", "obs": "xy+walls"}
    (root / "grid.json").write_text(json.dumps(grid))
    for m in STUDY_RUNS:
        _copy_run(m, 0, root)
    _copy_run("ann-walls", 0, root, "ann-sd-walls")
    return root


def test_reprice_cli_prices_saved_reports_again_in_place(tmp_path: Path) -> None:
    """`strl-reproduce reprice`: every energy.json under the folder priced again in place, each under its
    own dataflow, counts unchanged, the pricing recorded; the ANN's zero-skipped MACs fewer than its
    dense ones; a schema-1 report skipped and named; a broken one refused in one line, nothing written."""
    import subprocess
    import sys

    picks = {"ann-walls/seed0": "ann-walls/seed0", "sd-causal-walls/seed0": "sd-causal-walls/seed0",
             "energy-dataflows/per-op/sd-causal-walls/seed0": "energy-dataflows/per-op/sd-causal-walls/seed0"}
    for src, dst in picks.items():
        if not (COMMITTED / src / "energy.json").is_file():
            pytest.skip("no committed reproduction")
        (tmp_path / dst).mkdir(parents=True)
        (tmp_path / dst / "energy.json").write_text((COMMITTED / src / "energy.json").read_text())
    (tmp_path / "demo").mkdir()
    (tmp_path / "demo" / "energy.json").write_text(json.dumps({"schema_version": 1}))
    before = {p: json.loads((tmp_path / p / "energy.json").read_text()) for p in picks.values()}
    exe = str(Path(sys.executable).with_name("strl-reproduce"))
    ok = subprocess.run([exe, "reprice", str(tmp_path), "--memory", "banked-8k", "--format", "json"],
                        capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    summary = json.loads(ok.stdout)
    assert len(summary["repriced"]) == 3 and [s["path"] for s in summary["skipped"]] == [
        str(tmp_path / "demo" / "energy.json")]
    for p, old in before.items():
        new = json.loads((tmp_path / p / "energy.json").read_text())
        own = "per-op" if p.startswith("energy-dataflows/per-op") else "per-token"
        assert new["schema_version"] == 3
        assert new["pricing"] == {"dataflow": own, "memory": "banked-8k", "ann": "zero-skip"}
        assert new["dataflow"]["memory_organisation"] == "banked-8k"
        assert new["tokens"] == old["tokens"] and new["totals"]["ac"] == old["totals"]["ac"]
        assert [(la["name"], la["ac"], la["mac"]) for la in new["layers"]] == [
            (la["name"], la["ac"], la["mac"]) for la in old["layers"]]
    ann = json.loads((tmp_path / "ann-walls/seed0/energy.json").read_text())["ann_baseline"]
    zs = ann["zero_skip_same_network"]
    assert zs["pricing"] == "zero-skip" and zs["counts"]["mac"] < zs["counts"]["mac_dense"]
    assert zs["counts"]["mac_dense"] == ann["dense_same_network"]["counts"]["mac"]
    assert tables.ann_energy({"pricing": {"ann": "zero-skip"}, "ann_baseline": ann}) is zs["energy"]
    sd = json.loads((tmp_path / "sd-causal-walls/seed0/energy.json").read_text())
    assert sd["ann_baseline"]["zero_skip_same_network"] is None and sd["breakeven"] and sd["spike_budget"]
    # a broken report: one line, exit 2, and no report rewritten
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "energy.json").write_text("{not json")
    stamps = {p: (tmp_path / p / "energy.json").stat().st_mtime_ns for p in picks.values()}
    bad = subprocess.run([exe, "reprice", str(tmp_path), "--memory", "resident"], capture_output=True, text=True)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "broken" in bad.stderr
    assert {p: (tmp_path / p / "energy.json").stat().st_mtime_ns for p in picks.values()} == stamps


def test_memory_sweep_and_break_even_price_each_model_against_its_own_twin(study_dir: Path) -> None:
    """The study's sweep and break-even are the committed counts priced again in memory: the model's
    joules over its own twin's zero-skip joules under each memory, the break-even consistent with the
    ratio (cheaper exactly when it fires below the break-even rate), the line of the figure through the
    measured ratio and crossing 1 at the break-even rate; nothing written."""
    from strl.energy.breakeven import spike_budget
    from strl.energy.costs import load_profiles
    from strl.energy.dataflow import MEMORIES
    from strl.energy.pricing import Pricing
    from strl.energy.report import reprice, side_from_report
    from strl.reports import breakeven_study as bs

    stamps = {p: p.stat().st_mtime_ns for p in study_dir.rglob("energy.json")}
    results = load_results(study_dir)
    sweep = bs.memory_sweep(results)
    assert {r["model"]: r["twin"] for r in sweep} == {"sd-causal-walls": "ann-sd-walls",
                                                      "strl-causal-walls": "ann-walls"}
    profiles = load_profiles()
    reports = {m: json.loads((study_dir / m / "seed0" / "energy.json").read_text())
               for m in ("sd-causal-walls", "ann-sd-walls")}
    for r in (r for r in sweep if r["model"] == "sd-causal-walls"):
        assert set(r["memory"]) == set(MEMORIES)
        for memory, v in r["memory"].items():
            pricing = Pricing("per-token", memory, "zero-skip")
            got = {m: reprice(d, profiles, [profiles[p] for p in d["energy"]], pricing).to_dict()
                   for m, d in reports.items()}
            j = got["sd-causal-walls"]["energy"][r["profile"]]["joules_per_decision"]
            tj = got["ann-sd-walls"]["ann_baseline"]["zero_skip_same_network"]["energy"][r["profile"]]
            assert v["ratio"] == pytest.approx(j / tj["joules_per_decision"], rel=1e-9)
    rows = bs.breakeven_rows(results)
    assert {r["dataflow"] for r in rows} == set(bs.BREAKEVEN_DATAFLOWS)
    by = {(r["model"], r["profile"]): r for r in sweep}
    for r in rows:
        if r["dataflow"] == "per-token":
            assert r["ratio"] == pytest.approx(by[r["model"], r["profile"]]["memory"]["monolithic"]["ratio"])
        a, b, cross = bs.ratio_line(r)
        assert a + b * r["firing_rate"] == pytest.approx(r["ratio"], rel=1e-9)  # one seed: the line's measured point
        if r["breakeven_firing_rate"] is not None:
            assert cross == pytest.approx(r["breakeven_firing_rate"], rel=1e-9)
            assert (r["ratio"] < 1) == (r["firing_rate"] < r["breakeven_firing_rate"])
        else:
            assert r["intercept"] >= 1
    budgets = {b["model"]: b for b in bs.spike_budget_rows(results)}
    expect = spike_budget(side_from_report(reports["sd-causal-walls"]))["spikes_per_synapse_per_inference"]
    assert budgets["sd-causal-walls"]["spikes_per_synapse"] == pytest.approx(expect)
    lines = "\n".join(bs.breakeven_lines(sweep, rows, list(budgets.values())))
    loihi = next(r for r in rows if r["model"] == "sd-causal-walls" and r["profile"] == "loihi"
                 and r["dataflow"] == "per-token")
    # no QNN twin in this folder: the strongest fair twin is the row's own
    assert loihi["twin"] == "ann-sd-walls" and f"on loihi it costs {loihi['ratio']:.2f}x ann-sd-walls" in lines
    assert "Dampfhoffer" in lines and "Yan" in lines
    assert {p: p.stat().st_mtime_ns for p in study_dir.rglob("energy.json")} == stamps


def test_render_of_the_study_names_each_twin_and_draws_the_break_even(study_dir: Path, tmp_path: Path) -> None:
    import shutil

    root = tmp_path / "study"
    shutil.copytree(study_dir, root)
    text = render(root).read_text()
    results = load_results(root)
    assert "### Against each model's own twin" in text and "monolithic memory" in text
    png = root / "figures" / "breakeven-sd-causal-walls.png"
    assert "(figures/breakeven-sd-causal-walls.png)" in text and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from strl.reports.tradeoff import tradeoff_table

    study = tradeoff_table(results).set_index("model")
    assert study.loc["sd-causal-walls", "twin"] == "ann-sd-walls"
    assert study.loc["strl-causal-walls", "twin"] == "ann-walls"
    energy = tables.energy_table(results).set_index(["model", "profile"])
    assert energy.loc[("sd-causal-walls", "loihi"), "twin same architecture"] == "yes"
    assert energy.loc[("sd-causal-walls", "loihi"), "pricing"].startswith("per-token, monolithic memory, ANN ")
    # without the spike-driven STRL's own twin the row falls back to the paper STRL's, labelled
    shutil.rmtree(root / "ann-sd-walls")
    results = load_results(root)
    assert tables.twin_info(results, "sd-causal-walls")["label"].startswith("ann-walls (another architecture")
    assert "another architecture" in render(root).read_text()


# issue 28: styled HTML with contents, every Markdown table a table, links only inside the folder, a real browser

_TABLE_RULE = re.compile(r"^\|(\s*:?-+:?\s*\|)+\s*$", re.M)  # a Markdown table's header rule


def _html_tags(page: str) -> list[tuple[str, dict[str, str | None]]]:
    tags = _Tags(page).tags
    return [(tag, dict(attrs)) for tag, attrs in tags]


def test_every_markdown_table_is_an_html_table_and_the_page_is_styled(grid_dir: Path, tmp_path: Path) -> None:
    """The Blind baselines header `P(a | x, y, a_prev)` holds a pipe: escaped, it stays one cell."""
    import shutil

    root = tmp_path / "html"
    shutil.copytree(grid_dir, root, ignore=shutil.ignore_patterns("*.pt", "cache"))
    text = render(root).read_text()
    page = (root / "reproduction.html").read_text()
    tags = _html_tags(page)
    assert len(_TABLE_RULE.findall(text)) == sum(t == "table" for t, _ in tags) >= 4
    assert "P(a \\| x, y, a_prev)" in text and re.search(r"<th[^>]*>table P\(a \| x, y, a_prev\)</th>", page)
    assert not re.search(r"<p>\|", page)  # no table left as a paragraph of raw pipes
    assert sum(t == "style" for t, _ in tags) == 1 and "border-collapse" in page
    assert not any(t == "link" for t, _ in tags)  # the stylesheet is inlined, nothing fetched
    toc = [a["href"] for t, a in tags if t == "a" and (a.get("href") or "").startswith("#")]
    ids = {a["id"] for t, a in tags if t in ("h2", "h3") and a.get("id")}
    assert '<div class="toc">' in page and len(toc) >= 5 and set(toc) == {f"#{i}" for i in ids}


def test_links_and_images_from_data_stay_inside_the_report_folder(grid_dir: Path, tmp_path: Path) -> None:
    """A Markdown link or image in a string from grid.json (a `javascript:` href, a remote image, a
    path out of the folder) reaches the page as text; the report's own figures still load."""
    import shutil

    root = tmp_path / "links"
    shutil.copytree(grid_dir, root, ignore=shutil.ignore_patterns("*.pt", "cache"))
    grid = json.loads((root / "grid.json").read_text())
    grid["preset"] = "[click](javascript:alert(1)) ![x](http://example.invalid/x.png) [up](../../secret.txt)"
    (root / "grid.json").write_text(json.dumps(grid))
    render(root)
    page = (root / "reproduction.html").read_text()
    tags = _html_tags(page)
    hrefs = [a.get("href") or "" for t, a in tags if t == "a"]
    srcs = [a.get("src") or "" for t, a in tags if t == "img"]
    assert hrefs and all(h.startswith("#") for h in hrefs)  # only the contents' anchors
    assert srcs and all(s.startswith("figures/") and (root / s).is_file() for s in srcs)
    assert "javascript:alert(1)" in page and "click" in page  # kept as text
    assert _Tags(_body(page)).live_markup() == []


def test_check_src_refuses_every_link_out_of_the_folder() -> None:
    from strl.energy.render import check_src
    from strl.errors import ConfigError

    assert check_src("figures/a.png") == "figures/a.png" and check_src("plots/x-1.png") == "plots/x-1.png"
    for bad in ("javascript:alert(1)", "JavaScript:x", "http://h/x.png", "//h/x.png", "/etc/passwd", "../x.png",
                "a/../../x.png", "data:image/png;base64,AA", "a\\b.png", "x.png?y", ""):
        with pytest.raises(ConfigError):
            check_src(bad)


def _committed_energy():
    from strl.energy.report import EnergyReport

    path = COMMITTED / "strl-causal-walls" / "seed0" / "energy.json"
    if not path.is_file():
        pytest.skip("no committed energy report")
    return EnergyReport.from_dict(json.loads(path.read_text()))


def test_energy_html_puts_the_headline_first_embeds_its_plots_and_the_per_layer_table_last() -> None:
    from strl.energy.render import render as render_energy

    page = render_energy(_committed_energy(), "html", ["plots/energy_per_decision.png", "plots/breakeven.png"])
    heads = re.findall(r"<h2 id=\"[^\"]+\">([^<]+)</h2>", page)
    assert heads[0].startswith("energy per decision") and heads[-1].startswith("per layer")
    assert heads[1].startswith("plots")
    tags = _html_tags(page)
    assert [a["src"] for t, a in tags if t == "img"] == ["plots/energy_per_decision.png", "plots/breakeven.png"]
    assert sum(t == "style" for t, _ in tags) == 1 and '<nav class="toc">' in page
    assert {a["href"] for t, a in tags if t == "a"} == {f"#s{k}" for k in range(len(heads))}
    with pytest.raises(Exception, match="relative paths inside"):
        render_energy(_committed_energy(), "html", ["javascript:alert(1)"])


def test_energy_cli_html_embeds_the_plots_of_the_same_call(trained_run: Path, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    from strl.energy.cli import main

    page = tmp_path / "page" / "report.html"
    args = ["report", str(trained_run / "best.pt"), "--max-trajectories", "2", "--profile", "loihi",
            "--format", "html", "-o", str(page)]
    assert main(args + ["--plots", str(tmp_path / "page" / "plots")]) == 0
    srcs = [a["src"] for t, a in _html_tags(page.read_text()) if t == "img"]
    assert srcs and all(s.startswith("plots/") and (page.parent / s).is_file() for s in srcs)
    capsys.readouterr()
    assert main(args + ["--force", "--plots", str(tmp_path / "elsewhere")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("strl-energy: error: --plots")
    assert "inside the page's folder" in err[0] and not (tmp_path / "elsewhere").exists()


def _browser() -> str | None:
    import shutil

    return next((b for n in ("chromium-headless-shell", "chromium", "chromium-browser", "google-chrome")
                 if (b := shutil.which(n))), None)


@pytest.mark.skipif(_browser() is None, reason="no headless Chromium on PATH (Debian: apt-get install "
                                               "chromium-headless-shell; .ci/run installs it)")
def test_both_reports_render_in_headless_chromium(grid_dir: Path, tmp_path: Path) -> None:
    """Each HTML report opened in a real browser: the screenshot is not blank (ink on at least 3% of
    it, in more than one colour), and the report's images loaded (a page without them has less)."""
    import shutil
    import subprocess

    from matplotlib.image import imread

    from strl.energy.plots import write_plots
    from strl.energy.render import render as render_energy

    root = tmp_path / "browser"
    shutil.copytree(grid_dir, root, ignore=shutil.ignore_patterns("*.pt", "cache"))
    render(root)
    rep = _committed_energy()
    energy = tmp_path / "energy"
    plots = write_plots(rep, energy / "plots")
    (energy / "report.html").write_text(render_energy(rep, "html", [f"plots/{p.name}" for p in plots]))
    for page in (root / "reproduction.html", energy / "report.html"):
        shot = tmp_path / f"{page.parent.name}.png"
        subprocess.run([_browser(), "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                        "--window-size=1200,2400", f"--screenshot={shot}", page.as_uri()],
                       check=True, capture_output=True, timeout=120)
        pixels = imread(shot)[..., :3]
        ink = (np.abs(pixels - pixels[0, 0]).sum(-1) > 0.1).mean()
        assert ink > 0.03 and len(np.unique(pixels.reshape(-1, 3).round(1), axis=0)) > 8, page
