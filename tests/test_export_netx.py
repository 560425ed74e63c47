"""export.loihi.netx: the files have lava-dl's netx layout and Loihi-range integers; in the Python 3.10
Lava environment, lava-dl's `netx.hdf5.Network` loads them and, run with fixed_pt, matches our
fixed-point simulator bit for bit (u, v and spikes of every layer at every step)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

h5py = pytest.importorskip("h5py")

from strl.checkpoint import load_checkpoint  # noqa: E402
from strl.export.cli import main  # noqa: E402
from strl.export.loihi import NETX_BIAS_EXP, netx  # noqa: E402
from strl.export.loihi.fixed_point import LayerParams  # noqa: E402
from strl.lif import LIF  # noqa: E402
from strl.trajectories import to_batch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LAVA_PY = ROOT / ".venv-lava" / "bin" / "python"


def _lava_dl_reason() -> str | None:
    if not LAVA_PY.exists():
        return "no .venv-lava (run `make lava-env`; needs Python 3.10)"
    site = list((ROOT / ".venv-lava" / "lib").glob("python3.10/site-packages/lava/lib/dl/netx/hdf5.py"))
    if not site:
        return "lava-dl is not installed in .venv-lava (run `make lava-env`)"
    return None


@pytest.fixture(scope="module")
def ckpt(trained_run: Path):
    return load_checkpoint(trained_run / "best.pt")


def test_file_layout_and_integers(ckpt, tmp_path: Path) -> None:
    model = ckpt.build_model()
    segs = netx.netx_segments(model)
    names = ["encode"] + [f"blocks.{i}.{x}" for i in range(ckpt.model_config.n_layers)
                          for x in ("attn.q", "attn.k", "attn.v", "attn.o", "mlp")]
    assert [s.name for s in segs] == names  # every LIF: block 0's q/k/v read encode's spikes, the MLPs chain two
    assert ([s.input_kind for s in segs[1:4]] == ["spikes"] * 3
            and {s.input_kind for s in segs[4:]} - {"graded"} == set())
    lifs = [nl.lif for s in segs for nl in s.layers]
    assert sorted(lifs) == sorted(n for n, m in model.named_modules() if isinstance(m, LIF))
    # the paper's graded inputs are host work
    assert all(s.source.startswith("host: ") for s in segs if s.input_kind == "graded")
    for s in segs:
        path = tmp_path / f"{s.name}.net"
        netx.write_netx(s, path)
        layers = netx.read_netx(path)
        assert layers[0] == {"type": "input", "shape": [s.n_in]}
        assert [x["type"] for x in layers[1:]] == ["dense"] * len(s.layers)
        for spec, nl in zip(layers[1:], s.layers):
            p = nl.params
            assert spec["shape"] == [p.n_out] and spec["weight"].shape == (p.n_out, p.n_in)
            np.testing.assert_array_equal(spec["weight"], p.weights)
            assert spec["neuron"] == {"type": "CUBA", "iDecay": 4096, "vDecay": p.dv, "vThMant": p.vth, "refDelay": 1,
                                      "gradedSpike": False}
            assert (p.bias_exp == NETX_BIAS_EXP).all() and p.weight_exp == 0
            if "bias" in spec:
                np.testing.assert_array_equal(spec["bias"], p.bias_mant)
            LayerParams(weights=spec["weight"], vth=int(spec["neuron"]["vThMant"]), dv=int(spec["neuron"]["vDecay"]),
                        sign_mode=p.sign_mode)  # what the file holds is what Loihi can hold


def test_dense_quantisation_error_is_half_a_step() -> None:
    rng = np.random.default_rng(1)
    w, b = rng.normal(size=(8, 5)), rng.normal(size=8) * 0.1
    p, report = netx.netx_dense(w, b, theta=1.0, alpha=0.5)
    unit = 1.0 / p.vth
    assert np.abs(p.weights).max() <= 254 and (p.weights % 2 == 0).all() and p.dv == 2048
    assert report["weight_max_abs_error"] <= unit + 1e-12  # nearest even mantissa: at most one unit off
    assert report["bias_max_abs_error"] <= unit / 2 + 1e-12
    with pytest.raises(ValueError):
        netx.netx_dense(np.full((2, 2), 300.0), None, theta=1.0, alpha=0.5)


def test_cli_writes_folder_and_refuses(trained_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ck = str(trained_run / "best.pt")
    out = tmp_path / "netx"
    assert main(["--to", "netx", ck, "-o", str(out), "--format", "json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    # 1 + 5 per block
    assert summary["segments"] == 11 and len(list(out.glob("*.net"))) == 11 and (out / "netx.json").is_file()
    assert main(["--to", "netx", ck, "-o", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    assert main(["--to", "netx", ck, "-o", str(out), "--force"]) == 0
    (tmp_path / "f").write_text("")
    assert main(["--to", "netx", ck, "-o", str(tmp_path / "f")]) == 2
    assert main(["--to", "netx", str(tmp_path / "f"), "-o", str(tmp_path / "n2")]) == 2
    assert not (tmp_path / "n2").exists() and not list(tmp_path.rglob("*.tmp"))


@torch.no_grad()
def _segment_inputs(model, batch, segs) -> dict[str, np.ndarray]:
    """Real activity on test inputs: encode's spikes for q/k/v, the host's fc1 current (as the
    graded integers netx receives) for each MLP; valid tokens' micro-steps in a row, <= 240 steps."""
    from strl.export.loihi.quantize import GRADED_VTH

    captured: dict[str, torch.Tensor] = {}
    model.encode.register_forward_hook(lambda m, i, o: captured.__setitem__("encode", o))
    for i, block in enumerate(model.blocks):
        block.mlp.fc1.register_forward_hook(lambda m, inp, o, i=i: captured.__setitem__(f"blocks.{i}.mlp", o))
    model(batch["states"], batch["prev_actions"], batch["rtg"], batch["timesteps"], batch["mask"])
    valid = batch["mask"]

    def series(t: torch.Tensor) -> np.ndarray:  # (T_s, B, S, n) -> (T_s * tokens, n), token-major
        return t.permute(1, 2, 0, 3)[valid].reshape(-1, t.shape[-1])[:240].double().numpy()

    out = {}
    for s in segs:
        if s.input_kind == "spikes":
            out[s.name] = series(captured["encode"]).astype(np.int64)
        else:
            theta = s.layers[0].theta
            out[s.name] = np.clip(np.rint(series(captured[s.name]) * GRADED_VTH / theta), -(1 << 17),
                                  1 << 17).astype(np.int64)
    return out


@pytest.mark.lava
@pytest.mark.skipif(_lava_dl_reason() is not None, reason=_lava_dl_reason() or "")
def test_lava_netx_matches_fixed_point_simulator(ckpt, dataset, tmp_path: Path) -> None:
    test = dataset.split("test")
    b = to_batch(test.subset(np.arange(min(4, len(test)))), ckpt.normalization, ckpt.model_config.n_actions)
    jobs, expected = [], {}
    for variant, wanted in (("trained", ("blocks.0.attn.q", "blocks.0.mlp")),
                            ("loud", ("blocks.0.attn.k", "blocks.1.mlp"))):
        model = ckpt.build_model()
        if variant == "loud":  # every weight x4 so the (barely trained) layers spike a lot
            for m in model.modules():
                if isinstance(m, torch.nn.Linear):
                    m.weight.data.mul_(4)
        segs = [s for s in netx.netx_segments(model) if s.name in wanted]
        inputs = _segment_inputs(model, b, segs)
        for s in segs:
            key = f"{variant}-{s.name}"
            net, src, dst = tmp_path / f"{key}.net", tmp_path / f"{key}.in.npz", tmp_path / f"{key}.out.npz"
            netx.write_netx(s, net)
            np.savez(src, x=inputs[s.name])
            jobs += [str(net), str(src), str(dst)]
            expected[key] = (netx.run_fixed(s, inputs[s.name]), dst)
    proc = subprocess.run([str(LAVA_PY), "-m", "strl.export.loihi.lava.netx_run", *jobs], capture_output=True,
                          text=True, cwd=ROOT, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    spiked = 0
    for key, (ours, dst) in expected.items():
        with np.load(dst) as lava:
            for i, layer in enumerate(ours):
                for k in ("u", "v", "s"):
                    np.testing.assert_array_equal(lava[f"l{i}_{k}"], layer[k], err_msg=f"{key} layer {i} {k}")
                spiked += int(layer["s"].sum())
                assert layer["s"].shape[0] >= 100, key
    assert spiked > 100  # the comparison covers many spikes, not only silent membranes


@pytest.mark.lava
def test_lava_per_token_reset_recipe_is_bit_exact(ckpt, dataset, tmp_path: Path) -> None:
    """Issue 16: tokens streamed back to back (T_s steps each) through netx loaded with
    `reset_interval=T_s, reset_offset=NETX_RESET_OFFSET` give, at stream step k T_s + i + 1 + j,
    layer i's spikes of token k run alone from a fresh state (our simulator, no delays), bit for
    bit; netx's default offset 0 does not."""
    reason = _lava_dl_reason()
    if reason:
        pytest.skip(reason)
    from strl.export.loihi.fixed_point import run_chain

    test = dataset.split("test")
    b = to_batch(test.subset(np.arange(min(4, len(test)))), ckpt.normalization, ckpt.model_config.n_actions)
    model = ckpt.build_model()
    for m in model.modules():  # every weight x4 so the (barely trained) layers spike a lot
        if isinstance(m, torch.nn.Linear):
            m.weight.data.mul_(4)
    t_s = ckpt.model_config.t_steps
    segs = [s for s in netx.netx_segments(model) if s.name in ("blocks.0.attn.q", "blocks.0.mlp")]
    inputs = _segment_inputs(model, b, segs)
    jobs = {}
    for s in segs:
        x = inputs[s.name][: t_s * (inputs[s.name].shape[0] // t_s)]
        net, src = tmp_path / f"{s.name}.net", tmp_path / f"{s.name}.in.npz"
        netx.write_netx(s, net)
        np.savez(src, x=x)
        for offset in (netx.NETX_RESET_OFFSET, 0):
            jobs[s.name, offset] = (net, src, tmp_path / f"{s.name}.{offset}.out.npz", x)
    for offset in (netx.NETX_RESET_OFFSET, 0):
        args = [str(p) for (name, off), (net, src, dst, _) in jobs.items() if off == offset for p in (net, src, dst)]
        proc = subprocess.run([str(LAVA_PY), "-m", "strl.export.loihi.lava.netx_run", "--reset-interval", str(t_s),
                               "--reset-offset", str(offset), *args], capture_output=True, text=True,
                              cwd=ROOT, timeout=600)
        assert proc.returncode == 0, proc.stderr[-3000:]
    for (name, offset), (net, _, dst, x) in jobs.items():
        seg = next(s for s in segs if s.name == name)
        tokens = x.shape[0] // t_s
        alone = run_chain([nl.params for nl in seg.layers], x.reshape(tokens, t_s, -1).transpose(1, 0, 2), delay=False)
        with np.load(dst) as lava:
            for i, ours in enumerate(alone.s):
                got = lava[f"l{i}_s"]
                same = [np.array_equal(got[k * t_s + i + 1 + j], ours[j, k])
                        for k in range(tokens - 1) for j in range(t_s)]
                if offset == netx.NETX_RESET_OFFSET:
                    assert all(same), f"{name} layer {i}: {np.mean(same):.3f} of micro-steps agree"
                    assert ours.sum() > 100
                else:
                    assert np.mean(same) < 0.9, f"{name} layer {i}: offset 0 should misalign the resets"
        with h5py.File(net, "r") as f:
            assert json.loads(f.attrs["strl"])["per_token_reset"]["reset_offset"] == netx.NETX_RESET_OFFSET


@pytest.mark.lava
def test_whole_model_runs_in_lava_as_in_our_simulator(trained_run: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 16: `strl-export --to lava` runs every netx segment in lava-nc between the host ops,
    end to end on test trajectories: its logits equal our simulator's on the same integers
    exactly, and its actions agree with the float model's as the fixed-point path's do."""
    reason = _lava_dl_reason()
    if reason:
        pytest.skip(reason)
    rc = main(["--to", "lava", str(trained_run / "best.pt"), "-o", str(tmp_path / "lava"), "--limit",
               "3", "--format", "json"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    report = json.loads(out.out)
    assert report["lava_vs_simulator"] == {"action_agreement": 1.0, "max_abs_logit_diff": 0.0}
    assert report["tokens"] > 0 and report["lava"]["action_agreement_with_float"] > 0.8
    # encode + 6 per block, graded-input ones included
    assert report["lif_layers_in_lava"] == report["lif_layers_total"] == 13
    assert (json.loads((tmp_path / "lava" / "lava_run.json").read_text())["reset"]["reset_offset"]
            == netx.NETX_RESET_OFFSET)
    # exists
    assert main(["--to", "lava", str(trained_run / "best.pt"), "-o", str(tmp_path / "lava"), "--limit", "3"]) == 2
    assert "exists" in capsys.readouterr().err


@pytest.mark.lava
def test_spike_driven_runs_in_lava_as_in_our_simulator(trained_sd_run: Path, dataset, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 25: the spike-driven STRL through `strl-export --to lava`: every one of its LIF
    populations runs in lava-nc, and the logits equal our simulator's on the same integers; with
    every weight x4 (a loud model, many spikes in every population) as well."""
    reason = _lava_dl_reason()
    if reason:
        pytest.skip(reason)
    from strl.export.loihi.fixed_strl import fixed_point_family
    from strl.export.loihi.lava_model import compare_runs, lava_runner, simulator_runner

    ck = str(trained_sd_run / "best.pt")
    assert main(["--to", "lava", ck, "-o", str(tmp_path / "lava"), "--limit", "1", "--format", "json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["family"] == "spike-driven" and report["lif_layers_in_lava"] == report["lif_layers_total"] == 15
    assert report["lava_vs_simulator"] == {"action_agreement": 1.0, "max_abs_logit_diff": 0.0}
    ckpt = load_checkpoint(trained_sd_run / "best.pt")
    model = ckpt.build_model()
    for m in model.modules():
        if isinstance(m, torch.nn.Linear):
            m.weight.data.mul_(4)
    q = fixed_point_family(model.cfg).quantize(model)
    segs = netx.netx_segments(model, q)
    test = dataset.split("test")
    b = to_batch(test.subset(np.arange(1)), ckpt.normalization, ckpt.model_config.n_actions)
    runs = compare_runs(model, q, [b], {"lava": lava_runner(tmp_path), "simulator": simulator_runner()}, segs)
    assert runs["lava_vs_simulator"] == {"action_agreement": 1.0, "max_abs_logit_diff": 0.0}
    assert runs["lava"]["lif_layers_run"] == 15 and runs["lava"]["spikes"] == runs["simulator"]["spikes"] > 1000


@pytest.mark.lava
def test_graded_input_files_need_24_bit_messages(ckpt, tmp_path: Path) -> None:
    """The recipe of docs/deploying.md, checked: a graded-input netx file loaded with input_message_bits = 24
    (what `strl.export.loihi.lava.netx_run` reads from the file's `strl` attribute) spikes as our simulator
    does; loaded with netx's default binary messages its neurons receive nothing and stay silent."""
    reason = _lava_dl_reason()
    if reason:
        pytest.skip(reason)
    seg = next(s for s in netx.netx_segments(ckpt.build_model()) if s.name == "encode")
    assert seg.input_kind == "graded"
    x = np.random.default_rng(0).integers(0, 3 * seg.layers[0].params.vth, size=(40, seg.n_in))
    spikes = {}
    for kind in ("graded", "spikes"):
        net, src, dst = tmp_path / f"{kind}.net", tmp_path / f"{kind}.in.npz", tmp_path / f"{kind}.out.npz"
        netx.write_netx(seg, net)
        with h5py.File(net, "a") as f:  # "spikes" makes netx_run load the file with binary input messages
            f.attrs["strl"] = json.dumps({**json.loads(f.attrs["strl"]), "input": kind})
        np.savez(src, x=x)
        proc = subprocess.run([str(LAVA_PY), "-m", "strl.export.loihi.lava.netx_run", str(net), str(src), str(dst)],
                              capture_output=True,
                              text=True, cwd=ROOT, timeout=600)
        assert proc.returncode == 0, proc.stderr[-3000:]
        with np.load(dst) as out:
            spikes[kind] = out["l0_s"]
    np.testing.assert_array_equal(spikes["graded"], netx.run_fixed(seg, x)[0]["s"])
    assert spikes["graded"].sum() > 100 and spikes["spikes"].sum() == 0
