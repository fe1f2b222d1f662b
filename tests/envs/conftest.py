"""Shared fixtures for the environment tests: the compiled walker and the motion library (built once)."""
import os

import pytest

# Headless rendering: MuJoCo picks its GL backend when first imported (see torchrl_mmppo.envs.render).
if not os.environ.get("DISPLAY") and "MUJOCO_GL" not in os.environ:
    os.environ["MUJOCO_GL"] = "osmesa"
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")


@pytest.fixture(scope="session")
def walker():
    """The V2020 CMU humanoid on a floor (``torchrl_mmppo.envs.walker.WalkerModel``)."""
    from torchrl_mmppo.envs.walker import build_walker_model

    return build_walker_model()


@pytest.fixture(scope="session")
def library():
    """The 36 WALK_TINY clips (``MotionLibrary()``); treat as read-only."""
    from torchrl_mmppo.envs.motions import MotionLibrary

    return MotionLibrary()
