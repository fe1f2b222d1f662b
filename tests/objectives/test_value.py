"""ReuseValueGAE gives TorchRL's GAE results while running the critic once per distinct observation."""
import math
import re

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.objectives.value import GAE

from torchrl_mmppo.objectives import ReuseValueGAE
from torchrl_mmppo.objectives.value import time_breaks

E, T, D = 6, 12, 4
KEYS = ["advantage", "value_target", "state_value", ("next", "state_value")]


class CountingCritic(nn.Module):
    """A small critic over ``(obs, mask)`` that counts the rows it evaluates."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.net = nn.Sequential(nn.Linear(D + 1, 16), nn.Tanh(), nn.Linear(16, 1))
        self.rows = 0

    def forward(self, obs, mask):
        self.rows += obs.shape[:-1].numel()
        return self.net(torch.cat([obs, mask.unsqueeze(-1).to(obs.dtype)], -1))


def make_rollout(seed=0):
    """A collector-like rollout: next obs = the following step's obs, except after a done and at the end."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(E, T + 1, D, generator=g)
    mask = torch.rand(E, T + 1, generator=g) > 0.3
    done = torch.zeros(E, T, 1, dtype=torch.bool)
    done[0, 3] = done[2, 7] = done[4, 0] = done[5, 10] = True
    truncated = torch.zeros_like(done)
    truncated[2, 7] = truncated[5, 10] = True
    next_obs, next_mask = obs[:, 1:].clone(), mask[:, 1:].clone()
    d = done.squeeze(-1)
    next_obs[d] = torch.randn(int(d.sum()), D, generator=g)  # the episode's final observation
    next_mask[d] = ~next_mask[d]
    return TensorDict({
        "obs": obs[:, :T], "mask": mask[:, :T],
        "next": {"obs": next_obs, "mask": next_mask, "reward": torch.rand(E, T, 1, generator=g),
                 "done": done, "terminated": done & ~truncated, "truncated": truncated},
    }, [E, T])


def critic_module():
    return TensorDictModule(CountingCritic(), in_keys=["obs", "mask"], out_keys=["state_value"])


@pytest.mark.parametrize("average_gae", [False, True])
def test_same_advantages_and_values_as_torchrl_gae(average_gae):
    critic = critic_module()
    rollout = make_rollout()
    theirs = GAE(gamma=0.95, lmbda=0.9, value_network=critic, average_gae=average_gae)(rollout.clone())
    ours = ReuseValueGAE(gamma=0.95, lmbda=0.9, value_network=critic, average_gae=average_gae)(rollout.clone())
    for key in KEYS:
        torch.testing.assert_close(ours[key], theirs[key], rtol=0, atol=1e-6)
    assert ours["advantage"].abs().sum() > 0


def test_critic_runs_once_per_distinct_observation():
    critic = critic_module()
    ReuseValueGAE(gamma=0.95, lmbda=0.9, value_network=critic)(make_rollout())
    # E*T observations, plus the next observation of the last step of each env and of the 4 dones
    assert critic.module.rows == E * T + E + 4
    critic.module.rows = 0
    GAE(gamma=0.95, lmbda=0.9, value_network=critic, deactivate_vmap=True)(make_rollout())
    assert critic.module.rows == 2 * E * T


def test_a_next_observation_that_differs_is_evaluated_not_reused():
    # equality is checked, not assumed from the done flags: a changed next obs without a done
    critic = critic_module()
    rollout = make_rollout()
    rollout["next", "obs"][1, 5] += 1.0
    ours = ReuseValueGAE(gamma=0.95, lmbda=0.9, value_network=critic)(rollout.clone())
    theirs = GAE(gamma=0.95, lmbda=0.9, value_network=critic)(rollout.clone())
    torch.testing.assert_close(ours["next", "state_value"], theirs["next", "state_value"], rtol=0, atol=1e-6)
    with torch.no_grad():
        expected = critic.module.net(torch.cat([rollout["next", "obs"][1, 5], rollout["next", "mask"][1, 5, None].float()]))
    assert math.isclose(float(ours["next", "state_value"][1, 5]), float(expected), abs_tol=1e-6)


def test_a_next_observation_differing_only_in_a_second_key_is_evaluated():
    """Every in_key is compared: next obs equal to the following step's, only the next mask flipped."""
    critic = critic_module()
    rollout = make_rollout()
    for e, t in ((1, 5), (3, 8)):  # no done there: the next obs is obs[t + 1]
        assert torch.equal(rollout["next", "obs"][e, t], rollout["obs"][e, t + 1])
        rollout["next", "mask"][e, t] = ~rollout["mask"][e, t + 1]
    ours = ReuseValueGAE(gamma=0.95, lmbda=0.9, value_network=critic)(rollout.clone())
    rows, critic.module.rows = critic.module.rows, 0
    theirs = GAE(gamma=0.95, lmbda=0.9, value_network=critic)(rollout.clone())
    for key in KEYS:
        torch.testing.assert_close(ours[key], theirs[key], rtol=0, atol=1e-6, msg=lambda m, key=key: f"{key}: {m}")
    assert rows == E * T + E + 4 + 2  # the two are evaluated
    for e, t in ((1, 5), (3, 8)):
        with torch.no_grad():
            expected = critic.module.net(torch.cat([rollout["next", "obs"][e, t], rollout["next", "mask"][e, t, None].float()]))
        assert math.isclose(float(ours["next", "state_value"][e, t]), float(expected), abs_tol=1e-6)
        assert abs(float(expected) - float(ours["state_value"][e, t + 1])) > 1e-3  # reusing it would show


def test_skip_existing_reads_stored_values_and_evaluates_only_differing_next_obs():
    critic = critic_module()
    rollout = make_rollout()
    with torch.no_grad():
        stored = critic(rollout.select("obs", "mask").clone())["state_value"]
    rollout["state_value"] = stored
    critic.module.rows = 0
    ours = ReuseValueGAE(gamma=0.95, lmbda=0.9, value_network=critic, skip_existing=True)(rollout.clone())
    assert critic.module.rows == E + 4
    theirs = GAE(gamma=0.95, lmbda=0.9, value_network=critic)(make_rollout())
    for key in KEYS:
        torch.testing.assert_close(ours[key], theirs[key], rtol=0, atol=1e-6)
    # the stored values are what it uses: a shifted store shifts value and reused next values
    rollout["state_value"] = stored + 1.0
    shifted = ReuseValueGAE(gamma=0.95, lmbda=0.9, value_network=critic, skip_existing=True)(rollout.clone())
    torch.testing.assert_close(shifted["state_value"], stored + 1.0)
    torch.testing.assert_close(shifted["next", "state_value"][0, 0], stored[0, 1] + 1.0)


def test_without_skip_existing_stored_values_are_recomputed():
    critic = critic_module()
    rollout = make_rollout()
    rollout["state_value"] = torch.full((E, T, 1), 7.0)
    ours = ReuseValueGAE(gamma=0.95, lmbda=0.9, value_network=critic)(rollout.clone())
    theirs = GAE(gamma=0.95, lmbda=0.9, value_network=critic)(make_rollout())
    torch.testing.assert_close(ours["state_value"], theirs["state_value"], rtol=0, atol=1e-6)


def test_nan_next_observations_follow_torchrl():
    critic = critic_module()
    rollout = make_rollout()
    rollout["next", "obs"][0, 3] = float("nan")  # a compact_obs trajectory end
    ours = ReuseValueGAE(gamma=0.95, lmbda=0.9, value_network=critic)(rollout.clone())
    theirs = GAE(gamma=0.95, lmbda=0.9, value_network=critic)(rollout.clone())
    assert torch.isfinite(ours["advantage"]).all()
    torch.testing.assert_close(ours["advantage"], theirs["advantage"], rtol=0, atol=1e-6)


def test_shifted_falls_back_to_torchrl():
    critic = critic_module()
    rollout = make_rollout()
    ours = ReuseValueGAE(gamma=0.95, lmbda=0.9, value_network=critic, shifted=True)(rollout.clone())
    theirs = GAE(gamma=0.95, lmbda=0.9, value_network=critic, shifted=True)(rollout.clone())
    torch.testing.assert_close(ours["advantage"], theirs["advantage"], rtol=0, atol=0)


@pytest.mark.parametrize("drop", ["next", ("next", "reward"), ("next", "done"), ("next", "obs"), ("next", "mask")])
def test_a_rollout_without_its_next_entries_is_named(drop):
    """Before: AttributeError: 'NoneType' object has no attribute 'device' (or 'shape'), from TorchRL's GAE."""
    rollout = make_rollout().exclude(drop)
    expected = ("next", "reward") if drop == "next" else drop
    with pytest.raises(KeyError, match=r"ReuseValueGAE: the batch lacks \[.*" + re.escape(repr(expected))):
        ReuseValueGAE(gamma=0.95, lmbda=0.9, value_network=critic_module())(rollout)


def test_time_breaks_tells_a_rollout_from_a_shuffled_batch():
    gae = ReuseValueGAE(gamma=0.95, lmbda=0.9, value_network=critic_module())
    rollout = make_rollout()
    not_done = int((~rollout["next", "done"][:, :-1]).sum())
    assert time_breaks(gae, rollout) == (0, not_done)
    flat = rollout.reshape(-1)  # the envs' rows end to end: each env's last step runs into the next env
    breaks, steps = time_breaks(gae, flat)
    assert breaks == E - 1 - int(rollout["next", "done"][:-1, -1].sum()) and steps == int((~flat["next", "done"][:-1]).sum())
    backwards = flat.flip(0)  # no step is followed by its successor
    breaks, steps = time_breaks(gae, backwards)
    assert breaks == steps > 0
