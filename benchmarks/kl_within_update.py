"""Where the adaptive learning rate goes: the KL and the lr of every mini-batch of a few updates.

The quick-start recipe's adaptive schedule (rsl_rl's rule, one decision per mini-batch, desired KL
0.01) logged ``min_lr`` on every iteration of ``make demo``. This script shows why: it trains PPO
from scratch on the full-physics env (the quick-start's 64 x 32 batches, 5 epochs x 4 mini-batches)
for ``--iterations`` updates per schedule and records, for every mini-batch, the KL between the
behaviour policy and the current one (measured before that mini-batch's step, from the loss's own
forward pass) and the lr its step used. Schedules: ``adaptive`` deciding per mini-batch (the old
default), ``adaptive`` deciding once per update, and fixed lrs.

Run ``python benchmarks/kl_within_update.py --json benchmarks/results/recipe/kl_within_update.json``.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import machine_info, report  # noqa: E402

SCHEDULES = {
    "adaptive_per_minibatch": ["ppo.schedule=adaptive", "ppo.lr=3e-4", "ppo.min_lr=5e-5", "ppo.adaptive_decide=minibatch"],
    "adaptive_per_iteration": ["ppo.schedule=adaptive", "ppo.lr=3e-4", "ppo.min_lr=5e-5", "ppo.adaptive_decide=iteration"],
    "fixed_5e-5": ["ppo.schedule=fixed", "ppo.lr=5e-5"],
    "fixed_3e-4": ["ppo.schedule=fixed", "ppo.lr=3e-4"],
}


def trace(overrides: list[str], iterations: int, seed: int) -> list[dict]:
    """Per update: the (kl, lr) of each mini-batch step and the metrics the trainer logged."""
    from torchrl_mmppo.training import StageTrainer, make_config

    cfg = make_config("clips36", overrides=["stage2.teacher.enabled=false", "run.progress=false",
                                               f"stage2.iterations={iterations}", f"run.seed={seed}",
                                               "ppo.desired_kl=0.01", *overrides])
    trainer = StageTrainer(cfg, 2, tempfile.mkdtemp())
    steps: list[tuple[float, float]] = []
    forward = trainer.loss.forward
    trainer.loss.return_behavior_kl = True  # record the KL under every schedule, not only the adaptive one

    def recording(td):
        out = forward(td)
        steps.append([float(out["kl_gaussian"]), None])
        return out

    step = trainer.optim.step

    def stepping(*args, **kwargs):
        steps[-1][1] = trainer.optim.param_groups[0]["lr"]
        return step(*args, **kwargs)

    trainer.loss.forward, trainer.optim.step = recording, stepping
    updates = []
    try:
        for _ in range(iterations):
            steps.clear()
            m = trainer.train(stop_after=1)
            updates.append({"kl": [round(k, 6) for k, _ in steps], "lr": [lr for _, lr in steps],
                            "logged_lr": m["schedule/lr"], "lr_after_update": trainer.optim.param_groups[0]["lr"]})
    finally:
        trainer.close()
    return updates


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--schedules", nargs="+", default=list(SCHEDULES), choices=list(SCHEDULES))
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    out = {"machine": machine_info(), "iterations": args.iterations, "seed": args.seed, "schedules": {}}
    print(f"{'schedule':26s} {'update':>6s} {'KL first/mid/last mb':>24s} {'lr min..max used':>22s} {'lr after':>9s}")
    for name in args.schedules:
        updates = trace(SCHEDULES[name], args.iterations, args.seed)
        out["schedules"][name] = {"overrides": SCHEDULES[name], "updates": updates}
        for i, u in enumerate(updates):
            kl = u["kl"]
            print(f"{name:26s} {i:6d} {kl[0]:8.4f}/{kl[len(kl) // 2]:.4f}/{kl[-1]:.4f} "
                  f"{min(u['lr']):10.2e}..{max(u['lr']):.2e} {u['lr_after_update']:9.2e}", flush=True)
    return report(out, args.json)


if __name__ == "__main__":
    main()
