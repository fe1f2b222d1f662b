"""05 - RND exploration bonus and left/right symmetry.

RND: a frozen random target network f_T and a trained predictor f_P on the (normalised) state;
the intrinsic reward ||f_T(s) - f_P(s)|| is large on novel states and decays on states the
predictor has been trained on. RNDTransform (TorchRL's, plus the spec's weight schedule and
control-dt factor) adds it to the reward before GAE, and its own optimizer really steps.

Symmetry: the env's mirror operators (CMU left/right joint permutation and sign flips) let
SymmetryAugment DOUBLE a mini-batch with its mirror image (old log-prob, value, advantage reused;
"is_mirrored" marks the second half, which the imitation and DAgger terms ignore), and the mirror
loss ||mu(M_o o) - M_a mu(o)||^2 asks for an EQUIVARIANT policy.

Finally both are switched on in the recipe's trainer for a few iterations (stage 1).

Run:  python tutorials/05_rnd_and_symmetry.py
"""
from __future__ import annotations

import dataclasses

import torch
from torchrl.modules import MLP

from torchrl_mmppo.envs import HumanoidMimicEnv
from torchrl_mmppo.modules import make_actor
from torchrl_mmppo.objectives import mirror_loss
from torchrl_mmppo.training import StageTrainer, make_config
from torchrl_mmppo.transforms import RNDTransform, SymmetryAugment
from _cli import parse_args  # tutorials/_cli.py: the Args dataclass becomes the CLI


@dataclasses.dataclass
class Args:
    num_envs: int = 16
    rnd_steps: int = 30
    """predictor updates on one repeated batch"""
    mirror_steps: int = 30
    """optimizer steps on the mirror loss alone"""
    trainer_iterations: int = 4
    """stage-1 iterations with RND + symmetry in the trainer (0 skips)"""
    out: str = "runs/tutorial_rnd_symmetry"
    seed: int = 0


def main(args: Args) -> None:
    torch.manual_seed(args.seed)
    env = HumanoidMimicEnv(num_envs=args.num_envs, seed=args.seed)
    batch = env.rollout(16, break_when_any_done=False)  # [num_envs, 16] with uniformly random actions

    # --- RND: the bonus decays where the predictor has been trained
    keys = [("observation", t) for t in env.observation_spec["observation"].keys()]
    dim = sum(env.observation_spec[k].shape[-1] for k in keys)
    rnd = RNDTransform(MLP(in_features=dim, out_features=32, num_cells=[64]),
                       MLP(in_features=dim, out_features=32, num_cells=[64]),
                       in_keys=keys, weight=0.5, control_dt=env.control_dt, lr=1e-3)
    target_before = [p.clone() for p in rnd.target_network.parameters()]
    first = rnd(batch.clone())["next", "intrinsic_reward"].mean()
    for _ in range(args.rnd_steps):
        rnd.update(batch)
    seen = rnd(batch.clone())["next", "intrinsic_reward"].mean()
    novel = rnd(env.rollout(16, break_when_any_done=False))["next", "intrinsic_reward"].mean()
    fixed = all(torch.equal(a, b) for a, b in zip(target_before, rnd.target_network.parameters()))
    print(f"RND intrinsic reward: {first:.4f} at first, {seen:.4f} after {args.rnd_steps} predictor steps on that "
          f"batch, {novel:.4f} on a fresh batch; target network unchanged: {fixed}")

    # --- symmetry: doubling augmentation and the equivariance loss
    mirror = env.mirror
    augment = SymmetryAugment(mirror)
    flat = batch.reshape(-1)
    doubled = augment(flat)
    print(f"SymmetryAugment: {flat.numel()} -> {doubled.numel()} samples, mirrored half flagged: "
          f"{bool(doubled['is_mirrored'][flat.numel():].all())}, originals untouched: "
          f"{bool(torch.equal(doubled['action'][:flat.numel()], flat['action']))}")
    actor = make_actor(env.observation_spec, env.action_spec, hidden_sizes=(64,))
    optim = torch.optim.Adam(actor.parameters(), lr=1e-3)
    start = float(mirror_loss(actor, flat, mirror).detach())
    for _ in range(args.mirror_steps):
        loss = mirror_loss(actor, flat, mirror)
        optim.zero_grad()
        loss.backward()
        optim.step()
    print(f"mirror loss of an untrained actor {start:.4f} -> {float(mirror_loss(actor, flat, mirror).detach()):.4f} "
          f"after {args.mirror_steps} steps toward equivariance")
    env.close()

    # --- both inside the recipe: RND bonus before GAE, doubled mini-batches, mirror term in MMPPOLoss
    if args.trainer_iterations:
        torch.set_num_threads(1)
        cfg = make_config("smoke", overrides=[
            f"iterations={args.trainer_iterations}", "run.progress=false", "rnd.enabled=true",
            "symmetry.augment=true", "symmetry.mirror_loss_coeff=0.1", f"run.seed={args.seed}"])
        trainer = StageTrainer(cfg, 1, f"{args.out}/stage1")
        try:
            for k in range(args.trainer_iterations):
                m = trainer.train(stop_after=1)
                print(f"trainer iter {k}: reward {m['train/reward']:.3f}  intrinsic {m['train/intrinsic_reward']:.4f}  "
                      f"loss_rnd {m['loss/rnd']:.4f}  loss_mirror {m['loss/mirror']:.4f}")
        finally:
            trainer.close()
    print(WHAT_THE_NUMBERS_MEAN)


WHAT_THE_NUMBERS_MEAN = """What the numbers mean:
- RND: the intrinsic reward on the batch the predictor was trained on falls below its first value,
  while a fresh batch keeps a higher one: the bonus marks states seen rarely. The target network
  never trains.
- SymmetryAugment doubles the mini-batch; the second half is the mirror image, flagged so the
  imitation and DAgger terms skip it.
- The mirror loss of an untrained actor falls as its steps make the policy equivariant (mirrored
  observations give mirrored actions); an exactly equivariant policy has zero mirror loss.
- In the trainer, intrinsic is the mean RND bonus added to the reward before GAE, loss_rnd the
  predictor's loss, loss_mirror the mirror term inside MMPPOLoss."""


if __name__ == "__main__":
    main(parse_args(Args, __doc__))
