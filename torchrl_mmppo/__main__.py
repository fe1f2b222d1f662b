"""Command line: python -m torchrl_mmppo train | eval | render | clips | export | play.

train with no arguments runs the quick-start: stage 1 (fixed base, PPO) then stage 2
(DAgger-MMPPO) on the bundled CMU walking clips, and writes a run folder with report.md.
Multi-process: torchrun --nproc_per_node=2 -m torchrl_mmppo train --preset smoke.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from torchrl_mmppo._gl import default_headless_gl

default_headless_gl()  # before anything imports mujoco: film strips render off-screen on headless machines

__all__ = ["main", "build_parser"]


def _add_train(sub) -> None:
    """The ``train`` verb and its options."""
    train = sub.add_parser(
        "train", help="train stage 1, stage 2, or both (default) and write a run folder",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="choosing clips (python -m torchrl_mmppo clips lists the ids):\n"
               "  --set env.clips=[CMU_016_22,CMU_038_03]   train on these clips only (default: all 36)\n"
               "  --set env.eval_clips=[CMU_016_22]         hold these out: trained on the rest, evaluated\n"
               "                                            and reported separately\n"
               "  --set env.motions=PATH                    your own motion data: a dm_control .h5, .npz\n"
               "                                            trajectories, or a folder of them (docs/data.md)")
    train.add_argument("--stage", type=int, choices=(1, 2), default=None,
                       help="run only this stage (default: both; stage 2 alone needs --init-from)")
    train.add_argument("--init-from", type=Path, default=None, metavar="RUN",
                       help="stage 2: a run (or its stage1 folder) whose stage-1 actor, critic and normaliser to start from")
    train.add_argument("--out", type=Path, default=None, metavar="DIR", help="run folder (default runs/<timestamp>)")
    train.add_argument("--preset", default=None, help="quickstart (default, the demo: both stages on the two shortest walks, <= 15 min on 2 CPU cores), smoke (< 60 s), walk (PPO from scratch on the 4 benchmark walks, ~2 h, stage 2 only) or clips36 (the demo before 2026-12-22: both stages on all 36 clips)")
    train.add_argument("--config", type=Path, default=None, metavar="YAML", help="YAML overrides (same nesting as config.yaml)")
    train.add_argument("--resume", type=Path, default=None, metavar="RUN",
                       help="continue RUN from its last checkpoints with its own config.yaml; --set / --config / "
                            "--precision changes are checked and recorded in RUN/run.json's history")
    train.add_argument("--overwrite", action="store_true",
                       help="with --out DIR holding a run: delete that run first (without it, train refuses the folder)")
    train.add_argument("--precision", choices=("fp32", "bf16"), default=None, help="network forward precision")
    train.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                       help="dotted override, repeatable (e.g. --set ppo.lr=3e-4 --set stage2.iterations=50)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m torchrl_mmppo", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    _add_train(sub)

    ev = sub.add_parser("eval", help="evaluate a stage's final policy per clip against the zero-residual control")
    ev.add_argument("run", type=Path, help="a run folder written by train")
    ev.add_argument("--stage", type=int, choices=(1, 2), default=None, help="default: the last stage present")
    ev.add_argument("--clips", nargs="+", default=None, metavar="ID",
                    help="clip ids to evaluate, any of the library (default: the stage's training and held-out clips)")
    ev.add_argument("--episodes", type=int, default=None, help="episodes per clip, >= 1 (default: run.eval_episodes)")
    ev.add_argument("--max-steps", type=int, default=None,
                    help="cap on an episode's steps, >= 1 (default: none, to the clip's end); a cut episode is no success")
    ev.add_argument("--json", type=Path, default=None, metavar="PATH",
                    help="results file (default: a new RUN/eval/stage<N>_<time>.json)")
    ev.add_argument("--no-baseline", action="store_true", help="skip the zero-residual control")

    rd = sub.add_parser("render", help="render agent vs reference on one clip: labelled PNG film strip and MP4")
    rd.add_argument("run", type=Path, help="a run folder written by train")
    rd.add_argument("--stage", type=int, choices=(1, 2), default=None, help="default: the last stage present")
    rd.add_argument("--clip", default=None, metavar="ID", help="clip id (default: the stage's first training clip)")
    rd.add_argument("--steps", type=int, default=None, help="control steps at most, >= 1 (default: run.render_steps)")
    rd.add_argument("--out", type=Path, default=None, metavar="DIR", help="folder (default: RUN/renders)")

    cl = sub.add_parser("clips", help="list the clip ids of the bundled library (or of --motions) with their lengths")
    cl.add_argument("--motions", default=None, metavar="PATH",
                    help="a motion file (.h5, .npz, .bin) or folder of them, as env.motions takes, or a .csv (with --fps)")
    cl.add_argument("--fps", type=float, default=None, help="frame rate of a --motions .csv joint trajectory")
    cl.add_argument("--quat-order", default="xyzw", help="root quaternion order of a .csv: xyzw (mjlab's) or wxyz")
    cl.add_argument("--save", default=None, metavar="FILE.h5",
                    help="also write the clips as a dm_control HDF5 file (what env.motions and dm_control read)")

    ex = sub.add_parser("export", help="export a run's policy for deployment: TorchScript or ONNX + policy.json")
    ex.add_argument("run", type=Path, help="a run folder, one of its stage folders, or a checkpoint file")
    ex.add_argument("--stage", type=int, default=None, help="default: the last stage present")
    ex.add_argument("--format", default="torchscript", help="torchscript (default) or onnx")
    ex.add_argument("--network", default="student", help="student (default) or dagger (LoRA merged first)")
    ex.add_argument("--out", type=Path, default=None, metavar="DIR", help="export folder (default RUN/export)")

    pl = sub.add_parser("play", help="run an exported policy in the env: eval.json, film strip and MP4")
    pl.add_argument("export_dir", type=Path, metavar="EXPORT_DIR")
    pl.add_argument("--clips", nargs="+", default=None, metavar="CLIP", help="clip ids (default: the run's clips)")
    pl.add_argument("--episodes", type=int, default=None, help="episodes per clip (default: the run's eval setting)")
    pl.add_argument("--max-steps", type=int, default=None, help="cap on an episode's steps (default: none, to the clip's end)")
    pl.add_argument("--steps", type=int, default=None, help="control steps to render (default: the run's render_steps)")
    pl.add_argument("--no-render", action="store_true", help="metrics only")
    pl.add_argument("--no-baseline", action="store_true", help="skip the zero-residual control")
    pl.add_argument("--out", type=Path, default=None, metavar="DIR", help="default EXPORT_DIR/play")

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
        overwrite=args.overwrite,
    )
    if report is not None:
        print(f"report: {report}")
    return 0


def format_eval(results: dict) -> str:
    """The per-clip table of an evaluation, rounded, with the overall and control rows."""
    from torchrl_mmppo.training.report import describe_evaluation

    head = f"{'clip':<12} {'split':<8} {'success':>7} {'episode s / possible':>20} {'joint err':>9} {'MPJPE':>7} {'root-rel':>8}"
    units = f"{'':<12} {'':<8} {'':>7} {'':>20} {'(rad)':>9} {'(mm)':>7} {'(mm)':>8}"

    def row(name, split, m):
        return (f"{name:<12} {split:<8} {m['success_rate']:>7.2f} {m['episode_s']:>9.2f} / {m['full_episode_s']:>8.2f} "
                f"{m['joint_error_rad']:>9.3f} {m['mpjpe_mm']:>7.1f} {m['mpjpe_local_mm']:>8.1f}")

    cap = "to each clip's end" if results["max_steps"] is None else f"at most {results['max_steps']} steps"
    lines = [f"stage {results['stage']} policy, iteration {results['iteration']}: {results['episodes_per_clip']} "
             f"episode(s) per clip from its first frame, deterministic actions, {cap}", head, units]
    lines += [row(clip, m.get("split", ""), m) for clip, m in results["per_clip"].items()]
    for split, m in results.get("overall_by_split", {}).items():
        lines.append(row(f"all {split}", "", m))
    lines.append(row("overall", "", results["overall"]))
    if "baseline" in results:
        lines.append(row("control", "", results["baseline"]["overall"]) + "  (zero residual: holds the reference pose)")
    lines += ["", describe_evaluation(results),
              "success = the clip's end reached from its first frame without termination (a cut episode fails); "
              "training's train/success_rate counts episodes from random start frames and is not comparable."]
    return "\n".join(lines)


def _eval(args) -> int:
    from torchrl_mmppo.training.run import evaluate_run

    results, path, note = evaluate_run(args.run, stage=args.stage, clips=args.clips, episodes=args.episodes,
                                       max_steps=args.max_steps, json_path=args.json, baseline=not args.no_baseline)
    print(format_eval(results))
    print(f"eval: {path}" + (f" ({note})" if note else ""))
    return 0


def _render(args) -> int:
    from torchrl_mmppo.training.run import render_run

    files, note = render_run(args.run, stage=args.stage, clip=args.clip, steps=args.steps, out=args.out)
    for f in files:
        print(f"wrote {f}")
    if note:
        print(note)
    return 0


def _clips(args) -> int:
    from torchrl_mmppo.envs import MotionLibrary

    try:
        if args.motions is None:
            library = MotionLibrary()
        elif str(args.motions).lower().endswith(".csv"):
            library = MotionLibrary.from_trajectories(args.motions, fps=args.fps, quat_order=args.quat_order)
        else:
            library = MotionLibrary.from_motions(args.motions)
        if args.save is not None:
            library.save_hdf5(args.save)
    except (OSError, ValueError, KeyError) as err:
        print(f"error: {err.args[0] if isinstance(err, KeyError) else err}", file=sys.stderr)
        return 2
    width = max(12, *(len(c) for c in library.clip_ids))
    print(f"{'clip id':<{width}} {'frames':>6} {'seconds':>7}")
    for i, clip in enumerate(library.clip_ids):
        print(f"{clip:<{width}} {int(library.lengths[i]):>6} {float(library.duration(i)):>7.2f}")
    source = args.save or args.motions
    train_on = "" if source is None else f"--set env.motions={source}; "
    print(f"{library.num_clips} clips, {library.total_frames} frames. Train on them: {train_on}on some: "
          "--set env.clips=[ID,...]; hold some out: --set env.eval_clips=[ID,...]")
    if args.save is not None:
        print(f"wrote {args.save}")
    return 0


class _StderrHandler(logging.Handler):
    """Writes the bare message to the current ``sys.stderr``."""

    def emit(self, record: logging.LogRecord) -> None:
        print(self.format(record), file=sys.stderr, flush=True)


def _show_progress_messages() -> None:
    """The library's INFO messages (run folder, stages, evaluation, rendering) on stderr, unadorned."""
    log = logging.getLogger("torchrl_mmppo")
    if not any(isinstance(h, _StderrHandler) for h in log.handlers):
        log.addHandler(_StderrHandler())
    log.setLevel(logging.INFO)
    log.propagate = False  # a root handler set up by a dependency would print every line twice

def _export(args) -> int:
    from torchrl_mmppo.deploy.export import export_policy

    out = args.out if args.out is not None else Path(args.run) / "export"
    path = export_policy(args.run, out, stage=args.stage, format=args.format, network=args.network)
    parity = json.loads(path.read_text())["parity"]
    print(f"exported to {path.parent} ({args.format}); largest difference to the eager network on "
          f"{parity['samples']} env observations: {parity['max_abs_diff']}")
    return 0


def _play(args) -> int:
    from torchrl_mmppo.deploy.playback import play

    results, files, note = play(args.export_dir, clips=args.clips, episodes=args.episodes, max_steps=args.max_steps,
                                out=args.out, render=not args.no_render, render_steps=args.steps,
                                baseline=not args.no_baseline)
    print(json.dumps(results["overall"], indent=2))
    for f in files:
        print(f"wrote {f}")
    if note:
        print(note)
    return 0


def _deploy(args) -> int:
    """``export`` / ``play``; ``play`` imports no training code (nor does its error handling)."""
    from torchrl_mmppo.deploy.runtime import ExportError

    from torchrl_mmppo.envs.motion_io import MotionFileError

    errors: tuple[type[Exception], ...] = (ExportError, MotionFileError)
    if args.command == "export":
        from torchrl_mmppo.training.checkpoint import CheckpointError
        from torchrl_mmppo.training.config import ConfigError

        errors += (CheckpointError, ConfigError)
    try:
        return {"export": _export, "play": _play}[args.command](args)
    except errors as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command in ("train", "eval", "render", "export", "play"):
        import torchrl_mmppo.envs.render  # noqa: F401  (picks an off-screen GL backend before mujoco loads)
    if args.command == "clips":
        return _clips(args)
    _show_progress_messages()
    if args.command in ("export", "play"):
        return _deploy(args)
    from torchrl_mmppo.training.checkpoint import CheckpointError
    from torchrl_mmppo.training.config import ConfigError
    from torchrl_mmppo.training.run import RunError

    from torchrl_mmppo.envs.motion_io import MotionFileError

    try:
        return {"train": _train, "eval": _eval, "render": _render}[args.command](args)
    except (ConfigError, CheckpointError, RunError, MotionFileError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
