"""Run folders that cannot be corrupted (issue 14): atomic files, refusing to train over a run,
checked and recorded changes on --resume, the lock, --init-from's stage, a damaged run.json."""
import json
import logging
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from torchrl_mmppo.training.checkpoint import CheckpointManager
from torchrl_mmppo.training.config import ConfigError, load_config, make_config, save_config
from torchrl_mmppo.training.trainer import RunError

from .conftest import TINY

# stage 1 only, 2 iterations, a checkpoint per iteration, no eval / render (seconds, not minutes)
FAST = TINY + ["run.checkpoint_interval=1", "run.eval_episodes=0", "run.render=false"]


def _train(**kwargs):
    from torchrl_mmppo.training import train_run

    return train_run(**kwargs)


@pytest.fixture(scope="module")
def stage1_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs") / "s1"
    _train(preset="smoke", stage=1, out=root, overrides=FAST)
    return root


@pytest.fixture
def run(stage1_run, tmp_path):
    """A private copy of the finished stage-1 run."""
    root = tmp_path / "run"
    shutil.copytree(stage1_run, root)
    return root


def _files(root: Path) -> dict[str, bytes]:
    return {name: (root / name).read_bytes() for name in ("config.yaml", "run.json")}


def test_config_write_is_atomic(tmp_path, monkeypatch):
    """A crash while config.yaml is rewritten leaves the old file whole (before: written in place)."""
    path = tmp_path / "config.yaml"
    save_config(make_config("smoke"), path)
    before = path.read_bytes()

    def crash(fd):
        raise OSError("disk full")

    monkeypatch.setattr(os, "fsync", crash)
    with pytest.raises(OSError, match="disk full"):
        save_config(make_config("smoke", overrides=["run.seed=7"]), path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.yaml"]  # no temporary file left


def test_every_run_file_goes_through_the_atomic_writer(tmp_path, monkeypatch):
    """config.yaml, run.json, eval.json, metrics.csv, report.md and the plots: no in-place write in a whole run."""
    def in_place(self, *args, **kwargs):
        raise AssertionError(f"in-place write of {self}")

    monkeypatch.setattr(Path, "write_text", in_place)
    monkeypatch.setattr(Path, "write_bytes", in_place)
    from matplotlib.figure import Figure

    savefig, targets = Figure.savefig, []

    def recording_savefig(self, fname, *args, **kwargs):
        targets.append(fname)
        return savefig(self, fname, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", recording_savefig)
    report = _train(preset="smoke", stage=1, out=tmp_path / "r",
                    overrides=FAST + ["run.eval_episodes=1", "run.eval_max_steps=3", "iterations=1"])
    assert report.is_file()
    assert (tmp_path / "r" / "stage1" / "eval.json").is_file()
    assert (tmp_path / "r" / "plots" / "reward.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert targets and not any(isinstance(t, (str, os.PathLike)) for t in targets)  # plots: into temp files
    leftovers = [p.name for p in (tmp_path / "r").rglob("*.tmp")]
    assert leftovers == []


def test_resume_with_empty_config_yaml_recovers_the_checkpoints_config(run, caplog):
    """Before: an empty config.yaml made --resume train the quickstart preset instead of the run's own."""
    (run / "config.yaml").write_text("")
    with caplog.at_level(logging.WARNING):
        _train(resume=run)
    cfg = load_config(run / "config.yaml")
    assert cfg.preset == "smoke" and cfg.stage1.iterations == 2 and cfg.stage1.env.num_envs == 4
    assert "recovered from" in caplog.text and "is empty" in caplog.text
    history = json.loads((run / "run.json").read_text())["history"]
    assert len(history) == 1 and "is empty" in history[0]["recovered_config"] and history[0]["changes"] == {}


def test_resume_refuses_a_config_yaml_edited_behind_its_back(run):
    data = yaml.safe_load((run / "config.yaml").read_text())
    data["run"]["seed"] = 7
    (run / "config.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    before = _files(run)
    with pytest.raises(RunError, match=r"run\.seed: config\.yaml 7, checkpoint 0") as err:
        _train(resume=run)
    assert "delete it to recover" in str(err.value)
    assert _files(run) == before


@pytest.mark.parametrize("half_finished", [False, True])
def test_new_run_refuses_a_folder_that_holds_one(run, half_finished):
    """Before: exit 0, config.yaml and report.md rewritten with the new settings (or the stage restarted
    from scratch over the old checkpoints, doubling the CSV rows)."""
    if half_finished:
        CheckpointManager(run / "stage1" / "checkpoints").list()[-1].unlink()
    before = _files(run)
    csv = (run / "stage1" / "metrics.csv").read_bytes()
    with pytest.raises(RunError, match="already holds a run") as err:
        _train(preset="smoke", stage=1, out=run, overrides=FAST + ["run.seed=7"])
    assert f"--resume {run}" in str(err.value) and "--overwrite" in str(err.value)
    assert _files(run) == before and (run / "stage1" / "metrics.csv").read_bytes() == csv


def test_a_folder_that_becomes_a_run_before_the_lock_is_refused_under_it(tmp_path, monkeypatch):
    """The race the check under the lock exists for: ``--out`` is empty when the arguments are checked,
    then another process writes its run there and releases the lock before this one takes it."""
    from torchrl_mmppo.training import run as run_module

    root = tmp_path / "out"
    other = {"config.yaml": b"seed: 1\n", "run.json": b'{"stages": [1]}'}
    original = run_module.RunLock.acquire
    taken = []

    def the_other_run_finishes_first(self):
        if not taken:
            root.mkdir(parents=True, exist_ok=True)
            for name, content in other.items():
                (root / name).write_bytes(content)
        taken.append(self.root)
        return original(self)

    monkeypatch.setattr(run_module.RunLock, "acquire", the_other_run_finishes_first)
    with pytest.raises(RunError, match="already holds a run") as err:
        _train(preset="smoke", stage=1, out=root, overrides=FAST)
    assert taken == [root]  # refused under the lock, after the first check let it through
    assert f"--resume {root}" in str(err.value)
    assert _files(root) == other and sorted(p.name for p in root.iterdir()) == sorted(other)  # lock released


def test_overwrite_clears_the_old_run_and_nothing_else(run):
    (run / "notes.txt").write_text("mine")
    old_ckpt = CheckpointManager.load(CheckpointManager(run / "stage1" / "checkpoints").latest())
    _train(preset="smoke", stage=1, out=run, overwrite=True, overrides=FAST + ["run.seed=7", "iterations=1"])
    assert load_config(run / "config.yaml").run.seed == 7
    ckpts = CheckpointManager(run / "stage1" / "checkpoints").list()
    assert [CheckpointManager.load(p)["iteration"] for p in ckpts] == [1]
    rows = (run / "stage1" / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 2  # header + one iteration: not appended to the old run's rows
    assert (run / "notes.txt").read_text() == "mine"
    new = CheckpointManager.load(ckpts[-1])["actor"]
    assert any(not torch.equal(old_ckpt["actor"][k], new[k]) for k in new)  # seed 7's weights, not seed 0's


def test_failed_resume_override_writes_nothing_and_names_the_cause(run):
    """Before: config.yaml was rewritten before the failure (so a plain --resume failed too) and the
    message blamed --init-from, which was never passed."""
    before = _files(run)
    with pytest.raises(RunError, match=r"stage1\.env\.num_envs \(4 -> 8\) cannot change on resume") as err:
        _train(resume=run, overrides=["env.num_envs=8", "iterations=3"])
    assert "--init-from" not in str(err.value).split("Nothing was written")[0]
    assert _files(run) == before
    _train(resume=run)  # the plain resume still works
    assert _files(run) == before


def test_network_change_on_resume_is_refused(run):
    with pytest.raises(RunError, match=r"network\.actor_kwargs\.hidden_sizes .* cannot change on resume"):
        _train(resume=run, overrides=["network.actor_kwargs={hidden_sizes: [16, 16]}"])


def test_physics_profile_change_on_resume_is_refused(run):
    """Even for stage 2, not started yet: a run's physics is one profile."""
    before = _files(run)
    with pytest.raises(RunError, match=r"stage2\.env\.physics_profile \('dm_control' -> 'fast'\) cannot change on resume"):
        _train(resume=run, overrides=["stage2.env.physics_profile=fast"])
    assert _files(run) == before


def test_resume_of_a_run_from_before_physics_profiles(run):
    """A checkpoint whose stored config has no env.physics_profile ran dm_control's physics: resumable."""
    path = CheckpointManager(run / "stage1" / "checkpoints").latest()
    state = CheckpointManager.load(path)
    for stage in ("stage1", "stage2"):
        del state["config"][stage]["env"]["physics_profile"]
    torch.save(state, path)
    _train(resume=run)


def test_resume_override_is_recorded_in_history_and_takes_effect(run):
    """Before: `--resume --set run.seed=5` changed config.yaml and was recorded nowhere."""
    _train(resume=run, overrides=["run.seed=5", "iterations=3", "ppo.entropy_coeff=0.01"])
    info = json.loads((run / "run.json").read_text())
    (entry,) = info["history"]
    assert entry["changes"] == {"run.seed": [0, 5], "stage1.iterations": [2, 3], "stage2.iterations": [2, 3],
                                "stage1.ppo.entropy_coeff": [0.0, 0.01], "stage2.ppo.entropy_coeff": [0.0, 0.01]}
    assert entry["progress"] == {"stage1": 2}
    assert load_config(run / "config.yaml").run.seed == 5
    latest = CheckpointManager(run / "stage1" / "checkpoints").load_latest()
    assert latest["iteration"] == 3 and latest["config"]["run"]["seed"] == 5
    assert float(latest["loss"]["entropy_coeff"]) == pytest.approx(0.01)  # the checkpoint's 0.0 did not win
    _train(resume=run)  # config.yaml and the checkpoint agree again: a plain resume is accepted
    assert len(json.loads((run / "run.json").read_text())["history"]) == 1


def test_changes_on_resume_are_in_the_report(run):
    """Before: after `--resume --set run.seed=5` report.md said `seed | 5` for a run whose first two
    iterations (and weights) were seed 0's, and never mentioned the change."""
    _train(resume=run, overrides=["run.seed=5", "iterations=3"])
    _train(resume=run, overrides=["run.seed=6", "iterations=4"])
    report = (run / "report.md").read_text()
    assert ("| seed | 0 until stage 1, iteration 2; 5 from stage 1, iteration 2; 6 from stage 1, iteration 3 "
            "(changed on --resume) |") in report
    assert "## Changes on --resume" in report
    for row in ("| stage 1, iteration 2 | run.seed | 0 -> 5 |", "| stage 1, iteration 2 | stage1.iterations | 2 -> 3 |",
                "| stage 1, iteration 3 | run.seed | 5 -> 6 |", "| stage 1, iteration 3 | stage1.iterations | 3 -> 4 |"):
        assert row in report, row
    plain = (run.parent / "plain")
    _train(preset="smoke", stage=1, out=plain, overrides=FAST)
    text = (plain / "report.md").read_text()
    assert "| seed | 0 |" in text and "Changes on --resume" not in text


def test_lr_change_on_resume_replaces_the_checkpoints_lr(run):
    """The optimiser state in the checkpoint restores the old learning rate: a changed ppo.lr must win,
    an unchanged one must not (the adaptive schedule's own lr is part of the exact resume)."""
    from torchrl_mmppo.training import StageTrainer

    saved = CheckpointManager(run / "stage1" / "checkpoints").load_latest()
    saved_lr = saved["optim"]["param_groups"][0]["lr"]
    assert saved_lr != pytest.approx(2e-4)
    for lr, expected in (("2e-4", 2e-4), (None, saved_lr)):
        cfg = load_config(run / "config.yaml")
        if lr is not None:
            cfg.stage1.ppo.lr = float(lr)
        trainer = StageTrainer(cfg.validate(), stage=1, directory=run / "stage1", resume=True)
        assert [g["lr"] for g in trainer.optim.param_groups] == [pytest.approx(expected)]
        trainer.close()


def test_lr_change_with_a_decay_schedule_is_refused(tmp_path):
    root = tmp_path / "r"
    _train(preset="smoke", stage=1, out=root, overrides=FAST + ["ppo.schedule=linear", "iterations=1"])
    before = _files(root)
    with pytest.raises(RunError, match="cannot change on resume with the 'linear' schedule"):
        _train(resume=root, overrides=["iterations=2", "ppo.lr=1e-4"])
    assert _files(root) == before


def test_lock_refuses_a_live_owner_and_clears_a_dead_ones(run, caplog):
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (run / "run.lock").write_text(json.dumps({"pid": sleeper.pid, "host": os.uname().nodename, "started": "x"}))
        before = _files(run)
        with pytest.raises(RunError, match=f"in use by process {sleeper.pid}"):
            _train(resume=run, overrides=["iterations=3"])
        assert _files(run) == before
    finally:
        sleeper.kill()
        sleeper.wait()
    with caplog.at_level(logging.WARNING):
        _train(resume=run, overrides=["iterations=3"])
    assert "stale lock" in caplog.text and str(sleeper.pid) in caplog.text
    assert CheckpointManager(run / "stage1" / "checkpoints").load_latest()["iteration"] == 3
    assert not (run / "run.lock").exists()  # released at the end


def test_lock_is_held_while_training(run, monkeypatch):
    from torchrl_mmppo.training import trainer as trainer_module

    seen = []
    original = trainer_module.StageTrainer.train

    def spy(self, *args, **kwargs):
        seen.append(json.loads((run / "run.lock").read_text())["pid"])
        return original(self, *args, **kwargs)

    monkeypatch.setattr(trainer_module.StageTrainer, "train", spy)
    _train(resume=run, overrides=["iterations=3"])
    assert seen == [os.getpid()]


def test_init_from_refuses_a_stage2_checkpoint(run, tmp_path):
    """Before: a stage-2 checkpoint was accepted as the stage-1 teacher."""
    state = CheckpointManager(run / "stage1" / "checkpoints").load_latest()
    state["stage"] = 2
    fake = CheckpointManager(tmp_path / "other" / "stage2" / "checkpoints").save(state, 2)
    for source in (fake, tmp_path / "other" / "stage2"):
        with pytest.raises(RunError, match="is a stage-2 checkpoint"):
            _train(preset="smoke", stage=2, init_from=source, out=tmp_path / "new", overrides=FAST)
    assert not (tmp_path / "new").exists()


def test_init_from_needs_stage_2(run, tmp_path):
    with pytest.raises(RunError, match="use it with --stage 2"):
        _train(preset="smoke", init_from=run, out=tmp_path / "new", overrides=FAST)


@pytest.mark.parametrize("content, what", [("", "is empty"), ('{"stages": [1, 2', "not valid JSON"),
                                           ('{"stages": 3}', "expected a mapping")])
def test_damaged_run_json_is_named(run, content, what):
    (run / "run.json").write_text(content)
    with pytest.raises(RunError, match=what) as err:
        _train(resume=run)
    assert str(run / "run.json") in str(err.value)


def test_divergence_stops_with_the_iteration_and_keeps_the_good_checkpoint(tmp_path):
    """Before: the diverged model was saved as the latest checkpoint; the run and every --resume then
    crashed with "non-finite actions" in the env."""
    from torchrl_mmppo.training.trainer import DivergenceError

    run = tmp_path / "r"
    _train(preset="smoke", stage=1, out=run, overrides=FAST + ["ppo.schedule=fixed"])
    good = CheckpointManager(run / "stage1" / "checkpoints").latest()
    with pytest.raises(DivergenceError, match="stage 1 diverged at iteration 2: non-finite loss/") as err:
        _train(resume=run, overrides=["iterations=4", "ppo.lr=1e6"])
    assert "lower learning rate" in str(err.value) and str(good) in str(err.value)
    assert CheckpointManager(run / "stage1" / "checkpoints").latest() == good
    state = CheckpointManager.load(good)
    assert all(torch.isfinite(v).all() for v in state["actor"].values() if torch.is_tensor(v))
    _train(resume=run, overrides=["ppo.lr=3e-4"])  # resuming from the good checkpoint with a sane lr works
    last = CheckpointManager(run / "stage1" / "checkpoints").load_latest()
    assert last["iteration"] == 4 and all(torch.isfinite(v).all() for v in last["actor"].values())


def test_critic_coeff_zero_trains_the_actor_only(tmp_path):
    """Before: `--set ppo.critic_coeff=0` passed validation, then crashed with KeyError: loss_critic."""
    from torchrl_mmppo.training import StageTrainer

    from .conftest import tiny_config

    trainer = StageTrainer(tiny_config("ppo.critic_coeff=0", "iterations=1"), stage=1, directory=tmp_path)
    critic0 = {k: v.clone() for k, v in trainer.critic.state_dict().items()}
    actor0 = {k: v.clone() for k, v in trainer.actor.state_dict().items()}
    metrics = trainer.train()
    trainer.close()
    assert all(torch.equal(critic0[k], v) for k, v in trainer.critic.state_dict().items())
    assert any(not torch.equal(actor0[k], v) for k, v in trainer.actor.state_dict().items())
    assert "loss/critic" not in metrics and math.isfinite(metrics["loss/objective"])


def test_cli_overwrite_flag_and_refusal(run, capsys):
    from torchrl_mmppo.__main__ import main

    assert main(["train", "--preset", "smoke", "--stage", "1", "--out", str(run), "--set", "run.seed=3"]) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert main(["train", "--resume", str(run), "--overwrite"]) == 2
    assert "drop --overwrite" in capsys.readouterr().err


def test_config_errors_reach_the_cli(tmp_path, capsys):
    from torchrl_mmppo.__main__ import main

    bad = tmp_path / "bad.yaml"
    bad.write_text("ppo:\n  lr: 3e-4\n   gamma: 0.9\n")
    assert main(["train", "--config", str(tmp_path), "--out", str(tmp_path / "r")]) == 2
    assert "is a directory" in capsys.readouterr().err
    assert main(["train", "--config", str(bad), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "line 3" in err
    with pytest.raises(ConfigError, match="reward_scale=inf: must be a finite number"):
        make_config("smoke", overrides=["ppo.reward_scale=inf"])
    assert not (tmp_path / "r").exists()
