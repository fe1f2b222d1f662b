"""Physics backends of :class:`~torchrl_mmppo.envs.HumanoidMimicEnv`: one small module per engine.

* ``"mujoco"``: :class:`~torchrl_mmppo.envs.physics.mujoco.MujocoPhysics`, ``mujoco.batch`` on the
  CPU, float64.
* ``"warp"``: ``torchrl_mmppo.envs.physics.warp.WarpPhysics``, MuJoCo Warp (GPU, float32), imported
  only when asked for; it needs the ``gpu`` extra.

:class:`~torchrl_mmppo.envs.physics.base.PhysicsBackend` is the interface the task code relies on.
"""
from __future__ import annotations

import importlib
import importlib.util

from torchrl_mmppo.envs.physics.base import STATE_FIELDS, PhysicsBackend

__all__ = ["BACKENDS", "PhysicsBackend", "STATE_FIELDS", "backend_class", "make_physics"]

#: backend name -> ``"module:Class"`` (imported on first use, so an optional engine costs nothing).
BACKENDS = {
    "mujoco": "torchrl_mmppo.envs.physics.mujoco:MujocoPhysics",
    "warp": "torchrl_mmppo.envs.physics.warp:WarpPhysics",
}


def backend_class(backend: str) -> type[PhysicsBackend]:
    """The backend class registered as ``backend`` (see :data:`BACKENDS`).

    Raises:
        ValueError: an unknown name (the message lists the valid ones).
        ImportError: ``"warp"`` without ``mujoco_warp`` installed (the message names the extra).

    Example:
        >>> backend_class("mujoco").__name__
        'MujocoPhysics'
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown physics backend {backend!r}; valid backends: {sorted(BACKENDS)}")
    module_name, class_name = BACKENDS[backend].split(":")
    if backend == "warp" and importlib.util.find_spec("mujoco_warp") is None:
        raise ImportError(
            "backend 'warp' needs MuJoCo Warp (the mujoco_warp package), which is not installed: "
            "pip install 'torchrl-mmppo[gpu]'"
        )
    return getattr(importlib.import_module(module_name), class_name)


def make_physics(backend: str, walker, num_envs: int, *, device, **kwargs) -> PhysicsBackend:
    """Build backend ``backend`` for ``num_envs`` copies of ``walker`` on ``device`` (``kwargs``: ``n_substeps``, ``nthread``).

    Example:
        >>> from torchrl_mmppo.envs.walker import build_walker_model
        >>> physics = make_physics("mujoco", build_walker_model(), 4, device="cpu", nthread=1)
        >>> physics.qpos.shape, physics.dtype
        (torch.Size([4, 63]), torch.float64)
        >>> make_physics("bullet", build_walker_model(), 4, device="cpu")
        Traceback (most recent call last):
        ...
        ValueError: unknown physics backend 'bullet'; valid backends: ['mujoco', 'warp']
    """
    return backend_class(backend)(walker, num_envs, device=device, **kwargs)
