"""The main job: a run folder holding one or both stages, their evaluation, plots and ``report.md``.

Layout of ``runs/<timestamp>/``::

    config.yaml         the resolved configuration
    run.json            what was asked (stages, --init-from) and the history of changes made on --resume
    run.lock            while a process trains into the folder: its pid (a stale lock is cleared)
    stage1/, stage2/    checkpoints/, metrics.csv, csv/, tensorboard/, eval.json
    plots/              return, tracking error, success, losses, lr, rho, lambda_I
    media/              film strip (PNG) and clip (MP4 or GIF) of the agent beside the reference ghost
    report.md           what happened in words, per-stage facts, per-clip evaluation, plots, film strips
    eval/, renders/     results of later ``eval RUN`` / ``render RUN`` calls (never over the above)

Every file is written atomically (:mod:`~torchrl_mmppo.training.atomic`). ``train`` refuses a folder
that already holds a run (``--resume`` continues it, ``--overwrite`` clears it). ``--resume`` checks
``config.yaml`` against the configuration stored in the latest checkpoint (an unreadable
``config.yaml`` is recovered from it, an unexplained difference is refused), refuses changes to what
the checkpoint was built for (``network.*``, a started stage's ``env.*``, ...) and records every
other change in ``run.json``'s ``history``. Nothing is written before all of this is checked, nor
before what the config needs from the data and the machine (clip ids, clip lengths, ``run.device``,
the physics backend: :mod:`~torchrl_mmppo.training.preflight`).

Example:
    >>> report = train_run(preset="smoke", out="runs/smoke")   # doctest: +SKIP
"""
from __future__ import annotations

import copy
import json
import logging
import os
import time
from pathlib import Path
from typing import Any

from torchrl_mmppo.training.atomic import atomic_write
from torchrl_mmppo.training.checkpoint import CheckpointManager
from torchrl_mmppo.training.config import (
    ConfigError,
    TrainConfig,
    apply_overrides,
    config_from_dict,
    config_to_dict,
    load_config,
    make_config,
    read_yaml,
    save_config,
)
from torchrl_mmppo.training.distributed import DistContext
from torchrl_mmppo.training.overrides import flatten, rename_legacy_keys
from torchrl_mmppo.training.preflight import check_run_inputs
from torchrl_mmppo.training.report import make_plots, read_metrics, write_report
from torchrl_mmppo.training.run_folder import (
    RunLock,
    as_trained,
    clear_run_folder,
    history_rows,
    is_run_folder,
    read_run_json,
    write_run_json,
)
from torchrl_mmppo.training.trainer import RunError, StageTrainer, find_stage_checkpoint
from torchrl_mmppo.training.motion_data import record_run_data
from torchrl_mmppo.envs.motion_io import MotionFileError, check_files

__all__ = ["train_run", "evaluate_run", "render_run", "RunError", "describe_stage"]

logger = logging.getLogger(__name__)


def _timestamp_dir(ctx: DistContext) -> Path:
    name = [time.strftime("runs/%Y%m%d-%H%M%S")]
    if ctx.active:
        import torch.distributed as dist

        dist.broadcast_object_list(name, src=0)
    return Path(name[0])


def _on_rank0(ctx: DistContext, fn):
    """Run ``fn`` on rank 0 only; a :class:`RunError` there is raised on every rank (none waits forever)."""
    error, result = None, None
    if ctx.is_rank0:
        try:
            result = fn()
        except RunError as err:
            error = err
    if ctx.active:
        import torch.distributed as dist

        message = [None if error is None else str(error)]
        dist.broadcast_object_list(message, src=0)
        if message[0] is not None and error is None:
            error = RunError(message[0])
    if error is not None:
        raise error
    return result


def _config_diff(old: dict, new: dict) -> dict[str, list]:
    """``{dotted key: [old, new]}`` of every leaf that differs between two ``config_to_dict`` trees."""
    # every leaf, inside mappings too; a config saved before a key was renamed reads under the new name
    a, b = rename_legacy_keys(flatten(old, leaves=())), flatten(new, leaves=())
    return {k: [a.get(k), b.get(k)] for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)}


# A started stage's checkpoint restores its weights, optimisers (with their learning rates), loss
# coefficients and schedules, and its networks, normaliser and episodes were built for its env: only
# these settings take effect when changed on --resume (the trainer re-applies ppo.lr and entropy_coeff
# over the checkpoint's); any other change to a started stage is refused. network.* is
# shared by both stages and never changes, nor does env.physics_profile (a run's physics, in any stage).
_RESUMABLE_IN_STARTED_STAGE = frozenset(
    ["iterations"] + [f"ppo.{k}" for k in ("lr", "entropy_coeff", "max_grad_norm", "num_epochs",
                                            "num_minibatches", "gamma", "lmbda", "desired_kl", "min_lr", "max_lr",
                                            "normalize_advantage", "reward_scale")]
    + ["teacher.max_grad_norm"]
)


def _frozen(key: str, started: list[int]) -> bool:
    if key.endswith(".env.motions"):  # the run's data, recorded in run.json: new data is a new run
        return True
    head, _, rest = key.partition(".")
    if head == "network" or key.endswith(".env.physics_profile"):
        return True
    return head in {f"stage{s}" for s in started} and rest not in _RESUMABLE_IN_STARTED_STAGE


def _stage_checkpoints(root: Path, stages: list[int]) -> dict[int, Path]:
    found = {}
    for s in stages:
        latest = CheckpointManager(root / f"stage{s}" / "checkpoints").latest()
        if latest is not None:
            found[s] = latest
    return found


def _check_init_from(init_from) -> str:
    """A stage-1 checkpoint for ``--init-from`` (a stage-2 one is refused); returns the path as given."""
    ckpt = find_stage_checkpoint(init_from, stage=1)
    stage = CheckpointManager.load(ckpt).get("stage")
    if stage != 1:
        raise RunError(
            f"--init-from {str(init_from)!r}: {str(ckpt)!r} is a stage-{stage} checkpoint, but stage 2 starts from "
            "the stage-1 actor: pass the run folder (its stage1/checkpoints are used) or a stage1/checkpoints/ckpt_*.pt file"
        )
    return str(init_from)


def _physics_profile_of_old_runs(stored: dict | None) -> dict | None:
    # a checkpoint written before env.physics_profile existed ran dm_control's physics
    if stored is None:
        return None
    stored = copy.deepcopy(stored)
    for stage in ("stage1", "stage2"):
        env = stored.get(stage, {}).get("env")
        if isinstance(env, dict):
            env.setdefault("physics_profile", "dm_control")
    return stored


class _Resume:
    """Everything ``--resume`` decides before it writes anything: the config, run.json, what changed."""

    def __init__(self, root: Path, yaml_path, overrides: list[str], precision: str | None):
        if not root.is_dir():
            raise RunError(f"--resume {str(root)!r}: " + ("is not a folder" if root.exists() else "does not exist"))
        RunLock(root).check()
        self.info = read_run_json(root)
        try:
            check_files(self.info.get("motions"), str(root / "run.json"))
        except MotionFileError as err:
            raise RunError(f"--resume {str(root)!r}: {err}") from None
        ckpts = _stage_checkpoints(root, self.info["stages"])
        self.started = sorted(ckpts)
        states = {s: CheckpointManager.load(p) for s, p in ckpts.items()}
        self.progress = {f"stage{s}": int(state["iteration"]) for s, state in states.items()}
        ckpt = ckpts[self.started[-1]] if ckpts else None
        stored = _physics_profile_of_old_runs(states[self.started[-1]].get("config")) if ckpts else None
        path = root / "config.yaml"
        self.recovered = None
        try:
            cfg = load_config(path)
        except ConfigError as err:
            if stored is None:
                raise RunError(
                    f"--resume {str(root)!r}: {err}; no checkpoint holds a copy of the run's configuration: "
                    "restore config.yaml or start a new run"
                ) from err
            cfg = config_from_dict(stored)
            self.recovered = f"{err}; recovered from {str(ckpt)!r}"
            logger.warning("config.yaml of %s: %s", root, self.recovered)
        if stored is not None and self.recovered is None:
            explained = {k for entry in self.info["history"] for k in entry.get("changes", {})}
            diff = {k: v for k, v in _config_diff(stored, config_to_dict(cfg)).items() if k not in explained}
            if diff:
                shown = "; ".join(f"{k}: config.yaml {new!r}, checkpoint {old!r}" for k, (old, new) in diff.items())
                raise RunError(
                    f"--resume {str(root)!r}: {str(path)!r} differs from the configuration stored in {str(ckpt)!r} "
                    f"({shown}), and run.json's history records no such change: the file was edited or damaged. "
                    "Restore it, or delete it to recover the checkpoint's configuration; to change settings on "
                    "resume use --set (the change is recorded in run.json's history)"
                )
        new = copy.deepcopy(cfg)
        if yaml_path is not None:
            apply_overrides(new, read_yaml(yaml_path))
        if overrides:
            apply_overrides(new, overrides)
        if precision is not None:
            new.run.precision = precision
        new.validate()
        check_run_inputs(new, self.info["stages"])
        self.changes = _config_diff(config_to_dict(cfg), config_to_dict(new))
        refused = [k for k in self.changes if _frozen(k, self.started)]
        if refused:
            shown = ", ".join(f"{k} ({self.changes[k][0]!r} -> {self.changes[k][1]!r})" for k in refused)
            raise RunError(
                f"--resume {str(root)!r}: {shown} cannot change on resume once the stage has a checkpoint (the "
                "checkpoint restores it, or its networks, normaliser and episodes were built for the old value); "
                f"what can change there: {sorted(_RESUMABLE_IN_STARTED_STAGE)} and run.*. Nothing was written; start "
                "a new run with the new setting instead (--stage 2 --init-from RUN reuses a finished stage 1)"
            )
        self.cfg = new

    def commit(self, root: Path) -> None:
        """Write the (changed or recovered) config and its history entry; called once a trainer accepted them."""
        if not self.changes and self.recovered is None:
            return
        entry = {"time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "command": "--resume", "progress": self.progress,
                 "changes": self.changes}
        if self.recovered is not None:
            entry["recovered_config"] = self.recovered
        self.info["history"].append(entry)
        save_config(self.cfg, root / "config.yaml")
        write_run_json(root, self.info)


def _stage_done(stage_dir: Path, iterations: int) -> bool:
    latest = CheckpointManager(stage_dir / "checkpoints").latest()
    if latest is None:
        return False
    return int(CheckpointManager.load(latest)["iteration"]) >= iterations


def _start_folder(root: Path, overwrite: bool, cfg: TrainConfig, info: dict) -> RunLock:
    """Rank 0 of a new run: take the lock, clear an old run if ``overwrite``, write config and run.json."""
    lock = RunLock(root).acquire()
    try:
        if is_run_folder(root):
            if not overwrite:
                raise RunError(_EXISTING.format(root=str(root)))
            logger.warning("--overwrite: deleting %s from %s", ", ".join(clear_run_folder(root)), root)
        save_config(cfg, root / "config.yaml")
        write_run_json(root, info)
    except BaseException:
        lock.release()
        raise
    return lock


_EXISTING = ("--out {root!r} already holds a run: continue it with --resume {root}, choose a new --out folder, "
             "or pass --overwrite to delete it and start over")


def train_run(*, preset: str | None = None, yaml_path=None, overrides=(), precision: str | None = None,
              stage: int | None = None, init_from=None, out=None, resume=None, overwrite: bool = False) -> Path | None:
    """Train the requested stage(s) into a run folder; return the path of ``report.md`` (rank 0) or None.

    A new run refuses a folder that already holds one unless ``overwrite``; ``resume`` continues a run
    folder (its own stages and ``--init-from``) and takes ``yaml_path`` / ``overrides`` / ``precision``
    as recorded changes. Everything is validated before the folder is written; the folder is locked
    while the run trains.
    """
    overrides = list(overrides or ())
    plan = None
    if resume is not None:
        given = [name for name, v in (("--preset", preset), ("--stage", stage), ("--init-from", init_from),
                                      ("--out", out), ("--overwrite", overwrite or None)) if v is not None]
        if given:
            raise RunError(f"--resume continues a run with its own settings: drop {', '.join(given)} "
                           "(change values with --set; they are recorded in run.json's history)")
        root = Path(resume)
        plan = _Resume(root, yaml_path, overrides, precision)
        cfg, stages, init_from = plan.cfg, plan.info["stages"], plan.info["init_from"]
    else:
        cfg, stages, init_from = _new_run(preset, yaml_path, overrides, precision, stage, init_from, out, overwrite)
    ctx = DistContext.from_env(cfg.run.device)
    lock = None
    try:
        if plan is None:
            root = Path(out) if out is not None else _timestamp_dir(ctx)
            info = {"stages": stages, "init_from": init_from, "world_size": ctx.world_size, "history": [],
                    "motions": record_run_data(cfg, stages)}  # the data was checked by _new_run's preflight
            ctx.barrier()  # every rank has checked the folder before rank 0 writes into it
            lock = _on_rank0(ctx, lambda: _start_folder(root, overwrite, cfg, info))
        else:
            lock = _on_rank0(ctx, lambda: RunLock(root).acquire())
        if ctx.is_rank0:
            logger.info("run folder: %s", root)
            for s in stages:
                logger.info("  %s", describe_stage(cfg, s))
        committed = _train_stages(root, cfg, stages, ctx, plan, init_from)
        if not ctx.is_rank0:
            return None
        if not committed:
            plan.commit(root)
        return finish_run(root, cfg, stages)
    finally:
        if lock is not None:
            lock.release()
        ctx.close()


def _new_run(preset, yaml_path, overrides: list[str], precision, stage, init_from, out, overwrite: bool):
    """``(cfg, stages, init_from)`` of a new run, every argument checked before anything is written."""
    cfg = make_config(preset or "quickstart", yaml_path=yaml_path, overrides=overrides)
    if precision is not None:
        cfg.run.precision = precision
        cfg.validate()
    stages = list(cfg.run.stages) if stage is None else [stage]
    if init_from is not None:
        if stages != [2]:
            raise RunError("--init-from starts stage 2 from another run's stage 1: use it with --stage 2 "
                           "(a two-stage run starts stage 2 from its own stage 1)")
        init_from = _check_init_from(init_from)
    elif stages == [2] and cfg.stage2.teacher.enabled:
        raise RunError("--stage 2 needs --init-from RUN (a run whose stage1/checkpoints hold the stage-1 actor), "
                       "or stage2.teacher.enabled=false for PPO from scratch")
    if out is not None and Path(out).exists() and not Path(out).is_dir():
        raise RunError(f"--out {str(out)!r} is a file, not a folder")
    if out is not None and is_run_folder(out) and not overwrite:
        raise RunError(_EXISTING.format(root=str(out)))
    check_run_inputs(cfg, stages)
    return cfg, stages, init_from


def _train_stages(root: Path, cfg: TrainConfig, stages: list[int], ctx: DistContext, plan, init_from) -> bool:
    """Train every stage not done yet (a resumed one from its checkpoint). A resume ``plan`` is
    committed to ``run.json`` once its first trainer is built (every change was accepted); returns
    whether it was (always true for a new run)."""
    committed = plan is None
    for s in stages:
        stage_dir = root / f"stage{s}"
        if _stage_done(stage_dir, cfg.stage(s).iterations):
            continue
        has_ckpt = CheckpointManager(stage_dir / "checkpoints").latest() is not None
        src = None
        if s == 2:
            src = root / "stage1" if 1 in stages else init_from
        trainer = StageTrainer(cfg, s, stage_dir, ctx=ctx, init_from=src, resume=plan is not None and has_ckpt)
        try:
            if not committed and ctx.is_rank0:
                plan.commit(root)
            committed = True
            trainer.train()
        finally:
            trainer.close()
        ctx.barrier()
    return committed


def _stage_label(cfg: TrainConfig, s: int) -> str:
    scfg = cfg.stage(s)
    base = "fixed base" if scfg.fixed_base else "floating base"
    algo = "DAgger-MMPPO" if scfg.teacher.enabled else "PPO"
    return f"stage {s} ({base}, {algo})"


def describe_stage(cfg: TrainConfig, s: int) -> str:
    """One line saying what a stage trains, e.g. for the start of a run.

    Example:
        >>> from torchrl_mmppo.training.config import make_config
        >>> cfg = make_config("smoke", overrides=["env.clips=[CMU_016_22,CMU_016_27]", "env.eval_clips=[CMU_016_27]"])
        >>> print(describe_stage(cfg, 2))  # doctest: +NORMALIZE_WHITESPACE
        stage 2 (floating base, DAgger-MMPPO): full physics, PPO + DAgger teacher (LoRA copy of the stage-1 actor);
        3 iterations x 128 frames (8 envs x 16 steps) = 384 frames; 1 clip(s) trained on, 1 held out for evaluation
    """
    scfg = cfg.stage(s)
    e, p = scfg.env, scfg.ppo
    frames = e.num_envs * p.steps_per_env
    what = ("root held on the raised reference, base observations substituted, plain PPO" if scfg.fixed_base
            else "full physics, " + ("PPO + DAgger teacher (LoRA copy of the stage-1 actor)" if scfg.teacher.enabled
                                     else "plain PPO"))
    held_out = e.eval_clips or []
    every = "every bundled clip" if e.motions is None else f"every clip of {e.motions}"
    clips = (every if e.clips is None else
             f"{sum(c not in held_out for c in e.clips)} clip(s)") + (" trained on" if held_out else "")
    held = f", {len(held_out)} held out for evaluation" if held_out else ""
    return (f"{_stage_label(cfg, s)}: {what}; {scfg.iterations} iterations x {frames} frames "
            f"({e.num_envs} envs x {p.steps_per_env} steps) = {scfg.iterations * frames:,} frames; {clips}{held}")


def _write_json_atomic(path: Path, data: Any) -> None:
    atomic_write(path, json.dumps(data, indent=2))


def finish_run(root: Path, cfg: TrainConfig, stages: list[int]) -> Path:
    """Evaluate each stage's final policy (and the zero-residual control), render it, plot and write ``report.md``."""
    notes: list[str] = [
        f"A checkpoint every {cfg.run.checkpoint_interval} iterations (run.checkpoint_interval) holds the "
        "episodes in flight as well, so a resumed run continues exactly where it stopped.",
        "Training reward and tracking error are averages over the collected steps with the exploration noise; "
        "eval numbers use deterministic actions from the first frame of every clip.",
    ]
    evaluated = [_evaluate_stage(root, cfg, s) for s in stages]
    reports = [report for report, _ in evaluated]
    bounds = {f"stage {s}": {"min_lr": cfg.stage(s).ppo.min_lr, "max_lr": cfg.stage(s).ppo.max_lr,
                             "desired_kl": cfg.stage(s).ppo.desired_kl} for s in stages}
    plots = make_plots({f"stage {s}": root / f"stage{s}" for s in stages}, root / "plots", bounds=bounds)
    media = _render_stages(root, cfg, stages, reports, notes) if cfg.run.render else {}
    asked = read_run_json(root)
    history, iterations = asked.get("history", []), {s: cfg.stage(s).iterations for s in stages}
    e = cfg.stage(stages[-1]).env
    summary = {"preset": cfg.preset, "stages": ", ".join(str(s) for s in stages),
               "seed": as_trained(history, "run.seed", cfg.run.seed, iterations),
               "processes": asked.get("world_size", 1),
               "precision": as_trained(history, "run.precision", cfg.run.precision, iterations),
               "backbone": cfg.network.backbone,
               "motion data (env.motions)": "the bundled clips" if e.motions is None else e.motions,
               "clips trained on": "every clip" + (" but the held-out ones" if e.eval_clips else "")
               if e.clips is None else ", ".join(c for c in e.clips if c not in (e.eval_clips or [])),
               "held-out clips (env.eval_clips)": ", ".join(e.eval_clips) if e.eval_clips else "none",
               "training wall time (s)": round(sum((wall for _, wall in evaluated), 0.0), 1)}
    return write_report(root / "report.md", title="DAgger-MMPPO run report", summary=summary,
                        stages=reports, plots=plots, media=media, notes=notes,
                        changes=history_rows(history, iterations))


def _evaluate_stage(root: Path, cfg: TrainConfig, s: int):
    """``(StageReport, wall time)`` of stage ``s``: its facts from the metrics and the final checkpoint,
    and (``run.eval_episodes > 0``) the evaluation of its final policy, written to ``eval.json``."""
    from torchrl_mmppo.training.evaluate import evaluate_checkpoint
    from torchrl_mmppo.training.report import StageReport, stage_facts

    stage_dir = root / f"stage{s}"
    ckpt = CheckpointManager(stage_dir / "checkpoints").latest()
    state = CheckpointManager.load(ckpt)
    p = cfg.stage(s).ppo
    facts = stage_facts(read_metrics(stage_dir / "metrics.csv"), iterations=int(state["iteration"]),
                        frames=int(state["frames"]), wall_time=float(state["wall_time"]), min_lr=p.min_lr,
                        max_lr=p.max_lr, desired_kl=p.desired_kl, schedule=p.schedule)
    ev = None
    if cfg.run.eval_episodes > 0:
        cap = "to its end" if cfg.run.eval_max_steps is None else f"for at most {cfg.run.eval_max_steps} steps"
        logger.info("evaluating the %s policy and the zero-residual control (deterministic, every clip "
                    "from its first frame %s)...", _stage_label(cfg, s), cap)
        ev = evaluate_checkpoint(ckpt, episodes=cfg.run.eval_episodes, max_steps=cfg.run.eval_max_steps)
        _write_json_atomic(stage_dir / "eval.json", ev)
        logger.info("  success %.2f, %.2f s of %.2f s per episode (control: %.2f, %.2f s); per clip in %s",
                    ev["overall"]["success_rate"], ev["overall"]["episode_s"], ev["overall"]["full_episode_s"],
                    ev["baseline"]["overall"]["success_rate"], ev["baseline"]["overall"]["episode_s"],
                    stage_dir / "eval.json")
    return StageReport(_stage_label(cfg, s), facts, ev), float(state["wall_time"])


def _render_stages(root: Path, cfg: TrainConfig, stages: list[int], reports: list, notes: list[str]) -> dict:
    """Film strip (and video) of each stage's final policy on its first training clip: ``{caption: png}``;
    a stage that cannot render adds its note to ``notes`` and stops the rendering."""
    from torchrl_mmppo.training.components import split_clips
    from torchrl_mmppo.training.evaluate import render_checkpoint

    media: dict[str, Path | None] = {}
    for s in stages:
        clip = split_clips(cfg.stage(s).env)[0][0]
        logger.info("rendering the %s policy on %s (%d steps at most)...", _stage_label(cfg, s), clip,
                    cfg.run.render_steps)
        ckpt = CheckpointManager(root / f"stage{s}" / "checkpoints").latest()
        files, note = render_checkpoint(ckpt, root / "media", steps=cfg.run.render_steps, clip=clip,
                                        name=f"stage{s}")
        ev = next((r.evaluation for r in reports if r.label == _stage_label(cfg, s)), None)
        m = None if ev is None else ev["per_clip"].get(clip)
        lasted = ""
        if m is not None:  # the rendered episode is the evaluated one: same start, deterministic actions
            how = ("reached the clip's end" if m["success_rate"] == 1 else
                   "was cut by run.eval_max_steps" if m["cut_rate"] == 1 else "ended")
            lasted = f" (this episode {how} at {m['episode_s']:.2f} s of a possible {m['full_episode_s']:.2f} s)"
        for f in files:
            if f.suffix == ".png":
                media[f"{_stage_label(cfg, s)}, clip {clip}, deterministic actions from its first frame, the "
                      f"first {cfg.run.render_steps} steps at most{lasted}"] = f
        if note:
            notes.append(note)
            break
        notes += [f"{_stage_label(cfg, s)} video: [{f.name}]({os.path.relpath(f, root)})"
                  for f in files if f.suffix != ".png"]
    return media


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
