"""03 - Stage 2: DAgger-MMPPO with a LoRA-adapted DAgger network, on full physics.

Stage 2 starts the student actor (and critic, and the observation normaliser) from stage 1's
weights and builds the DAgger network pi_D = make_dagger_network(stage-1 actor): a deep copy whose
base weights are frozen, with LoRA adapters on its Linear layers (the attention projections of a
transformer backbone). Every iteration the TeacherSchedule decides whether the imitation term
(student -> pi_D, inside the PPO loss: one backward, one optimizer) applies and whether pi_D's LoRA
adapters are pulled toward the student (their own AdamW); rho anneals so pi_D increasingly follows
the physically feasible student.

We check the claims as we go: LoRA parameters move, frozen base weights stay bit-identical.

Run:  python tutorials/03_stage2_lora_dagger.py --iterations 10
      (uses runs/tutorial/stage1 from tutorial 02; trains a tiny stage 1 first if it is missing)
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from torchrl_mmppo.modules import lora_parameters
from torchrl_mmppo.training import CheckpointManager, StageTrainer, make_config
from _cli import parse_args  # tutorials/_cli.py: the Args dataclass becomes the CLI


@dataclasses.dataclass
class Args:
    iterations: int = 20
    num_envs: int = 32
    steps_per_env: int = 32
    init_from: str = "runs/tutorial"
    """a run folder holding stage1/checkpoints (tutorial 02 writes one)"""
    out: str = "runs/tutorial"
    seed: int = 0


def main(args: Args) -> None:
    torch.set_num_threads(1)
    overrides = [f"iterations={args.iterations}", f"env.num_envs={args.num_envs}",
                 f"ppo.steps_per_env={args.steps_per_env}", f"run.seed={args.seed}", "run.progress=false",
                 f"run.checkpoint_interval={args.iterations}", "stage2.teacher.teacher_apply_interval=2"]
    cfg = make_config("quickstart", overrides=overrides)
    if CheckpointManager(Path(args.init_from) / "stage1" / "checkpoints").latest() is None:
        print(f"no stage-1 checkpoint under {args.init_from}: training a short stage 1 first")
        s1 = StageTrainer(cfg, 1, Path(args.init_from) / "stage1")
        s1.train()
        s1.close()

    trainer = StageTrainer(cfg, 2, Path(args.out) / "stage2", init_from=args.init_from)
    lora = lora_parameters(trainer.dagger)
    frozen = {n: p.detach().clone() for n, p in trainer.dagger.named_parameters() if not p.requires_grad}
    lora_start = [p.detach().clone() for p in lora]
    print(f"student: {sum(p.numel() for p in trainer.actor.parameters())} parameters (copied from stage 1); "
          f"DAgger network: {sum(p.numel() for p in lora)} LoRA parameters train, "
          f"{sum(p.numel() for p in frozen.values())} frozen")
    try:
        for k in range(args.iterations):
            m = trainer.train(stop_after=1)
            print(f"iter {k:3d}: step reward {m['train/reward']:.3f}  tracking error {m['train/tracking_error']:.3f}  "
                  f"episode return {m.get('train/episode_return', float('nan')):6.2f}  rho {m['schedule/rho']:.3f}  "
                  f"lambda_I {m['schedule/lambda_I']:.3f}  imitation applied {bool(m['schedule/imitation_applied'])}  "
                  f"|mu_D - mu_S| {m.get('train/dagger_student_distance', float('nan')):.4f}")
    finally:
        trainer.close()
    moved = sum(float((a - b.detach()).abs().sum()) for a, b in zip(lora_start, lora))
    still = all(torch.equal(frozen[n], p) for n, p in trainer.dagger.named_parameters() if n in frozen)
    print(f"LoRA parameters moved by {moved:.4f} in total; frozen base weights unchanged: {still}")
    print(WHAT_THE_NUMBERS_MEAN)


WHAT_THE_NUMBERS_MEAN = """What the numbers mean:
- On full physics the humanoid can fall: episodes end when the tracking error crosses 0.3, so the
  episode return (sum of step rewards) is the first number to watch; nan means no episode ended in
  that batch. The step reward drops from stage 1's because balance is now the policy's job.
- rho anneals (0.9 down by 0.016 per iteration here) so the DAgger target leans more on the student;
  lambda_I, the imitation weight, decays by 2% per iteration; "imitation applied" is True every 2nd
  iteration (teacher_apply_interval=2).
- |mu_D - mu_S| is the mean distance between the DAgger network's and the student's action means: 0
  at the start (both are copies of the stage-1 actor), it grows as the student adapts to physics and
  the LoRA adapters follow it.
- The last line checks the construction: only LoRA parameters moved, the frozen base is bit-identical."""


if __name__ == "__main__":
    main(parse_args(Args, __doc__))
