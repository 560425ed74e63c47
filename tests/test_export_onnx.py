"""export.onnx: onnxruntime reproduces torch on the test split (logits within 1e-5, identical
argmax), the graph passes onnx.checker, the causal mask survives export, refusals exit 2."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from strl.checkpoint import load_checkpoint  # noqa: E402
from strl.export import onnx as eonnx  # noqa: E402
from strl.export.cli import main  # noqa: E402


@pytest.fixture(scope="module")
def ckpt(trained_run: Path):
    return load_checkpoint(trained_run / "best.pt")


@pytest.fixture(scope="module")
def data(ckpt) -> bytes:
    return eonnx.to_onnx_bytes(ckpt.build_model())


def test_checker_and_unrolled_micro_steps(ckpt, data: bytes) -> None:
    proto = onnx.load_from_string(data)
    onnx.checker.check_model(proto, full_check=True)
    assert [i.name for i in proto.graph.input] == list(eonnx.INPUT_NAMES)
    assert [o.name for o in proto.graph.output] == ["logits"]
    ops = [n.op_type for n in proto.graph.node]
    assert "Loop" not in ops and "Scan" not in ops  # micro-steps are unrolled, not a loop
    n_lif = 1 + 6 * ckpt.model_config.n_layers  # encode; q, k, v, o, lif1, lif2 per block
    assert ops.count("Greater") == n_lif * ckpt.model_config.t_steps  # one spike test per LIF per micro-step
    assert "Trilu" in ops and "Softmax" in ops


def test_onnxruntime_matches_torch_on_test_split(ckpt, data: bytes, dataset) -> None:
    result = eonnx.verify_onnx(data, ckpt.build_model(), dataset.split("test"), ckpt.normalization)
    assert result["verify_tokens"] > 0
    assert result["max_abs_logit_diff"] <= 1e-5
    assert result["argmax_agreement"] == 1.0 and result["verified"]


def test_exported_mask_is_causal(ckpt, data: bytes) -> None:
    sess = eonnx._session(data)
    rng = np.random.default_rng(0)
    b, s = 2, 9
    feeds = {"states": rng.normal(size=(b, s, 2)).astype(np.float32), "prev_actions": rng.integers(0, 5, (b, s)),
             "rtg": rng.normal(size=(b, s)).astype(np.float32), "timesteps": np.tile(np.arange(s), (b, 1)),
             "mask": np.ones((b, s), dtype=bool)}
    (before,) = sess.run(["logits"], feeds)
    feeds["states"][:, 5:] += 3.0
    feeds["prev_actions"][:, 5:] = 0
    (after,) = sess.run(["logits"], feeds)
    np.testing.assert_array_equal(before[:, :5], after[:, :5])  # positions before 5 cannot see the change
    assert not np.array_equal(before[:, 5:], after[:, 5:])
    with torch.no_grad():
        ref = ckpt.build_model()(*(torch.from_numpy(feeds[k]) for k in eonnx.INPUT_NAMES))
    np.testing.assert_allclose(after, ref.numpy(), atol=1e-5, rtol=0)


def test_cli_verify_and_refusals(trained_run: Path, tmp_path: Path,
                                 capsys: pytest.CaptureFixture[str], data_cfg) -> None:
    ck = str(trained_run / "best.pt")
    out = tmp_path / "m.onnx"
    cache = tmp_path / "cache"
    assert main(["--to", "onnx", ck, "-o", str(out), "--verify", "--cache-dir", str(cache), "--format", "json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["verified"] and summary["max_abs_logit_diff"] <= 1e-5 and out.stat().st_size == summary["bytes"]
    onnx.checker.check_model(onnx.load(str(out)))
    before = out.read_bytes()
    assert main(["--to", "onnx", ck, "-o", str(out)]) == 2
    assert "exists" in capsys.readouterr().err and out.read_bytes() == before
    (tmp_path / "junk.pt").write_bytes(b"\x00" * 64)
    assert main(["--to", "onnx", str(tmp_path / "junk.pt"), "-o", str(tmp_path / "j.onnx")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1 and not (tmp_path / "j.onnx").exists()
    (tmp_path / "f").write_text("")
    assert main(["--to", "onnx", ck, "-o", str(tmp_path / "f" / "m.onnx")]) == 2
    assert not list(tmp_path.rglob("*.tmp"))


def test_failed_verification_exits_1(trained_run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    real = eonnx.verify_onnx
    monkeypatch.setattr(eonnx, "verify_onnx", lambda *a, **k: {**real(*a, **k), "verified": False})
    code = main(["--to", "onnx", str(trained_run / "best.pt"), "-o", str(tmp_path / "m.onnx"), "--verify",
                 "--cache-dir", str(tmp_path / "cache")])
    assert code == 1 and "verification failed" in capsys.readouterr().err


def test_decision_transformer_exports_too(model_cfg) -> None:
    from dataclasses import replace

    from strl.dt import DecisionTransformer

    torch.manual_seed(0)
    dt = DecisionTransformer(replace(model_cfg, kind="dt")).eval()
    sess = eonnx._session(eonnx.to_onnx_bytes(dt))
    b, s = 2, 7
    feeds = {"states": torch.randn(b, s, 2), "prev_actions": torch.randint(0, 5, (b, s)), "rtg": torch.randn(b, s),
             "timesteps": torch.arange(s).expand(b, s).clone(), "mask": torch.ones(b, s, dtype=torch.bool)}
    feeds["mask"][1, 4:] = False
    (got,) = sess.run(["logits"], {k: v.numpy() for k, v in feeds.items()})
    with torch.no_grad():
        ref = dt(*(feeds[k] for k in eonnx.INPUT_NAMES))
    m = feeds["mask"]
    np.testing.assert_allclose(got[m.numpy()], ref[m].numpy(), atol=1e-5, rtol=0)


def test_file_describes_itself_and_refuses_a_long_sequence(trained_run: Path, tmp_path: Path) -> None:
    """Issue 16 item 4: the written file holds its config, normalisation, T_s, max_len and the source
    checkpoint's digest; a sequence over max_len is one clear line, not a broadcast error."""
    import hashlib

    from strl.errors import ConfigError

    out = tmp_path / "m.onnx"
    assert main(["--to", "onnx", str(trained_run / "best.pt"), "-o", str(out)]) == 0
    data = out.read_bytes()
    meta = eonnx.read_metadata(data)
    ckpt = load_checkpoint(trained_run / "best.pt")
    assert json.loads(meta["strl.model_config"])["d_model"] == ckpt.model_config.d_model
    assert json.loads(meta["strl.normalization"])["state_mean"] == list(ckpt.normalization.mean)
    assert (meta["strl.t_steps"] == str(ckpt.model_config.t_steps)
            and meta["strl.max_len"] == str(ckpt.model_config.max_len))
    assert meta["strl.checkpoint_sha256"] == hashlib.sha256((trained_run / "best.pt").read_bytes()).hexdigest()
    b, s = 1, ckpt.model_config.max_len
    ok = {"states": np.zeros((b, s, ckpt.model_config.state_dim), np.float32),
          "prev_actions": np.full((b, s), 4, np.int64),
          "rtg": np.zeros((b, s), np.float32), "timesteps": np.arange(s, dtype=np.int64)[None],
          "mask": np.ones((b, s), bool)}
    assert eonnx.run_onnx(data, ok).shape == (b, s, 4)
    long = {k: np.concatenate([v, v[:, :1]], axis=1) for k, v in ok.items()}
    with pytest.raises(ConfigError, match="exceeds the model's max_len"):
        eonnx.run_onnx(data, long)
