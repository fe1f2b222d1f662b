"""Smoke test of benchmarks/bench_update.py: the script runs at a tiny size and writes the documented JSON.

No timing is asserted (benchmarks are never timed tests); only that every variant ran, produced a
positive finite cost, and that the JSON carries the keys benchmarks/README.md documents.
"""
import importlib.util
import json
import math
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


def test_zero_action_controls_act_zero_in_each_mode():
    """The reference-residual control is eval's baseline; the default-offset one holds the standing pose
    (a larger joint error than holding the reference); absolute mid-range targets fall first."""
    sys.path.insert(0, str(ROOT))
    from benchmarks.zero_action_controls import controls

    rows = controls(preset="walk", clips=["CMU_016_22"], max_steps=60)
    assert [r["name"] for r in rows.values()] == ["zero_residual", "zero_offset", "zero_action"]
    o = {m: r["overall"] for m, r in rows.items()}
    assert o["default_offset"]["joint_error_rad"] > o["reference_residual"]["joint_error_rad"] + 0.02
    assert o["absolute"]["episode_s"] < min(o["default_offset"]["episode_s"], o["reference_residual"]["episode_s"])
