"""The figures tell the truth at a glance (issue 28): energy on linear axes or as ratios, host
pricing named on neuromorphic figures, legends, labels that do not collide, distinct series, the
split in the title, shading and error bars explained. Each figure kind is drawn from a small
results folder of committed runs (or a small synthetic one) and its matplotlib objects checked."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from matplotlib.text import Text

from strl.reports import plots
from strl.reports.results import load_results
from strl.reports.sections import LABEL_GID, draw_figure, label_points, text_box

COMMITTED = Path(__file__).resolve().parents[1] / "reports" / "results"
RUNS = ("strl-causal", "dt", "strl-causal-walls", "ann-walls", "sd-causal-walls", "ann-sd-walls", "maze2d-strl-causal")


@pytest.fixture(scope="module")
def small_results(tmp_path_factory: pytest.TempPathFactory):
    """Seeds 0 and 1 of seven committed rows (grid maze, maze2d, spiking, ANN, DT), with their
    grid.json cut down to them: small, and real labels and prices."""
    if not all((COMMITTED / m / "seed1" / "energy.json").is_file() for m in RUNS):
        pytest.skip("no committed reproduction")
    root = tmp_path_factory.mktemp("pictures")
    grid = json.loads((COMMITTED / "grid.json").read_text())
    grid["models"] = {m: grid["models"][m] for m in RUNS}
    (root / "grid.json").write_text(json.dumps(grid))
    for p in COMMITTED.glob("baselines-*.json"):
        shutil.copy(p, root / p.name)
    for m in RUNS:
        for seed in (0, 1):
            shutil.copytree(COMMITTED / m / f"seed{seed}", root / m / f"seed{seed}",
                            ignore=shutil.ignore_patterns("*.pt"))
    return load_results(root)


def _texts(fig) -> list[Text]:
    return [t for t in fig.findobj(Text) if t.get_visible() and t.get_text().strip()]


def overlaps(fig) -> list[tuple[str, str]]:
    """Pairs of visible texts of the figure whose glyph boxes overlap (by more than a pixel's sliver)."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    boxes = [(t.get_text(), text_box(t, renderer).expanded(1.0, 1.0).padded(-0.5)) for t in _texts(fig)]
    out = []
    for i, (a, ba) in enumerate(boxes):
        for b, bb in boxes[i + 1:]:
            if ba.width > 0 and bb.width > 0 and ba.overlaps(bb):
                out.append((a, b))
    return out


def test_the_overlap_check_sees_collisions_and_place_labels_removes_them() -> None:
    """Ten labels on ten near points collide where annotated naively, and not once placed."""
    xs, ys = np.linspace(0.4, 0.45, 10), np.linspace(0.5, 0.52, 10)
    names = [f"point-{k}" for k in range(10)]

    def naive(ax) -> None:
        ax.scatter(xs, ys)
        for x, y, n in zip(xs, ys, names):
            ax.annotate(n, (x, y), xytext=(4, 4), textcoords="offset points", fontsize=7)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)

    def placed(ax) -> None:
        ax.scatter(xs, ys)
        label_points(ax, xs, ys, names)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)

    assert overlaps(draw_figure(naive))
    fig = draw_figure(placed)
    assert overlaps(fig) == []
    assert len([t for t in fig.axes[0].texts if t.get_gid() == LABEL_GID]) == 10


@pytest.mark.parametrize("profile", ["loihi", "cmos45-int8"])
def test_energy_bars_are_linear_and_name_the_host_prices(small_results, profile: str) -> None:
    fig = draw_figure(lambda ax: plots.plot_energy(small_results, profile, ax), (9.5, 4.5))
    ax = fig.axes[0]
    assert ax.get_xscale() == "linear" and ax.get_yscale() == "linear"
    assert ax.get_legend() is not None and ax.get_ylabel() and ax.get_xlabel()
    hatched = [p for p in ax.patches if p.get_hatch()]
    if profile == "loihi":  # the ANNs and the DT are host work there, priced as cmos45-fp32
        assert "cmos45-fp32" in ax.get_title() and hatched
        assert any("host" in t.get_text() for t in ax.get_legend().get_texts())
    else:
        assert "host" not in ax.get_title()
    ratios = [t.get_text() for t in ax.texts if t.get_text().endswith("x")]
    assert len(ratios) == len(RUNS)  # each model's ratio to its own network as an ANN, written at its bars
    assert overlaps(fig) == []


def test_confusion_titles_name_the_split_they_were_scored_on(small_results) -> None:
    """maze2d has no test split: its rows are scored on val, and the title says so."""
    for model, split in (("maze2d-strl-causal", "val"), ("strl-causal", "test")):
        assert {r.test.get("split", "test") for r in small_results.runs[model]} == {split}
        ax = draw_figure(lambda ax, m=model: plots.plot_confusion(small_results, m, ax)).axes[0]
        assert f"{split} confusion" in ax.get_title()
        assert ("test" in ax.get_title()) == (split == "test")


def test_closed_loop_has_a_y_label_and_explains_its_error_bars(small_results) -> None:
    fig = draw_figure(lambda ax: plots.plot_closed_loop(small_results, ax), (9, plots.bar_height(len(RUNS))))
    ax = fig.axes[0]
    assert ax.get_ylabel() and ax.get_xlabel()
    title = ax.get_legend().get_title().get_text()
    assert "std" in title and "2 seed(s)" in title
    assert overlaps(fig) == []


def test_shaded_bands_are_explained_in_the_legend(small_results) -> None:
    for draw in (lambda ax: plots.plot_curves(small_results, "strl-causal", "accuracy", ax),
                 lambda ax: plots.plot_compare(small_results, ["strl-causal", "dt"], "val_accuracy", ax)):
        ax = draw_figure(draw, (7, 4.2)).axes[0]
        assert ax.collections, "no shaded band"
        assert "shaded: ± 1 std" in ax.get_legend().get_title().get_text()


def test_trade_off_pareto_has_a_legend_linear_energy_and_no_colliding_labels(small_results) -> None:
    from strl.reports.tradeoff import pareto_points, plot_pareto

    fig = draw_figure(lambda ax: plot_pareto(small_results, "loihi", ax), (9.5, 5))
    ax = fig.axes[0]
    assert ax.get_xscale() == "linear" and ax.get_legend() is not None
    assert "cmos45-fp32" in ax.get_title()
    labels = [t.get_text() for t in ax.texts if t.get_gid() == LABEL_GID]
    assert sorted(labels) == sorted(p["model"] for p in pareto_points(small_results, "loihi"))
    assert overlaps(fig) == []


@pytest.mark.skipif(not (COMMITTED / "sparsity" / "study.json").is_file(), reason="no committed sparsity study")
@pytest.mark.parametrize("profile", ["loihi", "cmos45-int8"])
def test_activity_pareto_labels_do_not_collide(profile: str) -> None:
    """The committed study's Pareto points (16 or so, long labels) drawn again."""
    from strl.reports.sparsity import plot_pareto

    pareto = json.loads((COMMITTED / "sparsity" / "study.json").read_text())["pareto"][profile]
    fig = draw_figure(lambda ax: plot_pareto(pareto, profile, ax), (8, 5.5))
    ax = fig.axes[0]
    assert ax.get_xscale() == "linear" and ax.get_legend() is not None
    assert ("cmos45-fp32" in ax.get_title()) == (profile == "loihi")
    assert len([t for t in ax.texts if t.get_gid() == LABEL_GID]) == len(pareto)
    assert overlaps(fig) == []


@pytest.mark.skipif(not (COMMITTED / "sweep" / "sweep.json").is_file(), reason="no committed sweep")
def test_sweep_series_are_distinct() -> None:
    from matplotlib.colors import to_rgb

    from strl.reports.sweep import draw_sweep

    rows = json.loads((COMMITTED / "sweep" / "sweep.json").read_text())["rows"]
    ax = draw_figure(lambda ax: draw_sweep(rows, ax), (10, 4.5)).axes[0]
    series = [ln for ln in ax.get_lines() if ln.get_label() in {r["name"] for r in rows}]
    assert len(series) == len(rows) >= 14
    colours = [to_rgb(ln.get_color()) for ln in series]
    assert len(set(colours)) == len(series) and len({ln.get_marker() for ln in series}) == len(series)
    assert ax.get_legend() is not None and len(ax.get_legend().get_texts()) == len(rows) + 1


def test_break_even_figure_names_the_host_and_its_markers(small_results) -> None:
    from strl.reports import breakeven_study

    rows = breakeven_study.breakeven_rows(small_results)
    model = next(r["model"] for r in rows)
    hosts = {p: h for p in {r["profile"] for r in rows} if (h := plots.host_of(small_results, p))}
    assert hosts == {"loihi": "cmos45-fp32", "truenorth": "cmos45-fp32"}
    ax = draw_figure(lambda ax: breakeven_study.plot_breakeven(rows, model, ax, hosts=hosts), (9.5, 4.5)).axes[0]
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any(t.startswith("loihi") and "cmos45-fp32" in t for t in legend)
    assert any("measured" in t for t in legend) and any("break-even" in t for t in legend)
    assert ax.get_yscale() == "linear"


@pytest.mark.skipif(not (COMMITTED / "strl-causal-walls" / "seed0" / "energy.json").is_file(),
                    reason="no committed energy report")
def test_energy_report_plots_are_ratios_or_linear_and_mark_the_host() -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from strl.energy import plots as eplots
    from strl.energy.report import EnergyReport

    rep = EnergyReport.from_dict(json.loads((COMMITTED / "strl-causal-walls" / "seed0" / "energy.json").read_text()))
    for fn in (eplots.plot_firing_rates, eplots.plot_energy_by_profile, eplots.plot_breakdown, eplots.plot_breakeven):
        fig = Figure(figsize=(10, 5), layout="constrained")
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        fn(rep, ax)
        assert ax.get_xscale() == "linear" and ax.get_yscale() == "linear", fn.__name__
        if fn is not eplots.plot_firing_rates:
            assert ax.get_legend() is not None, fn.__name__
        assert overlaps(fig) == [], fn.__name__
        if fn is eplots.plot_energy_by_profile:
            ticks = [t.get_text() for t in ax.get_xticklabels()]
            assert any(t.startswith("loihi") and "cmos45-fp32" in t for t in ticks)
            assert not any(t.startswith("cmos45-int8") and "host" in t for t in ticks)
            assert ax.get_ylim()[0] == 0 and any(ln.get_ydata()[0] == 1.0 for ln in ax.get_lines())
        if fn is eplots.plot_breakdown:
            assert any(p.get_hatch() for p in ax.patches)
