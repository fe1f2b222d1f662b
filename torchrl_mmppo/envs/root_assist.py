"""The assisted floating base: a PD wrench on the root toward the reference, faded out over stage 2.

Stage 1 (``fixed_base=True``) drives the root kinematically along the raised reference, so the
teacher never feels a contact; stage 2 is full physics, where the stage-1 teacher falls at once. The
assist sits in between: in full-physics mode, before every physics substep, an external wrench on the
root body (the pelvis, ``walker/root``; MuJoCo's ``xfrc_applied``, force and torque in the world
frame, the force acting at the body's centre of mass) pulls the root toward the reference root pose
interpolated at that substep (the interpolation of fixed-base mode: linear position, normalised-lerp
orientation, without the lift)::

    force  = scale * (kp     * (p_ref - p) + kd     * (v_ref - v))
    torque = scale * (kp_rot * rot_err     + kd_rot * (w_ref - w))

``p``, ``v`` are the root position and linear velocity, ``w`` its angular velocity in the world frame
(MuJoCo's free-joint ``qvel`` holds it in the root frame: ``w = R(q) qvel[3:6]``), and ``rot_err`` is
the axis-angle vector of ``q_ref * conj(q)`` (the world-frame rotation from the root's orientation to
the reference's, shortest way round). ``v_ref``, ``w_ref`` are the velocities of the interpolated
reference over that substep (:func:`reference_velocity` of targets ``k`` and ``k + 1``). Why not damp
the velocity itself (``- kd * v``): that damping pulls against the reference's own motion, and at the
default gains the root then trails a walk at 1.4 m/s by ``kd / kp * 1.4`` = 22 cm (measured: 15-25 cm
mean root distance on four walks, against 5-8 cm with ``v_ref``). After the last substep ``xfrc_applied`` is zeroed again, so
nothing of the assist outlives the step. ``scale`` (:attr:`TaskRootAssist.root_assist_scale`, in
[0, 1], settable between steps) lets a trainer fade the assist out; at ``scale = 0`` (the default)
the step takes the plain full-physics path, bit-for-bit the env without the assist.

Default gains (:func:`default_root_assist_gains`): 2 Hz for the walker's mass (70 kg, the free
joint's translational inertia) and for its mean rotational inertia about the root at the model's
``qpos0`` (12.7 kg m^2): ``kp = m (2 pi f)^2``, ``kd = 2 m (2 pi f)`` (critical), the same with the
inertia for ``kp_rot``, ``kd_rot``; about 11,054 N/m, 1,759 N s/m, 2,007 N m/rad. The wrench is
integrated explicitly (MuJoCo's semi-implicit Euler treats only joint damping implicitly), which
diverges once ``kd dt / I_eff`` exceeds 2, where ``I_eff`` is the inertia the wrench meets at once:
for a rotation the pelvis alone (about 0.16 kg m^2, against 12.7 for the whole body), so the critical
``kd_rot`` (319) blows the simulation up within a step; the default caps each damping at
``I_eff / dt`` (``kd_rot`` about 33 N m s/rad, the rotation underdamped). At the default stiffness
the root sags ``g / (2 pi f)^2`` = 6 cm under the full body weight.

Both physics backends apply it: ``"mujoco"`` writes :func:`root_assist_wrench` into ``xfrc_applied``
between single substeps, ``"warp"`` computes the same wrench in a kernel inside its control step (in
the CUDA graph: the scaled gains live in a device array, so a new scale costs no recapture and no
host synchronisation).

Example:
    >>> import torch
    >>> qpos_root = torch.tensor([[0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0]])  # at (0, 0, 1), upright
    >>> qvel_root = torch.tensor([[0.5, 0.0, 0.0, 0.0, 0.0, 0.0]])       # moving along x at 0.5 m/s
    >>> ref_pos, ref_quat = torch.tensor([[0.1, 0.0, 1.0]]), torch.tensor([[1.0, 0.0, 0.0, 0.0]])
    >>> root_assist_wrench(qpos_root, qvel_root, ref_pos, ref_quat, torch.tensor([100.0, 10.0, 50.0, 5.0]))
    tensor([[5., 0., 0., 0., 0., 0.]])
"""
from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import mujoco
import numpy as np
import torch

from torchrl_mmppo.envs.quaternion import quat_conj, quat_mul, quat_rotate

__all__ = ["ROOT_ASSIST_GAINS", "TaskRootAssist", "check_root_assist_gains", "check_root_assist_scale",
           "default_root_assist_gains", "reference_velocity", "root_assist_wrench"]

#: The gains' names, in the order of ``root_assist_gains``.
ROOT_ASSIST_GAINS = ("kp", "kd", "kp_rot", "kd_rot")


def default_root_assist_gains(walker, frequency: float = 2.0, damping_ratio: float = 1.0) -> tuple[float, ...]:
    """``(kp, kd, kp_rot, kd_rot)``: a PD at ``frequency`` Hz with ``damping_ratio`` for this walker, each damping
    capped at the explicit integration's stability (module docstring).

    From MuJoCo's mass matrix ``M`` at the model's ``qpos0``: the mass is the free joint's translational
    inertia (the whole walker), the inertia the mean of the diagonal of its rotational block (the whole
    body about the root); the cap on a damping is ``I_eff / dt``, half of the limit ``2 I_eff / dt`` of
    the semi-implicit Euler step for the wrench (integrated explicitly), with ``I_eff = 1 / max diag(M^-1)``
    over the block: the inertia the wrench meets at once, the pelvis alone for a rotation.

    Example:
        >>> from torchrl_mmppo.envs.walker import build_walker_model
        >>> [round(g) for g in default_root_assist_gains(build_walker_model())]
        [11054, 1759, 2007, 33]
    """
    m = walker.model
    data = mujoco.MjData(m)
    mujoco.mj_forward(m, data)
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, data, full)
    inv_diag = np.diag(np.linalg.inv(full))
    d = np.asarray(walker.root_dofadr)
    omega, dt = 2.0 * math.pi * float(frequency), float(m.opt.timestep)
    gains = []
    for inertia, dofs in ((float(full[d[0], d[0]]), d[:3]), (float(np.trace(full[np.ix_(d[3:], d[3:])])) / 3.0, d[3:])):
        cap = 1.0 / float(inv_diag[dofs].max()) / dt
        gains += [inertia * omega ** 2, min(2.0 * damping_ratio * inertia * omega, cap)]
    return tuple(gains)



def check_root_assist_gains(gains: Sequence[float]) -> tuple[float, ...]:
    """The four gains ``(kp, kd, kp_rot, kd_rot)`` as floats; ``ValueError`` unless four finite numbers ``>= 0``.

    Example:
        >>> check_root_assist_gains([100, 10, 50, 5])
        (100.0, 10.0, 50.0, 5.0)
        >>> check_root_assist_gains([100, -1, 50, 5])
        Traceback (most recent call last):
        ...
        ValueError: root_assist_gains must be 4 finite numbers >= 0 (kp, kd, kp_rot, kd_rot), got [100, -1, 50, 5]
    """
    values = list(gains) if isinstance(gains, (Sequence, np.ndarray, torch.Tensor)) and not isinstance(gains, str) else None
    ok = values is not None and len(values) == len(ROOT_ASSIST_GAINS) and all(
        isinstance(g, numbers.Real) and not isinstance(g, bool) and math.isfinite(g) and g >= 0 for g in values)
    if not ok:
        raise ValueError(f"root_assist_gains must be {len(ROOT_ASSIST_GAINS)} finite numbers >= 0 "
                         f"({', '.join(ROOT_ASSIST_GAINS)}), got {gains!r}")
    return tuple(float(g) for g in values)


def check_root_assist_scale(scale) -> float:
    """``scale`` as a float; ``ValueError`` unless a real number in [0, 1].

    Example:
        >>> check_root_assist_scale(0.25)
        0.25
        >>> check_root_assist_scale(1.5)
        Traceback (most recent call last):
        ...
        ValueError: root_assist_scale must be a number in [0, 1], got 1.5
    """
    if isinstance(scale, bool) or not isinstance(scale, numbers.Real) or not 0.0 <= scale <= 1.0:
        raise ValueError(f"root_assist_scale must be a number in [0, 1], got {scale!r}")
    return float(scale)


def _axis_angle(e: torch.Tensor) -> torch.Tensor:
    """``[N, 3]`` axis-angle vectors of unit quaternions ``e [N, 4]``, the shortest way round."""
    e = torch.where(e[:, :1] < 0, -e, e)
    s = torch.linalg.vector_norm(e[:, 1:], dim=-1, keepdim=True)
    return e[:, 1:] * (2.0 * torch.atan2(s, e[:, :1]) / s.clamp_min(1e-30))


def reference_velocity(pos0: torch.Tensor, quat0: torch.Tensor, pos1: torch.Tensor, quat1: torch.Tensor,
                       dt: float) -> torch.Tensor:
    """``[N, 6]`` world linear and angular velocity of a reference moving from pose 0 to pose 1 in ``dt`` seconds.

    Example:
        >>> import math, torch
        >>> turned = torch.tensor([[math.cos(0.01), 0.0, 0.0, math.sin(0.01)]])  # 0.02 rad about z
        >>> v = reference_velocity(torch.zeros(1, 3), torch.tensor([[1.0, 0, 0, 0]]), torch.tensor([[0.01, 0, 0]]),
        ...                        turned, 0.005)
        >>> [round(x, 6) for x in v[0].tolist()]
        [2.0, 0.0, 0.0, 0.0, 0.0, 4.0]
    """
    return torch.cat([(pos1 - pos0) / dt, _axis_angle(quat_mul(quat1, quat_conj(quat0))) / dt], dim=-1)


def root_assist_wrench(qpos_root: torch.Tensor, qvel_root: torch.Tensor, pos_ref: torch.Tensor,
                       quat_ref: torch.Tensor, gains: torch.Tensor, vel_ref: torch.Tensor | None = None) -> torch.Tensor:
    """``[N, 6]`` (force, torque) in the world frame: the PD of the module docstring, ``gains`` already scaled.

    Args:
        qpos_root: ``[N, 7]`` free-joint qpos (position, unit quaternion ``w, x, y, z``).
        qvel_root: ``[N, 6]`` free-joint qvel (world linear velocity, angular velocity in the root frame).
        pos_ref, quat_ref: ``[N, 3]``, ``[N, 4]`` the reference root pose.
        gains: ``[4]`` ``(kp, kd, kp_rot, kd_rot)`` times the scale.
        vel_ref: ``[N, 6]`` the reference's world linear and angular velocity (:func:`reference_velocity`);
            ``None``: at rest.

    Example:
        >>> import math, torch
        >>> half = 0.05  # the reference is turned 0.1 rad about z from an upright root at rest
        >>> ref_quat = torch.tensor([[math.cos(half), 0.0, 0.0, math.sin(half)]])
        >>> w = root_assist_wrench(torch.tensor([[0.0, 0, 1, 1, 0, 0, 0]]), torch.zeros(1, 6),
        ...                        torch.tensor([[0.0, 0, 1]]), ref_quat, torch.tensor([0.0, 0.0, 50.0, 0.0]))
        >>> [round(x, 6) for x in w[0].tolist()]
        [0.0, 0.0, 0.0, 0.0, 0.0, 5.0]
    """
    p, q = qpos_root[:, :3], qpos_root[:, 3:]
    vel = torch.cat([qvel_root[:, :3], quat_rotate(q, qvel_root[:, 3:])], dim=-1)
    dv = -vel if vel_ref is None else vel_ref - vel
    rot_err = _axis_angle(quat_mul(quat_ref, quat_conj(q)))
    kp, kd, kp_rot, kd_rot = gains.unbind(-1)
    return torch.cat([kp * (pos_ref - p) + kd * dv[:, :3], kp_rot * rot_err + kd_rot * dv[:, 3:]], dim=-1)


class TaskRootAssist:
    """The assist's part of :class:`~torchrl_mmppo.envs.mimic_task.MimicTask`: gains, scale, the wrench.

    Reads the task's ``fixed_base``, ``walker``, ``physics``, ``dtype``, ``device``, root index tables
    and ``_root_targets``.

    Example:
        >>> from torchrl_mmppo.envs.mimic_task import MimicTask
        >>> task = MimicTask(num_envs=2, seed=0, root_assist_gains=(100.0, 10.0, 50.0, 5.0))
        >>> _ = task.reset(clip_index=0, frame_index=0)
        >>> task.root_assist_scale                        # off until set
        0.0
        >>> task.root_assist_scale = 0.5                  # between steps (a trainer's schedule)
        >>> task.root_assist_wrench().shape
        torch.Size([2, 6])
        >>> task.root_assist_scale = 2.0
        Traceback (most recent call last):
        ...
        ValueError: root_assist_scale must be a number in [0, 1], got 2.0
    """

    def _init_root_assist(self, gains: Sequence[float] | None, scale: float) -> None:
        if self.fixed_base and (gains is not None or scale != 0):
            raise ValueError(
                "the root assist acts on the floating base, but fixed_base=True drives the root along the "
                "reference kinematically: use fixed_base=False with root_assist_gains / root_assist_scale, or "
                "drop them for the fixed-base stage")
        self._assist_gains = (check_root_assist_gains(gains) if gains is not None
                              else (0.0,) * 4 if self.fixed_base else default_root_assist_gains(self.walker))
        self._assist_base = torch.tensor(self._assist_gains, dtype=self.dtype, device=self.device)
        self.root_assist_scale = scale

    @property
    def root_assist_gains(self) -> tuple[float, ...]:
        """``(kp, kd, kp_rot, kd_rot)`` of the assist at scale 1 (:mod:`torchrl_mmppo.envs.root_assist`)."""
        return self._assist_gains

    @property
    def root_assist_scale(self) -> float:
        """Scale in [0, 1] of the root assist's wrench (0: off, the plain floating base); settable between steps."""
        return self._assist_scale

    @root_assist_scale.setter
    def root_assist_scale(self, value: float) -> None:
        value = check_root_assist_scale(value)
        if self.fixed_base and value != 0:
            raise ValueError(f"root_assist_scale={value} on a fixed-base task: the assist acts on the floating base "
                             "(fixed_base=False); the fixed base already holds the root on the reference")
        self._assist_scale = value
        self._assist_now = self._assist_base * value if value > 0 else None  # on the device: no host round trip

    def root_assist_wrench(self) -> torch.Tensor:
        """``[N, 6]`` the wrench (force, torque; world frame) the assist applies at the current state, toward the
        current frame's reference root pose and the reference's velocity over the next step's first substep,
        at :attr:`root_assist_scale`."""
        pos, quat = self._root_targets()
        p = self.physics
        vel_ref = reference_velocity(pos[0], quat[0], pos[1], quat[1], self.physics_dt)
        return root_assist_wrench(p.qpos[:, self._root_qpos], p.qvel[:, self._root_qvel], pos[0], quat[0],
                                  self._assist_base * self._assist_scale, vel_ref)
