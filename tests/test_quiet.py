"""Noise that is not ours stays out of the output: torchrl's storage INFO line, glfw's DISPLAY warning."""
import logging
import os
import subprocess
import sys
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_mmppo._quiet import quiet_storage_init

ROOT = Path(__file__).resolve().parents[1]


class _Records(logging.Handler):
    def __init__(self):
        super().__init__()
        self.messages = []

    def emit(self, record):
        self.messages.append(record.getMessage())


def _extend(quiet: bool) -> list[str]:
    log = logging.getLogger("torchrl")
    records = _Records()
    log.addHandler(records)
    level = log.level
    log.setLevel(logging.INFO)
    try:
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(4))
        data = TensorDict({"x": torch.zeros(4)}, batch_size=[4])
        if quiet:
            with quiet_storage_init():
                rb.extend(data)
        else:
            rb.extend(data)
        log.info("after the block")
    finally:
        log.removeHandler(records)
        log.setLevel(level)
    return records.messages


def test_storage_init_line_is_dropped_only_inside_the_block():
    assert any(m.startswith("Initialized LazyTensorStorage") for m in _extend(quiet=False))
    assert _extend(quiet=True) == ["after the block"]
    assert not logging.getLogger("torchrl").filters


def _child(code: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "MUJOCO_GL", "PYOPENGL_PLATFORM")}
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)


def test_building_the_env_on_a_headless_machine_prints_no_glfw_warning():
    for code in ("from torchrl_mmppo.envs.walker import build_walker_model; build_walker_model()",
                 # without OSMesa MUJOCO_GL stays unset and dm_control probes glfw: still silent
                 "import ctypes.util; ctypes.util.find_library = lambda name: None\n"
                 "import os; from torchrl_mmppo.envs.walker import build_walker_model; build_walker_model()\n"
                 "assert 'MUJOCO_GL' not in os.environ"):
        proc = _child(code)
        assert proc.returncode == 0, proc.stderr
        assert "DISPLAY" not in proc.stderr and "GLFW" not in proc.stderr, proc.stderr
