"""End to end: both stages through the CLI's code path produce every artefact; eval; CLI errors."""
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from torchrl_mmppo.training.checkpoint import CheckpointManager
from torchrl_mmppo.training.evaluate import METRICS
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
        assert all(math.isfinite(r["train/reward"]) for r in rows)
        assert (d / "csv" / "scalars" / "train" / "reward.csv").is_file()
        assert list((d / "tensorboard").rglob("events.out.tfevents.*"))
        ev = json.loads((d / "eval.json").read_text())
        assert set(METRICS) == set(ev["overall"]) == set(ev["baseline"]["overall"])
        assert len(ev["per_clip"]) == 36 and ev["max_steps"] == 20
    rows2 = read_metrics(root / "stage2" / "metrics.csv")
    assert all("schedule/rho" in r and "schedule/lambda_I" in r and "loss/dagger" in r for r in rows2)
    for panel in ("reward", "return", "tracking_error", "success", "losses", "lr", "kl", "teacher"):
        assert (root / "plots" / f"{panel}.png").stat().st_size > 1000, panel
    report = (root / "report.md").read_text()
    for part in ("## What happened", "zero-residual control", "**Training success**", "## Training, per stage",
                 "learning rate used", "KL to the behaviour policy", "KL after the update", "rho (DAgger target mix)", "| CMU_016_22 | train |",
                 "stage 2 control", "plots/teacher.png", "plots/lr.png"):
        assert part in report, part
    from torchrl_mmppo.envs.render import gl_backend_error

    reason = gl_backend_error()
    if reason is not None:
        assert "rendering skipped" in report
        pytest.skip(f"film strip not rendered here: {reason}")
    assert (root / "media" / "filmstrip_stage2.png").stat().st_size > 1000
    assert "media/filmstrip_stage2.png" in report and "clip CMU_016_22" in report
    # the caption quotes the evaluated episode of that clip (20-step eval cap in this run: 0.60 s)
    assert "(this episode was cut by run.eval_max_steps at 0.60 s of a possible 2.31 s)" in report


def test_run_announces_its_folder_stages_evaluation_and_rendering(smoke_run):
    from tests.training.conftest import RUN_LOG

    assert RUN_LOG[0] == f"run folder: {smoke_run}"
    assert RUN_LOG[1].startswith("  stage 1 (fixed base, PPO): ") and "2 iterations x 32 frames" in RUN_LOG[1] and RUN_LOG[1].endswith("every bundled clip")
    assert RUN_LOG[2].startswith("  stage 2 (floating base, DAgger-MMPPO): ")
    assert any(m.startswith("evaluating the stage 2") for m in RUN_LOG)
    assert any(m.startswith("rendering the stage 2") for m in RUN_LOG)


def test_report_numbers_match_eval_json(smoke_run):
    """The report's words and tables quote eval.json (policy and control), rounded."""
    ev = json.loads((smoke_run / "stage2" / "eval.json").read_text())
    report = (smoke_run / "report.md").read_text()
    o, b = ev["overall"], ev["baseline"]["overall"]
    assert f"stayed up {o['episode_s']:.2f} s of a possible {o['full_episode_s']:.2f} s" in report
    assert f"reached {b['success_rate']:.2f} and stayed up {b['episode_s']:.2f} s" in report
    m = ev["per_clip"]["CMU_016_22"]
    assert f"| CMU_016_22 | train | {m['success_rate']:.2f} | {m['episode_s']:.2f} / {m['full_episode_s']:.2f}" in report


def test_cli_eval_prints_a_rounded_table_and_never_replaces_the_reports_eval_json(smoke_run, capsys, tmp_path):
    from torchrl_mmppo.__main__ import main

    official = (smoke_run / "stage2" / "eval.json").read_text()
    out = tmp_path / "e.json"
    assert main(["eval", str(smoke_run), "--clips", "CMU_016_27", "CMU_016_22", "--episodes", "1",
                 "--max-steps", "5", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    ev = json.loads(out.read_text())
    assert list(ev["per_clip"]) == ["CMU_016_27", "CMU_016_22"] and ev["max_steps"] == 5 and ev["stage"] == 2
    assert "CMU_016_27" in text and "control" in text and f"eval: {out}" in text
    assert not re.search(r"\d\.\d{6,}", text), text  # rounded, not 17 digits
    row = next(line for line in text.splitlines() if line.startswith("overall"))
    assert f"{ev['overall']['mpjpe_mm']:.1f}" in row
    assert main(["eval", str(smoke_run), "--clips", "CMU_016_27", "--episodes", "1", "--max-steps", "2",
                 "--json", str(out), "--no-baseline"]) == 0
    assert f"(replaced {out})" in capsys.readouterr().out and "baseline" not in json.loads(out.read_text())
    assert main(["eval", str(smoke_run), "--stage", "1", "--clips", "CMU_016_27", "--episodes", "1",
                 "--max-steps", "2"]) == 0
    written = sorted((smoke_run / "eval").glob("stage1_*.json"))
    assert len(written) == 1 and json.loads(written[0].read_text())["stage"] == 1
    assert (smoke_run / "stage2" / "eval.json").read_text() == official


@pytest.mark.parametrize("args, message", [
    (["eval", "{run}", "--max-steps", "-5"], "--max-steps must be an integer >= 1"),
    (["eval", "{run}", "--episodes", "0"], "--episodes must be an integer >= 1"),
    (["eval", "{run}", "--episodes", "-1"], "--episodes must be an integer >= 1, got -1"),
    (["eval", "{run}", "--clips", "CMU_999_99"], "unknown clip id(s) ['CMU_999_99']"),
    (["eval", "{run}", "--json", "{run}"], "is a folder"),
    (["eval", "{run}/nope"], "is not a run folder"),
    (["render", "{run}", "--steps", "-1"], "--steps must be an integer >= 1, got -1"),
    (["render", "{run}", "--steps", "0"], "--steps must be an integer >= 1, got 0"),
    (["render", "{run}", "--clip", "CMU_999_99"], "unknown clip id(s) ['CMU_999_99']"),
    (["render", "{run}", "--out", "{run}/media"], "holds the film strips report.md shows"),
])
def test_cli_eval_and_render_options_are_checked(smoke_run, capsys, args, message):
    from torchrl_mmppo.__main__ import main

    before = {p: p.stat().st_mtime_ns for p in smoke_run.rglob("*") if p.is_file()}
    assert main([a.replace("{run}", str(smoke_run)) for a in args]) == 2
    assert message in capsys.readouterr().err
    assert {p: p.stat().st_mtime_ns for p in smoke_run.rglob("*") if p.is_file() and p in before} == before


def test_cli_render_writes_next_to_the_report_media_and_says_what_it_replaced(smoke_run, capsys):
    from torchrl_mmppo.__main__ import main
    from torchrl_mmppo.envs.render import gl_backend_error

    if gl_backend_error() is not None:
        pytest.skip(gl_backend_error())
    media = {p: p.read_bytes() for p in (smoke_run / "media").iterdir()}
    args = ["render", str(smoke_run), "--clip", "CMU_016_27", "--stage", "1", "--steps", "3"]
    assert main(args) == 0
    first = capsys.readouterr().out
    strip = smoke_run / "renders" / "filmstrip_stage1_CMU_016_27.png"
    assert f"wrote {strip}" in first and "replaced" not in first
    assert main(args) == 0
    assert f"replaced {strip}" in capsys.readouterr().out
    assert {p: p.read_bytes() for p in (smoke_run / "media").iterdir()} == media


def test_cli_help_and_clips(capsys):
    from torchrl_mmppo.__main__ import build_parser, main

    for argv in ([], ["train"], ["eval"], ["render"]):
        with pytest.raises(SystemExit):
            build_parser().parse_args([*argv, "--help"])
        text = capsys.readouterr().out
        assert "``" not in text, argv
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "--help"])
    assert "env.eval_clips" in capsys.readouterr().out
    assert main(["clips"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[1].split() == ["CMU_016_22", "83", "2.46"] and lines[-1].startswith("36 clips, 4409 frames")


@pytest.mark.parametrize(
    "args, message",
    [
        (["--stage", "2", "--preset", "smoke"], "--stage 2 needs --init-from RUN"),
        (["--stage", "2", "--init-from", "{tmp}/missing"], "does not exist"),
        (["--stage", "2", "--init-from", "{tmp}"], "no stage-1 checkpoint found"),
        (["--preset", "smoke", "--set", "ppo.clip_epsilon=2"], "stage1.ppo.clip_epsilon=2.0: must be in (0, 1)"),
        (["--preset", "tiny"], "preset='tiny': must be one of ['clips36', 'quickstart', 'smoke', 'walk']"),
        (["--resume", "{tmp}"], "run.json' does not exist"),
        (["--resume", "{tmp}/missing"], "does not exist"),
        (["--resume", "{tmp}", "--out", "{tmp}/r"], "drop --out"),
    ],
)
def test_cli_errors_are_clear(tmp_path, capsys, args, message):
    from torchrl_mmppo.__main__ import main

    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    out = [] if "--resume" in args else ["--out", str(tmp_path / "r")]
    assert main(["train", *out, *args]) == 2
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
    assert proc.poll() is None, "the run ended before the kill: nothing would be tested"
    proc.send_signal(signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL
    done = CheckpointManager.load(ckpts.latest())["iteration"]
    assert 1 <= done < 4, f"the kill must land mid-run (after the first checkpoint, before the last): {done}"
    assert not (tmp_path / "killed" / "report.md").exists()  # the killed run never finished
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


def test_run_stages_from_the_config_train_stage2_alone(tmp_path):
    """``run.stages=[2]`` with the teacher off (the ``walk`` preset's plan): PPO from scratch, no stage 1."""
    from tests.training.conftest import TINY
    from torchrl_mmppo.training import train_run

    root = tmp_path / "run"
    report = train_run(preset="walk", out=root, overrides=TINY + [
        "iterations=1", "run.eval_episodes=1", "run.render=false", "env.clips=[CMU_016_22]"])
    assert report == root / "report.md" and report.exists()
    assert (root / "stage2" / "checkpoints").is_dir() and not (root / "stage1").exists()
    assert json.loads((root / "run.json").read_text())["stages"] == [2]
