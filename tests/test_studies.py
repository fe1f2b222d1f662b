"""benchmarks/study.py and benchmarks/studies/*.yaml: every protocol and arm that was a Python dict is its
YAML arm, stored results of every format are read, and a tiny study trains, resumes, tabulates and plots."""
import dataclasses
import json
import shutil
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks import study as runner  # noqa: E402
from torchrl_mmppo.training import make_config  # noqa: E402
from torchrl_mmppo.training.config import EnvConfig  # noqa: E402

# ---- the protocols and arms as learning.py and recipe_study.py defined them before the runner (frozen) ----
CLIPS = ("CMU_016_22", "CMU_016_31", "CMU_069_01", "CMU_069_20")
QUICKSTART = dict(clips=CLIPS, num_envs=64, steps_per_env=32, stage1_iterations=150, stage2_iterations=150,
                  eval_every=25, preset="clips36", overrides=(), dagger_overrides=())
WALK = dict(QUICKSTART, num_envs=256, stage1_iterations=100, stage2_iterations=575, preset="walk",
            overrides=("ppo.schedule=fixed", "ppo.lr=3e-4", "curriculum.enabled=true", "env.nthread=1",
                       "run.update_threads=1"))
GROUND = ("stage1.env.kwargs={fixed_base_lift: 0.0}",)
ASSIST = ("stage2.assist.enabled=true", "stage2.assist.decay_iterations=150")
LAMBDA0 = ("stage2.teacher.teacher_loss_coef_range=[0.0, 1.0]",)
PROTOCOLS = {
    "quickstart": QUICKSTART, "walk": WALK, "walk_ground": dict(WALK, dagger_overrides=GROUND),
    "walk_assist": dict(WALK, dagger_overrides=ASSIST), "walk_ground_assist": dict(WALK, dagger_overrides=GROUND + ASSIST),
    "walk_ground_assist_lambda0": dict(WALK, dagger_overrides=GROUND + ASSIST + LAMBDA0),
    "walk_ground_assist_lambda0_norm": dict(WALK, dagger_overrides=GROUND + ASSIST + LAMBDA0 + (
        "stage2.normalizer_handoff_weight=0.01",)),
    "walk_ground_assist_lambda0_mse": dict(WALK, dagger_overrides=GROUND + ASSIST + LAMBDA0 + (
        "stage2.teacher.teacher_coef_mode=mse",)),
    "walk_ground_assist_lambda0_fresh_critic": dict(WALK, dagger_overrides=GROUND + ASSIST + LAMBDA0 + (
        "stage2.critic_handoff=false",)),
}


def learning_config(p: dict, seed: int, scratch: bool):
    overrides = [f"run.seed={seed}", "run.progress=false", "run.render=false", f"run.checkpoint_interval={p['eval_every']}",
                 f"env.clips=[{','.join(p['clips'])}]", f"env.num_envs={p['num_envs']}",
                 f"ppo.steps_per_env={p['steps_per_env']}", f"stage1.iterations={p['stage1_iterations']}",
                 f"stage2.iterations={p['stage2_iterations']}", *p["overrides"]]
    if scratch:
        overrides += ["stage2.teacher.enabled=false", f"stage2.iterations={p['stage1_iterations'] + p['stage2_iterations']}"]
    else:
        overrides += ["run.stages=[1,2]", "stage2.teacher.enabled=true", *p["dagger_overrides"]]
    return make_config(p["preset"], overrides=overrides)


RECIPE_BASE = ("stage2.teacher.enabled=false", f"env.clips=[{','.join(CLIPS)}]", "run.progress=false", "run.render=false",
               "env.num_envs=256", "ppo.steps_per_env=32", "ppo.schedule=fixed", "ppo.lr=3e-4", "env.nthread=1",
               "run.update_threads=1")
RECIPE_ARMS = {"base256": (), "base64": ("env.num_envs=64",),
               "adaptive_kl": ("ppo.schedule=adaptive", "ppo.desired_kl=0.01", "ppo.min_lr=5e-5"),
               "gamma0.98": ("ppo.gamma=0.98",), "epochs2": ("ppo.num_epochs=2",)}
RECIPE_PRESET_ARMS = {
    "walk": (), "walk_no_curriculum": ("curriculum.enabled=false",),
    "walk_assist": ("stage2.assist.enabled=true", "stage2.assist.decay_iterations=300"),
    "walk_std0.15": ("network.actor_kwargs={init_std: 0.15}",), "walk_gamma0.98": ("ppo.gamma=0.98",),
    "walk_assist100": ("stage2.assist.enabled=true", "stage2.assist.decay_iterations=100"),
    "walk_termination": ("curriculum.termination_start=0.6", "curriculum.termination_iterations=100"),
    "walk_epochs10": ("ppo.num_epochs=10",), "walk_lr1e-3": ("ppo.lr=1e-3",), "walk_lambda0.98": ("ppo.lmbda=0.98",),
    "walk_minibatches8": ("ppo.num_minibatches=8",), "walk_no_value_clip": ("ppo.clip_value=false",),
    "walk_residual0.5": ("env.residual_scale=0.5",), "walk_reward_scale1": ("ppo.reward_scale=1.0",),
    "walk_entropy0.005": ("ppo.entropy_coeff=0.005",), "walk_alive0.2": ("env.reward_weights={alive: 0.2}",),
}
RECIPE_RUNTIME = ("run.progress=false", "run.render=false", "env.nthread=1", "run.update_threads=1")


def recipe_config(arm: str, seed: int, iterations: int, eval_every: int = 25):
    tail = [f"stage2.iterations={iterations}", f"run.seed={seed}", f"run.checkpoint_interval={eval_every}"]
    if arm in RECIPE_PRESET_ARMS:
        return make_config("walk", overrides=[*RECIPE_RUNTIME, *RECIPE_PRESET_ARMS[arm], *tail])
    return make_config("clips36", overrides=[*RECIPE_BASE, *RECIPE_ARMS[arm], *tail])


def trained(cfg, two_stage):
    """The whole config of a run (its length included); a one-stage run never builds stage 1."""
    from torchrl_mmppo.training.config import config_to_dict

    d = config_to_dict(cfg)
    if not two_stage:
        d.pop("stage1")
    return d


@pytest.mark.parametrize("protocol", sorted(PROTOCOLS))
def test_every_learning_protocol_is_its_yaml_study(protocol):
    study = runner.load_study(f"learning_{protocol}")
    assert set(study.arms) == {"dagger_mmppo", "ppo_scratch"} and study.seeds == ((0, 1, 2) if protocol == "quickstart"
                                                                                   else (0, 1))
    for seed in (0, 1):
        for arm, scratch in (("dagger_mmppo", False), ("ppo_scratch", True)):
            ours = trained(runner.arm_config(study, arm, seed), not scratch)
            assert ours == trained(learning_config(PROTOCOLS[protocol], seed, scratch), not scratch), (protocol, arm)
    eval_every, max_steps = (25, 300) if protocol == "quickstart" else (25, None)
    assert study.eval["every"] == eval_every and study.eval["max_steps"] == max_steps
    assert study.out == ROOT / ("benchmarks/results/learning" if protocol == "quickstart"
                                else f"benchmarks/results/learning_{protocol}")


@pytest.mark.parametrize("arm", [*RECIPE_ARMS, *RECIPE_PRESET_ARMS])
def test_every_recipe_arm_is_its_yaml_arm(arm):
    study = runner.load_study("recipe")
    for seed, iterations in ((0, 150), (1, 675)):
        study_n = dataclasses.replace(study, iterations=iterations)
        assert trained(runner.arm_config(study_n, arm, seed), False) == trained(recipe_config(arm, seed, iterations), False)
    assert set(study.arms) == {*RECIPE_ARMS, *RECIPE_PRESET_ARMS}


ACTION = ("env.action_mode=default_offset", "env.action_scale=0.5")
HAS_ACTION_MODE = "action_mode" in {f.name for f in dataclasses.fields(EnvConfig)}


def test_action_modes_is_the_two_by_two_of_the_runs_it_reuses():
    study = runner.load_study("action_modes")
    arms = study.arms
    assert list(arms) == ["walk", "walk_ground_assist_lambda0", "walk_default_offset",
                          "walk_default_offset_ground_assist_lambda0"]
    assert [a.two_stage for a in arms.values()] == [False, True, False, True]
    assert arms["walk_default_offset"].overrides == arms["walk"].overrides + ACTION
    assert arms["walk_default_offset_ground_assist_lambda0"].overrides == arms["walk_ground_assist_lambda0"].overrides + ACTION
    assert study.iterations * study.num_envs * study.steps_per_env == 5_529_600
    assert study.seeds == (0, 1) and study.eval["max_steps"] is None and study.clips == CLIPS
    assert {a.reuse for a in arms.values()} == {"recipe/walk", "learning_walk_ground_assist_lambda0/dagger_mmppo",
                                                "learning_walk_default_offset/ppo_scratch",
                                                "learning_walk_default_offset_ground_assist_lambda0/dagger_mmppo"}
    for seed in (0, 1):  # the reference_residual arms are the runs they reuse
        assert trained(runner.arm_config(study, "walk", seed), False) == trained(recipe_config("walk", seed, 675), False)
        assert trained(runner.arm_config(study, "walk_ground_assist_lambda0", seed), True) == trained(
            learning_config(PROTOCOLS["walk_ground_assist_lambda0"], seed, False), True)
    # and the default_offset arms are the arms of the studies they reuse (override lists; the configs below)
    for name, arm in (("walk_default_offset", "ppo_scratch"), ("walk_default_offset_ground_assist_lambda0", "dagger_mmppo")):
        other = runner.load_study(f"learning_{name}")
        assert sorted(runner.arm_overrides(study, arms[name], 0)) == sorted(runner.arm_overrides(other, other.arms[arm], 0))


@pytest.mark.parametrize("profile", ["fast", "fast_noself"])
def test_physics_profiles_arms_are_the_walk_run_with_only_the_profile_changed(profile):
    """Issue 30's per-frame check: each faster arm is the recipe study's walk run (which it reuses as the
    dm_control arm) with env.physics_profile changed in both stages and nothing else."""
    study = runner.load_study("physics_profiles")
    assert study.arms["walk"].reuse == "recipe/walk" and study.seeds == (0, 1) and study.clips == CLIPS
    assert study.speed == ROOT / "benchmarks/results/bench_train_profiles.json" and study.speed.is_file()
    assert study.iterations * study.num_envs * study.steps_per_env == 5_529_600
    for seed in (0, 1):
        ours = trained(runner.arm_config(study, f"walk_{profile}", seed), False)
        walk = trained(recipe_config("walk", seed, 675), False)
        assert ours["stage2"]["env"]["physics_profile"] == profile and walk["stage2"]["env"]["physics_profile"] == "dm_control"
        ours["stage2"]["env"]["physics_profile"] = "dm_control"
        assert ours == walk


@pytest.mark.skipif(not HAS_ACTION_MODE, reason="env.action_mode is not an EnvConfig key in this tree yet (issue 29 "
                                               "item 1 adds it); the override lists are compared above")
def test_default_offset_arms_are_the_walk_protocols_in_the_default_offset_mode():
    study = runner.load_study("action_modes")
    for name, proto, arm in (("walk_default_offset", WALK, "ppo_scratch"),
                             ("walk_default_offset_ground_assist_lambda0", PROTOCOLS["walk_ground_assist_lambda0"],
                              "dagger_mmppo")):
        scratch = arm == "ppo_scratch"
        legacy = trained(learning_config(dict(proto, overrides=proto["overrides"] + ACTION), 0, scratch), not scratch)
        assert trained(runner.arm_config(study, name, 0), not scratch) == legacy
        assert trained(runner.arm_config(runner.load_study(f"learning_{name}"), arm, 0), not scratch) == legacy


def test_the_report_reads_the_committed_curves_of_every_format(tmp_path):
    """action_modes' reference_residual arms come from the recipe study's curve.json and learning.py's
    learning.json, checked to be the arms' runs, cut at the budget, tabulated at equal frames and plotted."""
    study = runner.load_study("action_modes")
    walk, dagger = runner.arm_records(study, "walk"), runner.arm_records(study, "walk_ground_assist_lambda0")
    assert [r["seed"] for r in walk] == [r["seed"] for r in dagger] == [0, 1]
    recipe = json.loads((ROOT / "benchmarks/results/recipe/walk_seed0/curve.json").read_text())["points"]
    assert [p["frames"] for p in walk[0]["points"]] == [p["frames"] for p in recipe if p["iteration"] <= 675]
    learning = json.loads((ROOT / "benchmarks/results/learning_walk_ground_assist_lambda0/learning.json").read_text())
    assert [(p["frames"], p["success_rate"]) for p in dagger[1]["points"]] == [
        (p["frames"], p["success_rate"]) for p in learning["curves"]["dagger_mmppo_seed1"]["eval"]]
    table = runner.at_frames(walk + dagger)
    assert table["walk"]["5.5M"]["success_rate"] == {"mean": 0.75, "per_seed": [1.0, 0.5], "frames": [5529600] * 2}
    assert table["walk_ground_assist_lambda0"]["5.5M"]["success_rate"]["per_seed"] == [0.75, 0.75]
    assert table["walk"]["1.0M"]["success_rate"]["frames"] == [1024000] * 2  # the nearest evaluation
    payload = runner.report(study, arms=["walk", "walk_ground_assist_lambda0"], out=tmp_path)
    rows = payload["table"].splitlines()
    assert len(rows) == 4 and rows[2].startswith("| walk | ") and "| 0.75 (1.00 / 0.50) |" in rows[2]
    assert payload["reach"]["walk"]["final_success"] == 0.75
    assert (tmp_path / "study.png").stat().st_size > 0
    assert json.loads((tmp_path / "study.json").read_text())["at_frames"] == json.loads(json.dumps(payload["at_frames"]))
    # a reused run that is not the arm's (here: another learning rate) is refused, naming the arm
    other = dataclasses.replace(study, arms={"walk": runner.Arm("walk", ("ppo.lr=1e-3",), reuse="recipe/walk")})
    with pytest.raises(SystemExit, match="arm walk reuses recipe/walk"):
        runner.arm_records(other, "walk")


def test_an_interrupted_learning_py_run_is_recognised_as_its_yaml_arm(tmp_path):
    """learning.py's progress.json names its run by the protocol it stored: the runner resumes it as the
    YAML arm of that protocol (same trained config and evaluation), and not as another protocol's arm."""
    protocol = json.loads((ROOT / "benchmarks/results/learning_walk_ground_assist_lambda0/learning.json").read_text())[
        "protocol"]
    evals = [{"stage": 1, "iteration": 25, "frames": 204800, "train_wall_s": 100.0, "success_rate": 1.0}]
    for arm in ("dagger_mmppo", "ppo_scratch"):
        (tmp_path / f"{arm}_seed1").mkdir()
        (tmp_path / f"{arm}_seed1" / "progress.json").write_text(json.dumps({"protocol": protocol, "evals": evals,
                                                                            "wall_time_s": 100.0}))
    record = runner.read_record(tmp_path / "out", tmp_path, "dagger_mmppo", 1)
    assert record["points"] == evals and record["protocol"] == protocol and not record["complete"]
    lambda0 = runner.load_study("learning_walk_ground_assist_lambda0")
    assert runner.same_run(record, lambda0, "dagger_mmppo", 1)
    assert not runner.same_run(record, lambda0, "dagger_mmppo", 0)  # another seed
    assert not runner.same_run(record, runner.load_study("learning_walk_ground_assist"), "dagger_mmppo", 1)
    assert not runner.same_run(record, lambda0, "dagger_mmppo", 1, extra=["ppo.lr=1e-3"])
    # PPO from scratch is the same run in every walk protocol (they differ in the DAgger arm alone)
    scratch = runner.read_record(tmp_path / "out", tmp_path, "ppo_scratch", 1)
    assert runner.same_run(scratch, runner.load_study("learning_walk"), "ppo_scratch", 1)
    started = runner._start_record(lambda0, "dagger_mmppo", 1, (), tmp_path, tmp_path / "out")
    assert started["points"] == evals and started["wall_time_s"] == 100.0
    assert runner._start_record(lambda0, "dagger_mmppo", 0, (), tmp_path, tmp_path / "out")["points"] == []


TINY = """
preset: clips36
base: [ppo.num_epochs=1, ppo.num_minibatches=2]
clips: [CMU_016_22, CMU_016_31]
seeds: [0]
budget: {iterations: 2, num_envs: 8, steps_per_env: 16}
eval: {every: 1, episodes: 1, final_episodes: 1, max_steps: 20}
out: OUT
runs: RUNS
arms:
  scratch: {}
  dagger: {stage1_iterations: 1, label: DAgger-MMPPO}
"""


def test_a_tiny_study_trains_resumes_tabulates_and_plots(tmp_path, monkeypatch):
    import torchrl_mmppo.training as training

    path = tmp_path / "tiny.yaml"
    path.write_text(TINY.replace("OUT", str(tmp_path / "out")).replace("RUNS", str(tmp_path / "runs")))
    study = runner.load_study(path)
    first = runner.run_study(study)
    curve = {arm: tmp_path / "out" / f"{arm}_seed0" / "curve.json" for arm in study.arms}
    scratch, dagger = (json.loads(curve[a].read_text()) for a in ("scratch", "dagger"))
    assert [(p["stage"], p["iteration"], p["frames"]) for p in scratch["points"]] == [(2, 1, 128), (2, 2, 256)]
    assert [(p["stage"], p["iteration"], p["frames"]) for p in dagger["points"]] == [(1, 1, 128), (2, 1, 256)]
    assert scratch["complete"] and scratch["final"]["success_rate"] == scratch["points"][-1]["success_rate"]
    assert set(first["curves"]) == {"scratch_seed0", "dagger_seed0"}
    assert (tmp_path / "out" / "study.png").stat().st_size > 0
    rows = runner.markdown_table([{"arm": a, "seed": 0, "points": json.loads(curve[a].read_text())["points"]}
                                  for a in study.arms], frames=(256,)).splitlines()
    assert [r.split(" | ")[0] for r in rows[2:]] == ["| scratch", "| dagger"]

    def no_training(*args, **kwargs):
        raise AssertionError("a finished study trained again")

    stored = {a: c.read_text() for a, c in curve.items()}
    with monkeypatch.context() as m:
        m.setattr(training, "StageTrainer", no_training)
        second = runner.run_study(study)
    assert {a: c.read_text() for a, c in curve.items()} == stored
    assert second["at_frames"] == first["at_frames"] and second["table"] == first["table"]
    # killed after the scratch arm's last checkpoint was written, before it was evaluated: evaluated on resume
    cut = {**scratch, "points": scratch["points"][:1], "complete": False}
    curve["scratch"].write_text(json.dumps(cut))
    resumed = runner.run_arm(study, "scratch", 0)

    def points(r):  # the training time differs, the evaluations must not
        return [{k: v for k, v in p.items() if k != "train_wall_s"} for p in r["points"]]

    assert points(resumed) == points(scratch) and resumed["final"] == scratch["final"]
    # killed before that checkpoint too: training continues from the first one, its point kept
    sorted((tmp_path / "runs" / "scratch_seed0" / "stage2" / "checkpoints").glob("*.pt"))[-1].unlink()
    curve["scratch"].write_text(json.dumps(cut))
    again = runner.run_arm(study, "scratch", 0)
    assert [p["iteration"] for p in again["points"]] == [1, 2] and again["points"][0] == scratch["points"][0]
    assert _evaluations(again) == _evaluations(scratch)  # exactly: the evaluations leave the RNGs as they were
    assert again["final_iteration"] == 2


def _evaluations(record):  # the training time differs between runs, the evaluations must not
    return [{k: v for k, v in p.items() if k != "train_wall_s"} for p in record["points"]]


def test_a_lost_run_folder_retrains_and_reevaluates_instead_of_splicing_old_points(tmp_path):
    """The curve survived (committed) but the run folder did not (a new machine): training restarts from
    iteration 0, and the stored points it passes are evaluated again, never kept beside the new run's."""
    path = tmp_path / "tiny.yaml"
    path.write_text(TINY.replace("OUT", str(tmp_path / "out")).replace("RUNS", str(tmp_path / "runs")))
    study = runner.load_study(path)
    first = runner.run_arm(study, "dagger", 0)
    stale = {**first, "complete": False,
             "points": [{**p, "success_rate": -1.0} for p in first["points"]]}  # marks what was not redone
    (tmp_path / "out" / "dagger_seed0" / "curve.json").write_text(json.dumps(stale))
    shutil.rmtree(tmp_path / "runs")
    again = runner.run_arm(study, "dagger", 0)
    assert all(p["success_rate"] >= 0.0 for p in again["points"])
    assert _evaluations(again) == _evaluations(first) and again["final"] == first["final"]


def test_carried_checkpoints_resume_a_study_from_its_results_folder_alone(tmp_path, monkeypatch):
    """--carry keeps each stage's latest checkpoint beside the curve; a clone of the results (no run
    folder) of a run killed half-way continues it from there, as if it had never stopped."""
    def tiny(name):
        path = tmp_path / f"{name}.yaml"
        path.write_text(TINY.replace("OUT", str(tmp_path / name)).replace("RUNS", str(tmp_path / f"{name}_runs")))
        return runner.load_study(path)

    straight, study = tiny("straight"), tiny("out")
    evaluate = runner._evaluate
    for arm in study.arms:
        calls = []

        def killed_at_the_second_evaluation(*args, **kwargs):
            calls.append(1)
            if len(calls) == 2:
                raise RuntimeError("killed")
            return evaluate(*args, **kwargs)

        with monkeypatch.context() as m:
            m.setattr(runner, "_evaluate", killed_at_the_second_evaluation)
            with pytest.raises(RuntimeError, match="killed"):
                runner.run_arm(study, arm, 0, carry=True)
    carried = {arm: {s.name: [c.name for c in (s / "checkpoints").iterdir()]
                     for s in (tmp_path / "out" / f"{arm}_seed0" / "resume").iterdir()} for arm in study.arms}
    assert carried == {"scratch": {"stage2": ["ckpt_00000001.pt"]}, "dagger": {"stage1": ["ckpt_00000001.pt"]}}
    shutil.rmtree(tmp_path / "out_runs")  # the machine is gone; the results folder was committed
    for arm in study.arms:
        assert _evaluations(runner.run_arm(study, arm, 0, carry=True)) == _evaluations(runner.run_arm(straight, arm, 0))
    assert not (tmp_path / "out_runs" / "dagger_seed0" / "stage1" / "metrics.csv").exists()  # stage 1 not retrained
    assert [c.name for c in (tmp_path / "out" / "dagger_seed0" / "resume" / "stage2" / "checkpoints").iterdir()] \
        == ["ckpt_00000001.pt"]


def test_stage1_from_copies_a_same_config_stage1_and_refuses_another(tmp_path):
    """lambda0 changes only stage 2's teacher schedule, so it takes ground_assist's finished stage 1
    (checkpoints and stage-1 points); a stage 1 of another configuration or length is refused."""
    from torchrl_mmppo.training import CheckpointManager
    from torchrl_mmppo.training.config import config_to_dict

    lambda0, ga, walk = (runner.load_study(f"learning_walk{s}") for s in ("_ground_assist_lambda0", "_ground_assist", ""))
    cfg = runner.arm_config(lambda0, "dagger_mmppo", 0)

    def source(name, study, iteration):
        run = tmp_path / name / "dagger_mmppo_seed0"
        config = config_to_dict(runner.arm_config(study, "dagger_mmppo", 0))
        CheckpointManager(run / "stage1" / "checkpoints").save({"iteration": iteration, "config": config}, iteration)
        evals = [{"stage": 1, "iteration": 100, "frames": 819200, "train_wall_s": 900.0, "success_rate": 1.0},
                 {"stage": 2, "iteration": 25, "frames": 1024000, "train_wall_s": 1200.0, "success_rate": 0.0}]
        (run / "progress.json").write_text(json.dumps({"protocol": {}, "evals": evals, "wall_time_s": 1200.0}))
        return tmp_path / name

    points = runner.take_stage1(source("ga", ga, 100), lambda0, "dagger_mmppo", 0, cfg, tmp_path / "ours")
    assert [p["stage"] for p in points] == [1] and points[0]["train_wall_s"] == 900.0
    assert CheckpointManager(tmp_path / "ours" / "dagger_mmppo_seed0" / "stage1" / "checkpoints").latest().name == \
        "ckpt_00000100.pt"
    with pytest.raises(SystemExit, match=r"another configuration \(sections \['stage1'\]"):
        runner.take_stage1(source("walk", walk, 100), lambda0, "dagger_mmppo", 0, cfg, tmp_path / "x")
    with pytest.raises(SystemExit, match="stage-1 iteration 75, this arm trains 100"):
        runner.take_stage1(source("short", lambda0, 75), lambda0, "dagger_mmppo", 0, cfg, tmp_path / "y")
    with pytest.raises(SystemExit, match="has no checkpoint"):
        runner.take_stage1(tmp_path / "none", lambda0, "dagger_mmppo", 0, cfg, tmp_path / "z")


def test_bad_study_files_and_names_say_what_is_known(tmp_path):
    with pytest.raises(SystemExit, match="unknown study 'no_such'; known: .*action_modes"):
        runner.load_study("no_such")
    bad = tmp_path / "bad.yaml"
    bad.write_text("preset: walk\nbudget: {iterations: 10}\narms: {a: {overide: [ppo.lr=1e-3]}}\n")
    with pytest.raises(SystemExit, match=r"arm a: unknown keys \['overide'\]; known: .*'overrides'"):
        runner.load_study(bad)
    bad.write_text("preset: walk\nbudget: {iterations: 10}\narms: {a: {stage1_iterations: 10}}\n")
    with pytest.raises(SystemExit, match=r"stage1_iterations=10 must be in \(0, 10\)"):
        runner.load_study(bad)
    bad.write_text("preset: walk\nbudget: {iterations: 10}\narms: {a: {reuse: walk}}\n")
    with pytest.raises(SystemExit, match="reuse='walk', expected '<study>/<arm>'"):
        runner.load_study(bad)
    bad.write_text("budget: {iterations: 10}\narms: {a: {}}\n")
    with pytest.raises(SystemExit, match="a study needs a preset"):
        runner.load_study(bad)
    with pytest.raises(SystemExit, match="unknown arms \\['nope'\\]"):
        runner.run_study(runner.load_study("recipe"), arms=["nope"])
    with pytest.raises(SystemExit, match="reuses recipe/walk; train it there"):
        runner.run_arm(runner.load_study("action_modes"), "walk", 0)


def test_learning_py_and_recipe_study_py_are_the_runner_with_their_old_command_lines(capsys):
    from benchmarks import learning, recipe_study

    assert set(learning.PROTOCOLS) == {*PROTOCOLS, "walk_default_offset", "walk_default_offset_ground_assist_lambda0"}
    for protocol in learning.PROTOCOLS:
        assert learning.protocol_study(protocol) == runner.load_study(f"learning_{protocol}")
    assert learning.protocol_study("walk", quick=True) == runner.load_study("learning_quick")
    half = learning.protocol_study("walk", scale=0.5)
    assert half.arms["dagger_mmppo"].stage1_iterations == 50 and half.iterations == 50 + 288
    assert learning.protocol_study("walk", reuse_scratch=ROOT / "benchmarks/results/recipe").arms["ppo_scratch"].reuse \
        == "recipe/walk"
    with pytest.raises(SystemExit, match="only the recipe study's folder"):
        learning.protocol_study("walk", reuse_scratch=Path("elsewhere"))
    with pytest.raises(SystemExit):
        learning.main(["--protocol", "no_such"])
    recipe_study.main(["--list"])
    listed = capsys.readouterr().out
    assert "walk_lr1e-3: PPO from scratch (400), preset walk: ppo.lr=1e-3" in listed
    assert "base64: PPO from scratch (400), preset clips36: ppo.schedule=fixed ppo.lr=3e-4 env.num_envs=64" in listed


@pytest.mark.parametrize("module", ["study", "learning"])
def test_the_docstring_examples_run(module):
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(f"benchmarks.{module}"))
    assert result.attempted > 0 and result.failed == 0


@pytest.mark.parametrize("protocol", ["quickstart", "walk", "walk_ground_assist", "walk_ground_assist_lambda0",
                                      "walk_ground_assist_lambda0_norm", "walk_ground_assist_lambda0_mse",
                                      "walk_ground_assist_lambda0_fresh_critic"])
def test_every_committed_learning_json_is_read_as_its_yaml_study(protocol, tmp_path):
    study = runner.load_study(f"learning_{protocol}")
    stored = json.loads((study.out / "learning.json").read_text())
    (tmp_path / "learning.json").write_text(json.dumps(stored))  # alone: no curve.json or run folder beside it
    for key in stored["curves"]:
        arm, seed = key.rsplit("_seed", 1)
        record = runner.read_record(tmp_path, tmp_path, arm, int(seed))
        assert record["points"] == stored["curves"][key]["eval"]
        assert runner.same_run(record, study, arm, int(seed)), key


def test_a_seed_still_training_is_left_out_of_the_final_success_and_the_mean_curve(tmp_path):
    """Seed 1 has one point so far: the arm's final success and frames-to-reach are seed 0's, and the
    report says that seed 1 is in progress (it used to cut the mean curve at seed 1's first point)."""
    def record(arm, seed, successes):
        return {"arm": arm, "seed": seed, "points": [{"stage": 2, "iteration": i + 1, "frames": (i + 1) * 100,
                                                      "success_rate": v, "episode_s": 1.0, "mpjpe_local_mm": 50.0}
                                                     for i, v in enumerate(successes)]}

    records = [record("scratch", 0, (0.0, 0.5, 1.0)), record("scratch", 1, (0.0,)),
               record("dagger", 0, (0.5, 1.0, 1.0)), record("dagger", 1, (0.0, 0.5, 0.5))]
    got = runner.reach(records)
    assert got["scratch"]["final_success"] == 1.0 and got["scratch"]["seeds"] == [0]
    assert got["scratch"]["seeds_in_progress"] == [1]
    assert got["dagger"]["final_success"] == 0.75 and got["dagger"]["seeds"] == [0, 1]
    assert got["dagger"]["frames_to_reach"] == {"scratch": None, "dagger": 200}
    assert got["scratch"]["frames_to_reach"] == {"scratch": 300, "dagger": 300}
    study = runner.Study(name="t", preset="walk", arms={a: runner.Arm(a) for a in ("scratch", "dagger")},
                         iterations=3, out=tmp_path, runs=tmp_path)
    assert runner.plot(records, study, tmp_path / "study.png").stat().st_size > 0


def test_equal_training_time_converts_each_arms_frames_at_its_profiles_measured_rate(tmp_path):
    """Issue 30: the fast arm trains 1.5x the frames/s (one bench_train run), both learn the same per
    frame; at equal training time the fast arm is ahead by exactly that factor, and the comparison ends at
    the time the fast arm ends its budget (3,667 s, where the dm_control arm has 3.67M frames)."""
    speed = tmp_path / "speed.json"
    speed.write_text(json.dumps({"frames_per_s": {"dm_control": {"stage1": 800.0, "stage2": 1000.0},
                                                  "fast_noself": {"stage1": 900.0, "stage2": 1500.0}}}))
    study = runner.Study(name="t", preset="walk", iterations=3, out=tmp_path, runs=tmp_path, speed=speed,
                         arms={"walk": runner.Arm("walk"),
                               "fast": runner.Arm("fast", overrides=("env.physics_profile=fast_noself",))})
    frames = [0.25e6 * k for k in range(1, 23)]  # to 5.5M
    records = [{"arm": arm, "seed": s, "points": [{"stage": 2, "iteration": i, "frames": f, "success_rate": f / 5.5e6,
                                                   "episode_s": 1.0, "mpjpe_local_mm": 50.0}
                                                  for i, f in enumerate(frames)]} for arm in ("walk", "fast") for s in (0, 1)]
    timed, times = runner.at_training_time(records, study)
    assert [round(t) for t in times] == [1000, 2500, 3667]
    table = runner.at_frames(timed, times, "train_s", runner._minutes)
    assert list(table["walk"]) == ["17 min", "42 min", "61 min"]
    for cell, walk_frames, fast_frames in (("17 min", 1.0e6, 1.5e6), ("42 min", 2.5e6, 3.75e6), ("61 min", 3.75e6, 5.5e6)):
        assert table["walk"][cell]["success_rate"]["frames"] == [walk_frames] * 2
        assert table["fast"][cell]["success_rate"]["frames"] == [fast_frames] * 2
        assert table["fast"][cell]["success_rate"]["mean"] == pytest.approx(fast_frames / 5.5e6)
    # at equal frames the two are level
    assert runner.at_frames(records)["fast"]["2.5M"]["success_rate"] == runner.at_frames(records)["walk"]["2.5M"]["success_rate"]
    assert "| fast | 0.27 (0.27 / 0.27)" in runner.markdown_table(timed, times, "train_s", runner._minutes)
    assert runner.plot(timed, study, tmp_path / "study_time.png", x="train_s").stat().st_size > 0
    # a stage-1 prefix is charged at stage 1's rate
    assert runner.training_seconds([{"stage": 1, "frames": 8e5}, {"stage": 2, "frames": 1.8e6}],
                                   {"stage1": 800.0, "stage2": 1000.0}) == [1000.0, 2000.0]
    speed.write_text(json.dumps({"frames_per_s": {"dm_control": {"stage1": 800.0, "stage2": 1000.0}}}))
    with pytest.raises(SystemExit, match="no frames/s of physics profile 'fast_noself'.*bench_train.py"):
        runner.at_training_time(records, study)
