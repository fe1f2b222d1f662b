"""Smoke test of benchmarks/bench_update.py: the script runs at a tiny size and writes the documented JSON.

No timing is asserted (benchmarks are never timed tests); only that every variant ran, produced a
positive finite cost, and that the JSON carries the keys benchmarks/README.md documents.
"""
import importlib.util
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "benchmarks" / "bench_update.py"
HAS_RSL_RL = importlib.util.find_spec("rsl_rl") is not None


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "bench_update.json"
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--quick", "--breakdown", "--json", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "s / 1k frames" in proc.stdout
    return json.loads(out.read_text())


def test_json_has_documented_sections(result):
    assert {"seconds_per_1k_frames", "ratios", "targets", "update_seconds", "unavailable",
            "breakdown_mmppo_full", "machine", "config"} <= set(result)
    assert {"cpu", "cpu_count", "torch_threads", "load_average_1_5_15", "torch", "torchrl"} <= set(result["machine"])
    assert result["config"]["frames"] == result["config"]["num_envs"] * result["config"]["num_steps"]
    assert result["config"]["threads_used"] == result["machine"]["torch_threads"]


def test_every_variant_ran(result):
    expected = {"clip_ppo", "clip_ppo_mm_nets", "mmppo_no_imitation", "mmppo_full", "mmppo_full_transformer",
                "mmppo_full_bf16", "mmppo_full_no_input_cache", "mmppo_full_lazy_storage"}
    if HAS_RSL_RL:
        expected |= {"rsl_rl", "rsl_rl_bf16"}
    if HAS_RSL_RL:
        assert result["unavailable"] == {}
    else:  # only the rsl_rl baselines may be missing (the `bench` extra is not installed)
        assert "rsl_rl" in result["unavailable"]
        assert all(name.startswith("rsl_rl") for name in result["unavailable"]), result["unavailable"]
    assert expected <= set(result["seconds_per_1k_frames"])
    for name in expected:
        value = result["seconds_per_1k_frames"][name]
        assert math.isfinite(value) and value > 0, (name, value)
        stats = result["update_seconds"][name]
        assert stats["repeats"] == len(stats["times_s"]) >= 1


def test_ratios_are_consistent(result):
    seconds = result["seconds_per_1k_frames"]
    ratios = result["ratios"]
    assert ratios["mmppo_full_vs_clip_ppo"] == pytest.approx(seconds["mmppo_full"] / seconds["clip_ppo"])
    fastest = result["ratios_fastest_rounds"]
    assert set(fastest) == set(ratios) - {k for k in ratios if k.startswith("reference_paper_vs_")}
    minimum = {name: stats["min_s"] for name, stats in result["update_seconds"].items()}
    assert fastest["mmppo_full_vs_clip_ppo"] == pytest.approx(minimum["mmppo_full"] / minimum["clip_ppo"])
    for ablation in ("no_input_cache", "lazy_storage"):
        assert ratios[f"mmppo_full_vs_{ablation}"] == pytest.approx(seconds["mmppo_full"] / seconds[f"mmppo_full_{ablation}"])
    if HAS_RSL_RL:
        assert ratios["mmppo_full_vs_rsl_rl"] == pytest.approx(seconds["mmppo_full"] / seconds["rsl_rl"])
        assert set(result["targets"]) == {"mmppo_full_vs_rsl_rl", "mmppo_full_vs_clip_ppo",
                                          "mmppo_no_imitation_vs_clip_ppo", "mmppo_full_bf16_vs_rsl_rl_bf16"}
        assert result["targets"]["mmppo_full_vs_rsl_rl"]["max"] == 1.35
        assert result["targets"]["mmppo_full_bf16_vs_rsl_rl_bf16"]["max"] == 1.5


def test_breakdown_pieces(result):
    profile = result["breakdown_mmppo_full"]
    timed = {"gather_mini_batch", "mmppo_loss_step", "full_step", "dagger_network_forward"}
    ms = profile["ms_per_mini_batch"]
    assert set(ms) == timed | {"dagger_share"}
    assert all(ms[k] > 0 for k in timed)
    assert ms["dagger_share"] == pytest.approx(ms["full_step"] - ms["mmppo_loss_step"])
    assert profile["input_cache_ms_per_update"] > 0
    shares = profile["share_of_update"]
    top = ("gather_mini_batch", "full_step", "gae", "input_cache")
    assert sum(shares[k] for k in top) == pytest.approx(1.0)


def test_bench_train_quick_splits_the_wall_time(tmp_path):
    """bench_train.py --quick: both stages ran, the four phases add up to the timed wall time and
    the learner fraction is update + learner_other, all from the trainer's own perf/ metrics."""
    out = tmp_path / "bench_train.json"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_train.py"), "--quick", "--json", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    data = json.loads(out.read_text())
    assert set(data["stages"]) == {"stage1", "stage2"}
    for stage in data["stages"].values():
        seconds, fractions = stage["seconds"], stage["fractions"]
        assert set(seconds) == {"collect", "update", "learner_other", "other"}
        assert seconds["collect"] > 0 and seconds["update"] > 0 and seconds["learner_other"] >= 0
        assert sum(fractions.values()) == pytest.approx(1.0)
        assert stage["learner_fraction"] == pytest.approx(fractions["update"] + fractions["learner_other"])
    assert data["target"]["learner_fraction_max"] == 0.3
    assert data["config"]["update_threads"] >= 1


def test_learning_resume_reuses_only_finished_runs_of_the_same_protocol(tmp_path):
    import dataclasses

    sys.path.insert(0, str(ROOT))
    from benchmarks import learning

    proto = learning.QUICK
    folder = tmp_path / "dagger_mmppo_seed0"
    folder.mkdir()
    result = {"arm": "dagger_mmppo", "seed": 0, "wall_time_s": 1.0, "final": {"success_rate": 0.5}}
    learning.write_json(folder / learning.RESULT_FILE, {"protocol": learning._protocol_dict(proto), **result})
    assert learning.finished_result("dagger_mmppo", 0, proto, tmp_path) == result
    assert learning.finished_result("dagger_mmppo", 1, proto, tmp_path) is None  # never ran
    other = dataclasses.replace(proto, stage2_iterations=proto.stage2_iterations + 1)
    assert learning.finished_result("dagger_mmppo", 0, other, tmp_path) is None  # another protocol
    one_seed = dataclasses.replace(proto, seeds=(0,))  # the invocation's seed list is not the run's protocol
    assert learning.finished_result("dagger_mmppo", 0, one_seed, tmp_path) == result
    (folder / learning.RESULT_FILE).write_text('{"protocol": ')  # torn write
    assert learning.finished_result("dagger_mmppo", 0, proto, tmp_path) is None


def test_learning_quick_writes_curves_and_metrics_and_resumes(tmp_path):
    """learning.py --quick (one seed): both arms train, the JSON carries the protocol, the final
    metrics of both arms and their curves, the PNG is written; a --resume rerun trains nothing."""
    cmd = [sys.executable, str(ROOT / "benchmarks" / "learning.py"), "--quick", "--seeds", "0",
           "--out", str(tmp_path / "out"), "--runs", str(tmp_path / "runs")]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    data = json.loads((tmp_path / "out" / "learning.json").read_text())
    assert set(data["final_metrics"]) == {"dagger_mmppo", "ppo_scratch"}
    for arm in data["final_metrics"].values():
        assert set(arm["over_seeds"]) == {"success_rate", "episode_steps", "joint_error_rad", "mpjpe_mm",
                                          "mpjpe_local_mm"}
        assert arm["over_seeds"]["episode_steps"]["n"] == 1
    dagger = data["curves"]["dagger_mmppo_seed0"]["train"]
    scratch = data["curves"]["ppo_scratch_seed0"]["train"]
    assert {p["stage"] for p in dagger} == {1, 2} and {p["stage"] for p in scratch} == {2}
    assert dagger[-1]["frames"] == scratch[-1]["frames"] == data["protocol"]["frames_per_run"]
    assert (tmp_path / "out" / "learning.png").stat().st_size > 0
    resumed = subprocess.run(cmd + ["--resume"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-4000:]
    assert resumed.stdout.count("(reused)") == 2
    again = json.loads((tmp_path / "out" / "learning.json").read_text())
    assert again["final_metrics"] == data["final_metrics"]


    # interrupted after stage 1 (stage 2 and the result gone, the stage-1 point saved): --resume continues
    # there, keeps stage 1's training and point, and ends where the uninterrupted run ended
    folder = tmp_path / "runs" / "dagger_mmppo_seed0"
    stage1_rows = (folder / "stage1" / "metrics.csv").read_text()
    shutil.rmtree(folder / "stage2")
    (folder / "result.json").unlink()
    progress = json.loads((folder / "progress.json").read_text())
    progress["evals"] = [e for e in progress["evals"] if e["stage"] == 1]
    (folder / "progress.json").write_text(json.dumps(progress))
    continued = subprocess.run(cmd + ["--resume", "--arms", "dagger_mmppo"], cwd=ROOT, capture_output=True,
                               text=True, timeout=600)
    assert continued.returncode == 0, continued.stderr[-4000:]
    assert "(reused)" not in continued.stdout
    assert (folder / "stage1" / "metrics.csv").read_text() == stage1_rows  # stage 1 not trained again
    last = json.loads((tmp_path / "out" / "learning.json").read_text())
    def points(d):  # the training time differs, the evaluations must not
        return [{k: v for k, v in e.items() if k != "train_wall_s"} for e in d["curves"]["dagger_mmppo_seed0"]["eval"]]

    assert points(last) == points(data)
    for key in ("per_seed", "over_seeds"):
        assert last["final_metrics"]["dagger_mmppo"][key] == data["final_metrics"]["dagger_mmppo"][key]


def test_learning_resumes_a_dagger_run_killed_in_stage_2_before_its_evaluation(tmp_path):
    """Before: --resume of a DAgger-MMPPO run killed during stage 2 raised "stage 2 trains with the DAgger
    teacher ... pass --init-from" (the stage-1 actor was not handed to a resumed stage-2 trainer). Here the
    kill lands after stage 2's first checkpoint was written and before it was evaluated: the resumed run
    evaluates that checkpoint and ends with the uninterrupted run's evaluations and final metrics."""
    import dataclasses

    sys.path.insert(0, str(ROOT))
    from benchmarks import learning

    proto = dataclasses.replace(learning.QUICK, seeds=(0,), stage2_iterations=4)
    whole = learning.run_arm("dagger_mmppo", 0, proto, tmp_path)
    assert [(e["stage"], e["iteration"]) for e in whole["eval_curve"]] == [(1, 2), (2, 2), (2, 4)]
    folder = tmp_path / "dagger_mmppo_seed0"
    (folder / learning.RESULT_FILE).unlink()
    ckpts = sorted((folder / "stage2" / "checkpoints").glob("*.pt"))
    assert len(ckpts) == 2
    ckpts[-1].unlink()  # stage 2 stopped at iteration 2 ...
    progress = json.loads((folder / learning.PROGRESS_FILE).read_text())
    progress["evals"] = progress["evals"][:1]  # ... before that checkpoint's evaluation was saved
    (folder / learning.PROGRESS_FILE).write_text(json.dumps(progress))
    resumed = learning.run_arm("dagger_mmppo", 0, proto, tmp_path, resume=True)

    def points(result):
        return [{k: v for k, v in e.items() if k != "train_wall_s"} for e in result["eval_curve"]]

    assert points(resumed) == points(whole)
    assert resumed["final"] == whole["final"]


def test_learning_walk_scratch_arm_is_the_walk_preset_and_the_recipe_study_walk_arm():
    """The walk protocol's ppo_scratch run trains exactly ``--preset walk`` (675 iterations); its DAgger arm
    runs the same PPO settings in both stages, so only the teacher and the stage-1 frames differ."""
    sys.path.insert(0, str(ROOT))
    from benchmarks import learning, recipe_study
    from torchrl_mmppo.training import make_config
    from torchrl_mmppo.training.config import config_to_dict

    proto = learning.WALK
    scratch = config_to_dict(learning._config(proto, 0, scratch=True, eval_every=proto.eval_every))
    preset = config_to_dict(make_config("walk", overrides=["env.nthread=1", "run.update_threads=1"]))
    assert scratch["stage2"] == preset["stage2"] and scratch["stage2"]["iterations"] == 675
    study = config_to_dict(recipe_study.arm_config("walk", 0, 675, 25)[0])
    assert scratch["stage2"] == study["stage2"]
    dagger = config_to_dict(learning._config(proto, 0, scratch=False, eval_every=proto.eval_every))
    assert dagger["stage2"]["teacher"]["enabled"] and dagger["stage2"]["iterations"] == 575
    assert dagger["stage1"]["iterations"] == 100
    for key in ("ppo", "curriculum"):
        assert dagger["stage1"][key] == dagger["stage2"][key] == scratch["stage2"][key]
    assert dagger["stage1"]["env"]["clips"] == dagger["stage2"]["env"]["clips"] == list(learning.CLIPS)


def test_learning_walk_ground_assist_changes_only_the_dagger_arm(tmp_path):
    """walk_ground_assist: DAgger-MMPPO's stage 1 at the reference height and its stage 2 on the assisted
    base; its scratch arm is still the walk preset, so the study's walk arm stands for it; runs stored
    before the protocol had ``dagger_overrides`` still belong to the walk protocol."""
    sys.path.insert(0, str(ROOT))
    from benchmarks import learning
    from torchrl_mmppo.training.config import config_to_dict

    proto, walk = learning.WALK_GROUND_ASSIST, learning.WALK
    assert learning.PROTOCOLS["walk_ground_assist"] is proto
    ours = config_to_dict(learning._config(proto, 0, scratch=False, eval_every=25))
    base = config_to_dict(learning._config(walk, 0, scratch=False, eval_every=25))
    assert ours["stage1"]["env"]["kwargs"] == {"fixed_base_lift": 0.0} and base["stage1"]["env"]["kwargs"] == {}
    assert ours["stage2"]["assist"]["enabled"] and ours["stage2"]["assist"]["decay_iterations"] == 150
    assert not base["stage2"]["assist"]["enabled"] and not ours["stage1"]["assist"]["enabled"]
    ours["stage1"]["env"]["kwargs"], ours["stage2"]["assist"] = base["stage1"]["env"]["kwargs"], base["stage2"]["assist"]
    assert ours == base  # nothing else differs
    assert config_to_dict(learning._config(proto, 0, scratch=True, eval_every=25)) == config_to_dict(
        learning._config(walk, 0, scratch=True, eval_every=25))
    old = {k: v for k, v in learning._protocol_dict(walk).items() if k != "dagger_overrides"}
    assert learning._same_protocol(old, walk) and not learning._same_protocol(old, proto)
    assert learning._parse(["--protocol", "walk_ground_assist"]).out == Path(
        "benchmarks/results/learning_walk_ground_assist")
    one_lever = {name: config_to_dict(learning._config(learning.PROTOCOLS[name], 0, scratch=False, eval_every=25))
                 for name in ("walk_ground", "walk_assist")}
    assert one_lever["walk_ground"]["stage1"] == config_to_dict(
        learning._config(proto, 0, scratch=False, eval_every=25))["stage1"]
    assert not one_lever["walk_ground"]["stage2"]["assist"]["enabled"]
    assert one_lever["walk_assist"]["stage1"]["env"]["kwargs"] == {}
    assert one_lever["walk_assist"]["stage2"]["assist"]["enabled"]
    # the stage-2 variants of walk_ground_assist_lambda0: one setting each, stage 1 shared
    lambda0 = config_to_dict(learning._config(learning.PROTOCOLS["walk_ground_assist_lambda0"], 0, scratch=False,
                                              eval_every=25))
    for name, section, key, value in (("walk_ground_assist_lambda0_norm", None, "normalizer_handoff_weight", 0.01),
                                      ("walk_ground_assist_lambda0_mse", "teacher", "teacher_coef_mode", "mse"),
                                      ("walk_ground_assist_lambda0_fresh_critic", None, "critic_handoff", False)):
        variant = config_to_dict(learning._config(learning.PROTOCOLS[name], 0, scratch=False, eval_every=25))
        where = variant["stage2"] if section is None else variant["stage2"][section]
        assert where[key] == value
        where[key] = (lambda0["stage2"] if section is None else lambda0["stage2"][section])[key]
        assert variant == lambda0, name


def test_learning_stage1_from_copies_a_same_config_stage1_and_refuses_another(tmp_path):
    """--stage1-from: walk_ground_assist_lambda0 changes only stage 2's teacher schedule, so it takes
    walk_ground_assist's finished stage 1 (checkpoints, stage-1 evaluation points, their training time);
    a stage 1 of another configuration (walk: root 0.3 m up) or an unfinished one is refused."""
    sys.path.insert(0, str(ROOT))
    from benchmarks import learning
    from torchrl_mmppo.training import CheckpointManager
    from torchrl_mmppo.training.config import config_to_dict

    proto = learning.PROTOCOLS["walk_ground_assist_lambda0"]
    cfg = learning._config(proto, 0, scratch=False, eval_every=25)
    assert cfg.stage2.teacher.teacher_loss_coef_range == (0.0, 1.0)
    ga_cfg = config_to_dict(learning._config(learning.WALK_GROUND_ASSIST, 0, scratch=False, eval_every=25))
    ga_cfg["stage2"]["teacher"]["teacher_loss_coef_range"] = [0.0, 1.0]
    assert ga_cfg == config_to_dict(cfg)  # nothing else differs from walk_ground_assist

    def source(name, config, iteration):
        run = tmp_path / name / "dagger_mmppo_seed0"
        CheckpointManager(run / "stage1" / "checkpoints").save({"iteration": iteration, "config": config}, iteration)
        evals = [{"stage": 1, "iteration": 100, "frames": 819200, "train_wall_s": 900.0, "success_rate": 1.0},
                 {"stage": 2, "iteration": 25, "frames": 1024000, "train_wall_s": 1200.0, "success_rate": 0.0}]
        (run / "progress.json").write_text(json.dumps({"protocol": {}, "evals": evals, "wall_time_s": 1200.0}))
        return tmp_path / name

    ga = source("ga", config_to_dict(learning._config(learning.WALK_GROUND_ASSIST, 0, scratch=False, eval_every=25)), 100)
    out = tmp_path / "ours" / "dagger_mmppo_seed0"
    progress = learning.take_stage1(ga, 0, cfg, proto, out)
    assert progress["evals"] == [e for e in json.loads((ga / "dagger_mmppo_seed0" / "progress.json").read_text())["evals"]
                                 if e["stage"] == 1]
    assert progress["wall_time_s"] == 900.0 and progress["stage1_from"] == str(ga / "dagger_mmppo_seed0")
    assert CheckpointManager(out / "stage1" / "checkpoints").latest().name == "ckpt_00000100.pt"
    # a run saved before a field existed (here the stage sections' normalizer_handoff_weight) lacks its key:
    # it reads as the default, the behaviour that run had, and the stage 1 is still taken
    older = config_to_dict(learning._config(learning.WALK_GROUND_ASSIST, 0, scratch=False, eval_every=25))
    for stage in ("stage1", "stage2"):
        del older[stage]["normalizer_handoff_weight"]
    learning.take_stage1(source("older", older, 100), 0, cfg, proto, tmp_path / "o")
    changed = config_to_dict(learning._config(learning.WALK_GROUND_ASSIST, 0, scratch=False, eval_every=25))
    changed["stage1"]["normalizer_handoff_weight"] = 0.5
    with pytest.raises(SystemExit, match=r"another configuration \(sections \['stage1'\]"):
        learning.take_stage1(source("changed", changed, 100), 0, cfg, proto, tmp_path / "c")
    walk = source("walk", config_to_dict(learning._config(learning.WALK, 0, scratch=False, eval_every=25)), 100)
    with pytest.raises(SystemExit, match=r"another configuration \(sections \['stage1'\]"):
        learning.take_stage1(walk, 0, cfg, proto, tmp_path / "x")
    short = source("short", config_to_dict(cfg), 75)
    with pytest.raises(SystemExit, match="stage-1 iteration 75, this protocol trains 100"):
        learning.take_stage1(short, 0, cfg, proto, tmp_path / "y")
    with pytest.raises(SystemExit, match="has no checkpoint"):
        learning.take_stage1(tmp_path / "none", 0, cfg, proto, tmp_path / "z")
    assert learning._parse(["--stage1-from", "r"]).stage1_from == Path("r")


def test_learning_reuse_scratch_reads_the_study_curve_and_refuses_another_protocol(tmp_path):
    sys.path.insert(0, str(ROOT))
    import dataclasses

    from benchmarks import learning, recipe_study

    proto = dataclasses.replace(learning.WALK, stage1_iterations=1, stage2_iterations=1, eval_every=1)
    pts = [{"iteration": i, "frames": 8192 * i, "train_wall_s": 10.0 * i, "success_rate": s,
            "mpjpe_local_mm": 50.0, "per_clip": {}} for i, s in ((1, 0.25), (2, 0.5), (3, 1.0))]
    learning.write_json(tmp_path / "walk_seed0" / recipe_study.CURVE, {"points": pts})
    got = learning.study_scratch_result(0, proto, tmp_path)
    assert [e["iteration"] for e in got["eval_curve"]] == [1, 2]  # the protocol's 2 iterations, not the 3rd
    assert got["final"]["success_rate"] == 0.5 and got["wall_time_s"] == 20.0 and got["complete"]
    with pytest.raises(SystemExit, match="missing"):
        learning.study_scratch_result(1, proto, tmp_path)
    with pytest.raises(SystemExit, match="not this protocol's scratch run"):
        learning.study_scratch_result(0, dataclasses.replace(proto, overrides=("ppo.lr=1e-4",)), tmp_path)


def test_learning_target_is_the_frames_dagger_needs_for_scratch_final_success():
    sys.path.insert(0, str(ROOT))
    from benchmarks import learning

    def run(arm, seed, successes):
        return {"arm": arm, "seed": seed, "final": {"success_rate": successes[-1]},
                "eval_curve": [{"stage": 2, "frames": 100 * (i + 1), "success_rate": v}
                               for i, v in enumerate(successes)]}

    results = [run("ppo_scratch", 0, [0.0, 0.5, 0.75, 1.0]), run("ppo_scratch", 1, [0.0, 0.25, 0.5, 0.5]),
               run("dagger_mmppo", 0, [0.5, 0.75, 1.0, 1.0]), run("dagger_mmppo", 1, [0.25, 0.75, 0.5, 1.0])]
    # scratch's final mean is 0.75, first reached (mean over seeds) by scratch at 400 frames, by DAgger at 200
    assert learning.speedup(results) == {"scratch_final_success": 0.75, "scratch_frames": 400,
                                         "dagger_frames": 200, "dagger_over_scratch": 0.5}
    assert learning.speedup(results[:2]) == {}
    # the last frame count every run reached: 400 here; a run stopped at 300 moves it there
    for r in results:
        for e in r["eval_curve"]:
            e.update(episode_s=1.0, mpjpe_local_mm=50.0)
    equal = learning.at_equal_frames(results)
    assert equal["frames"] == 400 and equal["arms"]["ppo_scratch"]["success_rate"] == 0.75
    results[2]["eval_curve"] = results[2]["eval_curve"][:3]
    equal = learning.at_equal_frames(results)
    assert equal["frames"] == 300 and equal["arms"]["dagger_mmppo"]["success_rate"] == 0.75
    assert equal["arms"]["ppo_scratch"] == {"success_rate": 0.625, "episode_s": 1.0, "mpjpe_local_mm": 50.0, "runs": 2}


def _tiny_run(run: Path, stages) -> Path:
    """Train the given stages of a tiny run (one iteration each, two clips); return the last stage's checkpoint."""
    from tests.training.conftest import tiny_config
    from torchrl_mmppo.training import CheckpointManager, StageTrainer

    cfg = tiny_config("iterations=1", "env.clips=[CMU_016_22,CMU_069_01]", "stage2.teacher.teacher_apply_interval=1")
    for stage in stages:
        trainer = StageTrainer(cfg, stage, run / f"stage{stage}", init_from=run if stage == 2 else None)
        try:
            trainer.train()
        finally:
            trainer.close()
    return CheckpointManager(run / f"stage{stages[-1]}" / "checkpoints").latest()


def test_handoff_probe_measures_the_spread_and_the_stage1_actor_in_full_physics(tmp_path):
    sys.path.insert(0, str(ROOT))
    from benchmarks import handoff_probe
    from torchrl_mmppo.training import CheckpointManager

    ckpt = _tiny_run(tmp_path / "run", stages=(1,))
    out = handoff_probe.main([str(ckpt), "--json", str(tmp_path / "probe.json")])
    assert json.loads((tmp_path / "probe.json").read_text())["full_physics"] == out["full_physics"]
    assert set(out["full_physics"]) == {"w=1.0", "w=0.01", "w=0.0", "zero_residual"}
    assert all(v["episode_s"] > 0 for v in out["full_physics"].values())
    assert {"observation/root_ang_vel", "ref_observation/root_pos"} <= set(out["spread"])
    # stage 1's own statistics against themselves: no spread, no shift
    state = CheckpointManager.load(ckpt)
    same = handoff_probe.observation_spread(state["normalizer"], state["normalizer"])
    assert same.keys() == out["spread"].keys()
    assert all(v["std_ratio_max"] == 1.0 and v["mean_shift_max"] == 0.0 for v in same.values())
    # full physics spreads the root's angular velocity wider than the fixed base did
    assert out["spread"]["observation/root_ang_vel"]["std_ratio_max"] > 1.0
    with pytest.raises(SystemExit, match="stage-1 checkpoint"):
        handoff_probe.main([str(ckpt), "--stage2", str(ckpt)])


def test_teacher_probe_evaluates_student_and_dagger_network_of_a_stage2_checkpoint(tmp_path):
    sys.path.insert(0, str(ROOT))
    from benchmarks import teacher_probe
    from torchrl_mmppo.training import CheckpointManager

    ckpt = _tiny_run(tmp_path / "run", stages=(1, 2))
    out = teacher_probe.main([str(ckpt), "--json", str(tmp_path / "t.json")])
    row = out["checkpoints"][str(ckpt)]
    assert row["iteration"] == 1 and set(row) == {"iteration", "stage_frames", "student", "dagger"}
    assert all(0 < row[w]["episode_s"] and 0 <= row[w]["success_rate"] <= 1 for w in ("student", "dagger"))
    assert json.loads((tmp_path / "t.json").read_text())["checkpoints"][str(ckpt)] == row
    stage1 = CheckpointManager(tmp_path / "run" / "stage1" / "checkpoints").latest()
    with pytest.raises(SystemExit, match="not a stage-2 checkpoint"):
        teacher_probe.main([str(stage1)])
