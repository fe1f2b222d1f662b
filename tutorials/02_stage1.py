"""02 - Stage 1: train the DAgger policy pi_D on a fixed base with state substitution (plain PPO).

In stage 1 the humanoid's root is driven along the (raised) reference, so it cannot fall, and
every base-state observation term (root height, gravity, root velocities) is the reference's value:
only joint-level tracking is left to learn. The recipe's `StageTrainer` wires the TorchRL pieces
(env + VecNormV2 -> Collector -> GAE -> replay buffer -> MMPPOLoss with the teacher off -> Adam with
the adaptive-KL learning rate) and writes a stage folder with checkpoints and metrics; then we
evaluate the final policy per clip with deterministic actions.

The policy's action is a residual around the action that holds the next reference pose
(`env.action_mode=reference_residual`, the default): a zero action already tracks the reference open loop.

Run:  python tutorials/02_stage1.py --iterations 10        (the folder is reused by tutorial 03)
"""
from __future__ import annotations

import dataclasses

import torch

from torchrl_mmppo.training import StageTrainer, evaluate_checkpoint, make_config
from _cli import parse_args  # tutorials/_cli.py: the Args dataclass becomes the CLI


@dataclasses.dataclass
class Args:
    iterations: int = 25
    """learning iterations (each collects num_envs * steps_per_env frames)"""
    num_envs: int = 32
    steps_per_env: int = 32
    out: str = "runs/tutorial"
    """run folder; stage 1 goes to <out>/stage1"""
    seed: int = 0


def main(args: Args) -> None:
    torch.set_num_threads(1)
    cfg = make_config("quickstart", overrides=[
        f"stage1.iterations={args.iterations}", f"env.num_envs={args.num_envs}",
        f"ppo.steps_per_env={args.steps_per_env}", f"run.seed={args.seed}", "run.progress=false",
        f"run.checkpoint_interval={args.iterations}",
    ])
    s1 = cfg.stage1
    print(f"stage 1: fixed_base={s1.fixed_base}, teacher enabled={s1.teacher.enabled}, "
          f"{s1.env.num_envs * s1.ppo.steps_per_env} frames per iteration, schedule={s1.ppo.schedule}")
    trainer = StageTrainer(cfg, 1, f"{args.out}/stage1")
    try:
        for k in range(args.iterations):
            m = trainer.train(stop_after=1)
            print(f"iter {k:3d}: step reward {m['train/reward']:.3f}  tracking error {m['train/tracking_error']:.3f}  "
                  f"action std {float(trainer.actor.module[0].module.scale.state_independent_scale.detach().exp().mean()):.3f}  "
                  f"lr {m['schedule/lr']:.1e}  {m['perf/fps']:.0f} frames/s")
    finally:
        trainer.close()
    ckpt = trainer.checkpoints.latest()
    # two short clips, each from its first frame to its end, deterministic actions; beside the policy,
    # the zero-residual control (holds the next reference pose) that every result needs next to it
    ev = evaluate_checkpoint(ckpt, clips=["CMU_016_27", "CMU_016_22"], episodes=1)
    for name, res in (("policy", ev["overall"]), ("zero-residual control", ev["baseline"]["overall"])):
        print(f"eval {name}: success {res['success_rate']:.2f}, {res['episode_s']:.2f} s of "
              f"{res['full_episode_s']:.2f} s, joint error {res['joint_error_rad']:.3f} rad, "
              f"MPJPE {res['mpjpe_mm']:.1f} mm")
    print(WHAT_THE_NUMBERS_MEAN)


WHAT_THE_NUMBERS_MEAN = """What the numbers mean:
- step reward (comic, in [0, 1]) and tracking error are averages over the collected steps, with the
  exploration noise; the action std is the mean std of the policy's Gaussian (in residual units).
- lr is the rate the adaptive schedule used: it divides by 1.5 whenever the KL of an update exceeds
  twice desired_kl, so sitting at the floor (min_lr) means the policy moves more than the target asks.
- eval success: the fraction of clips tracked from the first frame to the end without the tracking
  error crossing 0.3. With the root held on the reference the zero-residual control already reaches
  the end of every clip (success 1.00), so stage-1 success alone says nothing; compare joint error and
  MPJPE with the control's instead. A few iterations do not beat it; stage 1's value is the prior it
  hands to stage 2 (tutorial 03)."""


if __name__ == "__main__":
    main(parse_args(Args, __doc__))
