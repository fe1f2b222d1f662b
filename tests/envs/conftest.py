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


@pytest.fixture(scope="module")
def dm_walker():
    """dm_control's own V2020 walker on a floor, with its Physics: the reference the tests compare to."""
    from dm_control import mjcf
    from dm_control.locomotion.arenas import floors
    from dm_control.locomotion.tasks.reference_pose import utils
    from dm_control.locomotion.walkers import cmu_humanoid

    arena = floors.Floor()
    w = utils.add_walker(cmu_humanoid.CMUHumanoidPositionControlledV2020, arena)
    arena.mjcf_model.option.timestep = 0.005
    return w, mjcf.Physics.from_mjcf_model(arena.mjcf_model)
