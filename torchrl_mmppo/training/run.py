"""The main job: a run folder holding one or both stages, their evaluation, plots and ``report.md``.

Layout of ``runs/<timestamp>/``::

    config.yaml         the resolved configuration
    run.json            what was asked (stages, --init-from), for --resume
    stage1/, stage2/    checkpoints/, metrics.csv, csv/, tensorboard/, eval.json
    plots/              return, tracking error, success, losses, lr, rho, lambda_I
    media/              film strip (PNG) and clip (MP4 or GIF) of the agent beside the reference ghost
    report.md           what happened in words, per-stage facts, per-clip evaluation, plots, film strips
    eval/, renders/     results of later ``eval RUN`` / ``render RUN`` calls (never over the above)

Example:
    >>> report = train_run(preset="smoke", out="runs/smoke")   # doctest: +SKIP
"""
from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Any

from torchrl_mmppo.training.checkpoint import CheckpointManager
from torchrl_mmppo.training.config import (
    TrainConfig,
    apply_overrides,
    load_config,
    make_config,
    read_yaml,
    save_config,
)
from torchrl_mmppo.training.distributed import DistContext
from torchrl_mmppo.training.report import make_plots, read_metrics, write_report
from torchrl_mmppo.training.trainer import RunError, StageTrainer, find_stage_checkpoint

__all__ = ["train_run", "evaluate_run", "render_run", "RunError", "describe_stage"]

logger = logging.getLogger(__name__)


def _timestamp_dir(ctx: DistContext) -> Path:
    name = [time.strftime("runs/%Y%m%d-%H%M%S")]
    if ctx.active:
        import torch.distributed as dist

        dist.broadcast_object_list(name, src=0)
    return Path(name[0])


def _resolve_config(preset, yaml_path, overrides, precision, resume: Path | None) -> TrainConfig:
    if resume is not None:
        path = Path(resume) / "config.yaml"
        if not path.is_file():
            raise RunError(f"--resume {str(resume)!r}: no config.yaml there (is it a run folder?)")
        cfg = load_config(path)
        if yaml_path is not None or overrides:
            if yaml_path is not None:
                apply_overrides(cfg, read_yaml(yaml_path))
            if overrides:
                apply_overrides(cfg, overrides)
    else:
        cfg = make_config(preset, yaml_path=yaml_path, overrides=overrides)
    if precision is not None:
        cfg.run.precision = precision
    return cfg.validate()


def _stage_done(stage_dir: Path, iterations: int) -> bool:
    latest = CheckpointManager(stage_dir / "checkpoints").latest()
    if latest is None:
        return False
    return int(CheckpointManager.load(latest)["iteration"]) >= iterations


def train_run(*, preset: str = "quickstart", yaml_path=None, overrides=(), precision: str | None = None,
              stage: int | None = None, init_from=None, out=None, resume=None) -> Path | None:
    """Train the requested stage(s) into a run folder; return the path of ``report.md`` (rank 0) or None."""
    cfg = _resolve_config(preset, yaml_path, list(overrides or ()), precision, resume)
    ctx = DistContext.from_env(cfg.run.device)
    try:
        if resume is not None:
            root = Path(resume)
            asked = json.loads((root / "run.json").read_text()) if (root / "run.json").is_file() else {}
            stages = asked.get("stages", [1, 2])
            init_from = asked.get("init_from")
        else:
            root = Path(out) if out is not None else _timestamp_dir(ctx)
            stages = [1, 2] if stage is None else [stage]
            if stages == [2] and init_from is None and cfg.stage2.teacher.enabled:
                raise RunError("--stage 2 needs --init-from RUN (a run whose stage1/checkpoints hold the stage-1 actor)")
            if init_from is not None:
                find_stage_checkpoint(init_from, stage=1)
                init_from = str(init_from)
        if ctx.is_rank0:
            root.mkdir(parents=True, exist_ok=True)
            save_config(cfg, root / "config.yaml")
            (root / "run.json").write_text(json.dumps({"stages": stages, "init_from": init_from,
                                                       "world_size": ctx.world_size}, indent=2))
        ctx.barrier()
        if ctx.is_rank0:
            logger.info("run folder: %s", root)
            for s in stages:
                logger.info("  %s", describe_stage(cfg, s))
        for s in stages:
            stage_dir = root / f"stage{s}"
            if _stage_done(stage_dir, cfg.stage(s).iterations):
                continue
            has_ckpt = CheckpointManager(stage_dir / "checkpoints").latest() is not None
            src = None
            if s == 2:
                src = root / "stage1" if 1 in stages else init_from
            trainer = StageTrainer(cfg, s, stage_dir, ctx=ctx, init_from=src, resume=resume is not None and has_ckpt)
            try:
                trainer.train()
            finally:
                trainer.close()
            ctx.barrier()
        if not ctx.is_rank0:
            return None
        return finish_run(root, cfg, stages)
    finally:
        ctx.close()


def _stage_label(cfg: TrainConfig, s: int) -> str:
    scfg = cfg.stage(s)
    base = "fixed base" if scfg.fixed_base else "floating base"
    algo = "DAgger-MMPPO" if scfg.teacher.enabled else "PPO"
    return f"stage {s} ({base}, {algo})"


def describe_stage(cfg: TrainConfig, s: int) -> str:
    """One line saying what a stage trains, e.g. for the start of a run."""
    scfg = cfg.stage(s)
    e, p = scfg.env, scfg.ppo
    frames = e.num_envs * p.steps_per_env
    what = ("root held on the raised reference, base observations substituted, plain PPO" if scfg.fixed_base
            else "full physics, " + ("PPO + DAgger teacher (LoRA copy of the stage-1 actor)" if scfg.teacher.enabled
                                     else "plain PPO"))
    clips = "every bundled clip" if e.clips is None else f"{len(e.clips)} clip(s)"
    held = f", {len(e.eval_clips)} held out" if e.eval_clips else ""
    return (f"{_stage_label(cfg, s)}: {what}; {scfg.iterations} iterations x {frames} frames "
            f"({e.num_envs} envs x {p.steps_per_env} steps) = {scfg.iterations * frames:,} frames; {clips}{held}")


def _write_json_atomic(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)


def finish_run(root: Path, cfg: TrainConfig, stages: list[int]) -> Path:
    """Evaluate each stage's final policy (and the zero-residual control), render it, plot and write ``report.md``."""
    from torchrl_mmppo.training.evaluate import evaluate_checkpoint, render_checkpoint
    from torchrl_mmppo.training.report import StageReport, stage_facts

    notes: list[str] = [
        f"Every {cfg.run.checkpoint_interval} iterations (run.checkpoint_interval) the collector restarts all "
        "episodes at fresh reference states so that a resumed run continues exactly; the short bumps in the "
        "curves at those iterations are these restarts.",
        "Training reward and tracking error are averages over the collected steps with the exploration noise; "
        "eval numbers use deterministic actions from the first frame of every clip.",
    ]
    reports: list[StageReport] = []
    wall = 0.0
    for s in stages:
        stage_dir = root / f"stage{s}"
        scfg = cfg.stage(s)
        ckpt = CheckpointManager(stage_dir / "checkpoints").latest()
        state = CheckpointManager.load(ckpt)
        wall += float(state["wall_time"])
        p = scfg.ppo
        facts = stage_facts(read_metrics(stage_dir / "metrics.csv"), iterations=int(state["iteration"]),
                            frames=int(state["frames"]), wall_time=float(state["wall_time"]), min_lr=p.min_lr,
                            max_lr=p.max_lr, desired_kl=p.desired_kl, schedule=p.schedule)
        ev = None
        if cfg.run.eval_episodes > 0:
            logger.info("evaluating the %s policy and the zero-residual control (deterministic, every clip "
                        "from its first frame)...", _stage_label(cfg, s))
            ev = evaluate_checkpoint(ckpt, episodes=cfg.run.eval_episodes, max_steps=cfg.run.eval_max_steps)
            _write_json_atomic(stage_dir / "eval.json", ev)
            logger.info("  success %.2f, %.2f s of %.2f s per episode (control: %.2f, %.2f s); per clip in %s",
                        ev["overall"]["success_rate"], ev["overall"]["episode_s"], ev["overall"]["full_episode_s"],
                        ev["baseline"]["overall"]["success_rate"], ev["baseline"]["overall"]["episode_s"],
                        stage_dir / "eval.json")
        reports.append(StageReport(_stage_label(cfg, s), facts, ev))
    bounds = {f"stage {s}": {"min_lr": cfg.stage(s).ppo.min_lr, "max_lr": cfg.stage(s).ppo.max_lr,
                             "desired_kl": cfg.stage(s).ppo.desired_kl} for s in stages}
    plots = make_plots({f"stage {s}": root / f"stage{s}" for s in stages}, root / "plots", bounds=bounds)
    media: dict[str, Path | None] = {}
    if cfg.run.render:
        for s in stages:
            from torchrl_mmppo.training.components import split_clips

            clip = split_clips(cfg.stage(s).env)[0][0]
            logger.info("rendering the %s policy on %s (%d steps at most)...", _stage_label(cfg, s), clip,
                        cfg.run.render_steps)
            ckpt = CheckpointManager(root / f"stage{s}" / "checkpoints").latest()
            files, note = render_checkpoint(ckpt, root / "media", steps=cfg.run.render_steps, clip=clip,
                                            name=f"stage{s}")
            for f in files:
                if f.suffix == ".png":
                    media[f"{_stage_label(cfg, s)}, clip {clip}, deterministic actions, first "
                          f"{cfg.run.render_steps} steps or until the episode ends"] = f
            if note:
                notes.append(note)
                break
            notes += [f"{_stage_label(cfg, s)} video: [{f.name}]({os.path.relpath(f, root)})"
                      for f in files if f.suffix != ".png"]
    asked = json.loads((root / "run.json").read_text()) if (root / "run.json").is_file() else {}
    e = cfg.stage(stages[-1]).env
    summary = {"preset": cfg.preset, "stages": ", ".join(str(s) for s in stages), "seed": cfg.run.seed,
               "processes": asked.get("world_size", 1),
               "precision": cfg.run.precision, "backbone": cfg.network.backbone,
               "clips trained on": "every bundled clip" + (" but the held-out ones" if e.eval_clips else "")
               if e.clips is None else ", ".join(c for c in e.clips if c not in (e.eval_clips or [])),
               "held-out clips (env.eval_clips)": ", ".join(e.eval_clips) if e.eval_clips else "none",
               "training wall time (s)": round(wall, 1)}
    return write_report(root / "report.md", title="DAgger-MMPPO run report", summary=summary,
                        stages=reports, plots=plots, media=media, notes=notes)


def _last_stage(run: Path, stage: int | None) -> int:
    if stage is not None:
        return stage
    for s in (2, 1):
        if CheckpointManager(Path(run) / f"stage{s}" / "checkpoints").latest() is not None:
            return s
    raise RunError(f"{str(run)!r} holds no stage checkpoints (stage1/checkpoints or stage2/checkpoints)")


def _check_run_folder(run) -> Path:
    run = Path(run)
    if not run.is_dir():
        raise RunError(f"{str(run)!r} is not a run folder (it does not exist or is a file)")
    return run


def _check_option(value, name: str, allow_none: bool = True):
    from torchrl_mmppo.training.evaluate import check_positive_int

    if value is None and allow_none:
        return None
    try:
        return check_positive_int(value, name)
    except ValueError as err:
        raise RunError(str(err)) from None


def _check_stage(stage) -> int | None:
    if stage is not None and stage not in (1, 2):
        raise RunError(f"stage must be 1 or 2, got {stage!r}")
    return stage


def _fresh_path(folder: Path, stem: str, suffix: str) -> Path:
    path = folder / f"{stem}{suffix}"
    k = 2
    while path.exists():
        path, k = folder / f"{stem}_{k}{suffix}", k + 1
    return path


def evaluate_run(run, *, stage: int | None = None, clips=None, episodes: int | None = None,
                 max_steps: int | None = None, json_path=None, baseline: bool = True):
    """``eval RUN``: evaluate the final policy of a stage (and the zero-residual control); ``(results, path, note)``.

    The results go to ``json_path`` or, by default, to a new ``RUN/eval/stage<N>_<timestamp>.json``, so
    the ``stage<N>/eval.json`` that ``report.md`` quotes is never replaced silently (``note`` says when
    ``json_path`` replaced a file). Every option is checked before anything runs.
    """
    from torchrl_mmppo.training.evaluate import evaluate_checkpoint

    run = _check_run_folder(run)
    stage = _check_stage(stage)
    episodes = _check_option(episodes, "--episodes")
    max_steps = _check_option(max_steps, "--max-steps")
    if clips is not None and not list(clips):
        raise RunError("--clips needs at least one clip id (python -m torchrl_mmppo clips lists them)")
    if json_path is not None and Path(json_path).is_dir():
        raise RunError(f"--json {str(json_path)!r} is a folder; give a file path")
    s = _last_stage(run, stage)
    ckpt = find_stage_checkpoint(run / f"stage{s}", stage=s, what="eval")
    cfg = load_config(run / "config.yaml") if (run / "config.yaml").is_file() else None
    if episodes is None:
        episodes = max(1, cfg.run.eval_episodes) if cfg else 1
    try:
        results = evaluate_checkpoint(ckpt, clips=clips, episodes=episodes, max_steps=max_steps, baseline=baseline)
    except (ValueError, KeyError, TypeError) as err:
        raise RunError(f"eval: {err.args[0] if err.args else err}") from None
    if not results["per_clip"]:
        raise RunError("eval produced no per-clip results; nothing written")
    note = None
    if json_path is None:
        path = _fresh_path(run / "eval", f"stage{s}_{time.strftime('%Y%m%d-%H%M%S')}", ".json")
    else:
        path = Path(json_path)
        if path.exists():
            note = f"replaced {path}"
    _write_json_atomic(path, results)
    return results, path, note


def render_run(run, *, stage: int | None = None, clip: str | None = None, steps: int | None = None, out=None):
    """``render RUN``: film strip (PNG) and video (MP4, or GIF without ffmpeg) of a stage's policy on one clip.

    Files go to ``out`` (default ``RUN/renders``), named ``filmstrip_stage<N>_<clip>.png`` /
    ``clip_stage<N>_<clip>.mp4``: never over the ``RUN/media`` files that ``report.md`` shows. Returns
    ``(files, note)``; ``note`` says which files were replaced or why nothing was rendered.
    """
    from torchrl_mmppo.training.evaluate import render_checkpoint

    run = _check_run_folder(run)
    stage = _check_stage(stage)
    steps = _check_option(steps, "--steps")
    s = _last_stage(run, stage)
    ckpt = find_stage_checkpoint(run / f"stage{s}", stage=s, what="render")
    cfg = load_config(run / "config.yaml") if (run / "config.yaml").is_file() else None
    if steps is None:
        steps = cfg.run.render_steps if cfg else 90
    out = Path(out) if out is not None else run / "renders"
    if out.resolve() == (run / "media").resolve():
        raise RunError(f"{str(out)!r} holds the film strips report.md shows; render into another folder")
    before = {f: f.stat().st_mtime_ns for f in out.glob("*")} if out.is_dir() else {}
    try:
        files, note = render_checkpoint(ckpt, out, steps=steps, clip=clip)
    except (ValueError, KeyError, TypeError) as err:
        raise RunError(f"render: {err.args[0] if err.args else err}") from None
    replaced = [str(f) for f in files if f in before]
    if replaced:
        note = "; ".join(filter(None, [note, "replaced " + ", ".join(replaced)]))
    return files, note
