"""Command line: ``python -m torchrl_mmppo train | eval | render | bench``.

``train`` with no arguments runs the quick-start: stage 1 (fixed base, PPO) then stage 2
(DAgger-MMPPO) on the bundled CMU walking clips, and writes a run folder with ``report.md``.
Multi-process: ``torchrun --nproc_per_node=2 -m torchrl_mmppo train --preset smoke``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from torchrl_mmppo._gl import default_headless_gl

default_headless_gl()  # before anything imports mujoco: film strips render off-screen on headless machines

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m torchrl_mmppo", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)

    train = sub.add_parser("train", help="train stage 1, stage 2, or both (default) and write a run folder")
    train.add_argument("--stage", type=int, choices=(1, 2), default=None,
                       help="run only this stage (default: both; stage 2 alone needs --init-from)")
    train.add_argument("--init-from", type=Path, default=None, metavar="RUN",
                       help="stage 2: a run (or its stage1 folder) whose stage-1 actor, critic and normaliser to start from")
    train.add_argument("--out", type=Path, default=None, metavar="DIR", help="run folder (default runs/<timestamp>)")
    train.add_argument("--preset", default="quickstart", help="quickstart (default, ~10-15 min on 2 CPU cores) or smoke (< 60 s)")
    train.add_argument("--config", type=Path, default=None, metavar="YAML", help="YAML overrides (same nesting as config.yaml)")
    train.add_argument("--resume", type=Path, default=None, metavar="RUN",
                       help="continue RUN from its last checkpoints (its config.yaml is used; --set still applies)")
    train.add_argument("--precision", choices=("fp32", "bf16"), default=None, help="network forward precision")
    train.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                       help="dotted override, repeatable (e.g. --set ppo.lr=3e-4 --set stage2.iterations=50)")

    ev = sub.add_parser("eval", help="evaluate a run's final policy per clip (writes eval.json)")
    ev.add_argument("run", type=Path)
    ev.add_argument("--stage", type=int, choices=(1, 2), default=None, help="default: the last stage present")
    ev.add_argument("--episodes", type=int, default=None, help="episodes per clip (default: run.eval_episodes)")
    ev.add_argument("--max-steps", type=int, default=None, help="cap on episode length (default: run.eval_max_steps)")

    rd = sub.add_parser("render", help="render agent vs reference: PNG film strip and MP4/GIF")
    rd.add_argument("run", type=Path)
    rd.add_argument("--stage", type=int, choices=(1, 2), default=None)
    rd.add_argument("--steps", type=int, default=90, help="control steps to render")

    sub.add_parser("bench", help="benchmarks live in benchmarks/ (see `make bench`)")
    return parser


def _train(args) -> int:
    from torchrl_mmppo.training.run import train_run

    report = train_run(
        preset=args.preset,
        yaml_path=args.config,
        overrides=args.overrides,
        precision=args.precision,
        stage=args.stage,
        init_from=args.init_from,
        out=args.out,
        resume=args.resume,
    )
    if report is not None:
        print(f"report: {report}")
    return 0


def _eval(args) -> int:
    from torchrl_mmppo.training.run import evaluate_run

    results, path = evaluate_run(args.run, stage=args.stage, episodes=args.episodes, max_steps=args.max_steps)
    print(json.dumps(results["summary"], indent=2))
    print(f"eval: {path}")
    return 0


def _render(args) -> int:
    from torchrl_mmppo.training.run import render_run

    files, note = render_run(args.run, stage=args.stage, steps=args.steps)
    for f in files:
        print(f"wrote {f}")
    if note:
        print(note)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command in ("train", "eval", "render"):
        import torchrl_mmppo.envs.render  # noqa: F401  (picks an off-screen GL backend before mujoco loads)
    if args.command == "bench":
        print("Benchmarks are scripts in benchmarks/ (bench_env.py, bench_update.py, bench_train.py); run `make bench`.")
        return 0
    from torchrl_mmppo.training.checkpoint import CheckpointError
    from torchrl_mmppo.training.config import ConfigError
    from torchrl_mmppo.training.run import RunError

    try:
        return {"train": _train, "eval": _eval, "render": _render}[args.command](args)
    except (ConfigError, CheckpointError, RunError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
