"""Small helpers shared by the losses."""
from __future__ import annotations

import torch
from torch import distributions as D

__all__ = ["gaussian_loc_scale"]


def gaussian_loc_scale(dist: D.Distribution) -> tuple[torch.Tensor, torch.Tensor]:
    """Return the (pre-squash) Gaussian ``loc`` and ``scale`` of an actor's distribution.

    Accepts ``Normal``, ``Independent(Normal)`` (TorchRL's ``IndependentNormal``) and TorchRL's
    ``TanhNormal`` (whose Gaussian lives before the tanh). Anything else raises ``TypeError``:
    the imitation, DAgger and mirror terms are defined for Gaussian policies only.

    Example:
        >>> import torch
        >>> from torch.distributions import Normal, Independent
        >>> loc, scale = gaussian_loc_scale(Independent(Normal(torch.zeros(2, 3), torch.ones(2, 3)), 1))
        >>> loc.shape, scale.shape
        (torch.Size([2, 3]), torch.Size([2, 3]))
    """
    seen = dist
    for _ in range(8):
        if isinstance(seen, D.Normal):
            return seen.loc, seen.scale
        if isinstance(seen, D.Independent):
            seen = seen.base_dist
            continue
        if isinstance(seen, D.TransformedDistribution):
            seen = seen.base_dist
            continue
        break
    raise TypeError(
        f"expected a Gaussian actor distribution (Normal, IndependentNormal or TanhNormal), "
        f"got {type(dist).__name__}"
    )
