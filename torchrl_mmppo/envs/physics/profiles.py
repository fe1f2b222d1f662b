"""Physics profiles: named MuJoCo option overrides applied once to the model every backend steps.

A profile trades dm_control's careful solver settings for speed. It is applied to a copy of the
compiled walker model (:func:`stepped_walker`), which both backends (``"mujoco"`` and ``"warp"``)
step, so they always run the same options. The profiles:

================ ======================================================================================
profile          what it changes on the compiled model (everything else is dm_control's)
================ ======================================================================================
``dm_control``   nothing: Newton, 100 iterations, 50 line-search iterations, elliptic cones, 5 noslip
                 iterations, Euler integrator, every self-collision pair (the env's default)
``fast``         mjlab's tracking solver settings (``MujocoCfg`` defaults with the tracking task's
                 ``iterations=10, ls_iterations=20``): ``noslip_iterations`` 5 -> 0, ``cone``
                 elliptic -> pyramidal, ``iterations`` 100 -> 10, ``ls_iterations`` 50 -> 20,
                 ``integrator`` Euler -> implicitfast
``fast_noself``  ``fast`` and no self-collision: ``geom_contype`` 1 -> 0 on the walker's colliding
                 geoms (their ``conaffinity`` stays 1, so they still collide with the floor, whose
                 ``contype`` is 1, and no longer with each other)
================ ======================================================================================

On every profile the model also has its sensors disabled (``mjDSBL_SENSOR``): the task never reads
``sensordata``, and the walker's torque and accelerometer sensors cost an extra post-constraint
pass per physics step. Sensors never feed back into the dynamics, so the states, and every
observation and reward, are bit-identical with them on (``tests/envs/test_physics_profiles.py``).

``tolerance`` (1e-8) and ``ls_tolerance`` (0.01) are the same in mjlab and dm_control; mjlab's
``ccd_iterations=50`` is not taken: the model's 35 only caps the convex collision iterations of
pairs such as the hands' ellipsoids, and a higher cap costs time where it changes anything. Whether a faster profile learns as well per frame is a training question
(``benchmarks/README.md``); the env's default stays ``"dm_control"``.

Example:
    >>> from torchrl_mmppo.envs.walker import build_walker_model
    >>> walker = stepped_walker(build_walker_model(), "fast")
    >>> walker.model.opt.iterations, walker.model.opt.ls_iterations, walker.model.opt.noslip_iterations
    (10, 20, 0)
    >>> stepped_walker(build_walker_model(), "turbo")
    Traceback (most recent call last):
    ...
    ValueError: unknown physics profile 'turbo'; valid profiles: ['dm_control', 'fast', 'fast_noself']
"""
from __future__ import annotations

import copy
import dataclasses
import functools
from collections.abc import Mapping
from types import MappingProxyType

import mujoco

from torchrl_mmppo.envs.walker import WalkerModel

__all__ = ["PhysicsProfile", "PHYSICS_PROFILES", "DEFAULT_PROFILE", "physics_profile", "stepped_walker"]


@dataclasses.dataclass(frozen=True)
class PhysicsProfile:
    """One row of the module's table: ``options`` (``mjOption`` field -> value) and whether the walker collides with itself."""

    options: Mapping[str, int]
    self_collision: bool = True


_FAST = MappingProxyType({
    "noslip_iterations": 0,
    "cone": int(mujoco.mjtCone.mjCONE_PYRAMIDAL),
    "iterations": 10,
    "ls_iterations": 20,
    "integrator": int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST),
})

#: profile name -> :class:`PhysicsProfile` (the module docstring's table).
PHYSICS_PROFILES: Mapping[str, PhysicsProfile] = MappingProxyType({
    "dm_control": PhysicsProfile(MappingProxyType({})),
    "fast": PhysicsProfile(_FAST),
    "fast_noself": PhysicsProfile(_FAST, self_collision=False),
})
DEFAULT_PROFILE = "dm_control"


def physics_profile(name: str) -> PhysicsProfile:
    """The profile called ``name``; an unknown name raises ``ValueError`` listing the valid ones.

    Example:
        >>> physics_profile("fast").options["iterations"]
        10
    """
    if name not in PHYSICS_PROFILES:
        raise ValueError(f"unknown physics profile {name!r}; valid profiles: {sorted(PHYSICS_PROFILES)}")
    return PHYSICS_PROFILES[name]


@functools.lru_cache(maxsize=16)
def stepped_walker(walker: WalkerModel, profile: str = DEFAULT_PROFILE) -> WalkerModel:
    """``walker`` with a copy of its model that has profile ``profile`` applied and its sensors disabled.

    The index tables are ``walker``'s (a profile changes options and collision filters, not the
    model's structure); ``walker.model`` itself is never modified. Cached per walker and profile.
    """
    spec = physics_profile(profile)
    model = copy.copy(walker.model)
    for field, value in spec.options.items():
        setattr(model.opt, field, value)
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
    if not spec.self_collision:
        own = (model.geom_bodyid != 0) & (model.geom_contype != 0)
        model.geom_contype[own] = 0
    return dataclasses.replace(walker, model=model)
