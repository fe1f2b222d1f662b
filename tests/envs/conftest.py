"""Shared fixtures for the environment tests: the compiled walker and the motion library (built once)."""
import pytest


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
