import mujoco
import numpy as np
import pytest

from torchrl_mmppo.envs.walker import build_render_model, set_pose


def _random_pose(walker, rng):
    lo, hi = walker.joint_range.T
    q = rng.uniform(0, 1, 4)
    return rng.normal(size=3), q / np.linalg.norm(q), rng.uniform(lo, hi)


def test_model_sizes(walker):
    m = walker.model
    assert m.opt.timestep == 0.005
    assert (m.nq, m.nv, m.nu, m.na) == (63, 62, 56, 56)
    assert walker.num_joints == 56 and walker.num_actuators == 56
    assert walker.end_effector_body_ids.shape == (4,) and walker.appendage_body_ids.shape == (5,)
    assert len(walker.tracking_body_ids) == 31 and "root" not in walker.tracking_body_names
    assert walker.joint_names[:3] == ("lfemurrz", "lfemurry", "lfemurrx")
    assert np.all(walker.ctrl_range == [-1.0, 1.0])
    assert sorted(walker.actuator_to_mocap.tolist()) == list(range(56))
    assert np.array_equal(walker.actuator_to_mocap[walker.mocap_to_actuator], np.arange(56))


def test_tables_match_dm_control(walker, dm_walker):
    w, physics = dm_walker
    assert np.array_equal(walker.joint_qposadr, physics.bind(w.mocap_joints).qposadr)
    assert np.array_equal(walker.joint_dofadr, physics.bind(w.mocap_joints).dofadr)
    assert [walker.model.actuator(int(i)).name for i in walker.actuator_ids] == [a.full_identifier for a in w.actuators]
    assert np.array_equal(walker.actuator_to_mocap, w.actuator_order)
    assert np.array_equal(walker.mocap_to_actuator, w.actuator_to_joint_order)
    names = [walker.model.body(int(i)).name for i in walker.tracking_body_ids]
    assert names == [b.full_identifier for b in w.mocap_tracking_bodies]
    assert [walker.model.body(int(i)).name for i in walker.end_effector_body_ids] == [
        b.full_identifier for b in w.end_effectors
    ]
    assert walker.model.body(walker.root_body_id).name == "walker/root"
    np.testing.assert_array_equal(walker.model.body_mass, physics.model.body_mass)
    np.testing.assert_array_equal(walker.model.actuator_gainprm, physics.model.actuator_gainprm)
    np.testing.assert_array_equal(walker.model.actuator_biasprm, physics.model.actuator_biasprm)
    np.testing.assert_array_equal(walker.model.dof_damping, physics.model.dof_damping)


def test_set_pose_forward_kinematics_matches_dm_control(walker, dm_walker):
    from dm_control.locomotion.tasks.reference_pose import utils

    w, physics = dm_walker
    rng = np.random.default_rng(0)
    data = mujoco.MjData(walker.model)
    for _ in range(5):
        pos, quat, joints = _random_pose(walker, rng)
        linvel, angvel, jvel = rng.normal(size=3), rng.normal(size=3), rng.normal(size=56)
        set_pose(walker, data, pos, quat, joints, linvel, angvel, jvel)
        utils.set_walker(physics, w, np.concatenate([pos, quat, joints]), np.concatenate([linvel, angvel, jvel]))
        mujoco.mj_kinematics(physics.model.ptr, physics.data.ptr)
        np.testing.assert_allclose(data.qpos, physics.data.qpos, atol=1e-12)
        np.testing.assert_allclose(data.qvel, physics.data.qvel, atol=1e-12)
        np.testing.assert_allclose(data.xpos, physics.data.xpos, atol=1e-10)
        np.testing.assert_allclose(data.xpos[walker.root_body_id], pos, atol=1e-12)


def test_pose_to_action_matches_dm_control(walker, dm_walker):
    w, _ = dm_walker
    joints = _random_pose(walker, np.random.default_rng(1))[2]
    np.testing.assert_allclose(walker.pose_to_action(joints), w.cmu_pose_to_actuation(joints), atol=1e-12)
    np.testing.assert_allclose(walker.action_to_pose(walker.pose_to_action(joints)), joints, atol=1e-9)


def test_action_drives_actuator_toward_target(walker):
    """The actuator force is kp * (target - q): its zero is the target of ``action_to_pose``."""
    m = walker.model
    action = np.random.default_rng(2).uniform(-1.5, 1.5, 56)  # out of range: clamped like MuJoCo
    target = walker.action_to_pose(action)[walker.actuator_to_mocap]
    c = np.clip(action, -1, 1)
    a = walker.actuator_ids
    force_zero = -(m.actuator_gainprm[a, 0] * c + m.actuator_biasprm[a, 0]) / m.actuator_biasprm[a, 1]
    np.testing.assert_allclose(target, force_zero, atol=1e-6)
    lo, hi = walker.joint_range[walker.actuator_to_mocap].T
    assert np.all(target >= lo - 1e-9) and np.all(target <= hi + 1e-9)


def test_bad_shapes_raise(walker):
    data = mujoco.MjData(walker.model)
    with pytest.raises(ValueError, match="joints"):
        set_pose(walker, data, np.zeros(3), [1, 0, 0, 0], np.zeros(55))
    with pytest.raises(ValueError, match="root_quat"):
        set_pose(walker, data, np.zeros(3), [1, 0, 0], np.zeros(56))
    with pytest.raises(ValueError, match="action"):
        walker.action_to_pose(np.zeros(3))


def test_render_model_ghost(walker):
    rm = build_render_model()
    m = rm.model
    assert m.nu == 56 and rm.ghost.num_actuators == 0 and rm.agent.num_actuators == 56
    assert m.nq == 2 * walker.model.nq
    ghost_bodies = [i for i in range(m.nbody) if m.body(i).name.startswith("ghost/")]
    ghost_geoms = np.isin(m.geom_bodyid, ghost_bodies)
    assert ghost_geoms.sum() > 0
    assert np.all(m.geom_contype[ghost_geoms] == 0) and np.all(m.geom_conaffinity[ghost_geoms] == 0)
    assert np.all(m.geom_rgba[ghost_geoms, 3] < 1.0)
    data = mujoco.MjData(m)
    rng = np.random.default_rng(3)
    pose_a, pose_g = _random_pose(walker, rng), _random_pose(walker, rng)
    set_pose(rm.agent, data, *pose_a, kinematics=False)
    set_pose(rm.ghost, data, *pose_g)
    single = mujoco.MjData(walker.model)
    for tables, pose in ((rm.agent, pose_a), (rm.ghost, pose_g)):
        set_pose(walker, single, *pose)
        np.testing.assert_allclose(data.xpos[tables.tracking_body_ids], single.xpos[walker.tracking_body_ids], atol=1e-10)
