"""Studies as data: one runner for every comparison of training recipes (``benchmarks/studies/*.yaml``).

A *study* is a small YAML file: a named base (a trainer preset and a list of overrides), the
clips, the seeds, the budget and the evaluation, and its *arms*, each a list of overrides on that
base. An arm is one of two kinds:

* PPO from scratch (no ``stage1_iterations``): one stage, PPO from random initialisation on the
  full-physics (stage-2) env, teacher off, for the whole budget;
* DAgger-MMPPO (``stage1_iterations: N``): stage 1 (fixed base) for N iterations, then stage 2
  (student and LoRA DAgger network from the stage-1 actor) for the rest of the budget, so the
  comparison charges it for its stage-1 frames.

Schema (every key but ``preset``, ``budget`` and ``arms`` optional)::

    preset: walk                      # the trainer preset the base starts from
    base: [env.nthread=1]             # overrides of every arm
    clips: [CMU_016_22, CMU_016_31]   # env.clips of every arm
    seeds: [0, 1]
    budget: {iterations: 675, num_envs: 256, steps_per_env: 32}   # iterations per run, stage 1 included
    eval: {every: 25, episodes: 1, final_episodes: 1, max_steps: null}   # null: to each clip's end
    out: benchmarks/results/NAME      # default; curves, study.json, study.png
    speed: benchmarks/results/bench_train_profiles.json   # optional: also compare at equal training time
    runs: runs/NAME                   # default; the trainer's run folders
    arms:
      scratch: {}
      dagger: {stage1_iterations: 100, overrides: [stage2.assist.enabled=true], label: DAgger-MMPPO}
      walk: {reuse: recipe/walk}      # read another study's arm (never trained here)
      old: {preset: clips36, overrides: [env.num_envs=64]}   # an arm may start from another preset

Every (arm, seed) trains in chunks of ``eval.every`` iterations; after each chunk the latest
checkpoint is evaluated deterministically from every clip's first frame and the point is appended
to ``<out>/<arm>_seed<seed>/curve.json`` (written atomically), so an interrupted study continues
where it stopped when the same command runs again, and a finished one trains nothing. ``--carry``
also keeps each run's latest checkpoints in ``<out>/<arm>_seed<seed>/resume/``, so a clone of the
results alone (committed, on another machine) continues the study. The report
(``study.json``, ``study.png``) tabulates every arm at equal frames (:data:`TABLE_FRAMES`: success,
seconds survived, root-relative MPJPE; mean over seeds, each seed in brackets) and plots those
three against frames. With ``speed`` (a ``bench_train.py --profiles`` JSON, every profile timed in
one run on one machine) it also tabulates and plots them at equal training time
(:func:`training_seconds`), so that arms trained on different machines compare through one
machine's measured ratio, never through two machines' clocks.

Results stored before this runner are read where they lie (:func:`read_record`): the recipe
study's ``curve.json``, and ``learning.py``'s run folders (``progress.json`` / ``result.json``,
whose ``protocol`` names their configuration, see :func:`legacy_learning_overrides`) and its
committed ``learning.json``. Run ``python benchmarks/study.py action_modes`` (``--report`` trains
nothing; ``--list`` prints the arms; ``--arms``, ``--seeds``, ``--iterations`` run a part).

Example:
    >>> study = load_study("action_modes")
    >>> list(study.arms)
    ['walk', 'walk_ground_assist_lambda0', 'walk_default_offset', 'walk_default_offset_ground_assist_lambda0']
    >>> study.arms["walk_ground_assist_lambda0"].stage1_iterations, study.iterations, study.arms["walk"].reuse
    (100, 675, 'recipe/walk')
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

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import machine_info, repo_root, write_json  # noqa: E402

STUDIES = Path(__file__).resolve().parent / "studies"
CURVE = "curve.json"
TABLE_FRAMES = (1.0e6, 2.5e6, 5.5e6)
METRICS = {"success_rate": "success", "episode_s": "seconds survived", "mpjpe_local_mm": "MPJPE root-relative (mm)"}
_STUDY_KEYS = {"preset", "base", "clips", "seeds", "budget", "eval", "out", "runs", "arms", "speed"}
_ARM_KEYS = {"overrides", "stage1_iterations", "preset", "reuse", "label"}
_EVAL_KEYS = {"every", "episodes", "final_episodes", "max_steps"}
_BUDGET_KEYS = {"iterations", "num_envs", "steps_per_env"}
EVAL_DEFAULTS = {"every": 25, "episodes": 1, "final_episodes": 1, "max_steps": None}


@dataclasses.dataclass(frozen=True)
class Arm:
    """One arm: overrides on the study's base; two stages when ``stage1_iterations`` is set."""

    name: str
    overrides: tuple[str, ...] = ()
    stage1_iterations: int | None = None
    preset: str | None = None
    reuse: str | None = None
    """``"<study>/<arm>"``: that study's stored results stand for this arm, which is never trained here."""
    label: str | None = None

    @property
    def two_stage(self) -> bool:
        return self.stage1_iterations is not None


@dataclasses.dataclass(frozen=True)
class Study:
    """A study file, read and checked (see the module docstring for the schema)."""

    name: str
    preset: str
    arms: dict[str, Arm]
    iterations: int
    """The budget of every run, in iterations (stage 1 included)."""
    out: Path
    """Where the curves, ``study.json`` and ``study.png`` are."""
    runs: Path
    """Where the trainer's run folders are."""
    base: tuple[str, ...] = ()
    clips: tuple[str, ...] = ()
    seeds: tuple[int, ...] = (0,)
    num_envs: int | None = None
    steps_per_env: int | None = None
    eval: dict = dataclasses.field(default_factory=lambda: dict(EVAL_DEFAULTS))
    speed: Path | None = None
    """A ``bench_train.py --profiles`` JSON: the report also compares the arms at equal training time,
    each arm's frames turned into seconds at its physics profile's trainer frames/s measured there."""


def _unknown(where: str, got: dict, known: set) -> None:
    extra = set(got) - known
    if extra:
        raise SystemExit(f"{where}: unknown keys {sorted(extra)}; known: {sorted(known)}")


def study_path(name: str | Path) -> Path:
    """The YAML file of a study: a path, or a name under ``benchmarks/studies/``."""
    path = Path(name)
    if path.suffix in (".yaml", ".yml"):
        return path
    path = STUDIES / f"{name}.yaml"
    if not path.exists():
        known = sorted(p.stem for p in STUDIES.glob("*.yaml"))
        raise SystemExit(f"unknown study {str(name)!r}; known: {known} (or pass a .yaml path)")
    return path


def load_study(name: str | Path) -> Study:
    """Read and check a study file (see the module docstring)."""
    path = study_path(name)
    data = yaml.safe_load(path.read_text()) or {}
    _unknown(str(path), data, _STUDY_KEYS)
    budget, ev = data.get("budget") or {}, data.get("eval") or {}
    _unknown(f"{path}: budget", budget, _BUDGET_KEYS)
    _unknown(f"{path}: eval", ev, _EVAL_KEYS)
    if "preset" not in data or "iterations" not in budget or not data.get("arms"):
        raise SystemExit(f"{path}: a study needs a preset, budget.iterations and at least one arm")
    arms = {}
    for arm, spec in data["arms"].items():
        spec = spec or {}
        _unknown(f"{path}: arm {arm}", spec, _ARM_KEYS)
        arms[arm] = Arm(str(arm), tuple(spec.get("overrides") or ()), spec.get("stage1_iterations"),
                        spec.get("preset"), spec.get("reuse"), spec.get("label"))
        s1, reuse = arms[arm].stage1_iterations, arms[arm].reuse
        if s1 is not None and not 0 < s1 < budget["iterations"]:
            raise SystemExit(f"{path}: arm {arm}: stage1_iterations={s1} must be in (0, {budget['iterations']})")
        if reuse is not None and reuse.count("/") != 1:
            raise SystemExit(f"{path}: arm {arm}: reuse={reuse!r}, expected '<study>/<arm>' (e.g. recipe/walk)")
    name, root = path.stem, repo_root()
    return Study(name=name, preset=data["preset"], arms=arms, iterations=int(budget["iterations"]),
                 base=tuple(data.get("base") or ()), clips=tuple(data.get("clips") or ()),
                 seeds=tuple(data.get("seeds") or (0,)), num_envs=budget.get("num_envs"),
                 steps_per_env=budget.get("steps_per_env"),
                 eval={**EVAL_DEFAULTS, **ev}, speed=root / data["speed"] if data.get("speed") else None,
                 out=root / data.get("out", f"benchmarks/results/{name}"), runs=root / data.get("runs", f"runs/{name}"))


def arm_overrides(study: Study, arm: Arm, seed: int, extra=()) -> list[str]:
    """The overrides that make one (arm, seed)'s config: run settings, clips and batch size, the base,
    the arm's own, then its kind (teacher off and the whole budget, or both stages), then ``extra``.

    >>> arm_overrides(load_study("action_modes"), Arm("x"), 0)[-2:]
    ['stage2.teacher.enabled=false', 'stage2.iterations=675']
    """
    head = [f"run.seed={seed}", "run.progress=false", "run.render=false",
            f"run.checkpoint_interval={study.eval['every']}"]
    if study.clips:
        head.append(f"env.clips=[{','.join(study.clips)}]")
    if study.num_envs is not None:
        head.append(f"env.num_envs={study.num_envs}")
    if study.steps_per_env is not None:
        head.append(f"ppo.steps_per_env={study.steps_per_env}")
    if arm.two_stage:
        kind = ["run.stages=[1,2]", "stage2.teacher.enabled=true", f"stage1.iterations={arm.stage1_iterations}",
                f"stage2.iterations={study.iterations - arm.stage1_iterations}"]
    else:
        kind = ["stage2.teacher.enabled=false", f"stage2.iterations={study.iterations}"]
    return [*head, *study.base, *arm.overrides, *kind, *extra]


def arm_config(study: Study, arm: str, seed: int, extra=()):
    """The trainer config of one (arm, seed)."""
    from torchrl_mmppo.training import make_config

    if arm not in study.arms:
        raise SystemExit(f"study {study.name}: unknown arm {arm!r}; known: {sorted(study.arms)}")
    a = study.arms[arm]
    return make_config(a.preset or study.preset, overrides=arm_overrides(study, a, seed, extra))


def trained_sections(cfg, two_stage: bool) -> dict:
    """What a run trains: the whole config, less stage 1's section for a one-stage arm (it never builds
    stage 1) and less the last stage's length (a longer budget continues the same run)."""
    from torchrl_mmppo.training.config import config_to_dict

    d = config_to_dict(cfg)
    if not two_stage:
        d.pop("stage1")
    d["stage2"].pop("iterations")
    return d


def legacy_learning_overrides(protocol: dict, arm: str, seed: int) -> tuple[str, list[str]]:
    """How ``learning.py`` (before this runner) built the config of its ``arm`` (``dagger_mmppo`` or
    ``ppo_scratch``) from the ``protocol`` stored in a run's ``progress.json``: (preset, overrides)."""
    p = protocol
    s1, s2 = p["stage1_iterations"], p["stage2_iterations"]
    over = [f"run.seed={seed}", "run.progress=false", "run.render=false", f"run.checkpoint_interval={p['eval_every']}",
            f"env.clips=[{','.join(p['clips'])}]", f"env.num_envs={p['num_envs']}",
            f"ppo.steps_per_env={p['steps_per_env']}", f"stage1.iterations={s1}", f"stage2.iterations={s2}",
            *p.get("overrides", ())]
    if arm == "ppo_scratch":
        over += ["stage2.teacher.enabled=false", f"stage2.iterations={s1 + s2}"]
    else:
        over += ["run.stages=[1,2]", "stage2.teacher.enabled=true", *p.get("dagger_overrides", ())]
    # every such record predates 2026-12-22, when the quickstart preset (the demo) became today's; the
    # recipe it ran then is the clips36 preset
    preset = p.get("preset", "quickstart")
    return ("clips36" if preset == "quickstart" else preset), over


def _legacy_eval(protocol: dict) -> dict:
    return {"every": protocol["eval_every"], "episodes": protocol["eval_episodes"],
            "final_episodes": protocol["final_eval_episodes"], "max_steps": protocol["eval_max_steps"]}


def read_record(out: Path, runs: Path, arm: str, seed: int) -> dict | None:
    """One (arm, seed)'s stored curve, wherever its format keeps it, else ``None``: this runner's and the
    recipe study's ``<out>/<arm>_seed<seed>/curve.json``; ``learning.py``'s run folder
    (``<runs>/<arm>_seed<seed>/result.json``, else its ``progress.json``); its ``<out>/learning.json``.

    The record has ``arm``, ``seed`` and ``points`` (evaluations with ``frames``, ``iteration``,
    ``stage``, the metrics), and what named its configuration (``overrides`` or ``protocol``).
    """
    def load(path):
        try:
            return json.loads(path.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return None  # absent or torn: not a record

    key = f"{arm}_seed{seed}"
    record = load(out / key / CURVE)
    if record is not None:
        record["points"] = [{"stage": 2, **p} for p in record["points"]]
        return record
    for name, curve in (("result.json", "eval_curve"), ("progress.json", "evals")):
        stored = load(runs / key / name)
        if stored is not None:
            return {"arm": arm, "seed": seed, "protocol": stored.get("protocol"), "points": stored[curve],
                    "wall_time_s": stored.get("wall_time_s", 0.0), "complete": name == "result.json"}
    learning = load(out / "learning.json")
    if learning is not None and key in learning.get("curves", {}):
        return {"arm": arm, "seed": seed, "protocol": learning["protocol"], "points": learning["curves"][key]["eval"]}
    return None


def same_run(record: dict, study: Study, arm: str, seed: int, extra=()) -> bool:
    """Whether a stored record is a run of this (arm, seed): the same trained config and evaluation."""
    from torchrl_mmppo.training import make_config

    a = study.arms[arm]
    if record.get("protocol") is not None:
        preset, over = legacy_learning_overrides(record["protocol"], "dagger_mmppo" if a.two_stage else "ppo_scratch",
                                                 record["seed"])
        ev = _legacy_eval(record["protocol"])
    elif "overrides" in record:  # a recipe-study record names no preset or evaluation: the arm's, to the end
        preset, over = record.get("preset", a.preset or study.preset), record["overrides"]
        ev = record.get("eval", study.eval)
    else:
        return False
    theirs = trained_sections(make_config(preset, overrides=list(over)), a.two_stage)
    return theirs == trained_sections(arm_config(study, arm, seed, extra), a.two_stage) and ev == study.eval


def _evaluate(ckpt, study: Study, episodes: int) -> dict:
    """Evaluate ``ckpt`` without touching the global RNGs: training goes on from the states the
    checkpoint recorded, so a run resumed from it continues exactly as the one that evaluated it."""
    from torchrl_mmppo.training import evaluate_checkpoint
    from torchrl_mmppo.training.checkpoint import rng_state, set_rng_state

    before = rng_state()
    try:
        return evaluate_checkpoint(ckpt, episodes=episodes, max_steps=study.eval["max_steps"], baseline=False)
    finally:
        set_rng_state(before)


def _train_stage(cfg, stage: int, directory: Path, study: Study, record: dict, save, *, init_from=None,
                 frame_offset: int = 0, carry: Path | None = None) -> int:
    """Train one stage in chunks of ``eval.every`` iterations, evaluating the checkpoint after each (also
    right after a resume, when a kill left the latest checkpoint unevaluated); return its frames.
    ``carry``: copy each evaluated checkpoint to ``carry/<stage folder>/`` (see :func:`carry_checkpoint`)."""
    from torchrl_mmppo.training import CheckpointManager, StageTrainer

    ckpts = CheckpointManager(directory / "checkpoints")
    trainer = StageTrainer(cfg, stage, directory, init_from=init_from, resume=ckpts.latest() is not None)
    _drop_points_after(record, stage, trainer.iteration, trainer.iteration >= cfg.stage(stage).iterations)
    done = {(p["stage"], p["iteration"]) for p in record["points"]}
    try:
        while True:
            if trainer.iteration > 0 and (stage, trainer.iteration) not in done:
                ev = _evaluate(ckpts.latest(), study, study.eval["episodes"])
                record["points"].append({"stage": stage, "iteration": trainer.iteration,
                                         "frames": frame_offset + trainer.frames,
                                         "train_wall_s": round(record["wall_time_s"], 1), **ev["overall"],
                                         "per_clip": ev["per_clip"]})
                done.add((stage, trainer.iteration))
                save()
                if carry is not None:
                    carry_checkpoint(ckpts.latest(), carry / directory.name)
            if trainer.iteration >= cfg.stage(stage).iterations:
                if carry is not None:  # also a stage finished before --carry was given: stage 2 resumes from it
                    carry_checkpoint(ckpts.latest(), carry / directory.name)
                return trainer.frames
            t0 = time.perf_counter()
            trainer.train(stop_after=study.eval["every"])
            record["wall_time_s"] += time.perf_counter() - t0
    finally:
        trainer.close()


def _drop_points_after(record: dict, stage: int, iteration: int, finished: bool) -> None:
    """Forget the points a lost run folder had reached beyond the checkpoint this stage restarts from
    (``iteration``; 0 when it starts anew), and every later stage's unless this one is ``finished``, so
    that a curve is never two runs spliced together: the retrained iterations are evaluated again."""
    kept = [p for p in record["points"] if p["stage"] < stage or (p["stage"] == stage and p["iteration"] <= iteration)
            or (p["stage"] > stage and finished)]
    if len(kept) < len(record["points"]):
        lost = len(record["points"]) - len(kept)
        print(f"{record['arm']} seed {record['seed']}: stage {stage} restarts at iteration {iteration}; "
              f"{lost} stored point(s) beyond it are dropped and will be evaluated again", flush=True)
        record["points"] = kept
        record["wall_time_s"] = kept[-1]["train_wall_s"] if kept else 0.0
        for key in ("final", "final_per_clip", "final_iteration", "complete"):
            record.pop(key, None)


def carry_checkpoint(ckpt: Path, target: Path) -> Path:
    """Copy ``ckpt`` atomically into ``target/checkpoints/`` as the only checkpoint there, so the
    results folder alone (committed, cloned on another machine) holds what resuming the run needs."""
    from torchrl_mmppo.training.atomic import atomic_write

    folder = target / "checkpoints"
    path = folder / ckpt.name
    if path.is_file():
        return path  # carried already (checkpoints are never rewritten under the same name)
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write(path, ckpt.read_bytes())
    for old in folder.glob("ckpt_*.pt"):
        if old.name != ckpt.name:
            old.unlink()
    return path


def restore_carried(carried: Path, folder: Path) -> list[str]:
    """Copy each stage's carried checkpoint (``carried/<stage>/checkpoints/``) into the run folder
    ``folder`` where that stage has no checkpoint; return the stages restored."""
    from torchrl_mmppo.training import CheckpointManager

    restored = []
    for stage in ("stage1", "stage2"):
        ckpt = CheckpointManager(carried / stage / "checkpoints").latest()
        if ckpt is not None and CheckpointManager(folder / stage / "checkpoints").latest() is None:
            (folder / stage / "checkpoints").mkdir(parents=True, exist_ok=True)
            shutil.copy2(ckpt, folder / stage / "checkpoints" / ckpt.name)
            restored.append(f"{stage} {ckpt.name}")
    return restored


def take_stage1(source_runs: Path, study: Study, arm: str, seed: int, cfg, runs: Path) -> list[dict]:
    """Copy a finished stage 1 of ``arm``'s run of ``seed`` under ``source_runs`` (another study's run
    folders) into ``runs``; return its stage-1 evaluation points.

    Refused unless it ran this arm's ``stage1_iterations`` under the same configuration (everything
    but stage 2's section): arms that differ in stage 2 alone then share one stage 1.
    """
    from torchrl_mmppo.training import CheckpointManager
    from torchrl_mmppo.training.config import config_from_dict, config_to_dict

    source = source_runs / f"{arm}_seed{seed}"
    ckpt = CheckpointManager(source / "stage1" / "checkpoints").latest()
    if ckpt is None:
        raise SystemExit(f"--stage1-from: {source / 'stage1'} has no checkpoint; run that study's stage 1 first")
    state = CheckpointManager.load(ckpt)
    s1 = study.arms[arm].stage1_iterations
    if state["iteration"] != s1:
        raise SystemExit(f"--stage1-from: {ckpt} is stage-1 iteration {state['iteration']}, this arm trains {s1}; "
                         "take a finished stage 1 of the same length")
    # through today's dataclasses: a field added since that run read as its default (the behaviour it had)
    ours = {k: v for k, v in config_to_dict(cfg).items() if k != "stage2"}
    theirs = {k: v for k, v in config_to_dict(config_from_dict(state["config"])).items() if k != "stage2"}
    if theirs != ours:
        diff = sorted(k for k in set(ours) | set(theirs) if ours.get(k) != theirs.get(k))
        raise SystemExit(f"--stage1-from: {source} trained stage 1 under another configuration (sections {diff} "
                         "differ); train it instead (drop --stage1-from)")
    stored = read_record(source_runs, source_runs, arm, seed) or {"points": []}
    target = runs / f"{arm}_seed{seed}" / "stage1"
    if target.exists():
        shutil.rmtree(target)
    shutil.copytree(source / "stage1", target)
    return [{"stage": 1, **p} for p in stored["points"] if p.get("stage", 1) == 1]


def _start_record(study: Study, arm: str, seed: int, extra, runs: Path, out: Path) -> dict:
    """The stored record of this (arm, seed) if it is this run's (this runner's, or an interrupted
    ``learning.py`` run's progress), else a fresh one."""
    a = study.arms[arm]
    fresh = {"arm": arm, "seed": seed, "study": study.name, "preset": a.preset or study.preset,
             "overrides": arm_overrides(study, a, seed, extra), "eval": study.eval, "two_stage": a.two_stage,
             "machine": machine_info(), "points": [], "wall_time_s": 0.0}
    stored = read_record(out, runs, arm, seed)
    if stored is None or not same_run(stored, study, arm, seed, extra):
        return fresh
    return {**fresh, "points": stored["points"], "wall_time_s": stored.get("wall_time_s", 0.0),
            **{k: stored[k] for k in ("final", "final_per_clip", "final_iteration", "machine", "complete")
               if k in stored}}


def run_arm(study: Study, arm: str, seed: int, *, extra=(), out: Path | None = None, runs: Path | None = None,
            stage1_from: Path | None = None, carry: bool = False) -> dict:
    """Train (or continue) one (arm, seed), evaluating after every chunk, then its final checkpoint;
    return its record (also ``<out>/<arm>_seed<seed>/curve.json``).

    ``carry``: also keep each stage's latest evaluated checkpoint in ``<out>/<arm>_seed<seed>/resume/``.
    Whenever that folder holds a checkpoint of a stage the run folder lacks (a fresh clone of the
    results), the run continues from it."""
    from torchrl_mmppo.training import CheckpointManager

    a = study.arms[arm]
    if a.reuse:
        raise SystemExit(f"study {study.name}: arm {arm} reuses {a.reuse}; train it there")
    out, runs = out or study.out, runs or study.runs
    cfg = arm_config(study, arm, seed, extra)
    record = _start_record(study, arm, seed, extra, runs, out)
    folder = runs / f"{arm}_seed{seed}"

    def save():
        write_json(out / f"{arm}_seed{seed}" / CURVE, record)

    if record.get("complete") and _budget_reached(record, study, a):
        return record  # finished: nothing to train or evaluate
    carried = out / f"{arm}_seed{seed}" / "resume"
    restored = restore_carried(carried, folder)
    if restored:
        print(f"{arm} seed {seed}: continuing from the carried checkpoints {restored} ({carried})", flush=True)
    carry_to = carried if carry else None
    frames1 = 0
    if a.two_stage:
        if stage1_from is not None and CheckpointManager(folder / "stage1" / "checkpoints").latest() is None:
            record["points"] = take_stage1(stage1_from, study, arm, seed, cfg, runs)
            save()
        frames1 = _train_stage(cfg, 1, folder / "stage1", study, record, save, carry=carry_to)
    _train_stage(cfg, 2, folder / "stage2", study, record, save, init_from=folder / "stage1" if a.two_stage else None,
                 frame_offset=frames1, carry=carry_to)
    last = [p for p in record["points"] if p["stage"] == 2][-1]
    if record.get("final_iteration") != last["iteration"]:
        if study.eval["final_episodes"] == study.eval["episodes"]:  # deterministic: the last point is the final one
            point_keys = ("stage", "iteration", "frames", "train_wall_s", "per_clip")
            record["final"] = {k: v for k, v in last.items() if k not in point_keys}
            record["final_per_clip"] = last.get("per_clip", {})
        else:
            ev = _evaluate(CheckpointManager(folder / "stage2" / "checkpoints").latest(), study,
                           study.eval["final_episodes"])
            record["final"], record["final_per_clip"] = ev["overall"], ev["per_clip"]
        record["final_iteration"] = last["iteration"]
    record["complete"] = True
    save()
    return record


def _budget_reached(record: dict, study: Study, arm: Arm) -> bool:
    stage2 = [p["iteration"] for p in record["points"] if p["stage"] == 2]
    return bool(stage2) and max(stage2) >= study.iterations - (arm.stage1_iterations or 0) \
        and record.get("final_iteration") == max(stage2)


def arm_records(study: Study, arm: str, seeds=None, out: Path | None = None, runs: Path | None = None) -> list[dict]:
    """The stored records of ``arm`` (one per seed that has one), where it lives (``reuse``: another
    study's), cut at this study's budget."""
    a = study.arms[arm]
    name, where = arm, study
    if a.reuse:
        other, name = a.reuse.split("/", 1)
        where, out, runs = load_study(other), None, None
    out, runs = out or where.out, runs or where.runs
    limit = {1: a.stage1_iterations or 0, 2: study.iterations - (a.stage1_iterations or 0)}
    records = []
    for seed in seeds or study.seeds:
        r = read_record(out, runs, name, seed)
        if r is not None and a.reuse and not same_run(r, study, arm, seed):
            raise SystemExit(f"study {study.name}: arm {arm} reuses {a.reuse}, whose seed-{seed} run in {out} trained "
                             "another configuration or evaluation; fix the arm's overrides or its reuse")
        if r is not None:
            points = [p for p in r["points"] if p["iteration"] <= limit[p.get("stage", 2)]]
            records.append({"arm": arm, "seed": seed, "points": points, "read_from": str(out)})
    return records


def _nearest(points: list[dict], target: float, x: str = "frames") -> dict | None:
    """The stage-2 point whose ``x`` is nearest ``target``, if within 10% of it."""
    stage2 = [p for p in points if p.get("stage", 2) == 2]
    best = min(stage2, key=lambda p: abs(p[x] - target), default=None)
    return best if best is not None and abs(best[x] - target) <= 0.1 * target else None


def _mega(frames: float) -> str:
    return f"{frames / 1e6:.1f}M"


def at_frames(records: list[dict], frames=TABLE_FRAMES, x: str = "frames", name=_mega) -> dict:
    """Per arm and target frame count: each metric's mean over the seeds that reached it, and each seed's.
    ``x="train_s"``, ``name``: the same at equal training time (see :func:`at_training_time`).

    >>> recs = [{"arm": "a", "seed": s, "points": [{"frames": 1.02e6, "iteration": 1, "success_rate": v,
    ...          "episode_s": 2.0, "mpjpe_local_mm": 50.0}]} for s, v in ((0, 1.0), (1, 0.5))]
    >>> at_frames(recs, (1e6,))["a"]["1.0M"]["success_rate"]
    {'mean': 0.75, 'per_seed': [1.0, 0.5], 'frames': [1020000.0, 1020000.0]}
    """
    table: dict = {}
    for r in sorted(records, key=lambda r: r["seed"]):
        for f in frames:
            p = _nearest(r["points"], f, x)
            if p is None:
                continue
            cell = table.setdefault(r["arm"], {}).setdefault(name(f), {})
            for key in METRICS:
                c = cell.setdefault(key, {"mean": None, "per_seed": [], "frames": []})
                c["per_seed"].append(p.get(key, math.nan))
                c["frames"].append(p["frames"])
                c["mean"] = statistics.fmean(c["per_seed"])
    return table


def _last_frames(record: dict) -> float:
    return max((p["frames"] for p in record["points"] if p.get("stage", 2) == 2), default=0.0)


def split_in_progress(records: list[dict], arm: str) -> tuple[list[dict], list[dict]]:
    """``arm``'s records as (those that reached its furthest frames, those still short of them): a seed
    still training would otherwise cut the mean curve, and its "final" success, at its own last point.

    >>> recs = [{"arm": "a", "seed": s, "points": [{"frames": f, "success_rate": 1.0} for f in fs]}
    ...         for s, fs in ((0, (1, 2, 3)), (1, (1,)))]
    >>> [[r["seed"] for r in part] for part in split_in_progress(recs, "a")]
    [[0], [1]]
    """
    mine = [r for r in records if r["arm"] == arm]
    furthest = max((_last_frames(r) for r in mine), default=0.0)
    return [r for r in mine if _last_frames(r) >= furthest], [r for r in mine if _last_frames(r) < furthest]


def _mean_curve(records: list[dict], arm: str, key: str = "success_rate", x: str = "frames") -> tuple[list, list]:
    """(``x``, mean over seeds) of ``arm``'s stage-2 ``key`` at the ``x`` every seed reached, over the
    seeds that reached the arm's furthest frames (:func:`split_in_progress`)."""
    per_seed = [{p[x]: p for p in r["points"] if p.get("stage", 2) == 2}
                for r in split_in_progress(records, arm)[0]]
    xs = sorted(set.intersection(*(set(s) for s in per_seed))) if per_seed else []
    return xs, [statistics.fmean(s[x].get(key, math.nan) for s in per_seed) for x in xs]


def reach(records: list[dict]) -> dict:
    """Per arm: its final mean success (last shared point) and, for every arm, the first frames at which
    its mean success reaches that arm's final one (issue 29's target: DAgger-MMPPO against scratch).

    >>> recs = [{"arm": a, "seed": 0, "points": [{"frames": f, "success_rate": v} for f, v in zip((1, 2, 3), c)]}
    ...         for a, c in (("scratch", (0.0, 0.5, 1.0)), ("dagger", (0.5, 1.0, 1.0)))]
    >>> reach(recs)["dagger"]["frames_to_reach"]
    {'scratch': 2, 'dagger': 2}
    """
    arms = list(dict.fromkeys(r["arm"] for r in records))
    curves = {arm: _mean_curve(records, arm) for arm in arms}
    final = {arm: ys[-1] for arm, (_, ys) in curves.items() if ys}
    seeds = {arm: [[r["seed"] for r in part] for part in split_in_progress(records, arm)] for arm in arms}
    return {arm: {"final_success": final.get(arm), "seeds": seeds[arm][0], "seeds_in_progress": seeds[arm][1],
                  "frames_to_reach": {other: next((x for x, y in zip(*curves[arm]) if y >= target - 1e-9), None)
                                      for other, target in final.items()}} for arm in arms}


def markdown_table(records: list[dict], frames=TABLE_FRAMES, x: str = "frames", name=_mega) -> str:
    """The arms at equal frames (or ``x``, see :func:`at_frames`) as a markdown table:
    ``mean (seed 0 / seed 1 / ...)`` per cell."""
    table = at_frames(records, frames, x, name)
    cols = [(name(f), key) for f in frames for key in METRICS]
    rows = ["| arm | " + " | ".join(f"{METRICS[k]} at {f}" for f, k in cols) + " |", "|---" * (1 + len(cols)) + "|"]
    fmt = {"success_rate": ".2f", "episode_s": ".2f", "mpjpe_local_mm": ".0f"}
    for arm in dict.fromkeys(r["arm"] for r in records):
        cells = []
        for f, key in cols:
            c = table.get(arm, {}).get(f, {}).get(key)
            cells.append("-" if c is None else f"{c['mean']:{fmt[key]}} ("
                         + " / ".join(format(v, fmt[key]) for v in c["per_seed"]) + ")")
        rows.append(f"| {arm} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def plot(records: list[dict], study: Study, path: Path, x: str = "frames") -> Path:
    """Success, seconds survived and root-relative MPJPE against frames (stage 2): one curve per arm,
    the mean over its seeds at the frames all of them reached, with a min-max band; a seed still short
    of the arm's furthest frames is drawn alone, dashed, and left out of the mean. ``x="train_s"``:
    against training time instead (:func:`at_training_time`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scale, xlabel = (1e6, "frames (M), stage 1 included") if x == "frames" else \
        (60.0, f"minutes of training at the trainer frames/s of {study.speed.name}")
    fig, axes = plt.subplots(1, len(METRICS), figsize=(5 * len(METRICS), 3.8))
    for i, arm in enumerate(dict.fromkeys(r["arm"] for r in records)):
        done, running = split_in_progress(records, arm)
        per_seed = [{p[x]: p for p in r["points"] if p.get("stage", 2) == 2} for r in done]
        label = f"{study.arms[arm].label or arm} ({len(done)} seed{'s' * (len(done) != 1)})"
        for ax, key in zip(axes, METRICS):
            xs, mean = _mean_curve(records, arm, key, x)
            vals = [[s[v].get(key, math.nan) for s in per_seed] for v in xs]
            ax.plot([v / scale for v in xs], mean, color=f"C{i}", label=label)
            ax.fill_between([v / scale for v in xs], [min(v) for v in vals], [max(v) for v in vals], color=f"C{i}",
                            alpha=0.15)
            for r in running:
                stage2 = [p for p in r["points"] if p.get("stage", 2) == 2]
                ax.plot([p[x] / scale for p in stage2], [p.get(key, math.nan) for p in stage2], color=f"C{i}",
                        ls="--", lw=0.8, label=f"seed {r['seed']}, training" if ax is axes[0] else None)
    for ax, key in zip(axes, METRICS):
        ax.set_title(f"{METRICS[key]} (eval)")
        ax.set_xlabel(xlabel, fontsize=8 if x != "frames" else None)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"study {study.name}: clips {', '.join(study.clips) or study.preset + ' preset'}", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def training_speed(study: Study, arms) -> dict[str, dict]:
    """Per arm: the trainer frames/s of each stage under its physics profile, read from ``study.speed``
    (``bench_train.py --profiles``: every profile timed in one run, on one machine)."""
    data = json.loads(study.speed.read_text())
    speed = {}
    for arm in arms:
        profile = arm_config(study, arm, study.seeds[0]).stage(2).env.physics_profile
        if profile not in data.get("frames_per_s", {}):
            raise SystemExit(f"study {study.name}: {study.speed} has no frames/s of physics profile {profile!r} (arm "
                             f"{arm}; it has {sorted(data.get('frames_per_s', {}))}); time it with "
                             f"`python benchmarks/bench_train.py --preset {study.preset} --profiles dm_control "
                             f"{profile} --json {study.speed}`")
        speed[arm] = {"profile": profile, **data["frames_per_s"][profile]}
    return speed


def training_seconds(points: list[dict], speed: dict) -> list[float]:
    """Each point's training time at ``speed``'s frames/s: its stage-1 frames at stage 1's rate (the
    last stage-1 point's frames end stage 1), the rest at stage 2's.

    >>> training_seconds([{"stage": 1, "frames": 100}, {"stage": 2, "frames": 300}], {"stage1": 50, "stage2": 100})
    [2.0, 4.0]
    """
    f1 = max((p["frames"] for p in points if p.get("stage", 2) == 1), default=0.0)
    return [min(p["frames"], f1) / speed["stage1"] + max(p["frames"] - f1, 0.0) / speed["stage2"] for p in points]


def at_training_time(records: list[dict], study: Study, speed: dict | None = None) -> tuple[list[dict], tuple[float, ...]]:
    """The records with each point's ``train_s`` (:func:`training_seconds` at its arm's profile), and the
    times to compare them at: those the first arm takes for 1.0M and 2.5M frames, and the shortest
    training time any arm's seeds have reached (a faster profile ends its budget sooner: beyond that
    time it has no point)."""
    speed = speed or training_speed(study, dict.fromkeys(r["arm"] for r in records))
    timed = [{**r, "points": [{**p, "train_s": t} for p, t in zip(r["points"], training_seconds(r["points"],
                                                                                               speed[r["arm"]]))]}
             for r in records]
    first = timed[0]["arm"]
    times = [training_seconds([{"frames": f}], speed[first])[0] for f in TABLE_FRAMES[:2]]
    ends = [max(p["train_s"] for p in r["points"]) for arm in speed for r in split_in_progress(timed, arm)[0]]
    return timed, tuple(times + [min(ends)])


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:.0f} min"


def report(study: Study, arms=None, seeds=None, out: Path | None = None, runs: Path | None = None) -> dict:
    """Tabulate and plot every arm from what is stored (``<out>/study.json``, ``<out>/study.png``; with
    ``study.speed`` also at equal training time, ``<out>/study_time.png``)."""
    out = out or study.out
    records = [r for arm in arms or study.arms for r in arm_records(study, arm, seeds, out, runs)]
    payload = {"study": study.name, "arms": {a: dataclasses.asdict(study.arms[a]) for a in arms or study.arms},
               "at_frames": at_frames(records), "table": markdown_table(records), "reach": reach(records),
               "curves": {f"{r['arm']}_seed{r['seed']}": [{k: v for k, v in p.items() if k != "per_clip"}
                                                          for p in r["points"]] for r in records}}
    if study.speed is not None and records:
        speed = training_speed(study, dict.fromkeys(r["arm"] for r in records))
        timed, times = at_training_time(records, study, speed)
        payload["at_training_time"] = {
            "speed_from": str(study.speed.relative_to(repo_root()) if study.speed.is_relative_to(repo_root())
                              else study.speed),
            "frames_per_s": speed,
            "times_s": [round(t, 1) for t in times],
            "table": at_frames(timed, times, "train_s", _minutes),
            "markdown": markdown_table(timed, times, "train_s", _minutes)}
        plot(timed, study, out / "study_time.png", x="train_s")
    write_json(out / "study.json", payload)
    if records:
        plot(records, study, out / "study.png")
    return payload


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("study", help="a name under benchmarks/studies/ or a .yaml path")
    parser.add_argument("--arms", nargs="+", default=None)
    parser.add_argument("--seeds", type=int, nargs="+", default=None)
    parser.add_argument("--iterations", type=int, default=None, help="the budget per run (stage 1 included)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="extra override of every arm")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--runs", type=Path, default=None)
    parser.add_argument("--stage1-from", type=Path, default=None, metavar="RUNS",
                        help="two-stage arms: copy each seed's finished stage 1 from these run folders")
    parser.add_argument("--carry", action="store_true",
                        help="keep each run's latest checkpoints in <out>/<arm>_seed<s>/resume/ (commit them to "
                             "resume the study from a clone of the results)")
    parser.add_argument("--report", action="store_true", help="train nothing: tabulate and plot what is stored")
    parser.add_argument("--list", action="store_true", help="print the arms and stop")
    args = parser.parse_args(argv)
    return run_study(load_study(args.study), arms=args.arms, seeds=args.seeds, iterations=args.iterations,
                     extra=args.set, out=args.out, runs=args.runs, stage1_from=args.stage1_from,
                     carry=args.carry, report_only=args.report, list_only=args.list)


def run_study(study: Study, *, arms=None, seeds=None, iterations=None, extra=(), out=None, runs=None,
              stage1_from=None, carry=False, report_only=False, list_only=False) -> dict:
    """Train every (arm, seed) not reused or finished, then report (see :func:`main`'s options)."""
    if iterations is not None:
        study = dataclasses.replace(study, iterations=iterations)
    unknown = set(arms or ()) - set(study.arms)
    if unknown:
        raise SystemExit(f"study {study.name}: unknown arms {sorted(unknown)}; known: {sorted(study.arms)}")
    if list_only:
        for name, a in study.arms.items():
            kind = f"two stages ({a.stage1_iterations} + {study.iterations - a.stage1_iterations})" if a.two_stage \
                else f"PPO from scratch ({study.iterations})"
            print(f"{name}: {kind}, preset {a.preset or study.preset}: "
                  + (f"reuses {a.reuse}" if a.reuse else " ".join(a.overrides) or "(base)"))
        return {}
    if not report_only:
        for seed in seeds or study.seeds:
            for arm in arms or study.arms:
                if not study.arms[arm].reuse:
                    r = run_arm(study, arm, seed, extra=extra, out=out, runs=runs, stage1_from=stage1_from,
                                carry=carry)
                    print(f"{arm} seed {seed}: final {r['final']}", flush=True)
    payload = report(study, arms, seeds, out, runs)
    print(payload["table"])
    if "at_training_time" in payload:
        print(f"\nat equal training time ({payload['at_training_time']['speed_from']}):")
        print(payload["at_training_time"]["markdown"])
    return payload


if __name__ == "__main__":
    main()
