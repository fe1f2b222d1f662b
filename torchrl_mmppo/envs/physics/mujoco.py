"""Backend ``"mujoco"``: MuJoCo's ``mujoco.batch.Batch`` on the CPU, float64, zero-copy to torch.

All humanoids advance together through one :class:`mujoco.batch.Batch` call (a C++ thread pool,
``nthread`` threads, no per-env Python), which also computes the kinematics (body positions,
orientations, centre of mass) at the new state. Why ``Batch`` rather than ``mujoco.rollout``: rollout
returns states, and its sensor data describe the state one substep before the last (as ``mj_step``
computes them), so body positions would need a second pass; ``Batch.step(6, stage=mjSTAGE_VEL)``
computes them at the new state in the same threaded call, and on 256 envs runs within a few percent
of a bare ``mujoco.rollout`` of the same steps (``benchmarks/bench_env.py``).

The state tensors are ``torch.from_numpy`` views of the batch's bound arrays: its state rows
(``qpos``, ``qvel``, ``act``, ``ctrl``, ``qacc_warmstart``, writable) and its outputs (``xpos``,
``xquat``, ``xmat``, ``subtree_com``, ``actuator_force``), which the batch rewrites in place after
every call. A simulation MuJoCo raises on (``mujoco.batch.SimulationError``) keeps its previous state
while the others go on; it is reported as failed, like any env whose state is not finite, and like
any env MuJoCo found unstable (a non-finite or huge ``qpos`` / ``qvel`` / ``qacc``): MuJoCo then resets
that simulation to the model's defaults with a warning, which shows here as its clock: the backend
starts every clock at ``_CLOCK_START`` (nothing in the model depends on time), MuJoCo's reset restarts
it at zero, and a healthy step advances it by ``n_substeps`` timesteps.
"""
from __future__ import annotations

import warnings

import mujoco
import torch
from mujoco import batch as mjbatch

from torchrl_mmppo.envs.physics.base import STATE_FIELDS, PhysicsBackend
from torchrl_mmppo.envs.root_assist import reference_velocity, root_assist_wrench

__all__ = ["MujocoPhysics"]

_OUTPUTS = ("xpos", "xquat", "xmat", "subtree_com", "actuator_force")
_CLOCK_START = 1000.0  # seconds; far above the time of any run of steps after a MuJoCo reset


def _view(array) -> torch.Tensor:
    with warnings.catch_warnings():  # outputs are read-only numpy arrays: the task never writes them
        warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
        return torch.from_numpy(array)


class MujocoPhysics(PhysicsBackend):
    """``num_envs`` walkers in one :class:`mujoco.batch.Batch` (CPU only, float64); see the module docstring.

    Example:
        >>> import torch
        >>> from torchrl_mmppo.envs.walker import build_walker_model
        >>> walker = build_walker_model()
        >>> physics = MujocoPhysics(walker, 2, device="cpu", nthread=1)
        >>> qpos = torch.zeros(2, walker.model.nq, dtype=torch.float64)
        >>> qpos[:, 2], qpos[:, 3] = 1.5, 1.0  # 1.5 m up, upright
        >>> physics.reset_envs(torch.arange(2), qpos, torch.zeros(2, 62, dtype=torch.float64),
        ...                    torch.zeros(2, 56, dtype=torch.float64), torch.zeros(2, 56, dtype=torch.float64))
        >>> failed = physics.step(physics.ctrl.clone())
        >>> failed.tolist(), bool((physics.qpos[:, 2] < 1.5).all())  # falling
        ([False, False], True)
    """

    name = "mujoco"
    dtype = torch.float64

    def __init__(self, walker, num_envs: int, *, device="cpu", n_substeps: int = 6, nthread: int = 2,
                 physics_profile: str = "dm_control"):
        if torch.device(device).type != "cpu":
            raise ValueError(
                f"backend 'mujoco' (mujoco.batch) runs on the CPU only, got device {str(device)!r}; "
                "use device='cpu', or backend='warp' for a GPU"
            )
        super().__init__(walker, num_envs, device="cpu", n_substeps=n_substeps, nthread=nthread,
                         physics_profile=physics_profile)
        walker = self.walker
        self._batch = mjbatch.Batch(walker.model, self.num_envs, nthread=self.nthread)
        b = self._batch
        for field in STATE_FIELDS:
            setattr(self, field, torch.from_numpy(b.bind(field)))
        for field in _OUTPUTS:
            setattr(self, field, _view(b.bind(field)))
        self.qacc_warmstart: torch.Tensor
        self._time = torch.from_numpy(b.bind("time"))
        self.xfrc_applied = torch.from_numpy(b.bind("xfrc_applied"))  # a state row: reset clears it
        self._root_body, self._dt = int(walker.root_body_id), float(walker.model.opt.timestep)
        self._step_time = self.n_substeps * float(walker.model.opt.timestep)
        self._root_qpos = torch.as_tensor(walker.root_qposadr)
        self._root_qvel = torch.as_tensor(walker.root_dofadr)

    def reset_envs(self, ids, qpos, qvel, act, ctrl) -> None:
        ids_np = ids.numpy()
        self._batch.reset(ids_np, stage=mujoco.mjtStage.mjSTAGE_NONE)
        self.qpos[ids], self.qvel[ids], self.act[ids], self.ctrl[ids] = qpos, qvel, act, ctrl
        self._batch.forward(ids_np, stage=mujoco.mjtStage.mjSTAGE_VEL)
        self._time[ids] = _CLOCK_START

    def step(self, ctrl, root_targets=None, root_assist=None) -> torch.Tensor:
        failed = torch.zeros(self.num_envs, dtype=torch.bool)

        def call(fn, **kwargs):
            try:
                fn(**kwargs)
            except mjbatch.SimulationError as err:
                failed[torch.as_tensor(err.ids, dtype=torch.long)] = True

        self.ctrl.copy_(ctrl)
        time_before = self._time.clone()
        stage_vel = mujoco.mjtStage.mjSTAGE_VEL
        if root_targets is None:
            call(self._batch.step, nstep=self.n_substeps, stage=stage_vel)
        elif root_assist is not None:
            pos, quat = root_targets
            for k in range(self.n_substeps):
                vel_ref = reference_velocity(pos[k], quat[k], pos[k + 1], quat[k + 1], self._dt)
                self.xfrc_applied[:, self._root_body] = root_assist_wrench(
                    self.qpos[:, self._root_qpos], self.qvel[:, self._root_qvel], pos[k], quat[k], root_assist, vel_ref)
                call(self._batch.step, nstep=1)
            self.xfrc_applied[:, self._root_body] = 0.0
            call(self._batch.forward, stage=stage_vel)
        else:
            pos, quat = root_targets
            for k in range(self.n_substeps + 1):
                self.qpos[:, self._root_qpos[:3]] = pos[k]
                self.qpos[:, self._root_qpos[3:]] = quat[k]
                self.qvel[:, self._root_qvel] = 0.0
                if k < self.n_substeps:
                    call(self._batch.step, nstep=1)
            call(self._batch.forward, stage=stage_vel)
        reset_by_mujoco = self._time < time_before + 0.5 * self._step_time
        return failed | reset_by_mujoco | ~torch.isfinite(self.qpos).all(1) | ~torch.isfinite(self.qvel).all(1)

    def _forward_all(self) -> None:
        self._batch.forward(stage=mujoco.mjtStage.mjSTAGE_VEL)
        self._time.fill_(_CLOCK_START)

    def close(self) -> None:
        self._batch = None
