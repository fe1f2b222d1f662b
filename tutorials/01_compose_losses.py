"""01 - Compose MMPPOLoss and DAggerLoRALoss in a hand-written TorchRL loop.

The whole DAgger-MMPPO update, visible in one file (no trainer): a batched humanoid env, a TorchRL
Collector whose policy is the student followed by the DAgger network, GAE, a replay buffer of
mini-batches, then per mini-batch PPO + imitation for the student (one optimizer) and the LoRA
update of the DAgger network (its own AdamW). ``DAggerMMPPOLoss`` runs the two losses in one call
(the DAgger loss takes the student's mean from the PPO forward), so the mini-batch loss is the sum
of every ``loss_*`` of its output, as with any TorchRL loss; the two losses touch disjoint
parameters, so one backward gives each optimizer exactly its own loss's gradient. The teacher
schedule is the one gate: every iteration it writes rho, lambda_I (0 when imitation does not
apply) and whether the DAgger term runs into the loss; the loop has no flags to check.

Here the "stage-1 policy" is just a freshly initialised actor (tutorial 02 trains a real one); the
point is the wiring. Run:  python tutorials/01_compose_losses.py --frames 2048
"""
from __future__ import annotations

import dataclasses

import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.objectives.value import GAE

from torchrl_mmppo.envs import HumanoidMimicEnv
from torchrl_mmppo.modules import lora_parameters, make_actor, make_critic, make_dagger_network
from torchrl_mmppo.objectives import DAggerLoRALoss, DAggerMMPPOLoss, MMPPOLoss
from torchrl_mmppo.schedules import TeacherSchedule
from _cli import parse_args  # tutorials/_cli.py: the Args dataclass becomes the CLI


@dataclasses.dataclass
class Args:
    frames: int = 8192
    """total environment frames to collect"""
    num_envs: int = 16
    """humanoids simulated together"""
    steps_per_env: int = 32
    """rollout length per iteration"""
    epochs: int = 2
    minibatches: int = 4
    lr: float = 3e-4
    teacher_lr: float = 5e-4
    seed: int = 0


def main(args: Args) -> None:
    torch.manual_seed(args.seed)
    env = HumanoidMimicEnv(num_envs=args.num_envs, seed=args.seed)

    # student and critic built from the env's specs; the DAgger network is a LoRA copy of a "stage-1" actor
    actor = make_actor(env.observation_spec, env.action_spec, hidden_sizes=(128, 128))
    critic = make_critic(env.observation_spec, hidden_sizes=(128, 128))
    dagger = make_dagger_network(actor, r=4, alpha=8, dropout=0.0)
    print(f"DAgger network: {sum(p.numel() for p in lora_parameters(dagger))} trainable LoRA parameters, "
          f"{sum(p.numel() for p in dagger.parameters() if not p.requires_grad)} frozen")

    # the env always executes the student's action; the DAgger network writes ("dagger", loc|scale|action)
    policy = TensorDictSequential(actor, dagger)
    frames_per_batch = args.num_envs * args.steps_per_env
    collector = Collector(env, policy, frames_per_batch=frames_per_batch, total_frames=args.frames,
                          auto_register_policy_transforms=False)

    # TorchRL's ClipPPOLoss arguments (here rsl_rl's choices: no entropy bonus, clipped l2 value loss)
    ppo_loss = MMPPOLoss(actor, critic, entropy_coeff=0.0, clip_value=True, loss_critic_type="l2",
                         teacher_coef_mode="kl", teacher_loss_coef=1.0, return_student_loc=True)
    loss = DAggerMMPPOLoss(ppo_loss, DAggerLoRALoss(dagger, actor, teacher_coef=0.9))
    schedule = TeacherSchedule(0.9, 1.0, teacher_coef_range=(0.1, 0.9), teacher_coef_decay=0.9,
                               teacher_coef_decay_interval=1, teacher_apply_interval=2)
    gae = GAE(gamma=0.95, lmbda=0.95, value_network=critic, vectorized=True)
    actor_critic = list(actor.parameters()) + list(critic.parameters())
    optim = torch.optim.Adam(actor_critic, lr=args.lr)
    dagger_optim = torch.optim.AdamW(lora_parameters(dagger), lr=args.teacher_lr)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(frames_per_batch),
                                    sampler=SamplerWithoutReplacement(drop_last=True),
                                    batch_size=frames_per_batch // args.minibatches)

    rewards = []
    for k, batch in enumerate(collector):
        flags = schedule.apply(k, loss)  # rho, lambda_I (or 0) and the DAgger gate, written into the loss
        with torch.no_grad():
            gae(batch)  # advantage and value_target, bootstrapping through truncations
        buffer.empty()
        buffer.extend(batch.reshape(-1))
        for _ in range(args.epochs):
            for _ in range(args.minibatches):
                mb = buffer.sample()
                out = loss(mb)  # PPO + imitation, and the DAgger term on DAgger-update iterations
                total = sum(value for key, value in out.items() if key.startswith("loss_"))
                optim.zero_grad()
                dagger_optim.zero_grad()  # grads to None: a skipped DAgger term leaves LoRA untouched
                total.backward()  # ONE backward; the two losses touch disjoint parameters
                torch.nn.utils.clip_grad_norm_(actor_critic, 1.0)
                optim.step()
                dagger_optim.step()
        collector.update_policy_weights_()
        rewards.append(float(batch["next", "reward"].mean()))
        print(f"iter {k}: reward {batch['next', 'reward'].mean():.3f}  tracking error "
              f"{batch['next', 'tracking_error'].mean():.3f}  imitation {float(out['imitation']):.2f} "
              f"(applied: {flags.imitation_applies})  rho {flags.teacher_coef:.2f}  "
              f"loss_dagger {float(out['loss_dagger'].detach()) if 'loss_dagger' in out.keys() else float('nan'):.2e}")
    collector.shutdown()
    print(f"\nmean step reward, first -> last iteration: {rewards[0]:.3f} -> {rewards[-1]:.3f}")
    print(WHAT_THE_NUMBERS_MEAN)


WHAT_THE_NUMBERS_MEAN = """What the numbers mean:
- reward is the env's mean per-step reward (dm_control's comic tracking reward, in [0, 1], plus small
  task terms); tracking error is the comic error that ends an episode above 0.3.
- The actor here is random and acts on ABSOLUTE joint targets (the bare env; the recipe's residual
  actions come in tutorial 02), and a few thousand frames are far too few to learn anything: the
  reward staying flat or even falling (e.g. 0.260 -> 0.223 at the default 8192 frames) is expected. The
  tutorial shows the wiring, not learning.
- imitation is the student's negative log-likelihood of the DAgger network's sampled action (mode
  "kl"), added to the PPO loss with weight lambda_I only when "applied" is True (every 2nd iteration);
  rho is the DAgger target mix, annealing from 0.9 by the schedule.
- loss_dagger is tiny because the DAgger network starts as an exact copy of the student (LoRA B = 0):
  it grows as the student moves away from its stage-1 copy."""


if __name__ == "__main__":
    main(parse_args(Args, __doc__))
