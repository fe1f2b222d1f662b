"""ReferenceResidualAction: the policy acts as a residual around the action holding the reference pose."""
from __future__ import annotations

import torch
from torchrl.envs import Transform

__all__ = ["ReferenceResidualAction"]


class ReferenceResidualAction(Transform):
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

    def __init__(self, residual_scale: float = 1.0):
        super().__init__(in_keys_inv=["action"], out_keys_inv=["action"])
        self.residual_scale = float(residual_scale)

    def reference_action(self) -> torch.Tensor:
        """``[N, A]`` the action holding each env's reference pose one frame on (the env's public
        :meth:`~torchrl_mmppo.envs.HumanoidMimicEnv.reference_action`)."""
        return self.parent.base_env.reference_action(steps_ahead=1)

    def _inv_apply_transform(self, action: torch.Tensor) -> torch.Tensor:
        ref = self.reference_action().to(device=action.device, dtype=action.dtype)
        return self.residual_scale * action + ref
