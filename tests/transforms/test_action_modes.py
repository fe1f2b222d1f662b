"""The action modes: each transform's command (hand-computed), the default pose, the policy-action
mirror (equivariance and involution), the config key and its old alias, eval's zero-action control,
and refusals of a checkpoint used in another mode."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

from torchrl_mmppo.envs import HumanoidMimicEnv
from torchrl_mmppo.training import ConfigError, make_config
from torchrl_mmppo.transforms.action_modes import (
    ACTION_MODES,
    AbsoluteAction,
    DefaultOffsetAction,
    ReferenceResidualAction,
    make_action_mode,
    policy_action_mirror,
    zero_action_control,
)

TINY = ["run.progress=false", "run.num_threads=1", "run.update_threads=1", "run.eval_episodes=0", "run.render=false",
        "iterations=1", "env.num_envs=4", "ppo.steps_per_env=4", "ppo.num_epochs=1", "ppo.num_minibatches=1",
        "network.actor_kwargs={hidden_sizes: [16]}", "network.critic_kwargs={hidden_sizes: [16]}"]


@pytest.fixture(scope="module")
def env():
    e = HumanoidMimicEnv(num_envs=3, clips=["CMU_016_22"], seed=0)
    yield e
    e.close()


def test_default_pose_action_is_the_symmetrised_mean_walking_pose(env):
    from torchrl_mmppo.envs.motions import MotionLibrary

    walker = env.core.walker
    mean = MotionLibrary().fields["joints"].double().mean(0).numpy()  # all 36 bundled clips, not only env.clips
    action = np.clip(walker.pose_to_action(mean), -1, 1)  # dm_control's cmu_pose_to_actuation
    mirror = env.mirror.action
    expected = 0.5 * (action + mirror(torch.as_tensor(action, dtype=torch.float32)).double().numpy())
    got = env.default_pose_action()
    np.testing.assert_allclose(got.numpy(), expected, atol=1e-6)
    assert torch.allclose(mirror(got), got, atol=1e-6)  # a symmetric pose
    other = HumanoidMimicEnv(num_envs=1, clips=["CMU_069_20"], seed=0)
    assert torch.equal(other.default_pose_action(), got)  # one constant, whatever clips the env tracks
    other.close()


def test_each_mode_commands_its_formula(env):
    default = env.default_pose_action()
    a = torch.linspace(-1.5, 1.5, 3 * 56).reshape(3, 56)
    offset = TransformedEnv(env, DefaultOffsetAction(0.5, default))
    out = offset.transform.inv(TensorDict({"action": a}, [3]))["action"]
    torch.testing.assert_close(out, 0.5 * a + default, rtol=0, atol=1e-7)
    residual = TransformedEnv(env, ReferenceResidualAction(0.25))
    env.reset()
    out = residual.transform.inv(TensorDict({"action": a}, [3]))["action"]
    torch.testing.assert_close(out, 0.25 * a + env.reference_action(1), rtol=0, atol=1e-7)
    assert torch.equal(AbsoluteAction()._inv_apply_transform(a), a)


def test_the_zero_action_of_default_offset_holds_the_default_pose(env):
    """What the env receives: ``prev_action`` after one step is the clipped command."""
    tenv = TransformedEnv(env, make_action_mode("default_offset", 0.5, env.default_pose_action()))
    td = tenv.reset()
    td["action"] = torch.zeros(3, 56)
    _, nxt = tenv.step_and_maybe_reset(td)
    held = nxt["observation", "prev_action"].reshape(3, -1)[:, -56:]
    torch.testing.assert_close(held, env.default_pose_action().clamp(-1, 1).expand(3, -1), rtol=0, atol=1e-6)
    assert not torch.allclose(held, env.reference_action(0), atol=1e-3)  # not the reference pose


@pytest.mark.parametrize("mode", ACTION_MODES)
def test_policy_action_mirror_is_an_equivariant_involution(env, mode):
    """M(command(a)) == command(m(a)) for the env's affine action mirror M and the policy-action mirror m."""
    full = env.mirror.action
    m = policy_action_mirror(full, mode)
    a = torch.randn(64, 56, generator=torch.Generator().manual_seed(0)) * 0.2
    torch.testing.assert_close(m(m(a)), a, rtol=0, atol=1e-6)
    if mode == "default_offset":
        s, c = 0.5, env.default_pose_action()
        torch.testing.assert_close(full(s * a + c), s * m(a) + c, rtol=0, atol=1e-6)
    elif mode == "absolute":
        torch.testing.assert_close(full(a), m(a), rtol=0, atol=0)
    else:  # the mirrored reference pose's action is the mirror of the reference action: residuals mirror linearly
        ref = env.reference_action(1)[:1].expand(64, -1)
        torch.testing.assert_close(full(a + ref), m(a) + full(ref), rtol=0, atol=1e-6)
    if mode != "absolute":
        assert not torch.allclose(m(a), full(a), atol=1e-3)  # the affine offset is dropped


def test_action_mode_config_key_alias_and_bad_values():
    cfg = make_config("smoke", overrides=["env.action_mode=default_offset", "env.action_scale=0.25"])
    assert (cfg.stage1.env.action_mode, cfg.stage2.env.action_scale) == ("default_offset", 0.25)
    with pytest.raises(ConfigError, match=r"action_mode='offset': must be one of \['reference_residual', "
                                          r"'default_offset', 'absolute'\]"):
        make_config("smoke", overrides=["env.action_mode=offset"])
    for bad in ("0", "-1", "inf", "nan"):
        with pytest.raises(ConfigError, match="action_scale"):
            make_config("smoke", overrides=["env.action_mode=default_offset", f"env.action_scale={bad}"])
    old = make_config("smoke", overrides=["env.residual_actions=false", "env.residual_scale=0.5"])
    assert (old.stage2.env.action_mode, old.stage2.env.action_scale) == ("absolute", 0.5)
    with pytest.raises(ConfigError, match="old name of env.action_mode"):
        make_config("smoke", overrides=["env.residual_actions=true", "env.action_mode=absolute"])


def test_a_config_saved_before_the_rename_loads():
    from torchrl_mmppo.training.config import config_from_dict, config_to_dict

    data = config_to_dict(make_config("smoke"))
    for s in ("stage1", "stage2"):
        env = data[s]["env"]
        del env["action_mode"], env["action_scale"]
        env["residual_actions"], env["residual_scale"] = False, 0.5
    cfg = config_from_dict(data)
    assert (cfg.stage1.env.action_mode, cfg.stage2.env.action_scale) == ("absolute", 0.5)


def test_make_action_mode_refuses_what_it_cannot_build():
    with pytest.raises(ValueError, match="valid: \\['reference_residual', 'default_offset', 'absolute'\\]"):
        make_action_mode("joint_pos")
    with pytest.raises(ValueError, match="needs default_action"):
        make_action_mode("default_offset", 0.5)
    for bad in (0.0, -1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="positive finite"):
            DefaultOffsetAction(bad, torch.zeros(56))
    assert zero_action_control("default_offset")["name"] == "zero_offset"


@pytest.fixture(scope="module")
def offset_run(tmp_path_factory):
    """A tiny two-stage run in default_offset mode."""
    from torchrl_mmppo.training import train_run

    root = tmp_path_factory.mktemp("offset") / "run"
    train_run(preset="smoke", out=root, overrides=TINY + ["env.action_mode=default_offset", "env.action_scale=0.5"])
    return root


def test_eval_control_row_is_the_zero_action_of_the_mode(offset_run):
    from torchrl_mmppo.deploy.export import find_checkpoint
    from torchrl_mmppo.training.evaluate import evaluate_checkpoint, load_policy

    ckpt = find_checkpoint(offset_run)
    ev = evaluate_checkpoint(ckpt, clips=["CMU_016_22"], episodes=1, max_steps=10)
    assert ev["baseline"]["name"] == "zero_offset" and "default standing pose" in ev["baseline"]["description"]
    env, _, _, scfg = load_policy(ckpt, num_envs=1)
    assert scfg.env.action_mode == "default_offset"
    assert [type(t).__name__ for t in env.transform if "Action" in type(t).__name__] == ["DefaultOffsetAction"]
    env.close()
    with pytest.raises(ValueError, match="trained with env.action_mode='default_offset', not 'reference_residual'"):
        load_policy(ckpt, num_envs=1, action_mode="reference_residual")


def test_a_checkpoint_is_refused_in_another_mode(offset_run, tmp_path):
    from torchrl_mmppo.training import RunError, train_run

    with pytest.raises(RunError, match="'default_offset' -> 'absolute'"):
        train_run(resume=offset_run, overrides=["stage2.iterations=2", "env.action_mode=absolute"])
    with pytest.raises(RunError, match="stage 1 was trained with env.action_mode='default_offset', this stage uses "
                                       "'reference_residual'"):
        train_run(preset="smoke", stage=2, init_from=offset_run, out=tmp_path / "s2", overrides=TINY)
