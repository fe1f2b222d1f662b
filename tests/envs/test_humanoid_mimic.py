"""HumanoidMimicEnv / MimicTask on the "mujoco" backend: specs, episodes, chosen starts, fixed base, reference masking, actions, AMP, mirror."""
import re

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_mmppo.envs.humanoid_mimic import OBSERVATION_TERMS, REFERENCE_TERMS, HumanoidMimicEnv, MimicTask

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def library():
    from torchrl_mmppo.envs.motions import MotionLibrary

    return MotionLibrary()


def _np(x):
    """A CPU float64/int/bool numpy copy of a tensor (or array) for np.testing."""
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def _env(library, num_envs=3, **kwargs):
    kwargs.setdefault("seed", 0)
    return HumanoidMimicEnv(num_envs=num_envs, motion_library=library, nthread=1, **kwargs)


def _hold_policy(env):
    """Actions that hold the current reference pose (a decent open-loop tracker for a few steps)."""
    core = env.core

    def policy(td):
        td["action"] = env.reference_action()
        return td

    return policy


@pytest.mark.parametrize("kwargs", [{}, {"history": 3, "ref_steps": 2}, {"fixed_base": True, "no_ref_fraction": 0.5}])
def test_check_env_specs(library, kwargs):
    env = _env(library, **kwargs)
    check_env_specs(env)
    spec = env.observation_spec
    assert set(spec["observation"].keys()) == set(OBSERVATION_TERMS)
    assert set(spec["ref_observation"].keys()) == set(REFERENCE_TERMS)
    h = kwargs.get("history", 1)
    k = kwargs.get("ref_steps", 5)
    assert spec["observation", "joint_pos"].shape == ((3, h, 56) if h > 1 else (3, 56))
    assert spec["ref_observation", "joints"].shape == (3, k * 56)
    assert env.action_spec.shape == (3, 56)
    assert float(env.action_spec.space.low.min()) == -1.0 and float(env.action_spec.space.high.max()) == 1.0
    assert env.control_dt == pytest.approx(0.03)


def test_bad_arguments_raise(library):
    with pytest.raises(TypeError, match="unknown arguments"):
        _env(library, not_an_argument=1)
    with pytest.raises(ValueError, match="no_ref_fraction"):
        _env(library, no_ref_fraction=1.5)
    for bad in (2.7, 0, -3, "4", True):
        with pytest.raises(ValueError, match=re.escape(f"num_envs must be a positive integer, got {bad!r}")):
            _env(library, num_envs=bad)
    with pytest.raises(ValueError, match=r"history must be a positive integer, got 1\.5"):
        _env(library, history=1.5)
    with pytest.raises(ValueError, match=r"unknown physics backend 'bullet'; valid backends: \['mujoco', 'warp'\]"):
        _env(library, backend="bullet")
    with pytest.raises(ValueError, match=r"unknown device 'gpu': expected 'cpu', 'cuda' or 'cuda:<index>'"):
        _env(library, device="gpu")
    with pytest.raises(ValueError, match=r"backend 'mujoco' .* CPU only, got device 'cuda'"):
        _env(library, device="cuda")
    with pytest.raises(ValueError, match="termination_error_threshold must be a positive finite number"):
        _env(library, termination_error_threshold=float("nan"))
    core = MimicTask(num_envs=2, motion_library=library, nthread=1)
    with pytest.raises(RuntimeError, match="reset"):
        core.step(np.zeros((2, 56)))
    core.reset()
    with pytest.raises(ValueError, match=r"shape \(2, 56\)"):
        core.step(np.zeros((3, 56)))


def test_task_reward_terms(library):
    from torchrl_mmppo.envs.humanoid_mimic import RewardWeights

    weights = RewardWeights(comic=0.5, alive=0.2, energy=1e-3, action_rate=0.1)
    core = MimicTask(num_envs=2, motion_library=library, seed=0, nthread=1, reward_weights=weights)
    core.reset()
    a0 = (core.prev_action + 0.1).clamp(-1, 1)
    core.step(a0)
    a1 = (a0 - 0.3).clamp(-1, 1)
    _, reward, _, _, info = core.step(a1)
    terms = {k: _np(v) for k, v in info["reward_terms"].items()}
    force = _np(core.physics.actuator_force)[:, core.walker.actuator_ids]
    a0, a1 = _np(a0), _np(a1)
    np.testing.assert_allclose(terms["alive"], 0.2)
    np.testing.assert_allclose(terms["action_rate"], -0.1 * ((a1 - a0) ** 2).mean(1))
    np.testing.assert_allclose(terms["energy"], -1e-3 * (force ** 2).mean(1))
    from torchrl_mmppo.envs.rewards import comic_reward

    ev = core.evaluate()
    np.testing.assert_allclose(terms["comic"],
                               0.5 * _np(comic_reward(ev["walker"], ev["reference"], ev["tracking_error"])[0]))
    np.testing.assert_allclose(_np(reward), sum(terms.values()))
    assert (np.abs(force) > 0).any()


def test_seeded_rollouts_reproducible(library):
    def rollout(env):
        env.set_seed(7)
        return env.rollout(6, _hold_policy(env), break_when_any_done=False)

    env_a, env_b = _env(library, seed=1), _env(library, seed=2)
    a, b = rollout(env_a), rollout(env_b)
    assert (a == b).all()
    assert (rollout(env_a) == a).all()
    env_b.set_seed(8)
    other = env_b.reset()
    starts = lambda td: set(zip(td["clip_index"].tolist(), td["frame_index"].tolist()))  # noqa: E731
    assert starts(other) != starts(a[:, 0])


def test_results_do_not_depend_on_thread_count(library):
    runs = []
    for nthread in (1, 2):
        env = HumanoidMimicEnv(num_envs=4, motion_library=library, nthread=nthread, seed=3)
        runs.append(env.rollout(5, _hold_policy(env), break_when_any_done=False))
    assert (runs[0] == runs[1]).all()


def test_partial_reset_touches_only_masked_envs(library):
    env = _env(library, num_envs=4)
    td = env.reset()
    for _ in range(3):
        td = env.step(_hold_policy(env)(td))["next"]
    before = td.clone()
    qpos_before = _np(env.core.physics.qpos).copy()
    mask = torch.tensor([True, False, True, False])
    out = env.reset(TensorDict({"_reset": mask.unsqueeze(-1)}, [4]).update(before.exclude("done", "terminated", "truncated")))
    keep = ~mask
    assert (out[keep] == before[keep].select(*out.keys(True, True))).all()
    np.testing.assert_array_equal(_np(env.core.physics.qpos)[keep.numpy()], qpos_before[keep.numpy()])
    # the masked envs restarted: reference-initialised, so the tracking error is back near zero
    assert (out["tracking_error"][mask] < 1e-2).all()
    assert not np.array_equal(_np(env.core.physics.qpos)[mask.numpy()], qpos_before[mask.numpy()])


def test_termination_follows_tracking_error(library):
    env = _env(library, num_envs=4, termination_error_threshold=0.05)
    td = env.reset()
    td["action"] = torch.ones(4, 56)  # every joint driven to its upper limit: tracking fails quickly
    terminated = False
    for _ in range(20):
        out = env.step(td)
        nxt = out["next"]
        expected = nxt["tracking_error"] > 0.05
        assert (nxt["terminated"] == expected).all()
        assert (nxt["done"] == (nxt["terminated"] | nxt["truncated"])).all()
        terminated = terminated or bool(nxt["terminated"].any())
        if nxt["terminated"].all():
            break
        td = nxt.clone().set("action", torch.ones(4, 56))
    assert terminated


def test_truncation_at_clip_end(library):
    core = MimicTask(num_envs=2, motion_library=library, seed=0, nthread=1, termination_error_threshold=1e9)
    core.reset()
    last = core.reference.length[core.clip] - 1 - core.ref_steps
    core.frame[:] = last - 2
    for step in range(2):
        _, _, terminated, truncated, _ = core.step(core.prev_action)
        assert not terminated.any()
        assert truncated.all() == (step == 1) and truncated.any() == (step == 1)
    np.testing.assert_array_equal(_np(core.frame), _np(last))


def test_fixed_base_root_follows_raised_reference_and_substitutes_base_terms(library):
    env = _env(library, num_envs=3, fixed_base=True)
    core = env.core
    td = env.reset()
    policy = _hold_policy(env)
    w, f = core.walker, {k: _np(v) for k, v in core.reference.fields.items()}
    for _ in range(4):
        td = env.step(policy(td))["next"]
        g = _np(core.reference.start[core.clip] + core.frame)
        qpos, qvel, xpos = _np(core.physics.qpos), _np(core.physics.qvel), _np(core.physics.xpos)
        np.testing.assert_allclose(qpos[:, w.root_qposadr[:3]], f["position"][g] + [0, 0, core.fixed_base_lift])
        quat = f["quaternion"][g] / np.linalg.norm(f["quaternion"][g], axis=1, keepdims=True)
        np.testing.assert_allclose(qpos[:, w.root_qposadr[3:]], quat, atol=1e-12)
        np.testing.assert_array_equal(qvel[:, w.root_dofadr], 0.0)
        # feet and hands clear of the floor
        assert xpos[:, w.end_effector_body_ids, 2].min() > 0.2
        # state substitution: base terms are the reference's (unraised) values
        obs = {k: _np(v) for k, v in td["observation"].items()}
        np.testing.assert_allclose(obs["root_height"][:, 0], f["position"][g][:, 2], atol=1e-6)
        rot = _rotation(quat)
        np.testing.assert_allclose(obs["root_lin_vel"], np.einsum("nji,nj->ni", rot, f["velocity"][g]), atol=1e-5)
        np.testing.assert_allclose(obs["root_ang_vel"], f["angular_velocity"][g], atol=1e-6)
        np.testing.assert_allclose(obs["gravity"], -rot[:, 2, :], atol=1e-6)
        # with the root on the reference, tracking is about the joints: errors stay small under a holding policy
        assert (td["tracking_error"] < 0.05).all()


def _rotation(quat):
    from torchrl_mmppo.envs.motions import quat_to_matrix

    return quat_to_matrix(torch.as_tensor(quat)).numpy()


def test_no_ref_fraction_masks_reference_terms(library):
    env = _env(library, num_envs=40, no_ref_fraction=0.5)
    td = env.reset()
    mask = td["ref_mask"]
    assert 5 < int(mask.sum()) < 35
    for term in REFERENCE_TERMS:
        value = td["ref_observation", term]
        assert (value[~mask] == 0).all()
        assert (value[mask].abs().sum(-1) > 0).all()
    assert not _env(library, num_envs=4, no_ref_fraction=1.0).reset()["ref_mask"].any()
    assert _env(library, num_envs=4).reset()["ref_mask"].all()


def test_non_finite_action_raises_naming_envs(library):
    env = _env(library, num_envs=4)
    td = env.reset()
    action = torch.zeros(4, 56)
    action[1, 3] = float("nan")
    action[3, 0] = float("inf")
    with pytest.raises(ValueError, match=r"env indices \[1, 3\]"):
        env.step(td.set("action", action))


def test_out_of_range_actions_are_clipped(library):
    env = _env(library, num_envs=2)
    td = env.reset()
    action = torch.linspace(-3, 3, 56).expand(2, 56).clone()
    out = env.step(td.set("action", action))["next"]
    clipped = action.clamp(-1, 1)
    np.testing.assert_array_equal(_np(env.core.physics.ctrl)[:, env.core.walker.actuator_ids], clipped.numpy())
    torch.testing.assert_close(out["observation", "prev_action"], clipped)


def test_history_stacks_oldest_first(library):
    env = _env(library, num_envs=2, history=3)
    td = env.reset()
    first = td["observation", "joint_pos"]
    assert (first == first[:, -1:]).all()  # filled with the reset frame
    nxt = env.step(_hold_policy(env)(td))["next"]
    torch.testing.assert_close(nxt["observation", "joint_pos"][:, :-1], first[:, 1:])
    torch.testing.assert_close(nxt["observation", "joint_pos"][:, -1], nxt["privileged", "joint_pos"])


@pytest.mark.parametrize("fixed_base", [False, True])
def test_amp_observation_at_reset_equals_library_features(library, fixed_base):
    env = _env(library, num_envs=6, fixed_base=fixed_base)
    td = env.reset()
    expected = library.amp_features_at(td["clip_index"], td["frame_index"])
    # equal up to forward kinematics vs the stored end effectors (< 0.1 mm)
    torch.testing.assert_close(td["amp_observation"], expected, atol=1e-4, rtol=0)


def test_diagnostics_and_privileged_terms(library):
    env = _env(library, num_envs=2)
    td = env.reset()
    nxt = env.step(_hold_policy(env)(td))["next"]
    for key in ("tracking_error", "joint_error", "mpjpe", "mpjpe_local"):
        assert nxt[key].shape == (2, 1) and (nxt[key] >= 0).all()
    assert (nxt["frame_index"] == td["frame_index"] + 1).all()
    assert (nxt["clip_index"] == td["clip_index"]).all()
    torch.testing.assert_close(nxt["privileged", "tracking_error"], nxt["tracking_error"])
    assert (nxt["mpjpe"] < 200).all()  # millimetres, after one step of a holding policy


def test_reference_action_targets_the_next_reference_pose(library):
    core = MimicTask(num_envs=3, motion_library=library, seed=0, nthread=1)
    core.reset()
    action = _np(core.reference_action())
    g = _np(core.reference.start[core.clip] + core.frame + 1)
    lo, hi = core.walker.joint_range.T
    target = np.clip(_np(core.reference.fields["joints"])[g], lo, hi)  # a target outside the joint range saturates
    np.testing.assert_allclose(core.walker.action_to_pose(action), target, atol=1e-9)
    np.testing.assert_array_equal(_np(core.reference_action(0)),
                                  np.clip(core.walker.pose_to_action(_np(core.physics.qpos)[:, core.walker.joint_qposadr]), -1, 1))


def test_recording_for_rendering(library):
    env = _env(library, num_envs=2)
    td = env.reset()
    env.start_recording(1)
    for _ in range(3):
        td = env.step(_hold_policy(env)(td))["next"]
    agent, ref = env.stop_recording()
    assert agent.shape == ref.shape == (4, 63)
    np.testing.assert_array_equal(agent[-1], _np(env.core.physics.qpos)[1])
    np.testing.assert_array_equal(ref[-1], _np(env.core.reference_qpos(1)))


@pytest.mark.parametrize("history", [1, 2])
def test_mirror_twice_is_identity_on_env_data(library, history):
    env = _env(library, num_envs=3, history=history, no_ref_fraction=0.3)
    td = env.rollout(3, _hold_policy(env), break_when_any_done=False)
    mirror = env.mirror
    once = mirror.mirror_tensordict(td)
    twice = mirror.mirror_tensordict(once)
    for key in td.keys(True, True):
        torch.testing.assert_close(twice[key], td[key], atol=1e-5, rtol=0, msg=lambda m, k=key: f"{k}: {m}")
    # the mirror is not the identity: joints and lateral quantities change
    assert not torch.allclose(once["observation", "joint_pos"], td["observation", "joint_pos"])
    assert not torch.allclose(once["next", "ref_observation", "appendages"], td["next", "ref_observation", "appendages"])


def test_mirrored_state_gives_mirrored_observation(library):
    """Simulating the physically mirrored state yields the mirror of the observation (up to the model's asymmetry)."""
    from torchrl_mmppo.envs.cmu_mirror import CMUMirror

    core = MimicTask(num_envs=2, motion_library=library, seed=0, nthread=1)
    obs = core.reset()
    cmu = CMUMirror(core.walker)
    w = core.walker
    qpos, qvel = _np(core.physics.qpos).copy(), _np(core.physics.qvel).copy()
    p, q, j = cmu.mirror_pose(qpos[:, w.root_qposadr[:3]], qpos[:, w.root_qposadr[3:]], qpos[:, w.joint_qposadr])
    v, av, jv = cmu.mirror_velocity(qvel[:, w.root_dofadr[:3]], qvel[:, w.root_dofadr[3:]], qvel[:, w.joint_dofadr])
    qpos[:, w.root_qposadr[:3]], qpos[:, w.root_qposadr[3:]], qpos[:, w.joint_qposadr] = p, q, j
    qvel[:, w.root_dofadr[:3]], qvel[:, w.root_dofadr[3:]], qvel[:, w.joint_dofadr] = v, av, jv
    core.set_state(qpos, qvel)
    mirrored_obs = core._observe(reset_ids=torch.arange(2))[0]
    op = core.mirror_operator()
    for term in ("joint_pos", "joint_vel", "gravity", "root_lin_vel", "root_ang_vel", "end_effectors", "root_height"):
        expected = op.terms["observation"][term](torch.as_tensor(obs["observation", term]))
        got = torch.as_tensor(mirrored_obs["observation", term])
        torch.testing.assert_close(got, expected, atol=1e-2, rtol=0, msg=lambda m, t=term: f"{t}: {m}")



def test_clip_selection_and_collector(library):
    from torchrl.collectors import Collector

    clip_id = library.clip_ids[5]
    env = HumanoidMimicEnv(num_envs=2, clips=[clip_id], seed=0, nthread=1, termination_error_threshold=0.1)
    assert env.motion_library.clip_ids == [clip_id]
    collector = Collector(env, policy=None, frames_per_batch=20, total_frames=40)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and batches[0].batch_size == (2, 10)
    for batch in batches:
        assert (batch["clip_index"] == 0).all()
        assert batch["next", "done"].any()  # random actions end episodes; the collector resets them
        assert (batch["next", "frame_index"][~batch["next", "done"][..., 0]] > 0).all()


def test_diverged_simulation_terminates_only_that_env(library):
    # a threshold no tracking error reaches: only the physics failure can terminate
    core = MimicTask(num_envs=3, motion_library=library, seed=0, nthread=1, termination_error_threshold=1e9)
    core.reset()
    core.physics.qvel[1] = 1e12  # an exploding state in env 1 only
    _, _, terminated, _, _ = core.step(core.reference_action())
    assert terminated.tolist() == [False, True, False]


# ---------------------------------------------------------------- chosen starts: reset(clip_index=, frame_index=)
def _library_pose(library, clip, frame, lift=0.0):
    """``(root_pos, unit root_quat, joints)`` of the motion library at ``(clip, frame)``, float64."""
    g = int(library.starts[clip]) + int(frame)
    f = {k: library.fields[k][g].double().numpy() for k in ("position", "quaternion", "joints")}
    return f["position"] + np.array([0.0, 0.0, lift]), f["quaternion"] / np.linalg.norm(f["quaternion"]), f["joints"]


@pytest.mark.parametrize("fixed_base", [False, True])
def test_reset_at_clip_and_frame_puts_the_agent_on_that_reference_frame(library, fixed_base):
    env = _env(library, num_envs=3, fixed_base=fixed_base, no_ref_fraction=0.5)
    core, w = env.core, env.core.walker
    qpos = core.physics.qpos
    clips, frames = [4, 0, 31], [0, 17, int(core.num_start_frames[31]) - 1]
    td = env.reset(clip_index=torch.tensor(clips), frame_index=frames, ref_mask=torch.tensor([True, False, True]))
    assert td["clip_index"].tolist() == clips and td["frame_index"].tolist() == frames
    assert td["ref_mask"].tolist() == [True, False, True]
    assert (td["ref_observation", "joints"][1] == 0).all() and (td["ref_observation", "joints"][0] != 0).any()
    for i, (c, f) in enumerate(zip(clips, frames)):
        pos, quat, joints = _library_pose(library, c, f, lift=core.fixed_base_lift if fixed_base else 0.0)
        np.testing.assert_allclose(_np(qpos[i])[w.root_qposadr[:3]], pos, rtol=0, atol=1e-12)
        np.testing.assert_allclose(_np(qpos[i])[w.root_qposadr[3:]], quat, rtol=0, atol=1e-12)
        np.testing.assert_allclose(_np(qpos[i])[w.joint_qposadr], joints, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(_np(qpos[i]), _np(core.reference_qpos(i)))
    assert (td["joint_error"] == 0).all()
    # the library's stored body positions sit ~0.11 mm from the walker's forward kinematics of its own pose
    assert (td["mpjpe"] < 0.2).all() and (td["tracking_error"] < 1e-4).all()


def test_reset_at_draws_nothing_and_later_resets_are_random_again(library):
    env = _env(library, num_envs=4)
    env.reset()
    state = env.core.generator.get_state()
    td = env.reset(clip_index=7, ref_mask=True)  # scalars apply to every reset env; frame 0 by default
    assert td["clip_index"].tolist() == [7] * 4 and td["frame_index"].tolist() == [0] * 4
    assert torch.equal(env.core.generator.get_state(), state)
    again = env.reset()
    assert not torch.equal(env.core.generator.get_state(), state)
    assert set(zip(again["clip_index"].tolist(), again["frame_index"].tolist())) != {(7, 0)}


def test_partial_reset_at_leaves_other_envs_untouched(library):
    env = _env(library, num_envs=4)
    td = env.reset()
    for _ in range(3):
        td = env.step(_hold_policy(env)(td))["next"]
    core = env.core
    qpos, qvel = _np(core.physics.qpos).copy(), _np(core.physics.qvel).copy()
    clip, frame = _np(core.clip).copy(), _np(core.frame).copy()
    mask = torch.tensor([False, True, False, True])
    td["_reset"] = mask.unsqueeze(-1)
    out = env.reset(td.exclude("done", "terminated", "truncated"), clip_index=[2, 9], frame_index=[5, 0])
    keep, m = (~mask).numpy(), mask.numpy()
    np.testing.assert_array_equal(_np(core.physics.qpos)[keep], qpos[keep])
    np.testing.assert_array_equal(_np(core.physics.qvel)[keep], qvel[keep])
    assert _np(core.clip)[keep].tolist() == clip[keep].tolist() and _np(core.frame)[keep].tolist() == frame[keep].tolist()
    assert out["clip_index"].tolist() == [clip[0], 2, clip[2], 9]
    assert out["frame_index"].tolist() == [frame[0], 5, frame[2], 0]
    for i, (c, f) in zip(np.flatnonzero(m), [(2, 5), (9, 0)]):
        np.testing.assert_allclose(_np(core.physics.qpos)[i, core.walker.joint_qposadr], _library_pose(library, c, f)[2],
                                   atol=1e-12)


def test_reset_at_passes_through_transforms_and_keeps_env_specs(library):
    from torchrl.envs import StepCounter, TransformedEnv

    env = TransformedEnv(_env(library, num_envs=2), StepCounter())
    td = env.reset(clip_index=[1, 2], frame_index=[3, 4])
    assert td["clip_index"].tolist() == [1, 2] and td["frame_index"].tolist() == [3, 4]
    assert "clip_index" in td.keys() and not any(k.startswith("_") for k in td.keys())
    check_env_specs(env)
    with pytest.raises(TypeError, match="unknown keyword arguments \\['clips'\\]"):
        env.reset(clips=[1, 2])


def test_start_frames_follow_the_min_steps_rule(library):
    """The last valid start frame leaves exactly ``min_steps`` steps before truncation."""
    core = MimicTask(num_envs=1, motion_library=library, seed=0, nthread=1, termination_error_threshold=1e9,
                     ref_steps=3, min_steps=4)
    np.testing.assert_array_equal(_np(core.num_start_frames), library.lengths.numpy() - 3 - 4)
    core.reset(clip_index=[6], frame_index=[core.num_start_frames[6] - 1])
    truncated = [bool(core.step(core.prev_action)[3][0]) for _ in range(4)]
    assert truncated == [False, False, False, True]


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"clip_index": [0, 36]}, r"clip_index \[36\] out of range: valid clip indices are 0\.\.35"),
        ({"clip_index": [-1, 0]}, r"clip_index \[-1\] out of range"),
        ({"clip_index": [0, 1, 2]}, r"clip_index must have one entry per reset env \(2\), got shape \(3,\)"),
        ({"clip_index": [0, 1], "frame_index": [0]}, r"frame_index must have one entry per reset env \(2\)"),
        ({"clip_index": [0.0, 1.0]}, r"clip_index must hold integers"),
        ({"frame_index": [0, 1]}, r"frame_index needs clip_index"),
        ({"ref_mask": [1, 0]}, r"ref_mask must be boolean"),
        ({"clip_index": [0, 3], "frame_index": [0, -1]}, r"frame_index -1 of clip 3 .* valid start frames are 0\.\."),
    ],
)
def test_reset_at_bad_inputs_raise(library, kwargs, message):
    core = MimicTask(num_envs=2, motion_library=library, seed=0, nthread=1)
    core.reset()
    with pytest.raises(ValueError, match=message):
        core.reset(**kwargs)


def test_reset_at_frame_past_last_valid_start_raises_with_range(library):
    core = MimicTask(num_envs=2, motion_library=library, seed=0, nthread=1)
    last = int(core.num_start_frames[3]) - 1
    core.reset(clip_index=[3, 3], frame_index=[0, last])  # the boundary itself is valid (first reset, too)
    clip_id, length = library.clip_ids[3], int(library.lengths[3])
    expected = (f"frame_index {last + 1} of clip 3 ('{clip_id}', {length} frames) is not a valid start: "
                f"valid start frames are 0..{last}, leaving ref_steps=5 + min_steps=10 frames ahead")
    with pytest.raises(ValueError, match=re.escape(expected)):
        core.reset(np.array([False, True]), clip_index=[3], frame_index=[last + 1])
    short = MimicTask(num_envs=1, motion_library=library, nthread=1, min_steps=int(library.lengths.min()) - 5)
    c = int(library.lengths.argmin())
    with pytest.raises(ValueError, match="valid start frames are none"):
        short.reset(clip_index=[c])


def test_first_reset_with_a_partial_mask_starts_the_other_envs_at_random(library):
    core = MimicTask(num_envs=3, motion_library=library, seed=0, nthread=1)
    obs = core.reset(np.array([False, True, False]), clip_index=[5], frame_index=[2])
    assert (int(core.clip[1]), int(core.frame[1])) == (5, 2)
    assert {(int(core.clip[i]), int(core.frame[i])) for i in (0, 2)} != {(5, 2)}  # drawn at random (seed 0)
    assert (obs["joint_error"] == 0).all()  # every env, masked or not, starts on its reference pose
    for i in (0, 2):
        np.testing.assert_array_equal(_np(core.physics.qpos[i]), _np(core.reference_qpos(i)))
    assert torch.equal(obs["clip_index"], core.clip)
