"""AMP (adversarial motion prior, Peng et al. 2021): discriminator loss, gradient penalty, style reward.

Spec section 6. Three pure pieces and one LossModule:

- :func:`discriminator_loss` ``(d_expert, d_policy, loss_type)``: ``"lsgan"`` (targets +1 expert,
  -1 policy, ``0.5 (MSE_e + MSE_p)``) or ``"bce"`` (BCE-with-logits, expert 1, policy 0,
  ``0.5 (BCE_e + BCE_p)``);
- :func:`gradient_penalty` ``(fn, x, coeff)``: the zero-centred penalty
  ``coeff * mean_b ||grad_x fn(x)_b||^2`` as one composable function (it returns ``fn(x)`` too, so
  the caller reuses that forward pass);
- :func:`style_reward` ``(logits, loss_type)``: lsgan ``max(0, 1 - 0.25 (d - 1)^2)``,
  bce ``-log(max(1 - sigmoid(d), 1e-4))``;
- :class:`AMPLoss`: the discriminator's training loss on a batch of policy and expert pairs.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch.nn import functional as F
from torchrl.objectives import LossModule

__all__ = ["AMPLoss", "style_reward", "gradient_penalty", "discriminator_loss", "LOSS_TYPES"]

LOSS_TYPES = ("lsgan", "bce")
_DEFAULT_GP = {"lsgan": 10.0, "bce": 5.0}


def _check_loss_type(loss_type: str) -> str:
    if loss_type not in LOSS_TYPES:
        raise ValueError(f"unknown AMP loss_type {loss_type!r}; valid options are {LOSS_TYPES}")
    return loss_type


def discriminator_loss(d_expert: torch.Tensor, d_policy: torch.Tensor, loss_type: str = "lsgan") -> torch.Tensor:
    """The discriminator's adversarial loss (mean over each source, then averaged over the two).

    Example:
        >>> import torch
        >>> float(discriminator_loss(torch.ones(3, 1), -torch.ones(5, 1), "lsgan"))
        0.0
    """
    _check_loss_type(loss_type)
    d_expert, d_policy = d_expert.float(), d_policy.float()
    if loss_type == "lsgan":
        expert = (d_expert - 1.0).pow(2).mean()
        policy = (d_policy + 1.0).pow(2).mean()
    else:
        expert = F.binary_cross_entropy_with_logits(d_expert, torch.ones_like(d_expert))
        policy = F.binary_cross_entropy_with_logits(d_policy, torch.zeros_like(d_policy))
    return 0.5 * (expert + policy)


def gradient_penalty(
    fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor, coeff: float | torch.Tensor = 1.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Zero-centred gradient penalty ``coeff * mean_b ||d fn(x)_b / d x_b||^2``, in fp32.

    ``x`` is ``[B, D]`` (detached here, then differentiated); ``fn`` maps it to ``[B, 1]`` (or
    ``[B]``). The graph is kept (``create_graph=True``) so the penalty trains ``fn``'s parameters.
    Autocast is disabled inside so the penalty is computed in float32 (spec section 11).

    Returns:
        ``(penalty, fn(x))``: reuse the output instead of a second forward pass.

    Example:
        >>> import torch
        >>> w = torch.tensor([[3.0], [4.0]])
        >>> penalty, out = gradient_penalty(lambda x: x @ w, torch.randn(8, 2), coeff=1.0)
        >>> float(penalty)
        25.0
    """
    x = x.detach().float().requires_grad_(True)
    with torch.autocast(device_type=x.device.type, enabled=False):
        out = fn(x)
        (grad,) = torch.autograd.grad(out.float().sum(), x, create_graph=True)
        penalty = coeff * grad.pow(2).reshape(grad.shape[0], -1).sum(-1).mean()
    return penalty, out


def style_reward(logits: torch.Tensor, loss_type: str = "lsgan") -> torch.Tensor:
    """The AMP style reward of discriminator logits ``d`` (spec section 6), computed without grad.

    ``"lsgan"``: ``max(0, 1 - 0.25 (d - 1)^2)`` (1 on expert-like pairs ``d = 1``, 0 for ``d <= -1``);
    ``"bce"``: ``-log(max(1 - sigmoid(d), 1e-4))``.

    Example:
        >>> import torch
        >>> style_reward(torch.tensor([1.0, 0.0, -1.0]), "lsgan")
        tensor([1.0000, 0.7500, 0.0000])
    """
    _check_loss_type(loss_type)
    d = logits.detach().float()
    if loss_type == "lsgan":
        return (1.0 - 0.25 * (d - 1.0).pow(2)).clamp_min(0.0)
    return -torch.log((1.0 - torch.sigmoid(d)).clamp_min(1e-4))


class AMPLoss(LossModule):
    """Discriminator loss of AMP: adversarial term plus a gradient penalty on EXPERT pairs only.

    The batch holds ``B`` policy pairs and ``B`` expert pairs (see
    :class:`torchrl_mmppo.transforms.amp_reward.AMPReplay`, which builds it). Each pair goes through the
    discriminator as ``D([n(phi_t), n(phi_t1)])`` with the shared running normaliser ``n``. In training
    mode the normaliser is first updated with the features of BOTH sources (``update_normalizer``).

    The gradient penalty is zero-centred and taken with respect to the NORMALISED expert pair (the
    discriminator MLP's input, as in Peng et al. 2021): ``w_gp * mean_b ||grad D||^2``, computed in
    fp32; policy pairs never enter it.

    Keys (``set_keys`` renames them):
        - ``policy_observation`` (``"amp_observation"``): ``phi(s_t)`` of the policy's transition;
        - ``policy_next_observation`` (``("next", "amp_observation")``): ``phi(s_{t+1})`` of THE SAME
          transition (pre-reset next state, so a pair never crosses an episode reset);
        - ``expert_observation`` (``("expert", "amp_observation")``) and ``expert_next_observation``
          (``("expert", "next_amp_observation")``): consecutive reference frames.

    Outputs: ``loss_discriminator``, ``loss_gradient_penalty`` (sum both to train), and detached
    diagnostics ``expert_accuracy`` (fraction with ``D > 0``), ``policy_accuracy`` (``D < 0``),
    ``d_expert``, ``d_policy`` (mean logits).

    Args:
        discriminator: a :class:`torchrl_mmppo.modules.Discriminator` (anything with ``normalize_pair``,
            ``logits`` and ``update_normalizer``).
        loss_type: ``"lsgan"`` (default) or ``"bce"``.
        gradient_penalty_coeff: ``w_gp``; ``None`` picks 10 for lsgan, 5 for bce. A buffer, so a
            schedule may change it.
        update_normalizer: update the running normaliser with both sources in training mode.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_mmppo.modules import Discriminator
        >>> loss = AMPLoss(Discriminator(4, hidden=(16,)))
        >>> td = TensorDict({"amp_observation": torch.randn(8, 4), ("next", "amp_observation"): torch.randn(8, 4),
        ...     ("expert", "amp_observation"): torch.randn(8, 4), ("expert", "next_amp_observation"): torch.randn(8, 4)}, [8])
        >>> out = loss(td)
        >>> (out["loss_discriminator"] + out["loss_gradient_penalty"]).backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys of the AMPLoss (defaults documented in the class docstring)."""

        policy_observation: NestedKey = "amp_observation"
        policy_next_observation: NestedKey = ("next", "amp_observation")
        expert_observation: NestedKey = ("expert", "amp_observation")
        expert_next_observation: NestedKey = ("expert", "next_amp_observation")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = [
        "loss_discriminator",
        "loss_gradient_penalty",
        "expert_accuracy",
        "policy_accuracy",
        "d_expert",
        "d_policy",
    ]

    def __init__(
        self,
        discriminator: torch.nn.Module,
        *,
        loss_type: str = "lsgan",
        gradient_penalty_coeff: float | None = None,
        update_normalizer: bool = True,
    ):
        super().__init__()
        self.loss_type = _check_loss_type(loss_type)
        self.discriminator = discriminator
        coeff = _DEFAULT_GP[loss_type] if gradient_penalty_coeff is None else float(gradient_penalty_coeff)
        if coeff < 0:
            raise ValueError(f"gradient_penalty_coeff must be >= 0, got {coeff}")
        self.register_buffer("gradient_penalty_coeff", torch.tensor(coeff))
        self.update_normalizer = update_normalizer

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        k = self.tensor_keys
        return [k.policy_observation, k.policy_next_observation, k.expert_observation, k.expert_next_observation]

    def _get(self, td: TensorDictBase, name: str) -> torch.Tensor:
        key = getattr(self.tensor_keys, name)
        value = td.get(key, None)
        if value is None:
            raise KeyError(f"AMPLoss: key {key!r} ({name}) not found in the input tensordict")
        return value.reshape(-1, value.shape[-1])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        phi_p, phi_p1 = self._get(tensordict, "policy_observation"), self._get(tensordict, "policy_next_observation")
        phi_e, phi_e1 = self._get(tensordict, "expert_observation"), self._get(tensordict, "expert_next_observation")
        if self.training and self.update_normalizer:
            self.discriminator.update_normalizer(phi_p, phi_p1, phi_e, phi_e1)
        disc = self.discriminator
        with torch.autocast(device_type=phi_p.device.type, enabled=False):
            d_policy = disc.logits(disc.normalize_pair(phi_p, phi_p1)).float()
            expert_in = disc.normalize_pair(phi_e, phi_e1)
            penalty, d_expert = gradient_penalty(disc.logits, expert_in, self.gradient_penalty_coeff)
            d_expert = d_expert.float()
            loss = discriminator_loss(d_expert, d_policy, self.loss_type)
        return TensorDict(
            {
                "loss_discriminator": loss,
                "loss_gradient_penalty": penalty,
                "expert_accuracy": (d_expert > 0).float().mean().detach(),
                "policy_accuracy": (d_policy < 0).float().mean().detach(),
                "d_expert": d_expert.mean().detach(),
                "d_policy": d_policy.mean().detach(),
            },
            batch_size=[],
        )
