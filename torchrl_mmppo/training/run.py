"""The main job: a run folder holding one or both stages, their evaluation, plots and ``report.md``.

Layout of ``runs/<timestamp>/``::

    config.yaml         the resolved configuration
    run.json            what was asked (stages, --init-from), for --resume
    stage1/, stage2/    checkpoints/, metrics.csv, csv/, tensorboard/, eval.json
    plots/              return, tracking error, success, losses, lr, rho, lambda_I
    media/              film strip (PNG) and clip (MP4 or GIF) of the agent beside the reference ghost
    report.md           final numbers, plots and film strip

Example:
    >>> report = train_run(preset="smoke", out="runs/smoke")   # doctest: +SKIP
"""
from __future__ import annotations

import json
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

__all__ = ["train_run", "evaluate_run", "render_run", "RunError"]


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


def finish_run(root: Path, cfg: TrainConfig, stages: list[int]) -> Path:
    """Evaluate each stage's final policy, render the last one, plot and write ``report.md``."""
    from torchrl_mmppo.training.evaluate import evaluate_checkpoint, render_checkpoint

    notes: list[str] = [
        f"Every {cfg.run.checkpoint_interval} iterations (run.checkpoint_interval) the collector restarts all "
        "episodes at fresh reference states so that a resumed run continues exactly; the short bumps in the "
        "curves at those iterations are these restarts.",
        "Training reward and tracking error are averages over the collected steps with the exploration noise; "
        "eval numbers use deterministic actions from the first frame of every clip.",
    ]
    results: dict[str, dict[str, Any]] = {}
    wall = 0.0
    for s in stages:
        stage_dir = root / f"stage{s}"
        ckpt = CheckpointManager(stage_dir / "checkpoints").latest()
        state = CheckpointManager.load(ckpt)
        wall += float(state["wall_time"])
        rows = read_metrics(stage_dir / "metrics.csv")
        res: dict[str, Any] = {"iterations": state["iteration"], "frames": state["frames"],
                               "train wall time (s)": round(float(state["wall_time"]), 1)}
        if rows:
            tail = rows[-max(1, len(rows) // 10):]
            for key, label in (("train/reward", "train mean step reward (last 10%)"),
                               ("train/tracking_error", "train tracking error (last 10%)"),
                               ("train/success_rate", "train episode success (last 10%)"),
                               ("train/episode_return", "train episode return (last 10%)")):
                vals = [r[key] for r in tail if key in r]
                if vals:
                    res[label] = sum(vals) / len(vals)
            head = rows[: max(1, len(rows) // 10)]
            for key, label in (("train/reward", "train mean step reward (first 10%)"),
                               ("train/tracking_error", "train tracking error (first 10%)"),
                               ("train/episode_return", "train episode return (first 10%)")):
                vals = [r[key] for r in head if key in r]
                if vals:
                    res[label] = sum(vals) / len(vals)
        if cfg.run.eval_episodes > 0:
            ev = evaluate_checkpoint(ckpt, episodes=cfg.run.eval_episodes, max_steps=cfg.run.eval_max_steps)
            (stage_dir / "eval.json").write_text(json.dumps(ev, indent=2))
            for k, v in ev["summary"].items():
                res[f"eval {k}"] = v
        results[f"stage {s}"] = res
    plots = make_plots({f"stage {s}": root / f"stage{s}" for s in stages}, root / "plots")
    media: dict[str, Path | None] = {}
    if cfg.run.render:
        for s in stages:
            ckpt = CheckpointManager(root / f"stage{s}" / "checkpoints").latest()
            files, note = render_checkpoint(ckpt, root / "media", steps=cfg.run.render_steps)
            for f in files:
                if f.suffix == ".png":
                    media[f"stage {s} (first clip, deterministic actions)"] = f
            if note:
                notes.append(note)
                break
            notes += [f"stage {s} clip: [{f.name}]({os.path.relpath(f, root)})" for f in files if f.suffix != ".png"]
    asked = json.loads((root / "run.json").read_text()) if (root / "run.json").is_file() else {}
    summary = {"preset": cfg.preset, "stages": ", ".join(str(s) for s in stages), "seed": cfg.run.seed,
               "processes": asked.get("world_size", 1),
               "precision": cfg.run.precision, "backbone": cfg.network.backbone,
               "training wall time (s)": round(wall, 1)}
    return write_report(root / "report.md", title="DAgger-MMPPO run report", summary=summary,
                        stage_results=results, plots=plots, media=media, notes=notes)


def _last_stage(run: Path, stage: int | None) -> int:
    if stage is not None:
        return stage
    for s in (2, 1):
        if CheckpointManager(Path(run) / f"stage{s}" / "checkpoints").latest() is not None:
            return s
    raise RunError(f"{str(run)!r} holds no stage checkpoints (stage1/checkpoints or stage2/checkpoints)")


def evaluate_run(run, *, stage: int | None = None, episodes: int | None = None, max_steps: int | None = None):
    """``eval RUN``: evaluate the final policy of a stage; writes ``<stage>/eval.json``."""
    from torchrl_mmppo.training.evaluate import evaluate_checkpoint

    run = Path(run)
    s = _last_stage(run, stage)
    ckpt = find_stage_checkpoint(run / f"stage{s}", stage=s, what="eval")
    cfg = load_config(run / "config.yaml") if (run / "config.yaml").is_file() else None
    episodes = episodes or (cfg.run.eval_episodes if cfg else 2) or 1
    max_steps = max_steps or (cfg.run.eval_max_steps if cfg else 300)
    results = evaluate_checkpoint(ckpt, episodes=episodes, max_steps=max_steps)
    path = run / f"stage{s}" / "eval.json"
    path.write_text(json.dumps(results, indent=2))
    return results, path


def render_run(run, *, stage: int | None = None, steps: int = 90):
    """``render RUN``: film strip (PNG) and clip (MP4, or GIF without ffmpeg) under ``RUN/media``."""
    from torchrl_mmppo.training.evaluate import render_checkpoint

    run = Path(run)
    s = _last_stage(run, stage)
    ckpt = find_stage_checkpoint(run / f"stage{s}", stage=s, what="render")
    return render_checkpoint(ckpt, run / "media", steps=steps)
