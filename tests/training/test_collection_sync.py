"""The trainer's collection loop (collector + env + transforms + policy) reads nothing back per step on a device.

:class:`~torchrl_mmppo.envs.host_sync.HostSyncRecorder` records, on the CPU, every op that would
synchronise the host with a GPU. The env's task is forced ``sync_free`` (its default on any device but
the CPU), which also switches the collector's env to the masked auto-reset
(:class:`~torchrl_mmppo.training.collector.MaskedAutoResetEnv`). One collected batch with several
episodes ending must record no per-step call; the one read per batch is the deferred reset check.
"""
import collections

import pytest
import torch

from tests.training.conftest import tiny_config
from torchrl_mmppo.envs.host_sync import HostSyncRecorder
from torchrl_mmppo.training import StageTrainer
from torchrl_mmppo.transforms.normalize import normalizer_moments

STEPS = 16
ONCE_PER_BATCH = "training/collector.py"  # MaskedAutoResetEnv.check_resets
# the mujoco (CPU-only) backend's reset_masked picks the ids on the host; warp's is a kernel
MUJOCO_HOST_RESET = "envs/physics/base.py"


def _trainer(tmp_path, backend="mujoco", threshold=0.1):
    cfg = tiny_config("env.num_envs=8", f"ppo.steps_per_env={STEPS}", f"env.termination_error_threshold={threshold}",
                      f"env.backend={backend}")
    trainer = StageTrainer(cfg, 1, tmp_path / "stage1")
    trainer.base_env.task.sync_free = True
    return trainer


def _per_step_calls(trainer):
    next(trainer._batches)  # the first batch holds the initial reset's one-off reads
    with HostSyncRecorder() as rec:
        batch = next(trainer._batches)
    assert int(batch["next", "done"].sum()) >= 2, "the check needs episodes that end inside the batch"
    once = [c for c in rec.calls if ONCE_PER_BATCH in c[1]]
    assert len(once) == 1, rec.calls
    return [c for c in rec.calls if ONCE_PER_BATCH not in c[1]]


@pytest.mark.parametrize("backend", ["mujoco", "warp"])
def test_collection_has_no_per_step_host_sync(tmp_path, backend):
    """0 per step (was 5.9 per step on main); on mujoco only its CPU-only backend's host-side reset ids remain."""
    if backend == "warp":
        pytest.importorskip("mujoco_warp", reason="MuJoCo Warp missing: pip install 'torchrl-mmppo[gpu]'")
    trainer = _trainer(tmp_path, backend)
    try:
        calls = _per_step_calls(trainer)
    finally:
        trainer.close()
    if backend == "mujoco":
        calls = [c for c in calls if MUJOCO_HOST_RESET not in c[1]]
    assert calls == [], collections.Counter(calls).most_common()


def test_recorder_sees_torchrl_auto_reset(tmp_path):
    """With the masked auto-reset off (TorchRL's maybe_reset), the same batch records its per-step reads."""
    trainer = _trainer(tmp_path)
    trainer.collector.env.masked = False
    try:
        next(trainer._batches)
        with HostSyncRecorder() as rec:
            next(trainer._batches)
    finally:
        trainer.close()
    where = collections.Counter(w.split(":")[0] for _, w in rec.calls)
    assert where["torchrl/envs/common.py"] >= 2 * STEPS, where  # any_done, maybe_reset


def _batch(trainer):
    try:
        return next(trainer._batches), normalizer_moments(trainer.vecnorm).clone()
    finally:
        trainer.close()


def test_masked_reset_without_dones_changes_nothing(tmp_path):
    """Until an episode ends, resetting every step by an all-False mask gives TorchRL's batch exactly.

    One trainer after the other: each seeds the global RNG (the policy's sampling) when it is built.
    After the first end the two differ by design: the masked reset draws starts on every step.
    """
    batch_a, moments_a = _batch(_trainer(tmp_path / "a", threshold=100.0))
    b = _trainer(tmp_path / "b", threshold=100.0)
    b.collector.env.masked = False
    batch_b, moments_b = _batch(b)
    done = batch_a["next", "done"].flatten(0, 0).any(0).flatten()  # [T]: some env ended at step t
    first = int(done.nonzero()[0]) if done.any() else STEPS - 1
    assert first >= 4, first
    assert set(batch_a.keys(True, True)) == set(batch_b.keys(True, True))
    for key in batch_a.keys(True, True):
        assert torch.equal(batch_a[key][:, : first + 1], batch_b[key][:, : first + 1]), key
    if not done.any():
        assert all(torch.equal(moments_a[k], moments_b[k]) for k in moments_a.keys(True, True))


def test_done_after_reset_is_raised_once_per_batch(tmp_path):
    """TorchRL's "done after reset" check, deferred to a device flag, raises where the batch ends."""
    trainer = _trainer(tmp_path)
    try:
        env = trainer.collector.env
        next(trainer._batches)
        env._done_after_reset = torch.tensor(True)
        with pytest.raises(RuntimeError, match="done entry was True right after its reset"):
            env.check_resets()
        env.check_resets()  # cleared by the read
    finally:
        trainer.close()


def test_carrier_with_trajectory_ids_loads(tmp_path):
    """A checkpoint's collection state saved with trajectory ids (before track_traj_ids=False) still loads."""
    trainer = _trainer(tmp_path)
    try:
        state = trainer._collection_state()
        assert "collector" not in state["carrier"]
        state["carrier"]["collector"] = {"traj_ids": torch.arange(8)}
        trainer._load_collection_state(state)
        assert "collector" not in trainer.collector._carrier.keys()
        next(trainer._batches)
    finally:
        trainer.close()
