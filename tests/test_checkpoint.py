from __future__ import annotations

import pickle
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from strl.checkpoint import FORMAT_VERSION, CheckpointError, load_checkpoint


class _Evil:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_roundtrip(trained_run: Path) -> None:
    ckpt = load_checkpoint(trained_run / "best.pt")
    assert ckpt.kind == "strl" and ckpt.model_config.d_model == 16
    assert set(ckpt.metrics) >= {"history", "test", "closed_loop"}
    model = ckpt.build_model()
    assert not model.training
    blob = torch.load(trained_run / "best.pt", weights_only=True)
    assert blob["format_version"] == FORMAT_VERSION


def test_random_file_refused(tmp_path: Path) -> None:
    bad = tmp_path / "random.pt"
    bad.write_bytes(bytes(range(256)) * 10)
    with pytest.raises(CheckpointError, match="not a strl checkpoint"):
        load_checkpoint(bad)


def test_truncated_refused(trained_run: Path, tmp_path: Path) -> None:
    data = (trained_run / "best.pt").read_bytes()
    cut = tmp_path / "cut.pt"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="not a strl checkpoint"):
        load_checkpoint(cut)


def test_code_running_pickle_refused_and_runs_nothing(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    torch.save({"format_version": 1, "payload": _Evil(marker)}, evil)
    with pytest.raises(CheckpointError):
        load_checkpoint(evil)
    assert not marker.exists()
    with evil.open("wb") as fh:  # a plain pickle, not a torch zip file
        pickle.dump(_Evil(marker), fh)
    with pytest.raises(CheckpointError):
        load_checkpoint(evil)
    assert not marker.exists()


def test_foreign_dict_and_version_refused(trained_run: Path, tmp_path: Path) -> None:
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(CheckpointError, match="missing keys"):
        load_checkpoint(other)
    blob = torch.load(trained_run / "best.pt", weights_only=True)
    blob["format_version"] = 99
    torch.save(blob, other)
    with pytest.raises(CheckpointError, match="format 99"):
        load_checkpoint(other)
    blob["format_version"] = FORMAT_VERSION
    blob["state_dict"] = {"nope": torch.zeros(1)}
    torch.save(blob, other)
    with pytest.raises(CheckpointError, match="invalid checkpoint contents"):
        load_checkpoint(other)


def test_missing_and_directory_refused(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="no such file"):
        load_checkpoint(tmp_path / "absent.pt")
    with pytest.raises(CheckpointError, match="not a file"):
        load_checkpoint(tmp_path)


def test_loading_runs_nothing_in_a_subprocess(tmp_path: Path) -> None:
    """The CLI path: strl-eval on a code-running pickle exits 2 with one line and no side effect."""
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    with evil.open("wb") as fh:
        pickle.dump(_Evil(marker), fh)
    proc = subprocess.run([str(Path(sys.executable).with_name("strl-eval")), str(evil)], capture_output=True, text=True)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "not a strl checkpoint" in proc.stderr
    assert not marker.exists()
    # in our words: no torch advice on how the file "can still be loaded", no terminal colour codes
    assert ("nothing was run" in proc.stderr and "still be loaded" not in proc.stderr.lower()
            and "\x1b[" not in proc.stderr)


def _onnx_bytes() -> bytes:
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])
    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g", [x],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])
    return helper.make_model(graph, producer_name="pytorch").SerializeToString()


def _hdf5(path: Path) -> None:
    import h5py
    import numpy as np

    with h5py.File(path, "w") as f:
        f["x"] = np.arange(3)


def _npz(path: Path) -> None:
    import numpy as np

    with path.open("wb") as fh:
        np.savez(fh, x=np.arange(3))


FOREIGN = {  # a file given as a checkpoint by mistake -> what the refusal calls it
    "text": (lambda p: p.write_text("python -m strl.demo\n" * 3), "looks like text"),
    "json": (lambda p: p.write_text('{"tokens": 3}\n'), "looks like JSON text"),
    "onnx": (lambda p: p.write_bytes(_onnx_bytes()), "looks like ONNX"),
    "hdf5": (_hdf5, "looks like HDF5"),
    "npz": (_npz, "looks like a NumPy .npz archive"),
    "empty": (lambda p: p.write_bytes(b""), "looks like an empty file"),
    "random": (lambda p: p.write_bytes(bytes(range(256)) * 10), "binary data of no format known here"),
}


@pytest.mark.parametrize("kind", list(FOREIGN))
def test_a_file_of_another_kind_is_named_for_what_it_is(kind: str, tmp_path: Path) -> None:
    """Issue 28 item 9: a text, ONNX or HDF5 file given as a checkpoint was refused as holding
    "Python objects beyond tensors"; it is now called what it looks like, and only a pickle that
    needs code gets that sentence."""
    write, said = FOREIGN[kind]
    path = tmp_path / "given.pt"
    write(path)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path)
    text = str(err.value)
    assert "not a strl checkpoint (not a PyTorch checkpoint at all: it " in text and said in text, text
    assert "beyond tensors" not in text and len(text.splitlines()) == 1


def test_a_pickle_with_code_still_says_so(tmp_path: Path) -> None:
    evil = tmp_path / "evil.pt"
    with evil.open("wb") as fh:
        pickle.dump(_Evil(tmp_path / "pwned"), fh)
    with pytest.raises(CheckpointError, match="beyond tensors") as err:
        load_checkpoint(evil)
    assert "not a PyTorch checkpoint" not in str(err.value) and not (tmp_path / "pwned").exists()
