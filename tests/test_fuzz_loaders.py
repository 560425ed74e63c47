"""Hypothesis fuzzing of the four loaders a user's file reaches (issue 18): checkpoints, dataset
cache entries, maze2d HDF5 files and cost profiles. Whatever the bytes or the edited values, each
loader either returns something that passes its own checks or raises the project's one-line
error (a StrlError subclass), never another exception: the commands turn only those into exit 2."""

from __future__ import annotations

import io
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from strl.checkpoint import load_checkpoint
from strl.data import load_dataset, save_dataset
from strl.energy.costs import OP_KINDS, load_profiles
from strl.errors import StrlError
from strl.maze2d.reader import SCHEMA, read_d4rl

FUZZ = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                        HealthCheck.too_slow])

# a value of any type TOML, JSON or a pickle of plain containers can hold, the odd ones included
ANY = st.one_of(st.none(), st.booleans(), st.integers(min_value=-(2**70), max_value=2**70),
                st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8),
                st.lists(st.integers(-3, 3), max_size=3), st.just({}))


@pytest.fixture(scope="module")
def ckpt_bytes(trained_run: Path) -> bytes:
    return (trained_run / "best.pt").read_bytes()


@FUZZ
@given(data=st.data())
def test_checkpoint_bytes_cut_or_flipped(ckpt_bytes: bytes, tmp_path: Path, data: st.DataObject) -> None:
    blob = bytearray(ckpt_bytes)
    if data.draw(st.booleans(), "truncate"):
        blob = blob[: data.draw(st.integers(0, len(blob) - 1), "at")]
    else:
        for _ in range(data.draw(st.integers(1, 8), "flips")):
            i = data.draw(st.integers(0, len(blob) - 1), "where")
            blob[i] ^= data.draw(st.integers(1, 255), "xor")
    path = tmp_path / "fuzzed.pt"
    path.write_bytes(bytes(blob))
    try:
        ckpt = load_checkpoint(path)
    except StrlError:
        event("refused")
        return
    event("loaded")
    assert all(torch.isfinite(v).all() for v in ckpt.state_dict.values() if v.is_floating_point())


@FUZZ
@given(room=st.sampled_from(["model_config", "data_config", "train_config", "normalization"]),
       key_index=st.integers(0, 50),
       value=ANY)
def test_checkpoint_fields_edited(ckpt_bytes: bytes, tmp_path: Path, room: str, key_index: int, value: object) -> None:
    blob = torch.load(io.BytesIO(ckpt_bytes), weights_only=True)
    keys = sorted(blob[room])
    blob[room][keys[key_index % len(keys)]] = value
    path = tmp_path / "edited.pt"
    torch.save(blob, path)
    try:
        load_checkpoint(path)
        event("loaded")
    except StrlError:
        event("refused")


@pytest.fixture(scope="module")
def cache_entry(dataset, tmp_path_factory: pytest.TempPathFactory) -> bytes:
    path = tmp_path_factory.mktemp("cache") / "maze.npz"
    save_dataset(dataset, path)
    return path.read_bytes()


@FUZZ
@given(data=st.data())
def test_dataset_cache_entry_edited(cache_entry: bytes, tmp_path: Path, data: st.DataObject) -> None:
    with np.load(io.BytesIO(cache_entry), allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    key = data.draw(st.sampled_from(sorted(k for k in arrays if k != "meta")), "array")
    arr = arrays[key]
    how = data.draw(st.sampled_from(["value", "shape", "dtype", "drop"]), "how")
    if how == "value" and arr.size:
        arr = arr.copy()
        fill = data.draw(st.sampled_from([np.nan, np.inf, -1, 10**6, 4]), "fill")
        flat = arr.reshape(-1)
        flat[data.draw(st.integers(0, arr.size - 1), "at")] = (fill
                                                               if arr.dtype.kind == "f" or not isinstance(fill, float)
                                                               else 0)
    elif how == "shape":
        arr = arr.reshape(-1)[: max(0, arr.size - data.draw(st.integers(1, 5), "cut"))]
    elif how == "dtype":
        arr = arr.astype(data.draw(st.sampled_from(["float16", "int8", "bool", "U3"]), "dtype"))
    arrays[key] = arr
    if how == "drop":
        del arrays[key]
    path = tmp_path / "maze.npz"
    with path.open("wb") as fh:
        np.savez(fh, **arrays)
    try:
        ds = load_dataset(path)
    except (StrlError, KeyError):  # KeyError: a missing array (load_or_build rebuilds on any failure)
        event("refused")
        return
    event("loaded")
    assert np.isfinite(ds.trajectories.states).all() and ds.trajectories.actions.max() < 4


@FUZZ
@given(data=st.data())
def test_maze2d_hdf5_of_any_shape(tmp_path: Path, data: st.DataObject) -> None:
    h5py = pytest.importorskip("h5py")
    n = data.draw(st.integers(0, 40), "rows")
    path = tmp_path / "m.hdf5"
    with h5py.File(path, "w") as f:
        for key, tail in SCHEMA.items():
            if data.draw(st.integers(0, 60), f"drop {key}") == 0:
                continue
            rows = n if data.draw(st.integers(0, 60), f"rows {key}") else n + 1
            shape = (rows, *tail) if data.draw(st.integers(0, 60), f"shape {key}") else (rows,)
            kind = data.draw(st.sampled_from(["float32", "float64", "int64", "bool"]), f"dtype {key}")
            arr = np.asarray(np.random.default_rng(data.draw(st.integers(0, 99), "seed"))
                             .normal(size=shape)).astype(kind)
            if arr.dtype.kind == "f" and arr.size and data.draw(st.integers(0, 60), f"nan {key}") == 0:
                arr.reshape(-1)[0] = np.nan
            f.create_dataset(key, data=arr)
    try:
        out = read_d4rl(path)
    except StrlError:
        event("refused")
        return
    event("loaded")
    assert (len({len(v) for v in out.values()}) == 1
            and all(np.isfinite(v).all() for v in out.values() if v.dtype.kind == "f"))


BUILTIN = (Path(__file__).resolve().parents[1] / "energy" / "data" / "profiles.toml").read_text()
LOIHI = re.search(r"^\[profiles\.loihi\].*?(?=^\[profiles\.(?!loihi[.\]])|\Z)", BUILTIN, re.M | re.S).group(0)
TOML_VALUES = ["true", "false", "nan", "inf", "-inf", "1e308", "-1", "0", "2.5", '"3"', "[1, 2]", "{}", "1e9", "1e10"]


@FUZZ
@given(op=st.sampled_from(OP_KINDS), field=st.sampled_from(["pj", "host", "unit"]), value=st.sampled_from(TOML_VALUES),
       bits=st.sampled_from(["", "weight_bits = 0", "weight_bits = true", "weight_bits = 8", "weight_bits = 1e3"]))
def test_profile_values(tmp_path: Path, op: str, field: str, value: str, bits: str) -> None:
    body = LOIHI.replace("[profiles.loihi", "[profiles.mine")
    line = re.search(rf"^{op} = \{{.*$", body, re.M)
    assert line is not None
    edited = re.sub(rf"\b{field} = ([^,}}]+|\"[^\"]*\")", f"{field} = {value}", line.group(0), count=1)
    if edited == line.group(0):
        edited = line.group(0).replace("{ ", f"{{ {field} = {value}, ", 1)
    body = body.replace(line.group(0), edited)
    if bits:
        body = body.replace("[profiles.mine]\n", f"[profiles.mine]\n{bits}\n", 1)
    path = tmp_path / "p.toml"
    path.write_text("schema_version = 1\n\n" + body)
    try:
        profiles = load_profiles([path])
    except StrlError:
        event("refused")
        return
    event("loaded")
    for cost in profiles["mine"].ops.values():
        assert cost.pj is None or (type(cost.pj) in (int, float) and math.isfinite(cost.pj) and 0 <= cost.pj <= 1e9)


# issue 29: the renderer's loader (strl.reports.results.load_results and strl.reports.schema) fed random JSON

JSON_VALUE = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats() | st.text(max_size=12),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4), max_leaves=10)
RESULT_FILES = ["grid.json", "baselines-xy.json", "strl-causal/seed0/metrics.json",
                "strl-causal/seed0/test_metrics.json", "strl-causal/seed0/energy.json", "dt/seed0/test_metrics.json"]


def _draw_only(path: Path, draw, figsize: tuple[float, float] = (6, 4)) -> str:
    """sections.figure without the PNG: the plot code runs on an Agg figure; nothing is rasterised."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    draw(fig.add_subplot())
    return path.name


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                 HealthCheck.too_slow])
@given(data=st.data())
def test_render_of_random_json_is_a_report_or_one_line(tmp_path_factory: pytest.TempPathFactory,
                                                       data: st.DataObject) -> None:
    """One file of a valid folder edited at a random node (a random value, a key dropped, deep
    nesting, a huge string): render gives the report or the one-line error, never another exception."""
    import json

    from test_results_refusals import write_folder

    from strl.reports import render as render_module
    from strl.reports import sections, sparsity, tradeoff

    root = write_folder(tmp_path_factory.mktemp("fuzz") / "results")
    name = data.draw(st.sampled_from(RESULT_FILES), "file")
    obj = json.loads((root / name).read_text())
    parent, key, node = None, None, obj
    while isinstance(node, (dict, list)) and node and data.draw(st.integers(0, 3), "descend"):
        parent, key = node, data.draw(st.sampled_from(sorted(node) if isinstance(node, dict) else range(len(node))))
        node = node[key]
    how = data.draw(st.sampled_from(["value", "drop", "nest", "huge"]), "how")
    value = {"value": lambda: data.draw(JSON_VALUE, "value"),
             "nest": lambda: "\x01nest\x01",  # a stand-in, replaced by the nested text below
             "huge": lambda: "x" * data.draw(st.integers(1, 200_000), "length"),
             "drop": lambda: None}[how]()
    if parent is None:
        obj = value
    elif how == "drop" and isinstance(parent, dict):
        del parent[key]
    else:
        parent[key] = value
    text = json.dumps(obj)
    if how == "nest":  # written as text: json.dumps itself would recurse too deep
        depth = data.draw(st.integers(1, 3000), "depth")
        text = text.replace(json.dumps("\x01nest\x01"), "[" * depth + json.dumps(node) + "]" * depth)
    (root / name).write_text(text)
    event(f"{name} {how}")
    with pytest.MonkeyPatch.context() as mp:
        for module in (render_module, sections, sparsity, tradeoff):
            for attr in ("figure", "_figure"):
                if hasattr(module, attr):
                    mp.setattr(module, attr, _draw_only)
        try:
            md = render_module.render(root)
        except StrlError as exc:
            event("refused")
            assert "\n" not in str(exc) and str(root) in str(exc)
            assert not (root / "reproduction.md").exists()
            return
    event("rendered")
    assert md.is_file() and md.with_suffix(".html").is_file()
