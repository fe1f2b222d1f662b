import copy

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs import TransformedEnv, check_env_specs
from torchrl.envs.transforms import RNDTransform as TorchRLRNDTransform

from torchrl_mmppo.transforms import RNDTransform

torch.set_num_threads(1)


def nets(d=2, e=8, seed=0):
    torch.manual_seed(seed)
    target = nn.Sequential(nn.Linear(d, 32), nn.ReLU(), nn.Linear(32, e))
    predictor = nn.Sequential(nn.Linear(d, 32), nn.ReLU(), nn.Linear(32, e))
    return target, predictor


def batch_of(states, reward=None):
    """A ``[1, T]`` rollout-shaped batch whose next observations are ``states`` ``[T, d]``."""
    t = states.shape[0]
    reward = torch.zeros(t, 1) if reward is None else reward
    return TensorDict({"next": {"observation": states, "reward": reward}}, [t]).unsqueeze(0)


def test_is_a_torchrl_rnd_transform_with_its_keys():
    rnd = RNDTransform(*nets())
    assert isinstance(rnd, TorchRLRNDTransform)
    assert rnd.in_keys == ["observation"] and rnd.out_keys == ["intrinsic_reward"]
    assert not any(p.requires_grad for p in rnd.target_network.parameters())


def test_mse_mode_reproduces_torchrl_exactly(toy_env):
    target, predictor = nets()
    ours = RNDTransform(copy.deepcopy(target), copy.deepcopy(predictor), error="mse", add_to_reward=False)
    theirs = TorchRLRNDTransform(copy.deepcopy(target), copy.deepcopy(predictor))
    policy = lambda td: td.set("action", torch.full((3, 2), 0.5))  # noqa: E731
    torch.manual_seed(0)
    a = TransformedEnv(toy_env, ours).train().rollout(7, policy=policy, break_when_any_done=False)
    b = TransformedEnv(type(toy_env)(), theirs).train().rollout(7, policy=policy, break_when_any_done=False)
    assert ours.obs_rms.count.item() > 20
    torch.testing.assert_close(a["next", "intrinsic_reward"], b["next", "intrinsic_reward"], rtol=0, atol=0)
    torch.testing.assert_close(a["next", "reward"], b["next", "reward"], rtol=0, atol=0)
    torch.testing.assert_close(ours.obs_rms.var, theirs.obs_rms.var, rtol=0, atol=0)


def test_l2_error_by_hand():
    target, predictor = nn.Linear(2, 3), nn.Linear(2, 3)
    rnd = RNDTransform(target, predictor, normalize_obs=False, normalize_reward=False, add_to_reward=False)
    s = torch.randn(5, 2)
    out = rnd(batch_of(s))["next", "intrinsic_reward"].reshape(5)
    with torch.no_grad():
        expected = (s @ (predictor.weight - target.weight).T + predictor.bias - target.bias).norm(dim=-1)
    torch.testing.assert_close(out, expected)


def test_several_in_keys_are_concatenated():
    target, predictor = nn.Linear(5, 4), nn.Linear(5, 4)
    rnd = RNDTransform(
        target, predictor, in_keys=[("observation", "a"), ("observation", "b")], normalize_obs=False,
        normalize_reward=False, add_to_reward=False,
    )
    a, b = torch.randn(1, 3, 2), torch.randn(1, 3, 1, 3)
    td = TensorDict({"next": {"observation": {"a": a, "b": b}}}, [1, 3])
    state = torch.cat([a, b.reshape(1, 3, 3)], -1)
    with torch.no_grad():
        expected = (predictor(state) - target(state)).norm(dim=-1, keepdim=True)
    torch.testing.assert_close(rnd(td)["next", "intrinsic_reward"], expected)
    with pytest.raises(KeyError, match="'observation', 'a'"):
        rnd(TensorDict({"next": {"observation": {"b": b}}}, [1, 3]))


def test_weighted_bonus_is_added_to_the_reward_with_control_dt():
    rnd = RNDTransform(*nets(), weight=2.0, control_dt=0.03)
    r_task = torch.randn(6, 1)
    out = rnd(batch_of(torch.randn(6, 2), r_task.clone()))
    torch.testing.assert_close(out["next", "reward"][0], r_task + 2.0 * 0.03 * out["next", "intrinsic_reward"][0])


def test_schedules():
    make = lambda **kw: RNDTransform(*nets(), weight=1.0, final_weight=0.0, **kw)  # noqa: E731
    steps = torch.tensor([0, 50, 100, 150, 200, 300])
    torch.testing.assert_close(make().weight_at(steps), torch.ones(6))
    torch.testing.assert_close(make(weight_schedule="step", final_step=150).weight_at(steps), torch.tensor([1.0, 1, 1, 0, 0, 0]))
    torch.testing.assert_close(
        make(weight_schedule="linear", initial_step=100, final_step=200).weight_at(steps),
        torch.tensor([1.0, 1.0, 1.0, 0.5, 0.0, 0.0]),
    )
    with pytest.raises(ValueError, match="constant.*step.*linear"):
        make(weight_schedule="cosine")
    with pytest.raises(ValueError, match="final_step > initial_step"):
        make(weight_schedule="linear", initial_step=10, final_step=10)
    with pytest.raises(ValueError, match="l2.*mse"):
        RNDTransform(*nets(), error="l1")


def test_schedule_follows_env_steps_in_env_and_batch_modes(toy_env):
    kw = dict(weight=1.0, final_weight=0.0, weight_schedule="linear", initial_step=2, final_step=6, control_dt=0.5)
    rnd = RNDTransform(*nets(), **kw)
    env = TransformedEnv(toy_env, rnd)
    assert not rnd.training  # TorchRL puts an env's transforms in eval mode ...
    rnd.freeze()
    env.rollout(2, policy=lambda td: td.set("action", torch.zeros(3, 2)))
    assert rnd.env_steps.item() == 0, "frozen: nothing is counted"
    rnd.unfreeze()
    td = env.rollout(8, policy=lambda td: td.set("action", torch.zeros(3, 2)), break_when_any_done=False)
    assert rnd.env_steps.item() == 8, "... which does not stop an env-side RNDTransform"
    w = torch.tensor([1.0, 1.0, 1.0, 0.75, 0.5, 0.25, 0.0, 0.0]).reshape(1, 8, 1)
    r_task = -td["next", "observation"].mean(-1, keepdim=True) / 100.0
    torch.testing.assert_close(td["next", "reward"], r_task + 0.5 * w * td["next", "intrinsic_reward"])
    offline = RNDTransform(*nets(), **kw)
    batch = TensorDict({"next": {"observation": torch.randn(3, 8, 2), "reward": torch.zeros(3, 8, 1)}}, [3, 8])
    out = offline(batch)
    torch.testing.assert_close(out["next", "reward"], 0.5 * w * out["next", "intrinsic_reward"])
    assert offline.env_steps.item() == 8
    offline.eval()
    offline(batch.clone())
    assert offline.env_steps.item() == 8


def test_env_specs_are_consistent(toy_env):
    check_env_specs(TransformedEnv(toy_env, RNDTransform(*nets())))


# --- regression spec 9 item 7: the predictor's optimizer really steps ------------------------------


def test_update_steps_the_predictor_and_never_the_target():
    rnd = RNDTransform(*nets())
    target_before = copy.deepcopy(rnd.target_network.state_dict())
    predictor_before = copy.deepcopy(rnd.predictor_network.state_dict())
    batch = batch_of(torch.randn(64, 2))
    rnd(batch)
    for _ in range(5):
        rnd.update(batch)
    for k, v in rnd.target_network.state_dict().items():
        assert torch.equal(v, target_before[k]), f"target parameter {k} changed"
    changed = [k for k, v in rnd.predictor_network.state_dict().items() if not torch.equal(v, predictor_before[k])]
    assert changed == list(predictor_before), "every predictor parameter must move after update()"


def test_intrinsic_reward_on_a_repeated_state_decays():
    """Regression (spec 9 item 7): training on a visited state lowers its bonus; a novel state keeps a high one."""
    rnd = RNDTransform(*nets(), normalize_reward=False, lr=3e-3)
    g = torch.Generator().manual_seed(0)
    visited = torch.randn(32, 2, generator=g)
    rnd(batch_of(visited))  # training mode: fixes the observation statistics
    rnd.eval()
    first = rnd(batch_of(visited.clone()))["next", "intrinsic_reward"].mean().item()
    novel = torch.randn(32, 2, generator=g) * 4 + 8
    losses = [rnd.update(batch_of(visited)).item() for _ in range(300)]
    after = rnd(batch_of(visited.clone()))["next", "intrinsic_reward"].mean().item()
    after_novel = rnd(batch_of(novel))["next", "intrinsic_reward"].mean().item()
    assert losses[-1] < 0.1 * losses[0]
    assert after < 0.3 * first
    assert after_novel > 3 * after


def test_state_dict_round_trip_keeps_statistics_and_counters(toy_env):
    rnd = RNDTransform(*nets(), weight_schedule="step", final_step=3, final_weight=0.0)
    TransformedEnv(toy_env, rnd).train().rollout(5, policy=lambda td: td.set("action", torch.zeros(3, 2)), break_when_any_done=False)
    rnd.update(batch_of(torch.randn(16, 2)))
    state = rnd.state_dict()
    assert {"_obs_rms.mean", "_obs_rms.var", "_obs_rms.count", "_reward_rms.var", "env_steps", "weight"} <= set(state)
    fresh = RNDTransform(*nets(seed=5), weight_schedule="step", final_step=3, final_weight=0.0)
    fresh.load_state_dict(state)
    assert rnd.env_steps.item() == 5
    for k, v in state.items():
        assert torch.equal(fresh.state_dict()[k], v), k
    fresh.eval(), rnd.eval()
    probe = batch_of(torch.randn(4, 2))
    torch.testing.assert_close(fresh(probe.clone())["next", "reward"], rnd(probe.clone())["next", "reward"], rtol=0, atol=0)
    fresh.optimizer.load_state_dict(rnd.optimizer.state_dict())
    assert fresh.optimizer.state_dict()["state"].keys() == rnd.optimizer.state_dict()["state"].keys()


def test_loss_uses_torchrl_rndloss_and_shares_obs_stats():
    from torchrl.objectives import RNDLoss

    rnd = RNDTransform(*nets())
    assert isinstance(rnd.loss_module, RNDLoss)
    assert not any(name.startswith("loss_module") for name in rnd.state_dict())
    batch = batch_of(torch.randn(8, 2) * 5 + 3)
    rnd(batch)
    loss = rnd.loss(batch)
    s = rnd.obs_rms.normalize(batch["next", "observation"]).clamp(-5, 5)
    with torch.no_grad():
        expected = (rnd.predictor_network(s) - rnd.target_network(s)).pow(2).mean()
    torch.testing.assert_close(loss.detach(), expected)


def test_env_side_statistics_advance_in_eval_mode_until_frozen(toy_env):
    rnd = RNDTransform(*nets(), normalize_reward=True)
    env = TransformedEnv(toy_env, rnd)
    policy = lambda td: td.set("action", torch.zeros(3, 2))  # noqa: E731
    env.rollout(4, policy=policy, break_when_any_done=False)
    assert not rnd.training and rnd.env_steps.item() == 4
    stats = {k: v.clone() for k, v in rnd.state_dict().items() if "rms" in k}
    assert stats and all(v.abs().sum() > 0 for k, v in stats.items() if k.endswith("count"))
    rnd.freeze()
    env.rollout(3, policy=policy, break_when_any_done=False)
    assert rnd.env_steps.item() == 4
    for k, v in rnd.state_dict().items():
        if k in stats:
            assert torch.equal(v, stats[k]), k
