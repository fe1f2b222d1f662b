import copy

import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_mmppo.envs.cmu_mirror import TERM_KINDS, CMUMirror, cmu_humanoid_mirror
from torchrl_mmppo.envs.mirror import TermMirror
from torchrl_mmppo.envs.motions import amp_features
from torchrl_mmppo.envs.walker import WalkerModel, set_pose


@pytest.fixture(scope="module")
def mirror(walker):
    return CMUMirror(walker)


def _symmetrised(walker: WalkerModel, mirror: CMUMirror) -> WalkerModel:
    """A copy of the walker whose bodies are exact mirror images (the real model is off by a few mm)."""
    m = copy.deepcopy(walker.model)
    flip = mirror._flip_body.double().numpy()
    names = walker.tracking_body_names
    for i, name in enumerate(names):
        b, p = int(walker.tracking_body_ids[i]), int(walker.tracking_body_ids[int(mirror.body_perm[i])])
        if b == p:
            m.body_pos[b][mirror.body_axis] = 0.0
        elif name.startswith("l"):
            m.body_pos[p] = flip * m.body_pos[b]
            m.body_quat[p] = np.concatenate([m.body_quat[b][:1], -flip * m.body_quat[b][1:]])
    return WalkerModel(**{**walker.__dict__, "model": m})


def _clip_frames(library, n=6, seed=0):
    clip, t = library.sample(n, generator=torch.Generator().manual_seed(seed), horizon=1)
    return library.frame(clip, t), library.frame(clip, t + 1)


def test_joint_tables(mirror):
    names = mirror.joint_names
    pairs = {names[i]: names[int(p)] for i, p in enumerate(mirror.joint_perm)}
    assert pairs["lfemurrx"] == "rfemurrx" and pairs["rhumerusrz"] == "lhumerusrz" and pairs["thoraxrz"] == "thoraxrz"
    sign = {n: int(s) for n, s in zip(names, mirror.joint_sign)}
    # hinges about the lateral (x) axis keep their sign, about the up/forward axes flip
    assert sign["lfemurrx"] == sign["ltibiarx"] == sign["lowerbackrx"] == sign["headrx"] == 1
    assert sign["lfemurrz"] == sign["lowerbackrz"] == sign["lowerbackry"] == sign["lclaviclery"] == -1
    assert torch.equal(mirror.joint_perm[mirror.joint_perm], torch.arange(56))
    assert mirror.body_axis == 0
    bodies = mirror.walker.tracking_body_names
    assert bodies[int(mirror.body_perm[bodies.index("lradius")])] == "rradius"
    assert bodies[int(mirror.body_perm[bodies.index("face")])] == "face"


def test_every_kind_is_an_involution(mirror):
    for kind in TERM_KINDS:
        t = mirror.term(kind, dim=3) if kind == "scalar" else mirror.term(kind)
        x = torch.randn(4, t.dim)
        torch.testing.assert_close(t(t(x)), x, rtol=0, atol=1e-6)
    q = torch.nn.functional.normalize(torch.randn(5, 4, dtype=torch.float64), dim=-1)
    torch.testing.assert_close(mirror.mirror_quaternion(mirror.mirror_quaternion(q)), q)
    with pytest.raises(KeyError, match="known kinds"):
        mirror.term("nope")
    for axis in (0, 1):
        m = CMUMirror(mirror.walker, world_lateral_axis=axis)
        torch.testing.assert_close(m.term("quaternion")(q), m.mirror_quaternion(q))


def test_action_mirror_follows_joint_targets(walker, mirror):
    joints = np.random.default_rng(0).uniform(*walker.joint_range.T, size=(8, 56))
    mirrored_joints = mirror.term("joints")(torch.as_tensor(joints)).numpy()
    lhs = mirror.term("action")(torch.as_tensor(walker.pose_to_action(joints))).numpy()
    np.testing.assert_allclose(lhs, walker.pose_to_action(mirrored_joints), atol=1e-5)
    assert mirror.action_offset.abs().max() > 0.3  # humerusrz: same asymmetric range on both sides
    offset_joints = {walker.joint_names[int(walker.actuator_to_mocap[a])] for a in torch.nonzero(mirror.action_offset).flatten()}
    assert offset_joints == {"lhumerusrz", "rhumerusrz"}


@pytest.mark.parametrize("world_axis", [1, 0])
def test_mirrored_pose_is_the_physical_mirror_on_a_symmetric_model(walker, mirror, library, world_axis):
    m = CMUMirror(walker, world_lateral_axis=world_axis)
    sym = _symmetrised(walker, m)
    data, data_m = mujoco.MjData(sym.model), mujoco.MjData(sym.model)
    (f, _) = _clip_frames(library)
    flip_w = m._flip_world.double().numpy()
    for i in range(f["joints"].shape[0]):
        g = {k: v[i].double().numpy() for k, v in f.items()}
        set_pose(sym, data, g["position"], g["quaternion"], g["joints"])
        set_pose(sym, data_m, *m.mirror_pose(g["position"], g["quaternion"], g["joints"]))
        x, xm = data.xpos[sym.tracking_body_ids], data_m.xpos[sym.tracking_body_ids]
        np.testing.assert_allclose(xm, flip_w * x[m.body_perm.numpy()], atol=1e-9)  # left goes where right was
        q, qm = data.xquat[sym.tracking_body_ids], data_m.xquat[sym.tracking_body_ids]
        expect = m.mirror_quaternion(torch.as_tensor(q[m.body_perm.numpy()])).numpy()
        np.testing.assert_allclose(np.abs((qm * expect).sum(-1)), 1.0, atol=1e-9)
        root = sym.root_body_id
        ego = lambda d: ((d.xpos[sym.appendage_body_ids] - d.xpos[root]) @ d.xmat[root].reshape(3, 3)).ravel()
        np.testing.assert_allclose(ego(data_m), m.term("appendages")(torch.as_tensor(ego(data))).numpy(), atol=1e-9)


def test_mirrored_pose_on_the_real_model(walker, mirror, library):
    """Same check on the real (slightly asymmetric) model: off by its few-mm asymmetry, no more."""
    data, data_m = mujoco.MjData(walker.model), mujoco.MjData(walker.model)
    (f, _) = _clip_frames(library, n=20, seed=1)
    flip_w = mirror._flip_world.double().numpy()
    worst = 0.0
    for i in range(20):
        g = {k: v[i].double().numpy() for k, v in f.items()}
        set_pose(walker, data, g["position"], g["quaternion"], g["joints"])
        set_pose(walker, data_m, *mirror.mirror_pose(g["position"], g["quaternion"], g["joints"]))
        x, xm = data.xpos[walker.tracking_body_ids], data_m.xpos[walker.tracking_body_ids]
        worst = max(worst, np.abs(xm - flip_w * x[mirror.body_perm.numpy()]).max())
    assert worst < 0.015


def test_mirrored_velocities_are_derivatives_of_mirrored_poses(mirror, library):
    f0, f1 = _clip_frames(library, n=8, seed=2)
    p0, q0, j0 = mirror.mirror_pose(f0["position"].double(), f0["quaternion"].double(), f0["joints"].double())
    p1, q1, j1 = mirror.mirror_pose(f1["position"].double(), f1["quaternion"].double(), f1["joints"].double())
    v, w, jv = mirror.mirror_velocity(f0["velocity"].double(), f0["angular_velocity"].double(), f0["joints_velocity"].double())
    dt = library.dt
    torch.testing.assert_close(v, (p1 - p0) / dt, rtol=0, atol=1e-3)
    torch.testing.assert_close(jv, (j1 - j0) / dt, rtol=0, atol=1e-2)
    for i in range(8):
        d = np.zeros(3)
        mujoco.mju_subQuat(d, q1[i].numpy(), q0[i].numpy())
        np.testing.assert_allclose(w[i].numpy(), d / dt, atol=1e-3)


def test_amp_mirror_equals_features_of_mirrored_state(walker, mirror, library):
    sym = _symmetrised(walker, mirror)
    data = mujoco.MjData(sym.model)
    (f, _) = _clip_frames(library, n=4, seed=3)

    def phi(pos, quat, joints, linvel, angvel_local, jvel):
        set_pose(sym, data, pos, quat, joints, linvel, angvel_local, jvel)
        rot = data.xmat[sym.root_body_id].reshape(3, 3)
        return amp_features(np.asarray(pos), np.asarray(quat), np.asarray(joints), np.asarray(jvel), np.asarray(linvel),
                            rot @ np.asarray(angvel_local), data.xpos[sym.end_effector_body_ids].copy())

    for i in range(4):
        g = {k: v[i].double().numpy() for k, v in f.items()}
        orig = phi(g["position"], g["quaternion"], g["joints"], g["velocity"], g["angular_velocity"], g["joints_velocity"])
        pose = mirror.mirror_pose(g["position"], g["quaternion"], g["joints"])
        vel = mirror.mirror_velocity(g["velocity"], g["angular_velocity"], g["joints_velocity"])
        mirrored = phi(*pose, *vel)
        np.testing.assert_allclose(mirrored, mirror.amp()(torch.as_tensor(orig)).numpy(), atol=1e-5)


def test_operator_builder(mirror):
    op = mirror.operator(
        {"joints": "joints", "height": "scalar", "gravity": "vector3", "prev_action": "action", "hist": ("vector3", 2)},
        ref_observation={"ref_joints": "joints", "ref_root_quat": "quaternion_relative"},
        privileged={"bodies": "per_body_vectors", "custom": TermMirror.identity(2)},
        ref_steps=3,
    )
    assert op.terms["ref_observation"]["ref_joints"].dim == 3 * 56
    assert op.terms["observation"]["hist"].dim == 6
    td = TensorDict({
        ("observation", "joints"): torch.randn(2, 4, 56), ("observation", "height"): torch.rand(2, 4, 1),
        ("observation", "gravity"): torch.randn(2, 4, 3), ("observation", "prev_action"): torch.randn(2, 4, 56),
        ("observation", "hist"): torch.randn(2, 4, 6), ("ref_observation", "ref_joints"): torch.randn(2, 168),
        ("ref_observation", "ref_root_quat"): torch.randn(2, 12), ("privileged", "bodies"): torch.randn(2, 93),
        ("privileged", "custom"): torch.randn(2, 2), "action": torch.randn(2, 56), "amp_observation": torch.randn(2, 134),
    }, [2])
    m = op.mirror_tensordict(td)
    torch.testing.assert_close(m["observation", "gravity"][..., 0], -td["observation", "gravity"][..., 0])
    torch.testing.assert_close(m["ref_observation", "ref_joints"][:, 56:112], mirror.term("joints")(td["ref_observation", "ref_joints"][:, 56:112]))
    back = op.mirror_tensordict(m)
    for key in td.keys(True, True):
        torch.testing.assert_close(back[key], td[key], rtol=0, atol=1e-5)
    with pytest.raises(KeyError, match="'root_quat'"):
        mirror.operator({"root_quat": "quaternions"})
    with pytest.raises(TypeError, match="'x'"):
        mirror.operator({"x": 3})
    assert cmu_humanoid_mirror({"j": "joints"}).terms["observation"]["j"].dim == 56


def test_term_mirror_offset_must_keep_an_involution():
    t = TermMirror([1, 0], [-1, -1], [0.5, 0.5])  # x' = -x[perm] + 0.5, applied twice gives x back
    x = torch.randn(3, 2)
    torch.testing.assert_close(t(t(x)), x)
    with pytest.raises(ValueError, match="involution"):
        TermMirror([1, 0], [1, 1], [0.5, 0.5])
