"""The physics backends: the registry's errors, and the "mujoco" backend against plain MuJoCo."""
import importlib.util

import mujoco
import numpy as np
import pytest
import torch

from torchrl_mmppo.envs.physics import BACKENDS, STATE_FIELDS, backend_class, make_physics
from torchrl_mmppo.envs.physics.mujoco import MujocoPhysics


def _start(walker, n, seed=0):
    """A batch of ``n`` humanoids standing 1.3 m up with random joint angles and velocities, and its rows."""
    rng = np.random.default_rng(seed)
    m = walker.model
    qpos = np.tile(np.array(m.qpos0), (n, 1))
    qpos[:, walker.root_qposadr[:3]] = [0.0, 0.0, 1.3]
    qpos[:, walker.joint_qposadr] = rng.uniform(-0.3, 0.3, (n, walker.num_joints))
    qvel = 0.3 * rng.standard_normal((n, m.nv))
    act = rng.uniform(-0.5, 0.5, (n, m.na))
    ctrl = rng.uniform(-1, 1, (n, m.nu))
    physics = make_physics("mujoco", walker, n, device="cpu", nthread=1)
    rows = [torch.from_numpy(x) for x in (qpos, qvel, act, ctrl)]
    physics.reset_envs(torch.arange(n), *rows)
    return physics, rows


def test_registry_errors_name_the_valid_choices(walker):
    with pytest.raises(ValueError, match=r"unknown physics backend 'bullet'; valid backends: \['mujoco', 'warp'\]"):
        make_physics("bullet", walker, 2, device="cpu")
    with pytest.raises(ValueError, match=r"runs on the CPU only, got device 'cuda:0'"):
        MujocoPhysics(walker, 2, device="cuda:0")
    assert sorted(BACKENDS) == ["mujoco", "warp"]
    if importlib.util.find_spec("mujoco_warp") is None:
        with pytest.raises(ImportError, match=r"pip install 'torchrl-mmppo\[gpu\]'"):
            backend_class("warp")


def test_state_tensors_are_views_of_the_batch(walker):
    physics, _ = _start(walker, 3)
    assert physics.dtype == torch.float64 and physics.device == torch.device("cpu")
    for field in STATE_FIELDS + ("xpos", "xquat", "xmat", "subtree_com", "actuator_force"):
        view = getattr(physics, field)
        bound = physics._batch.bind(field)
        assert view.data_ptr() == bound.ctypes.data, field  # the same memory, no copy
        assert tuple(view.shape) == bound.shape
    before = physics.xpos.clone()
    physics.step(physics.ctrl.clone())
    assert not torch.equal(physics.xpos, before)  # the batch rewrote the viewed outputs in place


def test_step_equals_plain_mujoco_from_the_same_state(walker):
    """One control step = 6 mj_step with the control held; the kinematics are those of the new state."""
    n = 3
    physics, (qpos, qvel, act, ctrl) = _start(walker, n)
    m = walker.model
    failed = physics.step(ctrl)
    assert not failed.any()
    for i in range(n):
        data = mujoco.MjData(m)
        data.qpos[:], data.qvel[:], data.act[:], data.ctrl[:] = qpos[i].numpy(), qvel[i].numpy(), act[i].numpy(), ctrl[i].numpy()
        mujoco.mj_forward(m, data)
        for _ in range(6):
            mujoco.mj_step(m, data)
        mujoco.mj_forward(m, data)
        np.testing.assert_array_equal(physics.qpos[i].numpy(), data.qpos)
        np.testing.assert_array_equal(physics.qvel[i].numpy(), data.qvel)
        np.testing.assert_array_equal(physics.act[i].numpy(), data.act)
        np.testing.assert_allclose(physics.xpos[i].numpy(), data.xpos, rtol=0, atol=1e-12)
        np.testing.assert_allclose(physics.xmat[i].numpy(), data.xmat, rtol=0, atol=1e-12)
        np.testing.assert_allclose(physics.subtree_com[i].numpy(), data.subtree_com, rtol=0, atol=1e-12)


def test_reset_envs_writes_only_those_envs(walker):
    physics, _ = _start(walker, 4)
    physics.step(physics.ctrl.clone())
    before = {f: getattr(physics, f).clone() for f in ("qpos", "qvel", "act", "ctrl", "qacc_warmstart", "xpos")}
    ids = torch.tensor([1, 3])
    qpos = physics.qpos[ids].clone()
    qpos[:, 2] += 0.5
    zeros = lambda x: torch.zeros_like(x[ids])  # noqa: E731
    physics.reset_envs(ids, qpos, zeros(physics.qvel), zeros(physics.act), zeros(physics.ctrl))
    keep = torch.tensor([0, 2])
    for field, value in before.items():
        assert torch.equal(getattr(physics, field)[keep], value[keep]), field
    assert torch.equal(physics.qpos[ids], qpos)
    assert (physics.qacc_warmstart[ids] == 0).all()  # cleared as mj_resetData does
    root = walker.root_body_id
    torch.testing.assert_close(physics.xpos[ids, root], qpos[:, :3], rtol=0, atol=1e-12)  # kinematics computed


def test_fixed_base_root_targets_and_failure_flags(walker):
    physics, _ = _start(walker, 3)
    s = physics.n_substeps
    pos = torch.zeros(s + 1, 3, 3, dtype=torch.float64)
    pos[..., 2] = torch.linspace(1.3, 1.5, s + 1)[:, None]
    quat = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64).expand(s + 1, 3, 4)
    failed = physics.step(physics.ctrl.clone(), (pos, quat))
    assert failed.tolist() == [False, False, False]
    torch.testing.assert_close(physics.qpos[:, :3], pos[-1], rtol=0, atol=0)
    assert (physics.qvel[:, :6] == 0).all()
    torch.testing.assert_close(physics.xpos[:, walker.root_body_id], pos[-1], rtol=0, atol=1e-12)
    physics.qvel[1] = 1e12  # an exploding state in env 1 only (MuJoCo resets it inside the step, with a warning)
    failed = physics.step(physics.ctrl.clone())
    assert failed.tolist() == [False, True, False]
    assert torch.isfinite(physics.qpos).all() and torch.isfinite(physics.qvel).all()
    assert not physics.step(physics.ctrl.clone()).any()  # the reset env steps on normally


def test_state_dict_replays_the_next_steps_bit_identically(walker):
    physics, _ = _start(walker, 3)
    rng = np.random.default_rng(1)
    controls = [torch.from_numpy(rng.uniform(-1, 1, (3, walker.model.nu))) for _ in range(8)]
    physics.step(controls[0])  # a non-zero warm start
    saved = physics.state_dict()
    assert set(saved) == set(STATE_FIELDS) and saved["qacc_warmstart"].abs().sum() > 0

    def run():
        out = []
        for c in controls[1:]:
            physics.step(c)
            out.append(torch.cat([physics.qpos, physics.qvel, physics.act, physics.xpos.flatten(1)], 1).clone())
        return torch.stack(out)

    first = run()
    physics.load_state_dict(saved)
    assert torch.equal(run(), first)
    with pytest.raises(ValueError, match=r"physics state 'qpos' has shape \(2, 63\), expected \(3, 63\)"):
        physics.load_state_dict({**saved, "qpos": saved["qpos"][:2]})
    with pytest.raises(KeyError, match="qacc_warmstart"):
        physics.load_state_dict({k: v for k, v in saved.items() if k != "qacc_warmstart"})


class _Float32Physics(MujocoPhysics):
    """The "mujoco" backend seen in float32 (as a GPU backend's state is): copies of its state after every call."""

    name = "float32-test"
    dtype = torch.float32
    _FIELDS = STATE_FIELDS + ("xpos", "xquat", "xmat", "subtree_com", "actuator_force")

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._views = {f: getattr(self, f) for f in self._FIELDS}
        self._publish()

    def _publish(self):
        for f, view in self._views.items():
            setattr(self, f, view.float())

    def _run(self, method, *args):
        for f, view in self._views.items():
            setattr(self, f, view)
        try:
            return method(*[a.double() if isinstance(a, torch.Tensor) and a.is_floating_point() else a for a in args])
        finally:
            self._publish()

    def reset_envs(self, ids, qpos, qvel, act, ctrl):
        return self._run(super().reset_envs, ids, qpos, qvel, act, ctrl)

    def step(self, ctrl, root_targets=None):
        targets = None if root_targets is None else tuple(t.double() for t in root_targets)
        return self._run(lambda c: super(_Float32Physics, self).step(c, targets), ctrl)


@pytest.mark.parametrize("fixed_base", [False, True])
def test_the_task_runs_in_the_backends_dtype(library, monkeypatch, fixed_base):
    """A float32 backend (as "warp" is) gives a float32 task whose outputs match the float64 task's."""
    import torchrl_mmppo.envs.physics as physics_module
    from torchrl_mmppo.envs.mimic_task import MimicTask

    monkeypatch.setattr(physics_module, "backend_class",
                        lambda name: _Float32Physics if name == "float32-test" else backend_class(name))
    tasks = [MimicTask(num_envs=3, motion_library=library, seed=0, nthread=1, fixed_base=fixed_base, backend=b)
             for b in ("mujoco", "float32-test")]
    assert tasks[1].dtype == torch.float32 and tasks[1].reference.table.dtype == torch.float32
    starts = dict(clip_index=[2, 8, 20], frame_index=[0, 5, 9], ref_mask=True)
    outs = [t.reset(**starts) for t in tasks]
    for _ in range(3):
        action = tasks[0].reference_action()
        assert tasks[1].reference_action().dtype == torch.float32
        steps = [t.step(action.to(t.dtype)) for t in tasks]
        outs = [s[0] for s in steps]
        torch.testing.assert_close(steps[1][1], steps[0][1].float(), atol=1e-4, rtol=0)  # reward
    for key, value in outs[0].items():
        other = outs[1][key]
        assert other.dtype == value.dtype, key
        if value.is_floating_point():
            torch.testing.assert_close(other, value, atol=2e-3, rtol=0, msg=lambda m, k=key: f"{k}: {m}")
        else:
            assert torch.equal(other, value), key
