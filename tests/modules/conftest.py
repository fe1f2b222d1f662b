"""Shared fixtures for the network tests: synthetic observation specs shaped like the env's."""
from types import SimpleNamespace

import pytest
import torch
from torchrl.data import Bounded, Categorical, Composite, Unbounded

torch.set_num_threads(1)

ACTION_DIM = 56
SMALL_TRANSFORMER = {"d_model": 32, "num_heads": 4, "num_layers": 2}


def make_spec(batch=(6,), *, history=1, reference=True, privileged=True, ref_frames=5):
    """A Composite like HumanoidMimicEnv's observation_spec (docs/contract.md), batch dims ``batch``."""
    batch = tuple(batch)

    def term(*shape):
        return Unbounded(shape=batch + tuple(shape))

    joints = term(history, 56) if history > 1 else term(56)
    groups = {
        "observation": Composite(
            joints=joints,
            joints_vel=term(56),
            root_height=term(1),
            gravity=term(3),
            end_effectors=term(12),
            shape=batch,
        )
    }
    if reference:
        groups["ref_observation"] = Composite(
            ref_joints=term(ref_frames * 56),
            ref_root_pose=term(ref_frames * 7),
            ref_appendages=term(ref_frames * 15),
            shape=batch,
        )
        groups["ref_mask"] = Categorical(2, shape=batch, dtype=torch.bool)
    if privileged:
        groups["privileged"] = Composite(com_vel=term(3), contacts=term(4), shape=batch)
    return Composite(**groups, shape=batch)


def make_action_spec(batch=(6,)):
    return Bounded(-1.0, 1.0, shape=tuple(batch) + (ACTION_DIM,))


def make_td(spec, mask=None, seed=0):
    """A random sample of ``spec`` with an explicit (mixed by default) ref_mask."""
    torch.manual_seed(seed)
    td = spec.rand()
    if "ref_mask" in spec.keys():
        if mask is None:
            mask = torch.arange(td.numel()).reshape(td.batch_size) % 3 != 1
        td["ref_mask"] = mask
    return td


@pytest.fixture
def spec():
    return make_spec()


@pytest.fixture
def action_spec():
    return make_action_spec()


@pytest.fixture
def synth():
    """The factories above, for tests that need several specs (pytest's importlib mode cannot
    import conftest directly)."""
    return SimpleNamespace(
        spec=make_spec,
        action_spec=make_action_spec,
        td=make_td,
        action_dim=ACTION_DIM,
        small_transformer=dict(SMALL_TRANSFORMER),
    )
