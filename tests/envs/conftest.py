"""Shared fixtures for the environment tests: the compiled walker and the motion library (built once)."""
import pytest


@pytest.fixture(scope="session")
def walker():
    from torchrl_mmppo.envs.walker import build_walker_model

    return build_walker_model()
