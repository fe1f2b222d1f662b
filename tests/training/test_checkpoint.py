import random

import numpy as np
import pytest
import torch

from torchrl_mmppo.training.checkpoint import (
    CheckpointError,
    CheckpointManager,
    atomic_torch_save,
    rng_state,
    set_rng_state,
)


def test_keeps_last_n_in_order(tmp_path):
    mgr = CheckpointManager(tmp_path, keep=2)
    for it in (1, 5, 10):
        mgr.save({"iteration": it, "w": torch.full((3,), float(it))}, it)
    assert [p.name for p in mgr.list()] == ["ckpt_00000005.pt", "ckpt_00000010.pt"]
    state = mgr.load_latest()
    assert state["iteration"] == 10 and torch.equal(state["w"], torch.full((3,), 10.0))


def test_interrupted_write_leaves_previous_checkpoint(tmp_path, monkeypatch):
    mgr = CheckpointManager(tmp_path, keep=3)
    mgr.save({"iteration": 1}, 1)

    def dies(*args, **kwargs):
        raise KeyboardInterrupt  # a kill in the middle of torch.save

    monkeypatch.setattr(torch, "save", dies)
    with pytest.raises(KeyboardInterrupt):
        mgr.save({"iteration": 2}, 2)
    monkeypatch.undo()
    assert [p.name for p in mgr.list()] == ["ckpt_00000001.pt"]
    assert not list(tmp_path.glob(".*tmp")), "the temporary file must be removed"
    assert mgr.load_latest()["iteration"] == 1


def test_stale_temp_files_are_ignored(tmp_path):
    (tmp_path / ".ckpt_00000009.pt.abc.tmp").write_bytes(b"half a file")
    mgr = CheckpointManager(tmp_path)
    assert mgr.latest() is None
    mgr.save({"iteration": 3}, 3)
    assert [p.name for p in mgr.list()] == ["ckpt_00000003.pt"]
    assert not list(tmp_path.glob(".*.tmp"))


def test_corrupt_checkpoint_raises_clear_error(tmp_path):
    mgr = CheckpointManager(tmp_path)
    mgr.save({"iteration": 1}, 1)
    path = mgr.save({"iteration": 2, "w": torch.randn(1000)}, 2)
    path.write_bytes(path.read_bytes()[:200])  # truncated
    with pytest.raises(CheckpointError, match=r"ckpt_00000002.pt' is corrupt or truncated.*ckpt_00000001.pt"):
        mgr.load_latest()
    atomic_torch_save({"not": "a checkpoint"}, tmp_path / "ckpt_00000003.pt")
    with pytest.raises(CheckpointError, match="not a training checkpoint"):
        mgr.load_latest()
    with pytest.raises(CheckpointError, match="no checkpoint"):
        CheckpointManager(tmp_path / "empty").load_latest()


def test_rng_state_round_trip():
    state = rng_state()
    a = (random.random(), float(np.random.rand()), float(torch.rand(())))
    random.seed(1), np.random.seed(1), torch.manual_seed(1)
    set_rng_state(state)
    assert (random.random(), float(np.random.rand()), float(torch.rand(()))) == a
