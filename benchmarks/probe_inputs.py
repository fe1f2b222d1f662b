"""Probe: bad inputs and faults, tried as a careful user would, each classified by what the user gets.

Every case is one bad input (a config value, a CLI option, a library argument, a damaged file) or
one fault (a crash during a write, a dead process's lock, a live one, a diverging learning rate).
Its outcome is one of

* ``clear``: an error (or a warning) of the library's own kind whose message contains the words
  the case expects (the key, file, field or value at fault);
* ``works``: the input is legitimate or recoverable and the result is right (e.g. an empty
  ``config.yaml`` recovered from the checkpoint, ``critic_coeff=0`` training the actor only);
* ``unclear``: an error that does not name the problem (a traceback, a message without the words);
* ``silent``: accepted without a word although it is wrong.

Run ``python benchmarks/probe_inputs.py --json benchmarks/results/probe_inputs.json`` (about two
minutes on 2 cores: the faults need a few tiny training runs). It prints one line per case and the
totals per category. Not part of the test suite; the behaviours it probes each have a regression
test under ``tests/``.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import time
import traceback
import warnings
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import format_table, machine_info, report  # noqa: E402

TINY = ["run.progress=false", "run.num_threads=1", "run.update_threads=1", "iterations=2", "env.num_envs=4",
        "ppo.steps_per_env=8", "ppo.num_epochs=1", "ppo.num_minibatches=2",
        "network.actor_kwargs={hidden_sizes: [16, 16]}", "network.critic_kwargs={hidden_sizes: [16, 16]}",
        "run.checkpoint_interval=1", "run.eval_episodes=0", "run.render=false"]


class CLIError(Exception):
    """The CLI exited with status 2 and this message (the user-facing error)."""


class Traceback(Exception):
    """An exception escaped the CLI: the user sees a traceback."""


@dataclass
class Case:
    category: str
    name: str
    run: Callable[[], object]
    expect: tuple[str, ...] = ()
    works: bool = False


def cli(*args: str) -> str:
    from torchrl_mmppo.__main__ import main

    err, out = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            rc = main(list(args))
    except SystemExit as exit_:  # argparse
        rc = exit_.code
    except Exception as e:  # noqa: BLE001
        raise Traceback(f"{type(e).__name__}: {e}") from e
    if rc not in (0, None):
        raise CLIError(err.getvalue().strip())
    return out.getvalue()


def classify(case: Case) -> tuple[str, str]:
    from torchrl_mmppo.training.checkpoint import CheckpointError
    from torchrl_mmppo.training.config import ConfigError
    from torchrl_mmppo.training.trainer import RunError

    own = (ConfigError, RunError, CheckpointError, CLIError, ValueError, KeyError, TypeError)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            result = case.run()
        except Traceback as e:
            return "unclear", f"traceback: {e}"[:300]
        except Exception as e:  # noqa: BLE001
            message = f"{type(e).__name__}: {e}"
            if case.works:
                return "unclear", f"should have worked: {message}"[:300]
            named = all(word in str(e) for word in case.expect)
            return ("clear" if isinstance(e, own) and named else "unclear"), message[:300]
    if case.works:
        ok = result is not False
        return ("works" if ok else "silent"), "ok" if ok else "wrong result"
    for w in caught:
        if issubclass(w.category, (RuntimeWarning, UserWarning)) and all(word in str(w.message) for word in case.expect):
            return "clear", f"warning: {w.message}"[:300]
    return "silent", "accepted without an error"


# ----------------------------------------------------------------------------------------------- cases
def config_cases() -> list[Case]:
    """Every numeric field of every section with nan / inf / -1 / a string, through --set."""
    from torchrl_mmppo.training.config import TrainConfig, make_config

    cfg = TrainConfig()
    sections = {"run": cfg.run, "stage1.env": cfg.stage1.env, "stage1.ppo": cfg.stage1.ppo,
                "stage2.teacher": cfg.stage2.teacher, "stage2.amp": cfg.stage2.amp, "stage2.rnd": cfg.stage2.rnd,
                "stage2.symmetry": cfg.stage2.symmetry}
    valid_negative = {"run.seed"}  # any integer is a seed
    cases = []
    for prefix, section in sections.items():
        for f in dataclasses.fields(section):
            value = getattr(section, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                continue
            key = f"{prefix}.{f.name}"
            bad = ["nan", "inf", "-1", "abc"] if isinstance(value, float) else ["-1", "2.5", "abc"]
            for v in bad:
                works = key in valid_negative and v == "-1"
                cases.append(Case("config --set", f"{key}={v}",
                                  lambda k=key, v=v: make_config("smoke", overrides=[f"{k}={v}"]),
                                  expect=(key,), works=works))
    return cases


def cli_cases(tmp: Path, base_run: Path) -> list[Case]:
    from torchrl_mmppo.training.checkpoint import CheckpointManager

    bad_yaml = tmp / "bad.yaml"
    bad_yaml.write_text("ppo:\n  lr: 3e-4\n   gamma: 0.9\n")
    list_yaml = tmp / "list.yaml"
    list_yaml.write_text("- a\n- b\n")
    unknown_yaml = tmp / "unknown.yaml"
    unknown_yaml.write_text("ppo:\n  learning_rate: 3e-4\n")
    stage2_ckpt = tmp / "fake" / "stage2" / "checkpoints"
    state = CheckpointManager(base_run / "stage1" / "checkpoints").load_latest()
    state["stage"] = 2
    CheckpointManager(stage2_ckpt).save(state, 2)
    a_file = tmp / "a_file"
    a_file.write_text("x")
    out = str(tmp / "never")
    t = ["train", "--preset", "smoke", "--out", out]
    return [
        Case("cli", "--config <a directory>", lambda: cli(*t, "--config", str(tmp)), ("is a directory",)),
        Case("cli", "--config <malformed YAML>", lambda: cli(*t, "--config", str(bad_yaml)), (str(bad_yaml), "line 3")),
        Case("cli", "--config <missing file>", lambda: cli(*t, "--config", str(tmp / "nope.yaml")), ("does not exist",)),
        Case("cli", "--config <a YAML list>", lambda: cli(*t, "--config", str(list_yaml)), ("expected a mapping",)),
        Case("cli", "--config <unknown key>", lambda: cli(*t, "--config", str(unknown_yaml)), ("learning_rate",)),
        Case("cli", "--set without =", lambda: cli(*t, "--set", "ppo.lr"), ("key=value",)),
        Case("cli", "--set unknown key", lambda: cli(*t, "--set", "ppo.lrr=1"), ("lrr",)),
        Case("cli", "--set a section", lambda: cli(*t, "--set", "ppo=1"), ("section",)),
        Case("cli", "--set malformed YAML value", lambda: cli(*t, "--set", "ppo.lr={a: ["), ("stage1.ppo.lr",)),
        Case("cli", "--set ppo.reward_scale=inf", lambda: cli(*t, "--set", "ppo.reward_scale=inf"), ("reward_scale",)),
        Case("cli", "--set env.reward_weights unknown term", lambda: cli(*t, "--set", "env.reward_weights={bogus: 1}"),
             ("bogus",)),
        Case("cli", "--preset tiny", lambda: cli("train", "--preset", "tiny", "--out", out), ("preset",)),
        Case("cli", "--precision fp16", lambda: cli(*t, "--precision", "fp16"), ("fp16",)),
        Case("cli", "--stage 3", lambda: cli(*t, "--stage", "3"), ("--stage",)),
        Case("cli", "--stage 2 without --init-from", lambda: cli(*t, "--stage", "2"), ("--init-from",)),
        Case("cli", "--init-from <missing>", lambda: cli(*t, "--stage", "2", "--init-from", str(tmp / "nope")),
             ("does not exist",)),
        Case("cli", "--init-from <folder without checkpoints>", lambda: cli(*t, "--stage", "2", "--init-from", str(tmp)),
             ("no stage-1 checkpoint",)),
        Case("cli", "--init-from <a stage-2 checkpoint>",
             lambda: cli(*t, "--stage", "2", "--init-from", str(stage2_ckpt.parent)), ("stage-2 checkpoint",)),
        Case("cli", "--init-from with both stages", lambda: cli(*t, "--init-from", str(base_run)), ("--stage 2",)),
        Case("cli", "--out <a file>", lambda: cli("train", "--preset", "smoke", "--out", str(a_file)), ("is a file",)),
        Case("cli", "--resume <missing>", lambda: cli("train", "--resume", str(tmp / "nope")), ("does not exist",)),
        Case("cli", "--resume <not a run folder>", lambda: cli("train", "--resume", str(tmp)), ("run.json",)),
        Case("cli", "--resume with --out", lambda: cli("train", "--resume", str(base_run), "--out", out), ("--out",)),
        Case("cli", "--resume with --stage", lambda: cli("train", "--resume", str(base_run), "--stage", "1"), ("--stage",)),
        Case("cli", "--resume with --preset", lambda: cli("train", "--resume", str(base_run), "--preset", "smoke"),
             ("--preset",)),
        Case("cli", "--resume with --overwrite", lambda: cli("train", "--resume", str(base_run), "--overwrite"),
             ("--overwrite",)),
        Case("cli", "--resume with --init-from", lambda: cli("train", "--resume", str(base_run), "--init-from", out),
             ("--init-from",)),
    ]


def _copy(base_run: Path, tmp: Path, name: str) -> Path:
    root = tmp / name
    shutil.copytree(base_run, root)
    return root


def _unchanged(root: Path, before: dict) -> bool:
    return all((root / k).read_bytes() == v for k, v in before.items())


def _files(root: Path) -> dict:
    return {k: (root / k).read_bytes() for k in ("config.yaml", "run.json")}


def run_folder_cases(tmp: Path, base_run: Path) -> list[Case]:
    from torchrl_mmppo.training import train_run
    from torchrl_mmppo.training.checkpoint import CheckpointManager
    from torchrl_mmppo.training.config import load_config, make_config, save_config

    def resume(root, *overrides):
        return train_run(resume=root, overrides=list(overrides))

    def empty_config():
        root = _copy(base_run, tmp, "empty_cfg")
        (root / "config.yaml").write_text("")
        resume(root)
        return load_config(root / "config.yaml").preset == "smoke"

    def truncated_config():
        root = _copy(base_run, tmp, "trunc_cfg")
        text = (root / "config.yaml").read_text()
        (root / "config.yaml").write_text(text[: len(text) // 2].rsplit("\n", 1)[0] + "\n")
        resume(root)
        return load_config(root / "config.yaml").stage2.env.num_envs == 4

    def edited_config():
        root = _copy(base_run, tmp, "edited_cfg")
        (root / "config.yaml").write_text((root / "config.yaml").read_text().replace("seed: 0", "seed: 7"))
        resume(root)

    def existing(half: bool, seed="7"):
        root = _copy(base_run, tmp, f"existing{half}")
        if half:
            CheckpointManager(root / "stage1" / "checkpoints").list()[-1].unlink()
        train_run(preset="smoke", stage=1, out=root, overrides=TINY + [f"run.seed={seed}"])

    def overwrite():
        root = _copy(base_run, tmp, "overwrite")
        train_run(preset="smoke", stage=1, out=root, overwrite=True, overrides=TINY + ["run.seed=7", "iterations=1"])
        return CheckpointManager(root / "stage1" / "checkpoints").load_latest()["config"]["run"]["seed"] == 7

    def failed_override_then_plain():
        root = _copy(base_run, tmp, "failed_override")
        before = _files(root)
        try:
            resume(root, "env.num_envs=8")
        except Exception as err:  # noqa: BLE001
            if not _unchanged(root, before) or "--init-from" in str(err).split("Nothing")[0]:
                raise AssertionError(f"wrote the folder or blamed --init-from: {err}") from err
            resume(root)
            raise
        return None

    def seed_override_recorded():
        root = _copy(base_run, tmp, "seed_override")
        resume(root, "run.seed=5", "iterations=3")
        history = json.loads((root / "run.json").read_text())["history"]
        return history and history[-1]["changes"].get("run.seed") == [0, 5]

    def frozen(key_value):
        root = _copy(base_run, tmp, "frozen_" + key_value.split("=")[0].replace(".", "_"))
        resume(root, key_value)

    def live_lock():
        root = _copy(base_run, tmp, "live_lock")
        proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
        try:
            (root / "run.lock").write_text(json.dumps({"pid": proc.pid, "host": os.uname().nodename, "started": "x"}))
            resume(root, "iterations=3")
        finally:
            proc.kill()
            proc.wait()

    def stale_lock():
        root = _copy(base_run, tmp, "stale_lock")
        proc = subprocess.Popen([sys.executable, "-c", "pass"])
        proc.wait()
        (root / "run.lock").write_text(json.dumps({"pid": proc.pid, "host": os.uname().nodename, "started": "x"}))
        resume(root, "iterations=3")
        return not (root / "run.lock").exists()

    def run_json(content):
        def f():
            root = _copy(base_run, tmp, f"runjson{abs(hash(content))}")
            (root / "run.json").write_text(content)
            resume(root)
        return f

    def truncated_checkpoint():
        root = _copy(base_run, tmp, "trunc_ckpt")
        latest = CheckpointManager(root / "stage1" / "checkpoints").latest()
        latest.write_bytes(latest.read_bytes()[:1000])
        resume(root, "iterations=3")

    def wrong_stage_checkpoint():
        root = _copy(base_run, tmp, "wrong_stage")
        mgr = CheckpointManager(root / "stage1" / "checkpoints")
        state = mgr.load_latest()
        state["stage"] = 2
        mgr.save(state, 2)
        resume(root, "iterations=3")

    def crash_during_config_write():
        path = tmp / "crash" / "config.yaml"
        path.parent.mkdir()
        save_config(make_config("smoke"), path)
        before = path.read_bytes()
        real = os.fsync

        def crash(fd):
            raise OSError("simulated crash before the data reached the disk")

        os.fsync = crash
        try:
            try:
                save_config(make_config("smoke", overrides=["run.seed=7"]), path)
            except OSError:
                pass
        finally:
            os.fsync = real
        return path.read_bytes() == before and [p.name for p in path.parent.iterdir()] == ["config.yaml"]

    def divergence():
        root = tmp / "diverge"
        train_run(preset="smoke", stage=1, out=root, overrides=TINY + ["ppo.schedule=fixed"])
        good = CheckpointManager(root / "stage1" / "checkpoints").latest()
        try:
            resume(root, "iterations=4", "ppo.lr=1e6")
        finally:
            if CheckpointManager(root / "stage1" / "checkpoints").latest() != good:
                raise AssertionError("a diverged checkpoint replaced the good one")

    def critic_coeff_zero():
        root = tmp / "critic0"
        train_run(preset="smoke", stage=1, out=root, overrides=TINY + ["ppo.critic_coeff=0"])
        return CheckpointManager(root / "stage1" / "checkpoints").load_latest()["iteration"] == 2

    def lr_change_with_linear():
        root = tmp / "linear"
        train_run(preset="smoke", stage=1, out=root, overrides=TINY + ["ppo.schedule=linear", "iterations=1"])
        resume(root, "iterations=2", "ppo.lr=1e-4")

    return [
        Case("run folder", "empty config.yaml, --resume", empty_config, works=True),
        Case("run folder", "config.yaml cut in half, --resume", truncated_config, works=True),
        Case("run folder", "config.yaml edited by hand, --resume", edited_config, ("run.seed", "config.yaml 7")),
        Case("run folder", "train --out <finished run>", lambda: existing(False), ("already holds a run", "--resume")),
        Case("run folder", "train --out <half-finished run>", lambda: existing(True), ("already holds a run",)),
        Case("run folder", "train --out <run> --overwrite", overwrite, works=True),
        Case("run folder", "--resume --set env.num_envs=8, then plain --resume", failed_override_then_plain,
             ("env.num_envs", "cannot change on resume")),
        Case("run folder", "--resume --set run.seed=5 recorded", seed_override_recorded, works=True),
        Case("run folder", "--resume --set network hidden sizes",
             lambda: frozen("network.actor_kwargs={hidden_sizes: [8]}"), ("network.actor_kwargs",)),
        Case("run folder", "--resume --set ppo.schedule=cosine", lambda: frozen("ppo.schedule=cosine"),
             ("ppo.schedule",)),
        Case("run folder", "--resume --set env.history=2 (stage 1 started)",
             lambda: frozen("env.history=2"), ("env.history",)),
        Case("run folder", "--resume --set ppo.lr with a linear schedule", lr_change_with_linear, ("ppo.lr", "linear")),
        Case("run folder", "second --resume on a live run", live_lock, ("in use by process",)),
        Case("run folder", "lock left by a dead process", stale_lock, works=True),
        Case("run folder", "empty run.json", run_json(""), ("run.json", "empty")),
        Case("run folder", "garbage run.json", run_json("{not json"), ("run.json", "not valid JSON")),
        Case("run folder", "run.json without stages", run_json('{"init_from": null}'), ("run.json", "stages")),
        Case("run folder", "truncated latest checkpoint", truncated_checkpoint, ("corrupt or truncated", "ckpt_")),
        Case("run folder", "stage-2 checkpoint in stage1/checkpoints", wrong_stage_checkpoint, ("stage 2", "expected 1")),
        Case("fault", "crash while config.yaml is rewritten", crash_during_config_write, works=True),
        Case("fault", "diverging lr (ppo.lr=1e6) on resume", divergence, ("diverged at iteration 2", "learning rate")),
        Case("fault", "ppo.critic_coeff=0", critic_coeff_zero, works=True),
    ]


def library_cases(tmp: Path) -> list[Case]:
    import torch
    from tensordict import TensorDict
    from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
    from torch import nn
    from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator

    from torchrl_mmppo.envs.mirror import MirrorOperator, TermMirror
    from torchrl_mmppo.envs.motions import MotionLibrary, assets_dir, read_epmocap
    from torchrl_mmppo.modules import LoRALinear
    from torchrl_mmppo.objectives import DAggerLoRALoss, MMPPOLoss
    from torchrl_mmppo.transforms import SymmetryAugment

    def actor(keys=("loc", "scale"), out=None):
        net = nn.Sequential(nn.Linear(3, 2), AddStateIndependentNormalScale(2))
        kwargs = {} if out is None else {"out_keys": out}
        in_keys = list(keys) if out is None else {"loc": keys[0], "scale": keys[1]}
        return ProbabilisticActor(TensorDictModule(net, [("observation", "x")], list(keys)), in_keys=in_keys,
                                  distribution_class=IndependentNormal, return_log_prob=out is None, **kwargs)

    critic = ValueOperator(nn.Linear(3, 1), in_keys=[("observation", "x")])
    student = actor()

    def batch(**changes):
        b = 8
        td = TensorDict({("observation", "x"): torch.randn(b, 3), "action": torch.randn(b, 2),
                         "action_log_prob": torch.randn(b), "advantage": torch.randn(b, 1),
                         "value_target": torch.randn(b, 1), "state_value": torch.randn(b, 1),
                         ("dagger", "action"): torch.randn(b, 2), ("dagger", "loc"): torch.randn(b, 2)}, [b])
        for k, v in changes.items():
            td.set(tuple(k.split("__")) if "__" in k else k, v)
        return td

    def nan_at(shape):
        x = torch.randn(*shape)
        x[1] = float("nan")
        return x

    def loss(**kw):
        return MMPPOLoss(student, critic, **kw)

    def set_after(name, value, **kw):
        def f():
            obj = loss(**kw)
            setattr(obj, name, value)
        return f

    def forward(data, **kw):
        return lambda: loss(**kw)(data)

    op = MirrorOperator({"x": TermMirror.from_pairs(3, swap=[(0, 1)])}, action=TermMirror([1, 0], [1, -1]),
                        privileged={"h": TermMirror.identity(1)})

    def sym_batch(drop=None, rename=None):
        td = TensorDict({("observation", "x"): torch.randn(4, 3), ("privileged", "h"): torch.randn(4, 1),
                         "action": torch.randn(4, 2), "loc": torch.randn(4, 2)}, [4])
        if drop:
            td = td.exclude(drop)
        if rename:
            td.rename_key_(*rename)
        return td

    clip = read_epmocap(os.path.join(assets_dir(), "mocap_2020.bin"))[0]

    def motion(field, frame, col, change=None, value=None):
        def f():
            fields = {k: v.copy() for k, v in clip.fields.items()}
            if value is not None:
                fields[field][frame, col] = value
            else:
                fields[field][frame, col] += change
            path = tmp / f"m_{field}_{frame}.bin"
            _write_epmocap(path, [(clip.name, clip.dt, fields)])
            MotionLibrary.from_file(path)
        return f

    def motion_bytes(mutate, name):
        def f():
            raw = bytearray(Path(assets_dir(), "mocap_2020.bin").read_bytes())
            path = tmp / name
            path.write_bytes(mutate(raw))
            MotionLibrary.from_file(path)
        return f

    def missing_field():
        fields = {k: v for k, v in clip.fields.items() if k != "appendages"}
        path = tmp / "missing_field.bin"
        _write_epmocap(path, [(clip.name, clip.dt, fields)])
        MotionLibrary.from_file(path)

    dagger_net = actor((("dagger", "loc"), ("dagger", "scale")), out=[("dagger", "action")])
    return [
        Case("library", "MMPPOLoss(clip_epsilon=-0.2)", lambda: loss(clip_epsilon=-0.2), ("clip_epsilon",)),
        Case("library", "MMPPOLoss(clip_epsilon=1.5)", lambda: loss(clip_epsilon=1.5), ("clip_epsilon",)),
        Case("library", "MMPPOLoss(critic_coeff=-1)", lambda: loss(critic_coeff=-1.0), ("critic_coeff",)),
        Case("library", "MMPPOLoss(entropy_coeff=-0.01)", lambda: loss(entropy_coeff=-0.01), ("entropy_coeff",)),
        Case("library", "MMPPOLoss(entropy_coeff=nan)", lambda: loss(entropy_coeff=float("nan")), ("entropy_coeff",)),
        Case("library", "MMPPOLoss(teacher_loss_coef=-1)", lambda: loss(teacher_loss_coef=-1.0), ("teacher_loss_coef",)),
        Case("library", "MMPPOLoss(teacher_coef_mode='l1')", lambda: loss(teacher_coef_mode="l1"), ("l1",)),
        Case("library", "loss.teacher_loss_coef = -5 after construction",
             set_after("teacher_loss_coef", -5.0, teacher_loss_coef=1.0), ("teacher_loss_coef",)),
        Case("library", "loss.critic_coeff = -1 after construction", set_after("critic_coeff", -1.0), ("critic_coeff",)),
        Case("library", "loss.teacher_loss_coef = 1 on a loss without imitation",
             set_after("teacher_loss_coef", 1.0), ("teacher_loss_coef", "disabled")),
        Case("library", "DAggerLoRALoss(teacher_coef=5)",
             lambda: DAggerLoRALoss(dagger_net, student, teacher_coef=5.0), ("teacher_coef",)),
        Case("library", "dagger_loss.teacher_coef = 5 after construction",
             lambda: setattr(DAggerLoRALoss(dagger_net, student), "teacher_coef", 5.0), ("teacher_coef",)),
        Case("library", "LoRALinear(alpha=0)", lambda: LoRALinear(nn.Linear(2, 2), r=2, alpha=0), ("alpha",)),
        Case("library", "LoRALinear(alpha=-16)", lambda: LoRALinear(nn.Linear(2, 2), r=2, alpha=-16), ("alpha",)),
        Case("library", "LoRALinear(r=0)", lambda: LoRALinear(nn.Linear(2, 2), r=0), ("rank",)),
        Case("library", "LoRALinear(dropout=1)", lambda: LoRALinear(nn.Linear(2, 2), dropout=1.0), ("dropout",)),
        Case("library", "dagger action of shape [N, 1]",
             forward(batch(dagger__action=torch.randn(8, 1)), teacher_loss_coef=1.0), ("('dagger', 'action')", "shape")),
        Case("library", "dagger loc of shape [N, 1] (mse)",
             forward(batch(dagger__loc=torch.randn(8, 1)), teacher_loss_coef=1.0, teacher_coef_mode="mse"),
             ("('dagger', 'loc')", "shape")),
        Case("library", "advantage of shape [N, 3]", forward(batch(advantage=torch.randn(8, 3))), ("'advantage'", "shape")),
        Case("library", "advantage of shape [N]", forward(batch(advantage=torch.randn(8))), ("advantage",)),
        Case("library", "NaN in the advantage", forward(batch(advantage=nan_at((8, 1)))), ("'advantage'", "non-finite")),
        Case("library", "NaN in an observation", forward(batch(observation__x=nan_at((8, 3)))),
             ("('observation', 'x')", "non-finite")),
        Case("library", "NaN in the value target", forward(batch(value_target=nan_at((8, 1)))),
             ("'value_target'", "non-finite")),
        Case("library", "missing dagger key (mse)", forward(batch().exclude(("dagger", "loc")), teacher_loss_coef=1.0,
                                                           teacher_coef_mode="mse"), ("('dagger', 'loc')",)),
        Case("library", "SymmetryAugment without the action", lambda: SymmetryAugment(op)(sym_batch(drop="action")),
             ("'action'",)),
        Case("library", "SymmetryAugment with the action under 'act'",
             lambda: SymmetryAugment(op)(sym_batch(rename=("action", "act"))), ("'action'", "action_keys")),
        Case("library", "SymmetryAugment without the observation",
             lambda: SymmetryAugment(op)(sym_batch(drop="observation")), ("'observation'",)),
        Case("library", "SymmetryAugment without the privileged terms",
             lambda: SymmetryAugment(op)(sym_batch(drop="privileged")), ("'privileged'",)),
        Case("library", "SymmetryAugment on an unknown observation term",
             lambda: SymmetryAugment(op)(sym_batch().set(("observation", "y"), torch.randn(4, 2))), ("'y'",)),
        Case("library", "SymmetryAugment twice",
             lambda: SymmetryAugment(op)(SymmetryAugment(op)(sym_batch())), ("twice",)),
        Case("data", "motion: a joint 8 rad off", motion("joints", 17, 5, change=8.0), ("'joints'", "frame 17")),
        Case("data", "motion: a joint velocity of 500 rad/s", motion("joints_velocity", 3, 0, change=500.0),
             ("'joints_velocity'", "frame 3")),
        Case("data", "motion: root 5 m under the floor", motion("position", 2, 2, change=-5.0), ("'position'", "frame 2")),
        Case("data", "motion: a non-unit root quaternion", motion("quaternion", 6, 0, change=0.5),
             ("'quaternion'", "frame 6")),
        Case("data", "motion: an end effector 10 m away", motion("end_effectors", 4, 0, change=10.0),
             ("'end_effectors'", "frame 4")),
        Case("data", "motion: a NaN", motion("appendages", 5, 1, value=float("nan")), ("'appendages'", "frame 5")),
        Case("data", "motion: root position 1e30 (x)", motion("position", 5, 0, value=1e30), ("'position'", "world bound")),
        Case("data", "motion: center_of_mass 1e30", motion("center_of_mass", 5, 2, value=1e30),
             ("'center_of_mass'", "from the root")),
        Case("data", "motion: body_positions 1e30", motion("body_positions", 5, 40, value=1e30),
             ("'body_positions'", "from the root")),
        Case("data", "motion: truncated file", motion_bytes(lambda r: bytes(r[: len(r) // 2]), "trunc.bin"),
             ("truncated", "byte offset")),
        Case("data", "motion: wrong magic", motion_bytes(lambda r: b"EPMOCAP2" + bytes(r[8:]), "magic.bin"), ("magic",)),
        Case("data", "motion: trailing bytes", motion_bytes(lambda r: bytes(r) + b"\0", "trail.bin"), ("trailing",)),
        Case("data", "motion: a missing field", missing_field, ("appendages",)),
        Case("data", "motion: unknown clip id", lambda: MotionLibrary(clips=["CMU_999_99"]), ("CMU_999_99",)),
        Case("data", "motion: a clip of the 2019 walker", lambda: MotionLibrary(clips=["CMU_077_02"]), ("2019",)),
    ]


def later_cases(tmp: Path, base_run: Path) -> list[Case]:
    """Issue 33: data- and machine-dependent config values, a change on --resume in report.md, an edited
    policy.json, a batch without its next entries, ClipPPOLoss's clip_epsilon messages."""
    import torch
    from tensordict import TensorDict
    from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
    from torch import nn
    from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator

    from torchrl_mmppo.envs import MotionLibrary
    from torchrl_mmppo.objectives import MMPPOLoss, ReuseValueGAE
    from torchrl_mmppo.training import train_run

    t = ["train", "--preset", "smoke", "--stage", "1"] + [a for kv in TINY for a in ("--set", kv)]
    bad_clip = tmp / "bad_clip"

    def bad_clip_then_retry():
        try:
            cli(*t, "--out", str(bad_clip), "--set", "env.eval_clips=[CMU_999_99]")
        except CLIError:
            pass
        cli(*t, "--out", str(bad_clip), "--set", "env.eval_clips=[CMU_016_22]")
        return (bad_clip / "report.md").is_file()

    def cuda_without_gpu():
        real = torch.cuda.is_available
        torch.cuda.is_available = lambda: False
        try:
            cli(*t, "--out", str(tmp / "cuda"), "--set", "run.device=cuda", "--set", "env.backend=warp")
        finally:
            torch.cuda.is_available = real

    def seed_change_in_report():
        root = _copy(base_run, tmp, "seed_report")
        train_run(resume=root, overrides=["run.seed=5", "iterations=3"])
        report = (root / "report.md").read_text()
        return "| seed | 0 until stage 1, iteration 2; 5 from" in report and "| run.seed | 0 -> 5 |" in report

    def edited_policy_json():
        from torchrl_mmppo.deploy import DeployedPolicy, InputLayout
        from torchrl_mmppo.deploy.export import write_export

        layout = InputLayout(observation=[(("observation", "q"), (3,))], action_dim=3)
        out = tmp / "export"
        meta = json.loads(write_export(DeployedPolicy(nn.Identity(), layout, None).eval(), [torch.zeros(1, 3)], out).read_text())
        meta["inputs"][0]["shape"], meta["inputs"][0]["terms"][0]["shape"], meta["inputs"][0]["terms"][0]["size"] = ["B", 4], [4], 4
        (out / "policy.json").write_text(json.dumps(meta))
        cli("play", str(out), "--no-render")

    critic = ValueOperator(nn.Linear(3, 1), in_keys=["x"])
    net = nn.Sequential(nn.Linear(3, 2), AddStateIndependentNormalScale(2))
    actor = ProbabilisticActor(TensorDictModule(net, ["x"], ["loc", "scale"]), in_keys=["loc", "scale"],
                               distribution_class=IndependentNormal, return_log_prob=True)
    obs = torch.randn(7, 3)
    done = torch.zeros(6, 1, dtype=torch.bool)
    rollout = TensorDict({"x": obs[:-1], "next": {"x": obs[1:], "reward": torch.randn(6, 1), "done": done,
                                                  "terminated": done}}, [6])
    with torch.no_grad():
        actor(rollout)
    every = ",".join(MotionLibrary().clip_ids)
    return [
        Case("run folder", "unknown clip id in env.eval_clips", lambda: cli(*t, "--out", str(tmp / "clip0"), "--set",
             "env.eval_clips=[CMU_999_99]"), ("env.eval_clips", "CMU_999_99", "clips lists")),
        Case("run folder", "unknown clip id, then the corrected retry on the same --out", bad_clip_then_retry, works=True),
        Case("run folder", "every clip held out (env.eval_clips = all 36)",
             lambda: cli(*t, "--out", str(tmp / "clip36"), "--set", f"env.eval_clips=[{every}]"),
             ("env.eval_clips", "none to train on")),
        Case("run folder", "env.ref_steps longer than every clip", lambda: cli(*t, "--out", str(tmp / "ref"), "--set",
             "env.ref_steps=5000"), ("env.ref_steps=5000",)),
        Case("run folder", "env.kwargs with an argument the env does not take", lambda: cli(*t, "--out", str(tmp / "kw"),
             "--set", "env.kwargs={bogus: 1}"), ("env.kwargs", "bogus")),
        Case("run folder", "env.backend=warp, run.device=cuda without CUDA", cuda_without_gpu,
             ("run.device=cpu", "run.device=auto")),
        Case("run folder", "--resume --set run.seed=5 shown in report.md", seed_change_in_report, works=True),
        Case("deploy", "play: policy.json edited consistently (a term's size and the total)", edited_policy_json,
             ("policy.json", "('observation', 'q')", "export the run again")),
        Case("library", "MMPPOLoss on a batch without ('next', ...)", lambda: MMPPOLoss(actor, critic)(rollout.exclude("next")),
             ("('next', 'reward')", "('next', 'done')", "('next', 'x')")),
        Case("library", "ReuseValueGAE on a batch without ('next', ...)",
             lambda: ReuseValueGAE(gamma=0.9, lmbda=0.95, value_network=critic)(rollout.exclude("next")),
             ("('next', 'reward')",)),
        Case("library", "MMPPOLoss's own GAE on a shuffled mini-batch",
             lambda: MMPPOLoss(actor, critic)(rollout[torch.tensor([3, 0, 5, 1, 4, 2])]), ("not the following step's",)),
        Case("library", "MMPPOLoss(clip_epsilon=(-0.1, 0.2))", lambda: MMPPOLoss(actor, critic, clip_epsilon=(-0.1, 0.2)),
             ("non-negative",)),
        Case("library", "MMPPOLoss(clip_epsilon=(0.2, 1.5)), as ClipPPOLoss accepts",
             lambda: MMPPOLoss(actor, critic, clip_epsilon=(0.2, 1.5)), works=True),
    ]


def _write_epmocap(path, clips):
    out = [b"EPMOCAP1", struct.pack("<I", len(clips))]
    for name, dt, fields in clips:
        n = name.encode()
        frames = next(iter(fields.values())).shape[0]
        out += [struct.pack("<I", len(n)), n, struct.pack("<Id", frames, dt), struct.pack("<I", len(fields))]
        for fname, value in fields.items():
            f = fname.encode()
            out += [struct.pack("<I", len(f)), f, struct.pack("<I", value.shape[1]), value.astype("<f4").tobytes()]
    Path(path).write_bytes(b"".join(out))


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--json", type=Path, default=None, help="write the results to this JSON file")
    parser.add_argument("--verbose", action="store_true", help="print the message of every case")
    args = parser.parse_args(argv)
    import logging

    import torch

    torch.set_num_threads(1)
    logging.disable(logging.WARNING)  # the probe reads the errors, not the training logs
    from torchrl_mmppo.training import train_run

    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="probe_") as tmp_name:
        tmp = Path(tmp_name)
        base_run = tmp / "base"
        train_run(preset="smoke", stage=1, out=base_run, overrides=TINY)
        cases = (config_cases() + cli_cases(tmp, base_run) + run_folder_cases(tmp, base_run) + library_cases(tmp)
                 + later_cases(tmp, base_run))
        rows, results = [], []
        for case in cases:
            try:
                outcome, detail = classify(case)
            except BaseException:  # noqa: BLE001 - the probe itself must finish
                outcome, detail = "unclear", traceback.format_exc(limit=2)[-300:]
            results.append({"category": case.category, "case": case.name, "outcome": outcome, "detail": detail})
            if args.verbose or outcome in ("unclear", "silent"):
                print(f"[{outcome:7s}] {case.category}: {case.name}: {detail}")
    totals = Counter(r["outcome"] for r in results)
    for category in dict.fromkeys(r["category"] for r in results):
        mine = Counter(r["outcome"] for r in results if r["category"] == category)
        rows.append([category, sum(mine.values()), mine["clear"], mine["works"], mine["unclear"], mine["silent"]])
    rows.append(["total", len(results), totals["clear"], totals["works"], totals["unclear"], totals["silent"]])
    payload = {"totals": {"cases": len(results), **{k: totals[k] for k in ("clear", "works", "unclear", "silent")}},
               "wall_s": round(time.perf_counter() - start, 1), "cases": results, "machine": machine_info()}
    return report(payload, args.json, format_table(["category", "cases", "clear", "works", "unclear", "silent"], rows))


if __name__ == "__main__":
    main()
