"""Learning result: DAgger-MMPPO (stage 1 then stage 2) against PPO from scratch on the stage-2 task.

Protocol (the defaults of :data:`PROTOCOL`):

* Task: :class:`~torchrl_mmppo.envs.HumanoidMimicEnv`, full physics (stage 2), on a FIXED set of
  four clips of the bundled walking set (:data:`CLIPS`, 2.5-4.5 s each). Reward, observation
  normalisation, networks (2x256 MLP actor and critic) and PPO settings are the trainer's defaults
  (preset ``quickstart``, reference-residual actions included); 64 humanoids x 32 steps = 2048
  frames per iteration.
* Arm ``dagger_mmppo``: stage 1 (fixed base, state substitution, PPO) for ``stage1_iterations``,
  then stage 2 (DAgger-MMPPO: student and LoRA DAgger network from the stage-1 actor) for
  ``stage2_iterations``.
* Arm ``ppo_scratch``: PPO from random initialisation directly on the stage-2 env (teacher off),
  for ``stage1_iterations + stage2_iterations`` iterations: the SAME number of frames in total and
  the same networks, so the comparison charges DAgger-MMPPO for its stage-1 frames.
* Seeds: ``seeds`` (3), each arm run once per seed, one after the other.
* Curves vs total frames (mean over seeds, band = min..max): the mean per-step tracking reward of
  the training batches (``train/reward``: the comic reward), and, from a deterministic evaluation of
  the latest checkpoint every ``eval_every`` iterations (``eval_episodes`` episodes per clip from
  the clip's first frame, at most ``eval_max_steps`` steps), the episode length and the success rate
  (episode reaches the clip's end without the tracking-error termination). Stage-1 points of the
  DAgger-MMPPO arm are evaluated in the stage-1 (fixed-base) env and drawn dotted: they are not
  comparable with full physics.
* Final metrics: the final checkpoint of each (arm, seed) evaluated with ``final_eval_episodes``
  episodes per clip: success rate, episode steps, mean joint error (rad), MPJPE global and
  root-relative (mm), per clip and overall; mean and std over seeds.

Budget: about 90 minutes on the 2-core development machine. The stage lengths are the
quick-start recipe's (150 + 150 iterations, so the result is about the recipe users run), 614k
frames per run, 3.7M frames for the 6 runs: 3 seeds is the minimum for a spread, and longer stages
would not fit. Measured: the full protocol took 55 minutes (8.5-10 minutes per run, evaluations
included) while sharing the machine at low priority with other work, so a quiet machine needs
less. ``--scale`` multiplies both stage lengths; ``--seeds`` and ``--arms`` run a subset.

Protocol ``walk`` (``--protocol walk``, :data:`WALK`): the same comparison on the recipe the study
found (preset ``walk``: 256 x 32 = 8192 frames per iteration, fixed lr 3e-4, the failure curriculum,
in both stages), 2 seeds, 675 iterations (5.53M frames) per run: DAgger-MMPPO 100 stage-1 + 575
stage-2 iterations, PPO from scratch 675, i.e. exactly ``--preset walk``. Evaluations run to each
clip's end (no cap), 1 episode per clip (deterministic from the clip's first frame), every 25
iterations. Each run uses one core (``env.nthread=1``, ``run.update_threads=1``), so two run side by
side (~2 h 15 min each). The scratch arm is the recipe study's ``walk`` arm:
``--reuse-scratch benchmarks/results/recipe`` takes its curves instead of training it again, after
checking that its stage-2 configuration is this protocol's. ``learning.json`` then carries
``target``: the frames DAgger-MMPPO needs (stage 1 included) to reach PPO-from-scratch's final
success rate, mean over seeds, against scratch's own.

Protocols ``walk_ground``, ``walk_assist`` and ``walk_ground_assist``: the walk protocol with the
stage-1 -> stage-2 hand-off changed on the DAgger-MMPPO arm alone (``Protocol.dagger_overrides``), so
the study's ``walk`` arm is still their scratch run. ``walk_ground`` holds stage 1's root at the
reference height (``fixed_base_lift: 0``: the feet touch the floor, the teacher learns with contacts)
instead of 0.3 m above it; ``walk_assist`` trains stage 2 on the assisted floating base
(``stage2.assist``: the root PD wrench's scale falls from 1 to 0 over stage 2's first 150 iterations,
gone by 2.05M frames, before half of the frames PPO from scratch needs, where the target is read);
``walk_ground_assist`` does both. ``walk_ground_assist_lambda0`` is ``walk_ground_assist`` with the
imitation weight lambda_I decaying to 0 instead of to its 0.05 floor: the ``kl`` imitation term is the
student's negative log-likelihood of the DAgger network's *sampled* action, so while it is on it holds
the student's std near the DAgger network's, which stays frozen at stage 1's end (``train/action_std``
in ``metrics.csv``). ``walk_ground_assist_lambda0_norm`` adds the normaliser hand-off
``stage2.normalizer_handoff_weight=0.01``: the observation statistics copied from stage 1 weigh as 1% of
stage 1's frames (about one iteration), so stage 2's own take over at once: under full physics the
reference root position spreads up to 10x wider than on the fixed base and the root angular velocity up to
8x, and the stage-1 actor survives 1.29 / 1.28 s of full physics with refitted statistics against 1.07 /
1.03 s with stage 1's (``benchmarks/handoff_probe.py``, seeds 0 / 1). ``walk_ground_assist_lambda0_mse`` is
``walk_ground_assist_lambda0`` with ``stage2.teacher.teacher_coef_mode=mse``: the imitation term is the squared
distance of the student's mean to the DAgger network's (mean over the action dims), which leaves the student's
std to PPO from the first stage-2 iteration. ``walk_ground_assist_lambda0_fresh_critic`` is
``walk_ground_assist_lambda0`` with ``stage2.critic_handoff=false``: stage 2 starts from stage 1's actor and
normaliser but a freshly initialised critic (stage 1's learned the values of a base that never falls).
``--stage1-from RUNS`` copies each seed's finished stage 1 from another
protocol's run folders (refused unless its configuration, stage 2's section aside, is this one's), so
protocols that differ in stage 2 alone share one stage 1.

Run ``python benchmarks/learning.py --out benchmarks/results/learning`` (writes
``learning.json`` and ``learning.png`` there, plus the run folders under ``runs/``);
``--quick`` is a couple-of-minutes check of the whole pipeline at toy sizes (numbers meaningless).
Each finished (arm, seed) writes ``result.json`` in its run folder, and every evaluation point is
saved as it comes (``progress.json``); after an interruption, ``--resume`` reuses the runs finished
under the same protocol and continues the others from their latest checkpoint, keeping their points.
``--report-only`` writes the JSON and plot from what is there (an unfinished run's latest stage-2
point stands as its final metrics, and ``incomplete`` lists its frames).
It drives the trainer's public API only (``make_config``, ``StageTrainer``, ``evaluate_checkpoint``).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shutil
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import load_average, machine_info, report, write_json  # noqa: E402

CLIPS = ("CMU_016_22", "CMU_016_31", "CMU_069_01", "CMU_069_20")
ARMS = ("dagger_mmppo", "ppo_scratch")
RESULT_FILE = "result.json"
FINAL_KEYS = ("success_rate", "episode_steps", "joint_error_rad", "mpjpe_mm", "mpjpe_local_mm")


@dataclasses.dataclass
class Protocol:
    """Sizes of the comparison (see the module docstring)."""

    clips: tuple[str, ...] = CLIPS
    seeds: tuple[int, ...] = (0, 1, 2)
    num_envs: int = 64
    steps_per_env: int = 32
    stage1_iterations: int = 150
    stage2_iterations: int = 150
    eval_every: int = 25
    eval_episodes: int = 2
    final_eval_episodes: int = 4
    eval_max_steps: int | None = 300
    """Cap on an evaluation episode's steps (``None``: each clip's end)."""
    preset: str = "quickstart"
    overrides: tuple[str, ...] = ()
    dagger_overrides: tuple[str, ...] = ()
    """Overrides of the DAgger-MMPPO arm alone (its stage-1 base, the assisted floating base): the
    ppo_scratch arm stays the recipe it is measured against."""

    @property
    def frames_per_iteration(self) -> int:
        return self.num_envs * self.steps_per_env

    @property
    def total_iterations(self) -> int:
        return self.stage1_iterations + self.stage2_iterations

    def validate(self) -> Protocol:
        if len(self.seeds) < 1 or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be distinct and non-empty, got {self.seeds}")
        for name in ("stage1_iterations", "stage2_iterations", "eval_every", "eval_episodes",
                     "final_eval_episodes", "num_envs", "steps_per_env"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        return self


PROTOCOL = Protocol()
# The walk recipe (preset ``walk``: 256 x 32, fixed lr 3e-4, failure curriculum) in both stages, each run
# on one core so that two share the machine. Its ppo_scratch arm is exactly ``--preset walk`` (675
# iterations), i.e. the recipe study's ``walk`` arm, which ``--reuse-scratch`` can take instead of retraining.
WALK = Protocol(seeds=(0, 1), num_envs=256, steps_per_env=32, stage1_iterations=100, stage2_iterations=575,
                eval_every=25, eval_episodes=1, final_eval_episodes=1, eval_max_steps=None, preset="walk",
                overrides=("ppo.schedule=fixed", "ppo.lr=3e-4", "curriculum.enabled=true", "env.nthread=1",
                           "run.update_threads=1"))
# The hand-off levers of the DAgger-MMPPO arm (module docstring).
GROUND = ("stage1.env.kwargs={fixed_base_lift: 0.0}",)
ASSIST = ("stage2.assist.enabled=true", "stage2.assist.decay_iterations=150")
LAMBDA0 = ("stage2.teacher.teacher_loss_coef_range=[0.0, 1.0]",)
NORM_HANDOFF = ("stage2.normalizer_handoff_weight=0.01",)
MSE = ("stage2.teacher.teacher_coef_mode=mse",)
FRESH_CRITIC = ("stage2.critic_handoff=false",)
WALK_GROUND_ASSIST = dataclasses.replace(WALK, dagger_overrides=GROUND + ASSIST)
# the action space DAgger-MMPPO was designed for (GBC, Isaac Lab's JointPositionAction): joint targets
# around a fixed standing pose, scale 0.5 (issue 29's ablation; transforms/action_modes.py)
DEFAULT_OFFSET = ("env.action_mode=default_offset", "env.action_scale=0.5")
WALK_DEFAULT_OFFSET = dataclasses.replace(WALK, overrides=WALK.overrides + DEFAULT_OFFSET)
PROTOCOLS = {"quickstart": PROTOCOL, "walk": WALK, "walk_ground_assist": WALK_GROUND_ASSIST,
             "walk_ground": dataclasses.replace(WALK, dagger_overrides=GROUND),
             "walk_assist": dataclasses.replace(WALK, dagger_overrides=ASSIST),
             "walk_ground_assist_lambda0": dataclasses.replace(WALK, dagger_overrides=GROUND + ASSIST + LAMBDA0),
             "walk_ground_assist_lambda0_norm": dataclasses.replace(
                 WALK, dagger_overrides=GROUND + ASSIST + LAMBDA0 + NORM_HANDOFF),
             "walk_ground_assist_lambda0_mse": dataclasses.replace(
                 WALK, dagger_overrides=GROUND + ASSIST + LAMBDA0 + MSE),
             "walk_ground_assist_lambda0_fresh_critic": dataclasses.replace(
                 WALK, dagger_overrides=GROUND + ASSIST + LAMBDA0 + FRESH_CRITIC),
             "walk_default_offset": WALK_DEFAULT_OFFSET,
             "walk_default_offset_ground_assist_lambda0": dataclasses.replace(
                 WALK_DEFAULT_OFFSET, dagger_overrides=GROUND + ASSIST + LAMBDA0)}
PROGRESS_FILE = "progress.json"
QUICK = Protocol(clips=CLIPS[:2], seeds=(0, 1), num_envs=8, steps_per_env=16, stage1_iterations=2,
                 stage2_iterations=2, eval_every=2, eval_episodes=1, final_eval_episodes=1, eval_max_steps=20,
                 overrides=("ppo.num_epochs=1", "ppo.num_minibatches=2"))


def _config(proto: Protocol, seed: int, *, scratch: bool, eval_every: int):
    from torchrl_mmppo.training import make_config

    overrides = [
        f"run.seed={seed}", "run.progress=false", "run.render=false", f"run.checkpoint_interval={eval_every}",
        f"env.clips=[{','.join(proto.clips)}]", f"env.num_envs={proto.num_envs}",
        f"ppo.steps_per_env={proto.steps_per_env}",
        f"stage1.iterations={proto.stage1_iterations}", f"stage2.iterations={proto.stage2_iterations}",
        *proto.overrides,
    ]
    if scratch:
        overrides += ["stage2.teacher.enabled=false", f"stage2.iterations={proto.total_iterations}"]
    else:  # a preset may train stage 2 alone (walk): DAgger-MMPPO needs both stages and the teacher
        overrides += ["run.stages=[1,2]", "stage2.teacher.enabled=true", *proto.dagger_overrides]
    return make_config(proto.preset, overrides=overrides)


def _train_stage(cfg, stage: int, directory: Path, proto: Protocol, progress: dict, save, *, init_from=None,
                 frame_offset: int = 0):
    """Train one stage in chunks of ``eval_every`` iterations, evaluating the checkpoint after each.

    Resumes from the stage's latest checkpoint; ``progress`` (its ``evals`` and ``wall_time_s``) is
    updated after every chunk and handed to ``save``, so an interrupted run loses at most one chunk.
    """
    from torchrl_mmppo.training import CheckpointManager, StageTrainer, evaluate_checkpoint

    resume = CheckpointManager(directory / "checkpoints").latest() is not None
    # init_from on a resume too: a stage-2 trainer builds its DAgger network from the stage-1 actor before
    # the checkpoint's parameters are loaded over it (it refuses to start without one)
    trainer = StageTrainer(cfg, stage, directory, init_from=init_from, resume=resume)
    done = {(e["stage"], e["iteration"]) for e in progress["evals"]}
    try:
        while True:
            # also right after a resume: a kill between a checkpoint and its evaluation left the point missing
            if trainer.iteration > 0 and (stage, trainer.iteration) not in done:
                ckpt = CheckpointManager(directory / "checkpoints").latest()
                ev = evaluate_checkpoint(ckpt, episodes=proto.eval_episodes, max_steps=proto.eval_max_steps,
                                         baseline=False)
                progress["evals"].append({"frames": frame_offset + trainer.frames, "iteration": trainer.iteration,
                                          "stage": stage, "train_wall_s": round(progress["wall_time_s"], 1),
                                          **ev["overall"]})
                done.add((stage, trainer.iteration))
                save(progress)
            if trainer.iteration >= cfg.stage(stage).iterations:
                break
            t0 = time.perf_counter()
            trainer.train(stop_after=proto.eval_every)
            progress["wall_time_s"] += time.perf_counter() - t0
        frames = trainer.frames
    finally:
        trainer.close()
    return train_curve(directory, stage, frame_offset), frames


def train_curve(directory: Path, stage: int, frame_offset: int = 0) -> list[dict]:
    """A stage's training metrics (reward, tracking error, success) per iteration, frames shifted by ``frame_offset``."""
    from torchrl_mmppo.training.report import read_metrics

    return [{"frames": frame_offset + r["frames"], "stage": stage,
             **{k: r[k] for k in ("train/reward", "train/tracking_error", "train/success_rate") if k in r}}
            for r in read_metrics(directory / "metrics.csv")]


def _stage1_config(cfg) -> dict:
    """What a DAgger-MMPPO run's stage 1 depends on: the whole configuration but stage 2's section."""
    from torchrl_mmppo.training.config import config_to_dict

    return {k: v for k, v in config_to_dict(cfg).items() if k != "stage2"}


def take_stage1(source_root: Path, seed: int, cfg, proto: Protocol, out: Path) -> dict:
    """Copy a finished stage 1 of another protocol's DAgger-MMPPO run of ``seed`` into ``out``; return its
    progress (the stage-1 evaluation points and training time).

    Refused unless that stage 1 ran ``proto.stage1_iterations`` under the same configuration (everything
    but stage 2's section), i.e. unless training it again would repeat it: protocols that change only
    the DAgger-MMPPO arm's stage 2 (``walk_assist``, a teacher schedule) then share their stage 1.
    """
    from torchrl_mmppo.training import CheckpointManager

    source = source_root / f"dagger_mmppo_seed{seed}"
    ckpt = CheckpointManager(source / "stage1" / "checkpoints").latest()
    if ckpt is None:
        raise SystemExit(f"--stage1-from: {source / 'stage1'} has no checkpoint; run that protocol's stage 1 first")
    state = CheckpointManager.load(ckpt)
    if state["iteration"] != proto.stage1_iterations:
        raise SystemExit(f"--stage1-from: {ckpt} is stage-1 iteration {state['iteration']}, this protocol trains "
                         f"{proto.stage1_iterations}; take a finished stage 1 of the same length")
    from torchrl_mmppo.training.config import config_from_dict

    ours = _stage1_config(cfg)
    # through today's dataclasses: a field added since that run was saved reads as its default (the
    # behaviour the run had), so only settings that were really different refuse the copy
    theirs = _stage1_config(config_from_dict(state["config"]))
    if theirs != ours:
        diff = sorted(k for k in set(ours) | set(theirs) if ours.get(k) != theirs.get(k))
        raise SystemExit(f"--stage1-from: {source} trained stage 1 under another configuration (sections {diff} "
                         "differ), so it is not this protocol's stage 1; train it instead (drop --stage1-from)")
    stored = json.loads((source / PROGRESS_FILE).read_text())
    evals = [e for e in stored["evals"] if e["stage"] == 1]
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(source / "stage1", out / "stage1")
    wall = max((e["train_wall_s"] for e in evals if e["iteration"] == proto.stage1_iterations), default=0.0)
    return {"evals": evals, "wall_time_s": wall, "stage1_from": str(source)}


def run_arm(arm: str, seed: int, proto: Protocol, root: Path, *, resume: bool = False,
            stage1_from: Path | None = None) -> dict:
    """Train one (arm, seed) and evaluate its final checkpoint; return its curves and metrics.

    With ``resume``, a run interrupted under the same protocol continues from its checkpoints and keeps
    its evaluation points (``progress.json``); otherwise its folder starts empty. ``stage1_from`` (a
    ``--runs`` folder of another protocol) gives DAgger-MMPPO the stage 1 it trained there, when its
    configuration is this protocol's (:func:`take_stage1`), instead of training it again.
    """
    from torchrl_mmppo.training import CheckpointManager, evaluate_checkpoint

    out = root / f"{arm}_seed{seed}"
    progress = read_progress(out, proto) if resume else None
    if progress is None:
        if out.exists():
            shutil.rmtree(out)
        progress = {"evals": [], "wall_time_s": 0.0}

    def save(state):
        write_json(out / PROGRESS_FILE, {"protocol": _protocol_dict(proto), **state})

    if arm == "dagger_mmppo":
        cfg = _config(proto, seed, scratch=False, eval_every=proto.eval_every)
        if stage1_from is not None and CheckpointManager(out / "stage1" / "checkpoints").latest() is None:
            progress = take_stage1(stage1_from, seed, cfg, proto, out)
            save(progress)
        train1, frames1 = _train_stage(cfg, 1, out / "stage1", proto, progress, save)
        train2, _ = _train_stage(cfg, 2, out / "stage2", proto, progress, save, init_from=out / "stage1",
                                 frame_offset=frames1)
        train = train1 + train2
    elif arm == "ppo_scratch":
        cfg = _config(proto, seed, scratch=True, eval_every=proto.eval_every)
        train, _ = _train_stage(cfg, 2, out / "stage2", proto, progress, save)
    else:
        raise ValueError(f"unknown arm {arm!r}; expected one of {ARMS}")
    ckpt = CheckpointManager(out / "stage2" / "checkpoints").latest()
    final = evaluate_checkpoint(ckpt, episodes=proto.final_eval_episodes, max_steps=proto.eval_max_steps,
                                baseline=False)
    result = {"arm": arm, "seed": seed, "wall_time_s": progress["wall_time_s"], "train_curve": train,
              "eval_curve": progress["evals"], "final": final["overall"], "final_per_clip": final["per_clip"],
              "run_folder": str(out), **({"stage1_from": progress["stage1_from"]} if "stage1_from" in progress else {})}
    write_json(out / RESULT_FILE, {"protocol": _protocol_dict(proto), **result})
    return result


def read_progress(out: Path, proto: Protocol) -> dict | None:
    """The saved evaluation points and training time of an interrupted run of ``proto``, else ``None``."""
    path = out / PROGRESS_FILE
    try:
        stored = json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None
    if not _same_protocol(stored.pop("protocol", None), proto):
        return None
    return stored


def partial_result(arm: str, seed: int, proto: Protocol, root: Path) -> dict | None:
    """What an unfinished (arm, seed) has so far: its curves, its latest stage-2 point as ``final``."""
    out = root / f"{arm}_seed{seed}"
    progress = read_progress(out, proto)
    if progress is None:
        return None
    stage2 = [e for e in progress["evals"] if e["stage"] == 2]
    offset = proto.stage1_iterations * proto.frames_per_iteration if arm == "dagger_mmppo" else 0
    train = [p for stage, shift in ((1, 0), (2, offset)) if (out / f"stage{stage}" / "metrics.csv").exists()
             for p in train_curve(out / f"stage{stage}", stage, shift)]
    final = {k: v for k, v in stage2[-1].items() if k not in ("frames", "iteration", "stage", "train_wall_s")} \
        if stage2 else {}
    return {"arm": arm, "seed": seed, "wall_time_s": progress["wall_time_s"], "train_curve": train,
            "eval_curve": progress["evals"], "final": final, "final_per_clip": {}, "run_folder": str(out),
            "complete": False, "frames_done": progress["evals"][-1]["frames"] if progress["evals"] else 0}


def study_scratch_result(seed: int, proto: Protocol, study: Path) -> dict:
    """The recipe study's ``walk`` arm as this protocol's ppo_scratch run (same config, same evaluation).

    Raises ``SystemExit`` naming the difference when the study's run is not this protocol's scratch run.
    """
    from benchmarks import recipe_study
    from torchrl_mmppo.training.config import config_to_dict

    path = study / f"walk_seed{seed}" / recipe_study.CURVE
    if not path.exists():
        raise SystemExit(f"--reuse-scratch: {path} is missing; run benchmarks/recipe_study.py --arms walk "
                         f"--seeds {seed} first, or drop --reuse-scratch")
    record = json.loads(path.read_text())
    ours = config_to_dict(_config(proto, seed, scratch=True, eval_every=proto.eval_every))
    theirs = config_to_dict(recipe_study.arm_config("walk", seed, proto.total_iterations, proto.eval_every)[0])
    diff = sorted(k for k in ours["stage2"] if ours["stage2"][k] != theirs["stage2"][k])
    if diff or ours["run"]["seed"] != theirs["run"]["seed"] or proto.eval_max_steps is not None:
        raise SystemExit(f"--reuse-scratch: the study's walk arm is not this protocol's scratch run "
                         f"(stage-2 sections that differ: {diff or 'none'}; the study evaluates to each clip's end)")
    points = [p for p in record["points"] if p["iteration"] <= proto.total_iterations]
    evals = [{"stage": 2, **{k: v for k, v in p.items() if k != "per_clip"}} for p in points]
    last = points[-1] if points else {}
    return {"arm": "ppo_scratch", "seed": seed, "wall_time_s": last.get("train_wall_s", 0.0), "train_curve": [],
            "eval_curve": evals,
            "final": {k: v for k, v in last.items() if k not in ("frames", "iteration", "train_wall_s", "per_clip")},
            "final_per_clip": last.get("per_clip", {}), "run_folder": str(path.parent),
            "complete": bool(points) and points[-1]["iteration"] == proto.total_iterations,
            "reused_from": str(path)}


def _protocol_dict(proto: Protocol) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(proto)))  # tuples as lists, as read back from JSON


def _same_protocol(stored: dict | None, proto: Protocol) -> bool:
    """Whether a run stored under ``stored`` is a run of ``proto``: the seed list is the invocation's, not
    the run's (a run of seed 1 started with ``--seeds 1`` belongs to the ``--seeds 0 1`` study too)."""
    if stored is None:
        return False
    ours = _protocol_dict(proto)
    defaults = _protocol_dict(Protocol())
    stored = {**{k: defaults[k] for k in ours if k not in stored}, **stored}  # fields added since it ran
    return {k: v for k, v in stored.items() if k != "seeds"} == {k: v for k, v in ours.items() if k != "seeds"}


def finished_result(arm: str, seed: int, proto: Protocol, root: Path) -> dict | None:
    """The stored result of a completed (arm, seed) run under the same protocol, else ``None``."""
    path = root / f"{arm}_seed{seed}" / RESULT_FILE
    if not path.exists():
        return None
    try:
        stored = json.loads(path.read_text())
    except json.JSONDecodeError:
        return None  # a torn file: run it again
    if not _same_protocol(stored.pop("protocol", None), proto):
        return None
    return stored


def _mean_std(values: list[float]) -> dict:
    values = [v for v in values if v is not None and not math.isnan(v)]
    if not values:
        return {"mean": float("nan"), "std": float("nan"), "n": 0}
    return {"mean": statistics.fmean(values), "std": statistics.pstdev(values) if len(values) > 1 else 0.0,
            "n": len(values)}


def summarize(results: list[dict]) -> dict:
    """Final metrics per arm: per seed, and mean / std over seeds."""
    arms = {}
    for arm in ARMS:
        runs = [r for r in results if r["arm"] == arm]
        if not runs:
            continue
        arms[arm] = {
            "per_seed": {str(r["seed"]): r["final"] for r in runs},
            "over_seeds": {k: _mean_std([r["final"].get(k) for r in runs]) for k in FINAL_KEYS},
            "wall_time_s": {str(r["seed"]): r["wall_time_s"] for r in runs},
        }
    return arms


def _series(curves: list[list[dict]], key: str, stage: int | None, x_key: str = "frames", x_scale: float = 1.0):
    """(x, mean, min, max) of ``key`` over the seeds' curves, on the first seed's grid (x: ``x_key``, mean over
    seeds, times ``x_scale``)."""
    picked = [[p for p in c if key in p and (stage is None or p["stage"] == stage)] for c in curves]
    n = min((len(p) for p in picked), default=0)
    if n == 0:
        return [], [], [], []
    if any(x_key not in p[i] for p in picked for i in range(n)):
        return [], [], [], []
    xs = [picked[0][i]["frames"] if x_key == "frames" else statistics.fmean(p[i][x_key] for p in picked) * x_scale
          for i in range(n)]
    vals = [[p[i][key] for p in picked] for i in range(n)]
    return xs, [statistics.fmean(v) for v in vals], [min(v) for v in vals], [max(v) for v in vals]


def plot(results: list[dict], proto: Protocol, path: Path) -> Path:
    """Tracking reward, episode length and success vs frames, success vs training time; mean over seeds,
    min-max band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("train_curve", "train/reward", "tracking reward per step (train)", "frames"),
              ("eval_curve", "episode_steps", "episode length (eval, steps)", "frames"),
              ("eval_curve", "success_rate", "success rate (eval)", "frames"),
              ("eval_curve", "success_rate", "success rate (eval) vs training time", "train_wall_s")]
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 3.8))
    colours = {"dagger_mmppo": "tab:blue", "ppo_scratch": "tab:orange"}
    labels = {"dagger_mmppo": "DAgger-MMPPO", "ppo_scratch": "PPO from scratch"}
    stage1_frames = proto.stage1_iterations * proto.frames_per_iteration
    for ax, (curve, key, title, x_key) in zip(axes, panels):
        for arm in ARMS:
            curves = [r[curve] for r in results if r["arm"] == arm]
            if not curves:
                continue
            stages = (1, 2) if arm == "dagger_mmppo" else (2,)
            for stage in stages:
                x, mean, lo, hi = _series(curves, key, stage, x_key, 1 / 60 if x_key == "train_wall_s" else 1.0)
                if not x:
                    continue
                dotted = arm == "dagger_mmppo" and stage == 1
                ax.plot(x, mean, color=colours[arm], linestyle=":" if dotted else "-",
                        label=labels[arm] + (" (stage 1, fixed base)" if dotted else ""))
                ax.fill_between(x, lo, hi, color=colours[arm], alpha=0.15)
        if x_key == "frames":
            ax.axvline(stage1_frames, color="grey", linewidth=0.8, linestyle="--")
        ax.set_title(title)
        ax.set_xlabel("frames" if x_key == "frames" else "training minutes (evaluations excluded)")
        ax.grid(alpha=0.3)
    axes[2].legend(fontsize=8)
    fig.suptitle(f"{len(proto.seeds)} seeds, clips {', '.join(proto.clips)}; dashed line: end of stage 1", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def frames_to_reach(results: list[dict], arm: str, target: float) -> int | None:
    """First frame count at which ``arm``'s stage-2 eval success, mean over its seeds, reaches ``target``."""
    x, mean, _, _ = _series([r["eval_curve"] for r in results if r["arm"] == arm], "success_rate", 2)
    return next((f for f, m in zip(x, mean) if m >= target - 1e-9), None)


def speedup(results: list[dict]) -> dict:
    """The issue's target: frames DAgger-MMPPO needs to reach PPO-from-scratch's final success."""
    scratch = [r for r in results if r["arm"] == "ppo_scratch" and r["final"]]
    if not scratch or not any(r["arm"] == "dagger_mmppo" for r in results):
        return {}
    target = statistics.fmean(r["final"]["success_rate"] for r in scratch)
    s_frames = frames_to_reach(results, "ppo_scratch", target)
    d_frames = frames_to_reach(results, "dagger_mmppo", target)
    return {"scratch_final_success": target, "scratch_frames": s_frames, "dagger_frames": d_frames,
            "dagger_over_scratch": None if d_frames is None or not s_frames else d_frames / s_frames}


def at_equal_frames(results: list[dict]) -> dict:
    """Each arm's stage-2 eval metrics (mean over seeds) at the largest frame count every run has reached:
    the fair comparison when some run stopped early."""
    lasts = [max((e["frames"] for e in r["eval_curve"] if e["stage"] == 2), default=0) for r in results]
    if not results or min(lasts) == 0:
        return {}
    frames, out = min(lasts), {}
    for arm in ARMS:
        points = [e for r in results if r["arm"] == arm for e in r["eval_curve"] if e["stage"] == 2 and e["frames"] == frames]
        if points:
            out[arm] = {k: statistics.fmean(e[k] for e in points) for k in ("success_rate", "episode_s", "mpjpe_local_mm")}
            out[arm]["runs"] = len(points)
    return {"frames": frames, "arms": out}


def format_summary(arms: dict) -> str:
    from benchmarks.common import format_table

    rows = []
    for arm, s in arms.items():
        o = s["over_seeds"]
        rows.append([arm] + [f"{o[k]['mean']:.3f} +- {o[k]['std']:.3f}" for k in FINAL_KEYS])
    return format_table(["arm", *FINAL_KEYS], rows)


def _collect(arm: str, seed: int, proto: Protocol, args) -> tuple[dict, str]:
    """One (arm, seed)'s result and how it was obtained."""
    if arm == "ppo_scratch" and args.reuse_scratch is not None:
        return study_scratch_result(seed, proto, args.reuse_scratch), "reused from the recipe study"
    done = finished_result(arm, seed, proto, args.runs) if args.resume or args.report_only else None
    if done is not None:
        return done, "reused"
    if args.report_only:
        partial = partial_result(arm, seed, proto, args.runs)
        return partial, "partial" if partial else "not run"
    return run_arm(arm, seed, proto, args.runs, resume=args.resume, stage1_from=args.stage1_from), "trained"


def _parse(argv) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=None,
                        help="folder for learning.json and learning.png (default benchmarks/results/learning, "
                             "benchmarks/results/learning_<protocol> with another --protocol, runs/learning_quick with --quick)")
    parser.add_argument("--runs", type=Path, default=None,
                        help="folder for the run folders (default runs/learning[_<protocol>|_quick])")
    parser.add_argument("--protocol", choices=sorted(PROTOCOLS), default="quickstart",
                        help="quickstart: the quick-start recipe, 64 x 32 (the original benchmark); walk: the "
                             "walk recipe, 256 x 32, 675 iterations per run, evaluated to each clip's end; "
                             "walk_ground_assist: walk, with DAgger-MMPPO's stage 1 at the reference height "
                             "and its stage 2 on the assisted floating base; walk_ground, walk_assist: one of "
                             "the two; walk_ground_assist_lambda0: walk_ground_assist with the imitation weight decaying to 0 "
                             "instead of to its 0.05 floor; walk_ground_assist_lambda0_norm: that, with stage 1's "
                             "observation statistics weighing 1%% of their frames at the hand-off; "
                             "walk_ground_assist_lambda0_mse: walk_ground_assist_lambda0 imitating the mean only; "
                             "walk_ground_assist_lambda0_fresh_critic: walk_ground_assist_lambda0 with a fresh "
                             "stage-2 critic; walk_default_offset, walk_default_offset_ground_assist_lambda0: walk and "
                             "walk_ground_assist_lambda0 with actions around a fixed standing pose (env.action_mode="
                             "default_offset, scale 0.5) instead of the reference pose")
    parser.add_argument("--quick", action="store_true", help="toy sizes, 2 seeds (checks the pipeline)")
    parser.add_argument("--seeds", type=int, nargs="+", default=None)
    parser.add_argument("--scale", type=float, default=1.0, help="multiply both stages' iteration counts")
    parser.add_argument("--arms", nargs="+", choices=ARMS, default=list(ARMS))
    parser.add_argument("--resume", action="store_true",
                        help="reuse finished (arm, seed) runs of the same protocol and continue interrupted ones")
    parser.add_argument("--reuse-scratch", type=Path, default=None, metavar="STUDY_DIR",
                        help="take the ppo_scratch runs from the recipe study's walk arm (e.g. "
                             "benchmarks/results/recipe), after checking that they are this protocol's")
    parser.add_argument("--stage1-from", type=Path, default=None, metavar="RUNS_DIR",
                        help="DAgger-MMPPO: copy the finished stage 1 of each seed from another protocol's --runs "
                             "folder instead of training it, after checking that its configuration is this one's")
    parser.add_argument("--report-only", action="store_true",
                        help="train nothing: write the JSON and plot from finished and interrupted runs")
    args = parser.parse_args(argv)
    suffix = "_quick" if args.quick else ("" if args.protocol == "quickstart" else f"_{args.protocol}")
    args.runs = args.runs or Path(f"runs/learning{suffix}")
    args.out = args.out or (Path("runs/learning_quick") if args.quick else Path(f"benchmarks/results/learning{suffix}"))
    return args


def main(argv=None) -> dict:
    args = _parse(argv)
    proto = QUICK if args.quick else PROTOCOLS[args.protocol]
    if args.seeds is not None:
        proto = dataclasses.replace(proto, seeds=tuple(args.seeds))
    if args.scale != 1.0:
        proto = dataclasses.replace(proto, stage1_iterations=max(1, round(proto.stage1_iterations * args.scale)),
                                    stage2_iterations=max(1, round(proto.stage2_iterations * args.scale)))
    proto.validate()
    start = time.perf_counter()
    load_start = load_average()
    results = []
    for seed in proto.seeds:
        for arm in args.arms:
            result, how = _collect(arm, seed, proto, args)
            if result is None:
                print(f"{arm} seed {seed}: not run", flush=True)
                continue
            results.append(result)
            print(f"{arm} seed {seed}: {result['wall_time_s']:.0f} s{'' if how == 'trained' else f' ({how})'}, "
                  f"final {result['final']}", flush=True)
    arms = summarize(results)
    payload = {
        "protocol": {**dataclasses.asdict(proto), "name": "quick" if args.quick else args.protocol,
                     "frames_per_iteration": proto.frames_per_iteration,
                     "frames_per_run": proto.total_iterations * proto.frames_per_iteration},
        "final_metrics": arms,
        "target": speedup(results),
        "at_equal_frames": at_equal_frames(results),
        "incomplete": {f"{r['arm']}_seed{r['seed']}": r.get("frames_done") for r in results
                       if r.get("complete") is False},
        "curves": {f"{r['arm']}_seed{r['seed']}": {"train": r["train_curve"], "eval": r["eval_curve"]}
                   for r in results},
        "final_per_clip": {f"{r['arm']}_seed{r['seed']}": r["final_per_clip"] for r in results},
        "wall_time_s": time.perf_counter() - start,
        "machine": machine_info(load_start),
    }
    png = plot(results, proto, args.out / "learning.png")
    print(f"wrote {png}; total {payload['wall_time_s'] / 60:.1f} min; target {payload['target']}")
    return report(payload, args.out / "learning.json", format_summary(arms))


if __name__ == "__main__":
    main()
