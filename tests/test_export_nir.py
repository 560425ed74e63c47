"""export.nir.writer: the written graph reads back equal; every segment, imported with snnTorch and
stepped, reproduces our float spike trains exactly; host ops at the boundaries give the logits."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

nir = pytest.importorskip("nir")

from strl.checkpoint import load_checkpoint  # noqa: E402
from strl.export.cli import main  # noqa: E402
from strl.export.nir import run as nir_run  # noqa: E402
from strl.export.nir import writer as enir  # noqa: E402
from strl.lif import LIF  # noqa: E402
from strl.trajectories import to_batch  # noqa: E402


@pytest.fixture(scope="module")
def ckpt(trained_run: Path):
    return load_checkpoint(trained_run / "best.pt")


@pytest.fixture(scope="module")
def batch(ckpt, dataset) -> dict[str, torch.Tensor]:
    test = dataset.split("test")
    b = to_batch(test.subset(np.arange(min(6, len(test)))), ckpt.normalization, ckpt.model_config.n_actions)
    s = int(b["mask"].sum(1).max())
    return {k: v[:, :s] for k, v in b.items()}


@pytest.fixture(scope="module")
def written(ckpt, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("nir") / "model.nir"
    enir.write_nir(enir.build_graph(ckpt.build_model()), out, segments=True)
    return out


def _same(a, b) -> bool:
    """Deep equality of NIR to_dict() trees (arrays by value, scalars by value)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b)
    return a == b


def test_read_back_equals_written(ckpt, written: Path) -> None:
    graph = enir.build_graph(ckpt.build_model()).graph
    back = nir.read(written)
    assert sorted(back.nodes) == sorted(graph.nodes)  # HDF5 keeps groups sorted by name
    assert [tuple(e) for e in back.edges] == [tuple(e) for e in graph.edges]
    for name, node in graph.nodes.items():
        assert type(back.nodes[name]) is type(node), name
        assert _same(back.nodes[name].to_dict(), node.to_dict()), name
    assert _same(dict(back.metadata), dict(graph.metadata))
    side = json.loads(written.with_name("model.nir.host.json").read_text())
    assert [op["name"] for op in side["host_ops"]] == [op["name"] for op in enir.host_ops_from_metadata(back)]
    for seg in side["segments"]:
        g = nir.read(written.parent / seg["file"])
        assert sorted(g.nodes) == sorted(["input", *seg["nodes"], "output"])
        assert [tuple(e) for e in g.edges] == list(zip(["input", *seg["nodes"]], [*seg["nodes"], "output"]))


def test_lif_mapping_and_host_boundaries(ckpt, written: Path) -> None:
    cfg = ckpt.model_config
    g = nir.read(written)
    lifs = {k: n for k, n in g.nodes.items() if isinstance(n, nir.LIF)}
    model = ckpt.build_model()
    assert set(lifs) == {k for k, m in model.named_modules() if isinstance(m, LIF)}
    for n in lifs.values():
        assert n.tau.dtype == np.float64 and n.tau.ndim == 1
        np.testing.assert_array_equal(n.tau, np.full(n.tau.shape, enir.DT_S / (1 - cfg.alpha)))
        # the portable convention (issue 16): r = 1, threshold theta * dt / tau
        np.testing.assert_array_equal(n.r, np.ones_like(n.tau))
        assert not n.v_leak.any() and not n.v_reset.any() and (n.v_threshold == cfg.theta * (1 - cfg.alpha)).all()
    assert float(g.metadata["dt"]) == enir.DT_S and g.metadata["reset"] == "zero"
    ops = enir.host_ops_from_metadata(g)
    kinds = [op["kind"] for op in ops]
    assert kinds.count("spiking_attention_core") == cfg.n_layers and kinds.count("layer_norm") == cfg.n_layers
    for op in ops:  # every named boundary exists: Output nodes feed the host, Input nodes come back
        assert all(isinstance(g.nodes[p], nir.Output) for p in op["inputs"] if p in g.nodes)
        assert all(isinstance(g.nodes[p], nir.Input) for p in op["outputs"])
    # residual sums are converging edges: X_1 = Z_0 + Y_0 enters block 1's q_proj twice
    assert {s for s, t in g.edges if t == "blocks.1.attn.q_proj"} == {"from_host.blocks.0.norm", "blocks.0.mlp.lif2"}


def _snntorch_runner(seg_dir: Path, spikes: dict[str, torch.Tensor]):
    from snntorch.import_nir import import_from_nir

    def run(segment: enir.Segment, x: torch.Tensor) -> torch.Tensor:
        net = import_from_nir(nir.read(seg_dir / f"{segment.name}.nir"))  # fresh: state starts at 0
        seen: dict[str, list[torch.Tensor]] = {n: [] for n in segment.nodes}
        for n in segment.nodes:
            getattr(net, n.replace(".", "_")).register_forward_hook(lambda m, i, o, n=n: seen[n].append(o))
        out = torch.stack([net(x_t)[0] for x_t in x])
        spikes.update({n: torch.stack(v) for n, v in seen.items() if n.endswith("lif") or ".lif" in n or n == "encode"})
        return out

    return run


def _norse_runner(seg_dir: Path, spikes: dict[str, torch.Tensor]):
    """Norse 1.1.0's `from_nir` at the graph's dt (its default, 1e-3, is not the graph's)."""
    import warnings

    import norse.torch as norse_torch

    def run(segment: enir.Segment, x: torch.Tensor) -> torch.Tensor:
        with warnings.catch_warnings():  # Norse announces what it maps; nothing to act on
            warnings.simplefilter("ignore")
            net = norse_torch.from_nir(nir.read(seg_dir / f"{segment.name}.nir"), dt=enir.DT_S)
        seen: dict[str, list[torch.Tensor]] = {n: [] for n in segment.nodes}
        for n in segment.nodes:
            getattr(net, n.replace(".", "_")).register_forward_hook(
                lambda m, i, o, n=n: seen[n].append(o[0] if isinstance(o, tuple) else o))
        outs, state = [], None
        for x_t in x:
            y, state = net(x_t, state)
            outs.append(y)
        spikes.update({n: torch.stack(v) for n, v in seen.items() if n.endswith("lif") or ".lif" in n or n == "encode"})
        return torch.stack(outs)

    return run


def _loud(model: torch.nn.Module) -> torch.nn.Module:
    """The same model with every Linear weight x4, so that every LIF layer spikes (the few-step
    checkpoint leaves o_lif and lif2 almost silent, which would make their checks vacuous)."""
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.Linear):
                m.weight.mul_(4)
    return model


@pytest.mark.parametrize("reader", ["snntorch", "norse"])
@pytest.mark.parametrize("variant", ["trained", "loud"])
@torch.no_grad()
def test_reader_segments_reproduce_spikes_and_host_ops_reproduce_logits(ckpt, batch, reader: str, variant: str,
                                                                        tmp_path: Path) -> None:
    """Each NIR reader gets our spike trains exactly from every segment (issue 16: Norse, the
    second reader, does not read r the way snnTorch does; the portable LIF convention holds for both)."""
    pytest.importorskip(reader)
    model = ckpt.build_model() if variant == "trained" else _loud(ckpt.build_model())
    ours: dict[str, torch.Tensor] = {}
    for name, m in model.named_modules():
        if isinstance(m, LIF):
            m.register_forward_hook(lambda mod, i, o, name=name: ours.__setitem__(name, o))
    logits = model(batch["states"], batch["prev_actions"], batch["rtg"], batch["timesteps"], batch["mask"])
    exported = enir.build_graph(model)
    enir.write_nir(exported, tmp_path / "model.nir", segments=True)
    theirs: dict[str, torch.Tensor] = {}
    runner = {"snntorch": _snntorch_runner, "norse": _norse_runner}[reader](tmp_path / "model.segments", theirs)
    out, _ = nir_run.run_partitioned(exported, batch, nir_run.HostRunner(model), runner)
    assert set(theirs) == set(ours)
    for name in ours:
        assert torch.equal(theirs[name], ours[name]), f"{name}: {reader} spikes differ"
        if variant == "loud":
            assert ours[name].mean() > 0.05, f"{name}: too few spikes for a meaningful check"
    assert torch.equal(out, logits)


def _spike_driven_model(model_cfg, ckpt) -> torch.nn.Module:
    """A spike-driven STRL of the tiny shape whose BatchNorms hold moved running statistics (a
    few train-mode passes), weights x4 so that every layer spikes, then eval."""
    from dataclasses import replace

    from strl.checkpoint import build_model

    torch.manual_seed(0)
    cfg = replace(ckpt.model_config, variant="spike-driven", attention_scale="fixed")
    model = _loud(build_model(cfg)).train()
    g = torch.Generator().manual_seed(1)
    b, s = 4, 9
    with torch.no_grad():
        for _ in range(3):
            model(torch.randn(b, s, cfg.state_dim, generator=g),
                  torch.randint(0, cfg.n_actions + 1, (b, s), generator=g),
                  torch.randn(b, s, generator=g), torch.arange(s).expand(b, s).clone(),
                  torch.ones(b, s, dtype=torch.bool))
    return model.eval()


@pytest.mark.parametrize("reader", ["reference", "snntorch", "norse"])
@torch.no_grad()
def test_spike_driven_graph_reproduces_spikes_and_logits(model_cfg, ckpt, batch, reader: str, tmp_path: Path) -> None:
    """Issue 15: the spike-driven STRL as NIR (every block layer on chip, folded BatchNorm in each
    Affine, the membrane stream as converging edges): every reader gets our spike trains from
    every segment, and the host's attention cores and mean give our logits exactly."""
    if reader != "reference":
        pytest.importorskip(reader)
    model = _spike_driven_model(model_cfg, ckpt)
    ours: dict[str, torch.Tensor] = {}
    for name, m in model.named_modules():
        if isinstance(m, LIF):
            m.register_forward_hook(lambda mod, i, o, name=name: ours.__setitem__(name, o))
    logits = model(batch["states"], batch["prev_actions"], batch["rtg"], batch["timesteps"], batch["mask"])
    exported = enir.build_graph(model)
    assert [op.kind for op in exported.host_ops] == ["token_embedding", *["spike_attention_core"] * model.cfg.n_layers,
                                                       "mean_over_micro_steps"]
    assert enir.partition_summary(exported)["synapses_graded_fed"] == 0  # every Affine reads spikes
    theirs: dict[str, torch.Tensor] = {}
    if reader == "reference":
        out, _ = nir_run.run_partitioned(exported, batch, nir_run.HostRunner(model),
                                         lambda seg, x: nir_run.reference_segment_runner(seg, x, theirs))
    else:
        enir.write_nir(exported, tmp_path / "model.nir", segments=True)
        runner = {"snntorch": _snntorch_runner, "norse": _norse_runner}[reader](tmp_path / "model.segments", theirs)
        out, _ = nir_run.run_partitioned(exported, batch, nir_run.HostRunner(model), runner)
    assert set(theirs) == set(ours)
    for name in ours:
        assert torch.equal(theirs[name], ours[name]), f"{name}: {reader} spikes differ"
        assert ours[name].mean() > 0.02, f"{name}: too few spikes for a meaningful check"
    assert torch.equal(out, logits)


@torch.no_grad()
def test_reference_runner_reproduces_logits(ckpt, batch) -> None:
    model = ckpt.build_model()
    logits = model(batch["states"], batch["prev_actions"], batch["rtg"], batch["timesteps"], batch["mask"])
    out, _ = nir_run.run_partitioned(enir.build_graph(model), batch, nir_run.HostRunner(model))
    assert torch.equal(out, logits)


def test_segments_are_maximal_chains(ckpt) -> None:
    segs = enir.graph_segments(enir.build_graph(ckpt.build_model()))
    names = [s.name for s in segs]
    assert len(names) == len(set(names))
    assert "blocks.0.mlp" in names and segs[names.index("blocks.0.mlp")].nodes == (
        "blocks.0.mlp.fc1", "blocks.0.mlp.lif1", "blocks.0.mlp.fc2", "blocks.0.mlp.lif2")
    cfg = ckpt.model_config
    assert len(segs) == 2 + 5 * cfg.n_layers  # encode, head; per block q, k, v, o, mlp


def test_partition_summary_counts(ckpt) -> None:
    cfg = ckpt.model_config
    s = enir.partition_summary(enir.build_graph(ckpt.build_model()))
    d, h, layers = cfg.d_model, cfg.d_hidden, cfg.n_layers
    assert s["neurons_on_chip"] == d + layers * (5 * d + h)
    assert s["synapses_on_chip"] == layers * (4 * d * d + 2 * d * h) + d * cfg.n_actions
    assert s["synapses_spike_fed"] == 3 * d * d + layers * d * h  # block 0's q/k/v and every fc2
    assert s["host_ops"] == 2 + 2 * layers


# ------------------------------------------------------------------------------------------ CLI


def test_cli_writes_and_refuses(trained_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ck = str(trained_run / "best.pt")
    out = tmp_path / "m.nir"
    assert main(["--to", "nir", ck, "-o", str(out), "--segments", "--format", "json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["neurons_on_chip"] > 0 and out.is_file() and summary["segments"] > 0
    before = out.read_bytes()
    assert main(["--to", "nir", ck, "-o", str(out)]) == 2  # exists, no --force
    err = capsys.readouterr().err
    assert "exists" in err and len(err.strip().splitlines()) == 1 and out.read_bytes() == before
    assert main(["--to", "nir", ck, "-o", str(out), "--force"]) == 0
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    assert main(["--to", "nir", str(bad), "-o", str(tmp_path / "x.nir")]) == 2
    assert "not a strl checkpoint" in capsys.readouterr().err and not (tmp_path / "x.nir").exists()
    blocked = tmp_path / "file.txt"
    blocked.write_text("a file, not a folder")
    assert main(["--to", "nir", ck, "-o", str(blocked / "m.nir")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert main(["--to", "nir", ck]) == 2  # no -o
    assert not [p for p in tmp_path.rglob("*.tmp")]


def test_failed_write_leaves_nothing(ckpt, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    exported = enir.build_graph(ckpt.build_model())
    calls = {"n": 0}
    real_write = nir.write

    def flaky(path, graph, *a, **k):  # the whole graph and sidecar succeed, the second segment fails
        calls["n"] += 1
        if calls["n"] == 3:  # the writer builds each file in memory (strl.files.write_hdf5): a part of it there
            path.write(b"partial") if hasattr(path, "write") else Path(path).write_bytes(b"partial")
            raise OSError("disk full")
        return real_write(path, graph, *a, **k)

    monkeypatch.setattr(nir, "write", flaky)
    with pytest.raises(OSError):
        enir.write_nir(exported, tmp_path / "m.nir", segments=True)
    assert not [p for p in tmp_path.rglob("*") if p.is_file()]


def test_installed_command_lists_targets() -> None:
    out = subprocess.run([str(Path(sys.executable).parent / "strl-export"), "--help"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0 and "nir" in out.stdout


def test_quantized_graph_holds_the_fixed_point_integers(ckpt, tmp_path: Path) -> None:
    from strl.export.loihi.quantize import quantize_model

    model = ckpt.build_model()
    exported = enir.quantized_graph(model)
    enir.write_nir(exported, tmp_path / "q.nir")
    back = nir.read(tmp_path / "q.nir")
    assert back.metadata["quantized"] == "yes"
    for name, node in exported.graph.nodes.items():
        assert _same(back.nodes[name].to_dict(), node.to_dict()), name
    q = quantize_model(model)
    for layer in q.layers:
        p, lif = layer.params, back.nodes[layer.lif]
        # the portable convention (issue 16) for the integer model too: r = 1, threshold scaled
        alpha = 1.0 - p.dv / 4096
        assert ((lif.r == 1).all() and np.allclose(lif.v_threshold, p.vth * (1.0 - alpha))
                and int(lif.metadata["vth_mant"]) == p.vth)
        assert int(lif.metadata["dv"]) == p.dv and int(lif.metadata["du"]) == 4095
        if layer.kind == "dense":  # on chip: the exact integer weights
            lin = back.nodes[layer.linear]
            np.testing.assert_array_equal(lin.metadata["weight_mant"], p.weights)
            np.testing.assert_array_equal(lin.weight, p.weights * 2.0**p.weight_exp)
        elif layer.linear in back.nodes:  # host-fed: scaled to units of the graded integer a
            lin = back.nodes[layer.linear]
            w = model.get_submodule(layer.linear).weight.detach().double().numpy()
            np.testing.assert_allclose(lin.weight, w * layer.current_scale, rtol=1e-6)
    assert {k for k, n in back.nodes.items() if isinstance(n, (nir.Linear, nir.Affine))} == {
        k for k, n in exported.graph.nodes.items() if isinstance(n, (nir.Linear, nir.Affine))}
    # issue 16: the units the host sends to a LIF it feeds directly are in the graph, not only in metadata
    scale = back.nodes["encode.input_scale"]
    assert isinstance(scale, nir.Scale) and np.allclose(scale.scale, q.layer("encode").current_scale)
    edges = [tuple(e) for e in back.edges]
    assert ("from_host.embed", "encode.input_scale") in edges and ("encode.input_scale", "encode") in edges



def test_quantized_spike_driven_graph_holds_its_fixed_point_integers(model_cfg, ckpt, tmp_path: Path) -> None:
    """`--quantized` for the spike-driven STRL: every population and Dense of the written graph
    (read back with nir) carries `quantize_spike_driven`'s integers, in the paper STRL's convention
    (r = 1, threshold vth_mant (1 - alpha), weights mantissa x 2^weight_exp); a stream population
    holds its bias as v_leak and reads the host's embedding through its Scale node only."""
    from strl.export.loihi.fixed_sd import quantize_spike_driven

    model = _spike_driven_model(model_cfg, ckpt)
    q = quantize_spike_driven(model)
    exported = enir.quantized_graph(model)
    enir.write_nir(exported, tmp_path / "sd.nir", segments=True)
    back = nir.read(tmp_path / "sd.nir")
    assert back.metadata["quantized"] == "yes"
    for name, node in exported.graph.nodes.items():
        assert _same(back.nodes[name].to_dict(), node.to_dict()), name
    edges = [tuple(e) for e in back.edges]
    stream_bias = 0
    for layer in q.layers:
        p, lif = layer.params, back.nodes[layer.lif]
        alpha = 1.0 - p.dv / 4096
        assert (lif.r == 1).all() and np.allclose(lif.v_threshold, p.vth * (1.0 - alpha))
        assert int(lif.metadata["vth_mant"]) == p.vth and int(lif.metadata["dv"]) == p.dv
        assert int(lif.metadata["du"]) == 4095
        if layer.kind == "dense":  # q/k/v_proj, fc1: the Dense with its folded bias, exactly
            lin = back.nodes[layer.linear]
            assert lin.metadata["kind"] == "dense" and int(lin.metadata["weight_exp"]) == p.weight_exp
            np.testing.assert_array_equal(lin.metadata["weight_mant"], p.weights)
            np.testing.assert_array_equal(lin.weight, p.weights * 2.0**p.weight_exp)
            np.testing.assert_array_equal(lin.metadata["bias_mant"], p.bias_mant)
            np.testing.assert_array_equal(lin.bias, (p.effective_bias / 64).astype(np.float32))
            assert not lif.v_leak.any()
            continue
        scale = back.nodes[f"{layer.lif}.input_scale"]
        assert lif.metadata["kind"] == "graded" and isinstance(scale, nir.Scale)
        assert (scale.scale == float(lif.metadata["current_scale"])).all()
        if "count_shift" in layer.report:  # attn_lif: the counts c arrive as a = c 2^k
            assert (scale.scale == 2.0 ** layer.report["count_shift"]).all() and not lif.v_leak.any()
            assert {s for s, t in edges if t == layer.lif} == {f"{layer.lif}.input_scale"}
        else:  # a stream population: its bias, the embedding's scale, the stream's Dense currents as they are
            np.testing.assert_array_equal(lif.v_leak, p.effective_bias / 64)
            np.testing.assert_array_equal(lif.metadata["bias_mant"], p.bias_mant)
            np.testing.assert_array_equal(lif.metadata["bias_exp"], p.bias_exp)
            assert (scale.scale == p.vth / model.cfg.theta).all()
            assert ("from_host.embed", f"{layer.lif}.input_scale") in edges
            stream_bias += int(np.abs(p.bias_mant).sum())
    for sd in q.stream:  # o_proj, fc2: mantissas x 2^weight_exp at the stream's vth, bias held downstream
        lin, p = back.nodes[sd.linear], sd.params
        np.testing.assert_array_equal(lin.metadata["weight_mant"], p.weights)
        np.testing.assert_array_equal(lin.weight, p.weights * 2.0**p.weight_exp)
        assert int(lin.metadata["weight_exp"]) == p.weight_exp and not lin.bias.any()
    assert stream_bias > 0  # the BatchNorms moved: the v_leak check is not vacuous
    # every quantised layer is in the graph, and only the head stays float (host)
    assert {k for k, n in back.nodes.items() if isinstance(n, nir.LIF)} == {layer.lif for layer in q.layers}
    affines = {k for k, n in back.nodes.items() if isinstance(n, nir.Affine)}
    assert affines - {"head"} == {la.linear for la in q.layers if la.kind == "dense"} | {s.linear for s in q.stream}
    assert back.nodes["head"].metadata["quantized"] == "no (host)"
    ins = [s for s, t in edges if t == "blocks.1.in_lif"]
    assert ins == ["blocks.1.in_lif.input_scale", "blocks.0.o_proj", "blocks.0.fc2"]


def test_cli_writes_the_quantized_spike_driven_graph(trained_sd_run: Path, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    """`strl-export --to nir --quantized` on a spike-driven checkpoint writes the graph (it used to refuse)."""
    from strl.export.loihi.fixed_sd import quantize_spike_driven

    out = tmp_path / "q.nir"
    ck = trained_sd_run / "best.pt"
    assert main(["--to", "nir", "--quantized", str(ck), "-o", str(out), "--format", "json"]) == 0
    assert json.loads(capsys.readouterr().out)["quantized"] is True
    back = nir.read(out)
    q = quantize_spike_driven(load_checkpoint(ck).build_model())
    assert back.metadata["quantized"] == "yes"
    for layer in q.layers:
        assert int(back.nodes[layer.lif].metadata["vth_mant"]) == layer.params.vth
    for sd in q.stream:
        np.testing.assert_array_equal(back.nodes[sd.linear].weight, sd.params.weights * 2.0**sd.params.weight_exp)

def test_cli_refuses_flags_of_other_targets(trained_run: Path, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    ck = str(trained_run / "best.pt")
    assert main(["--to", "onnx", ck, "-o", str(tmp_path / "m.onnx"), "--segments"]) == 2
    assert main(["--to", "nir", ck, "-o", str(tmp_path / "m.nir"), "--verify"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 2 and not list(tmp_path.iterdir())


@pytest.mark.parametrize(("alpha", "theta"), [(0.73, 0.61), (0.2, 1.7)])
@torch.no_grad()
def test_snntorch_mapping_holds_for_other_alpha_and_theta(model_cfg, alpha: float, theta: float,
                                                          tmp_path: Path) -> None:
    """beta = 1 - dt/tau rounds back to float32(alpha) and threshold theta is read as is, so the
    commute holds beyond alpha = 0.5, theta = 1 (a random model, every weight x4 for activity)."""
    from dataclasses import replace

    from strl.model import STRL

    torch.manual_seed(1)
    model = _loud(STRL(replace(model_cfg, alpha=alpha, theta=theta)).eval())
    g = torch.Generator().manual_seed(2)
    b, s = 3, 8
    batch = {"states": torch.randn(b, s, 2, generator=g), "prev_actions": torch.randint(0, 5, (b, s), generator=g),
             "rtg": torch.randn(b, s, generator=g), "timesteps": torch.arange(s).expand(b, s).clone(),
             "mask": torch.ones(b, s, dtype=torch.bool)}
    ours: dict[str, torch.Tensor] = {}
    for name, m in model.named_modules():
        if isinstance(m, LIF):
            m.register_forward_hook(lambda mod, i, o, name=name: ours.__setitem__(name, o))
    logits = model(*(batch[k] for k in ("states", "prev_actions", "rtg", "timesteps", "mask")))
    exported = enir.build_graph(model)
    enir.write_nir(exported, tmp_path / "m.nir", segments=True)
    theirs: dict[str, torch.Tensor] = {}
    out, _ = nir_run.run_partitioned(exported, batch, nir_run.HostRunner(model),
                                     _snntorch_runner(tmp_path / "m.segments", theirs))
    for name in ours:
        assert torch.equal(theirs[name], ours[name]), name
    assert sum(float(v.sum()) for v in ours.values()) > 100
    assert torch.equal(out, logits)


def test_atomic_output_contract(tmp_path: Path) -> None:
    from strl.export.output import OutputError, atomic_output

    target = tmp_path / "sub" / "f.bin"
    with pytest.raises(KeyboardInterrupt):  # interrupted mid-write: no target, no temp file
        with atomic_output(target, force=False) as tmp:
            tmp.write_bytes(b"half")
            raise KeyboardInterrupt
    assert not target.exists() and not list(tmp_path.rglob("*.tmp"))
    with atomic_output(target, force=False) as tmp:
        tmp.write_bytes(b"whole")
    mask = os.umask(0)
    os.umask(mask)
    assert target.read_bytes() == b"whole" and target.stat().st_mode & 0o777 == 0o666 & ~mask  # not mkstemp's 0600
    with pytest.raises(OutputError, match="exists"):
        with atomic_output(target, force=False) as tmp:
            pass
    with pytest.raises(OutputError, match="directory"):
        with atomic_output(tmp_path, force=True) as tmp:
            pass


def test_exporter_and_energy_model_share_one_partition(trained_run: Path, tmp_path: Path) -> None:
    """Issue 14: the NIR graph's host boundaries and the energy model's host work are one partition
    (strl.partition): the graph records it, its host ops are the partition's host units, and the
    energy report prices the same modules on the host (the embedding's lookups included)."""
    from strl.energy.costs import load_profiles, resolve
    from strl.energy.report import build_report
    from strl.export.nir.writer import build_graph
    from strl.partition import HOST, host_units, partition

    ckpt_path = trained_run / "best.pt"
    ckpt = load_checkpoint(ckpt_path)
    graph = build_graph(ckpt.build_model()).graph
    place = partition(ckpt.model_config)
    assert json.loads(graph.metadata["partition"]) == place
    covered = {m for _, mods in host_units(ckpt.model_config) for m in mods}
    assert covered == {m for m, p in place.items() if p == HOST}
    profiles = load_profiles()
    rep = build_report(ckpt_path, None, profiles, resolve(["loihi"], profiles), max_trajectories=3)
    by_name = {la["name"]: la for la in rep.layers}
    assert by_name["embed.timestep"]["placement"] == HOST and by_name["encode"]["placement"] == "chip"
    lookups = sum(la["ac"] for la in rep.layers if la["name"].startswith("embed"))
    assert lookups > 0 and rep.energy["loihi"]["breakdown"]["ac_host"]["count"] >= lookups


def test_verify_with_readers_exact_and_refusals(trained_run: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 16: `--verify-with snntorch,norse` imports every segment with both readers, feeds the
    model's host-boundary inputs and finds our spike trains exactly; the whole graph gets a
    one-line verdict within the time limit (snnTorch's importer never returns on it); an
    unknown reader is refused before anything is written."""
    pytest.importorskip("snntorch")
    pytest.importorskip("norse")
    out = tmp_path / "m.nir"
    rc = main(["--to", "nir", str(trained_run / "best.pt"), "-o", str(out), "--verify-with",
               "snntorch,norse", "--limit", "4",
               "--reader-timeout", "5", "--format", "json"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    report = json.loads(captured.out)["verify_with"]
    for reader in ("snntorch", "norse"):
        r = report[reader]
        assert (r["exact"] == r["ran"] == r["imported"] == r["segments_total"]
                == len(list((tmp_path / "m.segments").glob("*.nir"))))
        # None: the head, no neurons
        assert all(row["spike_agreement"] in (1.0, None) for row in r["segments"].values())
        assert r["spike_flips"] == 0 and r["flip_rate"] == 0.0 and r["spike_entries"] > 0
        assert r["spike_entries"] == sum(row["spike_entries"] for row in r["segments"].values())
        assert "\n" not in r["whole_graph"]
    # unknown; known, not installed
    for bad in ("brian2", "spyx" if importlib.util.find_spec("spyx") is None else "brian2"):
        rc = main(["--to", "nir", str(trained_run / "best.pt"), "-o", str(tmp_path / "x.nir"), "--verify-with", bad])
        err = capsys.readouterr().err
        assert rc == 2 and bad in err and len(err.strip().splitlines()) == 1 and not (tmp_path / "x.nir").exists()
    rc = main(["--to", "onnx", str(trained_run / "best.pt"), "-o", str(tmp_path / "x.onnx"), "--verify-with", "norse"])
    assert rc == 2 and "--verify-with applies to --to nir" in capsys.readouterr().err


def test_verify_with_sinabs_runs_every_segment_and_reports_its_mismatch(trained_run: Path, tmp_path: Path,
                                                                        capsys: pytest.CaptureFixture[str]) -> None:
    """Sinabs 3.1.3 (installed --no-deps by `make test`) imports and runs every segment; its LIF is
    another neuron (next test), so the spiking segments disagree, the export exits 1 with the
    report, and the head (no neurons) is exact."""
    pytest.importorskip("sinabs")
    rc = main(["--to", "nir", str(trained_run / "best.pt"), "-o", str(tmp_path / "m.nir"), "--verify-with", "sinabs",
               "--limit", "2", "--format", "json"])
    captured = capsys.readouterr()
    assert rc == 1 and "sinabs:" in captured.err and len(captured.err.strip().splitlines()) == 1
    r = json.loads(captured.out)["verify_with"]["sinabs"]
    assert r["imported"] == r["ran"] == r["segments_total"] and r["exact"] >= 1
    assert r["segments"]["head"]["exact"] and r["segments"]["head"]["output_max_abs_diff"] == 0.0
    spiking = [row for name, row in r["segments"].items() if name != "head"]
    assert all(0.0 <= row["spike_agreement"] <= 1.0 for row in spiking) and r["exact"] < r["segments_total"]
    assert any(row["spike_agreement"] < 1.0 for row in spiking)
    assert 0 < r["spike_flips"] <= r["spike_entries"] and r["flip_rate"] == r["spike_flips"] / r["spike_entries"]
    # --max-flip-rate: a tolerance instead of exactness; every segment ran, so a rate at or above its own passes
    args = ["--to", "nir", str(trained_run / "best.pt"), "-o", str(tmp_path / "m.nir"), "--verify-with",
            "sinabs", "--limit", "2",
            "--force", "--format", "json"]
    assert main([*args, "--max-flip-rate", str(r["flip_rate"])]) == 0
    assert main([*args, "--max-flip-rate", str(r["flip_rate"] / 2)]) == 1
    capsys.readouterr()
    assert main(["--to", "nir", str(trained_run / "best.pt"), "-o", str(tmp_path / "n.nir"),
                 "--max-flip-rate", "0.1"]) == 2
    assert "--max-flip-rate applies to --verify-with" in capsys.readouterr().err


def test_sinabs_lif_is_the_neuron_the_matrix_says() -> None:
    """The matrix's cause for Sinabs, checked: its import of our `nir.LIF` runs
    v <- exp(-1/tau) v + x, emits trunc(v / v_threshold) spikes a step and subtracts them times the
    threshold (tau read in time steps, r ignored), where ours is v <- alpha v + (1 - alpha) x with
    at most one spike and a reset to 0."""
    pytest.importorskip("sinabs")
    from strl.export.nir.readers import READERS

    n, steps = 16, 6
    lif = LIF(alpha=0.73, theta=0.61)
    graph = nir.NIRGraph(nodes={"input": nir.Input(np.array([n])), "lif": enir._lif_node(n, lif),
                                "output": nir.Output(np.array([n]))},
                         edges=[("input", "lif"), ("lif", "output")])
    seg = enir.Segment("lif", ("lif",), ("input",), ("output",), graph)
    x = torch.rand(steps, 3, n) * 2.0
    _, spikes = READERS["sinabs"].build(graph, seg, {"lif"})(x)
    node = graph.nodes["lif"]
    decay, vth = float(np.exp(-1.0 / node.tau[0])), float(node.v_threshold[0])
    v, expect = torch.zeros(3, n), []
    for x_t in x:
        v = decay * v + x_t
        s = (v > 0) * torch.div(v, vth, rounding_mode="trunc")  # sinabs' default MultiSpike: several spikes a step
        v = v - s * vth
        expect.append(s)
    assert torch.equal(spikes["lif"], torch.stack(expect))


def test_reader_time_limit_interrupts_a_hanging_importer() -> None:
    import time

    from strl.export.nir.readers import ReaderTimeout, _time_limit

    t0 = time.perf_counter()
    with pytest.raises(ReaderTimeout, match="did not return"):
        with _time_limit(0.2, "a hanging importer"):
            while True:
                time.sleep(0.01)
    assert time.perf_counter() - t0 < 2
