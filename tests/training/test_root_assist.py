"""The root assist in training: its config section, the trainer's schedule, exact resume, evaluation without it."""
import copy

import pytest
import torch

from tests.training.conftest import tiny_config
from torchrl_mmppo.training import StageTrainer, make_config
from torchrl_mmppo.training.checkpoint import CheckpointManager
from torchrl_mmppo.training.components import make_env
from torchrl_mmppo.training.config import ConfigError
from torchrl_mmppo.training.evaluate import evaluate_checkpoint, load_policy

ASSIST = ("stage2.assist.enabled=true", "stage2.assist.start=0.8", "stage2.assist.decay_iterations=2",
          "stage2.assist.gains=[3000, 400, 600, 20]", "run.checkpoint_interval=1", "iterations=3")


@pytest.mark.parametrize("override, message", [
    ("stage1.assist.enabled=true", r"stage1.assist.enabled=True: the root assist acts on the floating base.*"
                                   r"set stage1.assist.enabled=false"),
    ("stage2.assist.start=1.5", r"stage2.assist.start=1.5: must be in \[0, 1\]"),
    ("stage2.assist.start=-0.1", r"stage2.assist.start=-0.1: must be in \[0, 1\]"),
    ("stage2.assist.decay_iterations=0", "stage2.assist.decay_iterations=0: must be >= 1"),
    ("stage2.assist.gains=[1, 2, 3]", "stage2.assist.gains=.*must be None or 4 finite numbers >= 0"),
    ("stage2.assist.gains=[1, -2, 3, 4]", "stage2.assist.gains=.*must be None or 4 finite numbers >= 0"),
    ("stage2.env.kwargs={root_assist_scale: 0.5}", r"stage2.env.kwargs=.*configure the root assist in the stage's assist"),
])
def test_bad_assist_config_names_the_key_and_the_fix(override, message):
    with pytest.raises(ConfigError, match=message):
        make_config("smoke", overrides=[override])


def test_schedule_is_linear_to_zero_and_off_when_disabled():
    cfg = make_config("smoke", overrides=["stage2.assist.enabled=true", "stage2.assist.start=0.8",
                                          "stage2.assist.decay_iterations=4"])
    assert [cfg.stage2.assist.scale(k) for k in range(6)] == pytest.approx([0.8, 0.6, 0.4, 0.2, 0.0, 0.0])
    assert [cfg.stage1.assist.scale(k) for k in range(3)] == [0.0, 0.0, 0.0]


def test_env_is_built_with_the_gains_and_the_scale_at_zero():
    """make_env (training, evaluation and export all build their env with it) gives the gains, never a scale."""
    cfg = tiny_config(*ASSIST)
    env = make_env(cfg.stage2, seed=0, num_envs=2)
    assert env.base_env.task.root_assist_gains == (3000.0, 400.0, 600.0, 20.0)
    assert env.base_env.root_assist_scale == 0.0
    default = make_env(tiny_config("stage2.assist.enabled=true").stage2, seed=0, num_envs=2)
    assert default.base_env.task.root_assist_gains[0] == pytest.approx(11053.96, abs=0.01)  # the env's defaults


def _run(cfg, stage, folder, init_from=None, stop_after=None, resume=False):
    trainer = StageTrainer(cfg, stage, folder, init_from=init_from, resume=resume)
    try:
        metrics = trainer.train(stop_after=stop_after)
    finally:
        trainer.close()
    return trainer, metrics


def _params(trainer):
    mods = {"actor": trainer.actor, "critic": trainer.critic, "dagger": trainer.dagger}
    return {f"{n}.{k}": v.clone() for n, m in mods.items() for k, v in m.state_dict().items()}


@pytest.fixture(scope="module")
def assisted(tmp_path_factory):
    """Stage 1 (3 iterations), then stage 2 with the assist (3 iterations: scales 0.8, 0.4, 0.0)."""
    root = tmp_path_factory.mktemp("assist")
    cfg = tiny_config(*ASSIST)
    _run(cfg, 1, root / "stage1")
    trainer, _ = _run(cfg, 2, root / "stage2", init_from=root)
    return root, cfg, trainer


def test_trainer_sets_and_logs_the_scale_each_iteration(assisted, tmp_path):
    root, cfg, _ = assisted
    trainer = StageTrainer(cfg, 2, tmp_path / "stage2", init_from=root)
    try:
        seen = []
        for _ in range(3):
            metrics = trainer.train(stop_after=1)
            seen.append((metrics["schedule/root_assist_scale"], trainer.base_env.root_assist_scale))
    finally:
        trainer.close()
    assert seen == [(pytest.approx(0.8), pytest.approx(0.8)), (pytest.approx(0.4), pytest.approx(0.4)), (0.0, 0.0)]
    header = (tmp_path / "stage2" / "metrics.csv").read_text().splitlines()[0].split(",")
    assert "schedule/root_assist_scale" in header


def test_resume_with_the_assist_matches_the_uninterrupted_run(assisted, tmp_path):
    root, cfg, straight = assisted
    _run(cfg, 2, tmp_path / "stage2", init_from=root, stop_after=1)
    torch.manual_seed(7)
    resumed, metrics = _run(cfg, 2, tmp_path / "stage2", init_from=root, resume=True)
    assert resumed.iteration == 3 and metrics["schedule/root_assist_scale"] == 0.0
    a, b = _params(straight), _params(resumed)
    assert all(torch.equal(a[k], b[k]) for k in a), [k for k in a if not torch.equal(a[k], b[k])]


def test_evaluation_runs_without_the_assist(assisted, tmp_path):
    """The assisted stage's checkpoint evaluates exactly like the same checkpoint with the assist switched off."""
    root, _, _ = assisted
    ckpt = CheckpointManager(root / "stage2" / "checkpoints").latest()
    env, _, _, scfg = load_policy(ckpt, num_envs=2)
    assert scfg.assist.enabled and env.base_env.root_assist_scale == 0.0
    state = CheckpointManager.load(ckpt)
    off = copy.deepcopy(state)
    off["config"]["stage2"]["assist"]["enabled"] = False
    torch.save(off, tmp_path / "off.pt")
    kwargs = dict(clips=["CMU_016_22"], episodes=1, max_steps=12)
    with_assist_cfg, without = evaluate_checkpoint(ckpt, **kwargs), evaluate_checkpoint(tmp_path / "off.pt", **kwargs)
    for part in ("overall", "per_clip"):
        assert with_assist_cfg[part] == without[part]
        assert with_assist_cfg["baseline"][part] == without["baseline"][part]


def test_report_states_the_assist_scale_from_first_to_last_iteration():
    from torchrl_mmppo.training.report import stage_facts

    kw = dict(wall_time=1.0, min_lr=5e-5, max_lr=1e-2, desired_kl=0.01, schedule="fixed")
    rows = [{"iteration": i, "frames": 8 * (i + 1), "schedule/root_assist_scale": s} for i, s in enumerate((0.8, 0.4, 0.0))]
    facts = stage_facts(rows, iterations=3, frames=24, **kw)
    assert (facts["root_assist_first"], facts["root_assist_last"]) == (0.8, 0.0)
    assert "root_assist_first" not in stage_facts([{"iteration": 0, "frames": 8}], iterations=1, frames=8, **kw)
