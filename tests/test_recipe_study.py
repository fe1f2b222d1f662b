"""benchmarks/recipe_study.py and its arms (benchmarks/studies/recipe.yaml): a preset arm trains what the preset
trains, the curve resumes, the tables are right."""
import dataclasses
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks import recipe_study  # noqa: E402
from benchmarks import study as runner  # noqa: E402
from torchrl_mmppo.training import make_config  # noqa: E402
from torchrl_mmppo.training.config import config_to_dict  # noqa: E402
from torchrl_mmppo.training.overrides import flatten  # noqa: E402

# what an arm may change on top of its preset: how fast and how long it runs, its seed, its chunk size
RUNTIME_KEYS = {"run.progress", "run.render", "stage1.env.nthread", "stage2.env.nthread", "run.update_threads",
                "run.seed", "run.checkpoint_interval", "stage2.iterations"}


def _flat(cfg) -> dict:
    return dict(flatten(config_to_dict(cfg)))


def arm_config(arm: str, seed: int, iterations: int, eval_every: int):
    study = runner.load_study("recipe")
    study = dataclasses.replace(study, iterations=iterations, eval={**study.eval, "every": eval_every})
    return runner.arm_config(study, arm, seed)


def test_walk_arm_trains_the_walk_preset():
    cfg = arm_config("walk", seed=3, iterations=40, eval_every=5)
    preset = _flat(make_config("walk"))
    arm = _flat(cfg)
    # stage 1's section aside: the arm never builds it (un-prefixed overrides such as env.clips also set it)
    differ = {k for k in preset if preset[k] != arm[k] and not k.startswith("stage1.")}
    assert differ <= RUNTIME_KEYS, differ - RUNTIME_KEYS
    assert arm["run.seed"] == 3 and arm["stage2.iterations"] == 40 and arm["run.checkpoint_interval"] == 5
    assert arm["stage2.curriculum.enabled"] is True
    no_cur = arm_config("walk_no_curriculum", seed=0, iterations=40, eval_every=5)
    assert _flat(no_cur)["stage2.curriculum.enabled"] is False
    assisted = arm_config("walk_assist", seed=0, iterations=40, eval_every=5)
    flat = _flat(assisted)
    assert flat["stage2.assist.enabled"] is True and flat["stage2.assist.decay_iterations"] == 300
    assert {k for k in preset if preset[k] != flat[k] and not k.startswith("stage1.")} - RUNTIME_KEYS == {
        "stage2.assist.enabled", "stage2.assist.decay_iterations"}


@pytest.mark.parametrize("arm, lever", [
    ("walk_std0.15", {"network.actor_kwargs": {"init_std": 0.15}}),
    ("walk_gamma0.98", {"stage2.ppo.gamma": 0.98}),
    ("walk_assist100", {"stage2.assist.enabled": True}),  # decay_iterations=100 is the default
    ("walk_termination", {"stage2.curriculum.termination_start": 0.6, "stage2.curriculum.termination_iterations": 100}),
    ("walk_epochs10", {"stage2.ppo.num_epochs": 10}),
    ("walk_lr1e-3", {"stage2.ppo.lr": 1e-3}),
    ("walk_lambda0.98", {"stage2.ppo.lmbda": 0.98}),
    ("walk_minibatches8", {"stage2.ppo.num_minibatches": 8}),
    ("walk_no_value_clip", {"stage2.ppo.clip_value": False}),
    ("walk_residual0.5", {"stage2.env.action_scale": 0.5}),
    ("walk_reward_scale1", {"stage2.ppo.reward_scale": 1.0}),
    ("walk_entropy0.005", {"stage2.ppo.entropy_coeff": 0.005}),
    ("walk_alive0.2", {"stage2.env.reward_weights": {"alive": 0.2}}),
])
def test_one_lever_arms_change_the_walk_preset_in_that_lever_only(arm, lever):
    cfg = arm_config(arm, seed=0, iterations=150, eval_every=25)
    preset, flat = _flat(make_config("walk")), _flat(cfg)
    assert flat["run.stages"] == [2]  # an un-prefixed override also sets stage 1, which this preset never trains
    changed = {k for k in flat if flat[k] != preset.get(k) and not k.startswith("stage1.")}
    assert changed - RUNTIME_KEYS == set(lever)
    assert {k: flat[k] for k in lever} == lever
    if arm == "walk_assist100":
        assert flat["stage2.assist.decay_iterations"] == 100 and cfg.stage2.assist.scale(50) == 0.5


def test_unknown_arm_names_the_known_ones():
    with pytest.raises(SystemExit, match="walk_no_curriculum"):
        arm_config("no_such_arm", seed=0, iterations=1, eval_every=1)


def _point(frames, wall, success, steps, mpjpe):
    return {"frames": frames, "train_wall_s": wall, "success_rate": success, "episode_steps": steps,
            "mpjpe_local_mm": mpjpe}


def test_table_rows_put_seeds_side_by_side():
    recs = [{"arm": "a", "seed": 1, "points": [_point(1e5, 60, 0.0, 50, 170), _point(2e5, 120, 0.25, 80.4, 120)]},
            {"arm": "a", "seed": 0, "points": [_point(1e5, 90, 0.5, 60, 160), _point(2e5, 180, 0.75, 99.6, 100)]}]
    lines = recipe_study.table(recs, every=2).splitlines()
    assert len(lines) == 3  # header, rule, the one row of point index 1 (the 2nd point, also the last)
    assert lines[2] == "| a | 0.20 | 3 / 2 | 0.75 / 0.25 | 100 / 80 | 100 / 120 |"


def test_compare_puts_arms_side_by_side_at_the_frames_all_reached():
    recs = [{"arm": "a", "seed": 0, "points": [_point(1e5, 60, 0.0, 50, 170), _point(2e5, 120, 0.5, 80, 120)]},
            {"arm": "a", "seed": 1, "points": [_point(1e5, 60, 0.25, 55, 160), _point(2e5, 120, 0.75, 90, 110)]},
            {"arm": "b", "seed": 0, "points": [_point(1e5, 70, 0.0, 40, 180), _point(2e5, 140, 0.25, 60, 150),
                                              _point(3e5, 210, 1.0, 99, 50)]}]
    lines = recipe_study.compare(recs, ["a", "b"], every=1).splitlines()
    assert len(lines) == 4  # header, rule, 0.1M and 0.2M (b's 0.3M point is not shared)
    assert lines[3] == "| 0.20 | 0.50 / 0.75 | 0.625 | 80 / 90 | 120 / 110 | 0.25 | 0.250 | 60 | 150 |"
    with pytest.raises(SystemExit, match="no curve for"):
        recipe_study.compare(recs, ["a", "c"])


def _seconds_point(frames, seconds, success, mpjpe):
    return {"frames": frames, "episode_s": seconds, "success_rate": success, "mpjpe_local_mm": mpjpe}


def test_levers_puts_one_row_per_arm_against_the_base():
    recs = [{"arm": "base", "seed": 0, "points": [_seconds_point(1e5, 1.0, 0.0, 170), _seconds_point(2e5, 2.0, 0.25, 120)]},
            {"arm": "base", "seed": 1, "points": [_seconds_point(1e5, 1.5, 0.0, 160), _seconds_point(2e5, 2.5, 0.0, 110)]},
            {"arm": "x", "seed": 0, "points": [_seconds_point(1e5, 1.2, 0.0, 150), _seconds_point(2e5, 3.0, 0.5, 90),
                                               _seconds_point(3e5, 3.3, 1.0, 50)]},
            {"arm": "x", "seed": 1, "points": [_seconds_point(1e5, 1.4, 0.0, 150), _seconds_point(2e5, 2.6, 0.25, 100)]}]
    lines = recipe_study.levers(recs, ["base", "x"], every=1).splitlines()
    assert len(lines) == 4  # header, rule, a row per arm; x seed 0's 0.3M point is not shared
    assert lines[0].startswith("| arm | seconds survived at 0.10M | seconds survived at 0.20M | change at 0.20M |")
    assert lines[2] == "| base | 1.25 (1.00 / 1.50) | 2.25 (2.00 / 2.50) | (base) | 0.125 | 115 |"
    assert lines[3] == "| x | 1.30 (1.20 / 1.40) | 2.80 (3.00 / 2.60) | +0.55 s | 0.375 | 95 |"
    with pytest.raises(SystemExit, match="no curve for"):
        recipe_study.levers(recs, ["base", "y"])


def test_study_resumes_and_keeps_its_points(tmp_path):
    tiny = ["env.num_envs=4", "ppo.steps_per_env=8", "ppo.num_epochs=1", "ppo.num_minibatches=1",
            "env.clips=[CMU_016_22]"]
    argv = ["--arms", "walk", "--seeds", "0", "--eval-every", "1", "--out", str(tmp_path / "out"),
            "--runs", str(tmp_path / "runs"), *[a for s in tiny for a in ("--set", s)]]
    recipe_study.main([*argv, "--iterations", "1"])
    curve = tmp_path / "out" / "walk_seed0" / "curve.json"
    first = json.loads(curve.read_text())
    assert [p["iteration"] for p in first["points"]] == [1]
    assert first["points"][0]["frames"] == 32
    recipe_study.main([*argv, "--iterations", "2"])  # continues from the checkpoint of iteration 1
    second = json.loads(curve.read_text())
    assert [p["iteration"] for p in second["points"]] == [1, 2]
    assert second["points"][0] == first["points"][0]
    assert second["points"][1]["frames"] == 64
    summary = json.loads((tmp_path / "out" / "study.json").read_text())
    assert [p["iteration"] for p in summary["curves"]["walk_seed0"]] == [1, 2]
    assert summary["arms"]["walk"]["overrides"] == []
    (tmp_path / "out" / "study.json").unlink()
    recipe_study.main([*argv, "--iterations", "3", "--summary"])  # rewrites the summary, trains nothing
    assert json.loads((tmp_path / "out" / "study.json").read_text())["curves"] == summary["curves"]
    assert [p["iteration"] for p in json.loads(curve.read_text())["points"]] == [1, 2]


WALK = ROOT / "benchmarks" / "results" / "recipe" / "walk"


@pytest.mark.parametrize("seed", [0, 1])
def test_committed_walk_checkpoint_reproduces_its_eval(seed):
    """The committed final checkpoint of the study's walk arm tracks the shortest walk to its end, as its eval.json says."""
    from torchrl_mmppo.deploy.export import find_checkpoint
    from torchrl_mmppo.training import evaluate_checkpoint

    folder = WALK / f"seed{seed}"
    recorded = json.loads((folder / "eval.json").read_text())["per_clip"]["CMU_016_22"]
    assert recorded["success_rate"] == 1.0
    got = evaluate_checkpoint(find_checkpoint(folder), clips=["CMU_016_22"], episodes=1, baseline=False)
    clip = got["per_clip"]["CMU_016_22"]
    assert clip["success_rate"] == 1.0
    assert clip["episode_steps"] == recorded["episode_steps"]
    assert clip["mpjpe_local_mm"] == pytest.approx(recorded["mpjpe_local_mm"], abs=1.0)
