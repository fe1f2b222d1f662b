"""Shared small actor / critic / DAgger-network / batch factories for the objective tests.

Every factory is exposed as a fixture returning the factory itself (``make_actor(...)``), so a test
can build several independent networks with chosen sizes and seeds.

* ``make_actor(obs_dim=3, act_dim=2, seed=0, tanh=False)``: TorchRL ``ProbabilisticActor`` over
  ``IndependentNormal`` (or ``TanhNormal``) reading ``("observation", "x")``, a Linear mean and a
  learned state-independent log-std (``AddStateIndependentNormalScale``, parameter
  ``state_independent_scale``), writing ``loc`` / ``scale`` / ``action`` / ``action_log_prob``.
* ``make_critic(obs_dim=3, seed=1)``: ``ValueOperator`` (Linear) writing ``state_value``.
* ``make_dagger_network(obs_dim=3, act_dim=2, seed=2)``: a module of the same shape writing
  ``("dagger", "loc")`` / ``("dagger", "scale")`` / ``("dagger", "action")``.
* ``make_batch(batch=8, obs_dim=3, act_dim=2, seed=3, actor=None)``: a PPO mini-batch with
  ``advantage`` / ``value_target`` / ``state_value``, the stored DAgger keys, and, if ``actor`` is
  given, ``action`` / ``action_log_prob`` sampled from it (else random ones).
"""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torchrl.modules import IndependentNormal, ProbabilisticActor, TanhNormal, ValueOperator

from torchrl_mmppo.objectives.utils import gaussian_loc_scale

torch.set_num_threads(1)

OBS_KEY = ("observation", "x")


def _gaussian_module(obs_dim: int, act_dim: int, seed: int, out_keys) -> TensorDictModule:
    """Linear mean + learned state-independent log-std (exp mapping), with seeded weights."""
    gen = torch.Generator().manual_seed(seed)
    linear = nn.Linear(obs_dim, act_dim)
    scale = AddStateIndependentNormalScale(act_dim, scale_lb=1e-3)
    with torch.no_grad():
        linear.weight.copy_(torch.randn(act_dim, obs_dim, generator=gen) * 0.5)
        linear.bias.copy_(torch.randn(act_dim, generator=gen) * 0.1)
        scale.state_independent_scale.copy_(torch.randn(act_dim, generator=gen) * 0.2 - 0.3)
    return TensorDictModule(nn.Sequential(linear, scale), in_keys=[OBS_KEY], out_keys=list(out_keys))


def build_actor(obs_dim: int = 3, act_dim: int = 2, seed: int = 0, tanh: bool = False):
    return ProbabilisticActor(
        _gaussian_module(obs_dim, act_dim, seed, ["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal if tanh else IndependentNormal,
        return_log_prob=True,
    )


def build_critic(obs_dim: int = 3, seed: int = 1):
    gen = torch.Generator().manual_seed(seed)
    linear = nn.Linear(obs_dim, 1)
    with torch.no_grad():
        linear.weight.copy_(torch.randn(1, obs_dim, generator=gen))
        linear.bias.zero_()
    return ValueOperator(linear, in_keys=[OBS_KEY])


def build_dagger_network(obs_dim: int = 3, act_dim: int = 2, seed: int = 2):
    keys = [("dagger", "loc"), ("dagger", "scale")]
    return ProbabilisticActor(
        _gaussian_module(obs_dim, act_dim, seed, keys),
        in_keys={"loc": keys[0], "scale": keys[1]},
        out_keys=[("dagger", "action")],
        distribution_class=IndependentNormal,
    )


def build_batch(batch: int = 8, obs_dim: int = 3, act_dim: int = 2, seed: int = 3, actor=None):
    gen = torch.Generator().manual_seed(seed)

    def rnd(*shape):
        return torch.randn(*shape, generator=gen)

    td = TensorDict(
        {
            OBS_KEY: rnd(batch, obs_dim),
            "advantage": rnd(batch, 1),
            "value_target": rnd(batch, 1),
            "state_value": rnd(batch, 1),
            ("dagger", "loc"): rnd(batch, act_dim),
            ("dagger", "scale"): rnd(batch, act_dim).abs() + 0.3,
            ("dagger", "action"): rnd(batch, act_dim),
        },
        [batch],
    )
    if actor is None:
        td.set("action", rnd(batch, act_dim))
        td.set("action_log_prob", rnd(batch) - 2.0)
    else:
        with torch.no_grad():
            dist = actor.get_dist(td.copy())
            loc, scale = gaussian_loc_scale(dist)
            action = loc + scale * rnd(batch, act_dim)
            if isinstance(dist, TanhNormal):
                action = action.tanh().clamp(-0.999, 0.999)
            td.set("action", action)
            # a slightly different behaviour policy so the ratio is not exactly 1
            td.set("action_log_prob", dist.log_prob(action) + 0.1 * rnd(batch))
    return td


@pytest.fixture
def make_actor():
    return build_actor


@pytest.fixture
def make_critic():
    return build_critic


@pytest.fixture
def make_dagger_network():
    return build_dagger_network


@pytest.fixture
def make_batch():
    return build_batch
