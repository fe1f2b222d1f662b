"""Exact collection state (save / restore) and the failure-curriculum hooks: start weights, threshold."""
import pytest
import torch
from tensordict import TensorDict

from torchrl_mmppo.envs.humanoid_mimic import HumanoidMimicEnv

torch.set_num_threads(1)


def _env(library, **kwargs):
    kwargs.setdefault("seed", 0)
    return HumanoidMimicEnv(num_envs=kwargs.pop("num_envs", 4), motion_library=library, nthread=1, **kwargs)


def _run(env, td, steps, seed):
    """``steps`` of a noisy reference-holding policy through ``step_and_maybe_reset`` (random automatic resets)."""
    noise = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(steps):
        td["action"] = env.reference_action() + 0.6 * torch.randn(env.batch_size + (56,), generator=noise)
        full, td = env.step_and_maybe_reset(td)
        out.append(full.clone())
    return torch.stack(out), td


def test_save_step_load_step_is_bit_identical(library):
    # a tight threshold and reference-free episodes: the k steps include automatic resets that draw from the generator
    env = _env(library, history=2, no_ref_fraction=0.5, termination_error_threshold=0.08)
    td = env.reset()
    _, td = _run(env, td, 3, seed=0)
    saved, saved_td = env.state_dict(), td.clone()
    first, _ = _run(env, td, 12, seed=1)
    assert first["next", "done"].any()  # the replay covers resets
    env.load_state_dict(saved)
    again, _ = _run(env, saved_td.clone(), 12, seed=1)
    assert (again == first).all()
    # the same state loaded into another env (other seed) replays the same steps
    other = _env(library, seed=123, history=2, no_ref_fraction=0.5, termination_error_threshold=0.08)
    other.reset()
    other.load_state_dict(saved)
    replay, _ = _run(other, saved_td.clone(), 12, seed=1)
    assert (replay == first).all()


def test_state_dict_is_a_copy_and_checks_its_shape(library):
    env = _env(library)
    env.reset()
    saved = env.state_dict()
    qpos = saved["physics"]["qpos"].clone()
    env.step(env.reset().set("action", env.reference_action()))
    assert torch.equal(saved["physics"]["qpos"], qpos)  # stepping does not change a saved state
    with pytest.raises(ValueError, match="task state is for 4 envs, this task has 2"):
        _env(library, num_envs=2).load_state_dict(saved)
    with pytest.raises(ValueError, match=r"history buffer 'joint_pos' has shape \(4, 1, 56\), expected \(4, 3, 56\)"):
        _env(library, history=3).load_state_dict(saved)
    from torchrl.envs import StepCounter, TransformedEnv

    wrapped = TransformedEnv(env, StepCounter())
    assert isinstance(wrapped.state_dict(), dict)  # nn.Module's recursion is not broken by the env's state_dict


def test_start_weights_choose_the_random_starts(library):
    env = _env(library, num_envs=64)
    task = env.task
    starts = task.num_start_frames
    weights = env.start_weights
    assert weights.shape == (int(starts.sum()),) and (weights == 1).all()
    offsets = task.start_offsets
    assert torch.equal(env.num_start_frames, starts) and torch.equal(env.start_offsets, offsets)
    assert offsets[0] == 0 and torch.equal(offsets[1:], torch.cumsum(starts, 0)[:-1])
    one_hot = torch.zeros_like(weights)
    one_hot[offsets[7] + 11] = 2.5
    env.start_weights = one_hot
    td = env.reset()
    assert (td["clip_index"] == 7).all() and (td["frame_index"] == 11).all()
    # two starts weighted 3 : 1
    two = torch.zeros_like(weights)
    two[offsets[2] + 4], two[offsets[30]] = 3.0, 1.0
    env.start_weights = two
    counts = torch.zeros(2)
    for _ in range(20):
        td = env.reset()
        counts += torch.stack([(td["clip_index"] == 2).sum(), (td["clip_index"] == 30).sum()]).float()
    assert counts.sum() == 20 * 64
    share = float(counts[0] / counts.sum())
    assert abs(share - 0.75) < 0.05  # 1280 draws: the binomial standard deviation is 0.012
    assert set(td["frame_index"][td["clip_index"] == 30].tolist()) == {0}


@pytest.mark.parametrize(
    "weights, message",
    [
        (lambda w: w[:-1], r"start_weights must have shape \(\d+,\): one weight per valid \(clip, start frame\)"),
        (lambda w: w.reshape(1, -1), r"start_weights must have shape"),
        (lambda w: w.index_fill(0, torch.tensor([5]), -1.0), r"start_weights must be >= 0; negative at \[5\]"),
        (lambda w: w.index_fill(0, torch.tensor([3]), float("nan")), r"start_weights must be finite; non-finite at \[3\]"),
        (lambda w: torch.zeros_like(w), r"start_weights are all zero"),
        (lambda w: w.bool(), r"start_weights must be real numbers"),
    ],
)
def test_bad_start_weights_raise(library, weights, message):
    env = _env(library)
    before = env.start_weights
    with pytest.raises(ValueError, match=message):
        env.start_weights = weights(env.start_weights)
    assert torch.equal(env.start_weights, before)  # unchanged


def test_termination_threshold_is_settable_between_steps(library):
    env = _env(library)
    td = env.reset()
    env.termination_error_threshold = 1e-6  # any drift off the reference now terminates
    out = env.step(td.set("action", env.reference_action()))["next"]
    assert out["terminated"].all() and env.task.termination_error_threshold == 1e-6
    env.termination_error_threshold = 10.0
    td = env.reset()
    out = env.step(td.set("action", env.reference_action()))["next"]
    assert not out["terminated"].any()
    # the comic reward's termination term uses the threshold too: 0.5 * (1 - error / threshold)
    reward = env.task.evaluate()["reward_terms"]["comic"]
    expected = 0.5 * (1 - env.task.evaluate()["tracking_error"] / 10.0)
    assert bool((reward > expected).all())
    for bad in (0.0, -1.0, float("inf"), "0.3"):
        with pytest.raises(ValueError, match="termination_error_threshold must be a positive finite number"):
            env.termination_error_threshold = bad


def test_reference_action_is_public_float32_and_matches_the_task(library):
    env = _env(library)
    env.reset()
    action = env.reference_action()
    assert action.dtype == torch.float32 and action.shape == (4, 56)
    assert torch.equal(action, env.task.reference_action(1).float())
    assert torch.equal(env.core.reference_action(2), env.task.reference_action(2))
    with pytest.raises(ValueError, match="steps_ahead must be a non-negative integer, got -1"):
        env.reference_action(-1)
    td = TensorDict({"action": action}, [4])
    assert env.action_spec.is_in(td["action"])


def test_partial_reset_computes_only_reset_envs_and_equals_a_full_recompute(library):
    """After a step, a partial reset reuses the other envs' observation rows; a full recompute gives the same bits."""
    runs = []
    for reuse in (True, False):
        env = _env(library, num_envs=6, history=2, no_ref_fraction=0.3, termination_error_threshold=0.08)
        task = env.task
        if not reuse:
            plain_reset = task.reset

            def reset(*args, _plain=plain_reset, _task=task, **kwargs):
                _task._last_obs = None  # forces the observation of every env to be computed
                return _plain(*args, **kwargs)

            task.reset = reset
        td = env.reset()
        out, _ = _run(env, td, 15, seed=4)
        assert out["next", "done"].any() and not out["next", "done"].all()  # partial resets happened
        runs.append(out)
    assert (runs[0] == runs[1]).all()


def test_curriculum_setters_reach_the_env_through_a_transformed_env(library):
    from torchrl.envs import StepCounter, TransformedEnv

    env = TransformedEnv(_env(library), StepCounter())
    weights = torch.zeros_like(env.start_weights)
    weights[int(env.start_offsets[3]) + 2] = 1.0
    env.set_start_weights(weights)
    env.set_termination_error_threshold(0.2)
    assert torch.equal(env.base_env.start_weights, weights) and env.base_env.termination_error_threshold == 0.2
    td = env.reset()
    assert (td["clip_index"] == 3).all() and (td["frame_index"] == 2).all()


def test_reset_with_an_all_false_mask_starts_nothing_and_returns_the_last_observation(library):
    env = _env(library, num_envs=3)
    task = env.task
    task.reset()
    task.step(env.reference_action().to(task.dtype))
    before = {k: v.clone() for k, v in task._last_obs.items()}
    clip, frame = task.clip.clone(), task.frame.clone()
    obs = task.reset(torch.zeros(3, dtype=torch.bool))
    assert torch.equal(task.clip, clip) and torch.equal(task.frame, frame)
    assert set(obs) == set(before) and all(torch.equal(obs[k], before[k]) for k in before)
