"""The env's step path reads nothing back from the device where the env runs on one (``MimicTask.sync_free``).

A host synchronisation cannot be observed on the CPU by timing, so :class:`torchrl_mmppo.envs.host_sync.HostSyncRecorder`
records every call of the torch operations that synchronise on a GPU (value reads, data-dependent
shapes, host copies). The tests force ``sync_free=True`` (the default on any device but the CPU) and
check that a control step, the wrapper's TorchRL step and a random partial reset record none; that
the recorder does fail on the CPU path, which keeps its host checks; and that the device path's
deferred non-finite-action error and masked resets behave like the host path's.
"""
import pytest
import torch

from torchrl_mmppo.envs.host_sync import HostSyncRecorder
from torchrl_mmppo.envs.humanoid_mimic import HumanoidMimicEnv

N = 4


def _env(library, backend="mujoco", **kwargs):
    return HumanoidMimicEnv(num_envs=N, motion_library=library, nthread=1, seed=0, backend=backend, **kwargs)


def _step_td(env, td, action):
    td = td.clone()
    td["action"] = action
    return env.step(td)


def test_recorder_catches_the_host_path(library):
    """On the CPU default (sync_free=False) the step's non-finite check and a partial reset's ids are host reads."""
    env = _env(library)
    assert not env.task.sync_free
    td = env.reset()
    with HostSyncRecorder() as rec:
        _step_td(env, td, torch.zeros(N, 56))
    assert any("_local_scalar_dense" in op for op, _ in rec.calls), rec.calls
    mask = td.clone().set("_reset", torch.tensor([[True], [False], [True], [False]]))
    with HostSyncRecorder() as rec:
        env._reset(mask)
    assert any("nonzero" in op for op, _ in rec.calls), rec.calls


def test_step_is_sync_free(library):
    """TorchRL's env.step (GymLikeEnv._step, read_done, the task's step) with sync_free: no host read, no host copy."""
    env = _env(library)
    env.task.sync_free = True
    td = env.reset()
    action = torch.zeros(N, 56)
    action[2, 7] = float("nan")
    with HostSyncRecorder() as rec:
        for _ in range(3):
            td = _step_td(env, td, action)
            td = td.get("next").clone()
    assert rec.calls == [], rec.calls


def test_deferred_nonfinite_actions(library):
    """sync_free: non-finite rows are flagged, held and terminated; read_flags raises naming them, once."""
    env = _env(library)
    env.task.sync_free = True
    td = env.reset()
    prev = env.task.prev_action.clone()
    action = torch.full((N, 56), 0.1)
    action[1, 0] = float("nan")
    action[3, 5] = float("inf")
    out = _step_td(env, td, action)
    assert out["next", "terminated"].flatten().tolist() == [False, True, False, True]
    assert torch.isfinite(env.task.physics.qpos).all()
    torch.testing.assert_close(env.task.prev_action[[1, 3]], prev[[1, 3]], rtol=0, atol=0)  # held the last action
    with pytest.raises(ValueError, match=r"non-finite actions for env indices \[1, 3\]"):
        env.read_flags()
    assert env.read_flags() == {}  # the flags were cleared by the read


def test_nonfinite_actions_raise_at_once_on_cpu(library):
    """The CPU default keeps the immediate error naming the env indices, before anything is stepped."""
    env = _env(library)
    td = env.reset()
    qpos = env.task.physics.qpos.clone()
    action = torch.zeros(N, 56)
    action[2, 1] = float("nan")
    with pytest.raises(ValueError, match=r"non-finite actions for env indices \[2\]"):
        _step_td(env, td, action)
    torch.testing.assert_close(env.task.physics.qpos, qpos, rtol=0, atol=0)


def test_masked_reset_matches_chosen_starts(library):
    """A sync-free random partial reset equals the host path's reset of the same envs at the same starts.

    Env A resets envs 0 and 2 through the mask path (a start drawn for every env, applied where the
    mask is True); env B, in the same state, resets the same envs through the host path at the starts
    A drew. Observations and physics state then agree exactly: the same float64 formulas row by row
    (the row subset the host path computes does not change a row's arithmetic), and the other envs
    keep their rows untouched. One step later they still agree exactly.
    """
    a, b = _env(library), _env(library)
    a.task.sync_free = True
    td = a.reset()
    b.reset()
    for _ in range(2):
        td = _step_td(a, td, torch.full((N, 56), 0.2)).get("next").clone()
        _step_td(b, td, torch.full((N, 56), 0.2))
    mask = torch.tensor([True, False, True, False])
    before = {k: v.clone() for k, v in a.task._last_obs.items()}
    obs_a = a._reset(td.clone().set("_reset", mask[:, None]))
    reset = mask.nonzero().flatten()
    obs_b = b._reset(td.clone().set("_reset", mask[:, None]), clip_index=a.task.clip[reset],
                     frame_index=a.task.frame[reset], ref_mask=a.task.ref_mask[reset])
    assert set(obs_a.keys(True, True)) == set(obs_b.keys(True, True))
    for key in obs_a.keys(True, True):
        torch.testing.assert_close(obs_a[key], obs_b[key], rtol=0, atol=0, msg=f"{key} differs")
    for key in ("qpos", "qvel", "act", "ctrl", "qacc_warmstart"):
        torch.testing.assert_close(getattr(a.physics, key), getattr(b.physics, key), rtol=0, atol=0)
    kept = ~mask
    for key, value in before.items():
        if key[0] != "observation":
            torch.testing.assert_close(a.task._last_obs[key][kept], value[kept], rtol=0, atol=0)
    out_a = _step_td(a, obs_a, torch.full((N, 56), -0.1))
    out_b = _step_td(b, obs_b, torch.full((N, 56), -0.1))
    for key in out_a.keys(True, True):
        torch.testing.assert_close(out_a[key], out_b[key], rtol=0, atol=0, msg=f"{key} differs after a step")


def test_masked_reset_with_history(library):
    """history > 1: the reset envs' buffers hold their first observation H times, the others' are unchanged."""
    env = _env(library, history=3)
    env.task.sync_free = True
    td = env.reset()
    td = _step_td(env, td, torch.full((N, 56), 0.3)).get("next").clone()
    buf = {t: env.task._history[t].clone() for t in env.task._history}
    mask = torch.tensor([False, True, False, True])
    obs = env._reset(td.clone().set("_reset", mask[:, None]))
    for term, old in buf.items():
        new = obs["observation", term]
        torch.testing.assert_close(new[~mask], old[~mask], rtol=0, atol=0)
        first = obs["privileged", term][mask]
        torch.testing.assert_close(new[mask], first[:, None].expand(-1, 3, -1), rtol=0, atol=0)


@pytest.fixture(scope="module")
def warp_env(library):
    pytest.importorskip("mujoco_warp", reason="MuJoCo Warp missing: pip install 'torchrl-mmppo[gpu]'")
    env = _env(library, backend="warp", device="cpu", termination_error_threshold=0.05)
    env.task.sync_free = True
    return env


def test_warp_step_and_reset_are_sync_free(warp_env):
    """The warp backend's step and masked reset (WarpPhysics.reset_masked) with sync_free: no host read."""
    env = warp_env
    td = env.reset()
    mask = torch.tensor([[True], [False], [False], [True]])
    with HostSyncRecorder() as rec:
        for _ in range(2):
            td = _step_td(env, td, torch.zeros(N, 56)).get("next").clone()
            td = env._reset(td.clone().set("_reset", mask))
    assert rec.calls == [], rec.calls
    assert env.read_flags() == {"physics/buffer_overflows": 0.0}


@pytest.mark.parametrize("backend", ["mujoco", "warp"])
def test_assisted_step_is_sync_free(library, backend):
    """The root assist on: a step, and a new scale between steps, with sync_free record no host read."""
    if backend == "warp":
        pytest.importorskip("mujoco_warp", reason="MuJoCo Warp missing: pip install 'torchrl-mmppo[gpu]'")
    env = _env(library, backend=backend, device="cpu", root_assist_scale=1.0)
    env.task.sync_free = True
    td = env.reset()
    with HostSyncRecorder() as rec:
        for scale in (1.0, 0.5):
            env.root_assist_scale = scale
            td = _step_td(env, td, torch.zeros(N, 56)).get("next").clone()
    assert rec.calls == [], rec.calls
    assert float(env.physics.xfrc_applied.abs().max()) == 0.0


def test_warp_reset_masked_touches_only_the_mask(warp_env):
    """WarpPhysics.reset_masked writes the masked worlds; the others keep their state and kinematics bit for bit.

    The env is reset first so that every world's kinematics come from warp's float32 forward pass,
    which reset_masked reruns for every world: the untouched worlds then recompute identical values.
    A never-reset env still holds ``mujoco_warp.put_data``'s kinematics (MuJoCo C's float64
    ``mj_kinematics`` rounded to float32), which the float32 recompute differs from by an ulp.
    """
    warp_env.reset()
    p = warp_env.physics
    before = {k: getattr(p, k).clone() for k in ("qpos", "qvel", "act", "xpos")}
    mask = torch.tensor([False, True, True, False])
    new_qpos = p.qpos.clone()
    new_qpos[:, 2] += 0.25
    p.reset_masked(mask, new_qpos, torch.zeros_like(p.qvel), p.act.clone(), p.ctrl.clone())
    for k, v in before.items():
        torch.testing.assert_close(getattr(p, k)[~mask], v[~mask], rtol=0, atol=0)
    torch.testing.assert_close(p.qpos[mask], new_qpos[mask], rtol=0, atol=0)
    assert float(p.qvel[mask].abs().max()) == 0.0
    root = warp_env.task.walker.root_body_id
    torch.testing.assert_close(p.xpos[mask, root], p.qpos[mask, :3], rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="mask must be a bool tensor"):
        p.reset_masked(mask.long(), new_qpos, p.qvel, p.act, p.ctrl)


def test_masked_reset_draws_by_start_weights(library):
    """The device path's inverse-CDF draw follows start_weights: only starts with a positive weight occur."""
    env = _env(library)
    env.task.sync_free = True
    td = env.reset()
    w = torch.zeros(len(env.start_weights), dtype=torch.float64)
    offsets, counts = env.start_offsets, env.num_start_frames
    last = len(counts) - 1
    allowed = {(3, 7), (9, 0), (last, int(counts[last]) - 1)}  # the table's last start included, its first not
    for c, f in allowed:
        w[int(offsets[c]) + f] = 1.0
    assert w[0] == 0.0 and w[-1] == 1.0
    env.start_weights = w
    seen = set()
    for _ in range(20):
        td = env._reset(td.clone().set("_reset", torch.ones(N, 1, dtype=torch.bool)))
        seen |= set(zip(td["clip_index"].tolist(), td["frame_index"].tolist()))
    assert seen == allowed
