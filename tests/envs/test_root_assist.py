"""The assisted floating base (``torchrl_mmppo.envs.root_assist``) on the ``"mujoco"`` backend.

Scale 0 is the env without the assist, bit for bit; the wrench has its hand-computed value for a
planted state (and half of it at scale 0.5); the backend applies exactly that wrench to the root
body before a substep (MuJoCo C stepping the same state with that ``xfrc_applied``); with the assist
a zero-residual policy survives its clips where it falls without; bad arguments raise; the scale is
part of the exact collection state. The warp backend's parity is in ``test_warp_env.py`` and
``test_warp_physics.py``.
"""
import math

import mujoco
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import step_mdp

from torchrl_mmppo.envs.humanoid_mimic import HumanoidMimicEnv
from torchrl_mmppo.envs.mimic_task import MimicTask
from torchrl_mmppo.envs.physics.mujoco import MujocoPhysics
from torchrl_mmppo.envs.quaternion import quat_conj, quat_mul, quat_rotate_inv
from torchrl_mmppo.envs.root_assist import root_assist_wrench
from torchrl_mmppo.transforms import ReferenceResidualAction

torch.set_num_threads(1)

GAINS = (100.0, 10.0, 50.0, 5.0)
# planted error and velocities: position error (p_ref - p), world linear velocity, rotation error about
# world z, world angular velocity; the wrench by hand: force = 100 * dp - 10 * v, torque = 50 * rot - 5 * w
DP, V, ANGLE, W = (0.1, -0.2, 0.05), (0.3, 0.0, -0.1), 0.2, (0.0, 0.4, 0.0)
EXPECTED = (10.0 - 3.0, -20.0 - 0.0, 5.0 + 1.0, 0.0 - 0.0, 0.0 - 2.0, 10.0 - 0.0)


def _task(library, **kwargs):
    return MimicTask(num_envs=2, motion_library=library, nthread=1, seed=0, **kwargs)


def _plant(task):
    """Start both envs at clip 3 frame 10, then move the root off the reference by DP, ANGLE and give it V, W."""
    task.reset(clip_index=3, frame_index=10)
    pos, quat = (x[0] for x in task._root_targets())
    rz = torch.tensor([math.cos(ANGLE / 2), 0.0, 0.0, math.sin(ANGLE / 2)], dtype=torch.float64)
    q = quat_mul(quat_conj(rz).expand_as(quat), quat)  # so that q_ref * conj(q) = rz
    qpos, qvel = task.physics.qpos.clone(), task.physics.qvel.clone()
    qpos[:, :3], qpos[:, 3:7] = pos - torch.tensor(DP, dtype=torch.float64), q
    qvel[:, :3] = torch.tensor(V, dtype=torch.float64)
    qvel[:, 3:6] = quat_rotate_inv(q, torch.tensor(W, dtype=torch.float64).expand(2, 3))  # the root frame's
    task.set_state(qpos, qvel)
    return qpos, qvel


def test_scale_zero_is_the_env_without_the_assist(library):
    """Gains given and the scale 0 (also after being set above 0): every observation, reward and qpos equal."""
    plain = HumanoidMimicEnv(num_envs=3, motion_library=library, nthread=1, seed=0)
    off = HumanoidMimicEnv(num_envs=3, motion_library=library, nthread=1, seed=0, root_assist_gains=(5e3, 500, 900, 20))
    off.root_assist_scale = 0.7
    off.root_assist_scale = 0.0
    noise = torch.Generator().manual_seed(0)
    tds = [plain.reset(), off.reset()]
    for _ in range(12):
        action = plain.reference_action() + 0.3 * torch.randn(3, 56, generator=noise)
        outs = [env.step(td.set("action", action)) for env, td in zip((plain, off), tds)]
        assert (outs[0] == outs[1]).all(), "the env with the assist at scale 0 differs"
        torch.testing.assert_close(off.physics.qpos, plain.physics.qpos, rtol=0, atol=0)
        assert float(off.physics.xfrc_applied.abs().max()) == 0.0
        tds = [step_mdp(o) for o in outs]


def test_wrench_has_the_hand_computed_value():
    """Planted errors against a reference at rest, then one moving at 2 m/s along y and turning at 3 rad/s about x."""
    rz = [math.cos(ANGLE / 2), 0.0, 0.0, math.sin(ANGLE / 2)]
    q = quat_conj(torch.tensor([rz], dtype=torch.float64))  # q_ref = identity, so q_ref * conj(q) = rz
    qpos = torch.cat([-torch.tensor([DP], dtype=torch.float64), q], 1)
    qvel = torch.cat([torch.tensor([V], dtype=torch.float64), quat_rotate_inv(q, torch.tensor([W], dtype=torch.float64))], 1)
    pos_ref, quat_ref = torch.zeros(1, 3, dtype=torch.float64), torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64)
    gains = torch.tensor(GAINS, dtype=torch.float64)
    got = root_assist_wrench(qpos, qvel, pos_ref, quat_ref, gains)
    torch.testing.assert_close(got, torch.tensor([EXPECTED], dtype=torch.float64), rtol=0, atol=1e-12)
    torch.testing.assert_close(root_assist_wrench(qpos, qvel, pos_ref, quat_ref, 0.5 * gains), 0.5 * got, rtol=0, atol=0)
    moving = torch.tensor([[0.0, 2.0, 0.0, 3.0, 0.0, 0.0]], dtype=torch.float64)  # kd * 2, kd_rot * 3 on top
    expected = torch.tensor([EXPECTED], dtype=torch.float64) + torch.tensor([[0, 20.0, 0, 15.0, 0, 0]], dtype=torch.float64)
    torch.testing.assert_close(root_assist_wrench(qpos, qvel, pos_ref, quat_ref, gains, moving), expected, rtol=0, atol=1e-12)


def test_reference_velocity_of_the_interpolated_reference(library):
    """The task's wrench uses the velocity of the interpolated reference over the first substep (scipy for the angle)."""
    task = _task(library, root_assist_gains=GAINS, root_assist_scale=1.0)
    _plant(task)
    ref = task.reference
    g = int(ref.start[3]) + 10
    p0, p1 = (ref.fields["position"][i].numpy() for i in (g, g + 1))
    v_ref = (p1 - p0) / 0.03  # linear interpolation over the control step: the same on every substep
    q0, q1 = (ref.fields["quaternion"][i].numpy() for i in (g, g + 1))
    qs = q0 + (q1 - q0) / 6 if np.dot(q0, q1) >= 0 else q0 + (-q1 - q0) / 6  # nlerp to the first substep
    qs, q0 = qs / np.linalg.norm(qs), q0 / np.linalg.norm(q0)
    turn = Rotation.from_quat(qs[[1, 2, 3, 0]]) * Rotation.from_quat(q0[[1, 2, 3, 0]]).inv()
    w_ref = turn.as_rotvec() / 0.005
    expected = np.array(EXPECTED) + np.concatenate([GAINS[1] * v_ref, GAINS[3] * w_ref])
    np.testing.assert_allclose(task.root_assist_wrench().numpy(), np.tile(expected, (2, 1)), rtol=0, atol=1e-8)
    task.root_assist_scale = 0.5
    np.testing.assert_allclose(task.root_assist_wrench().numpy(), np.tile(0.5 * expected, (2, 1)), rtol=0, atol=1e-8)


def test_backend_applies_the_wrench_to_the_root_body(walker, library):
    """One substep of MujocoPhysics with the assist = MuJoCo C's mj_step with the hand-computed xfrc_applied."""
    task = _task(library)
    qpos, qvel = _plant(task)
    physics = MujocoPhysics(walker, 1, n_substeps=1, nthread=1)
    act, ctrl = task.physics.act[:1].clone(), task.physics.ctrl[:1].clone()
    physics.reset_envs(torch.arange(1), qpos[:1], qvel[:1], act, ctrl)
    pos, quat = (x[:1, :1].expand(2, 1, -1) for x in task._root_targets())  # a reference at rest
    failed = physics.step(ctrl, (pos, quat), torch.tensor(GAINS, dtype=torch.float64))
    assert failed.tolist() == [False]
    assert float(physics.xfrc_applied.abs().max()) == 0.0  # zeroed after the step

    m = walker.model
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:], d.act[:], d.ctrl[:] = qpos[0].numpy(), qvel[0].numpy(), act[0].numpy(), ctrl[0].numpy()
    d.xfrc_applied[walker.root_body_id] = EXPECTED
    mujoco.mj_step(m, d)
    np.testing.assert_allclose(physics.qvel[0].numpy(), d.qvel, rtol=0, atol=1e-9)
    np.testing.assert_allclose(physics.qpos[0].numpy(), d.qpos, rtol=0, atol=1e-12)
    d.xfrc_applied[walker.root_body_id] = 0.0  # a wrench on another body, or none, is far off
    d2 = mujoco.MjData(m)
    d2.qpos[:], d2.qvel[:], d2.act[:], d2.ctrl[:] = qpos[0].numpy(), qvel[0].numpy(), act[0].numpy(), ctrl[0].numpy()
    mujoco.mj_step(m, d2)
    assert float(np.abs(physics.qvel[0].numpy() - d2.qvel).max()) > 1e-3


def _zero_residual_run(library, scale, steps=130):
    """Steps survived and mean root distance to the reference of the zero-residual policy, per env."""
    base = HumanoidMimicEnv(num_envs=4, motion_library=library, nthread=1, seed=0, root_assist_scale=scale)
    env = TransformedEnv(base, ReferenceResidualAction())
    td = env.reset(clip_index=[2, 9, 14, 30], frame_index=0)
    alive, survived, dist = torch.ones(4, dtype=torch.bool), torch.zeros(4), torch.zeros(4)
    for _ in range(steps):
        td = env.step(td.set("action", torch.zeros(4, 56)))
        task = base.task
        g = task.reference.start[task.clip] + task.frame
        err = (task.physics.qpos[:, :3] - task.reference.fields["position"][g]).norm(dim=1).float()
        dist += torch.where(alive, err, 0.0)
        alive &= ~td["next", "done"].flatten()
        survived += alive.float()
        td = step_mdp(td)
    return survived, dist / survived.clamp_min(1), td["terminated"].flatten()


def test_assist_keeps_the_zero_residual_policy_up(library):
    """Measured: without the assist the open-loop reference pose falls after 37-44 steps on these clips (the root
    22-46 cm from the reference on average before the fall); with the default gains at scale 1 it runs every clip to
    its end (73-119 steps, truncated) with the root 3-4 cm from the reference."""
    fall, fall_dist, _ = _zero_residual_run(library, 0.0)
    held, held_dist, terminated = _zero_residual_run(library, 1.0)
    assert (held >= 1.5 * fall).all(), (fall.tolist(), held.tolist())
    assert (held_dist < 0.5 * fall_dist).all(), (fall_dist.tolist(), held_dist.tolist())
    assert not terminated.any(), "with the assist every episode should end at its clip's end (truncated)"


@pytest.mark.parametrize("kwargs, message", [
    (dict(fixed_base=True, root_assist_gains=GAINS), "fixed_base=True drives the root"),
    (dict(fixed_base=True, root_assist_scale=0.5), "fixed_base=True drives the root"),
    (dict(root_assist_gains=(100.0, -1.0, 50.0, 5.0)), "root_assist_gains must be 4 finite numbers >= 0"),
    (dict(root_assist_gains=(100.0, 10.0, 50.0)), "root_assist_gains must be 4 finite numbers >= 0"),
    (dict(root_assist_gains=(100.0, 10.0, float("nan"), 5.0)), "root_assist_gains must be 4 finite numbers >= 0"),
    (dict(root_assist_scale=1.5), r"root_assist_scale must be a number in \[0, 1\]"),
    (dict(root_assist_scale=-0.1), r"root_assist_scale must be a number in \[0, 1\]"),
    (dict(root_assist_scale=True), r"root_assist_scale must be a number in \[0, 1\]"),
])
def test_bad_arguments_raise(library, kwargs, message):
    with pytest.raises(ValueError, match=message):
        _task(library, **kwargs)


def test_scale_setter_checks(library):
    fixed = _task(library, fixed_base=True)
    fixed.root_assist_scale = 0.0  # off is fine on a fixed base
    with pytest.raises(ValueError, match="on a fixed-base task"):
        fixed.root_assist_scale = 0.3
    task = _task(library)
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        task.root_assist_scale = 1.01
    assert task.root_assist_scale == 0.0


def test_scale_is_part_of_the_collection_state(library):
    """Save at scale 0.6, step; load into a task at scale 0: the same steps, bit for bit; an older state loads as 0."""
    task = _task(library, root_assist_scale=0.6)
    task.reset(clip_index=[1, 4], frame_index=[0, 5])
    state = task.state_dict()
    assert state["root_assist_scale"] == 0.6
    actions = [task.reference_action() for _ in range(1)]
    first = [task.step(actions[0])[0]["observation", "joint_pos"].clone() for _ in range(3)]
    other = _task(library)
    other.load_state_dict(state)
    assert other.root_assist_scale == 0.6
    again = [other.step(actions[0])[0]["observation", "joint_pos"].clone() for _ in range(3)]
    for a, b in zip(first, again):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    old = {k: v for k, v in state.items() if k != "root_assist_scale"}
    other.load_state_dict(old)
    assert other.root_assist_scale == 0.0
