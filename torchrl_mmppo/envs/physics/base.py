"""The physics-backend interface: one batch of ``num_envs`` CMU humanoids, its state as torch tensors.

A backend owns the engine's state and advances it; the task (:mod:`torchrl_mmppo.envs.mimic_task`)
reads only the attributes below, so it runs unchanged on every backend, in the backend's ``dtype``
and on its ``device``. The state tensors are views of the engine's memory (no copies), valid after
:meth:`PhysicsBackend.reset_envs`, :meth:`~PhysicsBackend.step` and :meth:`~PhysicsBackend.load_state_dict`;
treat the derived ones (``xpos`` ... ``actuator_force``) as read-only.

* ``qpos [N, nq]``, ``qvel [N, nv]``, ``act [N, na]``, ``ctrl [N, nu]``: MuJoCo's state vectors;
* ``xfrc_applied [N, nbody, 6]``: MuJoCo's applied body wrenches (zero between steps: only the root
  assist writes them, inside a step);
* ``xpos [N, nbody, 3]``, ``xquat [N, nbody, 4]``, ``xmat [N, nbody, 9]`` (row-major ``R``),
  ``subtree_com [N, nbody, 3]``, ``actuator_force [N, nu]``: kinematics and actuator forces at the
  current state (MuJoCo's ``mjSTAGE_VEL`` quantities).

A new engine is a subclass in its own module, registered in :data:`torchrl_mmppo.envs.physics.BACKENDS`.
"""
from __future__ import annotations

import abc
from typing import ClassVar

import torch

from torchrl_mmppo.envs.physics.profiles import DEFAULT_PROFILE, stepped_walker
from torchrl_mmppo.envs.walker import WalkerModel

__all__ = ["PhysicsBackend", "STATE_FIELDS"]

#: The per-env state a backend saves and restores (:meth:`PhysicsBackend.state_dict`): with it the
#: next steps are bit-identical. ``qacc_warmstart`` is the constraint solver's warm start.
STATE_FIELDS = ("qpos", "qvel", "act", "ctrl", "qacc_warmstart")


class PhysicsBackend(abc.ABC):
    """``num_envs`` copies of a walker model, stepped together; state exposed as torch tensors.

    Args:
        walker: the compiled model and its index tables (:func:`~torchrl_mmppo.envs.walker.build_walker_model`).
        num_envs: number of simulations ``N``.
        device: where the state tensors live.
        n_substeps: physics steps per control step (the control is held over them).
        nthread: threads of a CPU backend's thread pool (ignored elsewhere).
        physics_profile: the named option overrides of :mod:`~torchrl_mmppo.envs.physics.profiles`
            (``"dm_control"``, ``"fast"``, ``"fast_noself"``).

    ``self.walker`` is :func:`~torchrl_mmppo.envs.physics.profiles.stepped_walker` of ``walker``: the
    model a backend steps, with the profile applied and sensors disabled (the same for every backend).
    Subclasses set ``name``, ``dtype`` and the state attributes listed in the module docstring.

    Example:
        >>> from torchrl_mmppo.envs.physics.mujoco import MujocoPhysics
        >>> issubclass(MujocoPhysics, PhysicsBackend), MujocoPhysics.name
        (True, 'mujoco')
    """

    name: ClassVar[str]
    dtype: torch.dtype
    device: torch.device
    qpos: torch.Tensor
    qvel: torch.Tensor
    act: torch.Tensor
    ctrl: torch.Tensor
    xfrc_applied: torch.Tensor
    xpos: torch.Tensor
    xquat: torch.Tensor
    xmat: torch.Tensor
    subtree_com: torch.Tensor
    actuator_force: torch.Tensor

    def __init__(self, walker: WalkerModel, num_envs: int, *, device, n_substeps: int = 6, nthread: int = 2,
                 physics_profile: str = DEFAULT_PROFILE):
        self.walker = stepped_walker(walker, physics_profile)
        self.physics_profile = physics_profile
        self.num_envs = int(num_envs)
        self.device = torch.device(device)
        self.n_substeps = int(n_substeps)
        self.nthread = int(nthread)

    @abc.abstractmethod
    def reset_envs(self, ids: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor, act: torch.Tensor,
                   ctrl: torch.Tensor) -> None:
        """Write the state of envs ``ids`` ([M] long; rows ``[M, nq]``, ``[M, nv]``, ``[M, na]``, ``[M, nu]``).

        Other envs are untouched; the written envs' other state (warm start, time) is cleared as MuJoCo's
        reset does, and their kinematics and velocities (``mjSTAGE_VEL``) are computed.
        """

    def reset_masked(self, mask: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor, act: torch.Tensor,
                     ctrl: torch.Tensor) -> None:
        """:meth:`reset_envs` of the envs where ``mask`` ([N] bool) is True, from full rows ``[N, nq]`` ... ``[N, nu]``.

        Rows where ``mask`` is False are ignored. The default picks the ids on the host (a device
        synchronisation); a GPU backend overrides it so that the reset stays on the device.
        """
        ids = torch.nonzero(mask).flatten()
        self.reset_envs(ids, qpos[ids], qvel[ids], act[ids], ctrl[ids])

    @abc.abstractmethod
    def step(self, ctrl: torch.Tensor, root_targets: tuple[torch.Tensor, torch.Tensor] | None = None,
             root_assist: torch.Tensor | None = None) -> torch.Tensor:
        """One control step: ``n_substeps`` physics steps with ``ctrl [N, nu]`` held; returns failed ``[N]`` bool.

        Free base (``root_targets=None``): plain substeps, then the kinematics at the new state. Fixed
        base (``root_targets=(pos [S+1, N, 3], quat [S+1, N, 4])``, unit quaternions): for ``k`` in
        ``0..S`` the root qpos is set to target ``k`` and the root qvel to zero, then, if ``k < S``, one
        physics step; then the kinematics at the final state. Assisted free base (``root_targets`` and
        ``root_assist``, the ``[4]`` scaled gains ``(kp, kd, kp_rot, kd_rot)`` on the backend's device):
        for ``k`` in ``0..S-1`` the root body's ``xfrc_applied`` is set to
        :func:`~torchrl_mmppo.envs.root_assist.root_assist_wrench` of the state toward target ``k`` (and the
        :func:`~torchrl_mmppo.envs.root_assist.reference_velocity` from target ``k`` to ``k + 1``), then
        one physics step; then ``xfrc_applied`` is zeroed and the kinematics computed at the final state.
        Envs whose simulation failed (engine error, non-finite state) are flagged; they keep a finite
        state and the task terminates them.
        """

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Copies of every env's :data:`STATE_FIELDS` (``[N, ...]`` each), enough to replay the next steps exactly."""
        return {field: getattr(self, field).clone() for field in STATE_FIELDS}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore a :meth:`state_dict` (every env) and recompute the kinematics and velocities at it."""
        missing = [f for f in STATE_FIELDS if f not in state]
        if missing:
            raise KeyError(f"physics state lacks {missing}; a state_dict() holds {list(STATE_FIELDS)}")
        for field in STATE_FIELDS:
            target = getattr(self, field)
            if tuple(state[field].shape) != tuple(target.shape):
                raise ValueError(f"physics state {field!r} has shape {tuple(state[field].shape)}, "
                                 f"expected {tuple(target.shape)} ({self.num_envs} envs)")
        for field in ("qpos", "qvel", "act", "ctrl"):
            getattr(self, field).copy_(state[field])
        self._forward_all()
        self.qacc_warmstart.copy_(state["qacc_warmstart"])  # after the forward pass, which may overwrite it

    @abc.abstractmethod
    def _forward_all(self) -> None:
        """Kinematics and velocities (mjSTAGE_VEL) of every env at its current state."""

    def close(self) -> None:
        """Release the engine's resources (the backend is unusable afterwards)."""
