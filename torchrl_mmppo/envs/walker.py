"""The CMU humanoid (dm_control's ``CMUHumanoidPositionControlledV2020``) on a flat floor, compiled to MuJoCo.

The model is assembled with dm_control's MJCF tools exactly as dm_control's tracking tasks do
(``reference_pose.utils.add_walker`` on a ``floors.Floor`` arena, physics timestep 0.005 s) and then
compiled to a plain :class:`mujoco.MjModel`, so batched simulation needs neither dm_control's
``Physics`` nor its observables. :class:`WalkerModel` carries the index tables every consumer needs:

* mocap joint order (the order of the mocap ``joints`` field, ``walker.mocap_joints``) to qpos/qvel
  addresses; the root free joint's qpos/qvel addresses;
* actuator order (alphabetical, ``walker.actuators``) versus mocap order. The actuators are dm_control's
  scaled position actuators (``scaled_actuators.add_position_actuator`` with ``ctrlrange=(-1, 1)``):
  a control ``c`` in [-1, 1] drives its joint toward ``lo + (c + 1) / 2 * (hi - lo)`` where
  ``(lo, hi)`` is the joint range, through a first-order filter (time constant 0.03 s). dm_control
  writes the action into ``ctrl`` unchanged (``Walker.apply_action``) and MuJoCo clamps it to
  ``ctrlrange``; :meth:`WalkerModel.pose_to_action` replicates ``cmu_pose_to_actuation``;
* body ids: end effectors (``walker.end_effectors``: rradius, lradius, rfoot, lfoot), appendages
  (end effectors + head, as dm_control's ``appendages_pos``), the 31 mocap tracking bodies in the
  order of the mocap ``body_positions`` field (``walker.mocap_tracking_bodies``: every body but root).

:func:`build_render_model` adds a second walker, the translucent non-colliding "ghost" of the
reference (dm_control's ``add_walker(..., ghost=True)``: contype/conaffinity 0, actuators removed).
"""
from __future__ import annotations

import dataclasses
import functools

import mujoco
import numpy as np

__all__ = ["WalkerModel", "RenderModel", "build_walker_model", "build_render_model", "set_pose", "PHYSICS_TIMESTEP"]

PHYSICS_TIMESTEP = 0.005


@dataclasses.dataclass(frozen=True, eq=False)
class WalkerModel:
    """A compiled MuJoCo model holding one CMU humanoid, plus its index tables.

    All index arrays are numpy ``int64``. "Mocap order" is the order of the 56 entries of the mocap
    ``joints`` field (dm_control's ``walker.mocap_joints``); "actuator order" is the order of
    ``data.ctrl`` entries belonging to this walker (alphabetical by joint name).

    Attributes:
        model: the compiled model (shared, never mutated by this module).
        prefix: MJCF namespace of the walker ("walker/" or "ghost/").
        joint_names: the 56 joint names in mocap order (without prefix).
        joint_qposadr, joint_dofadr: [56] qpos / qvel addresses of the joints, mocap order.
        joint_range: [56, 2] joint limits (rad), mocap order.
        root_qposadr: [7] qpos addresses of the free joint (pos xyz, quat wxyz).
        root_dofadr: [6] qvel addresses of the free joint (linear velocity in the world frame,
            angular velocity in the root's local frame: MuJoCo's free-joint convention).
        root_body_id: body id of the ``root`` body (its xpos/xmat equal the free joint pose).
        head_body_id: body id of ``head``.
        actuator_ids: [56] actuator ids of this walker in actuator order (empty for a ghost).
        actuator_to_mocap: [56] mocap joint index driven by each actuator (dm_control's
            ``walker.actuator_order``).
        mocap_to_actuator: [56] actuator position of each mocap joint (``actuator_to_joint_order``).
        ctrl_range: [56, 2] control range per actuator (all (-1, 1)).
        end_effector_body_ids: [4] rradius, lradius, rfoot, lfoot.
        appendage_body_ids: [5] end effectors then head.
        tracking_body_ids: [31] bodies in the order of the mocap ``body_positions`` field.
        tracking_body_names: their names (without prefix).

    Example:
        >>> import mujoco
        >>> walker = build_walker_model()
        >>> walker.model.opt.timestep, walker.model.nu, len(walker.tracking_body_ids)
        (0.005, 56, 31)
        >>> data = mujoco.MjData(walker.model)
        >>> set_pose(walker, data, [0, 0, 1.2], [1, 0, 0, 0], walker.default_joints())
        >>> round(float(data.xpos[walker.root_body_id, 2]), 3)
        1.2
    """

    model: mujoco.MjModel
    prefix: str
    joint_names: tuple[str, ...]
    joint_qposadr: np.ndarray
    joint_dofadr: np.ndarray
    joint_range: np.ndarray
    root_qposadr: np.ndarray
    root_dofadr: np.ndarray
    root_body_id: int
    head_body_id: int
    actuator_ids: np.ndarray
    actuator_to_mocap: np.ndarray
    mocap_to_actuator: np.ndarray
    ctrl_range: np.ndarray
    end_effector_body_ids: np.ndarray
    appendage_body_ids: np.ndarray
    tracking_body_ids: np.ndarray
    tracking_body_names: tuple[str, ...]

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def num_actuators(self) -> int:
        return len(self.actuator_ids)

    def default_joints(self) -> np.ndarray:
        """Joint angles (mocap order) clipped into range at zero: a neutral standing pose."""
        return np.clip(np.zeros(self.num_joints), self.joint_range[:, 0], self.joint_range[:, 1])

    def pose_to_action(self, joints: np.ndarray) -> np.ndarray:
        """Action (actuator order, in [-1, 1]) whose position targets are ``joints`` (mocap order, [..., 56]).

        Same as dm_control's ``CMUHumanoidPositionControlled.cmu_pose_to_actuation``.
        """
        self._check_has_actuators()
        joints = np.asarray(joints)
        if joints.shape[-1] != self.num_joints:
            raise ValueError(f"joints must have last dim {self.num_joints} (mocap order), got shape {joints.shape}")
        lo, hi = self.joint_range[self.actuator_to_mocap, 0], self.joint_range[self.actuator_to_mocap, 1]
        return (2.0 * joints[..., self.actuator_to_mocap] - (hi + lo)) / (hi - lo)

    def action_to_pose(self, action: np.ndarray) -> np.ndarray:
        """Joint position targets (mocap order) of an action (actuator order), after clamping to ctrl range."""
        self._check_has_actuators()
        action = np.asarray(action)
        if action.shape[-1] != self.num_actuators:
            raise ValueError(f"action must have last dim {self.num_actuators}, got shape {action.shape}")
        c = np.clip(action, self.ctrl_range[:, 0], self.ctrl_range[:, 1])
        lo, hi = self.joint_range[self.actuator_to_mocap, 0], self.joint_range[self.actuator_to_mocap, 1]
        target = lo + (c + 1.0) * 0.5 * (hi - lo)
        return target[..., self.mocap_to_actuator]

    def qpos(self, root_pos, root_quat, joints) -> tuple[np.ndarray, np.ndarray]:
        """Batched qpos entries of this walker: returns ``(adr [63], values [..., 63])`` to write as ``qpos[..., adr] = values``."""
        root_pos, root_quat, joints = (np.asarray(x, dtype=np.float64) for x in (root_pos, root_quat, joints))
        _check_last(root_pos, 3, "root_pos")
        _check_last(root_quat, 4, "root_quat")
        _check_last(joints, self.num_joints, "joints")
        quat = root_quat / np.linalg.norm(root_quat, axis=-1, keepdims=True)
        batch = np.broadcast_shapes(root_pos.shape[:-1], quat.shape[:-1], joints.shape[:-1])
        values = np.concatenate(
            [np.broadcast_to(x, batch + x.shape[-1:]) for x in (root_pos, quat, joints)], axis=-1
        )
        return np.concatenate([self.root_qposadr, self.joint_qposadr]), values

    def qvel(self, root_linvel, root_angvel_local, joints_vel) -> tuple[np.ndarray, np.ndarray]:
        """Batched qvel entries: ``(adr [62], values [..., 62])``; angular velocity in the root frame."""
        parts = [np.asarray(x, dtype=np.float64) for x in (root_linvel, root_angvel_local, joints_vel)]
        for x, d, n in zip(parts, (3, 3, self.num_joints), ("root_linvel", "root_angvel_local", "joints_vel")):
            _check_last(x, d, n)
        batch = np.broadcast_shapes(*(x.shape[:-1] for x in parts))
        values = np.concatenate([np.broadcast_to(x, batch + x.shape[-1:]) for x in parts], axis=-1)
        return np.concatenate([self.root_dofadr, self.joint_dofadr]), values

    def _check_has_actuators(self):
        if self.num_actuators == 0:
            raise ValueError(f"walker {self.prefix!r} has no actuators (a ghost)")


@dataclasses.dataclass(frozen=True, eq=False)
class RenderModel:
    """A model with the agent walker and a ghost walker (translucent, non-colliding, unactuated).

    Attributes:
        model: the compiled model holding both.
        agent: index tables of the agent walker ("walker/").
        ghost: index tables of the ghost walker ("ghost/"); ``ghost.actuator_ids`` is empty.
    """

    model: mujoco.MjModel
    agent: WalkerModel
    ghost: WalkerModel


def _check_last(x: np.ndarray, dim: int, name: str):
    if x.shape[-1:] != (dim,):
        raise ValueError(f"{name} must have last dim {dim}, got shape {x.shape}")


def _build_arena(ghost: bool, timestep: float):
    # Imported lazily: dm_control is only needed to assemble the model.
    from torchrl_mmppo._gl import quiet_glfw_probe

    with quiet_glfw_probe():
        from dm_control.locomotion.arenas import floors
        from dm_control.locomotion.tasks.reference_pose import utils as ref_utils
        from dm_control.locomotion.walkers import cmu_humanoid

    arena = floors.Floor()
    walkers = {"walker": ref_utils.add_walker(cmu_humanoid.CMUHumanoidPositionControlledV2020, arena)}
    if ghost:
        walkers["ghost"] = ref_utils.add_walker(
            cmu_humanoid.CMUHumanoidPositionControlledV2020, arena, name="ghost", ghost=True
        )
    arena.mjcf_model.option.timestep = timestep
    return arena, walkers


def _compile(arena) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(arena.mjcf_model.to_xml_string(), assets=arena.mjcf_model.get_assets())


def _tables(model: mujoco.MjModel, walker, prefix: str) -> WalkerModel:
    def body_id(elem) -> int:
        i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, elem.full_identifier)
        if i < 0:
            raise RuntimeError(f"body {elem.full_identifier!r} missing from the compiled model")
        return i

    def ids(elems, obj) -> np.ndarray:
        out = [mujoco.mj_name2id(model, obj, e.full_identifier) for e in elems]
        if min(out, default=0) < 0:
            raise RuntimeError(f"{prefix}: some elements are missing from the compiled model")
        return np.asarray(out, dtype=np.int64)

    joint_ids = ids(walker.mocap_joints, mujoco.mjtObj.mjOBJ_JOINT)
    free_id = next(j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE
                   and mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j).startswith(prefix))
    actuators = [a for a in walker.mjcf_model.find_all("actuator")]
    actuator_ids = ids(actuators, mujoco.mjtObj.mjOBJ_ACTUATOR)
    joint_pos = {int(j): k for k, j in enumerate(joint_ids)}
    actuator_to_mocap = np.asarray([joint_pos[int(model.actuator_trnid[a, 0])] for a in actuator_ids], dtype=np.int64)
    if len(actuator_ids):
        if not np.array_equal(actuator_to_mocap, np.asarray(walker.actuator_order)):
            raise RuntimeError("actuator -> joint table disagrees with dm_control's walker.actuator_order")
        mocap_to_actuator = np.argsort(actuator_to_mocap)
    else:
        mocap_to_actuator = np.zeros(0, dtype=np.int64)
    tracking = walker.mocap_tracking_bodies
    qadr = int(model.jnt_qposadr[free_id])
    dadr = int(model.jnt_dofadr[free_id])
    return WalkerModel(
        model=model,
        prefix=prefix,
        joint_names=tuple(j.name for j in walker.mocap_joints),
        joint_qposadr=model.jnt_qposadr[joint_ids].astype(np.int64),
        joint_dofadr=model.jnt_dofadr[joint_ids].astype(np.int64),
        joint_range=np.array(model.jnt_range[joint_ids], dtype=np.float64),
        root_qposadr=np.arange(qadr, qadr + 7, dtype=np.int64),
        root_dofadr=np.arange(dadr, dadr + 6, dtype=np.int64),
        root_body_id=body_id(walker.root_body),
        head_body_id=body_id(walker.head),
        actuator_ids=actuator_ids,
        actuator_to_mocap=actuator_to_mocap,
        mocap_to_actuator=mocap_to_actuator.astype(np.int64),
        ctrl_range=np.array(model.actuator_ctrlrange[actuator_ids], dtype=np.float64).reshape(-1, 2),
        end_effector_body_ids=np.asarray([body_id(b) for b in walker.end_effectors], dtype=np.int64),
        appendage_body_ids=np.asarray([body_id(b) for b in walker.end_effectors + (walker.head,)], dtype=np.int64),
        tracking_body_ids=np.asarray([body_id(b) for b in tracking], dtype=np.int64),
        tracking_body_names=tuple(b.name for b in tracking),
    )


@functools.lru_cache(maxsize=4)
def build_walker_model(timestep: float = PHYSICS_TIMESTEP) -> WalkerModel:
    """The V2020 CMU humanoid on a flat floor, compiled; cached per ``timestep`` (treat as read-only)."""
    if not timestep > 0:
        raise ValueError(f"timestep must be positive, got {timestep}")
    arena, walkers = _build_arena(ghost=False, timestep=timestep)
    return _tables(_compile(arena), walkers["walker"], "walker/")


@functools.lru_cache(maxsize=2)
def build_render_model(timestep: float = PHYSICS_TIMESTEP, ghost_alpha: float = 0.5) -> RenderModel:
    """Agent walker plus a reference ghost (dm_control's ghost: grey, contype/conaffinity 0, no actuators).

    ``ghost_alpha`` sets the ghost's opacity (dm_control uses 0.999). The model is for kinematic
    display (set poses, ``mj_kinematics``): the ghost has mass and a free joint, so stepping it
    would let it fall.

    Example:
        >>> rm = build_render_model()
        >>> rm.model.nu, rm.ghost.num_actuators, int(rm.model.geom_contype[rm.model.geom_bodyid == rm.ghost.root_body_id].max())
        (56, 0, 0)
    """
    arena, walkers = _build_arena(ghost=True, timestep=timestep)
    if not 0.0 < ghost_alpha <= 1.0:
        raise ValueError(f"ghost_alpha must be in (0, 1], got {ghost_alpha}")
    model = _compile(arena)
    ghost = _tables(model, walkers["ghost"], "ghost/")
    ghost_bodies = [b for b in range(model.nbody) if model.body(b).name.startswith("ghost/")]
    mask = np.isin(model.geom_bodyid, ghost_bodies)
    model.geom_rgba[mask, 3] = np.minimum(model.geom_rgba[mask, 3], ghost_alpha)
    return RenderModel(model=model, agent=_tables(model, walkers["walker"], "walker/"), ghost=ghost)


def set_pose(
    walker: WalkerModel,
    data: mujoco.MjData,
    root_pos,
    root_quat,
    joints,
    root_linvel=None,
    root_angvel_local=None,
    joints_vel=None,
    kinematics: bool = True,
) -> None:
    """Write one walker's pose (and optionally velocities) into ``data``, then run ``mj_kinematics``.

    Args:
        walker: index tables of the walker to set (``build_walker_model()`` or a RenderModel's agent/ghost).
        data: an ``MjData`` of ``walker.model``.
        root_pos: [3] free-joint position (world). root_quat: [4] (w, x, y, z), normalised here.
        joints: [56] joint angles, mocap order.
        root_linvel: [3] world-frame linear velocity; root_angvel_local: [3] angular velocity in the
            root frame (MuJoCo free-joint qvel convention); joints_vel: [56], mocap order.
            Velocities left ``None`` are set to zero.
        kinematics: run ``mujoco.mj_kinematics`` so ``xpos``/``xquat``/``xmat`` reflect the pose.
    """
    adr, values = walker.qpos(root_pos, root_quat, joints)
    if values.ndim != 1:
        raise ValueError(f"set_pose sets one pose; got batch shape {values.shape[:-1]}")
    data.qpos[adr] = values
    zeros3, zerosj = np.zeros(3), np.zeros(walker.num_joints)
    vadr, vvalues = walker.qvel(
        zeros3 if root_linvel is None else root_linvel,
        zeros3 if root_angvel_local is None else root_angvel_local,
        zerosj if joints_vel is None else joints_vel,
    )
    data.qvel[vadr] = vvalues
    if kinematics:
        mujoco.mj_kinematics(walker.model, data)
