"""Physics profiles (``envs/physics/profiles.py``): each changes exactly what its table says, the default
changes nothing the task can see, and both backends step the same options.

"Exactly" is checked field by field: every ``mjOption`` field and every geom collision array of a
profile's model against the default profile's model. "Nothing the task can see": the env on the
default profile (sensors disabled) against the env on the compiled model as it was before profiles
existed (sensors on), observations and rewards bit for bit, on both backends.
"""
import mujoco
import numpy as np
import pytest
import torch

from torchrl_mmppo.envs.humanoid_mimic import HumanoidMimicEnv
from torchrl_mmppo.envs.physics import base, make_physics
from torchrl_mmppo.envs.physics.profiles import PHYSICS_PROFILES, physics_profile, stepped_walker
from torchrl_mmppo.training.sections import EnvConfig

SENSOR = int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
GEOM_COLLISION = ("geom_contype", "geom_conaffinity", "geom_condim", "geom_priority", "geom_margin", "geom_gap",
                  "geom_friction", "geom_solref", "geom_solimp", "geom_solmix")


def _options(model) -> dict:
    return {k: np.array(getattr(model.opt, k)) for k in dir(model.opt) if not k.startswith("_")}


def _changed(a: dict, b: dict) -> set:
    return {k for k in a if not np.array_equal(a[k], b[k])}


@pytest.mark.parametrize("name", sorted(PHYSICS_PROFILES))
def test_each_profile_changes_exactly_its_table(walker, name):
    default, model = stepped_walker(walker, "dm_control").model, stepped_walker(walker, name).model
    profile = PHYSICS_PROFILES[name]
    options = _options(model)
    assert _changed(options, _options(default)) == set(profile.options)
    assert {k: int(options[k]) for k in profile.options} == dict(profile.options)
    changed_geoms = {k for k in GEOM_COLLISION if not np.array_equal(getattr(model, k), getattr(default, k))}
    assert changed_geoms == (set() if profile.self_collision else {"geom_contype"})
    ct, ca, body = model.geom_contype, model.geom_conaffinity, model.geom_bodyid

    def collide(i, j):
        return bool((ct[i] & ca[j]) | (ct[j] & ca[i]))

    own = [g for g in range(model.ngeom) if body[g] != 0]
    floor = [g for g in range(model.ngeom) if body[g] == 0]
    self_pairs = sum(collide(i, j) for i in own for j in own if i < j)
    assert (self_pairs > 0) == profile.self_collision
    # every geom that touched the floor before still does
    assert [any(collide(g, f) for f in floor) for g in own] == [bool(default.geom_contype[g] | default.geom_conaffinity[g]) for g in own]


def test_default_is_the_compiled_model_with_sensors_off(walker):
    stepped = stepped_walker(walker, "dm_control")
    assert _changed(_options(stepped.model), _options(walker.model)) == {"disableflags"}
    assert stepped.model.opt.disableflags == walker.model.opt.disableflags | SENSOR
    assert walker.model.opt.disableflags & SENSOR == 0  # the shared compiled model is never modified
    assert stepped.model is not walker.model and stepped.joint_qposadr is walker.joint_qposadr
    # sensors are really off: MuJoCo C leaves sensordata at zero
    data = mujoco.MjData(stepped.model)
    data.qpos[2] = 1.0
    mujoco.mj_step(stepped.model, data)
    on = mujoco.MjData(walker.model)
    on.qpos[2] = 1.0
    mujoco.mj_step(walker.model, on)
    assert not data.sensordata.any() and on.sensordata.any()


def _rollout(library, backend, steps=4, **kwargs):
    env = HumanoidMimicEnv(num_envs=2, motion_library=library, nthread=1, seed=0, backend=backend, **kwargs)
    td = env.reset(clip_index=[0, 3], frame_index=[0, 10], ref_mask=True)
    gen = torch.Generator().manual_seed(0)
    out = []
    for _ in range(steps):
        td["action"] = (env.reference_action() + 0.2 * torch.randn(2, 56, generator=gen)).to(env.task.dtype).clamp(-1, 1)
        td = env.step(td)
        out.append(td["next"].exclude("_reset").clone())
        td = td["next"]
    return torch.stack(out)


@pytest.mark.parametrize("backend", ["mujoco", "warp"])
def test_sensors_off_changes_no_observation(library, backend, monkeypatch):
    """The default profile against the model as the backends stepped it before profiles (sensors on)."""
    if backend == "warp":
        pytest.importorskip("mujoco_warp")
    now = _rollout(library, backend)
    fast = _rollout(library, backend, physics_profile="fast")  # a profile does change the physics
    assert not torch.equal(fast["observation", "joint_pos"], now["observation", "joint_pos"])
    monkeypatch.setattr(base, "stepped_walker", lambda walker, profile: walker)
    before = _rollout(library, backend)
    assert set(now.keys(True, True)) == set(before.keys(True, True))
    for key in now.keys(True, True):
        torch.testing.assert_close(now[key], before[key], rtol=0, atol=0, msg=str(key))


@pytest.mark.parametrize("name", sorted(PHYSICS_PROFILES))
def test_both_backends_get_the_same_options(walker, name):
    pytest.importorskip("mujoco_warp")
    c = make_physics("mujoco", walker, 1, device="cpu", nthread=1, physics_profile=name).walker.model
    w = make_physics("warp", walker, 1, device="cpu", physics_profile=name)
    opt = w._m.opt
    for field in ("integrator", "cone", "solver", "iterations", "ls_iterations", "noslip_iterations",
                  "ccd_iterations", "disableflags", "enableflags"):
        assert int(getattr(opt, field)) == int(getattr(c.opt, field)), field
    for field in ("timestep", "ls_tolerance", "noslip_tolerance"):
        assert float(getattr(opt, field).numpy()[0]) == pytest.approx(float(getattr(c.opt, field)), rel=1e-7), field
    # mujoco_warp raises the solver tolerance to 1e-6 for float32 (mujoco_warp.put_model)
    assert float(opt.tolerance.numpy()[0]) == pytest.approx(max(c.opt.tolerance, 1e-6), rel=1e-7)
    pairs = w._m.nxn_geom_pair_filtered.numpy()
    body = c.geom_bodyid
    self_pairs = int(((body[pairs[:, 0]] != 0) & (body[pairs[:, 1]] != 0)).sum())
    assert (self_pairs > 0) == PHYSICS_PROFILES[name].self_collision
    w.close()


def test_unknown_profile_lists_the_valid_ones(walker, library):
    with pytest.raises(ValueError, match=r"unknown physics profile 'turbo'; valid profiles: \['dm_control', 'fast', 'fast_noself'\]"):
        physics_profile("turbo")
    with pytest.raises(ValueError, match="valid profiles"):
        HumanoidMimicEnv(num_envs=1, motion_library=library, nthread=1, physics_profile="turbo")
    with pytest.raises(ValueError, match=r"env\.physics_profile.*must be one of \['dm_control', 'fast', 'fast_noself'\]"):
        EnvConfig(physics_profile="turbo").validate("env")
