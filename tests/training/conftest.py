"""Shared fixtures of the training tests: tiny configs and one smoke run folder reused by several tests."""
from __future__ import annotations

# before anything imports mujoco: an off-screen GL backend for the film-strip test (the Makefile sets it too)
from torchrl_mmppo._gl import default_headless_gl  # noqa: E402

default_headless_gl()

import logging  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402

# Tiny stages: a few envs, a handful of steps, two iterations; one thread (2 shared cores).
TINY = [
    "run.progress=false",
    "run.num_threads=1",
    "run.update_threads=1",
    "iterations=2",
    "env.num_envs=4",
    "ppo.steps_per_env=8",
    "ppo.num_epochs=2",
    "ppo.num_minibatches=2",
    "network.actor_kwargs={hidden_sizes: [32, 32]}",
    "network.critic_kwargs={hidden_sizes: [32, 32]}",
]


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def tiny_config(*extra: str):
    from torchrl_mmppo.training import make_config

    return make_config("smoke", overrides=TINY + list(extra))


RUN_LOG: list[str] = []
"""The progress messages (logger ``torchrl_mmppo``) of the ``smoke_run`` fixture's run."""


class _ListHandler(logging.Handler):
    def emit(self, record):
        RUN_LOG.append(record.getMessage())


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory):
    """Both stages of a tiny run through ``train_run`` (the CLI's code path); returns the run folder."""
    import torchrl_mmppo.envs.render  # noqa: F401  (GL backend before mujoco is used)
    from torchrl_mmppo.training import train_run

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("runs") / "smoke"
    log = logging.getLogger("torchrl_mmppo")
    handler, level = _ListHandler(), log.level
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    try:
        # stage 2's episodes must end within its 16 steps per env for the return / success panels to have
        # data: a tight threshold there (stage 1 keeps dm_control's 0.3, which its evaluation tests rely on)
        report = train_run(preset="smoke", out=root, overrides=TINY + ["run.render_steps=6", "run.eval_max_steps=20",
                                                                       "stage2.env.termination_error_threshold=0.05"])
    finally:
        log.removeHandler(handler)
        log.setLevel(level)
    assert report == root / "report.md"
    return root
