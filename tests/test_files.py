"""strl.files: the one atomic write (temp file beside the target, fsync, rename, usual mode)."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from strl.files import atomic_path, atomic_write, write_json, write_text


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_writes_with_the_mode_open_would_give(tmp_path: Path) -> None:
    old = os.umask(0o022)
    try:
        write_text(tmp_path / "a.txt", "hello")
        (tmp_path / "b.txt").write_text("hello")
    finally:
        os.umask(old)
    assert (tmp_path / "a.txt").read_text() == "hello"
    assert _mode(tmp_path / "a.txt") == _mode(tmp_path / "b.txt") == 0o644  # not mkstemp's 0600


def test_failed_write_leaves_the_target_and_no_temp_file(tmp_path: Path) -> None:
    target = tmp_path / "x.json"
    write_json(target, {"a": 1})

    def boom(fh) -> None:
        fh.write(b"half")
        raise RuntimeError("killed mid-write")

    with pytest.raises(RuntimeError):
        atomic_write(target, boom)
    assert target.read_text() == '{\n  "a": 1\n}\n' and sorted(p.name for p in tmp_path.iterdir()) == ["x.json"]


def test_atomic_path_renames_only_on_success(tmp_path: Path) -> None:
    target = tmp_path / "sub" / "f.bin"
    with atomic_path(target) as tmp:
        assert tmp.parent == target.parent and tmp.name.startswith(".f.bin.")
        tmp.write_bytes(b"data")
        assert not target.exists()
    assert target.read_bytes() == b"data"
    with pytest.raises(KeyError), atomic_path(target) as tmp:
        tmp.write_bytes(b"other")
        raise KeyError("no")
    assert target.read_bytes() == b"data" and len(list(target.parent.iterdir())) == 1


def test_every_writer_uses_the_one_atomic_write() -> None:
    """No module outside strl/files.py makes its own temp file or renames one into place."""
    root = Path(__file__).resolve().parents[1]
    offenders = []
    for pkg in ("strl", "energy", "export", "reports", "benchmarks"):
        for path in (root / pkg).rglob("*.py"):
            text = path.read_text()
            if path.name != "files.py" and any(
                    s in text for s in ("mkstemp", "os.replace(", ".replace(path)", "NamedTemporaryFile(")):
                offenders.append(str(path.relative_to(root)))
    assert not offenders, offenders


def test_a_write_under_root_refuses_a_folder_that_links_out(tmp_path: Path) -> None:
    """root=: the target's folder, links resolved, must stay under root (issue 29); nothing is written
    outside, no folder made there, and a link that stays inside is followed."""
    from strl.errors import StrlError
    from strl.files import check_inside

    root, outside = tmp_path / "root", tmp_path / "outside"
    root.mkdir()
    outside.mkdir()
    (root / "out").symlink_to(outside, target_is_directory=True)
    for write in (lambda p: write_text(p, "x", root=root), lambda p: write_json(p, {}, root=root),
                  lambda p: atomic_write(p, lambda fh: fh.write(b"x"), root=root)):
        with pytest.raises(StrlError, match="outside"):
            write(root / "out" / "sub" / "f.txt")
    assert list(outside.iterdir()) == []
    with pytest.raises(StrlError, match="outside"), atomic_path(root / ".." / "escaped.txt", root=root) as tmp:
        tmp.write_text("no")
    assert not (tmp_path / "escaped.txt").exists()
    (root / "real").mkdir()
    (root / "inside").symlink_to(root / "real", target_is_directory=True)
    write_text(root / "inside" / "f.txt", "ok", root=root)
    assert (root / "real" / "f.txt").read_text() == "ok"
    link = root / "to-outside-file"
    link.symlink_to(outside / "target.txt")
    write_text(link, "replaced", root=root)  # the rename replaces the link itself, never follows it
    assert not (outside / "target.txt").exists() and link.read_text() == "replaced" and not link.is_symlink()
    assert check_inside(root / "a" / "b.txt", root) == root / "a" / "b.txt"


def test_write_hdf5_builds_in_memory_and_a_failed_write_is_an_oserror(tmp_path: Path,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """The HDF5 library writes into memory only; the one plain write carries a full disk as an OSError."""
    import builtins

    import h5py
    import numpy as np

    from strl.files import write_hdf5

    def build(buf) -> None:
        assert not isinstance(buf, (str, Path))  # libhdf5 never gets a path
        with h5py.File(buf, "w") as f:
            f.create_dataset("x", data=np.arange(5), compression="gzip")

    write_hdf5(tmp_path / "a.h5", build)
    with h5py.File(tmp_path / "a.h5", "r") as f:
        assert list(f["x"][()]) == [0, 1, 2, 3, 4]
    real_open = builtins.open

    class Full:
        def __init__(self, fh):
            self.fh = fh

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

        def write(self, data):
            raise OSError(28, "No space left on device")

    monkeypatch.setattr(builtins, "open", lambda p, mode="r", *a, **k: Full(real_open(p, mode, *a, **k))
                        if "w" in mode and str(p).endswith("b.h5") else real_open(p, mode, *a, **k))
    with pytest.raises(OSError, match="No space"):
        write_hdf5(tmp_path / "b.h5", build)
