"""The model-family contract (strl.graph, strl.families), over every entry of FAMILIES: one
family per config, causality, padding, binary spikes where it spikes, every counted module in
its layer graph and in its partition, and every export target either exports it or refuses it
in one line. A new family fails `test_every_family_has_a_test_config` until it is listed here."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from strl.checkpoint import build_model, save_checkpoint
from strl.config import DataConfig, ModelConfig, TrainConfig
from strl.energy.hooks import count_ops
from strl.energy.report import HIDDEN_KINDS
from strl.export.cli import TARGETS
from strl.export.cli import main as export_main
from strl.families import FAMILIES, family, family_of
from strl.graph import CHIP, GRADED, HOST, GraphError, Layer
from strl.lif import LIF
from strl.partition import host_units, partition
from strl.trajectories import Normalization

BASE = ModelConfig(d_model=16, n_layers=2, n_heads=2, d_hidden=32, t_steps=2, max_len=12, theta=0.5)
CONFIGS = {  # one small config per family
    "strl": BASE,
    "spike-driven": replace(BASE, variant="spike-driven"),
    "ann": replace(BASE, neuron="relu", t_steps=1),
    "ann-sd": replace(BASE, variant="spike-driven", neuron="relu", t_steps=1),
    "dt": replace(BASE, kind="dt", theta=1.0),
}
NAMES = list(FAMILIES)


def _inputs(b: int = 3, s: int = 12) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return {"states": torch.randn(b, s, 2, generator=g), "prev_actions": torch.randint(0, 5, (b, s), generator=g),
            "rtg": torch.randn(b, s, generator=g), "timesteps": torch.arange(s).expand(b, s).clone(),
            "mask": torch.ones(b, s, dtype=torch.bool)}


def _model(name: str, **over: object) -> torch.nn.Module:
    torch.manual_seed(0)
    return build_model(replace(CONFIGS[name], **over)).eval()


def test_every_family_has_a_test_config() -> None:
    assert set(CONFIGS) == set(FAMILIES)
    with pytest.raises(ValueError, match="unknown model family 'nope'"):
        family("nope")


@pytest.mark.parametrize("name", NAMES)
def test_exactly_one_family_claims_each_config(name: str) -> None:
    cfg = CONFIGS[name]
    assert family_of(cfg).name == name and [f.name for f in FAMILIES.values() if f.matches(cfg)] == [name]


@pytest.mark.parametrize("name", NAMES)
def test_graph_is_consistent_and_covers_every_counted_module(name: str) -> None:
    cfg = CONFIGS[name]
    fam, model = FAMILIES[name], _model(name)
    graph = fam.layers(cfg)
    names = [la.name for la in graph]
    assert len(set(names)) == len(names)
    modules = dict(model.named_modules())
    assert all(n in modules or n == "model" for n in names), [n for n in names if n not in modules and n != "model"]
    for la in graph:
        assert set(la.inputs) <= set(names), la
    with count_ops(model) as counts:
        model(**_inputs())
    assert not counts.uncounted
    counted = {n for n, r in counts.layers.items() if r.kind not in HIDDEN_KINDS}
    assert counted == set(names), (sorted(counted - set(names)), sorted(set(names) - counted))
    lifs = {n for n, m in modules.items() if isinstance(m, LIF)}
    assert lifs == {la.name for la in graph if la.op == "lif"}
    assert fam.spiking == bool(lifs)
    if fam.spiking:  # forward order (netx chains and the NIR writer walk it), and the partition is the graph's
        seen: set[str] = set()
        for la in graph:
            assert set(la.inputs) <= seen | {la.name for la in graph if la.op in ("embedding",)} or la.op == "sum", la
            seen.add(la.name)
        assert set(partition(cfg)) == set(names)
        assert all(la.unit is not None for la in graph if la.place == HOST)
        assert {m for _, mods in host_units(cfg) for m in mods} == {la.name for la in graph if la.place == HOST}
    else:
        assert partition(cfg) == {} and {la.place for la in graph} == {HOST}


def test_layer_refuses_a_contradiction() -> None:
    for bad in (dict(op="lif", place=HOST), dict(op="attention", place=CHIP),
                dict(op="linear", reads="real", place=CHIP),
                dict(op="sum", place=GRADED, unit="x"), dict(op="conv")):
        with pytest.raises(GraphError):
            Layer("x", **bad)  # type: ignore[arg-type]


@pytest.mark.parametrize("name", NAMES)
def test_causal_and_padding(name: str) -> None:
    model = _model(name)
    base = _inputs()
    ref = model(**base)
    t = 5
    changed = {k: v.clone() for k, v in base.items()}
    changed["states"][:, t + 1:] += 5.0
    out = model(**changed)
    assert torch.equal(out[:, : t + 1], ref[:, : t + 1]) and not torch.equal(out[:, t + 1:], ref[:, t + 1:])
    bidir = _model(name, attention="bidirectional")
    padded = {k: v.clone() for k, v in base.items()}
    padded["mask"][0, 8:] = False
    moved = {k: v.clone() for k, v in padded.items()}
    moved["states"][0, 8:] = 99.0  # padded positions of trajectory 0
    assert torch.equal(bidir(**moved)[0, :8], bidir(**padded)[0, :8])


@pytest.mark.parametrize("name", [n for n in NAMES if FAMILIES[n].spiking])
def test_spikes_are_binary(name: str) -> None:
    model = _model(name)
    outs: list[torch.Tensor] = []
    hooks = [m.register_forward_hook(lambda _m, _i, o: outs.append(o.detach())) for m in model.modules()
             if isinstance(m, LIF)]
    with torch.no_grad():
        model(**_inputs())
    for h in hooks:
        h.remove()
    assert outs and all(set(o.unique().tolist()) <= {0.0, 1.0} for o in outs)
    assert sum(float(o.sum()) for o in outs) > 0


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """An untrained checkpoint of every family (the export contract needs no training)."""
    root = tmp_path_factory.mktemp("families")
    out = {}
    for name in NAMES:
        cfg = CONFIGS[name]
        path = root / f"{name}.pt"
        norm = Normalization(mean=(0.0, 0.0), std=(1.0, 1.0))
        save_checkpoint(path, _model(name), cfg, TrainConfig(), DataConfig(n_mazes=10), norm, {}, {"name": "maze21"})
        out[name] = path
    return out


# lava: tests/test_export_netx.py (live lava-nc)
@pytest.mark.parametrize("target", [t for t in TARGETS if t != "lava"])
@pytest.mark.parametrize("name", NAMES)
def test_every_target_exports_or_refuses_in_one_line(name: str, target: str,
                                                     checkpoints: dict[str, Path], tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    rc = export_main(["--to", target, str(checkpoints[name]), "-o", str(out), "--format", "json"])
    captured = capsys.readouterr()
    if FAMILIES[name].spiking or name in TARGETS[target].also:
        assert rc == 0, captured.err
        assert out.exists() and json.loads(captured.out)["target"] == target
    else:
        assert rc == 2 and len(captured.err.strip().splitlines()) == 1 and FAMILIES[name].label in captured.err
        assert not out.exists()


@pytest.mark.parametrize("name", NAMES)
def test_family_is_reached_by_its_cli_pair_and_run_config(name: str) -> None:
    """`strl-train --model M --variant V` and `run_config(kind=name)` reach the family, and the
    config run_config makes is one the family builds (its own overrides, none refused)."""
    from strl.families import resolve, run_config

    fam = FAMILIES[name]
    assert resolve(fam.model, fam.variant) is fam
    cfg = run_config("tiny", kind=name).model
    assert family_of(cfg) is fam and all(getattr(cfg, k) == v for k, v in fam.config.items())
    assert isinstance(build_model(cfg), fam.build)


def test_unknown_pairs_and_variants_are_refused_in_one_line() -> None:
    from strl.errors import ConfigError
    from strl.families import resolve

    with pytest.raises(ConfigError, match="no model family for --model dt --variant nope .*known: strl/paper"):
        resolve("dt", "nope")
    with pytest.raises(ConfigError, match="no single model family .*variant='nope'"):
        family_of(replace(BASE, variant="nope"))


@pytest.mark.parametrize("name", NAMES)
def test_family_counters_are_generic_and_count_its_modules(name: str) -> None:
    """A family's declared module types each get a generic counter (energy.hooks.GENERIC), and
    counting its model leaves no module uncounted."""
    from strl.energy.hooks import COUNTERS, FAMILY_COUNTERS, GENERIC

    for cls, op in FAMILIES[name].counted.items():
        assert op in GENERIC and cls not in COUNTERS and FAMILY_COUNTERS[cls] == GENERIC[op]
    model = _model(name)
    with torch.no_grad(), count_ops(model) as c:
        model(**_inputs())
    assert c.uncounted == {} and c.tokens == 36 and c.totals()["dense"] > 0
