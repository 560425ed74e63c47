"""`strl.train.train()` called as a library owns its run folder (issue 29 item 7): a second call into
a folder a running call holds is refused in one line, while the command, which holds the folder
already, enters it without a second lock."""

from __future__ import annotations

import threading
from dataclasses import replace
from pathlib import Path

import pytest

import strl.train as train_module
from strl.config import ModelConfig, TrainConfig
from strl.data import MazeDataset
from strl.errors import StrlError
from strl.locks import LOCK_NAME, FolderBusy, folder_lock

TC = TrainConfig(epochs=1, batch_size=8, max_steps=1, rollouts=1, rollout_t_max=10)


def _call(out: Path, model_cfg: ModelConfig, dataset: MazeDataset) -> train_module.TrainResult:
    return train_module.train(replace(model_cfg, max_len=100), dataset.config, TC, out, dataset=dataset,
                              progress=False, evaluate_at_end=False)


def test_a_second_library_call_into_a_held_run_folder_is_refused(tmp_path: Path, dataset: MazeDataset,
                                                                 model_cfg: ModelConfig,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    inside, release, calls = threading.Event(), threading.Event(), []
    real = train_module._train_epochs

    def first_waits(*args, **kwargs) -> None:  # noqa: ANN002, ANN003
        calls.append(threading.get_ident())
        if len(calls) == 1:  # the first call trains only once the second has been tried
            inside.set()
            assert release.wait(60)
        real(*args, **kwargs)

    monkeypatch.setattr(train_module, "_train_epochs", first_waits)
    out, errors = tmp_path / "run", []

    def first() -> None:
        try:
            _call(out, model_cfg, dataset)
        except BaseException as exc:  # noqa: BLE001 - reported by the main thread
            errors.append(exc)

    worker = threading.Thread(target=first)
    worker.start()
    try:
        assert inside.wait(60)
        with pytest.raises(FolderBusy) as err:
            _call(out, model_cfg, dataset)
    finally:
        release.set()
        worker.join(120)
    line = str(err.value)
    assert isinstance(err.value, StrlError) and "\n" not in line and str(out) in line and "in use" in line, line
    assert len(calls) == 1  # the second call trained nothing
    assert not errors and (out / "last.pt").exists()  # the first ran to its end
    with folder_lock(out):  # and let the folder go
        pass


def test_the_command_holding_the_folder_enters_it_once(tmp_path: Path, dataset: MazeDataset,
                                                       model_cfg: ModelConfig,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """strl-train holds the folder (strl.cli) and calls train(): no second lock, no refusal; the
    folder stays held while training (another thread is refused)."""
    seen: list[str] = []

    def probe(*args, **kwargs) -> None:  # noqa: ANN002, ANN003
        def other() -> None:
            try:
                with folder_lock(out, "run folder"):
                    seen.append("entered")
            except FolderBusy as exc:
                seen.append(str(exc))

        t = threading.Thread(target=other)
        t.start()
        t.join(30)

    monkeypatch.setattr(train_module, "_train_epochs", probe)
    out = tmp_path / "run"
    with folder_lock(out, "run folder"):
        _call(out, model_cfg, dataset)
        assert (out / LOCK_NAME).read_text().strip().isdigit()  # still held after train() returned
    assert len(seen) == 1 and "in use" in seen[0], seen
