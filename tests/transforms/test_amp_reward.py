import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs import TransformedEnv, check_env_specs
from torchrl.modules import ValueOperator
from torchrl.objectives.value import GAE

from torchrl_mmppo.modules import Discriminator
from torchrl_mmppo.objectives import style_reward
from torchrl_mmppo.transforms import StyleRewardTransform
from torchrl_mmppo.transforms.amp_reward import AMPReplay, expert_pairs, policy_pairs

torch.set_num_threads(1)


class PairGap(nn.Module):
    """Logit ``1 - ||x1 - x0 - step||^2``: 1 on an in-episode pair of the synthetic data, very negative across a reset."""

    def __init__(self, f, step):
        super().__init__()
        self.f, self.step = f, step

    def forward(self, x):
        gap = x[..., self.f:] - x[..., : self.f] - self.step
        return 1.0 - gap.pow(2).sum(-1, keepdim=True)


def gap_discriminator(f=3, step=0.1):
    disc = Discriminator(f, hidden=(), normalize=False)
    disc.mlp = PairGap(f, step)
    return disc


def random_discriminator(f=3, seed=0):
    torch.manual_seed(seed)
    return Discriminator(f, hidden=(16,), normalize=False)


def expected_style(disc, phi, phi1, loss_type="lsgan"):
    with torch.no_grad():
        return style_reward(disc(phi, phi1), loss_type)


# --- reward mixing ---------------------------------------------------------------------------------


@pytest.mark.parametrize("loss_type", ["lsgan", "bce"])
def test_batch_mode_writes_style_reward(make_batch, loss_type):
    batch = make_batch()
    disc = random_discriminator()
    r_task = batch["next", "reward"].clone()
    out = StyleRewardTransform(disc, loss_type=loss_type, mixing=None)(batch)
    expected = expected_style(disc, batch["amp_observation"], batch["next", "amp_observation"], loss_type)
    assert out["next", "style_reward"].shape == (4, 6, 1)
    torch.testing.assert_close(out["next", "style_reward"], expected)
    torch.testing.assert_close(out["next", "reward"], r_task, rtol=0, atol=0)


def test_interpolate_mixing(make_batch):
    batch = make_batch()
    r_task = batch["next", "reward"].clone()
    out = StyleRewardTransform(random_discriminator(), mixing="interpolate", style_weight=0.3)(batch)
    torch.testing.assert_close(out["next", "reward"], 0.7 * r_task + 0.3 * out["next", "style_reward"])


def test_add_mixing(make_batch):
    batch = make_batch()
    r_task = batch["next", "reward"].clone()
    out = StyleRewardTransform(random_discriminator(), mixing="add", amp_reward_scale=2.0)(batch)
    torch.testing.assert_close(out["next", "reward"], r_task + 2.0 * out["next", "style_reward"])


def test_coefficients_are_buffers_a_schedule_can_change(make_batch):
    t = StyleRewardTransform(random_discriminator(), mixing="add", amp_reward_scale=2.0)
    t.amp_reward_scale.fill_(0.0)
    batch = make_batch()
    r_task = batch["next", "reward"].clone()
    torch.testing.assert_close(t(batch)["next", "reward"], r_task)
    assert {"style_weight", "amp_reward_scale"} <= set(dict(t.named_buffers()))


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="interpolate"):
        StyleRewardTransform(random_discriminator(), mixing="sum")
    with pytest.raises(ValueError, match="style_weight"):
        StyleRewardTransform(random_discriminator(), style_weight=1.5)
    with pytest.raises(ValueError, match="lsgan"):
        StyleRewardTransform(random_discriminator(), loss_type="w")
    with pytest.raises(ValueError, match="under 'next'"):
        StyleRewardTransform(random_discriminator(), next_observation_key="amp_next")
    with pytest.raises(KeyError, match="amp_observation"):
        StyleRewardTransform(random_discriminator())(TensorDict({"next": {"reward": torch.zeros(2, 1)}}, [2]))


# --- regression spec 9 item 5: the style reward reaches the advantage ------------------------------


def test_style_reward_reaches_gae(make_batch):
    """Regression (spec 9 item 5): mixing happens in the batch BEFORE GAE, so the advantage sees it."""
    torch.manual_seed(0)
    critic = ValueOperator(nn.Linear(3, 1), in_keys=["observation"])
    gae = GAE(gamma=0.9, lmbda=0.8, value_network=critic, vectorized=True)
    batch = make_batch()
    with torch.no_grad():
        task_only = gae(batch.clone())["advantage"]
        mixed = StyleRewardTransform(random_discriminator(), mixing="add", amp_reward_scale=0.5)(batch.clone())
        adv = gae(mixed)["advantage"]
    r_style = mixed["next", "style_reward"]
    assert (adv - task_only).abs().max() > 1e-3
    # GAE is linear in the reward for a fixed critic: the change is the discounted, done-cut sum of 0.5 r_style.
    done = batch["next", "done"].squeeze(-1)
    delta = torch.zeros_like(adv)
    for t in reversed(range(batch.shape[1])):
        carry = 0.0 if t + 1 == batch.shape[1] else delta[:, t + 1] * (~done[:, t, None])
        delta[:, t] = 0.5 * r_style[:, t] + 0.9 * 0.8 * carry
    torch.testing.assert_close(adv - task_only, delta, atol=1e-5, rtol=1e-5)


# --- regression spec 9 item 6: pairs never cross a reset -------------------------------------------


def test_batch_pairs_never_cross_a_reset(make_batch):
    batch = make_batch(done_at=2)
    disc = gap_discriminator()
    out = StyleRewardTransform(disc, mixing=None)(batch)
    r = out["next", "style_reward"]
    torch.testing.assert_close(r, torch.ones_like(r))
    across = expected_style(disc, batch["amp_observation"][:, 2], batch["amp_observation"][:, 3])
    torch.testing.assert_close(across, torch.zeros_like(across))
    pairs = policy_pairs(batch)
    torch.testing.assert_close(pairs["next", "amp_observation"] - pairs["amp_observation"], torch.full((24, 3), 0.1))


def test_env_transform_pairs_never_cross_a_reset(toy_env):
    disc = gap_discriminator(2, step=1.0)
    env = TransformedEnv(toy_env, StyleRewardTransform(disc, mixing="add", amp_reward_scale=1.0))
    check_env_specs(env)
    td = env.rollout(8, policy=lambda td: td.set("action", torch.zeros(3, 2)), break_when_any_done=False)
    assert td["next", "done"].any(), "the rollout must contain resets"
    torch.testing.assert_close(td["next", "style_reward"], torch.ones(3, 8, 1))
    r_task = -td["next", "observation"].mean(-1, keepdim=True) / 100.0
    torch.testing.assert_close(td["next", "reward"], r_task + 1.0)
    done = td["next", "done"].squeeze(-1)
    n, t = done[:, :-1].nonzero()[0].tolist()
    assert (td["amp_observation"][n, t + 1] - td["next", "amp_observation"][n, t]).abs().min() > 50


def test_env_reward_spec_gets_style_reward(toy_env):
    env = TransformedEnv(toy_env, StyleRewardTransform(random_discriminator(2), mixing=None))
    assert ("style_reward" in env.full_reward_spec.keys()) and env.full_reward_spec["style_reward"].shape == (3, 1)


# --- AMP data helpers ------------------------------------------------------------------------------


def test_policy_pairs_flatten_and_drop_padding(make_batch):
    batch = make_batch()
    assert policy_pairs(batch).batch_size == (24,)
    mask = torch.ones(4, 6, dtype=torch.bool)
    mask[:, 4:] = False
    batch.set(("collector", "mask"), mask)
    assert policy_pairs(batch).batch_size == (16,)
    with pytest.raises(KeyError, match="amp_observation"):
        policy_pairs(batch.exclude("amp_observation"))


def test_expert_pairs_validate_the_sampler():
    td = expert_pairs(lambda n: (torch.zeros(n, 3), torch.ones(n, 3)), 5)
    assert td["expert", "amp_observation"].shape == (5, 3)
    with pytest.raises(ValueError, match="\\[n=5, F\\]"):
        expert_pairs(lambda n: (torch.zeros(n + 1, 3), torch.ones(n + 1, 3)), 5)
    with pytest.raises(ValueError, match="mismatched"):
        expert_pairs(lambda n: (torch.zeros(n, 3), torch.ones(n, 2)), 5)


def test_amp_replay_mixes_current_and_past_pairs(make_batch):
    calls = []

    def sampler(n):
        calls.append(n)
        return torch.full((n, 3), -1.0), torch.full((n, 3), -2.0)

    torch.manual_seed(0)
    replay = AMPReplay(sampler, capacity=1000, replay_fraction=0.5, generator=torch.Generator().manual_seed(0))
    old = make_batch(seed=1, done_at=-1)
    old["amp_observation"] -= 20.0
    old["next", "amp_observation"] -= 20.0
    replay.extend(old)
    replay.extend(make_batch(seed=2, done_at=-1))
    out = replay.sample(400)
    assert out.batch_size == (400,) and calls == [400]
    assert (out["expert", "amp_observation"] == -1).all() and (out["expert", "next_amp_observation"] == -2).all()
    torch.testing.assert_close(out["next", "amp_observation"] - out["amp_observation"], torch.full((400, 3), 0.1))
    from_old = (out["amp_observation"][:, 0] < -10).sum().item()
    assert 60 < from_old < 140  # 200 replayed pairs, drawn from a buffer holding both rollouts equally


def test_amp_replay_without_capacity_uses_current_rollout_only(make_batch):
    replay = AMPReplay(lambda n: (torch.zeros(n, 3), torch.zeros(n, 3)))
    with pytest.raises(RuntimeError, match="extend"):
        replay.sample(4)
    old = make_batch(seed=1)
    old["amp_observation"] -= 20.0
    replay.extend(old)
    replay.extend(make_batch(seed=2))
    assert replay.buffer is None
    assert (replay.sample(64)["amp_observation"] > -10).all()


def test_amp_replay_feeds_amp_loss(make_batch):
    from torchrl_mmppo.objectives import AMPLoss

    replay = AMPReplay(lambda n: (torch.randn(n, 3), torch.randn(n, 3)), capacity=50)
    replay.extend(make_batch())
    out = AMPLoss(Discriminator(3, hidden=(8,)))(replay.sample(16))
    assert torch.isfinite(out["loss_discriminator"]) and torch.isfinite(out["loss_gradient_penalty"])
