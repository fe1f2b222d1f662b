"""Spec section 9 item 12: the bootstrap value V(s_{t+1}) must see the critic's reference observation.

The reference implementation bootstrapped from the critic evaluated without its reference terms. Here
GAE runs the critic on the ``("next", ...)`` entries, which the env fills with the NEXT step's
reference terms and ``ref_mask``; these tests fail if the bootstrap ignores them.
"""
import pytest
import torch
from torchrl.collectors import Collector
from torchrl.objectives.value import GAE

from torchrl_mmppo.envs import HumanoidMimicEnv
from torchrl_mmppo.modules import make_actor, make_critic


@pytest.fixture(scope="module")
def rollout():
    torch.manual_seed(0)
    env = HumanoidMimicEnv(num_envs=4, seed=0)
    actor = make_actor(env.observation_spec, env.action_spec, hidden_sizes=(32,))
    critic = make_critic(env.observation_spec, hidden_sizes=(32,))
    with torch.no_grad():  # a critic whose output depends strongly on every input
        for p in critic.parameters():
            p.normal_(0.0, 0.5)
    collector = Collector(env, actor, frames_per_batch=4 * 8, total_frames=4 * 8,
                          auto_register_policy_transforms=False)
    batch = next(iter(collector))
    collector.shutdown()
    env.close()
    return critic, batch


def test_critic_reads_the_reference_terms(rollout):
    critic, batch = rollout
    ref_keys = [k for k in critic.in_keys if isinstance(k, tuple) and k[0] == "ref_observation"]
    assert ref_keys and "ref_mask" in critic.in_keys


def test_bootstrap_value_uses_next_reference_observation(rollout):
    critic, batch = rollout
    gae = GAE(gamma=0.99, lmbda=0.95, value_network=critic, vectorized=True)
    with torch.no_grad():
        out = gae(batch.clone())
        expected_next = critic(batch.get("next").clone())["state_value"]
    torch.testing.assert_close(out["next", "state_value"], expected_next)

    # the same batch with the next step's reference terms zeroed must bootstrap differently
    blind = batch.clone()
    for key in critic.in_keys:
        if isinstance(key, tuple) and key[0] == "ref_observation":
            blind.set(("next", *key), torch.zeros_like(blind.get(("next", *key))))
    with torch.no_grad():
        out_blind = gae(blind)
    assert not torch.allclose(out["next", "state_value"], out_blind["next", "state_value"])
    assert not torch.allclose(out["advantage"], out_blind["advantage"])
