"""Action modes: what the policy's action means, as TorchRL transforms applied on the way into the env.

Three modes, chosen by ``env.action_mode`` (:data:`ACTION_MODES`); each is ``env_action = scale * action +
offset``, clipped to [-1, 1] by the env, with the collected ``"action"`` the policy's own output:

======================  ==========================================  ===========================================
mode                    offset                                      the zero action
======================  ==========================================  ===========================================
``reference_residual``  ``pose_to_action(q_ref[t + 1])`` (per env,   tracks the reference open loop
                        per step: :class:`ReferenceResidualAction`)
``default_offset``      ``pose_to_action(q_default)``, a fixed        holds the default standing pose
                        standing pose (:class:`DefaultOffsetAction`)
``absolute``            0, scale 1 (:class:`AbsoluteAction`)        every actuator at mid-range
======================  ==========================================  ===========================================

``default_offset`` is the convention of Isaac Lab's ``JointPositionAction`` (joint targets around the
robot's default joint positions), which the DAgger-MMPPO paper (GBC) trains with: the policy must learn
the whole mapping from reference to joint targets, which ``reference_residual`` gives by construction.
"""
from __future__ import annotations

import torch
from torchrl.envs import Transform

from torchrl_mmppo.envs.mirror import TermMirror

__all__ = ["ACTION_MODES", "ActionMode", "ReferenceResidualAction", "DefaultOffsetAction", "AbsoluteAction",
           "make_action_mode", "policy_action_mirror", "zero_action_control"]

ACTION_MODES = ("reference_residual", "default_offset", "absolute")


class ActionMode(Transform):
    """Base of the action modes: ``env_action = scale * action + offset()``, applied on the way in only (``inv``).

    Subclasses define :meth:`offset` and :attr:`mode`; :meth:`describe` states the formula and its
    constants for ``policy.json``.
    """

    mode: str = ""

    def __init__(self, scale: float = 1.0):
        super().__init__(in_keys_inv=["action"], out_keys_inv=["action"])
        scale = float(scale)
        if not (scale > 0 and scale < float("inf")):
            raise ValueError(f"{type(self).__name__}: scale must be a positive finite number, got {scale}")
        self.scale = scale

    def offset(self) -> torch.Tensor | None:
        """The offset added to the scaled action (``None``: none)."""
        raise NotImplementedError

    def _inv_apply_transform(self, action: torch.Tensor) -> torch.Tensor:
        offset = self.offset()
        if offset is None:
            return action if self.scale == 1.0 else self.scale * action
        return self.scale * action + offset.to(device=action.device, dtype=action.dtype)

    def describe(self) -> dict:
        """The mode, its formula and its constants (what ``policy.json`` records)."""
        raise NotImplementedError


class ReferenceResidualAction(ActionMode):
    """The policy's action is a residual around the action that holds the reference pose.

    ``env_action = residual_scale * action + pose_to_action(q_ref[t + 1])``, where ``q_ref[t + 1]`` is
    the reference joint angles of the frame the step moves to (``pose_to_action`` is dm_control's
    ``cmu_pose_to_actuation``), clipped to [-1, 1] by the env. A zero action therefore tracks the
    reference with the actuators' own PD lag; the policy learns the corrections (balance, contacts,
    lag). The reference pose is read from the env's current (clip, frame), so the transform holds no
    state. Applied on the way in only (``inv``): the collected ``"action"`` is the residual.

    The mirror of a residual is the LINEAR part of the action mirror (its offset cancels, because
    the actuator mirror maps the reference-pose action of a pose to that of the mirrored pose).

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_mmppo.envs import HumanoidMimicEnv                      # doctest: +SKIP
        >>> env = TransformedEnv(HumanoidMimicEnv(num_envs=2, seed=0), ReferenceResidualAction(0.5))  # doctest: +SKIP
        >>> td = env.rollout(3)  # a zero residual follows the reference          # doctest: +SKIP
        >>> ReferenceResidualAction(0.5).residual_scale
        0.5
    """

    mode = "reference_residual"

    def __init__(self, residual_scale: float = 1.0):
        super().__init__(residual_scale)

    @property
    def residual_scale(self) -> float:
        return self.scale

    def reference_action(self) -> torch.Tensor:
        """``[N, A]`` the action holding each env's reference pose one frame on (the env's public
        :meth:`~torchrl_mmppo.envs.HumanoidMimicEnv.reference_action`)."""
        return self.parent.base_env.reference_action(steps_ahead=1)

    def offset(self) -> torch.Tensor:
        return self.reference_action()

    def describe(self) -> dict:
        return {"action_mode": self.mode, "formula": f"command = clip({self.scale} * mean + reference_action, -1, 1)",
                "scale": self.scale, "offset": "reference_action (input: the action holding the next reference pose)"}


class DefaultOffsetAction(ActionMode):
    """The policy's action is a joint-target offset around a fixed default pose (Isaac Lab's convention).

    ``env_action = scale * action + default_action``, with ``default_action`` ``[A]`` the action holding
    the default standing pose (the env's :meth:`~torchrl_mmppo.envs.HumanoidMimicEnv.default_pose_action`).
    A zero action holds that pose whatever the reference does. The offset is a buffer: it travels with
    the transform's state dict and device.

    The default pose is mirror-symmetric, so, as for a residual, the policy's action mirrors with the
    LINEAR part of the actuator mirror (:func:`policy_action_mirror`).

    Example:
        >>> import torch
        >>> mode = DefaultOffsetAction(0.5, torch.full((3,), 0.2))
        >>> mode._inv_apply_transform(torch.ones(2, 3))
        tensor([[0.7000, 0.7000, 0.7000],
                [0.7000, 0.7000, 0.7000]])
    """

    mode = "default_offset"

    def __init__(self, scale: float, default_action: torch.Tensor):
        super().__init__(scale)
        default_action = torch.as_tensor(default_action, dtype=torch.float32)
        if default_action.ndim != 1 or not bool(torch.isfinite(default_action).all()):
            raise ValueError(f"default_action must be a finite [A] vector, got shape {tuple(default_action.shape)}")
        self.register_buffer("default_action", default_action.clone())

    def offset(self) -> torch.Tensor:
        return self.default_action

    def describe(self) -> dict:
        return {"action_mode": self.mode, "formula": f"command = clip({self.scale} * mean + default_action, -1, 1)",
                "scale": self.scale, "default_action": [float(x) for x in self.default_action]}


class AbsoluteAction(ActionMode):
    """The policy's action is the env's action (``env_action = action``): absolute joint targets in [-1, 1].

    The identity, kept as a transform so that every mode is one (the deploy layer and the mirror read
    the mode from it). A zero action puts every actuator at mid-range.

    Example:
        >>> import torch
        >>> AbsoluteAction()._inv_apply_transform(torch.tensor([0.3, -2.0]))
        tensor([ 0.3000, -2.0000])
    """

    mode = "absolute"

    def __init__(self):
        super().__init__(1.0)

    def offset(self) -> None:
        return None

    def describe(self) -> dict:
        return {"action_mode": self.mode, "formula": "command = clip(mean, -1, 1)", "scale": 1.0}


def make_action_mode(mode: str, scale: float = 1.0, default_action: torch.Tensor | None = None) -> ActionMode:
    """The transform of an action mode (``default_action``: needed by ``"default_offset"`` only).

    Example:
        >>> make_action_mode("reference_residual", 0.5).residual_scale
        0.5
        >>> make_action_mode("walk")
        Traceback (most recent call last):
        ...
        ValueError: unknown action mode 'walk'; valid: ['reference_residual', 'default_offset', 'absolute']
    """
    if mode == "reference_residual":
        return ReferenceResidualAction(scale)
    if mode == "default_offset":
        if default_action is None:
            raise ValueError("action mode 'default_offset' needs default_action (env.base_env.default_pose_action())")
        return DefaultOffsetAction(scale, default_action)
    if mode == "absolute":
        return AbsoluteAction()
    raise ValueError(f"unknown action mode {mode!r}; valid: {list(ACTION_MODES)}")


def policy_action_mirror(action_mirror: TermMirror, mode: str) -> TermMirror:
    """How the POLICY's action mirrors, given the env's (affine) actuator mirror ``x[perm] * sign + offset``.

    With ``env_action = s * a + c`` and a mirror-symmetric offset (``M(c) = c``: the mirrored reference
    pose's action for ``reference_residual``, the symmetric default pose for ``default_offset``),
    ``M(s * a + c) = s * (a[perm] * sign) + c``: the policy's action mirrors with the linear part. In
    ``absolute`` mode the policy's action is the env's, so it mirrors with the whole affine map.

    Example:
        >>> m = TermMirror([1, 0], [1.0, 1.0], [0.5, -0.5])
        >>> policy_action_mirror(m, "default_offset")(torch.tensor([1.0, 2.0]))
        tensor([2., 1.])
        >>> policy_action_mirror(m, "absolute")(torch.tensor([1.0, 2.0]))
        tensor([2.5000, 0.5000])
    """
    if mode not in ACTION_MODES:
        raise ValueError(f"unknown action mode {mode!r}; valid: {list(ACTION_MODES)}")
    return action_mirror if mode == "absolute" else TermMirror(action_mirror.perm, action_mirror.sign)


_CONTROLS = {
    "reference_residual": ("zero_residual", "holds the next reference pose (residual 0)"),
    "default_offset": ("zero_offset", "holds the default standing pose (offset 0)"),
    "absolute": ("zero_action", "every actuator at mid-range (action 0)"),
}


def zero_action_control(action_mode: str) -> dict[str, str]:
    """``{"name", "description"}`` of the control that acts 0 in an action mode (what ``"baseline"`` holds).

    Example:
        >>> zero_action_control("default_offset")["description"]
        'holds the default standing pose (offset 0)'
    """
    name, description = _CONTROLS[action_mode]
    return {"name": name, "description": description}
