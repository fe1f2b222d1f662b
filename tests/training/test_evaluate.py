"""Evaluation a user can aim: any clips, episodes to the clip's end, cut episodes fail, the zero-residual control."""
import json

import pytest

from torchrl_mmppo.training.checkpoint import CheckpointManager
from torchrl_mmppo.training.evaluate import METRICS, evaluate_checkpoint

SHORT = "CMU_016_27"  # the shortest bundled clip: 65 frames, 1.92 s


@pytest.fixture(scope="module")
def stage1_ckpt(smoke_run):
    return CheckpointManager(smoke_run / "stage1" / "checkpoints").latest()


def test_fixed_base_control_tracks_a_clip_to_its_end(stage1_ckpt):
    """Stage 1 holds the root on the reference, so holding the reference pose never terminates: the control
    reaches the clip's end, and an episode that does lasts exactly full_episode_steps (length - 1 - ref_steps)."""
    ev = evaluate_checkpoint(stage1_ckpt, clips=[SHORT], episodes=1)
    b = ev["baseline"]["per_clip"][SHORT]
    assert ev["max_steps"] is None and ev["clips"] == [SHORT]
    assert b["full_episode_steps"] == 65 - 1 - 5
    assert b["success_rate"] == 1.0 and b["cut_rate"] == 0.0
    assert b["episode_steps"] == b["full_episode_steps"]
    assert b["episode_s"] == pytest.approx(59 * 0.03) and b["clip_s"] == pytest.approx(64 * 0.03)
    assert b["full_episode_s"] < b["clip_s"]
    m = ev["per_clip"][SHORT]
    assert set(METRICS) <= set(m) and m["split"] == "train"  # the smoke run trains on every clip
    assert 1 <= m["episode_steps"] <= m["full_episode_steps"]
    assert m["success_rate"] == float(m["episode_steps"] == m["full_episode_steps"])


def test_an_episode_cut_by_max_steps_is_no_success(stage1_ckpt):
    ev = evaluate_checkpoint(stage1_ckpt, clips=[SHORT], episodes=2, max_steps=10)
    b = ev["baseline"]["per_clip"][SHORT]
    assert b["episode_steps"] == 10 and b["success_rate"] == 0.0 and b["cut_rate"] == 1.0
    assert ev["overall"]["success_rate"] == 0.0
    assert ev["baseline"]["overall"]["episode_steps"] == 10


def test_eval_is_deterministic_and_overall_averages_the_clips(stage1_ckpt):
    clips = [SHORT, "CMU_016_22"]
    a = evaluate_checkpoint(stage1_ckpt, clips=clips, episodes=2, max_steps=15, baseline=False)
    b = evaluate_checkpoint(stage1_ckpt, clips=clips, episodes=2, max_steps=15, baseline=False)
    assert a["per_clip"] == b["per_clip"] and a["deterministic"] and "baseline" not in a
    assert list(a["per_clip"]) == clips
    for key in ("success_rate", "episode_steps", "mpjpe_mm"):
        assert a["overall"][key] == pytest.approx(sum(m[key] for m in a["per_clip"].values()) / 2)
    for m in a["per_clip"].values():
        assert 0 <= m["joint_error_rad"] < 3.2 and m["mpjpe_mm"] > 0 and m["mpjpe_local_mm"] > 0


def test_held_out_clips_are_marked_and_summarised_apart(tmp_path):
    """env.eval_clips: the env trains on the rest; the eval marks the held-out clips and summarises them apart."""
    from tests.training.conftest import tiny_config
    from torchrl_mmppo.training import StageTrainer

    cfg = tiny_config("iterations=1", "env.clips=[CMU_016_22,CMU_016_27,CMU_069_01]", "env.eval_clips=[CMU_016_27]")
    trainer = StageTrainer(cfg, stage=1, directory=tmp_path)
    try:
        assert list(trainer.base_env.motion_library.clip_ids) == ["CMU_016_22", "CMU_069_01"]
        trainer.train()
    finally:
        trainer.close()
    ev = evaluate_checkpoint(trainer.checkpoints.latest(), episodes=1, max_steps=3, baseline=False)
    assert {c: m["split"] for c, m in ev["per_clip"].items()} == {
        "CMU_016_22": "train", "CMU_069_01": "train", "CMU_016_27": "held_out"}
    assert set(ev["overall_by_split"]) == {"train", "held_out"}
    assert ev["overall_by_split"]["held_out"] == {k: ev["per_clip"]["CMU_016_27"][k] for k in METRICS}


@pytest.mark.parametrize("kwargs, message", [
    (dict(episodes=0), "episodes must be an integer >= 1, got 0"),
    (dict(episodes=-1), "episodes must be an integer >= 1, got -1"),
    (dict(max_steps=-5), "max_steps must be an integer >= 1 or None, got -5"),
    (dict(max_steps=2.5), "max_steps must be an integer >= 1 or None, got 2.5"),
    (dict(clips=["CMU_999_99"]), "unknown clip id(s) ['CMU_999_99']; available:"),
    (dict(clips=[]), "clips is empty"),
])
def test_bad_arguments_raise_before_anything_runs(stage1_ckpt, kwargs, message):
    with pytest.raises(ValueError) as err:
        evaluate_checkpoint(stage1_ckpt, **kwargs)
    assert message in str(err.value)


def test_held_out_split_is_validated():
    from torchrl_mmppo.training import ConfigError, make_config

    with pytest.raises(ConfigError, match="holds out every training clip"):
        make_config("smoke", overrides=["env.clips=[CMU_016_22]", "env.eval_clips=[CMU_016_22]"])
    from torchrl_mmppo.training.components import split_clips

    with pytest.raises(KeyError, match="unknown clip id"):
        split_clips(make_config("smoke", overrides=["env.eval_clips=[nope]"]).stage1.env)


def test_eval_json_round_trips(stage1_ckpt, tmp_path):
    ev = evaluate_checkpoint(stage1_ckpt, clips=[SHORT], episodes=1, max_steps=4)
    path = tmp_path / "e.json"
    path.write_text(json.dumps(ev))
    assert json.loads(path.read_text())["overall"] == ev["overall"]
