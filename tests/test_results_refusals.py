"""A results folder is input a user may have edited (issue 29 item 1): every hand-edited, truncated or
hostile file is refused by `strl-reproduce render` in one line naming the file (and the field), exit 2,
with nothing written; a `figures/` that links out of the folder is never written through.

The folder is written here by hand (`write_folder`: one causal STRL and one DT row, one seed each, the
fields strl.train, strl.reports.grid and strl-energy write), so nothing trains. One case runs in the
fast suite per command; the rest of the matrix is `slow` (`make test-slow`).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from strl.errors import StrlError
from strl.locks import LOCK_NAME
from strl.reports import schema
from strl.reports.render import render
from strl.reports.results import load_results

EXE = Path(sys.executable).with_name("strl-reproduce")
ROWS = {"strl-causal": {"kind": "strl", "attention": "causal", "obs": "xy"},
        "dt": {"kind": "dt", "attention": "causal", "obs": "xy"}}


def _epoch(e: int) -> dict:
    return {"epoch": e, "step": 10 * e, "lr": 1e-3, "train_loss": 1.0 / e, "train_accuracy": 0.5 + 0.1 * e,
            "val_loss": 1.1 / e, "val_accuracy": 0.45 + 0.1 * e, "seconds": 1.5}


def _energy(k: int) -> dict:
    priced = {p: {"profile": p, "joules_total": 1e-6 * (i + 1) * k, "joules_per_decision": 1e-9 * (i + 1) * k}
              for i, p in enumerate(("cmos45-fp32", "loihi"))}
    ann = {p: {**v, "joules_per_decision": 4 * v["joules_per_decision"]} for p, v in priced.items()}
    return {"schema_version": 3, "checkpoint": "best.pt", "kind": "strl", "split": "test", "t_steps": 4,
            "model": {"kind": "strl", "d_model": 16}, "uncounted": [], "tokens": 100, "trajectories": 3,
            "energy": priced, "ann_baseline": {"dense_same_network": {"energy": ann}},
            "pricing": {"dataflow": "per-token", "memory": "monolithic", "ann": "dense"},
            "dataflow": {"name": "per-token", "memory_organisation": "monolithic", "parameters": 1000},
            "totals": {"firing_rate": 0.2}, "layers": [{"name": "blocks.0.attn", "kind": "attention",
                                                         "placement": "chip", "energy_joules": {"loihi": 1e-7}}]}


def write_folder(root: Path) -> Path:
    """A small valid results folder, as run_grid, strl.train and strl-energy lay it out."""
    root.mkdir(parents=True, exist_ok=True)
    grid = {"preset": "tiny", "seeds": 1, "models": ROWS, "precision": "fp32",
            "model_config": {"d_model": 16, "n_layers": 1, "n_heads": 1, "t_steps": 4, "attention_scale": "fixed"},
            "data_config": {"n_mazes": 40, "size": 21, "t_max": 30, "obs": "xy"},
            "train_config": {"epochs": 2, "batch_size": 8, "lr": 1e-3, "max_steps": None}, "overrides": {"epochs": 2}}
    (root / "grid.json").write_text(json.dumps(grid))
    (root / "baselines-xy.json").write_text(json.dumps({"majority": 0.36, "repeat": 0.69, "table": 0.74,
                                                        "tokens": 100}))
    for k, model in enumerate(ROWS, start=1):
        run = root / model / "seed0"
        run.mkdir(parents=True)
        (run / "metrics.json").write_text(json.dumps([_epoch(1), _epoch(2)]))
        conf = [[10 * k + i + j for j in range(4)] for i in range(4)]
        (run / "test_metrics.json").write_text(json.dumps({
            "test": {"loss": 0.4, "accuracy": 0.7 + 0.01 * k, "confusion": conf, "path_fidelity": 0.1, "tokens": 100},
            "closed_loop": {"success_rate": 0.3, "spl": 0.2, "path_length_ratio": None, "episodes": 2, "t_max": 20,
                            "target_return": -7.5}, "best_epoch": 2}))
        (run / "energy.json").write_text(json.dumps(_energy(k)))
    return root


def _edit(name: str, change: Callable[[object], object]) -> Callable[[Path], None]:
    """A case: the JSON file `name` under the folder, parsed, changed, written back."""
    def apply(root: Path) -> None:
        path = root / name
        path.write_text(json.dumps(change(json.loads(path.read_text()))))
    return apply


def _raw(name: str, data: bytes) -> Callable[[Path], None]:
    def apply(root: Path) -> None:
        (root / name).write_bytes(data)
    return apply


def _set(obj: dict, dotted: str, value: object) -> dict:
    *head, last = dotted.split(".")
    node = obj
    for key in head:
        node = node[key]
    node[last] = value
    return obj


def _drop(obj: dict, dotted: str) -> dict:
    *head, last = dotted.split(".")
    node = obj
    for key in head:
        node = node[key]
    del node[last]
    return obj


TM = "strl-causal/seed0/test_metrics.json"
EN = "strl-causal/seed0/energy.json"
ME = "strl-causal/seed0/metrics.json"
# (case, edit, what the one line must say): the tracebacks first, then the rest of the matrix
CASES: list[tuple[str, Callable[[Path], None], str]] = [
    ("grid-missing-d_model", _edit("grid.json", lambda g: _drop(g, "model_config.d_model")),
     r"grid\.json: model_config\.d_model: missing"),
    ("grid-row-a-string", _edit("grid.json", lambda g: _set(g, "models.dt", "dt")),
     r"grid\.json: models\.dt: a string where an object belongs"),
    ("metrics-deeply-nested", _raw(ME, b"[" * 100_000 + b"]" * 100_000), r"metrics\.json: nested 100000 deep"),
    ("accuracy-not-a-number", _edit(TM, lambda t: _set(t, "test.accuracy", "0.9x")),
     r"test_metrics\.json: test\.accuracy: a string where a number belongs"),
    ("joules-a-string", _edit(EN, lambda e: _set(e, "energy.loihi.joules_per_decision", "1e-9")),
     r"energy\.json: energy\.loihi\.joules_per_decision: a string where a number belongs"),
    ("row-name-too-long", _edit("grid.json", lambda g: _set(g, "models", {"x" * 300: ROWS["dt"]})),
     r"grid\.json: models: 'xxx.*: not a name"),
    ("nul-in-a-string", _edit("grid.json", lambda g: _set(g, "preset", "tiny\x00")), r"grid\.json: .*NUL"),
    ("nul-byte-raw", _raw("baselines-xy.json", b'{"majority": 0.3\x00}'), r"baselines-xy\.json: not valid JSON"),
    ("list-for-test-metrics", _edit(TM, lambda t: [t]), r"test_metrics\.json: a list where an object belongs"),
    ("list-for-models", _edit("grid.json", lambda g: _set(g, "models", list(g["models"]))),
     r"grid\.json: models: a list where an object belongs"),
    ("grid-a-list", _edit("grid.json", lambda g: [g]), r"grid\.json: a list where an object belongs"),
    ("truncated-grid", lambda root: (root / "grid.json").write_bytes((root / "grid.json").read_bytes()[:40]),
     r"grid\.json: not valid JSON"),
    ("empty-metrics", _raw(ME, b""), r"metrics\.json: not valid JSON"),
    ("not-utf8", _raw(TM, b'{"test": "\xff\xfe"}'), r"test_metrics\.json: not valid JSON"),
    ("huge-string", _edit("grid.json", lambda g: _set(g, "preset", "x" * 50_000)), r"grid\.json: a string of"),
    ("huge-integer", _raw(TM, b'{"test": ' + b"9" * 10_000 + b"}"), r"test_metrics\.json: not valid JSON"),
    ("row-name-traversal", _edit("grid.json", lambda g: _set(g, "models", {"..": ROWS["dt"]})), r"models: '\.\.'"),
    ("row-name-slash", _edit("grid.json", lambda g: _set(g, "models", {"a/b": ROWS["dt"]})), r"models: 'a/b'"),
    ("row-name-newline", _edit("grid.json", lambda g: _set(g, "models", {"dt\n": ROWS["dt"]})), r"models: 'dt\\n'"),
    ("profile-name-traversal", _edit(EN, lambda e: _set(e, "energy", {"../../evil": e["energy"]["loihi"]})),
     r"energy\.json: energy: '\.\./\.\./evil'"),
    ("seeds-a-bool", _edit("grid.json", lambda g: _set(g, "seeds", True)), r"seeds: true/false where"),
    ("seeds-zero", _edit("grid.json", lambda g: _set(g, "seeds", 0)), r"seeds: 0: not a whole number from 1"),
    ("confusion-3x3", _edit(TM, lambda t: _set(t, "test.confusion", [[1, 2, 3]] * 3)), r"test\.confusion"),
    ("confusion-negative", _edit(TM, lambda t: _set(t, "test.confusion", [[1, -2, 3, 4]] * 4)),
     r"test\.confusion\[\d\]\[1\]: -2"),
    ("closed-loop-missing", _edit(TM, lambda t: _drop(t, "closed_loop")), r"closed_loop: missing"),
    ("epoch-a-float-string", _edit(ME, lambda m: [{**m[0], "epoch": "1"}]), r"metrics\.json: \[0\]\.epoch"),
    ("metrics-a-dict", _edit(ME, lambda m: {"rows": m}), r"metrics\.json: an object where a list belongs"),
    ("baseline-missing", _edit("baselines-xy.json", lambda b: _drop(b, "table")),
     r"baselines-xy\.json: table: missing"),
    ("pricing-partial", _edit(EN, lambda e: _set(e, "pricing", {"dataflow": "per-token"})),
     r"pricing\.memory: missing"),
    ("layers-a-dict", _edit(EN, lambda e: _set(e, "layers", {"name": "x"})), r"layers: an object where"),
    ("energy-empty-list", _edit(EN, lambda e: _set(e, "energy", [])), r"energy: a list where an object belongs"),
    ("energy-counts-missing", _edit(EN, lambda e: _drop(e, "t_steps")), r"energy\.json: t_steps: missing"),
    ("control-character-in-text", _edit("grid.json", lambda g: _set(g, "models.dt.obs", "xy\x1b[31m")),
     r"models\.dt\.obs"),
    ("lone-surrogate", _raw("baselines-xy.json", b'{"majority": 0.3, "repeat": 0.3, "table": 0.3, "tokens": 1, '
                                                  b'"x": "\\ud800"}'), r"surrogate"),
]


def _param(i: int, case: tuple) -> object:
    return pytest.param(*case, id=case[0], marks=() if i == 0 else pytest.mark.slow)


@pytest.fixture()
def folder(tmp_path: Path) -> Path:
    return write_folder(tmp_path / "results")


def _listing(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in sorted(root.rglob("*"))}


@pytest.mark.parametrize(("case", "edit", "says"), [_param(i, c) for i, c in enumerate(CASES)])
def test_render_refuses_a_bad_file_in_one_line_writing_nothing(folder: Path, case: str, edit: Callable,
                                                              says: str) -> None:
    edit(folder)
    before = _listing(folder)
    with pytest.raises(StrlError) as err:
        render(folder)
    line = str(err.value)
    assert "\n" not in line and len(line) < 400, line
    assert str(folder) in line and re.search(says, line), line
    assert _listing(folder) == before  # nothing written: no report, no figures/


def test_the_hand_written_folder_is_valid(folder: Path) -> None:
    """The cases above start from a folder that loads (each edit alone makes it bad)."""
    results = load_results(folder)
    assert set(results.runs) == set(ROWS) and results.runs["dt"][0].test["accuracy"] == pytest.approx(0.72)


def test_reproduce_render_cli_one_line_exit_2(folder: Path) -> None:
    _set_grid = _edit("grid.json", lambda g: _drop(g, "model_config.d_model"))
    _set_grid(folder)
    out = subprocess.run([str(EXE), "render", str(folder)], capture_output=True, text=True)
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr.count("\n") == 1 and out.stderr.startswith("strl-reproduce: error: ") and \
        "model_config.d_model: missing" in out.stderr, out.stderr
    assert not (folder / "reproduction.md").exists() and not (folder / "figures").exists()


def test_render_never_writes_through_a_figures_link_out_of_the_folder(folder: Path, tmp_path: Path) -> None:
    """Issue 29: with figures/ a link to a folder outside, render refuses before writing anything, and
    the outside folder is untouched."""
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "keep.png").write_bytes(b"mine")
    (folder / "figures").symlink_to(outside, target_is_directory=True)
    with pytest.raises(StrlError, match="outside"):
        render(folder)
    assert sorted(p.name for p in outside.iterdir()) == ["keep.png"] and (outside / "keep.png").read_bytes() == b"mine"
    assert not (folder / "reproduction.md").exists()


@pytest.mark.slow
def test_a_figures_link_inside_the_folder_is_followed(folder: Path) -> None:
    """A link that stays inside the folder is no escape: render writes through it."""
    (folder / "pictures").mkdir()
    (folder / "figures").symlink_to(folder / "pictures", target_is_directory=True)
    render(folder)
    assert any(p.suffix == ".png" for p in (folder / "pictures").iterdir())


def test_run_refuses_a_corrupt_grid_json_in_out(tmp_path: Path) -> None:
    """`strl-reproduce run --out D` over a broken D/grid.json: one line, exit 2, before any training."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "grid.json").write_text('{"preset": "tiny", "seeds": ')
    res = subprocess.run([str(EXE), "run", "--preset", "tiny", "--models", "dt", "--seeds", "1", "--epochs", "1",
                          "--out", str(out), "--cache-dir", str(tmp_path / "cache")], capture_output=True, text=True)
    assert res.returncode == 2 and res.stderr.count("\n") == 1, res.stderr
    assert "grid.json: not valid JSON" in res.stderr
    # nothing written but the folder's lock (strl.locks: the file stays, its lock goes with the process)
    assert sorted(p.name for p in out.iterdir() if p.name != LOCK_NAME) == ["grid.json"]
    assert (out / "grid.json").read_text() == '{"preset": "tiny", "seeds": ' and not (tmp_path / "cache").exists()


def test_scan_counts_depth_and_strings_on_the_bytes() -> None:
    """The pre-parse count: brackets inside strings and escaped quotes do not count."""
    assert schema.scan(b"[[[1]]]") == (3, 0)
    assert schema.scan(b'["[[[[", {"a": "\\"[["}]') == (2, 4)
    assert schema.scan(b'{"a": "x\\\\"}') == (1, 3)  # an escaped backslash, then the closing quote
    assert schema.scan(b"[" * 30 + b"]" * 30)[0] == 30


def test_an_oversized_file_is_refused_before_it_is_read(folder: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import strl.schema as bounded  # the bounds are the shared loader's (reports.schema re-exports them)

    monkeypatch.setattr(bounded, "MAX_BYTES", 100)
    with pytest.raises(StrlError, match=r"grid\.json: \d+ bytes, larger than a results file may be \(100\)"):
        load_results(folder)


def test_an_energy_report_without_its_ann_side_renders_without_that_bar(tmp_path: Path) -> None:
    """Found by the fuzz test: an energy.json whose ann_baseline was dropped made the energy figure raise
    KeyError; the figure now leaves out a run whose ANN side lacks the profile, and the report renders."""
    root = write_folder(tmp_path / "results")
    path = root / "strl-causal" / "seed0" / "energy.json"
    report = json.loads(path.read_text())
    del report["ann_baseline"]
    path.write_text(json.dumps(report))
    render(root)
    assert (root / "reproduction.md").is_file()
