"""04 - AMP: an adversarial motion prior as a style reward mixed in BEFORE the advantages.

The discriminator D(phi_t, phi_t1) tells expert transitions (consecutive frames of ANY clip of the
motion library, at uniform random (clip, t)) from the policy's own transitions (each step's
(amp_observation, next amp_observation): never across a reset). Its least-squares loss with a
zero-centred gradient penalty on expert pairs only is AMPLoss; the style reward
r = max(0, 1 - 0.25 (D - 1)^2) is written by StyleRewardTransform into ("next", "style_reward") and
mixed into ("next", "reward") before GAE sees the batch (the published code added it too late).

We collect with a stand-in policy, train the discriminator a few steps per batch and watch its
accuracy, the style reward, and the reward before/after mixing.

Run:  python tutorials/04_amp_style_reward.py --iterations 8
"""
from __future__ import annotations

import dataclasses

import torch
from torchrl.collectors import Collector
from torchrl.objectives.value import GAE

from torchrl_mmppo.envs import HumanoidMimicEnv
from torchrl_mmppo.modules import Discriminator, make_actor, make_critic
from torchrl_mmppo.objectives import AMPLoss
from torchrl_mmppo.transforms import StyleRewardTransform
from torchrl_mmppo.transforms.amp_reward import AMPReplay
from _cli import parse_args  # tutorials/_cli.py: the Args dataclass becomes the CLI


@dataclasses.dataclass
class Args:
    iterations: int = 10
    num_envs: int = 16
    steps_per_env: int = 32
    disc_steps: int = 10
    """discriminator updates per iteration"""
    style_weight: float = 0.5
    seed: int = 0


def main(args: Args) -> None:
    torch.manual_seed(args.seed)
    env = HumanoidMimicEnv(num_envs=args.num_envs, seed=args.seed)
    actor = make_actor(env.observation_spec, env.action_spec, hidden_sizes=(64,))
    critic = make_critic(env.observation_spec, hidden_sizes=(64,))
    collector = Collector(env, actor, frames_per_batch=args.num_envs * args.steps_per_env,
                          total_frames=args.iterations * args.num_envs * args.steps_per_env,
                          auto_register_policy_transforms=False)

    feature_dim = env.observation_spec["amp_observation"].shape[-1]
    disc = Discriminator(feature_dim, hidden=(256, 128))
    amp_loss = AMPLoss(disc, loss_type="lsgan")  # gradient penalty weight 10 on expert pairs
    optim = torch.optim.Adam(disc.parameters(), lr=1e-3)
    style = StyleRewardTransform(disc, loss_type="lsgan", mixing="interpolate", style_weight=args.style_weight)
    replay = AMPReplay(env.motion_library.sample_amp_pairs, capacity=4096, replay_fraction=0.5)
    gae = GAE(gamma=0.95, lmbda=0.95, value_network=critic, vectorized=True)

    for k, batch in enumerate(collector):
        replay.extend(batch)  # this rollout's policy pairs, plus a replay of past ones
        for _ in range(args.disc_steps):
            out = amp_loss(replay.sample(256))
            optim.zero_grad()
            (out["loss_discriminator"] + out["loss_gradient_penalty"]).backward()
            optim.step()
        task = batch["next", "reward"].mean()
        batch = style(batch)  # writes ("next", "style_reward") and mixes it into ("next", "reward")
        with torch.no_grad():
            gae(batch)  # the advantage sees the mixed reward
        print(f"iter {k}: D accuracy expert {float(out['expert_accuracy']):.2f} / policy "
              f"{float(out['policy_accuracy']):.2f}  penalty {float(out['loss_gradient_penalty'].detach()):.3f}  "
              f"style reward {batch['next', 'style_reward'].mean():.3f}  reward task {task:.3f} -> mixed "
              f"{batch['next', 'reward'].mean():.3f}  advantage std {batch['advantage'].std():.3f}")
    collector.shutdown()
    print(WHAT_THE_NUMBERS_MEAN)


WHAT_THE_NUMBERS_MEAN = """What the numbers mean:
- D accuracy: the share of expert (mocap) and policy pairs the discriminator classifies correctly;
  with a random stand-in policy both rise toward 1 within a few iterations (the policy is easy to tell).
- penalty: the gradient penalty on expert pairs, which keeps D smooth around the data.
- style reward max(0, 1 - 0.25 (D - 1)^2) is in [0, 1]: near 0 for pairs D calls "policy", so it
  falls as D gets better at spotting this policy.
- mixed reward = (1 - style_weight) * task + style_weight * style, computed before GAE, which is why
  the advantage (and its std) changes with the style reward."""


if __name__ == "__main__":
    main(parse_args(Args, __doc__))
