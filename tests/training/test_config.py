import pytest
import yaml

from torchrl_mmppo.training.config import (
    PRESETS,
    ConfigError,
    TrainConfig,
    apply_overrides,
    config_from_dict,
    config_to_dict,
    load_config,
    make_config,
    save_config,
)


def test_presets_validate_and_differ():
    smoke, quick = make_config("smoke"), make_config("quickstart")
    assert set(PRESETS) == {"smoke", "quickstart", "walk", "clips36"}
    assert smoke.stage1.fixed_base and not smoke.stage2.fixed_base
    assert not smoke.stage1.teacher.enabled and smoke.stage2.teacher.enabled
    frames = lambda c: sum(s.iterations * s.env.num_envs * s.ppo.steps_per_env for s in (c.stage1, c.stage2))  # noqa: E731
    assert frames(smoke) * 20 < frames(quick)


def test_walk_preset_is_ppo_from_scratch_on_the_benchmark_walks():
    from torchrl_mmppo.training.config import BENCHMARK_CLIPS

    walk = make_config("walk")
    assert walk.run.stages == [2] and not walk.stage2.teacher.enabled and not walk.stage2.fixed_base
    assert walk.stage2.env.clips == list(BENCHMARK_CLIPS)
    assert (walk.stage2.env.num_envs, walk.stage2.ppo.steps_per_env, walk.stage2.ppo.schedule) == (256, 32, "fixed")
    assert walk.stage2.curriculum.enabled and not make_config("smoke").stage2.curriculum.enabled


def test_the_demo_is_two_stage_dagger_mmppo_on_the_shortest_walks_with_two_held_out():
    from torchrl_mmppo.envs import MotionLibrary
    from torchrl_mmppo.training.config import DEMO_CLIPS, DEMO_HELD_OUT
    from torchrl_mmppo.training.components import split_clips

    demo = make_config("quickstart")
    assert demo.run.stages == [1, 2] and demo.stage1.fixed_base and demo.stage2.teacher.enabled
    assert split_clips(demo.stage2.env) == (list(DEMO_CLIPS), list(DEMO_HELD_OUT))
    lib = MotionLibrary()
    lengths = sorted((int(n), c) for c, n in zip(lib.clip_ids, lib.lengths))
    assert [c for _, c in lengths[:2]] == list(DEMO_CLIPS)  # the two shortest bundled walks
    assert {s.env.physics_profile for s in (demo.stage1, demo.stage2)} == {"fast"}
    assert demo.stage1.env.kwargs == {"fixed_base_lift": 0.0} and demo.stage2.assist.enabled  # the best hand-off
    assert demo.stage2.teacher.teacher_loss_coef_range == (0.0, 1.0)
    frames = sum(s.iterations * s.env.num_envs * s.ppo.steps_per_env for s in (demo.stage1, demo.stage2))
    assert frames == 150 * 8192


def test_a_config_saved_before_physics_profiles_ran_dm_control():
    from torchrl_mmppo.training.config import config_from_dict, config_to_dict

    data = config_to_dict(make_config("quickstart"))  # today's quickstart runs the fast profile
    for s in ("stage1", "stage2"):
        del data[s]["env"]["physics_profile"]
    cfg = config_from_dict(data)
    assert {s.env.physics_profile for s in (cfg.stage1, cfg.stage2)} == {"dm_control"}


def test_dotted_overrides_typed_and_stage_shorthand():
    cfg = make_config("smoke", overrides=["ppo.lr=3e-4", "stage2.ppo.num_epochs=7", "run.seed=3",
                                          "env.clips=[CMU_016_22, CMU_016_25]", "run.num_threads=none",
                                          "stage2.teacher.teacher_coef_range=[0.2, 0.9]",
                                          "env.reward_weights={alive: 0.1}"])
    assert cfg.stage1.ppo.lr == cfg.stage2.ppo.lr == 3e-4 and isinstance(cfg.stage1.ppo.lr, float)
    assert cfg.stage2.ppo.num_epochs == 7 and cfg.stage1.ppo.num_epochs != 7
    assert cfg.run.seed == 3 and cfg.run.num_threads is None
    assert cfg.stage1.env.clips == ["CMU_016_22", "CMU_016_25"]
    assert cfg.stage2.teacher.teacher_coef_range == (0.2, 0.9)
    assert cfg.stage2.env.reward_weights == {"alive": 0.1}


@pytest.mark.parametrize(
    "override, message",
    [
        ("ppo.clip_epsilon=1.5", "stage1.ppo.clip_epsilon=1.5: must be in (0, 1)"),
        ("ppo.num_epochs=2.5", "stage1.ppo.num_epochs=2.5: expected an integer"),
        ("run.seed=abc", "run.seed='abc': expected an integer"),
        ("run.render=maybe", "run.render='maybe': expected a boolean"),
        ("run.precision=fp16", "run.precision='fp16': must be one of ['fp32', 'bf16']"),
        ("ppo.foo=1", "unknown key 'foo' in stage1.ppo"),
        ("stage3.iterations=1", "unknown key 'stage3' in the top level"),
        ("stage2.teacher.teacher_coef_mode=l1", "stage2.teacher.teacher_coef_mode='l1': must be one of"),
        ("ppo.schedule=step", "stage1.ppo.schedule='step': must be one of"),
        ("stage2.teacher.teacher_coef=0.95", "stage2.teacher.teacher_coef=0.95: must be in teacher_coef_range"),
        ("env.reward_weights={speed: 1}", "unknown term 'speed'"),
        ("ppo.lr", "expected key=value"),
        ("ppo=3", "is a section"),
        # issue 14: non-finite and negative values the range checks used to let through
        ("ppo.reward_scale=inf", "stage1.ppo.reward_scale=inf: must be a finite number"),
        ("ppo.gamma=nan", "stage1.ppo.gamma=nan: must be a finite number"),
        ("stage2.teacher.teacher_coef_range=[0.1, .inf]", "stage2.teacher.teacher_coef_range=(0.1, inf): must be a finite"),
        ("ppo.max_lr=-1", "stage1.ppo.max_lr=-1.0: must be > 0"),
        ("stage2.amp.reward_scale=-1", "stage2.amp.reward_scale=-1.0: must be >= 0"),
        ("stage2.rnd.final_weight=-1", "stage2.rnd.final_weight=-1.0: must be >= 0"),
        ("stage2.teacher.lora_alpha=0", "stage2.teacher.lora_alpha=0.0: must be > 0"),
        ("ppo.lr={a: [", "stage1.ppo.lr='{a: [': not a valid YAML value (line 1"),
    ],
)
def test_bad_values_name_the_key_and_value(override, message):
    with pytest.raises(ConfigError) as err:
        make_config("smoke", overrides=[override])
    assert message in str(err.value)


def test_unknown_preset():
    with pytest.raises(ConfigError, match="preset='big': must be one of"):
        make_config("big")


def test_yaml_file_then_cli_overrides(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"run": {"seed": 7}, "stage1": {"iterations": 9}, "ppo": {"lr": 0.002}}))
    cfg = make_config("smoke", yaml_path=path, overrides=["stage1.iterations=4"])
    assert cfg.run.seed == 7 and cfg.stage1.iterations == 4 and cfg.stage2.ppo.lr == 0.002
    (tmp_path / "bad.yaml").write_text("run:\n  sed: 1\n")
    with pytest.raises(ConfigError, match="unknown key 'sed' in run"):
        make_config("smoke", yaml_path=tmp_path / "bad.yaml")
    with pytest.raises(ConfigError, match="does not exist"):
        make_config("smoke", yaml_path=tmp_path / "missing.yaml")


def test_round_trip_through_yaml(tmp_path):
    cfg = make_config("quickstart", overrides=["stage2.amp.enabled=true", "network.actor_kwargs={hidden_sizes: [64]}"])
    save_config(cfg, tmp_path / "config.yaml")
    assert load_config(tmp_path / "config.yaml") == cfg
    assert config_from_dict(config_to_dict(cfg)) == cfg


def test_validate_catches_direct_edits():
    cfg = TrainConfig()
    cfg.stage1.env.num_envs = 0
    with pytest.raises(ConfigError, match="stage1.env.num_envs=0: must be >= 1"):
        cfg.validate()
    cfg = TrainConfig()
    cfg.run.update_threads = 0
    with pytest.raises(ConfigError, match="run.update_threads=0: must be >= 1 or None"):
        cfg.validate()
    with pytest.raises(ConfigError, match=r"stage2.normalizer_handoff_weight=1.5: must be in \[0, 1\]"):
        make_config("smoke", overrides=["stage2.normalizer_handoff_weight=1.5"])
    cfg = make_config("smoke")
    with pytest.raises(ConfigError, match="must be <= frames per batch"):
        apply_overrides(cfg, ["env.num_envs=1", "ppo.steps_per_env=1", "ppo.num_minibatches=4"])


def test_example_configs_load():
    from pathlib import Path

    folder = Path(__file__).resolve().parents[2] / "configs"
    files = sorted(folder.glob("*.yaml"))
    assert files
    for path in files:
        cfg = make_config("quickstart", yaml_path=path)
        assert cfg.validate() is cfg
    cfg = make_config("quickstart", yaml_path=folder / "amp_rnd_symmetry.yaml")
    assert cfg.stage2.amp.enabled and cfg.stage2.rnd.enabled and cfg.stage2.symmetry.augment
    assert not cfg.stage1.amp.enabled
