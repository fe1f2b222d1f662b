"""Left/right mirror operators of the CMU humanoid, derived from the compiled model's joint axes.

Derivation (``tests/envs/test_mirror_cmu.py`` checks it by forward kinematics). With the root at the
identity, the walker's own frame has its lateral axis along local x (the hips and shoulders sit at
+-x; y is up, z forward). Let ``M_b`` reflect that axis and ``M_w`` reflect a horizontal world axis
(``world_lateral_axis``, default y: the mirror plane is world x-z). A reflection conjugates a hinge
rotation about axis ``a`` by ``theta`` into the rotation about ``-M a`` by ``theta``; so each joint maps
to its partner (``l*`` <-> ``r*``, spine/neck/head to itself) with sign ``+1`` if the partner's world
axis at the zero pose equals ``-M_b a`` and ``-1`` if it equals ``+M_b a`` (any other case raises).
For the CMU humanoid that flips every rz/ry hinge and keeps every rx hinge (except the arms' tilted
axes, handled by the same rule). The root becomes ``p' = M_w p``, ``R' = M_w R M_b``.

Vectors in the root frame flip their x component; angular velocities (pseudo-vectors) flip the other
two; world vectors flip ``world_lateral_axis``. Actions (actuator order) follow their joints through
dm_control's affine rescaling, which for ``humerusrz`` (the same asymmetric range (-1.1, 1.57) on both
sides although the axes are mirror images) needs a constant offset: ``c' = -c - 2 (lo + hi) / (hi - lo)``.

The model itself is not exactly symmetric: spine and neck bodies sit up to 4 mm off the mid-plane and
the right shoulder 2.6 mm closer to it, so a mirrored pose's FK matches the mirror image to a few mm
(exact on a symmetrised copy of the model).
"""
from __future__ import annotations

from collections.abc import Mapping

import mujoco
import numpy as np
import torch

from torchrl_mmppo.envs.mirror import MirrorOperator, TermMirror
from torchrl_mmppo.envs.quaternion import quat_mul
from torchrl_mmppo.envs.walker import WalkerModel, build_walker_model

__all__ = ["CMUMirror", "cmu_humanoid_mirror", "TERM_KINDS"]

_CENTRE_L = ("lower",)  # names starting with "l" that are not left-side ("lowerback", "lowerneck")

TERM_KINDS = {
    "joints": "[56] joint angles, mocap order (also any per-joint quantity: velocities, targets)",
    "joint_vel": "[56] joint velocities, mocap order",
    "action": "[56] actions or ctrl in actuator order (dm_control's [-1, 1] rescaling)",
    "scalar": "[d] invariant features (height, phase, time left): unchanged",
    "vector3": "[3] a vector in the root frame (gravity, linear velocity, relative position)",
    "angular3": "[3] a pseudo-vector in the root frame (angular velocity)",
    "vector3_world": "[3] a vector in the world frame",
    "angular3_world": "[3] a pseudo-vector in the world frame",
    "quaternion": "[4] an orientation in the world frame (w, x, y, z), e.g. the root quaternion",
    "quaternion_relative": "[4] a rotation expressed in the root frame, e.g. q_root^-1 q_ref",
    "end_effectors": "[12] rradius, lradius, rfoot, lfoot positions in the root frame",
    "appendages": "[15] end effectors then head, in the root frame",
    "per_body_vectors": "[93] one root-frame 3-vector per mocap tracking body",
    "per_body_vectors_world": "[93] one world-frame 3-vector per mocap tracking body",
    "amp": "[134] torchrl_mmppo.envs.motions.amp_features",
}


def _partner(name: str) -> str:
    if name.startswith("l") and not name.startswith(_CENTRE_L):
        return "r" + name[1:]
    if name.startswith("r") and name != "root":
        return "l" + name[1:]
    return name


class CMUMirror:
    """The CMU humanoid's mirror tables and per-kind :class:`TermMirror` factory.

    Args:
        walker: the walker's index tables (default: :func:`build_walker_model`).
        world_lateral_axis: world axis the mirror plane is normal to (0 = x, 1 = y); must be horizontal.

    Attributes:
        joint_perm, joint_sign: [56] mocap-order mirror (``joints'[i] = sign[i] * joints[perm[i]]``).
        body_perm: [31] partner of each mocap tracking body.
        body_lateral_axis: the walker frame's lateral axis (0: x).

    Example:
        >>> import torch
        >>> m = CMUMirror()
        >>> m.joint_names[int(m.joint_perm[0])], int(m.joint_sign[0])
        ('rfemurrz', -1)
        >>> joints = torch.randn(2, 56)
        >>> torch.allclose(m.term("joints")(m.term("joints")(joints)), joints)
        True
    """

    def __init__(self, walker: WalkerModel | None = None, world_lateral_axis: int = 1):
        walker = walker or build_walker_model()
        if world_lateral_axis not in (0, 1):
            raise ValueError(f"world_lateral_axis must be 0 (x) or 1 (y), the horizontal axes; got {world_lateral_axis}")
        self.walker = walker
        self.world_axis = world_lateral_axis
        self.joint_names = walker.joint_names
        m = walker.model
        data = mujoco.MjData(m)
        data.qpos[walker.root_qposadr] = [0, 0, 0, 1, 0, 0, 0]
        data.qpos[walker.joint_qposadr] = 0.0
        mujoco.mj_kinematics(m, data)
        names = walker.tracking_body_names
        lfemur, rfemur = (walker.tracking_body_ids[names.index(n)] for n in ("lfemur", "rfemur"))
        side = data.xpos[lfemur] - data.xpos[rfemur]
        axis = int(np.argmax(np.abs(side)))
        if np.abs(side[axis]) < 0.9 * np.linalg.norm(side):
            raise RuntimeError(f"the walker's lateral axis is not a coordinate axis (hip offset {side})")
        self.body_axis = axis
        reflect = np.ones(3)
        reflect[axis] = -1.0

        joint_ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, walker.prefix + n) for n in self.joint_names]
        perm, sign = [], []
        for k, name in enumerate(self.joint_names):
            p = self.joint_names.index(_partner(name))
            a, b = data.xaxis[joint_ids[k]], data.xaxis[joint_ids[p]]
            if np.allclose(b, -reflect * a, atol=1e-5):
                s = 1.0
            elif np.allclose(b, reflect * a, atol=1e-5):
                s = -1.0
            else:
                raise RuntimeError(f"joints {name} and {_partner(name)} have axes {a} and {b}: not mirror images")
            perm.append(p)
            sign.append(s)
        self.joint_perm = torch.tensor(perm)
        self.joint_sign = torch.tensor(sign)
        self.body_perm = torch.tensor([names.index(_partner(n)) for n in names])
        ee_names = [m.body(int(i)).name[len(walker.prefix):] for i in walker.appendage_body_ids]
        self.appendage_perm = torch.tensor([ee_names.index(_partner(n)) for n in ee_names])
        # actions: actuator a drives mocap joint j = actuator_to_mocap[a]; its mirror drives perm[j]
        a2m, m2a = walker.actuator_to_mocap, walker.mocap_to_actuator
        lo, hi = walker.joint_range[a2m, 0], walker.joint_range[a2m, 1]
        act_perm = m2a[np.asarray(perm)[a2m]]  # actuator whose joint is the partner of actuator a's joint
        act_sign = np.asarray(sign)[a2m]
        # target(c) = lo + (c + 1)(hi - lo) / 2; mirrored target of actuator a is s * target of act_perm[a]
        span, mid = (hi - lo) / 2, (hi + lo) / 2
        ratio = span[act_perm] / span
        if not np.allclose(ratio, 1.0, atol=1e-6):
            raise RuntimeError("partner actuators have different joint spans; the action mirror is not a signed permutation")
        self.action_perm = torch.as_tensor(act_perm)
        self.action_sign = torch.as_tensor(act_sign, dtype=torch.float32)
        self.action_offset = torch.as_tensor((act_sign * mid[act_perm] - mid) / span, dtype=torch.float32)
        self._flip_world = torch.ones(3)
        self._flip_world[self.world_axis] = -1.0
        self._flip_body = torch.as_tensor(reflect, dtype=torch.float32)
        # R' = M_w R M_b  =>  q' = conj_w(q) * c, with conj_w(q) = (w, -M_w v) and c the quaternion of M_w M_b
        c = np.zeros(4)
        mujoco.mju_mat2Quat(c, (np.diag(self._flip_world.double().numpy()) @ np.diag(reflect)).ravel())
        self._quat_const = torch.as_tensor(c, dtype=torch.float64)

    # ---- TermMirror per kind
    def _vec(self, flip: torch.Tensor, pseudo: bool, points: int = 1, perm=None) -> TermMirror:
        s = -flip if pseudo else flip
        perm3 = torch.arange(3 * points) if perm is None else (3 * perm.repeat_interleave(3) + torch.arange(3).repeat(points))
        return TermMirror(perm3, s.repeat(points))

    def term(self, kind: str, dim: int | None = None) -> TermMirror:
        """The :class:`TermMirror` of one term kind (see :data:`TERM_KINDS`); ``dim`` only for ``"scalar"``."""
        if kind in ("joints", "joint_vel"):
            return TermMirror(self.joint_perm, self.joint_sign)
        if kind == "action":
            return TermMirror(self.action_perm, self.action_sign, self.action_offset)
        if kind == "scalar":
            return TermMirror.identity(1 if dim is None else dim)
        if kind in ("vector3", "angular3"):
            return self._vec(self._flip_body, kind == "angular3")
        if kind in ("vector3_world", "angular3_world"):
            return self._vec(self._flip_world, kind == "angular3_world")
        if kind == "quaternion_relative":  # M_b R M_b: (w, -M_b v)
            return TermMirror(torch.arange(4), torch.cat([torch.ones(1), -self._flip_body]))
        if kind == "end_effectors":
            return self._vec(self._flip_body, False, 4, self.appendage_perm[:4])
        if kind == "appendages":
            return self._vec(self._flip_body, False, 5, self.appendage_perm)
        if kind == "per_body_vectors":
            return self._vec(self._flip_body, False, len(self.body_perm), self.body_perm)
        if kind == "per_body_vectors_world":
            return self._vec(self._flip_world, False, len(self.body_perm), self.body_perm)
        if kind == "amp":
            return self.amp()
        if kind == "quaternion":
            return self._quaternion_term()
        raise KeyError(f"unknown term kind {kind!r}; known kinds: {sorted(TERM_KINDS)}")

    def _quaternion_term(self) -> TermMirror:
        # q' = conj_w(q) * c is linear in q; c is the identity or a half-turn about a coordinate axis,
        # so the map is a signed permutation of (w, x, y, z): read it off the basis vectors.
        basis = self.mirror_quaternion(torch.eye(4, dtype=torch.float64))  # row i: image of e_i
        perm, sign = basis.abs().argmax(0), basis.sum(0).sign()
        if not torch.allclose(basis.abs().sum(0), torch.ones(4, dtype=torch.float64)):
            raise RuntimeError("world quaternion mirror is not a signed permutation")
        return TermMirror(perm, sign)

    def amp(self) -> TermMirror:
        """Mirror of :func:`torchrl_mmppo.envs.motions.amp_features` (height, gravity, lin/ang vel, joints, joint vels, end effectors)."""
        parts = [self.term("scalar"), self.term("vector3"), self.term("vector3"), self.term("angular3"),
                 self.term("joints"), self.term("joints"), self.term("end_effectors")]
        return _concat(parts)

    # ---- mocap poses
    def mirror_quaternion(self, quat: torch.Tensor) -> torch.Tensor:
        """World orientation ``R -> M_w R M_b`` as quaternions [..., 4] (w, x, y, z)."""
        q = torch.as_tensor(quat)
        conj = torch.cat([q[..., :1], -self._flip_world.to(q) * q[..., 1:]], dim=-1)
        return quat_mul(conj, self._quat_const.to(q).expand_as(conj))

    def mirror_pose(self, root_pos, root_quat, joints):
        """The physically mirrored pose: ``(M_w p, q(M_w R M_b), joints[perm] * sign)``, batched torch or numpy."""
        is_np = isinstance(root_pos, np.ndarray)
        p, q, j = (torch.as_tensor(x) for x in (root_pos, root_quat, joints))
        out = (p * self._flip_world.to(p), self.mirror_quaternion(q), self.term("joints")(j))
        return tuple(x.numpy() for x in out) if is_np else out

    def mirror_velocity(self, root_linvel_world, root_angvel_local, joints_vel):
        """Mirrored free-joint and joint velocities (world linear, root-frame angular, mocap-order joints)."""
        is_np = isinstance(root_linvel_world, np.ndarray)
        v, w, jv = (torch.as_tensor(x) for x in (root_linvel_world, root_angvel_local, joints_vel))
        out = (self.term("vector3_world")(v), self.term("angular3")(w), self.term("joint_vel")(jv))
        return tuple(x.numpy() for x in out) if is_np else out

    def operator(
        self,
        observation: Mapping[str, object],
        ref_observation: Mapping[str, object] | None = None,
        privileged: Mapping[str, object] | None = None,
        ref_steps: int = 1,
        with_amp: bool = True,
    ) -> MirrorOperator:
        """A :class:`MirrorOperator` from term descriptions.

        Each mapping is term name -> kind, or ``(kind, repeats)`` for a term holding ``repeats``
        concatenated copies along its last dim, or ``("scalar", dim)`` for an invariant term of size
        ``dim``, or a ready :class:`TermMirror`. ``ref_observation`` terms default to ``ref_steps``
        repeats (the contract flattens K future frames into the last dim).
        """

        def build(spec, default_repeats):
            out = {}
            for name, kind in (spec or {}).items():
                out[name] = self._from_spec(name, kind, default_repeats)
            return out

        return MirrorOperator(
            build(observation, 1),
            action=self.term("action"),
            ref_observation=build(ref_observation, ref_steps),
            privileged=build(privileged, 1),
            amp=self.amp() if with_amp else None,
        )

    def _from_spec(self, name, spec, repeats) -> TermMirror:
        if isinstance(spec, TermMirror):
            return spec
        if isinstance(spec, str):
            kind, n = spec, None
        elif isinstance(spec, tuple) and len(spec) == 2 and isinstance(spec[0], str) and isinstance(spec[1], int):
            kind, n = spec
        else:
            raise TypeError(f"term {name!r}: expected a kind, (kind, repeats) or a TermMirror, got {spec!r}")
        if kind == "scalar":
            return TermMirror.identity((n or 1) * repeats)
        try:
            base = self.term(kind)
        except (KeyError, ValueError) as err:
            raise type(err)(f"term {name!r}: {err.args[0]}") from None
        total = (n or 1) * repeats
        return base if total == 1 else TermMirror.tiled(base, total)


def _concat(parts: list[TermMirror]) -> TermMirror:
    perm, sign, offset, start = [], [], [], 0
    for t in parts:
        perm.append(t.perm + start)
        sign.append(t.sign)
        offset.append(t.offset)
        start += t.dim
    return TermMirror(torch.cat(perm), torch.cat(sign), torch.cat(offset))


def cmu_humanoid_mirror(
    observation: Mapping[str, object],
    ref_observation: Mapping[str, object] | None = None,
    privileged: Mapping[str, object] | None = None,
    ref_steps: int = 1,
    walker: WalkerModel | None = None,
    world_lateral_axis: int = 1,
    with_amp: bool = True,
) -> MirrorOperator:
    """The CMU humanoid's :class:`MirrorOperator` for the env's terms, described by kind (see :data:`TERM_KINDS`).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> op = cmu_humanoid_mirror({"joints": "joints", "gravity": "vector3", "height": "scalar"},
        ...                          ref_observation={"ref_joints": "joints"}, ref_steps=5)
        >>> td = TensorDict({("observation", "joints"): torch.randn(3, 56), ("observation", "gravity"): torch.randn(3, 3),
        ...                  ("observation", "height"): torch.rand(3, 1), ("ref_observation", "ref_joints"): torch.randn(3, 280),
        ...                  "action": torch.rand(3, 56) * 2 - 1}, [3])
        >>> back = op.mirror_tensordict(op.mirror_tensordict(td))
        >>> all(torch.allclose(back[k], td[k], atol=1e-6) for k in td.keys(True, True))
        True
    """
    return CMUMirror(walker, world_lateral_axis).operator(
        observation, ref_observation, privileged, ref_steps=ref_steps, with_amp=with_amp
    )
