"""What a config needs from the data and the machine is checked before the run folder is written (issue 33):
unknown clip ids, every clip held out, clips too short for ``env.ref_steps``, unknown env arguments,
``run.device=cuda`` without a GPU. Each is one line on the CLI (exit 2), the folder stays absent, and
the corrected retry on the same ``--out`` trains."""
from __future__ import annotations

import pytest
import torch

from torchrl_mmppo.training.config import ConfigError, make_config
from torchrl_mmppo.training.preflight import check_run_inputs

from .conftest import TINY

FAST = TINY + ["run.checkpoint_interval=1", "run.eval_episodes=0", "run.render=false", "iterations=1"]


def _cli(capsys, *argv) -> tuple[int, str]:
    from torchrl_mmppo.__main__ import main

    rc = main(list(argv))
    return rc, capsys.readouterr().err.strip()


def _every_clip() -> list[str]:
    from torchrl_mmppo.envs import MotionLibrary

    return list(MotionLibrary().clip_ids)


def test_unknown_clip_id_writes_nothing_and_the_retry_trains(tmp_path, capsys):
    """Before: a KeyError traceback after config.yaml and run.json were written, so the corrected retry on
    the same --out was refused as "already holds a run"."""
    out = tmp_path / "run"
    args = ["train", "--preset", "smoke", "--stage", "1", "--out", str(out)] + [a for kv in FAST for a in ("--set", kv)]
    rc, err = _cli(capsys, *args, "--set", "env.eval_clips=[CMU_999_99]")
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert "stage1.env.eval_clips=['CMU_999_99']: unknown clip id(s) ['CMU_999_99']" in err
    assert "python -m torchrl_mmppo clips" in err
    assert not out.exists()
    rc, err = _cli(capsys, *args, "--set", "env.eval_clips=[CMU_016_22]")
    assert rc == 0, err
    assert (out / "report.md").is_file()


@pytest.mark.parametrize("key", ["env.clips", "stage2.env.clips"])
def test_unknown_training_clip_is_named_by_its_key(key):
    stage = "stage2" if key.startswith("stage2") else "stage1"
    with pytest.raises(ConfigError, match=rf"^{stage}\.env\.clips=\['CMU_016_22', 'NOPE'\]: unknown clip id\(s\) \['NOPE'\]"):
        check_run_inputs(make_config("smoke", overrides=[f"{key}=[CMU_016_22,NOPE]"]), [1, 2])


def test_every_clip_held_out_is_a_config_error(tmp_path, capsys):
    """Before: ValueError: a MotionLibrary needs at least one clip, as a traceback, and a leftover folder
    (docs/data.md promises a ConfigError)."""
    out = tmp_path / "run"
    every = ",".join(_every_clip())
    rc, err = _cli(capsys, "train", "--preset", "smoke", "--out", str(out), "--set", f"env.eval_clips=[{every}]")
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert "stage1.env.eval_clips holds out every bundled clip (36 clips), leaving none to train on" in err
    assert not out.exists()


@pytest.mark.parametrize("override, message", [
    ("env.clips=[CMU_016_22,CMU_016_22]", r"stage1\.env\.clips=\['CMU_016_22', 'CMU_016_22'\]: \['CMU_016_22'\] appear more than once"),
    ("env.clips=[]", r"stage1\.env\.clips=\[\]: name at least one clip"),
    ("env.ref_steps=2000", r"stage1\.env\.ref_steps=2000: no training clip is longer than ref_steps \+ min_steps = 2010"),
    ("env.kwargs={bogus: 1}", r"stage1\.env\.kwargs=\{'bogus': 1\}: the env takes no argument\(s\) \['bogus'\]"),
])
def test_data_dependent_values_are_checked(override, message):
    """Before: each passed validation, then failed while the stage was built (after the folder was written)."""
    with pytest.raises(ConfigError, match=message):
        check_run_inputs(make_config("smoke", overrides=[override]), [1, 2])


def test_only_the_stages_that_train_are_checked():
    cfg = make_config("smoke", overrides=["stage1.env.ref_steps=2000"])
    check_run_inputs(cfg, [2])
    with pytest.raises(ConfigError, match=r"stage1\.env\.ref_steps=2000"):
        check_run_inputs(cfg, [1, 2])


@pytest.mark.parametrize("backend", ["mujoco", "warp"])
def test_cuda_without_a_gpu_names_the_fix(tmp_path, capsys, monkeypatch, backend):
    """Before: RuntimeError: run.device='cuda' but CUDA is not available, as a traceback."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    out = tmp_path / "run"
    rc, err = _cli(capsys, "train", "--preset", "smoke", "--out", str(out), "--set", "run.device=cuda",
                   "--set", f"env.backend={backend}")
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert "run.device='cuda': torch sees no CUDA GPU" in err and "run.device=cpu" in err and "run.device=auto" in err
    assert not out.exists()


def test_resume_checks_the_new_values_before_writing(tmp_path):
    from torchrl_mmppo.training import train_run

    root = tmp_path / "run"
    train_run(preset="smoke", stage=1, out=root, overrides=FAST)
    before = {name: (root / name).read_bytes() for name in ("config.yaml", "run.json")}
    with pytest.raises(ConfigError, match=r"stage1\.env\.eval_clips=\['NOPE'\]: unknown clip id"):
        train_run(resume=root, overrides=["stage1.env.eval_clips=[NOPE]"])
    assert {name: (root / name).read_bytes() for name in before} == before
