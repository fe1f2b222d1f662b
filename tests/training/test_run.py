"""End to end: both stages through the CLI's code path produce every artefact; eval; CLI errors."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from torchrl_mmppo.training.checkpoint import CheckpointManager
from torchrl_mmppo.training.report import read_metrics

ROOT = Path(__file__).resolve().parents[2]
TINY_CLI = ["--set", "run.progress=false", "--set", "run.num_threads=1", "--set", "env.num_envs=4",
            "--set", "ppo.steps_per_env=8", "--set", "ppo.num_epochs=1", "--set", "ppo.num_minibatches=2",
            "--set", "network.actor_kwargs={hidden_sizes: [32, 32]}",
            "--set", "network.critic_kwargs={hidden_sizes: [32, 32]}"]


def _cli(*args, timeout=240, check=True):
    env = dict(os.environ, OMP_NUM_THREADS="1")  # the child picks its GL backend like the parent
    proc = subprocess.run([sys.executable, "-m", "torchrl_mmppo", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)
    if check:
        assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def test_both_stages_write_every_artefact(smoke_run):
    root = smoke_run
    assert (root / "config.yaml").is_file() and json.loads((root / "run.json").read_text())["stages"] == [1, 2]
    for stage in (1, 2):
        d = root / f"stage{stage}"
        ckpts = CheckpointManager(d / "checkpoints").list()
        assert ckpts and CheckpointManager.load(ckpts[-1])["iteration"] == 2
        rows = read_metrics(d / "metrics.csv")
        assert [r["iteration"] for r in rows] == [0, 1]
        assert all(r["train/reward"] == r["train/reward"] for r in rows)
        assert (d / "csv" / "scalars" / "train" / "reward.csv").is_file()
        assert list((d / "tensorboard").rglob("events.out.tfevents.*"))
        ev = json.loads((d / "eval.json").read_text())
        assert set(ev["summary"]) == {"success_rate", "joint_error_rad", "mpjpe_mm", "mpjpe_local_mm", "episode_steps"}
    rows2 = read_metrics(root / "stage2" / "metrics.csv")
    assert all("schedule/rho" in r and "schedule/lambda_I" in r and "loss/dagger" in r for r in rows2)
    for panel in ("reward", "return", "tracking_error", "success", "losses", "lr", "teacher"):
        assert (root / "plots" / f"{panel}.png").stat().st_size > 1000, panel
    report = (root / "report.md").read_text()
    assert "## Final numbers" in report and "eval success_rate" in report and "plots/teacher.png" in report
    from torchrl_mmppo.envs.render import gl_backend_error

    reason = gl_backend_error()
    if reason is not None:
        assert "rendering skipped" in report
        pytest.skip(f"film strip not rendered here: {reason}")
    assert (root / "media" / "filmstrip_stage2.png").stat().st_size > 1000
    assert "media/filmstrip_stage2.png" in report


def test_eval_metrics_are_consistent_and_deterministic(smoke_run):
    """eval: same numbers twice (deterministic actions, fixed starts); per clip, success <=> survived the episode."""
    from torchrl_mmppo.training.evaluate import evaluate_checkpoint

    ckpt = CheckpointManager(smoke_run / "stage1" / "checkpoints").latest()
    a = evaluate_checkpoint(ckpt, episodes=2, max_steps=15)
    b = evaluate_checkpoint(ckpt, episodes=2, max_steps=15)
    assert a["per_clip"] == b["per_clip"] and a["deterministic"]
    assert len(a["per_clip"]) == 36
    for clip, m in a["per_clip"].items():
        assert m["success_rate"] in (0.0, 1.0), clip  # both episodes of a clip start at its first frame
        assert 1 <= m["episode_steps"] <= 15
        assert (m["episode_steps"] == 15) == (m["success_rate"] == 1.0), clip  # clips are longer than 15 steps
        assert 0 <= m["joint_error_rad"] < 3.2 and m["mpjpe_mm"] >= 0 and m["mpjpe_local_mm"] >= 0
    s = a["summary"]
    assert s["success_rate"] == pytest.approx(sum(m["success_rate"] for m in a["per_clip"].values()) / 36)


def test_cli_eval_writes_eval_json(smoke_run, capsys):
    from torchrl_mmppo.__main__ import main

    (smoke_run / "stage2" / "eval.json").unlink()
    assert main(["eval", str(smoke_run), "--episodes", "1", "--max-steps", "5"]) == 0
    assert (smoke_run / "stage2" / "eval.json").is_file() and "success_rate" in capsys.readouterr().out


@pytest.mark.parametrize(
    "args, message",
    [
        (["--stage", "2", "--preset", "smoke"], "--stage 2 needs --init-from RUN"),
        (["--stage", "2", "--init-from", "{tmp}/missing"], "does not exist"),
        (["--stage", "2", "--init-from", "{tmp}"], "no stage-1 checkpoint found"),
        (["--preset", "smoke", "--set", "ppo.clip_epsilon=2"], "stage1.ppo.clip_epsilon=2.0: must be in (0, 1)"),
        (["--preset", "tiny"], "preset='tiny': must be one of ['quickstart', 'smoke']"),
        (["--resume", "{tmp}"], "no config.yaml"),
    ],
)
def test_cli_errors_are_clear(tmp_path, capsys, args, message):
    from torchrl_mmppo.__main__ import main

    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    assert main(["train", "--out", str(tmp_path / "r"), *args]) == 2
    assert message in capsys.readouterr().err


def test_kill_9_then_resume_matches_uninterrupted(tmp_path):
    """A stage-1 run killed with SIGKILL after its first checkpoint, resumed with --resume, ends with
    exactly the parameters of the same run left alone."""
    common = ["train", "--stage", "1", "--preset", "smoke", *TINY_CLI, "--set", "iterations=4",
              "--set", "run.checkpoint_interval=1", "--set", "run.eval_episodes=0", "--set", "run.render=false"]
    _cli(*common, "--out", str(tmp_path / "straight"))
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "torchrl_mmppo", *common, "--out", str(tmp_path / "killed")],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpts = CheckpointManager(tmp_path / "killed" / "stage1" / "checkpoints")
    deadline = time.time() + 180
    while not ckpts.list() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = CheckpointManager.load(ckpts.latest())["iteration"]
    _cli("train", "--resume", str(tmp_path / "killed"))
    a = CheckpointManager(tmp_path / "straight" / "stage1" / "checkpoints").load_latest()
    b = ckpts.load_latest()
    assert a["iteration"] == b["iteration"] == 4, done
    for key in ("actor", "critic"):
        assert all(torch.equal(a[key][k], b[key][k]) for k in a[key]), key
    assert (tmp_path / "killed" / "report.md").is_file()


@pytest.mark.skipif(not (Path(sys.executable).parent / "torchrun").exists(), reason="torchrun not installed")
def test_torchrun_two_ranks_keep_parameters_identical(tmp_path):
    """torchrun --nproc_per_node=2 (gloo): both stages, with the DAgger, AMP and RND optimisers in stage 2;
    every trained parameter (actor, critic, LoRA, discriminator, RND predictor) stays bit-identical across
    ranks although each rank collects its own data, and only rank 0 writes."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cmd = [str(Path(sys.executable).parent / "torchrun"), "--nproc_per_node=2", f"--master_port={port}",
           "-m", "torchrl_mmppo", "train", "--preset", "smoke", *TINY_CLI, "--set", "iterations=2",
           "--set", "stage2.amp.enabled=true", "--set", "stage2.amp.hidden_sizes=[16]",
           "--set", "stage2.rnd.enabled=true", "--set", "stage2.teacher.teacher_apply_interval=1",
           "--set", "run.eval_episodes=0", "--set", "run.render=false", "--out", str(tmp_path / "dist")]
    proc = subprocess.run(cmd, cwd=ROOT, env=dict(os.environ, OMP_NUM_THREADS="1"), capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for stage in (1, 2):
        rows = read_metrics(tmp_path / "dist" / f"stage{stage}" / "metrics.csv")
        assert rows[-1]["dist/max_param_divergence"] == 0.0
    assert all("loss/discriminator" in r and "loss/rnd" in r and "loss/dagger" in r for r in rows)
    assert json.loads((tmp_path / "dist" / "run.json").read_text())["world_size"] == 2
    ckpt = CheckpointManager(tmp_path / "dist" / "stage2" / "checkpoints").load_latest()
    assert len(ckpt["rng"]) == 2 and ckpt["rng"][0]["torch"].ne(ckpt["rng"][1]["torch"]).any()  # per-rank seeds
    assert ckpt["frames"] == 2 * 2 * 4 * 8  # iterations * ranks * envs * steps
