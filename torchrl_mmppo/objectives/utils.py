"""Small helpers shared by the losses."""
from __future__ import annotations

import contextlib

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import distributions as D, nn

__all__ = ["gaussian_loc_scale", "gaussian_kl", "masked_mean", "batch_mask", "eval_mode", "train_mode"]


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


def gaussian_kl(old_loc, old_scale, new_loc, new_scale) -> torch.Tensor:
    """Per-sample ``KL(N(old_loc, old_scale) || N(new_loc, new_scale))`` summed over the last dim.

    Used by the ``"original_kl"`` imitation mode and by the behaviour-KL diagnostic that the
    adaptive learning-rate rule watches. Differentiable in every argument.

    Example:
        >>> import torch
        >>> gaussian_kl(torch.zeros(1, 2), torch.ones(1, 2), torch.ones(1, 2), torch.ones(1, 2))
        tensor([1.])
    """
    return D.kl_divergence(D.Normal(old_loc, old_scale), D.Normal(new_loc, new_scale)).sum(-1)


def masked_mean(values: torch.Tensor, rows: torch.Tensor | None) -> torch.Tensor:
    """Mean of ``values`` over the rows where the bool mask ``rows`` holds (all rows when ``None``).

    An empty selection gives 0 (not NaN), so a mini-batch whose rows are all masked adds nothing.

    Example:
        >>> import torch
        >>> masked_mean(torch.tensor([1.0, 2.0, 6.0]), torch.tensor([True, False, True]))
        tensor(3.5000)
    """
    if rows is None:
        return values.mean()
    return values[rows].sum() / rows.sum().clamp_min(1)


def batch_mask(tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor | None:
    """The bool row mask stored at ``key``, as ``[*B]`` (``None`` when the key is absent).

    Masks are accepted as ``[*B]`` or with trailing singleton dims (``[*B, 1]``, TorchRL's
    ``done``-like layout); anything else (another dtype, another shape) raises ``ValueError``
    naming the key.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"is_mirrored": torch.tensor([[True], [False]])}, [2])
        >>> batch_mask(td, "is_mirrored")
        tensor([ True, False])
    """
    value = tensordict.get(key, None)
    if value is None:
        return None
    while value.ndim > tensordict.batch_dims and value.shape[-1] == 1:
        value = value.squeeze(-1)
    if value.shape != tensordict.batch_size or value.dtype != torch.bool:
        raise ValueError(
            f"{key!r} must be a bool tensor of the batch shape {tuple(tensordict.batch_size)} (or with a "
            f"trailing 1), got {value.dtype} of shape {tuple(tensordict.get(key).shape)}"
        )
    return value


@contextlib.contextmanager
def _mode(module: nn.Module, training: bool):
    flags = [(m, m.training) for m in module.modules()]
    module.train(training)
    try:
        yield
    finally:
        for m, flag in flags:
            m.training = flag


def eval_mode(module: nn.Module):
    """Run ``module`` in eval mode (no dropout) and restore every submodule's own flag after.

    Example:
        >>> from torch import nn
        >>> net = nn.Sequential(nn.Dropout(0.5)).train()
        >>> with eval_mode(net):
        ...     net[0].training
        False
        >>> net[0].training
        True
    """
    return _mode(module, False)


def train_mode(module: nn.Module):
    """Run ``module`` in train mode (dropout on) and restore every submodule's own flag after.

    Example:
        >>> from torch import nn
        >>> net = nn.Sequential(nn.Dropout(0.5)).eval()
        >>> with train_mode(net):
        ...     net[0].training
        True
        >>> net[0].training
        False
    """
    return _mode(module, True)
