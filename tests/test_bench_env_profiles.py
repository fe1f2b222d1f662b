"""``bench_env.py``: ``--profiles`` (env steps/s per physics profile, the ratio to dm_control) and its JSON after every size."""
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks import bench_env  # noqa: E402

ARGS = ["--profiles", "fast", "--num-envs", "2", "4", "--env-steps", "16", "--rounds", "1"]


def test_profiles_and_ratios(tmp_path):
    out = tmp_path / "profiles.json"
    result = bench_env.main([*ARGS, "--json", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    assert result["settings"]["profiles"] == ["dm_control", "fast"]  # the reference is always measured
    assert [r["num_envs"] for r in result["results"]] == [2, 4]
    for r in result["results"]:
        dm, fast = r["profiles"]["dm_control"], r["profiles"]["fast"]
        assert dm["ratio_to_dm_control"] == 1.0 and fast["env_steps_per_s"] > 0
        assert fast["ratio_to_dm_control"] == pytest.approx(fast["env_steps_per_s"] / dm["env_steps_per_s"])
        assert dm["physics_ratio_to_dm_control"] == 1.0 and fast["physics_steps_per_s"] > 0
        assert fast["physics_ratio_to_dm_control"] == pytest.approx(
            fast["physics_steps_per_s"] / dm["physics_steps_per_s"])
        assert fast["env_to_physics"] == pytest.approx(fast["env_steps_per_s"] / fast["physics_steps_per_s"])
    assert set(result["ratio"]) == {"2", "4"}


@pytest.mark.parametrize("profile", ["dm_control", "fast", "fast_noself"])
def test_the_physics_alone_is_timed_on_the_profiles_own_model(profile):
    """The ceiling beside each env steps the model that env's backend steps: that profile's options."""
    from torchrl_mmppo.envs import HumanoidMimicEnv
    from torchrl_mmppo.envs.physics.profiles import PHYSICS_PROFILES

    env = HumanoidMimicEnv(num_envs=2, seed=0, physics_profile=profile)
    try:
        ceiling = bench_env._Ceiling(env.task, threads=1)
        try:
            for option, value in PHYSICS_PROFILES[profile].options.items():
                assert int(getattr(ceiling.model.opt, option)) == value, option
            assert ceiling.model is env.task.physics.walker.model
            assert ceiling.batch.model.opt.noslip_iterations == ceiling.model.opt.noslip_iterations
        finally:
            ceiling.close()
    finally:
        env.close()


def test_json_is_written_after_every_size(tmp_path, monkeypatch):
    out = tmp_path / "profiles.json"
    measured = bench_env.bench_profiles

    def cut_short(n, *args, **kwargs):
        if n == 4:
            raise KeyboardInterrupt("the run's time ran out")
        return measured(n, *args, **kwargs)

    monkeypatch.setattr(bench_env, "bench_profiles", cut_short)
    with pytest.raises(KeyboardInterrupt):
        bench_env.main([*ARGS, "--json", str(out)])
    assert [r["num_envs"] for r in json.loads(out.read_text())["results"]] == [2]


def test_unknown_profile_is_a_usage_error(capsys):
    with pytest.raises(SystemExit):
        bench_env.main(["--profiles", "turbo"])
    assert "valid profiles: ['dm_control', 'fast', 'fast_noself']" in capsys.readouterr().err


def test_default_benchmark_writes_json_after_every_size(tmp_path, monkeypatch):
    out = tmp_path / "env.json"
    measured = bench_env.bench_ours

    def cut_short(n, *args, **kwargs):
        if n == 4:
            raise KeyboardInterrupt("the run's time ran out")
        return measured(n, *args, **kwargs)

    monkeypatch.setattr(bench_env, "bench_ours", cut_short)
    with pytest.raises(KeyboardInterrupt):
        bench_env.main(["--num-envs", "2", "4", "--env-steps", "16", "--rounds", "1", "--json", str(out)])
    partial = json.loads(out.read_text())
    assert partial["partial"] is True and [r["num_envs"] for r in partial["results"]] == [2]
