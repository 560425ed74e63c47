"""export.loihi.quantize and export.loihi.fixed_strl: Loihi integers for STRL's spiking layers; fixed point
against float (identical where exactly representable, bounded for a trained checkpoint); the
`strl-export --to fixed-point` command."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from strl.checkpoint import load_checkpoint
from strl.export.cli import main
from strl.export.loihi.fixed_point import LayerParams, SignMode, run_chain
from strl.export.loihi.fixed_strl import AgreementReport, FixedPointSTRL, compare
from strl.export.loihi.quantize import (
    GRADED_VTH,
    leak_to_dv,
    quantize_bias,
    quantize_dense,
    quantize_model,
    spiking_layers,
)
from strl.lif import LIF
from strl.model import STRL
from strl.trajectories import to_batch

# Bounds for a trained checkpoint (see test_trained_checkpoint_agreement_is_bounded for why).
MIN_FIRST_LAYER_AGREEMENT = 0.99  # encode and block 0's q/k/v: only their own quantisation error
MIN_SPIKE_AGREEMENT = 0.95  # any layer: own error plus every upstream flip
MIN_ACTION_AGREEMENT = 0.95
FIRST_LAYERS = ("encode", "blocks.0.attn.q_lif", "blocks.0.attn.k_lif", "blocks.0.attn.v_lif")


def _grid_layer(rng: np.random.Generator, n_out: int, n_in: int, k: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Float weights on the 8-bit mixed grid (even mantissas * 2^-k, max |W| = 254 * 2^-k) and
    biases that are multiples of 2^-11 (so 128-multiples in v units: exact for 7 halvings)."""
    mant = 2 * rng.integers(-127, 128, (n_out, n_in))
    mant[0, 0] = 254
    bias = rng.integers(-200, 200, n_out) * 2.0**-11
    return mant * 2.0**-k, bias


def _fixed_layer(w: np.ndarray, b: np.ndarray, theta: float, alpha: float) -> LayerParams:
    mant, exp, vth = quantize_dense(w, theta)
    bm, be, clipped = quantize_bias(b, 64 * vth / theta)
    assert clipped == 0
    return LayerParams(weights=mant, vth=vth, weight_exp=exp, dv=leak_to_dv(alpha), bias_mant=bm, bias_exp=be)


@pytest.mark.parametrize("seed", range(4))
def test_fixed_equals_float_spike_trains_on_the_grid(seed: int) -> None:
    """alpha = 0.5, weights on the mantissa grid, theta = 1 with a power-of-two vth: the integer
    chain and the float LIF of strl.lif give identical spikes at every step, layer and sample."""
    rng = np.random.default_rng(seed)
    steps, batch, widths = 8, 256, [24, 16, 12]
    x = (rng.random((steps, batch, widths[0])) < 0.3).astype(np.int64)
    layers, floats = [], []
    for i in range(2):
        w, b = _grid_layer(rng, widths[i + 1], widths[i])
        layers.append(_fixed_layer(w, b, theta=1.0, alpha=0.5))
        floats.append((torch.tensor(w, dtype=torch.float32), torch.tensor(b, dtype=torch.float32)))
    assert all(layer.vth == 4096 and layer.dv == 2048 for layer in layers)
    fixed = run_chain(layers, x, delay=False)
    spikes = torch.tensor(x, dtype=torch.float32)
    for i, (w, b) in enumerate(floats):
        spikes = LIF(alpha=0.5, theta=1.0)(spikes @ w.T + b)
        assert spikes.sum() > 0 and (1 - spikes).sum() > 0
        np.testing.assert_array_equal(fixed.s[i], spikes.numpy().astype(bool), err_msg=f"layer {i}")
        # and the membrane potential itself: v = U * 64 vth / theta, exactly
        u_float = _float_potential(spikes_in=torch.tensor(x if i == 0 else fixed.s[i - 1], dtype=torch.float32), w=w,
                                   b=b)
        np.testing.assert_array_equal(fixed.v[i], (u_float * 64 * 4096).numpy().astype(np.int64))


def _float_potential(spikes_in: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """U after each step (after reset), the float LIF's state; for the exactness check."""
    current = spikes_in @ w.T + b
    u, out = torch.zeros_like(current[0]), []
    for i_t in current:
        u = 0.5 * u + i_t
        u = torch.where(u > 1.0, torch.zeros_like(u), u)
        out.append(u)
    return torch.stack(out)


def test_quantize_dense_picks_the_grid_and_rounds_to_even() -> None:
    w = np.array([[0.5, -0.25, 0.1]])
    mant, exp, vth = quantize_dense(w, theta=1.0)
    assert np.all(mant % 2 == 0) and np.abs(mant).max() <= 256
    unit = 2.0**exp / vth
    assert np.abs(mant * unit - w).max() <= unit + 1e-12  # within half a grid step (2 units)
    assert 2048 <= vth <= 8192


def test_quantize_bias_uses_the_smallest_exponent_and_counts_clips() -> None:
    mant, exp, clipped = quantize_bias(np.array([1.0, 100.0, 1e6]), v_scale=64.0)
    assert exp.tolist() == [0, 1, 7] and mant[0] == 64 and mant[1] == 3200 and clipped == 1


def test_leak_mapping() -> None:
    assert leak_to_dv(0.5) == 2048 and leak_to_dv(0.75) == 1024 and leak_to_dv(0.0) == 4095
    with pytest.raises(ValueError, match="alpha"):
        leak_to_dv(1.0)


@pytest.mark.parametrize(
    "w, theta, message",
    [(np.ones((2, 2)), 0.0, "theta"), (np.array([[np.nan]]), 1.0, "finite"),
     (np.array([[1e9]]), 1.0, "cannot be held")],
)
def test_quantize_dense_refuses_what_loihi_cannot_hold(w: np.ndarray, theta: float, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        quantize_dense(w, theta)


def test_every_lif_is_mapped_and_an_unknown_one_is_refused(model_cfg) -> None:
    model = STRL(model_cfg)
    names = {layer.lif for layer in spiking_layers(model)}
    assert names == {n for n, m in model.named_modules() if isinstance(m, LIF)}
    fed = {layer.lif for layer in spiking_layers(model) if layer.spike_fed}
    assert fed == {"blocks.0.attn.q_lif", "blocks.0.attn.k_lif", "blocks.0.attn.v_lif",
                   "blocks.0.mlp.lif2", "blocks.1.mlp.lif2"}
    model.blocks[0].extra = LIF()
    with pytest.raises(ValueError, match="blocks.0.extra"):
        spiking_layers(model)


def test_quantized_model_saves_integers_that_rebuild_the_layers(model_cfg, tmp_path: Path) -> None:
    q = quantize_model(STRL(model_cfg))
    files = q.save(tmp_path)
    with np.load(files[0]) as data:
        for layer in q.layers:
            fields = {f: data[f"{layer.lif}/{f}"] for f in ("weights", "bias_mant", "bias_exp")}
            scalars = {f: int(data[f"{layer.lif}/{f}"]) for f in ("vth", "weight_exp", "num_weight_bits", "du", "dv")}
            rebuilt = LayerParams(**fields, **scalars, sign_mode=SignMode(int(data[f"{layer.lif}/sign_mode"])))
            assert np.array_equal(rebuilt.weights, layer.params.weights) and rebuilt.vth == layer.params.vth
            assert np.array_equal(rebuilt.effective_bias, layer.params.effective_bias)
    manifest = json.loads(files[1].read_text())
    assert [r["layer"] for r in manifest["report"]] == [layer.lif for layer in q.layers]
    assert all(r["kind"] in ("dense", "graded") for r in manifest["report"])
    with pytest.raises(ValueError, match="exists"):
        q.save(tmp_path)
    q.save(tmp_path, force=True)


def test_graded_layers_use_the_fixed_current_grid(model_cfg) -> None:
    q = quantize_model(STRL(model_cfg))
    encode = q.layer("encode")
    assert encode.kind == "graded" and encode.params.vth == GRADED_VTH and encode.current_scale == GRADED_VTH
    dense = q.layer("blocks.0.mlp.lif2")
    assert dense.kind == "dense" and dense.report["weight_rel_rms_error"] < 0.01


def _batch(ckpt, traj):
    b = to_batch(traj, ckpt.normalization, ckpt.model_config.n_actions)
    s = int(b["mask"].sum(1).max())
    return {k: v[:, :s] for k, v in b.items()}


def test_trained_checkpoint_agreement_is_bounded(trained_run: Path, dataset) -> None:
    """Bounds, over valid (token, micro-step, neuron): the first spiking layers (encode, block 0's
    q/k/v) agree with float on >= 99%, every layer on >= 95%, and >= 95% of actions agree.
    Why: the first layers see exact inputs and only their own rounding, dense weights by at most
    half a mantissa step (relative RMS ~0.5-0.7% at 8 bits) and graded currents by theta/8192, so
    a spike differs only where the float potential lies that close to theta (measured: >= 0.997).
    Deeper layers add every upstream flip, which changes their currents by a whole weight; this
    compounds with depth and varies between checkpoints (measured on tiny STRLs over the whole
    test split: at 69% accuracy 0.975 at the last lif2 and 0.9895 of actions; at 71.7% 0.966
    and 0.9640, reports/results/demo/verify-strl-causal.json; on this barely trained fixture
    >= 0.999). The 0.95 bounds sit below the lowest
    of these measurements (a margin of 1.4x the largest measured disagreement)."""
    ckpt = load_checkpoint(trained_run / "best.pt")
    model = ckpt.build_model()
    report = compare(model, quantize_model(model), [_batch(ckpt, dataset.split("test"))])
    assert report.tokens > 100
    assert report.min_spike_agreement >= MIN_SPIKE_AGREEMENT, report.layers
    assert min(report.layers[name]["spike_agreement"] for name in FIRST_LAYERS) >= MIN_FIRST_LAYER_AGREEMENT
    assert report.action_agreement >= MIN_ACTION_AGREEMENT
    # accuracy can differ at most by the fraction of tokens whose action differs
    assert abs(report.float_accuracy - report.fixed_accuracy) <= 1 - report.action_agreement + 1e-12
    assert set(report.layers) == {n for n, m in model.named_modules() if isinstance(m, LIF)}
    assert AgreementReport.from_dict(json.loads(json.dumps(report.to_dict()))) == report


def test_fixed_strl_is_causal(trained_run: Path, dataset) -> None:
    """Changing inputs after position t leaves the fixed-point outputs at t unchanged."""
    ckpt = load_checkpoint(trained_run / "best.pt")
    model = ckpt.build_model()
    fixed = FixedPointSTRL(model, quantize_model(model))
    b = _batch(ckpt, dataset.split("test").subset(np.arange(2)))
    args = [b["states"], b["prev_actions"], b["rtg"], b["timesteps"], b["mask"]]
    t = 5
    before = fixed(*args)[:, : t + 1]
    args[0] = args[0].clone()
    args[0][:, t + 1 :] += 3.0
    assert torch.equal(fixed(*args)[:, : t + 1], before)


def test_fixed_strl_backends_agree(trained_run: Path, dataset) -> None:
    """The numba and ufunc LIF loops give the same spikes and logits for the whole model."""
    from strl.export.loihi.fixed_point import resolve_backend

    try:
        resolve_backend("numba")
    except ValueError:
        pytest.skip("numba is not installed: only the ufunc backend exists")
    ckpt = load_checkpoint(trained_run / "best.pt")
    model = ckpt.build_model()
    q = quantize_model(model)
    b = _batch(ckpt, dataset.split("test").subset(np.arange(3)))
    args = (b["states"], b["prev_actions"], b["rtg"], b["timesteps"], b["mask"])
    fast, slow = FixedPointSTRL(model, q, backend="numba"), FixedPointSTRL(model, q, backend="ufunc")
    assert torch.equal(fast(*args), slow(*args))
    assert fast.spikes.keys() == slow.spikes.keys()
    for name in fast.spikes:
        assert torch.equal(fast.spikes[name], slow.spikes[name]), name
    with pytest.raises(ValueError, match="unknown backend"):
        FixedPointSTRL(model, q, backend="gpu")  # type: ignore[arg-type]


def test_cli_exports_and_verifies(trained_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "fx"
    rc = main(["--to", "fixed-point", str(trained_run / "best.pt"), "-o", str(out), "--verify", "--format", "json",
               "--cache-dir", str(tmp_path / "cache"), "--limit", "6"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert {Path(f).name for f in summary["files"]} == {"fixed_point.npz", "fixed_point.json", "verify.json"}
    assert summary["verify"]["action_agreement"] >= MIN_ACTION_AGREEMENT
    assert json.loads((out / "verify.json").read_text())["tokens"] == summary["verify"]["tokens"]
    assert main(["--to", "fixed-point", str(trained_run / "best.pt"), "-o", str(out)]) == 2  # exists, no --force
    assert "exists" in capsys.readouterr().err
    assert main(["--to", "fixed-point", str(trained_run / "best.pt"), "-o", str(out), "--force"]) == 0
    assert "blocks.0.mlp.lif2" in capsys.readouterr().out


def test_cli_refuses_a_missing_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--to", "fixed-point", str(tmp_path / "missing.pt"), "-o", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert "no such file" in err and len(err.splitlines()) == 1


@pytest.mark.parametrize("argv, message",
                         [(["--to", "fixed-point"], "required"), (["--to", "nowhere", "c.pt"], "invalid choice")])
def test_cli_refuses_bad_arguments(argv: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and message in err and len(err.splitlines()) == 1


def test_cli_refuses_a_file_as_output_folder(trained_run: Path, tmp_path: Path, capsys) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["--to", "fixed-point", str(trained_run / "best.pt"), "-o", str(f)]) == 2
    assert "not a folder" in capsys.readouterr().err


def test_installed_command_runs(trained_run: Path, tmp_path: Path) -> None:
    exe = Path(sys.executable).with_name("strl-export")
    proc = subprocess.run([str(exe), "--to", "fixed-point", str(trained_run / "best.pt"), "-o", str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "o" / "fixed_point.npz").is_file()
    assert "blocks.0.mlp.lif2" in proc.stdout


def test_cli_version_and_help(capsys: pytest.CaptureFixture[str]) -> None:
    for flag in ("--version", "--help"):
        with pytest.raises(SystemExit) as exc:
            main([flag])
        assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "strl-export" in out and "fixed-point" in out


def test_dt_checkpoint_is_refused(tmp_path: Path, model_cfg, dataset, capsys) -> None:
    from strl.checkpoint import save_checkpoint
    from strl.config import TrainConfig
    from strl.dt import DecisionTransformer

    cfg = replace(model_cfg, kind="dt")
    path = tmp_path / "dt.pt"
    save_checkpoint(path, DecisionTransformer(cfg), cfg, TrainConfig(), dataset.config, dataset.normalization(), {}, {})
    assert main(["--to", "fixed-point", str(path), "-o", str(tmp_path / "o")]) == 2
    assert "dt" in capsys.readouterr().err
