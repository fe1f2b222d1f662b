"""The vectorised comic reward and termination error against dm_control's own functions.

dm_control's side: its walker (``CMUHumanoidPositionControlledV2020`` on a floor, built by its own MJCF
code), its ``utils.get_features`` on its ``Physics``, ``rewards.comic_reward_fn`` and the task's
``_compute_termination_error``. Our side: the torch :class:`MimicTask` on the ``"mujoco"`` backend
(float64) on the same states, 100 of them, built by perturbing reference-initialised humanoids.
"""
import types

import numpy as np
import pytest
import torch

from torchrl_mmppo.envs import rewards
from torchrl_mmppo.envs.mimic_task import MimicTask

NUM_STATES = 100


@pytest.fixture(scope="module")
def perturbed_core():
    """100 humanoids at random reference frames, then pushed off the reference (pose and velocity noise)."""
    core = MimicTask(num_envs=NUM_STATES, seed=0, nthread=1)
    core.reset()
    rng = np.random.default_rng(1)
    qpos, qvel = core.physics.qpos.numpy().copy(), core.physics.qvel.numpy().copy()
    w = core.walker
    scale = rng.uniform(0.0, 1.0, (NUM_STATES, 1))  # from tiny to large errors (some beyond termination)
    qpos[:, w.root_qposadr[:3]] += 0.1 * scale * rng.normal(size=(NUM_STATES, 3))
    qpos[:, w.root_qposadr[3:]] += 0.2 * scale * rng.normal(size=(NUM_STATES, 4))
    qpos[:, w.root_qposadr[3:]] /= np.linalg.norm(qpos[:, w.root_qposadr[3:]], axis=1, keepdims=True)
    qpos[:, w.joint_qposadr] += 0.4 * scale * rng.normal(size=(NUM_STATES, 56))
    qvel += 2.0 * scale * rng.normal(size=qvel.shape)
    core.set_state(qpos, qvel)
    return core


def _dm_reward(dm, core, i):
    """dm_control's comic reward and termination error of env ``i`` of ``core``, computed by dm_control."""
    from dm_control.locomotion.tasks.reference_pose import tracking, utils

    walker, physics = dm
    w = core.walker
    qpos, qvel = core.physics.qpos[i].numpy().copy(), core.physics.qvel[i].numpy().copy()
    utils.set_walker(
        physics, walker,
        np.concatenate([qpos[w.root_qposadr], qpos[w.joint_qposadr]]),
        np.concatenate([qvel[w.root_dofadr], qvel[w.joint_dofadr]]),
    )
    physics.forward()
    walker_features = utils.get_features(physics, walker)
    clip, frame = int(core.clip[i]), int(core.frame[i])
    reference = core.motion_library.reference_features(clip, frame)
    reference = {k: v.numpy().astype(np.float64) for k, v in reference.items()}
    task = types.SimpleNamespace(
        _clip_reference_features={k: v[None] for k, v in reference.items()},
        _time_step=0,
        _walker_joints=np.array(physics.bind(walker.mocap_joints).qpos),
        _walker_features=walker_features,
        _body_idxs=np.arange(len(walker.mocap_tracking_bodies)),
        _body_error_multiplier=1.0,
        _props=[],
    )
    tracking.ReferencePosesTask._compute_termination_error(task)
    out = _dm_rewards().comic_reward_fn(
        termination_error=task._termination_error,
        termination_error_threshold=0.3,
        walker_features={k: np.array(v) for k, v in walker_features.items()},
        reference_features={k: np.array(v) for k, v in reference.items()},
    )
    return out, task._termination_error


def _dm_rewards():
    from dm_control.locomotion.tasks.reference_pose import rewards as dm_rewards

    return dm_rewards


def test_env_reward_equals_dm_control_on_100_states(dm_walker, perturbed_core):
    ours = perturbed_core.evaluate()
    _, our_terms = rewards.comic_reward(ours["walker"], ours["reference"], ours["tracking_error"], 0.3)
    assert ours["reward"].dtype == torch.float64
    ours = {k: ours[k].numpy() for k in ("tracking_error", "reward")}
    our_terms = {k: v.numpy() for k, v in our_terms.items()}
    errors = []
    for i in range(NUM_STATES):
        out, termination_error = _dm_reward(dm_walker, perturbed_core, i)
        errors.append(termination_error)
        np.testing.assert_allclose(ours["tracking_error"][i], termination_error, rtol=0, atol=1e-5)
        np.testing.assert_allclose(ours["reward"][i], out.reward, rtol=0, atol=1e-5)
        for name, value in out.reward_terms.items():
            np.testing.assert_allclose(our_terms[name][i], value, rtol=0, atol=1e-5, err_msg=name)
    errors = np.asarray(errors)
    # the states span the interesting range: tracked, drifting, and beyond dm_control's threshold
    assert errors.min() < 0.05 and errors.max() > 0.3


def test_reward_at_reference_initialisation_is_near_perfect():
    core = MimicTask(num_envs=8, seed=3, nthread=1)
    core.reset()
    ev = core.evaluate()
    # dm_control requires < 1e-2 at initialisation (it raises otherwise: proto/walker mismatch)
    assert float(ev["tracking_error"].max()) < 1e-2
    # all terms near their maxima except the centre of mass, whose stored reference lags a frame and sits ~2 cm low
    assert bool((ev["reward"] > 1.4).all()) and bool((ev["reward"] <= 1.45 + 1e-9).all())


def test_pure_functions_match_dm_control_on_random_features():
    dm_rewards = _dm_rewards()
    rng = np.random.default_rng(0)
    n = 20

    def features():
        quats = rng.normal(size=(n, 31, 4))
        return {
            "center_of_mass": rng.normal(size=(n, 3)) * 0.1,
            "joints_velocity": rng.normal(size=(n, 56)),
            "appendages": rng.normal(size=(n, 5, 3)) * 0.1,
            "body_quaternions": quats,
        }

    walker, reference = features(), features()
    err = rng.uniform(0, 0.3, n)
    as_torch = lambda f: {k: torch.from_numpy(v) for k, v in f.items()}  # noqa: E731
    reward, terms = rewards.comic_reward(as_torch(walker), as_torch(reference), torch.from_numpy(err), 0.3)
    reward, terms = reward.numpy(), {k: v.numpy() for k, v in terms.items()}
    for i in range(n):
        out = dm_rewards.comic_reward_fn(
            termination_error=err[i], termination_error_threshold=0.3,
            walker_features={k: v[i].copy() for k, v in walker.items()},
            reference_features={k: v[i].copy() for k, v in reference.items()},
        )
        assert abs(reward[i] - out.reward) < 1e-10
        for name, value in out.reward_terms.items():
            assert abs(terms[name][i] - value) < 1e-10
    for i in range(n):
        expected = dm_rewards.bounded_quat_dist(walker["body_quaternions"][i].copy(), reference["body_quaternions"][i].copy())
        ours = rewards.bounded_quat_dist(torch.from_numpy(walker["body_quaternions"][i]),
                                         torch.from_numpy(reference["body_quaternions"][i]))
        np.testing.assert_allclose(ours.numpy(), expected[:, 0], atol=1e-12)


def test_tracking_error_by_hand():
    joints, bodies = torch.zeros(2, 56, dtype=torch.float64), torch.zeros(2, 31, 3, dtype=torch.float64)
    ref_joints, ref_bodies = joints.clone(), bodies.clone()
    ref_joints[0, :28] = 0.4  # mean |dj| = 0.2
    ref_bodies[1, :, 2] = 0.3  # mean |db| = 0.1 over the 93 coordinates
    np.testing.assert_allclose(rewards.tracking_error(joints, ref_joints, bodies, ref_bodies).numpy(), [0.1, 0.05])
    np.testing.assert_allclose(rewards.tracking_error(joints, ref_joints, bodies, ref_bodies, 2.0).numpy(), [0.1, 0.1])


def _load_bench_env():
    """benchmarks/bench_env.py as a module (it holds the dm_control HDF5 writer)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_env.py"
    spec = importlib.util.spec_from_file_location("bench_env_for_tests", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def dm_task(tmp_path_factory):
    """dm_control's own MultiClipMocapTracking (comic reward) on one clip, from an HDF5 written from the library."""
    from dm_control import composer
    from dm_control.locomotion.arenas import floors
    from dm_control.locomotion.tasks.reference_pose import tracking, types
    from dm_control.locomotion.walkers import cmu_humanoid

    from torchrl_mmppo.envs.motions import MotionLibrary

    clip_id = MotionLibrary().clip_ids[3]
    library = MotionLibrary(clips=[clip_id])
    path = str(tmp_path_factory.mktemp("dm") / "clip.h5")
    _load_bench_env().write_dm_control_hdf5(library, path)
    task = tracking.MultiClipMocapTracking(
        walker=cmu_humanoid.CMUHumanoidPositionControlledV2020, arena=floors.Floor(), ref_path=path,
        dataset=types.ClipCollection(ids=[clip_id]), ref_steps=(1, 2, 3, 4, 5), min_steps=10, reward_type="comic",
    )
    env = composer.Environment(task=task, random_state=np.random.RandomState(0), strip_singleton_obs_buffer_dim=True)
    return env, task, library


def test_trajectory_rewards_and_observations_equal_dm_control_task(dm_task):
    """Same start state and actions: physics, frame bookkeeping, reward, termination and observations match dm_control."""
    env, task, library = dm_task
    ts = env.reset()
    physics = env.physics
    core = MimicTask(num_envs=1, motion_library=library, seed=0, nthread=1)
    core.reset()
    core.clip[:], core.frame[:] = 0, task._time_step  # dm_control's random start, and its exact state
    state = core.state_dict()  # the physics state, warm start included, through the save/restore path
    for field in ("qpos", "qvel", "act", "qacc_warmstart"):
        state["physics"][field][0] = torch.from_numpy(np.array(getattr(physics.data, field)))
    core.load_state_dict(state)
    w = core.walker
    rng = np.random.default_rng(0)
    ended = False
    for step in range(40):
        target = task._clip_reference_features["joints"][task._time_step + 1]
        noise = 0.3 if step < 10 else 1.0  # then push it off the reference until dm_control terminates
        action = np.clip(task._walker.cmu_pose_to_actuation(target) + noise * rng.standard_normal(56), -1, 1)
        ts = env.step(action)
        obs, reward, terminated, truncated, _ = core.step(torch.from_numpy(action[None]))
        obs = {k: v.numpy() for k, v in obs.items()}
        np.testing.assert_allclose(core.physics.qpos[0].numpy(), physics.data.qpos, rtol=0, atol=1e-9)
        assert core.frame[0] == task._time_step
        np.testing.assert_allclose(reward[0], ts.reward, rtol=0, atol=1e-9)
        np.testing.assert_allclose(obs["tracking_error"][0, 0], task._termination_error, rtol=0, atol=1e-6)
        dm_obs = ts.observation
        np.testing.assert_allclose(obs["ref_observation", "root_pos"][0], dm_obs["walker/reference_rel_root_pos_local"], atol=1e-5)
        rel_quat = obs["ref_observation", "root_quat"][0].reshape(5, 4)
        dm_quat = dm_obs["walker/reference_rel_root_quat"].reshape(5, 4)
        np.testing.assert_allclose(rel_quat * np.sign(dm_quat[:, :1]), dm_quat, atol=1e-5)
        appendages = np.tile(dm_obs["walker/appendages_pos"], 5)
        np.testing.assert_allclose(obs["ref_observation", "appendages"][0] + appendages,
                                   dm_obs["walker/reference_appendages_pos"], atol=1e-5)
        np.testing.assert_allclose(obs["observation", "end_effectors"][0], dm_obs["walker/end_effectors_pos"], atol=1e-5)
        np.testing.assert_allclose(obs["observation", "gravity"][0], -dm_obs["walker/world_zaxis"], atol=1e-6)
        np.testing.assert_allclose(obs["observation", "root_height"][0, 0], dm_obs["walker/body_height"], atol=1e-6)
        np.testing.assert_allclose(obs["observation", "joint_pos"][0][w.actuator_to_mocap], dm_obs["walker/joints_pos"], atol=1e-6)
        assert bool(terminated[0]) == (ts.last() and ts.discount == 0.0)
        assert bool(truncated[0]) == (ts.last() and ts.discount == 1.0)
        if ts.last():
            ended = True
            break
    assert ended and terminated[0], "the pushed humanoid should have been terminated by the tracking error"
