"""The mirror (equivariance) loss of spec section 8; the operators it uses live in ``envs/mirror.py``."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from torchrl_mmppo.envs.mirror import MirrorOperator
from torchrl_mmppo.objectives.utils import gaussian_loc_scale

__all__ = ["mirror_loss"]


def mirror_loss(actor, td: TensorDictBase, mirror: MirrorOperator, target_loc: torch.Tensor | None = None) -> torch.Tensor:
    """Equivariance loss ``mean_b || mu(M_o o_b) - sg(M_a mu(o_b)) ||^2`` (spec section 8).

    ``actor`` is a TorchRL probabilistic actor (its ``get_dist`` gives the Gaussian); the target side
    is detached, the gradient flows through the mirrored forward pass. An exactly equivariant actor
    (``mu(M_o o) = M_a mu(o)``) has zero loss; an invariant one (``mu(M_o o) = mu(o)``) does not.
    ``target_loc``: the actor's mean ``mu(o)`` on ``td`` if the caller already has it (saves a pass).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import ProbabilisticActor, IndependentNormal
        >>> class Loc(torch.nn.Module):
        ...     def forward(self, q):
        ...         return q, torch.ones_like(q)
        >>> actor = ProbabilisticActor(TensorDictModule(Loc(), [("observation", "q")], ["loc", "scale"]),
        ...     in_keys=["loc", "scale"], distribution_class=IndependentNormal)
        >>> from torchrl_mmppo.envs.mirror import MirrorOperator, TermMirror
        >>> op = MirrorOperator({"q": TermMirror([1, 0])}, action=TermMirror([1, 0]))
        >>> td = TensorDict({("observation", "q"): torch.randn(4, 2)}, [4])
        >>> float(mirror_loss(actor, td, op))
        0.0
    """
    obs_only = td.select(*[g for g in MirrorOperator.groups if g in td.keys()], "ref_mask", strict=False)
    with torch.no_grad():
        if target_loc is None:
            target_loc = gaussian_loc_scale(actor.get_dist(obs_only.clone(False)))[0]
        target = mirror.mirror_action(target_loc.detach())
    mirrored = mirror.mirror_tensordict(obs_only, action_keys=(), amp_keys=())
    loc_m = gaussian_loc_scale(actor.get_dist(mirrored))[0]
    return (loc_m - target).pow(2).sum(-1).mean()
